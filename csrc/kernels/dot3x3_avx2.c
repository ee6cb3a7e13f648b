/* The AVX2 + FMA row function of the 3x3 convolution to one channel (kernels.h: pyd_dot3x3_fn):
 * eight pixels at a time, one accumulator of 8 lanes each, so that a weight vector loaded once
 * serves eight FMAs, and the eight chains of FMAs hide each other's latency; the eight sums are
 * reduced together. A tail of 3 * cin past a multiple of 8 is summed one float at a time.
 * Compiled with -mavx2 -mfma alone. */
#include <immintrin.h>

#include "dot3x3_x86.h"
#include "kernels.h"

static inline float sum8(__m256 v) {
    __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    s = _mm_add_ss(s, _mm_movehdup_ps(s));
    return _mm_cvtss_f32(s);
}

void pyd_dot3x3__avx2(const float *const *rows, const float *const *weights, size_t nrows,
                      size_t cin, size_t n, float bias, float *out, size_t out_stride) {
    const size_t span = 3 * cin, vec = span / 8 * 8;
    size_t p = 0;
    for (; p + 8 <= n; p += 8) {
        __m256 acc[8];
        float tail[8] = {0};
        for (int i = 0; i < 8; i++) {
            acc[i] = _mm256_setzero_ps();
        }
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < vec; k += 8) {
                const __m256 wv = _mm256_loadu_ps(w + k);
                for (int i = 0; i < 8; i++) {
                    acc[i] = _mm256_fmadd_ps(_mm256_loadu_ps(x + (size_t)i * cin + k), wv, acc[i]);
                }
            }
            for (size_t k = vec; k < span; k++) {
                for (int i = 0; i < 8; i++) {
                    tail[i] += x[(size_t)i * cin + k] * w[k];
                }
            }
        }
        const __m256 sums = _mm256_add_ps(
            _mm256_add_ps(pyd_dot3x3_reduce8(acc), _mm256_loadu_ps(tail)), _mm256_set1_ps(bias));
        pyd_dot3x3_store8(out + p * out_stride, out_stride, sums);
    }
    for (; p < n; p++) {
        __m256 acc = _mm256_setzero_ps();
        float tail = 0.0f;
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < vec; k += 8) {
                acc = _mm256_fmadd_ps(_mm256_loadu_ps(x + k), _mm256_loadu_ps(w + k), acc);
            }
            for (size_t k = vec; k < span; k++) {
                tail += x[k] * w[k];
            }
        }
        out[p * out_stride] = sum8(acc) + tail + bias;
    }
}
