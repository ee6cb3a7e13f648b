/* Portable reference GEMM micro-kernel: the fallback on every CPU and the oracle for the ISA
 * variants. Plain C on fixed-size arrays, which compilers keep in vector registers. */
#include "kernels.h"

#define MR 8
#define NR 8

void pyd_f32_gemm_ukernel_8x8__scalar(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                       const float *b, const float *bias, float *c, size_t ldc,
                                       int32_t activation, float alpha) {
    float acc[MR][NR];
    for (size_t i = 0; i < MR; i++) {
        for (size_t j = 0; j < NR; j++) {
            acc[i][j] = bias[j];
        }
    }
    for (size_t p = 0; p < k; p++) {
        const float *brow = b + p * NR;
        for (size_t i = 0; i < MR; i++) {
            const float av = a[i * lda + p];
            for (size_t j = 0; j < NR; j++) {
                acc[i][j] += av * brow[j];
            }
        }
    }
    const size_t rows = mr < MR ? mr : MR, cols = nr < NR ? nr : NR;
    for (size_t i = 0; i < rows; i++) {
        for (size_t j = 0; j < cols; j++) {
            const float v = acc[i][j];
            c[i * ldc + j] = activation == PYD_ACTIVATION_LEAKY_RELU && v < 0.0f ? v * alpha : v;
        }
    }
}
