/* The AVX-512F row function of the 3x3 convolution to one channel (kernels.h: pyd_dot3x3_fn):
 * eight pixels at a time, one accumulator of 16 lanes each, so that a weight vector loaded once
 * serves eight FMAs. The loads bound this function (one input vector a multiply-add): 16 lanes
 * a load halve them against the AVX2 one, whose 8-lane loads made the level-1 head's layer
 * (32 channels, 128x256) take 0.37 ms on one Zen 5 core. A tail of 3 * cin past a multiple of
 * 16 is read with masked loads (zeros past it), and the eight sums are reduced together.
 * Compiled with -mavx512f (and FMA) alone. */
#include <immintrin.h>

#include "dot3x3_x86.h"
#include "kernels.h"

/* The sixteen lanes of a[i] summed, for i < 8, as the eight lanes of one vector. */
static inline __m256 reduce8(const __m512 a[8]) {
    __m256 h[8];
    for (int i = 0; i < 8; i++) {
        h[i] = _mm256_add_ps(_mm512_castps512_ps256(a[i]),
                             _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(a[i]), 1)));
    }
    return pyd_dot3x3_reduce8(h);
}

void pyd_dot3x3__avx512(const float *const *rows, const float *const *weights, size_t nrows,
                        size_t cin, size_t n, float bias, float *out, size_t out_stride) {
    const size_t span = 3 * cin, vec = span / 16 * 16, rest = span - vec;
    const __mmask16 tail = (__mmask16)((1u << rest) - 1u);
    size_t p = 0;
    for (; p + 8 <= n; p += 8) {
        __m512 acc[8];
        for (int i = 0; i < 8; i++) {
            acc[i] = _mm512_setzero_ps();
        }
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < vec; k += 16) {
                const __m512 wv = _mm512_loadu_ps(w + k);
                for (int i = 0; i < 8; i++) {
                    acc[i] = _mm512_fmadd_ps(_mm512_loadu_ps(x + (size_t)i * cin + k), wv, acc[i]);
                }
            }
            if (rest > 0) {
                const __m512 wv = _mm512_maskz_loadu_ps(tail, w + vec);
                for (int i = 0; i < 8; i++) {
                    const __m512 xv = _mm512_maskz_loadu_ps(tail, x + (size_t)i * cin + vec);
                    acc[i] = _mm512_fmadd_ps(xv, wv, acc[i]);
                }
            }
        }
        pyd_dot3x3_store8(out + p * out_stride, out_stride,
                          _mm256_add_ps(reduce8(acc), _mm256_set1_ps(bias)));
    }
    for (; p < n; p++) {
        __m512 acc = _mm512_setzero_ps();
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < vec; k += 16) {
                acc = _mm512_fmadd_ps(_mm512_loadu_ps(x + k), _mm512_loadu_ps(w + k), acc);
            }
            if (rest > 0) {
                acc = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(tail, x + vec),
                                      _mm512_maskz_loadu_ps(tail, w + vec), acc);
            }
        }
        out[p * out_stride] = _mm512_reduce_add_ps(acc) + bias;
    }
}
