/*
 * Winograd F(2x2, 3x3), F(4x4, 3x3) and F(6x6, 3x3) input, output and kernel transforms (Lavin &
 * Gray, CVPR 2016), written once on a small vector layer that each including file defines for
 * its ISA (VEC, VL lanes, VLOAD, VSTORE, VADD, VSUB, VMULS, VFMAS, VZERO; for the kernel
 * transform, in double, DVEC, DVL lanes, DLOAD, DSTORE, DLOADF and DSTOREF from and to floats,
 * DADD, DSUB, DMULS) and compiles with its own flags only.
 * Channels are the vector lanes (NHWC): one tile is transformed VL channels at a time, columns
 * first, then rows, with the matrices below factored by hand so that shared terms are computed
 * once.
 *
 * F(2,3), interpolation points 0, +-1, inf:
 *   B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]
 *   A^T = [1 1 1 0; 0 1 -1 -1]
 * F(4,3), interpolation points 0, +-1, +-2, inf:
 *   B^T = [4 0 -5 0 1 0; 0 -4 -4 1 1 0; 0 4 -4 -1 1 0; 0 -2 -1 2 1 0; 0 2 -1 -2 1 0; 0 4 0 -5 0 1]
 *   A^T = [1 1 1 1 1 0; 0 1 -1 2 -2 0; 0 1 1 4 4 0; 0 1 -1 8 -8 1]
 * F(6,3), points 0, +-1, +-2, +-1/2, inf:
 *   B^T = [1 0 -21/4 0 21/4 0 -1 0; 0 1 1 -17/4 -17/4 1 1 0; 0 -1 1 17/4 -17/4 -1 1 0;
 *          0 1/2 1/4 -5/2 -5/4 2 1 0; 0 -1/2 1/4 5/2 -5/4 -2 1 0; 0 2 4 -5/2 -5 1/2 1 0;
 *          0 -2 4 5/2 -5 -1/2 1 0; 0 -1 0 21/4 0 -21/4 0 1]
 *   A^T = [1 1 1 1 1 1 1 0; 0 1 -1 2 -2 1/2 -1/2 0; 0 1 1 4 4 1/4 1/4 0;
 *          0 1 -1 8 -8 1/8 -1/8 0; 0 1 1 16 16 1/16 1/16 0; 0 1 -1 32 -32 1/32 -1/32 1]
 * and the kernel transforms G (alpha x 3), applied to each pass's weights (U = G w G^T):
 *   F(2,3): G = [1 0 0; 1/2 1/2 1/2; 1/2 -1/2 1/2; 0 0 1]
 *   F(4,3): G = [1/4 0 0; -1/6 -1/6 -1/6; -1/6 1/6 -1/6; 1/24 1/12 1/6; 1/24 -1/12 1/6; 0 0 1]
 *   F(6,3): G = [1 0 0; -2/9 -2/9 -2/9; -2/9 2/9 -2/9; 1/90 1/45 2/45; 1/90 -1/45 2/45;
 *                32/45 16/45 8/45; 32/45 -16/45 8/45; 0 0 1]
 */
#include <string.h>

#include "kernels.h"

#define CAT_(a, b) a##__##b
#define CAT(a, b) CAT_(a, b)
#define NAME(name) CAT(name, PYD_WINO_SUFFIX)

/* The per-tile helpers must be inlined: a call would leave them generic in the bounds and the
 * activation, and GCC does not clear the upper halves of the AVX registers around calls to local
 * functions that take vectors, which made the SSE code running after a layer (the sigmoid head)
 * 25x slower on Zen 2. */
#if defined(__GNUC__)
#define TILE_INLINE static inline __attribute__((always_inline))
#else
#define TILE_INLINE static inline
#endif

/* w = B^T d for F(2,3): four inputs, four outputs. */
static inline void bt2_1d(const VEC d[4], VEC w[4]) {
    w[0] = VSUB(d[0], d[2]);
    w[1] = VADD(d[1], d[2]);
    w[2] = VSUB(d[2], d[1]);
    w[3] = VSUB(d[1], d[3]);
}

/* y = A^T m for F(2,3): four inputs, two outputs. */
static inline void at2_1d(const VEC m[4], VEC y[2]) {
    const VEC s = VADD(m[1], m[2]);
    y[0] = VADD(m[0], s);
    y[1] = VSUB(VSUB(m[1], m[2]), m[3]);
}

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

/* u = G x for F(2,3), in double: three inputs, four outputs. */
static inline void g2_1d(const DVEC x[3], DVEC u[4]) {
    const DVEC e = DMULS(DADD(x[0], x[2]), 0.5), o = DMULS(x[1], 0.5);
    u[0] = x[0];
    u[1] = DADD(e, o);
    u[2] = DSUB(e, o);
    u[3] = x[2];
}

/* u = G x for F(4,3), in double: three inputs, six outputs; the rows of opposite points share
 * their even and odd parts. */
static inline void g4_1d(const DVEC x[3], DVEC u[6]) {
    const DVEC e = DADD(x[0], x[2]);
    const DVEC t = DADD(DMULS(x[0], 1.0 / 24), DMULS(x[2], 1.0 / 6)), s = DMULS(x[1], 1.0 / 12);
    u[0] = DMULS(x[0], 0.25);
    u[1] = DMULS(DADD(e, x[1]), -1.0 / 6);
    u[2] = DMULS(DSUB(e, x[1]), -1.0 / 6);
    u[3] = DADD(t, s);
    u[4] = DSUB(t, s);
    u[5] = x[2];
}

/* u = G x for F(6,3), in double: three inputs, eight outputs. */
static inline void g6_1d(const DVEC x[3], DVEC u[8]) {
    const DVEC e = DADD(x[0], x[2]);
    const DVEC t1 = DADD(DMULS(x[0], 1.0 / 90), DMULS(x[2], 2.0 / 45)), s1 = DMULS(x[1], 1.0 / 45);
    const DVEC t2 = DADD(DMULS(x[0], 32.0 / 45), DMULS(x[2], 8.0 / 45));
    const DVEC s2 = DMULS(x[1], 16.0 / 45);
    u[0] = x[0];
    u[1] = DMULS(DADD(e, x[1]), -2.0 / 9);
    u[2] = DMULS(DSUB(e, x[1]), -2.0 / 9);
    u[3] = DADD(t1, s1);
    u[4] = DSUB(t1, s1);
    u[5] = DADD(t2, s2);
    u[6] = DSUB(t2, s2);
    u[7] = x[2];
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

/* One tile's input transform, VL channels: d[i][j] = VLOAD(src + i * rs + j * ps), and
 * frequency (i, j) stored n lanes wide at dst + (i * A + j) * ld. Straight-line code on
 * compile-time A, so that the loads and the (L1-resident) spill of the column pass are all there
 * is besides the arithmetic; every bound is checked by the caller. */
#define DEFINE_INPUT_TILE(A, BT1D)                                                                \
    TILE_INLINE void input_tile##A(const float *src, ptrdiff_t rs, ptrdiff_t ps, float *dst,      \
                                   size_t ld, size_t n) {                                         \
        VEC tmp[A][A];                                                                            \
        for (int j = 0; j < (A); j++) { /* columns: tmp[.][j] = B^T d[.][j] */                    \
            VEC d[A], w[A];                                                                       \
            for (int i = 0; i < (A); i++) d[i] = VLOAD(src + i * rs + j * ps);                    \
            BT1D(d, w);                                                                           \
            for (int i = 0; i < (A); i++) tmp[i][j] = w[i];                                       \
        }                                                                                         \
        for (int i = 0; i < (A); i++) { /* rows: v[i][.] = tmp[i][.] B */                         \
            VEC w[A];                                                                             \
            BT1D(tmp[i], w);                                                                      \
            for (int j = 0; j < (A); j++) store_n(dst + (size_t)(i * (A) + j) * ld, w[j], n);     \
        }                                                                                         \
    }

/* Input transform of tiles [first, first + count) into v, tile-major: tile t's alpha^2
 * frequencies of cin floats from v + t * ld; tiles up to `rows` get zeros so that whole
 * micro-kernel tiles read defined values. A tile wholly inside the input is read in place (all
 * but the last chunk of a channel count that is no multiple of VL); any other is first copied,
 * VL channels at a time, into a zero-padded patch. The shape's fields are read into locals once:
 * the vector stores may alias anything, which would make the compiler reload them. */
#define DEFINE_INPUT(M, A, BT1D)                                                                  \
    DEFINE_INPUT_TILE(A, BT1D)                                                                    \
    void NAME(pyd_wino##M##_input)(const pyd_conv3x3_shape *s, const float *input, size_t first,  \
                                   size_t count, size_t rows, size_t ld, int32_t tiles_x,         \
                                   float *v) {                                                    \
        const size_t cin = (size_t)s->in_channels;                                                \
        const int32_t height = s->in_height, width = s->in_width;                                 \
        const int32_t pad_top = s->pad_top, pad_left = s->pad_left;                               \
        const ptrdiff_t ps = (ptrdiff_t)s->in_stride, rs = (ptrdiff_t)width * ps;                 \
        for (size_t t = count; t < rows; t++) {                                                   \
            memset(v + t * ld, 0, (size_t)(A) * (A) * cin * sizeof(float));                       \
        }                                                                                         \
        for (size_t t = 0; t < count; t++) {                                                      \
            const int32_t tile = (int32_t)(first + t);                                            \
            const int32_t y0 = tile / tiles_x * (M) - pad_top;                                    \
            const int32_t x0 = tile % tiles_x * (M) - pad_left;                                   \
            const int inside = y0 >= 0 && x0 >= 0 && y0 + (A) <= height && x0 + (A) <= width;     \
            float *dst = v + t * ld;                                                              \
            size_t c0 = 0;                                                                        \
            if (inside) {                                                                         \
                const float *src = input + (ptrdiff_t)y0 * rs + (ptrdiff_t)x0 * ps;               \
                for (; c0 + VL <= cin; c0 += VL) {                                                \
                    input_tile##A(src + c0, rs, ps, dst + c0, cin, VL);                           \
                }                                                                                 \
            }                                                                                     \
            for (; c0 < cin; c0 += VL) {                                                          \
                const size_t n = cin - c0 < VL ? cin - c0 : VL;                                   \
                float patch[(A) * (A) * VL];                                                      \
                for (int i = 0; i < (A); i++) {                                                   \
                    for (int j = 0; j < (A); j++) {                                               \
                        const int32_t iy = y0 + i, ix = x0 + j;                                   \
                        VEC d = VZERO();                                                          \
                        if (iy >= 0 && iy < height && ix >= 0 && ix < width) {                    \
                            /* an offset, not a pointer, until it is known to be inside */        \
                            d = load_n(input + (ptrdiff_t)iy * rs + (ptrdiff_t)ix * ps +          \
                                           (ptrdiff_t)c0,                                         \
                                       n);                                                        \
                        }                                                                         \
                        VSTORE(patch + (i * (A) + j) * VL, d);                                    \
                    }                                                                             \
                }                                                                                 \
                input_tile##A(patch, (ptrdiff_t)(A) * VL, VL, dst + c0, cin, n);                  \
            }                                                                                     \
        }                                                                                         \
    }

/* One tile's output transform, VL channels: frequency (i, j) loaded n lanes wide from
 * src + (i * A + j) * ldm, and output pixel (i, j) < (rows, cols), plus bias b and the
 * activation, stored n lanes wide at dst + i * rs + j * ps. */
#define DEFINE_OUTPUT_TILE(M, A, AT1D)                                                            \
    TILE_INLINE void output_tile##M(const float *src, size_t ldm, VEC b, int leaky, float alpha,  \
                                    float *dst, ptrdiff_t rs, ptrdiff_t ps, int rows, int cols,   \
                                    size_t n) {                                                   \
        VEC tmp[M][A];                                                                            \
        for (int j = 0; j < (A); j++) { /* columns; lanes past cout were never written */         \
            VEC x[A], y[M];                                                                       \
            for (int i = 0; i < (A); i++) x[i] = load_n(src + (size_t)(i * (A) + j) * ldm, n);    \
            AT1D(x, y);                                                                           \
            for (int i = 0; i < (M); i++) tmp[i][j] = y[i];                                       \
        }                                                                                         \
        for (int i = 0; i < rows; i++) { /* rows */                                               \
            VEC y[M];                                                                             \
            AT1D(tmp[i], y);                                                                      \
            for (int j = 0; j < cols; j++) {                                                      \
                VEC r = VADD(y[j], b);                                                            \
                if (leaky) r = VLEAKY(r, alpha);                                                  \
                store_n(dst + i * rs + j * ps, r, n);                                             \
            }                                                                                     \
        }                                                                                         \
    }

/* Output transform of m (tile-major: tile t's alpha^2 frequencies of ldm floats from m + t * ld,
 * columns past cout unwritten) for tiles [first, first + count): bias, activation, and a store
 * of the pixels inside the output. Whole tiles of whole vectors take the path whose bounds and
 * activation are constants after inlining. */
#define DEFINE_OUTPUT(M, A, AT1D)                                                                 \
    DEFINE_OUTPUT_TILE(M, A, AT1D)                                                                \
    void NAME(pyd_wino##M##_output)(const pyd_conv3x3_shape *s, const float *m, size_t ldm,       \
                                    size_t ld, size_t first, size_t count, int32_t tiles_x,       \
                                    const float *bias, float *output) {                           \
        const size_t cout = (size_t)s->out_channels;                                              \
        const int32_t height = s->out_height, width = s->out_width;                               \
        const ptrdiff_t ps = (ptrdiff_t)s->out_stride, rs = (ptrdiff_t)width * ps;                \
        const int leaky = s->activation == PYD_ACTIVATION_LEAKY_RELU;                             \
        const float alpha = s->alpha;                                                             \
        for (size_t t = 0; t < count; t++) {                                                      \
            const int32_t tile = (int32_t)(first + t);                                            \
            const int32_t y0 = tile / tiles_x * (M), x0 = tile % tiles_x * (M);                   \
            const int rows = height - y0 < (M) ? height - y0 : (M);                               \
            const int cols = width - x0 < (M) ? width - x0 : (M);                                 \
            const float *src = m + t * ld;                                                        \
            float *dst = output + (ptrdiff_t)y0 * rs + (ptrdiff_t)x0 * ps;                        \
            size_t c0 = 0;                                                                        \
            if (rows == (M) && cols == (M)) {                                                     \
                for (; c0 + VL <= cout; c0 += VL) {                                               \
                    const VEC b = VLOAD(bias + c0);                                               \
                    if (leaky) {                                                                  \
                        output_tile##M(src + c0, ldm, b, 1, alpha, dst + c0, rs, ps, M, M, VL);   \
                    } else {                                                                      \
                        output_tile##M(src + c0, ldm, b, 0, alpha, dst + c0, rs, ps, M, M, VL);   \
                    }                                                                             \
                }                                                                                 \
            }                                                                                     \
            for (; c0 < cout; c0 += VL) {                                                         \
                const size_t n = cout - c0 < VL ? cout - c0 : VL;                                 \
                output_tile##M(src + c0, ldm, load_n(bias + c0, n), leaky, alpha, dst + c0, rs,   \
                               ps, rows, cols, n);                                                \
            }                                                                                     \
        }                                                                                         \
    }

/* Weight transform of input channels [ci_begin, ci_end) of a block (pyd_wino_weights_fn), in
 * double and rounded once to float, as accurate as the transform at load it replaced (whose
 * float version gave some outputs half again its error against a float64 reference): the column
 * pass of all of them into tmp first, [ci][i][3][nr] doubles, then frequency row i of each in
 * turn, so that the stores run along alpha streams at a time; storing all alpha^2 frequencies of
 * one channel at once (64 streams a plane apart) took twice as long. */
#define DEFINE_WEIGHTS(M, A, G1D)                                                                 \
    void NAME(pyd_wino##M##_weights)(const float *raw, size_t nr, size_t plane, size_t ci_begin,  \
                                     size_t ci_end, void *scratch, float *u) {                    \
        double *tmp = scratch;                                                                    \
        for (size_t ci = ci_begin; ci < ci_end; ci++) {                                           \
            const float *w = raw + ci * 9 * nr;                                                   \
            double *t = tmp + (ci - ci_begin) * 3 * (A) * nr;                                     \
            for (size_t l = 0; l < nr; l += DVL) {                                                \
                for (size_t j = 0; j < 3; j++) { /* kernel column j: taps (0..2, j) */            \
                    const DVEC x[3] = {DLOADF(w + j * nr + l), DLOADF(w + (3 + j) * nr + l),      \
                                       DLOADF(w + (6 + j) * nr + l)};                             \
                    DVEC g[A];                                                                    \
                    G1D(x, g);                                                                    \
                    for (size_t i = 0; i < (A); i++) DSTORE(t + (i * 3 + j) * nr + l, g[i]);      \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
        for (size_t i = 0; i < (A); i++) {                                                        \
            float *row = u + i * (A) * plane;                                                     \
            for (size_t ci = ci_begin; ci < ci_end; ci++) {                                       \
                const double *t = tmp + ((ci - ci_begin) * (A) + i) * 3 * nr;                     \
                for (size_t l = 0; l < nr; l += DVL) {                                            \
                    const DVEC x[3] = {DLOAD(t + l), DLOAD(t + nr + l), DLOAD(t + 2 * nr + l)};   \
                    DVEC g[A];                                                                    \
                    G1D(x, g);                                                                    \
                    for (size_t j = 0; j < (A); j++) {                                            \
                        DSTOREF(row + j * plane + ci * nr + l, g[j]);                             \
                    }                                                                             \
                }                                                                                 \
            }                                                                                     \
        }                                                                                         \
    }

DEFINE_INPUT(2, 4, bt2_1d)
DEFINE_OUTPUT(2, 4, at2_1d)
DEFINE_INPUT(4, 6, bt4_1d)
DEFINE_OUTPUT(4, 6, at4_1d)
DEFINE_INPUT(6, 8, bt6_1d)
DEFINE_OUTPUT(6, 8, at6_1d)
DEFINE_WEIGHTS(2, 4, g2_1d)
DEFINE_WEIGHTS(4, 6, g4_1d)
DEFINE_WEIGHTS(6, 8, g6_1d)
