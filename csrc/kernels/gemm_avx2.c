/* AVX2 + FMA GEMM micro-kernels. 6 pixels x 16 channels: 12 ymm accumulators, two weight vectors
 * and one broadcast per step of k (15 of the 16 registers). 12 pixels x 8 channels, for layers of
 * at most 8 output channels (each decoder's last), which 6x16 would pad to 16: 12 accumulators,
 * one weight vector and one broadcast. Compiled with -mavx2 -mfma alone. */
#include <immintrin.h>

#include "kernels.h"

void pyd_f32_gemm_ukernel_6x16__avx2(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                     const float *b, const float *bias, float *c, size_t ldc,
                                     int32_t activation, float alpha) {
    const float *a0 = a, *a1 = a + lda, *a2 = a + 2 * lda, *a3 = a + 3 * lda, *a4 = a + 4 * lda,
                *a5 = a + 5 * lda;
    __m256 c00 = _mm256_load_ps(bias), c01 = _mm256_load_ps(bias + 8);
    __m256 c10 = c00, c11 = c01, c20 = c00, c21 = c01, c30 = c00, c31 = c01, c40 = c00, c41 = c01,
           c50 = c00, c51 = c01;
    for (size_t p = 0; p < k; p++) {
        const __m256 b0 = _mm256_load_ps(b), b1 = _mm256_load_ps(b + 8);
        b += 16;
        __m256 av = _mm256_broadcast_ss(a0 + p);
        c00 = _mm256_fmadd_ps(av, b0, c00);
        c01 = _mm256_fmadd_ps(av, b1, c01);
        av = _mm256_broadcast_ss(a1 + p);
        c10 = _mm256_fmadd_ps(av, b0, c10);
        c11 = _mm256_fmadd_ps(av, b1, c11);
        av = _mm256_broadcast_ss(a2 + p);
        c20 = _mm256_fmadd_ps(av, b0, c20);
        c21 = _mm256_fmadd_ps(av, b1, c21);
        av = _mm256_broadcast_ss(a3 + p);
        c30 = _mm256_fmadd_ps(av, b0, c30);
        c31 = _mm256_fmadd_ps(av, b1, c31);
        av = _mm256_broadcast_ss(a4 + p);
        c40 = _mm256_fmadd_ps(av, b0, c40);
        c41 = _mm256_fmadd_ps(av, b1, c41);
        av = _mm256_broadcast_ss(a5 + p);
        c50 = _mm256_fmadd_ps(av, b0, c50);
        c51 = _mm256_fmadd_ps(av, b1, c51);
    }
    __m256 out[6][2] = {{c00, c01}, {c10, c11}, {c20, c21}, {c30, c31}, {c40, c41}, {c50, c51}};
    if (activation == PYD_ACTIVATION_LEAKY_RELU) {
        /* max(x, alpha x) is leaky ReLU for 0 <= alpha <= 1, which the loader guarantees. */
        const __m256 va = _mm256_set1_ps(alpha);
        for (int i = 0; i < 6; i++) {
            out[i][0] = _mm256_max_ps(out[i][0], _mm256_mul_ps(out[i][0], va));
            out[i][1] = _mm256_max_ps(out[i][1], _mm256_mul_ps(out[i][1], va));
        }
    }
    const size_t rows = mr < 6 ? mr : 6;
    if (nr >= 16) {
        for (size_t i = 0; i < rows; i++) {
            _mm256_storeu_ps(c + i * ldc, out[i][0]);
            _mm256_storeu_ps(c + i * ldc + 8, out[i][1]);
        }
    } else {
        float tile[16];
        for (size_t i = 0; i < rows; i++) {
            _mm256_storeu_ps(tile, out[i][0]);
            _mm256_storeu_ps(tile + 8, out[i][1]);
            for (size_t j = 0; j < nr; j++) {
                c[i * ldc + j] = tile[j];
            }
        }
    }
}

/* The lanes below nr (1..7) of a row, for a masked store. */
static __m256i lanes_below(size_t nr) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)nr), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

#define PYD_ROW12(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11)

void pyd_f32_gemm_ukernel_12x8__avx2(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                     const float *b, const float *bias, float *c, size_t ldc,
                                     int32_t activation, float alpha) {
    const __m256 initial = _mm256_load_ps(bias);
#define PYD_DECLARE(i)                                                                            \
    const float *a##i = a + (i) * lda;                                                            \
    __m256 c##i = initial;
    PYD_ROW12(PYD_DECLARE)
#undef PYD_DECLARE
    for (size_t p = 0; p < k; p++) {
        const __m256 b0 = _mm256_load_ps(b);
        b += 8;
#define PYD_FMA(i) c##i = _mm256_fmadd_ps(_mm256_broadcast_ss(a##i + p), b0, c##i);
        PYD_ROW12(PYD_FMA)
#undef PYD_FMA
    }
    __m256 out[12] = {c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11};
    if (activation == PYD_ACTIVATION_LEAKY_RELU) {
        const __m256 va = _mm256_set1_ps(alpha); /* max(x, alpha x), as above */
        for (int i = 0; i < 12; i++) {
            out[i] = _mm256_max_ps(out[i], _mm256_mul_ps(out[i], va));
        }
    }
    const size_t rows = mr < 12 ? mr : 12;
    if (nr >= 8) {
        for (size_t i = 0; i < rows; i++) {
            _mm256_storeu_ps(c + i * ldc, out[i]);
        }
    } else {
        const __m256i mask = lanes_below(nr);
        for (size_t i = 0; i < rows; i++) {
            _mm256_maskstore_ps(c + i * ldc, mask, out[i]);
        }
    }
}
#undef PYD_ROW12
