/* AVX-512F GEMM micro-kernels. Compiled with -mavx512f (and FMA) alone, called only when the CPU
 * and the OS support AVX-512 state (dispatch.c).
 *  14x32: 28 zmm accumulators, 2 weight vectors and 14 broadcasts per step of k, the tile that
 *         measured 90% of peak here (../shared/notes/conv3x3.md).
 *  28x16: for layers of 16 or fewer output channels (8 and 16 in PyD-Net). */
#include <immintrin.h>

#include "kernels.h"

static inline __m512 leaky(__m512 x, __m512 alpha) { return _mm512_max_ps(x, _mm512_mul_ps(x, alpha)); }

/* Mask of the first n of 16 lanes. */
static inline __mmask16 lanes(size_t n) {
    return n >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << n) - 1u);
}

/* Packed weights (B) are read once per call from L2, and the hardware prefetcher alone left the
 * Winograd GEMMs stalled on them: each step fetches the lines 512 bytes ahead (measured against
 * 256, 768, 1024 and 2048 bytes on the decoder's layers). */
#define PREFETCH_FLOATS 128
#define ROWS14(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11) X(12) X(13)

/* The first `rows` rows of a tile, a constant where the kernel below inlines it, so that a tail
 * tile of mr < 14 pixels does the multiply-adds of mr rounded up to even, not of 14: a row of
 * 128 pixels ends in a tile of 2, a Winograd GEMM of 32 tiles (16x32 maps) in one of 4. Rows
 * from mr to `rows` repeat row 0 and are not stored; rows past mr are not read. One thread,
 * level 3, on a Zen 5: conv4b and the level-4 decoder 0.90-0.92x, conv6a-b and level 6
 * 0.82-0.86x, the whole pass 0.95x. */
static inline __attribute__((always_inline)) void
tile_14x32(size_t rows, size_t mr, size_t nr, size_t k, const float *a, size_t lda,
           const float *b, const float *bias, float *c, size_t ldc, int32_t activation,
           float alpha) {
    const __m512 bias0 = _mm512_load_ps(bias), bias1 = _mm512_load_ps(bias + 16);
#define DECLARE(i)                                                                                \
    __m512 c##i##0 = bias0, c##i##1 = bias1;                                                      \
    const float *a##i = (i) < mr ? a + (i) * lda : a;
    ROWS14(DECLARE)
#undef DECLARE
    for (size_t p = 0; p < k; p++) {
        const __m512 b0 = _mm512_load_ps(b), b1 = _mm512_load_ps(b + 16);
        _mm_prefetch((const char *)(b + PREFETCH_FLOATS), _MM_HINT_T0);
        _mm_prefetch((const char *)(b + PREFETCH_FLOATS + 16), _MM_HINT_T0);
        b += 32;
#define STEP(i)                                                                                   \
    if ((i) < rows) {                                                                             \
        const __m512 av = _mm512_set1_ps(a##i[p]);                                                \
        c##i##0 = _mm512_fmadd_ps(av, b0, c##i##0);                                               \
        c##i##1 = _mm512_fmadd_ps(av, b1, c##i##1);                                               \
    }
        ROWS14(STEP)
#undef STEP
    }
    const __m512 va = _mm512_set1_ps(alpha);
    const int act = activation == PYD_ACTIVATION_LEAKY_RELU;
    const __mmask16 m0 = lanes(nr), m1 = nr > 16 ? lanes(nr - 16) : 0;
#define STORE(i)                                                                                  \
    if ((i) < mr) {                                                                               \
        if (act) {                                                                                \
            c##i##0 = leaky(c##i##0, va);                                                         \
            c##i##1 = leaky(c##i##1, va);                                                         \
        }                                                                                         \
        _mm512_mask_storeu_ps(c + (i) * ldc, m0, c##i##0);                                        \
        _mm512_mask_storeu_ps(c + (i) * ldc + 16, m1, c##i##1);                                   \
    }
    ROWS14(STORE)
#undef STORE
}

void pyd_f32_gemm_ukernel_14x32__avx512(size_t mr, size_t nr, size_t k, const float *a,
                                        size_t lda, const float *b, const float *bias, float *c,
                                        size_t ldc, int32_t activation, float alpha) {
#define TILE(r) tile_14x32(r, mr, nr, k, a, lda, b, bias, c, ldc, activation, alpha)
    switch ((mr + 1) / 2) {
    case 0: /* fall through: nothing is stored */
    case 1: TILE(2); break;
    case 2: TILE(4); break;
    case 3: TILE(6); break;
    case 4: TILE(8); break;
    case 5: TILE(10); break;
    case 6: TILE(12); break;
    default: TILE(14); break;
    }
#undef TILE
}

#define ROWS28(X)                                                                                 \
    X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11) X(12) X(13) X(14) X(15) X(16)   \
    X(17) X(18) X(19) X(20) X(21) X(22) X(23) X(24) X(25) X(26) X(27)

static inline __attribute__((always_inline)) void
tile_28x16(size_t rows, size_t mr, size_t nr, size_t k, const float *a, size_t lda,
           const float *b, const float *bias, float *c, size_t ldc, int32_t activation,
           float alpha) {
    const __m512 bias0 = _mm512_load_ps(bias);
#define DECLARE(i)                                                                                \
    __m512 c##i = bias0;                                                                          \
    const float *a##i = (i) < mr ? a + (i) * lda : a;
    ROWS28(DECLARE)
#undef DECLARE
    for (size_t p = 0; p < k; p++) {
        const __m512 b0 = _mm512_load_ps(b);
        _mm_prefetch((const char *)(b + PREFETCH_FLOATS), _MM_HINT_T0);
        b += 16;
#define STEP(i)                                                                                   \
    if ((i) < rows) {                                                                             \
        c##i = _mm512_fmadd_ps(_mm512_set1_ps(a##i[p]), b0, c##i);                                \
    }
        ROWS28(STEP)
#undef STEP
    }
    const __m512 va = _mm512_set1_ps(alpha);
    const int act = activation == PYD_ACTIVATION_LEAKY_RELU;
    const __mmask16 m0 = lanes(nr);
#define STORE(i)                                                                                  \
    if ((i) < mr) {                                                                               \
        _mm512_mask_storeu_ps(c + (i) * ldc, m0, act ? leaky(c##i, va) : c##i);                   \
    }
    ROWS28(STORE)
#undef STORE
}

void pyd_f32_gemm_ukernel_28x16__avx512(size_t mr, size_t nr, size_t k, const float *a,
                                        size_t lda, const float *b, const float *bias, float *c,
                                        size_t ldc, int32_t activation, float alpha) {
#define TILE(r) tile_28x16(r, mr, nr, k, a, lda, b, bias, c, ldc, activation, alpha)
    switch ((mr + 3) / 4) { /* in fours: one row alone is bound by the multiply-add latency */
    case 0: /* fall through: nothing is stored */
    case 1: TILE(4); break;
    case 2: TILE(8); break;
    case 3: TILE(12); break;
    case 4: TILE(16); break;
    case 5: TILE(20); break;
    case 6: TILE(24); break;
    default: TILE(28); break;
    }
#undef TILE
}
