/* Bilinear resize, in the two conventions PyD-Net checkpoints are trained with. */
#include "kernels.h"

/* Source coordinate of destination index d: the lower neighbour, the upper one and the weight of
 * the upper one. half-pixel (torch align_corners=False): src = (d + 0.5) * in / out - 0.5,
 * clamped at 0; TF1 legacy resize_images: src = d * in / out. */
static void source_coord(int32_t d, int32_t in, int32_t out, int32_t mode, int32_t *i0, int32_t *i1,
                         float *frac) {
    const float scale = (float)in / (float)out;
    float src = mode == 0 ? ((float)d + 0.5f) * scale - 0.5f : (float)d * scale;
    if (src < 0.0f) {
        src = 0.0f;
    }
    int32_t lo = (int32_t)src; /* floor, as src >= 0; avoids a libm call per pixel */
    if (lo > in - 1) {
        lo = in - 1;
    }
    *i0 = lo;
    *i1 = lo + 1 < in ? lo + 1 : in - 1;
    *frac = src - (float)lo;
}

void pyd_resize_bilinear_worker(const float *src, int32_t src_height, int32_t src_width,
                                int32_t channels, float *dst, int32_t dst_height,
                                int32_t dst_width, int32_t mode, int thread, int threads) {
    const size_t c = (size_t)channels;
    size_t begin, end;
    pyd_share((size_t)dst_height, thread, threads, &begin, &end);
    for (size_t y = begin; y < end; y++) {
        int32_t y0, y1;
        float fy;
        source_coord((int32_t)y, src_height, dst_height, mode, &y0, &y1, &fy);
        const float *r0 = src + (size_t)y0 * (size_t)src_width * c;
        const float *r1 = src + (size_t)y1 * (size_t)src_width * c;
        float *out = dst + (size_t)y * (size_t)dst_width * c;
        for (int32_t x = 0; x < dst_width; x++) {
            int32_t x0, x1;
            float fx;
            source_coord(x, src_width, dst_width, mode, &x0, &x1, &fx);
            for (size_t ch = 0; ch < c; ch++) {
                const float top = r0[(size_t)x0 * c + ch] +
                                  (r0[(size_t)x1 * c + ch] - r0[(size_t)x0 * c + ch]) * fx;
                const float bottom = r1[(size_t)x0 * c + ch] +
                                     (r1[(size_t)x1 * c + ch] - r1[(size_t)x0 * c + ch]) * fx;
                out[(size_t)x * c + ch] = top + (bottom - top) * fy;
            }
        }
    }
}

void pyd_resize_bilinear(const float *src, int32_t src_height, int32_t src_width, int32_t channels,
                         float *dst, int32_t dst_height, int32_t dst_width, int32_t mode,
                         int32_t threads) {
#pragma omp parallel num_threads(threads)
    pyd_resize_bilinear_worker(src, src_height, src_width, channels, dst, dst_height, dst_width,
                               mode, PYD_THREAD_ID(), PYD_TEAM_SIZE());
}
