/* 2x2 stride-2 transposed convolution: every input pixel owns a disjoint 2x2 output block, so it
 * is one small GEMM row per input pixel, [cin] x [cin][4 * cout]. */
#include "kernels.h"

void pyd_deconv2x2_pack_weights(int32_t in_channels, int32_t out_channels,
                                const float *weights_iohw, float *packed) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels;
    for (size_t ci = 0; ci < cin; ci++) {
        for (size_t co = 0; co < cout; co++) {
            for (size_t t = 0; t < 4; t++) {
                packed[ci * 4 * cout + t * cout + co] = weights_iohw[(ci * cout + co) * 4 + t];
            }
        }
    }
}

void pyd_deconv2x2s2(int32_t in_height, int32_t in_width, int32_t in_channels, int32_t in_stride,
                     const float *input, const float *packed, const float *bias,
                     int32_t out_channels, int32_t out_stride, float *output, int32_t activation,
                     float alpha, int32_t threads) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels;
    const size_t ow = 2 * (size_t)in_width;
    const long rows = in_height;
#pragma omp parallel for num_threads(threads) schedule(static) if (threads > 1)
    for (long y = 0; y < rows; y++) {
        for (size_t x = 0; x < (size_t)in_width; x++) {
            const float *src = input + ((size_t)y * (size_t)in_width + x) * (size_t)in_stride;
            for (size_t t = 0; t < 4; t++) {
                const size_t oy = 2 * (size_t)y + t / 2, ox = 2 * x + t % 2;
                float *dst = output + (oy * ow + ox) * (size_t)out_stride;
                for (size_t co = 0; co < cout; co++) {
                    dst[co] = bias[co];
                }
                for (size_t ci = 0; ci < cin; ci++) {
                    const float v = src[ci];
                    const float *w = packed + ci * 4 * cout + t * cout;
                    for (size_t co = 0; co < cout; co++) {
                        dst[co] += v * w[co];
                    }
                }
                if (activation == PYD_ACTIVATION_LEAKY_RELU) {
                    for (size_t co = 0; co < cout; co++) {
                        dst[co] = dst[co] > 0.0f ? dst[co] : dst[co] * alpha;
                    }
                }
            }
        }
    }
}
