/* Portable reference GEMM: the fallback on every CPU and the oracle for the ISA variants. */
#include "kernels.h"

void pyd_f32_gemm__scalar(size_t m, size_t n, size_t k, const float *a, size_t lda,
                          const float *b, const float *bias, float *c, size_t ldc,
                          int32_t activation, float alpha) {
    for (size_t i = 0; i < m; i++) {
        const float *arow = a + i * lda;
        float *crow = c + i * ldc;
        for (size_t j = 0; j < n; j++) {
            crow[j] = bias[j];
        }
        /* k outer, n inner: the inner loop runs over contiguous B and C, which compilers vectorise. */
        for (size_t p = 0; p < k; p++) {
            const float av = arow[p];
            const float *brow = b + p * n;
            for (size_t j = 0; j < n; j++) {
                crow[j] += av * brow[j];
            }
        }
        if (activation == PYD_ACTIVATION_LEAKY_RELU) {
            for (size_t j = 0; j < n; j++) {
                const float v = crow[j];
                crow[j] = v > 0.0f ? v : v * alpha;
            }
        }
    }
}
