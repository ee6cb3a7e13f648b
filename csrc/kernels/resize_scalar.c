/* Bilinear resize, in the two conventions PyD-Net checkpoints are trained with. */
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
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

/* One sample of a source: a float as it is, or an 8-bit value normalised to [0, 1] and, for BGR,
 * read from the channel that makes the result RGB (8-bit sources have 3 channels). */
static inline float sample(const void *src, size_t offset, size_t c, int32_t format) {
    if (format == PYD_INPUT_F32) {
        return ((const float *)src)[offset + c];
    }
    const size_t channel = format == PYD_INPUT_BGR_U8 ? 2 - c : c;
    return (float)((const uint8_t *)src)[offset + channel] * (1.0f / 255.0f);
}

/* out[i] = row[x0[i]] + (row[x1[i]] - row[x0[i]]) * fx[i]: one source row blended across. */
static void blend_row(const float *row, const int32_t *x0, const int32_t *x1, const float *fx,
                      int32_t n, float *out) {
    for (int32_t i = 0; i < n; i++) {
        out[i] = row[x0[i]] + (row[x1[i]] - row[x0[i]]) * fx[i];
    }
}

static void swap_rows(int32_t rows[2], float *across[2]) {
    const int32_t r = rows[0];
    float *a = across[0];
    rows[0] = rows[1];
    across[0] = across[1];
    rows[1] = r;
    across[1] = a;
}

/* Columns whose source coordinates are computed at once, on the stack, then reused by every row
 * of the task (they do not depend on the row). */
#define COLUMN_CHUNK 256

size_t pyd_resize_job_init(pyd_resize_job *job, int threads) {
    /* About four tasks a thread: a preempted thread holds up a quarter of its share at most. */
    const size_t h = (size_t)job->dst_height, parts = 4 * (size_t)threads;
    job->rows = (h + parts - 1) / parts;
    return (h + job->rows - 1) / job->rows;
}

/* Task t: destination rows t * rows .. t * rows + rows - 1. */
void pyd_resize_task(void *context, uint32_t thread, size_t task) {
    (void)thread;
    const pyd_resize_job *j = context;
    const size_t c = (size_t)j->channels;
    const size_t row_stride = j->row_stride > 0 ? (size_t)j->row_stride : (size_t)j->src_width * c;
    const size_t begin = task * j->rows, h = (size_t)j->dst_height;
    const size_t end = h - begin < j->rows ? h : begin + j->rows;
    for (int32_t x_begin = 0; x_begin < j->dst_width; x_begin += COLUMN_CHUNK) {
        const int32_t n =
            j->dst_width - x_begin < COLUMN_CHUNK ? j->dst_width - x_begin : COLUMN_CHUNK;
        int32_t x0[COLUMN_CHUNK], x1[COLUMN_CHUNK];
        float fx[COLUMN_CHUNK];
        for (int32_t i = 0; i < n; i++) {
            source_coord(x_begin + i, j->src_width, j->dst_width, j->mode, &x0[i], &x1[i], &fx[i]);
        }
        float blended[2][COLUMN_CHUNK];
        float *across[2] = {blended[0], blended[1]}; /* the source rows `rows` blended across */
        int32_t rows[2] = {-1, -1};
        for (size_t y = begin; y < end; y++) {
            int32_t y0, y1;
            float fy;
            source_coord((int32_t)y, j->src_height, j->dst_height, j->mode, &y0, &y1, &fy);
            const size_t r0 = (size_t)y0 * row_stride, r1 = (size_t)y1 * row_stride;
            float *out = j->dst + (y * (size_t)j->dst_width + (size_t)x_begin) * c;
            if (j->format == PYD_INPUT_F32 && c == 1) {
                /* The disparity, every pass's last step: one float a pixel, no format to test
                 * per sample; the same arithmetic as below, but each source row's horizontal
                 * blend is kept for the next destination rows that read it (8 of them at level 3:
                 * the gathers were most of the resize's time), and the vertical one vectorises. */
                if (y0 != rows[0]) {
                    if (y0 == rows[1]) {
                        swap_rows(rows, across);
                    } else {
                        blend_row((const float *)j->src + r0, x0, x1, fx, n, across[0]);
                        rows[0] = y0;
                    }
                }
                if (y1 != rows[1]) {
                    blend_row((const float *)j->src + r1, x0, x1, fx, n, across[1]);
                    rows[1] = y1;
                }
                const float *top = across[0], *bottom = across[1];
                for (int32_t i = 0; i < n; i++) {
                    out[i] = top[i] + (bottom[i] - top[i]) * fy;
                }
                continue;
            }
            for (int32_t i = 0; i < n; i++) {
                const size_t a = (size_t)x0[i] * c, b = (size_t)x1[i] * c;
                for (size_t ch = 0; ch < c; ch++) {
                    const float p00 = sample(j->src, r0 + a, ch, j->format);
                    const float p01 = sample(j->src, r0 + b, ch, j->format);
                    const float p10 = sample(j->src, r1 + a, ch, j->format);
                    const float p11 = sample(j->src, r1 + b, ch, j->format);
                    const float top = p00 + (p01 - p00) * fx[i];
                    const float bottom = p10 + (p11 - p10) * fx[i];
                    out[(size_t)i * c + ch] = top + (bottom - top) * fy;
                }
            }
        }
    }
}

void pyd_resize_bilinear(const float *src, int32_t src_height, int32_t src_width, int32_t channels,
                         float *dst, int32_t dst_height, int32_t dst_width, int32_t mode,
                         int32_t threads) {
    const int n = threads > 0 ? (int)threads : 1;
    pyd_resize_job job = {.src = src, .src_height = src_height, .src_width = src_width,
                          .channels = channels, .format = PYD_INPUT_F32, .dst = dst,
                          .dst_height = dst_height, .dst_width = dst_width, .mode = mode};
    const size_t tasks = pyd_resize_job_init(&job, n);
    pyd_threadpool_run((uint32_t)n, pyd_resize_task, &job, tasks);
}
