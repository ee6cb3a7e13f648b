/* AVX-512F row kernels of the 3x3 convolution (conv3x3_im2col.c), for layers of at most 16
 * output channels (conv1a and conv1b). There the GEMM micro-kernel broadcasts one patch value
 * per multiply-add (B's rows are one vector), and the broadcasts bound it at about half the
 * multiply-add peak (28x16: 3.4-3.9 G vector FMAs a second on a Zen 5, where 14x32 ran 6.1).
 * But the patches of neighbouring pixels share their input columns: a value enters three
 * pixels' sums at stride 1 (two or one at stride 2), once for each horizontal tap. A row kernel
 * broadcasts each value once and multiplies it by the three taps' weight rows: 0.36 broadcasts
 * a multiply-add at stride 1, 0.68 at stride 2, and ran 1.6-1.8x the GEMM's speed on conv1b's
 * and conv1a's shapes there.
 * The kernels read the three input rows of their pixels where they are (kernels.h), so that the
 * first layer's 3-float pixels are not first copied into a column stack, one small copy each
 * (that copy took 40% of conv1a's time on a Zen 5).
 * Each output pixel sums in the order (ky, ci), then kx, in every tile and variant, so that the
 * results do not depend on how rows are cut into tasks (they differ from the GEMM's order by
 * rounding). The channel count and the stride are constants of each kernel, so that the rows
 * are read at constant offsets (the GEMM's 28 row pointers, a runtime stride apart, spilled to
 * the stack). */
#include <immintrin.h>

#include "kernels.h"

static inline __m512 leaky(__m512 x, __m512 alpha) {
    return _mm512_max_ps(x, _mm512_mul_ps(x, alpha));
}

/* Mask of the first n of 16 lanes. */
static inline __mmask16 lanes(size_t n) {
    return n >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << n) - 1u);
}

#define MR 24

/* Pixels [0, rows) of a tile (rows a constant where it is inlined; n <= rows of them stored):
 * pixel p's patch is columns p * stride .. p * stride + 2 of the three input rows in[0..2],
 * `cin` floats a column, and b is the layer's packed weights, row (kx * 3 + ky) * cin + ci of 16
 * floats. Every row must hold the columns of all `rows` pixels. */
static inline __attribute__((always_inline)) void
tile_rows(size_t rows, size_t cin, size_t stride, size_t n, size_t nr, const float *const *in,
          const float *b, const float *bias, float *c, size_t ldc, int32_t activation,
          float alpha) {
    __m512 acc[MR];
    const __m512 initial = _mm512_load_ps(bias);
    const size_t width = 3 * cin; /* weight rows from one tap kx to the next */
    /* Unrolled whole (GCC peels at most 16 iterations by itself), so that acc stays in
     * registers: 24 accumulators, three weight rows and the broadcast. */
#pragma GCC unroll 24
    for (size_t i = 0; i < rows; i++) {
        acc[i] = initial;
    }
    const size_t columns = (rows - 1) * stride + 3;
    for (size_t ky = 0; ky < 3; ky++) {
        const float *row = in[ky];
        for (size_t ci = 0; ci < cin; ci++) {
            const size_t j = ky * cin + ci;
            const __m512 w0 = _mm512_load_ps(b + j * 16);
            const __m512 w1 = _mm512_load_ps(b + (width + j) * 16);
            const __m512 w2 = _mm512_load_ps(b + (2 * width + j) * 16);
#pragma GCC unroll 64
            for (size_t ix = 0; ix < columns; ix++) {
                const __m512 x = _mm512_set1_ps(row[ix * cin + ci]);
                /* column ix is tap kx of pixel (ix - kx) / stride where that divides */
                if (ix % stride == 0 && ix / stride < rows) {
                    acc[ix / stride] = _mm512_fmadd_ps(x, w0, acc[ix / stride]);
                }
                if (ix >= 1 && (ix - 1) % stride == 0 && (ix - 1) / stride < rows) {
                    acc[(ix - 1) / stride] = _mm512_fmadd_ps(x, w1, acc[(ix - 1) / stride]);
                }
                if (ix >= 2 && (ix - 2) % stride == 0 && (ix - 2) / stride < rows) {
                    acc[(ix - 2) / stride] = _mm512_fmadd_ps(x, w2, acc[(ix - 2) / stride]);
                }
            }
        }
    }
    const __m512 va = _mm512_set1_ps(alpha);
    const int act = activation == PYD_ACTIVATION_LEAKY_RELU;
    const __mmask16 mask = lanes(nr);
#pragma GCC unroll 24
    for (size_t i = 0; i < rows; i++) {
        if (i < n) {
            _mm512_mask_storeu_ps(c + i * ldc, mask, act ? leaky(acc[i], va) : acc[i]);
        }
    }
}

/* n pixels (1..MR), rounded up to four for the variant: a tile of one row alone would be bound
 * by the multiply-add latency. */
#define DEFINE_ROWS(NAME, CIN, STRIDE)                                                            \
    void NAME(size_t n, size_t nr, const float *const *in, const float *b, const float *bias,     \
              float *c, size_t ldc, int32_t activation, float alpha) {                            \
        switch ((n + 3) / 4) {                                                                    \
        case 0: /* fall through: nothing is stored */                                             \
        case 1: tile_rows(4, CIN, STRIDE, n, nr, in, b, bias, c, ldc, activation, alpha);         \
            break;                                                                                \
        case 2: tile_rows(8, CIN, STRIDE, n, nr, in, b, bias, c, ldc, activation, alpha);         \
            break;                                                                                \
        case 3: tile_rows(12, CIN, STRIDE, n, nr, in, b, bias, c, ldc, activation, alpha);        \
            break;                                                                                \
        case 4: tile_rows(16, CIN, STRIDE, n, nr, in, b, bias, c, ldc, activation, alpha);        \
            break;                                                                                \
        case 5: tile_rows(20, CIN, STRIDE, n, nr, in, b, bias, c, ldc, activation, alpha);        \
            break;                                                                                \
        default:                                                                                  \
            tile_rows(24, CIN, STRIDE, n, nr, in, b, bias, c, ldc, activation, alpha);            \
            break;                                                                                \
        }                                                                                         \
    }

DEFINE_ROWS(pyd_f32_conv3x3_rows_c3s2_24x16__avx512, 3, 2)
DEFINE_ROWS(pyd_f32_conv3x3_rows_c3s1_24x16__avx512, 3, 1)
DEFINE_ROWS(pyd_f32_conv3x3_rows_c16s1_24x16__avx512, 16, 1)
DEFINE_ROWS(pyd_f32_conv3x3_rows_c16s2_24x16__avx512, 16, 2)
