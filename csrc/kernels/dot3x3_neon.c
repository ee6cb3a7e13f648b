/* The NEON row function of the 3x3 convolution to one channel (kernels.h: pyd_dot3x3_fn), as
 * the AVX2 one with 4 lanes: eight pixels at a time, one accumulator each, a weight vector
 * loaded once for eight FMAs; a tail of 3 * cin past a multiple of 4 one float at a time. */
#include <arm_neon.h>

#include "kernels.h"

void pyd_dot3x3__neon(const float *const *rows, const float *const *weights, size_t nrows,
                      size_t cin, size_t n, float bias, float *out, size_t out_stride) {
    const size_t span = 3 * cin, vec = span / 4 * 4;
    size_t p = 0;
    for (; p + 8 <= n; p += 8) {
        float32x4_t acc[8];
        float tail[8] = {0};
        for (int i = 0; i < 8; i++) {
            acc[i] = vdupq_n_f32(0.0f);
        }
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < vec; k += 4) {
                const float32x4_t wv = vld1q_f32(w + k);
                for (int i = 0; i < 8; i++) {
                    acc[i] = vfmaq_f32(acc[i], vld1q_f32(x + (size_t)i * cin + k), wv);
                }
            }
            for (size_t k = vec; k < span; k++) {
                for (int i = 0; i < 8; i++) {
                    tail[i] += x[(size_t)i * cin + k] * w[k];
                }
            }
        }
        for (int i = 0; i < 8; i++) {
            out[(p + (size_t)i) * out_stride] = vaddvq_f32(acc[i]) + tail[i] + bias;
        }
    }
    for (; p < n; p++) {
        float32x4_t acc = vdupq_n_f32(0.0f);
        float tail = 0.0f;
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < vec; k += 4) {
                acc = vfmaq_f32(acc, vld1q_f32(x + k), vld1q_f32(w + k));
            }
            for (size_t k = vec; k < span; k++) {
                tail += x[k] * w[k];
            }
        }
        out[p * out_stride] = vaddvq_f32(acc) + tail + bias;
    }
}
