/* 3x3 convolution as im2col + GEMM, in panels of PYD_IM2COL_PANEL_PIXELS output pixels so that the
 * patch matrix of a panel stays in L2 and the full im2col matrix is never materialised. */
#include <string.h>

#include "kernels.h"

void pyd_conv3x3_pack_weights(int32_t in_channels, int32_t out_channels, const float *weights_oihw,
                              float *packed) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels;
    for (size_t co = 0; co < cout; co++) {
        for (size_t ci = 0; ci < cin; ci++) {
            for (size_t t = 0; t < 9; t++) {
                /* row (ky * 3 + kx) * cin + ci of the GEMM's B operand */
                packed[(t * cin + ci) * cout + co] = weights_oihw[(co * cin + ci) * 9 + t];
            }
        }
    }
}

size_t pyd_conv3x3_scratch_floats(const pyd_conv3x3_shape *shape) {
    return (size_t)PYD_IM2COL_PANEL_PIXELS * 9u * (size_t)shape->in_channels;
}

/* Gathers the 3x3 patches of output pixels [first, first + count) into rows of `panel`. */
static void im2col_panel(const pyd_conv3x3_shape *s, const float *input, size_t first, size_t count,
                         float *panel) {
    const size_t cin = (size_t)s->in_channels;
    const size_t krow = 9 * cin;
    for (size_t p = 0; p < count; p++) {
        const size_t pixel = first + p;
        const int32_t oy = (int32_t)(pixel / (size_t)s->out_width);
        const int32_t ox = (int32_t)(pixel % (size_t)s->out_width);
        float *dst = panel + p * krow;
        for (int32_t ky = 0; ky < 3; ky++) {
            const int32_t iy = oy * s->stride - s->pad_top + ky;
            for (int32_t kx = 0; kx < 3; kx++) {
                const int32_t ix = ox * s->stride - s->pad_left + kx;
                float *tap = dst + (size_t)(ky * 3 + kx) * cin;
                if (iy < 0 || iy >= s->in_height || ix < 0 || ix >= s->in_width) {
                    memset(tap, 0, cin * sizeof(float));
                } else {
                    const float *src =
                        input + ((size_t)iy * (size_t)s->in_width + (size_t)ix) * (size_t)s->in_stride;
                    memcpy(tap, src, cin * sizeof(float));
                }
            }
        }
    }
}

void pyd_conv3x3_im2col_gemm(const pyd_conv3x3_shape *s, const float *input, const float *packed,
                             const float *bias, float *output, float *scratch, int32_t threads,
                             pyd_gemm_fn gemm) {
    const size_t pixels = (size_t)s->out_height * (size_t)s->out_width;
    const size_t panels = (pixels + PYD_IM2COL_PANEL_PIXELS - 1) / PYD_IM2COL_PANEL_PIXELS;
    const size_t per_thread = pyd_conv3x3_scratch_floats(s);
    const size_t k = 9 * (size_t)s->in_channels;
    const long npanels = (long)panels;
#pragma omp parallel for num_threads(threads) schedule(static) if (threads > 1)
    for (long i = 0; i < npanels; i++) {
        float *panel = scratch + (size_t)PYD_THREAD_ID() * per_thread;
        const size_t first = (size_t)i * PYD_IM2COL_PANEL_PIXELS;
        const size_t count =
            pixels - first < PYD_IM2COL_PANEL_PIXELS ? pixels - first : PYD_IM2COL_PANEL_PIXELS;
        im2col_panel(s, input, first, count, panel);
        gemm(count, (size_t)s->out_channels, k, panel, k, packed, bias,
             output + first * (size_t)s->out_stride, (size_t)s->out_stride, s->activation, s->alpha);
    }
}

void pyd_conv3x3_im2col(const pyd_conv3x3_shape *shape, const float *input, const float *packed,
                        const float *bias, float *output, float *scratch, int32_t threads) {
    pyd_conv3x3_im2col_gemm(shape, input, packed, bias, output, scratch, threads,
                            pyd_f32_gemm__scalar);
}
