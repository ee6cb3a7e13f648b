/*
 * Winograd F(4x4, 3x3) and F(6x6, 3x3) input and output transforms (Lavin & Gray, CVPR 2016),
 * written once on a small vector layer that each including file defines for its ISA (VEC, VL
 * lanes, VLOAD, VSTORE, VADD, VSUB, VMULS, VFMAS, VZERO) and compiles with its own flags only.
 * Channels are the vector lanes (NHWC): one tile is transformed VL channels at a time, columns
 * first, then rows, with the matrices below factored by hand so that shared terms are computed
 * once.
 *
 * F(4,3), interpolation points 0, +-1, +-2, inf:
 *   B^T = [4 0 -5 0 1 0; 0 -4 -4 1 1 0; 0 4 -4 -1 1 0; 0 -2 -1 2 1 0; 0 2 -1 -2 1 0; 0 4 0 -5 0 1]
 *   A^T = [1 1 1 1 1 0; 0 1 -1 2 -2 0; 0 1 1 4 4 0; 0 1 -1 8 -8 1]
 * F(6,3), points 0, +-1, +-2, +-1/2, inf:
 *   B^T = [1 0 -21/4 0 21/4 0 -1 0; 0 1 1 -17/4 -17/4 1 1 0; 0 -1 1 17/4 -17/4 -1 1 0;
 *          0 1/2 1/4 -5/2 -5/4 2 1 0; 0 -1/2 1/4 5/2 -5/4 -2 1 0; 0 2 4 -5/2 -5 1/2 1 0;
 *          0 -2 4 5/2 -5 -1/2 1 0; 0 -1 0 21/4 0 -21/4 0 1]
 *   A^T = [1 1 1 1 1 1 1 0; 0 1 -1 2 -2 1/2 -1/2 0; 0 1 1 4 4 1/4 1/4 0;
 *          0 1 -1 8 -8 1/8 -1/8 0; 0 1 1 16 16 1/16 1/16 0; 0 1 -1 32 -32 1/32 -1/32 1]
 * (The kernel transforms G are applied once at load, in double: conv3x3_winograd.c.)
 */
#include <string.h>

#include "kernels.h"

#define CAT_(a, b) a##__##b
#define CAT(a, b) CAT_(a, b)
#define NAME(name) CAT(name, PYD_WINO_SUFFIX)

/* w = B^T d for F(4,3): six inputs, six outputs. */
static inline void bt4_1d(const VEC d[6], VEC w[6]) {
    const VEC t1 = VFMAS(d[4], d[2], -4.0f), t2 = VFMAS(d[3], d[1], -4.0f);
    const VEC t3 = VSUB(d[4], d[2]), t4 = VMULS(VSUB(d[3], d[1]), 2.0f);
    w[0] = VADD(VFMAS(d[4], d[2], -5.0f), VMULS(d[0], 4.0f));
    w[1] = VADD(t1, t2);
    w[2] = VSUB(t1, t2);
    w[3] = VADD(t3, t4);
    w[4] = VSUB(t3, t4);
    w[5] = VADD(VFMAS(d[5], d[3], -5.0f), VMULS(d[1], 4.0f));
}

/* y = A^T m for F(4,3): six inputs, four outputs. */
static inline void at4_1d(const VEC m[6], VEC y[4]) {
    const VEC a1 = VADD(m[1], m[2]), a2 = VSUB(m[1], m[2]);
    const VEC b1 = VADD(m[3], m[4]), b2 = VSUB(m[3], m[4]);
    y[0] = VADD(VADD(m[0], a1), b1);
    y[1] = VFMAS(a2, b2, 2.0f);
    y[2] = VFMAS(a1, b1, 4.0f);
    y[3] = VADD(VFMAS(a2, b2, 8.0f), m[5]);
}

/* w = B^T d for F(6,3): eight inputs, eight outputs. */
static inline void bt6_1d(const VEC d[8], VEC w[8]) {
    const VEC t1 = VFMAS(VADD(d[2], d[6]), d[4], -4.25f);
    const VEC t2 = VFMAS(VADD(d[1], d[5]), d[3], -4.25f);
    const VEC t3 = VFMAS(VFMAS(d[6], d[2], 0.25f), d[4], -1.25f);
    const VEC t4 = VFMAS(VFMAS(VMULS(d[1], 0.5f), d[3], -2.5f), d[5], 2.0f);
    const VEC t5 = VFMAS(VFMAS(d[6], d[2], 4.0f), d[4], -5.0f);
    const VEC t6 = VFMAS(VFMAS(VMULS(d[1], 2.0f), d[3], -2.5f), d[5], 0.5f);
    w[0] = VFMAS(VSUB(d[0], d[6]), VSUB(d[4], d[2]), 5.25f);
    w[1] = VADD(t1, t2);
    w[2] = VSUB(t1, t2);
    w[3] = VADD(t3, t4);
    w[4] = VSUB(t3, t4);
    w[5] = VADD(t5, t6);
    w[6] = VSUB(t5, t6);
    w[7] = VFMAS(VSUB(d[7], d[1]), VSUB(d[3], d[5]), 5.25f);
}

/* y = A^T m for F(6,3): eight inputs, six outputs. */
static inline void at6_1d(const VEC m[8], VEC y[6]) {
    const VEC a1 = VADD(m[1], m[2]), a2 = VSUB(m[1], m[2]);
    const VEC b1 = VADD(m[3], m[4]), b2 = VSUB(m[3], m[4]);
    const VEC c1 = VADD(m[5], m[6]), c2 = VSUB(m[5], m[6]);
    y[0] = VADD(VADD(VADD(m[0], a1), b1), c1);
    y[1] = VFMAS(VFMAS(a2, b2, 2.0f), c2, 0.5f);
    y[2] = VFMAS(VFMAS(a1, b1, 4.0f), c1, 0.25f);
    y[3] = VFMAS(VFMAS(a2, b2, 8.0f), c2, 0.125f);
    y[4] = VFMAS(VFMAS(a1, b1, 16.0f), c1, 0.0625f);
    y[5] = VADD(VFMAS(VFMAS(a2, b2, 32.0f), c2, 0.03125f), m[7]);
}

/* VL floats from p, the first n of them (the rest zero); an ISA with masked moves defines
 * VLOAD_N and VSTORE_N, which touch only those n floats, instead of going through a copy. */
static inline VEC load_n(const float *p, size_t n) {
    if (n == VL) {
        return VLOAD(p);
    }
#ifdef VLOAD_N
    return VLOAD_N(p, n);
#else
    float tmp[VL] = {0};
    memcpy(tmp, p, n * sizeof(float));
    return VLOAD(tmp);
#endif
}

static inline void store_n(float *p, VEC v, size_t n) {
    if (n == VL) {
        VSTORE(p, v);
        return;
    }
#ifdef VSTORE_N
    VSTORE_N(p, v, n);
#else
    float tmp[VL];
    VSTORE(tmp, v);
    memcpy(p, tmp, n * sizeof(float));
#endif
}

/* Input transform of tiles [first, first + count) into v, tile-major: tile t's alpha^2
 * frequencies of cin floats from v + t * ld; tiles up to `rows` get zeros so that whole
 * micro-kernel tiles read defined values. */
#define DEFINE_INPUT(M, A, BT1D)                                                                  \
    void NAME(pyd_wino##M##_input)(const pyd_conv3x3_shape *s, const float *input, size_t first,  \
                                   size_t count, size_t rows, size_t ld, int32_t tiles_x,         \
                                   float *v) {                                                    \
        const size_t cin = (size_t)s->in_channels;                                                \
        const size_t pixel = (size_t)s->in_stride, row = (size_t)s->in_width * pixel;             \
        for (size_t t = count; t < rows; t++) {                                                   \
            memset(v + t * ld, 0, (size_t)(A) * (A) * cin * sizeof(float));                       \
        }                                                                                         \
        for (size_t t = 0; t < count; t++) {                                                      \
            const int32_t tile = (int32_t)(first + t);                                            \
            const int32_t y0 = tile / tiles_x * (M) - s->pad_top;                                 \
            const int32_t x0 = tile % tiles_x * (M) - s->pad_left;                                \
            const int inside = y0 >= 0 && x0 >= 0 && y0 + (A) <= s->in_height &&                  \
                               x0 + (A) <= s->in_width;                                           \
            /* an offset, not a pointer: the tile's corner may lie outside the input */           \
            const ptrdiff_t base = (ptrdiff_t)y0 * (ptrdiff_t)row + (ptrdiff_t)x0 * (ptrdiff_t)pixel;\
            for (size_t c0 = 0; c0 < cin; c0 += VL) {                                             \
                const size_t n = cin - c0 < VL ? cin - c0 : VL;                                   \
                VEC tmp[A][A];                                                                    \
                for (int j = 0; j < (A); j++) { /* columns: w[.][j] = B^T d[.][j] */              \
                    VEC d[A], w[A];                                                               \
                    for (int i = 0; i < (A); i++) {                                               \
                        const int32_t iy = y0 + i, ix = x0 + j;                                   \
                        if (inside || (iy >= 0 && iy < s->in_height && ix >= 0 &&                 \
                                       ix < s->in_width)) {                                       \
                            d[i] = load_n(input + base + (ptrdiff_t)i * (ptrdiff_t)row +          \
                                              (ptrdiff_t)j * (ptrdiff_t)pixel + (ptrdiff_t)c0,    \
                                          n);                                                     \
                        } else {                                                                  \
                            d[i] = VZERO();                                                       \
                        }                                                                         \
                    }                                                                             \
                    BT1D(d, w);                                                                   \
                    for (int i = 0; i < (A); i++) tmp[i][j] = w[i];                               \
                }                                                                                 \
                for (int i = 0; i < (A); i++) { /* rows: v[i][.] = tmp[i][.] B */                 \
                    VEC w[A];                                                                     \
                    BT1D(tmp[i], w);                                                              \
                    for (int j = 0; j < (A); j++) {                                               \
                        store_n(v + t * ld + (size_t)(i * (A) + j) * cin + c0, w[j], n);          \
                    }                                                                             \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
    }

/* Output transform of m (tile-major: tile t's alpha^2 frequencies of ldm floats from m + t * ld,
 * columns past cout unwritten) for tiles [first, first + count): bias, activation, and a store
 * of the pixels inside the output. */
#define DEFINE_OUTPUT(M, A, AT1D)                                                                 \
    void NAME(pyd_wino##M##_output)(const pyd_conv3x3_shape *s, const float *m, size_t ldm,       \
                                    size_t ld, size_t first, size_t count, int32_t tiles_x,       \
                                    const float *bias, float *output) {                           \
        const size_t cout = (size_t)s->out_channels;                                              \
        const int leaky = s->activation == PYD_ACTIVATION_LEAKY_RELU;                             \
        for (size_t t = 0; t < count; t++) {                                                      \
            const int32_t tile = (int32_t)(first + t);                                            \
            const int32_t y0 = tile / tiles_x * (M), x0 = tile % tiles_x * (M);                   \
            const int32_t rows = s->out_height - y0 < (M) ? s->out_height - y0 : (M);             \
            const int32_t cols = s->out_width - x0 < (M) ? s->out_width - x0 : (M);               \
            for (size_t c0 = 0; c0 < cout; c0 += VL) {                                            \
                const size_t n = cout - c0 < VL ? cout - c0 : VL;                                 \
                VEC tmp[M][A];                                                                    \
                for (int j = 0; j < (A); j++) { /* columns */                                     \
                    VEC x[A], y[M];                                                               \
                    for (int i = 0; i < (A); i++) { /* lanes past cout were never written */   \
                        x[i] = load_n(m + t * ld + (size_t)(i * (A) + j) * ldm + c0, n);          \
                    }                                                                             \
                    AT1D(x, y);                                                                   \
                    for (int i = 0; i < (M); i++) tmp[i][j] = y[i];                               \
                }                                                                                 \
                const VEC b = load_n(bias + c0, n);                                               \
                for (int i = 0; i < rows; i++) { /* rows */                                       \
                    VEC y[M];                                                                     \
                    AT1D(tmp[i], y);                                                              \
                    float *dst = output + ((size_t)(y0 + i) * (size_t)s->out_width +             \
                                           (size_t)x0) * (size_t)s->out_stride + c0;              \
                    for (int j = 0; j < cols; j++) {                                              \
                        VEC r = VADD(y[j], b);                                                    \
                        if (leaky) r = VLEAKY(r, s->alpha);                                       \
                        store_n(dst + (size_t)j * (size_t)s->out_stride, r, n);                   \
                    }                                                                             \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
    }

DEFINE_INPUT(4, 6, bt4_1d)
DEFINE_OUTPUT(4, 6, at4_1d)
DEFINE_INPUT(6, 8, bt6_1d)
DEFINE_OUTPUT(6, 8, at6_1d)
