/* test_kernels.c: every GEMM micro-kernel of the build (kernels.inc, through
 * pyd_gemm_ukernel_count) and the layers built on them, against naive C in double precision, on
 * awkward shapes. Outputs are pre-filled with NaN so that an element written out of bounds or
 * never written shows; input channels a layer must not read are NaN too. Kernels of an ISA this
 * CPU lacks are skipped (and say so). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "kernels.h"
#include "suites.h"

static void fill_uniform(float *x, size_t n, uint64_t *state) {
    for (size_t i = 0; i < n; i++) {
        x[i] = rand_uniform(state, -1.0f, 1.0f);
    }
}

static void fill_nan(float *x, size_t n) {
    for (size_t i = 0; i < n; i++) {
        x[i] = NAN;
    }
}

static double activate(double v, int32_t activation, double alpha) {
    return activation == PYD_ACTIVATION_LEAKY_RELU && v < 0.0 ? v * alpha : v;
}

/* Allowed error of bias + a k-term float32 dot product whose terms have absolute sum S: about
 * sqrt(k) u S for independent roundings (u = 2^-24); 1e-6 sqrt(k) S leaves a factor of 16 over
 * it and still fails on any indexing error, which is of the order of S (as tests/test_kernels.py). */
static double dot_tolerance(size_t k, double abs_sum) {
    return 1e-6 * sqrt((double)k) * abs_sum + 1e-30;
}

/* Winograd's allowed error as a multiple of that (tests/test_kernels.py: measured worst ratios
 * 0.099 for F(2,3), 1.16 for F(4,3) and 5.3 for F(6,3)). */
static double winograd_factor(int32_t m) { return m == 6 ? 20.0 : m == 4 ? 4.0 : 1.0; }

/* One micro-kernel call of mr x nr (at most the tile) and reduction k, against a naive GEMM. */
static int gemm_case(int32_t index, size_t mr, size_t nr, size_t k, int32_t activation,
                     uint64_t *state) {
    const size_t MR = (size_t)pyd_gemm_ukernel_mr(index), NR = (size_t)pyd_gemm_ukernel_nr(index);
    const size_t lda = k + 3, ldc = NR + 3;
    const float alpha = 0.2f;
    float *a = xmalloc(MR * lda * sizeof(float));
    float *b = xaligned(k * NR * sizeof(float));
    float *bias = xaligned(NR * sizeof(float));
    float *c = xmalloc((MR + 1) * ldc * sizeof(float));
    fill_nan(a, MR * lda);   /* rows past mr may be read but must not reach the output */
    for (size_t i = 0; i < mr; i++) {
        fill_uniform(a + i * lda, k, state);
    }
    memset(b, 0, k * NR * sizeof(float));
    memset(bias, 0, NR * sizeof(float));
    for (size_t p = 0; p < k; p++) {
        fill_uniform(b + p * NR, nr, state);
    }
    fill_uniform(bias, nr, state);
    fill_nan(c, (MR + 1) * ldc);
    int ok = CHECK(pyd_gemm_ukernel_run(index, mr, nr, k, a, lda, b, bias, c, ldc, activation,
                                        alpha) == 0);
    for (size_t i = 0; i <= MR && ok; i++) {
        for (size_t j = 0; j < ldc && ok; j++) {
            const float got = c[i * ldc + j];
            if (i >= mr || j >= nr) {
                ok = CHECK_MSG(isnan(got), "%s mr=%zu nr=%zu k=%zu: wrote c[%zu][%zu] outside the "
                               "tile", pyd_gemm_ukernel_name(index), mr, nr, k, i, j);
                continue;
            }
            double ref = bias[j], abs_sum = fabs((double)bias[j]);
            for (size_t p = 0; p < k; p++) {
                const double term = (double)a[i * lda + p] * (double)b[p * NR + j];
                ref += term;
                abs_sum += fabs(term);
            }
            ref = activate(ref, activation, alpha);
            const double tol = dot_tolerance(k, abs_sum);
            ok = CHECK_MSG(fabs((double)got - ref) <= tol,
                           "%s mr=%zu nr=%zu k=%zu act=%d: c[%zu][%zu] = %.9g, reference %.9g "
                           "(tolerance %.3g)",
                           pyd_gemm_ukernel_name(index), mr, nr, k, (int)activation, i, j,
                           (double)got, ref, tol);
        }
    }
    free(a);
    free(b);
    free(bias);
    free(c);
    return ok;
}

static void test_gemm_ukernels(void) {
    const size_t ks[] = {1, 2, 27, 100, 1728};
    uint64_t state = 11;
    const int32_t count = pyd_gemm_ukernel_count();
    CHECK(count >= 1);
    CHECK(strcmp(pyd_gemm_ukernel_name(0), "pyd_f32_gemm_ukernel_8x8__scalar") == 0);
    int tested = 0;
    for (int32_t u = 0; u < count; u++) {
        const char *name = pyd_gemm_ukernel_name(u);
        if (!pyd_isa_supported(pyd_gemm_ukernel_isa(u))) {
            printf("    %s: skipped, this CPU cannot run %s\n", name,
                   pydnet_isa_name(pyd_gemm_ukernel_isa(u)));
            /* A kernel that cannot run here refuses to run rather than crash. */
            float dummy[64] = {0};
            CHECK(pyd_gemm_ukernel_run(u, 1, 1, 1, dummy, 1, dummy, dummy, dummy, 1, 0, 0.f) == -1);
            continue;
        }
        const size_t MR = (size_t)pyd_gemm_ukernel_mr(u), NR = (size_t)pyd_gemm_ukernel_nr(u);
        /* Every mr: the kernels compile a variant for each few rows of a tail tile. Every nr
         * the stores treat apart: one lane, half the tile (a whole vector and an empty one on
         * AVX2 and AVX-512), one past half, all but one, whole. */
        const size_t nrs[] = {1, NR > 2 ? NR / 2 : 1, NR > 2 ? NR / 2 + 1 : 1, NR > 2 ? NR - 1 : 1,
                              NR};
        int cases = 0;
        for (size_t mr = 1; mr <= MR; mr++) {
            for (size_t j = 0; j < sizeof nrs / sizeof nrs[0]; j++) {
                for (size_t kk = 0; kk < sizeof ks / sizeof ks[0]; kk++) {
                    for (int32_t act = 0; act < 2; act++) {
                        gemm_case(u, mr, nrs[j], ks[kk], act, &state);
                        cases++;
                    }
                }
            }
        }
        printf("    %s (%zux%zu): %d shapes\n", name, MR, NR, cases);
        tested++;
    }
    CHECK(tested >= 1);
    CHECK(pyd_gemm_ukernel_run(count, 1, 1, 1, NULL, 1, NULL, NULL, NULL, 1, 0, 0.f) == -1);
    CHECK(pyd_gemm_ukernel_run(-1, 1, 1, 1, NULL, 1, NULL, NULL, NULL, 1, 0, 0.f) == -1);
    CHECK(pyd_gemm_ukernel_name(count)[0] == '\0');
}

/* Every row kernel of the build (pyd_conv_rows_at) on every pixel count and on 1, 9 and 16
 * channels, against naive C in double over the same input rows and packed weights; each row
 * holds exactly the columns the contract asks for (malloc'd apart, so that a read past one is a
 * sanitizer error), the output is NaN-filled and checked for writes outside its n x nr block.
 * And the selection: a kernel for exactly its ISA, nr, input channels and stride. */
static void test_conv_rows(void) {
    uint64_t state = 17;
    for (int32_t i = 0; pyd_conv_rows_at(i) != NULL; i++) {
        const pyd_conv_rows *r = pyd_conv_rows_at(i);
        const pyd_gemm_ukernel *uk = NULL;
        for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
            const pyd_gemm_ukernel *g = pyd_gemm_ukernel_at(u);
            uk = g->isa == r->isa && g->nr == r->nr ? g : uk;
        }
        CHECK_MSG(uk != NULL && pyd_select_conv_rows(uk, r->in_channels, r->stride) == r,
                  "%s: not selected for its own ISA, nr, cin and stride", r->name);
        CHECK(pyd_select_conv_rows(uk, r->in_channels + 1, r->stride) == NULL);
        CHECK(pyd_select_conv_rows(uk, r->in_channels, 3) == NULL);
        if (!pyd_isa_supported(r->isa)) {
            printf("    %s: skipped, this CPU cannot run %s\n", r->name, pydnet_isa_name(r->isa));
            continue;
        }
        const size_t cin = (size_t)r->in_channels, width = 3 * cin, k = 3 * width;
        const size_t stride = (size_t)r->stride, NR = r->nr, ldc = NR + 3;
        const size_t nrs[] = {1, 9, NR};
        float *b = xaligned(k * NR * sizeof(float));
        float *bias = xaligned(NR * sizeof(float));
        float *c = xmalloc((r->mr + 1) * ldc * sizeof(float));
        int ok = 1;
        for (size_t n = 1; n <= r->mr && ok; n++) {
            const size_t entries = ((n + 3) / 4 * 4 - 1) * stride + 3;
            float *in[3];
            for (int ky = 0; ky < 3; ky++) {
                in[ky] = xmalloc(entries * cin * sizeof(float));
            }
            for (size_t j = 0; j < sizeof nrs / sizeof nrs[0] && ok; j++) {
                const size_t nr = nrs[j];
                for (int32_t act = 0; act < 2 && ok; act++) {
                    for (int ky = 0; ky < 3; ky++) {
                        fill_uniform(in[ky], entries * cin, &state);
                    }
                    memset(b, 0, k * NR * sizeof(float));
                    memset(bias, 0, NR * sizeof(float));
                    for (size_t p = 0; p < k; p++) {
                        fill_uniform(b + p * NR, nr, &state);
                    }
                    fill_uniform(bias, nr, &state);
                    fill_nan(c, (r->mr + 1) * ldc);
                    r->fn(n, nr, (const float *const *)in, b, bias, c, ldc, act, 0.2f);
                    for (size_t p = 0; p <= r->mr && ok; p++) {
                        for (size_t co = 0; co < ldc && ok; co++) {
                            const float got = c[p * ldc + co];
                            if (p >= n || co >= nr) {
                                ok = CHECK_MSG(isnan(got), "%s n=%zu nr=%zu: wrote c[%zu][%zu]",
                                               r->name, n, nr, p, co);
                                continue;
                            }
                            double ref = bias[co], abs_sum = fabs((double)bias[co]);
                            for (size_t q = 0; q < k; q++) { /* q = kx * width + ky * cin + ci */
                                const size_t kx = q / width, ky = q % width / cin, ci = q % cin;
                                const double t = (double)in[ky][(p * stride + kx) * cin + ci] *
                                                 (double)b[q * NR + co];
                                ref += t;
                                abs_sum += fabs(t);
                            }
                            ref = activate(ref, act, 0.2);
                            ok = CHECK_MSG(fabs((double)got - ref) <= dot_tolerance(k, abs_sum),
                                           "%s n=%zu nr=%zu act=%d: c[%zu][%zu] = %.9g, "
                                           "reference %.9g",
                                           r->name, n, nr, (int)act, p, co, (double)got, ref);
                        }
                    }
                }
            }
            for (int ky = 0; ky < 3; ky++) {
                free(in[ky]);
            }
        }
        printf("    %s (%ux%u, cin %d, stride %d): every n\n", r->name, (unsigned)r->mr,
               (unsigned)r->nr, (int)r->in_channels, (int)r->stride);
        free(b);
        free(bias);
        free(c);
    }
    CHECK(pyd_conv_rows_at(-1) == NULL);
    CHECK(pyd_select_conv_rows(NULL, 3, 2) == NULL);
}

/* Every micro-kernel of an ISA in the table is one pyd_select_gemm could pick: names say the
 * ISA, mr and nr match the name's tile. */
static void test_ukernel_table(void) {
    for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
        const char *name = pyd_gemm_ukernel_name(u);
        char tile[32];
        snprintf(tile, sizeof tile, "_%dx%d__", (int)pyd_gemm_ukernel_mr(u),
                 (int)pyd_gemm_ukernel_nr(u));
        CHECK_MSG(strstr(name, tile) != NULL, "%s: the tile in the name is not %s", name, tile);
        const char *isa = strstr(name, "__");
        CHECK_MSG(isa != NULL && strncmp(isa + 2, pydnet_isa_name(pyd_gemm_ukernel_isa(u)),
                                         strlen(pydnet_isa_name(pyd_gemm_ukernel_isa(u)))) == 0,
                  "%s: the ISA in the name is not %s", name,
                  pydnet_isa_name(pyd_gemm_ukernel_isa(u)));
        CHECK(pyd_gemm_ukernel_mr(u) >= 1 && pyd_gemm_ukernel_nr(u) >= 1);
    }
    CHECK(pyd_isa_supported(PYDNET_ISA_SCALAR) == 1);
    CHECK(pyd_isa_supported(PYDNET_ISA_AUTO) == 0);
    CHECK(pyd_isa_supported(99) == 0);
#if defined(__aarch64__)
    CHECK(pyd_isa_supported(PYDNET_ISA_NEON) == 1);
    CHECK(pyd_isa_supported(PYDNET_ISA_AVX2) == 0);
    int neon = 0;
    for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
        neon += pyd_gemm_ukernel_isa(u) == PYDNET_ISA_NEON;
    }
    CHECK_MSG(neon >= 1, "an AArch64 build has no NEON micro-kernel");
#elif defined(__x86_64__)
    CHECK(pyd_isa_supported(PYDNET_ISA_NEON) == 0);
#endif
}

typedef struct conv_case {
    int32_t in_h, in_w, cin, in_stride, cout, out_stride, stride, pad_top, pad_left, pad_bottom,
        pad_right, activation;
    int32_t in_format;      /* a pyd_input_format: 8-bit frames are read in place by conv1a */
    int32_t row_pad;        /* elements after each input row (in_row_stride) */
} conv_case;

static void naive_conv3x3(const conv_case *cc, int32_t out_h, int32_t out_w, const float *in,
                          const float *w, const float *bias, float alpha, double *ref,
                          double *abs_sum) {
    for (int32_t oy = 0; oy < out_h; oy++) {
        for (int32_t ox = 0; ox < out_w; ox++) {
            for (int32_t co = 0; co < cc->cout; co++) {
                double acc = bias[co], mag = fabs((double)bias[co]);
                for (int32_t ky = 0; ky < 3; ky++) {
                    const int32_t iy = oy * cc->stride - cc->pad_top + ky;
                    for (int32_t kx = 0; kx < 3; kx++) {
                        const int32_t ix = ox * cc->stride - cc->pad_left + kx;
                        if (iy < 0 || iy >= cc->in_h || ix < 0 || ix >= cc->in_w) {
                            continue;
                        }
                        for (int32_t ci = 0; ci < cc->cin; ci++) {
                            const double t =
                                (double)in[((size_t)iy * cc->in_w + ix) * cc->in_stride + ci] *
                                (double)w[((size_t)(co * cc->cin + ci) * 3 + ky) * 3 + kx];
                            acc += t;
                            mag += fabs(t);
                        }
                    }
                }
                const size_t o = ((size_t)oy * out_w + ox) * cc->cout + co;
                ref[o] = activate(acc, cc->activation, alpha);
                abs_sum[o] = mag;
            }
        }
    }
}

static pyd_conv3x3_shape make_shape(const conv_case *cc, int32_t out_h, int32_t out_w,
                                    float alpha) {
    pyd_conv3x3_shape s;
    memset(&s, 0, sizeof s);
    s.in_height = cc->in_h;
    s.in_width = cc->in_w;
    s.in_channels = cc->cin;
    s.in_stride = cc->in_stride;
    s.out_height = out_h;
    s.out_width = out_w;
    s.out_channels = cc->cout;
    s.out_stride = cc->out_stride;
    s.stride = cc->stride;
    s.pad_top = cc->pad_top;
    s.pad_left = cc->pad_left;
    s.activation = cc->activation;
    s.alpha = alpha;
    s.in_format = cc->in_format;
    s.in_row_stride = cc->row_pad ? (int64_t)cc->in_w * cc->in_stride + cc->row_pad : 0;
    return s;
}

/* One convolution on micro-kernel u: im2col (m = 0) or Winograd F(m, 3) (ws: by the
 * weights-stationary schedule), vs the naive one. */
static void conv_case_run(int32_t u, int32_t m, int ws, const conv_case *cc, int32_t threads,
                          uint64_t *state) {
    const int32_t out_h = (cc->in_h + cc->pad_top + cc->pad_bottom - 3) / cc->stride + 1;
    const int32_t out_w = (cc->in_w + cc->pad_left + cc->pad_right - 3) / cc->stride + 1;
    const size_t row = (size_t)cc->in_w * cc->in_stride + (size_t)cc->row_pad; /* elements */
    const size_t in_n = (size_t)cc->in_h * cc->in_w * cc->in_stride;
    const size_t out_pixels = (size_t)out_h * out_w;
    const size_t w_n = (size_t)cc->cout * cc->cin * 9;
    const int bytes = cc->in_format != PYD_INPUT_F32;
    float *in = xmalloc(in_n * sizeof(float));          /* what the naive convolution reads */
    void *raw = xmalloc((size_t)cc->in_h * row * (bytes ? 1 : sizeof(float)));
    float *w = xmalloc(w_n * sizeof(float));
    float *bias = xmalloc((size_t)cc->cout * sizeof(float));
    float *out = xmalloc(out_pixels * cc->out_stride * sizeof(float));
    double *ref = xmalloc(out_pixels * cc->cout * sizeof(double));
    double *mag = xmalloc(out_pixels * cc->cout * sizeof(double));
    fill_nan(in, in_n); /* channels past cin of each pixel must not be read */
    if (bytes) {
        memset(raw, 0xFF, (size_t)cc->in_h * row);
    } else {
        fill_nan(raw, (size_t)cc->in_h * row);
    }
    for (int32_t y = 0; y < cc->in_h; y++) {
        for (int32_t x = 0; x < cc->in_w; x++) {
            float *px = in + ((size_t)y * cc->in_w + x) * cc->in_stride;
            for (int32_t c = 0; c < cc->cin; c++) {
                if (bytes) {
                    const uint8_t v = (uint8_t)(rand_uniform(state, 0.0f, 256.0f));
                    /* BGR frames hold channel c at byte 2 - c */
                    const int32_t at = cc->in_format == PYD_INPUT_BGR_U8 ? 2 - c : c;
                    ((uint8_t *)raw)[(size_t)y * row + (size_t)x * 3 + (size_t)at] = v;
                    px[c] = (float)v / 255.0f;
                } else {
                    px[c] = rand_uniform(state, -1.0f, 1.0f);
                    ((float *)raw)[(size_t)y * row + (size_t)x * cc->in_stride + (size_t)c] = px[c];
                }
            }
        }
    }
    fill_uniform(w, w_n, state);
    fill_uniform(bias, (size_t)cc->cout, state);
    fill_nan(out, out_pixels * cc->out_stride);
    const float alpha = 0.2f;
    const pyd_conv3x3_shape s = make_shape(cc, out_h, out_w, alpha);
    naive_conv3x3(cc, out_h, out_w, in, w, bias, alpha, ref, mag);
    const int32_t status =
        m == 0 ? pyd_conv3x3_run(u, &s, raw, w, bias, out, threads)
        : ws   ? pyd_conv3x3_winograd_ws_run(m, u, &s, raw, w, bias, out, threads)
               : pyd_conv3x3_winograd_run(m, u, &s, raw, w, bias, out, threads);
    int ok = CHECK_MSG(status == 0, "%s F%d (ws %d): refused a %dx%dx%d convolution",
                       pyd_gemm_ukernel_name(u), (int)m, ws, cc->in_h, cc->in_w, cc->cin);
    for (size_t p = 0; p < out_pixels && ok; p++) {
        for (int32_t c = 0; c < cc->out_stride && ok; c++) {
            const float got = out[p * cc->out_stride + c];
            if (c >= cc->cout) {
                ok = CHECK_MSG(isnan(got), "%s F%d conv %dx%dx%d s%d: wrote channel %d of pixel "
                               "%zu past cout %d", pyd_gemm_ukernel_name(u), (int)m, cc->in_h,
                               cc->in_w, cc->cin, cc->stride, c, p, cc->cout);
                continue;
            }
            const double want = ref[p * cc->cout + c];
            const double tol =
                dot_tolerance(9 * (size_t)cc->cin, mag[p * cc->cout + c]) * winograd_factor(m);
            ok = CHECK_MSG(fabs((double)got - want) <= tol,
                           "%s %s%d conv in %dx%dx%d (stride %d, format %d) -> %dx%dx%d, stride "
                           "%d, pad %d/%d, %d threads: pixel %zu channel %d = %.9g, reference "
                           "%.9g",
                           pyd_gemm_ukernel_name(u), m ? "F" : "im2col", (int)m, cc->in_h,
                           cc->in_w, cc->cin, cc->in_stride, cc->in_format, out_h, out_w,
                           cc->cout, cc->stride, cc->pad_top, cc->pad_left, (int)threads, p, c,
                           (double)got, want);
        }
    }
    free(in);
    free(raw);
    free(w);
    free(bias);
    free(out);
    free(ref);
    free(mag);
}

static void test_conv3x3(void) {
    /* in_h, in_w, cin, in_stride, cout, out_stride, stride, pads (top, left, bottom, right), act,
     * input format, row padding */
    const conv_case cases[] = {
        {9, 7, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0},       /* torch padding, stride 1 */
        {9, 7, 3, 3, 8, 8, 2, 1, 1, 1, 1, 1, 0, 0},       /* torch padding, stride 2, odd sizes */
        {10, 8, 13, 13, 15, 15, 2, 0, 0, 1, 1, 1, 0, 0},  /* tf_same, stride 2 on an even size */
        {9, 7, 5, 5, 7, 7, 2, 1, 1, 1, 1, 0, 0, 0},       /* tf_same, stride 2 on an odd size */
        {11, 13, 5, 8, 17, 20, 1, 1, 1, 1, 1, 1, 0, 0},   /* channel slices in and out (concat) */
        {17, 18, 16, 16, 33, 33, 1, 1, 1, 1, 1, 1, 0, 0},
        {1, 1, 2, 2, 3, 3, 1, 1, 1, 1, 1, 0, 0, 0},       /* one pixel: only the centre tap */
        {1, 1, 2, 2, 3, 3, 2, 1, 1, 1, 1, 0, 0, 0},
        {2, 3, 4, 4, 29, 31, 2, 0, 0, 1, 1, 1, 0, 0},
        {33, 31, 24, 29, 40, 40, 2, 1, 1, 1, 1, 1, 0, 0}, /* several panels and channel blocks */
        {16, 16, 64, 64, 96, 96, 1, 1, 1, 1, 1, 1, 0, 0}, /* k = 576, many output blocks */
        /* the deepest levels' shapes, more weights than patches: k = 1728 and 1152 */
        {4, 8, 192, 192, 192, 192, 1, 1, 1, 1, 1, 1, 0, 0},
        {8, 16, 128, 128, 192, 192, 2, 0, 0, 1, 1, 1, 0, 0},
        {7, 9, 3, 3, 8, 8, 1, 1, 1, 1, 1, 1, 0, 5},       /* float rows with padding */
        /* 8-bit frames read in place by the first layer: RGB and BGR, padded rows */
        {9, 7, 3, 3, 16, 16, 2, 1, 1, 1, 1, 1, PYD_INPUT_RGB_U8, 0},
        {10, 12, 3, 3, 16, 16, 2, 0, 0, 1, 1, 1, PYD_INPUT_BGR_U8, 7},
        {21, 17, 3, 3, 5, 5, 2, 1, 1, 1, 1, 0, PYD_INPUT_RGB_U8, 3},
    };
    uint64_t state = 5;
    int ran = 0;
    for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
        if (!pyd_isa_supported(pyd_gemm_ukernel_isa(u))) {
            conv_case one = {1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0};
            const pyd_conv3x3_shape s = make_shape(&one, 1, 1, 0.0f);
            float x[9] = {0};
            CHECK(pyd_conv3x3_run(u, &s, x, x, x, x, 1) == -1);
            CHECK(pyd_conv3x3_winograd_run(4, u, &s, x, x, x, x, 1) == -1);
            continue;
        }
        for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
            for (int32_t threads = 1; threads <= 2; threads++) {
                conv_case_run(u, 0, 0, &cases[i], threads, &state);
            }
        }
        ran++;
    }
    CHECK(ran >= 1);
}

/* Winograd F(2,3), F(4,3) and F(6,3) (stride 1, float input) on every micro-kernel, by both
 * schedules, at 1 to 3 threads: map sizes below, at and past the tile, channel slices, the 8x16
 * maps F(2,3) runs in PyD-Net. */
static void test_conv3x3_winograd(void) {
    const conv_case cases[] = {
        {1, 1, 2, 2, 3, 3, 1, 1, 1, 1, 1, 0, 0, 0},
        {4, 4, 3, 3, 8, 8, 1, 1, 1, 1, 1, 1, 0, 0},
        {6, 6, 5, 5, 7, 7, 1, 1, 1, 1, 1, 1, 0, 0},
        {7, 13, 8, 8, 16, 16, 1, 1, 1, 1, 1, 0, 0, 0},
        {9, 7, 13, 16, 17, 24, 1, 1, 1, 1, 1, 1, 0, 0},  /* channel slices in and out */
        {25, 23, 24, 29, 40, 40, 1, 1, 1, 1, 1, 1, 0, 0},
        {16, 32, 64, 64, 96, 96, 1, 1, 1, 1, 1, 1, 0, 0},
        {12, 20, 96, 96, 64, 64, 1, 1, 1, 1, 1, 1, 0, 0},
        {8, 16, 128, 128, 128, 128, 1, 1, 1, 1, 1, 1, 0, 0},
        {8, 16, 136, 136, 96, 96, 1, 1, 1, 1, 1, 0, 0, 0}, /* L5.estimator.disp3 */
    };
    uint64_t state = 15;
    for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
        if (!pyd_isa_supported(pyd_gemm_ukernel_isa(u))) {
            continue;
        }
        for (int32_t m = 2; m <= 6; m += 2) {
            for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
                for (int32_t threads = 1; threads <= 3; threads++) {
                    conv_case_run(u, m, 0, &cases[i], threads, &state);
                    conv_case_run(u, m, 1, &cases[i], threads, &state);
                }
            }
        }
    }
    /* What it cannot run: another tile, a kernel index out of range, stride 2, 8-bit input. */
    conv_case one = {8, 8, 2, 2, 3, 3, 1, 1, 1, 1, 1, 0, 0, 0};
    pyd_conv3x3_shape s = make_shape(&one, 8, 8, 0.0f);
    float *x = xmalloc(8 * 8 * 3 * sizeof(float));
    memset(x, 0, 8 * 8 * 3 * sizeof(float));
    for (int32_t m = 0; m <= 8; m++) {
        if (m != 2 && m != 4 && m != 6) {
            CHECK(pyd_conv3x3_winograd_run(m, 0, &s, x, x, x, x, 1) == -1);
        }
    }
    CHECK(pyd_conv3x3_winograd_run(4, -1, &s, x, x, x, x, 1) == -1);
    CHECK(pyd_conv3x3_winograd_run(4, pyd_gemm_ukernel_count(), &s, x, x, x, x, 1) == -1);
    s.stride = 2;
    s.out_height = s.out_width = 4;
    CHECK(pyd_conv3x3_winograd_run(4, 0, &s, x, x, x, x, 1) == -1);
    free(x);
}

/* The kernel transform G (alpha x 3) of F(2,3), F(4,3) and F(6,3), as winograd_transforms.inc
 * states it. */
static const double g2[4][3] = {{1, 0, 0}, {0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0, 0, 1}};
static const double g4[6][3] = {{1.0 / 4, 0, 0},          {-1.0 / 6, -1.0 / 6, -1.0 / 6},
                                {-1.0 / 6, 1.0 / 6, -1.0 / 6}, {1.0 / 24, 1.0 / 12, 1.0 / 6},
                                {1.0 / 24, -1.0 / 12, 1.0 / 6}, {0, 0, 1}};
static const double g6[8][3] = {{1, 0, 0},
                                {-2.0 / 9, -2.0 / 9, -2.0 / 9},
                                {-2.0 / 9, 2.0 / 9, -2.0 / 9},
                                {1.0 / 90, 1.0 / 45, 2.0 / 45},
                                {1.0 / 90, -1.0 / 45, 2.0 / 45},
                                {32.0 / 45, 16.0 / 45, 8.0 / 45},
                                {32.0 / 45, -16.0 / 45, 8.0 / 45},
                                {0, 0, 1}};

/* A pass's weight transform (pyd_wino_weights_task on the compact weights of pyd_wino_pack_raw)
 * of every ISA's transforms against U = G w G^T in double: each value within one float ulp of
 * it (the transform is in double, rounded once), the lanes past cout and the zero row zero, on
 * channel counts that end mid-chunk and mid-block, its tasks shared by two threads' scratch. */
static void test_winograd_weights(void) {
    const int32_t shapes[][2] = {{1, 1}, {3, 5}, {17, 40}, {33, 96}, {104, 8}};
    uint64_t state = 21;
    for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
        if (!pyd_isa_supported(pyd_gemm_ukernel_isa(u))) {
            continue;
        }
        const uint32_t nr = (uint32_t)pyd_gemm_ukernel_nr(u);
        for (int32_t m = 2; m <= 6; m += 2) {
            const size_t a = (size_t)m + 2;
            const double(*g)[3] = m == 2 ? g2 : m == 4 ? g4 : g6;
            for (size_t i = 0; i < sizeof shapes / sizeof shapes[0]; i++) {
                const int32_t cin = shapes[i][0], cout = shapes[i][1];
                const size_t w_n = (size_t)cin * cout * 9;
                const size_t n = pyd_wino_packed_floats(m, cin, cout, nr);
                const size_t per_thread = pyd_wino_weights_scratch_floats(m, nr);
                float *w = xmalloc(w_n * sizeof(float));
                float *raw = xaligned(pyd_wino_raw_floats(cin, cout, nr) * sizeof(float));
                float *packed = xaligned(n * sizeof(float));
                float *scratch = xaligned(2 * per_thread * sizeof(float));
                fill_uniform(w, w_n, &state);
                fill_nan(packed, n);
                pyd_wino_pack_raw(cin, cout, nr, w, raw);
                pyd_wino_weights_job job = {pyd_select_winograd(pyd_gemm_ukernel_isa(u), m),
                                            cin, cout, nr, raw, packed, scratch, per_thread};
                const size_t tasks = pyd_wino_weights_job_init(&job);
                for (size_t t = 0; t < tasks; t++) {
                    pyd_wino_weights_task(&job, (uint32_t)(t % 2), t);
                }
                const size_t blocks = (cout + nr - 1) / nr, plane = blocks * (size_t)cin * nr;
                int ok = 1;
                for (size_t co = 0; co < blocks * nr && ok; co++) {
                    for (size_t ci = 0; ci < (size_t)cin && ok; ci++) {
                        const float *k = w + (co * (size_t)cin + ci) * 9;
                        for (size_t f = 0; f < a * a && ok; f++) {
                            const size_t fi = f / a, fj = f % a;
                            double want = 0.0;
                            for (size_t r = 0; co < (size_t)cout && r < 3; r++) {
                                for (size_t c = 0; c < 3; c++) {
                                    want += g[fi][r] * (double)k[r * 3 + c] * g[fj][c];
                                }
                            }
                            const float got =
                                packed[f * plane + (co / nr) * cin * nr + ci * nr + co % nr];
                            /* one float ulp at want's binade; the padded lanes exactly 0 */
                            const double ulp = want != 0 ? ldexp(1.0, ilogb(want) - 23) : 0.0;
                            ok = CHECK_MSG(fabs((double)got - want) <= ulp,
                                           "%s F%d weights %dx%d: U[%zu][%zu] of (%zu, %zu) = "
                                           "%.9g, G w G^T %.9g",
                                           pyd_gemm_ukernel_name(u), (int)m, cin, cout, fi, fj,
                                           co, ci, (double)got, want);
                        }
                    }
                }
                for (size_t c = 0; c < blocks * nr && ok; c++) {
                    ok = CHECK_MSG(packed[a * a * plane + c] == 0.0f,
                                   "%s F%d weights %dx%d: zero row lane %zu = %g",
                                   pyd_gemm_ukernel_name(u), (int)m, cin, cout, c,
                                   (double)packed[a * a * plane + c]);
                }
                free(w);
                free(raw);
                free(packed);
                free(scratch);
            }
        }
    }
}

static void deconv_case_run(int32_t u, int32_t ih, int32_t iw, int32_t cin, int32_t in_stride,
                            int32_t cout, int32_t out_stride, int32_t act, int32_t threads,
                            uint64_t *state) {
    const size_t in_n = (size_t)ih * iw * in_stride, out_pixels = (size_t)4 * ih * iw;
    const size_t w_n = (size_t)cin * cout * 4;
    float *in = xmalloc(in_n * sizeof(float));
    float *w = xmalloc(w_n * sizeof(float));
    float *bias = xmalloc((size_t)cout * sizeof(float));
    float *out = xmalloc(out_pixels * out_stride * sizeof(float));
    float *out_ref = xmalloc(out_pixels * out_stride * sizeof(float));
    float *packed = xmalloc(w_n * sizeof(float));
    fill_nan(in, in_n);
    for (size_t p = 0; p < (size_t)ih * iw; p++) {
        fill_uniform(in + p * in_stride, (size_t)cin, state);
    }
    fill_uniform(w, w_n, state);
    fill_uniform(bias, (size_t)cout, state);
    fill_nan(out, out_pixels * out_stride);
    fill_nan(out_ref, out_pixels * out_stride);
    const float alpha = 0.2f;
    int ok = 1;
    if (u >= 0) {
        ok = CHECK(pyd_deconv2x2s2_run(u, ih, iw, cin, in_stride, in, w, bias, cout, out_stride,
                                       out, act, alpha, threads) == 0);
    } else { /* the portable reference of the family */
        pyd_deconv2x2_pack_weights(cin, cout, w, packed);
        pyd_deconv2x2s2(ih, iw, cin, in_stride, in, packed, bias, cout, out_stride, out, act,
                        alpha, threads);
    }
    const int32_t ow = 2 * iw;
    for (int32_t y = 0; y < 2 * ih && ok; y++) {
        for (int32_t x = 0; x < ow && ok; x++) {
            const float *src = in + ((size_t)(y / 2) * iw + x / 2) * in_stride;
            const int32_t t = (y % 2) * 2 + x % 2;
            for (int32_t c = 0; c < out_stride && ok; c++) {
                const float got = out[((size_t)y * ow + x) * out_stride + c];
                if (c >= cout) {
                    ok = CHECK_MSG(isnan(got), "deconv wrote channel %d past cout %d", c, cout);
                    continue;
                }
                double acc = bias[c], mag = fabs((double)bias[c]);
                for (int32_t ci = 0; ci < cin; ci++) {
                    const double term = (double)src[ci] * (double)w[((size_t)ci * cout + c) * 4 + t];
                    acc += term;
                    mag += fabs(term);
                }
                const double want = activate(acc, act, alpha);
                ok = CHECK_MSG(fabs((double)got - want) <= dot_tolerance((size_t)cin, mag),
                               "%s deconv %dx%dx%d -> %d channels, %d threads: (%d, %d, %d) = "
                               "%.9g, reference %.9g",
                               u >= 0 ? pyd_gemm_ukernel_name(u) : "pyd_deconv2x2s2", ih, iw, cin,
                               cout, (int)threads, y, x, c, (double)got, want);
            }
        }
    }
    free(in);
    free(w);
    free(bias);
    free(out);
    free(out_ref);
    free(packed);
}

static void test_deconv2x2(void) {
    /* ih, iw, cin, in_stride, cout, out_stride, activation */
    const int32_t cases[][7] = {
        {3, 5, 8, 9, 5, 13, 1}, {4, 4, 1, 1, 1, 1, 0}, {7, 3, 17, 17, 8, 8, 1},
        {1, 1, 8, 8, 8, 16, 1}, {8, 16, 8, 8, 8, 40, 1}, {5, 9, 3, 4, 9, 9, 0},
    };
    uint64_t state = 7;
    for (int32_t u = -1; u < pyd_gemm_ukernel_count(); u++) {
        if (u >= 0 && !pyd_isa_supported(pyd_gemm_ukernel_isa(u))) {
            continue;
        }
        for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
            const int32_t *c = cases[i];
            for (int32_t threads = 1; threads <= 2; threads++) {
                deconv_case_run(u, c[0], c[1], c[2], c[3], c[4], c[5], c[6], threads, &state);
            }
        }
    }
}

/* Half-pixel and TF1 legacy bilinear resizes in double, as docs/weights-format.md says. */
static void naive_resize(const float *src, int32_t sh, int32_t sw, int32_t ch, double *dst,
                         int32_t dh, int32_t dw, int32_t mode) {
    for (int32_t y = 0; y < dh; y++) {
        double sy = mode == 0 ? (y + 0.5) * sh / dh - 0.5 : (double)y * sh / dh;
        sy = sy < 0 ? 0 : sy;
        int32_t y0 = (int32_t)floor(sy);
        y0 = y0 > sh - 1 ? sh - 1 : y0;
        const int32_t y1 = y0 + 1 < sh ? y0 + 1 : sh - 1;
        const double fy = sy - y0;
        for (int32_t x = 0; x < dw; x++) {
            double sx = mode == 0 ? (x + 0.5) * sw / dw - 0.5 : (double)x * sw / dw;
            sx = sx < 0 ? 0 : sx;
            int32_t x0 = (int32_t)floor(sx);
            x0 = x0 > sw - 1 ? sw - 1 : x0;
            const int32_t x1 = x0 + 1 < sw ? x0 + 1 : sw - 1;
            const double fx = sx - x0;
            for (int32_t c = 0; c < ch; c++) {
#define AT(yy, xx) (double)src[((size_t)(yy) * sw + (xx)) * ch + c]
                const double top = AT(y0, x0) + (AT(y0, x1) - AT(y0, x0)) * fx;
                const double bottom = AT(y1, x0) + (AT(y1, x1) - AT(y1, x0)) * fx;
#undef AT
                dst[((size_t)y * dw + x) * ch + c] = top + (bottom - top) * fy;
            }
        }
    }
}

static void test_resize(void) {
    const int32_t cases[][5] = {
        /* src h, w, channels, dst h, w */
        {8, 16, 1, 64, 128}, {7, 5, 3, 13, 11}, {64, 128, 3, 24, 40}, {1, 1, 1, 5, 3},
        {5, 3, 2, 1, 1},     {16, 32, 1, 16, 32}, {128, 256, 3, 240, 320}, {256, 512, 1, 480, 640},
    };
    uint64_t state = 9;
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        const int32_t *c = cases[i];
        const size_t sn = (size_t)c[0] * c[1] * c[2], dn = (size_t)c[3] * c[4] * c[2];
        float *src = xmalloc(sn * sizeof(float));
        float *dst = xmalloc(dn * sizeof(float));
        double *ref = xmalloc(dn * sizeof(double));
        float *ref32 = xmalloc(dn * sizeof(float));
        fill_uniform(src, sn, &state);
        for (int32_t mode = 0; mode < 2; mode++) {
            for (int32_t threads = 1; threads <= 2; threads++) {
                fill_nan(dst, dn);
                pyd_resize_bilinear(src, c[0], c[1], c[2], dst, c[3], c[4], mode, threads);
                naive_resize(src, c[0], c[1], c[2], ref, c[3], c[4], mode);
                for (size_t j = 0; j < dn; j++) {
                    ref32[j] = (float)ref[j];
                }
                char what[96];
                snprintf(what, sizeof what, "resize %dx%dx%d -> %dx%d mode %d", c[0], c[1], c[2],
                         c[3], c[4], (int)mode);
                /* The kernel computes source coordinates in float: scale = in / out and
                 * (d + 0.5) * scale - 0.5 each round by about 2^-24 of d (< the larger side
                 * n), so the coordinate is off by up to ~2 n 2^-24 pixels, times the largest
                 * step between neighbours (2 on values in [-1, 1]). */
                const int32_t side = c[0] > c[1] ? c[0] : c[1];
                const int32_t dside = c[3] > c[4] ? c[3] : c[4];
                const double tol = 1e-6 + 2.0 * 2.4e-7 * (side > dside ? side : dside);
                CHECK_CLOSE(dst, ref32, dn, tol, what);
            }
        }
        free(src);
        free(dst);
        free(ref);
        free(ref32);
    }
}

static void test_sigmoid_head(void) {
    const int32_t h = 13, w = 7, stride = 5;
    uint64_t state = 3;
    float *in = xmalloc((size_t)h * w * stride * sizeof(float));
    float *out = xmalloc((size_t)h * w * sizeof(float));
    float *ref = xmalloc((size_t)h * w * sizeof(float));
    fill_nan(in, (size_t)h * w * stride);
    for (int32_t p = 0; p < h * w; p++) {
        in[(size_t)p * stride] = rand_uniform(&state, -20.0f, 20.0f);
        ref[p] = (float)(0.3 / (1.0 + exp(-(double)in[(size_t)p * stride])));
    }
    in[0] = -1000.0f; /* saturates without overflow to NaN */
    ref[0] = 0.0f;
    in[(size_t)stride] = 1000.0f;
    ref[1] = 0.3f;
    for (int32_t threads = 1; threads <= 2; threads++) {
        fill_nan(out, (size_t)h * w);
        pyd_sigmoid_head(in, h, w, stride, 0.3f, out, threads);
        CHECK_CLOSE(out, ref, (size_t)h * w, 1e-6, "sigmoid head");
    }
    free(in);
    free(out);
    free(ref);
}

static void test_relu_head(void) {
    const int32_t h = 9, w = 11, stride = 3;
    uint64_t state = 5;
    float *in = xmalloc((size_t)h * w * stride * sizeof(float));
    float *out = xmalloc((size_t)h * w * sizeof(float));
    float *ref = xmalloc((size_t)h * w * sizeof(float));
    fill_nan(in, (size_t)h * w * stride);
    for (int32_t p = 0; p < h * w; p++) {
        const float x = rand_uniform(&state, -2.0f, 2.0f);
        in[(size_t)p * stride] = x;
        ref[p] = x > 0.0f ? 0.75f * x : 0.0f; /* one rounding, as the kernel */
    }
    for (int32_t threads = 1; threads <= 2; threads++) {
        fill_nan(out, (size_t)h * w);
        pyd_relu_head(in, h, w, stride, 0.75f, out, threads);
        CHECK_CLOSE(out, ref, (size_t)h * w, 0.0, "relu head");
    }
    free(in);
    free(out);
    free(ref);
}

/* The convolution to one channel on every ISA this machine runs (NEON under qemu included),
 * against the naive double convolution's channel 0: widths around the row functions' 8 pixels a
 * call, 3 * cin on and off multiples of 8 and 4, sub-maps whose pad_top leaves patch rows out
 * (a band), a strided output, 1 and 2 threads. */
static void test_conv3x3_channel0(void) {
    static const int32_t cases[][6] = {
        /* in_h, in_w, cin, pad_top, out_h, out_stride */
        {1, 1, 1, 1, 1, 1},  {3, 2, 3, 1, 3, 1},   {4, 7, 2, 1, 4, 1},  {5, 8, 32, 1, 5, 1},
        {6, 9, 5, 1, 6, 3},  {2, 17, 32, 1, 2, 1}, {7, 26, 13, 1, 7, 2}, {9, 33, 32, 1, 9, 1},
        {4, 40, 8, 0, 2, 1}, {6, 12, 24, 2, 5, 1},
    };
    static const int32_t isas[] = {PYDNET_ISA_SCALAR, PYDNET_ISA_AVX2, PYDNET_ISA_AVX512,
                                   PYDNET_ISA_NEON};
    uint64_t state = 17;
    int ran = 0;
    for (size_t c = 0; c < sizeof cases / sizeof cases[0]; c++) {
        const int32_t *k = cases[c];
        const conv_case cc = {k[0], k[1], k[2], k[2], 8, 8, 1, k[3], 1, 1, 1,
                              PYD_ACTIVATION_NONE, PYD_INPUT_F32, 0};
        const int32_t out_h = k[4], out_w = k[1], ostride = k[5];
        const size_t in_n = (size_t)cc.in_h * cc.in_w * cc.cin, pixels = (size_t)out_h * out_w;
        float *in = xmalloc(in_n * sizeof(float));
        float *w = xmalloc((size_t)8 * cc.cin * 9 * sizeof(float));
        float bias[8];
        fill_uniform(in, in_n, &state);
        fill_uniform(w, (size_t)8 * cc.cin * 9, &state);
        fill_uniform(bias, 8, &state);
        double *ref = xmalloc(pixels * 8 * sizeof(double));
        double *mag = xmalloc(pixels * 8 * sizeof(double));
        naive_conv3x3(&cc, out_h, out_w, in, w, bias, 0.0f, ref, mag);
        float *out = xmalloc((pixels * (size_t)ostride + 1) * sizeof(float));
        for (size_t i = 0; i < sizeof isas / sizeof isas[0]; i++) {
            if (!pyd_isa_supported(isas[i])) {
                continue;
            }
            for (int32_t threads = 1; threads <= 2; threads++) {
                pyd_conv3x3_shape s = make_shape(&cc, out_h, out_w, 0.0f);
                s.out_channels = 1;
                s.out_stride = ostride;
                fill_nan(out, pixels * (size_t)ostride + 1);
                CHECK(pyd_conv3x3_channel0_run(isas[i], &s, in, w, bias, out, threads) == 0);
                int ok = 1;
                for (size_t p = 0; p < pixels; p++) {
                    const double got = out[p * (size_t)ostride], want = ref[p * 8];
                    ok &= fabs(got - want) <= dot_tolerance(9 * (size_t)cc.cin, mag[p * 8]);
                    for (int32_t j = 1; j < ostride; j++) {
                        ok &= isnan(out[p * (size_t)ostride + (size_t)j]); /* untouched */
                    }
                }
                ok &= isnan(out[pixels * (size_t)ostride]);
                CHECK_MSG(ok, "channel 0, %s, %dx%dx%d pad_top %d, %d threads",
                          pydnet_isa_name(isas[i]), (int)cc.in_h, (int)cc.in_w, (int)cc.cin,
                          (int)cc.pad_top, (int)threads);
                ran++;
            }
        }
        free(in);
        free(w);
        free(ref);
        free(mag);
        free(out);
    }
    CHECK(ran >= 20);
}

const test_case kernel_tests[] = {
    {"ukernel_table", test_ukernel_table},
    {"gemm_ukernels", test_gemm_ukernels},
    {"conv_rows", test_conv_rows},
    {"conv3x3", test_conv3x3},
    {"conv3x3_winograd", test_conv3x3_winograd},
    {"winograd_weights", test_winograd_weights},
    {"deconv2x2", test_deconv2x2},
    {"resize", test_resize},
    {"sigmoid_head", test_sigmoid_head},
    {"relu_head", test_relu_head},
    {"conv3x3_channel0", test_conv3x3_channel0},
    {NULL, NULL},
};
