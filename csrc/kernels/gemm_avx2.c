/* AVX2 + FMA GEMM micro-kernel, 6 pixels x 16 channels: 12 ymm accumulators, two weight vectors
 * and one broadcast per step of k (15 of the 16 registers). Compiled with -mavx2 -mfma alone. */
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
