/* AVX2 + FMA GEMM micro-kernels. 6 pixels x 16 channels: 12 ymm accumulators, two weight vectors
 * and one broadcast per step of k (15 of the 16 registers). 12 pixels x 8 channels, for layers of
 * at most 8 output channels (each decoder's last), which 6x16 would pad to 16: 12 accumulators,
 * one weight vector and one broadcast. Compiled with -mavx2 -mfma alone. */
#include <immintrin.h>

#include "kernels.h"

/* The lanes below nr (0..8) of a row of eight, for a masked store. */
static inline __m256i lanes_below(size_t nr) {
    return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)nr),
                              _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

#define PYD_ROW6(X) X(0) X(1) X(2) X(3) X(4) X(5)

/* The first `rows` rows of a tile, a constant where the kernel below inlines it, so that a tail
 * tile of mr < 6 pixels does mr pixels' multiply-adds, not 6 (the AVX-512 kernels do the same).
 * Rows past mr are not read. */
static inline __attribute__((always_inline)) void
tile_6x16(size_t rows, size_t mr, size_t nr, size_t k, const float *a, size_t lda, const float *b,
          const float *bias, float *c, size_t ldc, int32_t activation, float alpha) {
    const __m256 bias0 = _mm256_load_ps(bias), bias1 = _mm256_load_ps(bias + 8);
#define PYD_DECLARE(i)                                                                            \
    const float *a##i = (i) < mr ? a + (i) * lda : a;                                             \
    __m256 c##i##0 = bias0, c##i##1 = bias1;
    PYD_ROW6(PYD_DECLARE)
#undef PYD_DECLARE
    for (size_t p = 0; p < k; p++) {
        const __m256 b0 = _mm256_load_ps(b), b1 = _mm256_load_ps(b + 8);
        b += 16;
#define PYD_FMA(i)                                                                                \
    if ((i) < rows) {                                                                             \
        const __m256 av = _mm256_broadcast_ss(a##i + p);                                          \
        c##i##0 = _mm256_fmadd_ps(av, b0, c##i##0);                                               \
        c##i##1 = _mm256_fmadd_ps(av, b1, c##i##1);                                               \
    }
        PYD_ROW6(PYD_FMA)
#undef PYD_FMA
    }
    /* Stored row by row from the accumulators: an array of them went through the stack, 12
     * spills and reloads a call, and a call at k = 24 (the level-1 decoder's first Winograd
     * layer) took 1.10-1.13x its time now on a Zen 3. */
    const __m256 va = _mm256_set1_ps(alpha);
    const int act = activation == PYD_ACTIVATION_LEAKY_RELU;
    const __m256i m0 = lanes_below(nr < 8 ? nr : 8), m1 = lanes_below(nr > 8 ? nr - 8 : 0);
#define PYD_STORE(i)                                                                              \
    if ((i) < rows && (i) < mr) {                                                                 \
        if (act) { /* max(x, alpha x) is leaky ReLU for 0 <= alpha <= 1 (the loader checks) */   \
            c##i##0 = _mm256_max_ps(c##i##0, _mm256_mul_ps(c##i##0, va));                        \
            c##i##1 = _mm256_max_ps(c##i##1, _mm256_mul_ps(c##i##1, va));                        \
        }                                                                                         \
        if (nr >= 16) {                                                                           \
            _mm256_storeu_ps(c + (i) * ldc, c##i##0);                                             \
            _mm256_storeu_ps(c + (i) * ldc + 8, c##i##1);                                         \
        } else {                                                                                  \
            _mm256_maskstore_ps(c + (i) * ldc, m0, c##i##0);                                      \
            _mm256_maskstore_ps(c + (i) * ldc + 8, m1, c##i##1);                                  \
        }                                                                                         \
    }
    PYD_ROW6(PYD_STORE)
#undef PYD_STORE
}
#undef PYD_ROW6

void pyd_f32_gemm_ukernel_6x16__avx2(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                     const float *b, const float *bias, float *c, size_t ldc,
                                     int32_t activation, float alpha) {
#define PYD_TILE(r) tile_6x16(r, mr, nr, k, a, lda, b, bias, c, ldc, activation, alpha)
    switch (mr) {
    case 0: /* fall through: nothing is stored */
    case 1: PYD_TILE(1); break;
    case 2: PYD_TILE(2); break;
    case 3: PYD_TILE(3); break;
    case 4: PYD_TILE(4); break;
    case 5: PYD_TILE(5); break;
    default: PYD_TILE(6); break;
    }
#undef PYD_TILE
}

#define PYD_ROW12(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11)

static inline __attribute__((always_inline)) void
tile_12x8(size_t rows, size_t mr, size_t nr, size_t k, const float *a, size_t lda, const float *b,
          const float *bias, float *c, size_t ldc, int32_t activation, float alpha) {
    const __m256 initial = _mm256_load_ps(bias);
#define PYD_DECLARE(i)                                                                            \
    const float *a##i = (i) < mr ? a + (i) * lda : a;                                             \
    __m256 c##i = initial;
    PYD_ROW12(PYD_DECLARE)
#undef PYD_DECLARE
    for (size_t p = 0; p < k; p++) {
        const __m256 b0 = _mm256_load_ps(b);
        b += 8;
#define PYD_FMA(i)                                                                                \
    if ((i) < rows) {                                                                             \
        c##i = _mm256_fmadd_ps(_mm256_broadcast_ss(a##i + p), b0, c##i);                          \
    }
        PYD_ROW12(PYD_FMA)
#undef PYD_FMA
    }
    const __m256 va = _mm256_set1_ps(alpha); /* max(x, alpha x), as above */
    const int act = activation == PYD_ACTIVATION_LEAKY_RELU;
    const __m256i mask = lanes_below(nr < 8 ? nr : 8);
#define PYD_STORE(i)                                                                              \
    if ((i) < rows && (i) < mr) {                                                                 \
        if (act) {                                                                                \
            c##i = _mm256_max_ps(c##i, _mm256_mul_ps(c##i, va));                                  \
        }                                                                                         \
        if (nr >= 8) {                                                                            \
            _mm256_storeu_ps(c + (i) * ldc, c##i);                                                \
        } else {                                                                                  \
            _mm256_maskstore_ps(c + (i) * ldc, mask, c##i);                                       \
        }                                                                                         \
    }
    PYD_ROW12(PYD_STORE)
#undef PYD_STORE
}

void pyd_f32_gemm_ukernel_12x8__avx2(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                     const float *b, const float *bias, float *c, size_t ldc,
                                     int32_t activation, float alpha) {
#define PYD_TILE(r) tile_12x8(r, mr, nr, k, a, lda, b, bias, c, ldc, activation, alpha)
    switch ((mr + 1) / 2) { /* in pairs: one row alone is bound by the multiply-add latency */
    case 0: /* fall through: nothing is stored */
    case 1: PYD_TILE(2); break;
    case 2: PYD_TILE(4); break;
    case 3: PYD_TILE(6); break;
    case 4: PYD_TILE(8); break;
    case 5: PYD_TILE(10); break;
    default: PYD_TILE(12); break;
    }
#undef PYD_TILE
}
#undef PYD_ROW12
