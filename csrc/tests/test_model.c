/* test_model.c: the whole model. Against golden.bin (disparities computed once by the PyTorch
 * reference in float64, tests/make_golden.py) on every ISA this CPU runs; every ISA against the
 * scalar one on several architectures and sizes; the frame entry points (pixel formats, row
 * strides, resizing) and the caller-buffer path against pydnet_infer; determinism across thread
 * counts, workspaces and file layouts. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <pthread.h>

#include "../common/crc32.h"
#include "../src/plan.h"
#include "check.h"
#include "kernels.h"
#include "suites.h"
#include "weights_gen.h"

/* Loads `arch` generated with `seed` and `layout` with `options`; NULL (after a failed check) on
 * error. */
static pydnet_model *load_arch_options(const char *arch, uint64_t seed, int layout,
                                       const pydnet_options *options) {
    gen_arch a;
    if (!CHECK_MSG(gen_arch_by_name(arch, &a) == 0, "unknown arch %s", arch)) {
        return NULL;
    }
    size_t size = 0;
    uint8_t *file = gen_weights(&a, seed, layout, &size);
    if (!CHECK(file != NULL)) {
        return NULL;
    }
    pydnet_model *model = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_load_from_memory(file, size, options, &model, &error), &error);
    free(file);
    return model;
}

/* Loads `arch` generated with `seed` and `layout` with a pydnet_conv. */
static pydnet_model *load_arch_conv(const char *arch, uint64_t seed, int layout, int32_t isa,
                                    int32_t threads, int32_t conv) {
    pydnet_options options;
    pydnet_options_init(&options);
    options.isa = isa;
    options.threads = threads;
    options.conv = conv;
    pydnet_model *model = load_arch_options(arch, seed, layout, &options);
    CHECK(model == NULL || pydnet_get_conv(model) == conv);
    return model;
}

static pydnet_model *load_arch(const char *arch, uint64_t seed, int layout, int32_t isa,
                               int32_t threads) {
    return load_arch_conv(arch, seed, layout, isa, threads, PYDNET_CONV_AUTO);
}

/* The convolution algorithms a model can be loaded with. */
static const int32_t convs[] = {PYDNET_CONV_AUTO, PYDNET_CONV_IM2COL, PYDNET_CONV_WINOGRAD,
                                PYDNET_CONV_WINOGRAD_F4, PYDNET_CONV_WINOGRAD_F6,
                                PYDNET_CONV_WINOGRAD_F2};
#define CONV_COUNT ((int)(sizeof convs / sizeof convs[0]))
static const char *const conv_names[] = {"auto",        "im2col",      "winograd",
                                         "winograd F4", "winograd F6", "winograd F2"};

/* The ISAs this CPU can run, scalar first; returns their number. */
static int runnable_isas(int32_t *isas) {
    int n = 0;
    for (int32_t isa = PYDNET_ISA_SCALAR; isa <= PYDNET_ISA_NEON; isa++) {
        int in_build = 0;
        for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
            in_build |= pyd_gemm_ukernel_isa(u) == isa;
        }
        if (in_build && pyd_isa_supported(isa)) {
            isas[n++] = isa;
        }
    }
    return n;
}

/* The network input of a u8 RGB picture: v / 255 in float32, as the torch reference got it. */
static float *to_float(const uint8_t *rgb, size_t n) {
    float *x = xmalloc(n * sizeof(float));
    for (size_t i = 0; i < n; i++) {
        x[i] = (float)rgb[i] / 255.0f;
    }
    return x;
}

static float *infer_float(const pydnet_model *model, const float *image, int32_t h, int32_t w,
                          int32_t level, int32_t oh, int32_t ow) {
    float *out = xmalloc((size_t)oh * ow * sizeof(float));
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    CHECK_OK(pydnet_infer(model, ws, image, h, w, level, out, oh, ow, &error), &error);
    pydnet_workspace_free(ws);
    return out;
}

static float *infer_frame(const pydnet_model *model, const pydnet_frame *frame, int32_t nh,
                          int32_t nw, int32_t level, int32_t oh, int32_t ow) {
    float *out = xmalloc((size_t)oh * ow * sizeof(float));
    for (size_t i = 0; i < (size_t)oh * ow; i++) {
        out[i] = NAN;
    }
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    CHECK_OK(pydnet_infer_frame(model, ws, frame, nh, nw, level, out, oh, ow, &error), &error);
    pydnet_workspace_free(ws);
    return out;
}

static float *infer_in_buffer(const pydnet_model *model, const pydnet_frame *frame, int32_t nh,
                              int32_t nw, int32_t level, int32_t oh, int32_t ow, size_t misalign,
                              int fill) {
    float *out = xmalloc((size_t)oh * ow * sizeof(float));
    const size_t need = pydnet_workspace_size(model, level, nh, nw);
    CHECK_MSG(need > 0, "pydnet_workspace_size(level %d, %dx%d) is 0", (int)level, (int)nh,
              (int)nw);
    uint8_t *block = xmalloc(need + misalign + 1);
    memset(block, fill, need + misalign + 1);
    pydnet_error error;
    CHECK_OK(pydnet_infer_frame_in_buffer(model, block + misalign, need, frame, nh, nw, level, out,
                                          oh, ow, &error),
             &error);
    free(block);
    return out;
}

/* ------------------------------------------------------------------ golden.bin */

typedef struct golden_record {
    char arch[17];
    uint32_t seed, crc, size, image_seed, net_h, net_w, level, out_h, out_w;
    float *data;
} golden_record;

static int read_golden(golden_record *records, int max) {
    char path[1024];
    snprintf(path, sizeof path, "%s/golden.bin", test_data_dir());
    FILE *f = fopen(path, "rb");
    if (!CHECK_MSG(f != NULL, "cannot open %s (run with --data DIR)", path)) {
        return 0;
    }
    uint8_t header[16];
    int n = 0;
    if (CHECK(fread(header, 1, 16, f) == 16) && CHECK(memcmp(header, "PYDGOLD1", 8) == 0)) {
        const uint32_t count = gen_get_u32(header + 8);
        for (uint32_t r = 0; r < count && n < max; r++) {
            uint8_t h[56];
            if (!CHECK(fread(h, 1, sizeof h, f) == sizeof h)) {
                break;
            }
            golden_record *g = &records[n];
            memset(g, 0, sizeof *g);
            memcpy(g->arch, h, 16);
            uint32_t *fields[] = {&g->seed,  &g->crc,   &g->size,  &g->image_seed, &g->net_h,
                                  &g->net_w, &g->level, &g->out_h, &g->out_w};
            for (int i = 0; i < 9; i++) {
                *fields[i] = gen_get_u32(h + 16 + 4 * i);
            }
            if (!CHECK(g->out_h > 0 && g->out_h <= 4096 && g->out_w > 0 && g->out_w <= 4096)) {
                break;
            }
            const size_t cnt = (size_t)g->out_h * g->out_w;
            uint8_t *raw = xmalloc(cnt * 4);
            if (!CHECK(fread(raw, 4, cnt, f) == cnt)) {
                free(raw);
                break;
            }
            g->data = xmalloc(cnt * sizeof(float));
            for (size_t i = 0; i < cnt; i++) {
                const uint32_t bits = gen_get_u32(raw + 4 * i);
                memcpy(&g->data[i], &bits, sizeof bits);
            }
            free(raw);
            n++;
        }
    }
    fclose(f);
    return n;
}

static void test_golden(void) {
    golden_record records[16];
    const int n = read_golden(records, 16);
    CHECK_MSG(n >= 6, "golden.bin has %d records", n);
    int32_t isas[8];
    const int nisa = runnable_isas(isas);
    double worst = 0.0;
    int compared = 0;
    for (int r = 0; r < n; r++) {
        const golden_record *g = &records[r];
        gen_arch a;
        if (!CHECK_MSG(gen_arch_by_name(g->arch, &a) == 0, "golden arch '%s'", g->arch)) {
            continue;
        }
        size_t size = 0;
        uint8_t *file = gen_weights(&a, g->seed, GEN_LAYOUT_CANONICAL, &size);
        /* The generator must write the very file make_golden.py wrote with pydnet_engine. */
        CHECK_MSG(size == g->size && pyd_crc32(file, size) == g->crc,
                  "%s: the generated weights (%zu bytes, CRC 0x%08x) are not the golden ones "
                  "(%u bytes, 0x%08x): weights_gen.c and make_golden.py disagree",
                  g->arch, size, (unsigned)pyd_crc32(file, size), (unsigned)g->size,
                  (unsigned)g->crc);
        free(file);
        const size_t pixels = (size_t)g->net_h * g->net_w;
        uint8_t *rgb = xmalloc(pixels * 3);
        gen_image_u8((int32_t)g->net_h, (int32_t)g->net_w, g->image_seed, rgb);
        float *image = to_float(rgb, pixels * 3);
        const size_t out_n = (size_t)g->out_h * g->out_w;
        for (int i = 0; i < nisa; i++) {
            for (int32_t variant = 0; variant < CONV_COUNT + 1; variant++) {
                /* every conv algorithm at 2 threads, and auto at 1 */
                const int32_t threads = variant < CONV_COUNT ? 2 : 1;
                const int32_t conv = variant < CONV_COUNT ? convs[variant] : PYDNET_CONV_AUTO;
                pydnet_model *model = load_arch_conv(g->arch, g->seed, GEN_LAYOUT_CANONICAL,
                                                     isas[i], threads, conv);
                if (model == NULL) {
                    continue;
                }
                char what[128];
                snprintf(what, sizeof what,
                         "%.16s level %u -> %ux%u, %s, %s, %d threads: pydnet_infer", g->arch,
                         (unsigned)g->level, (unsigned)g->out_h, (unsigned)g->out_w,
                         pydnet_isa_name(isas[i]), conv_names[conv], (int)threads);
                float *out = infer_float(model, image, (int32_t)g->net_h, (int32_t)g->net_w,
                                         (int32_t)g->level, (int32_t)g->out_h, (int32_t)g->out_w);
                CHECK_CLOSE(out, g->data, out_n, 1e-5, what);
                const double d = max_abs_diff(out, g->data, out_n);
                worst = d > worst ? d : worst;
                compared++;
                free(out);
                /* The frame at the network size: read in place, normalised as it is gathered. */
                const pydnet_frame frame = {rgb, (int32_t)g->net_h, (int32_t)g->net_w, 0,
                                            PYDNET_FORMAT_RGB_U8};
                snprintf(what, sizeof what, "%.16s level %u, %s, %d threads: pydnet_infer_frame",
                         g->arch, (unsigned)g->level, pydnet_isa_name(isas[i]), (int)threads);
                out = infer_frame(model, &frame, 0, 0, (int32_t)g->level, (int32_t)g->out_h,
                                  (int32_t)g->out_w);
                CHECK_CLOSE(out, g->data, out_n, 1e-5, what);
                free(out);
                snprintf(what, sizeof what, "%.16s level %u, %s, %d threads: in_buffer", g->arch,
                         (unsigned)g->level, pydnet_isa_name(isas[i]), (int)threads);
                out = infer_in_buffer(model, &frame, 0, 0, (int32_t)g->level, (int32_t)g->out_h,
                                      (int32_t)g->out_w, 0, 0xFF);
                CHECK_CLOSE(out, g->data, out_n, 1e-5, what);
                free(out);
                pydnet_free(model);
            }
        }
        free(rgb);
        free(image);
    }
    printf("    %d records x %d ISAs x %d variants: worst |C - torch float64| = %.3g (<= 1e-5)\n",
           n, nisa, CONV_COUNT + 1, worst);
    CHECK(compared > 0);
    for (int r = 0; r < n; r++) {
        free(records[r].data);
    }
}

/* ------------------------------------------------------------------ every ISA vs scalar */

typedef struct model_case {
    const char *arch;
    int32_t height, width;
} model_case;

static const model_case cross_cases[] = {
    {"pydnet", 64, 128},     {"small", 64, 128},     {"small", 48, 80}, {"small_tf", 80, 48},
    {"small_conv", 64, 128}, {"small_conv", 48, 80}, {"tiny1", 6, 10},  {"tiny2", 12, 20},
    {"tiny3", 24, 8},
};

/* Of the levels with an output: 1 (every decoder), 2, 3 and the top one (no upsampler). */
static int level_tested(int32_t level, const pydnet_info *info) {
    return level <= info->output_levels && (level <= 3 || level == info->num_levels);
}

static void test_isas_match_scalar(void) {
    int32_t isas[8];
    const int nisa = runnable_isas(isas);
    CHECK(nisa >= 1 && isas[0] == PYDNET_ISA_SCALAR);
    if (nisa == 1) {
        printf("    only the scalar ISA runs here\n");
    }
    double worst = 0.0;
    for (size_t c = 0; c < sizeof cross_cases / sizeof cross_cases[0]; c++) {
        const model_case *mc = &cross_cases[c];
        const size_t pixels = (size_t)mc->height * mc->width;
        uint8_t *rgb = xmalloc(pixels * 3);
        gen_image_u8(mc->height, mc->width, 17 + c, rgb);
        float *image = to_float(rgb, pixels * 3);
        /* The reference: the portable kernels, im2col everywhere. */
        pydnet_model *scalar = load_arch_conv(mc->arch, 2, GEN_LAYOUT_CANONICAL,
                                              PYDNET_ISA_SCALAR, 2, PYDNET_CONV_IM2COL);
        pydnet_info info;
        if (scalar == NULL || !CHECK(pydnet_get_info(scalar, &info) == PYDNET_OK)) {
            pydnet_free(scalar);
            free(rgb);
            free(image);
            continue;
        }
        float *want[PYDNET_MAX_LEVELS + 1];
        for (int32_t level = 1; level <= info.num_levels; level++) {
            want[level] = NULL;
            if (!level_tested(level, &info)) {
                continue;
            }
            want[level] = infer_float(scalar, image, mc->height, mc->width, level, mc->height,
                                      mc->width);
        }
        for (int i = 0; i < nisa; i++) {
            for (int v = 0; v < CONV_COUNT; v++) {
                if (isas[i] == PYDNET_ISA_SCALAR && convs[v] == PYDNET_CONV_IM2COL) {
                    continue; /* the reference itself */
                }
                /* On PyD-Net itself (the largest): auto and the two forced Winograd tiles; the
                 * smaller models run every algorithm. */
                if (strcmp(mc->arch, "pydnet") == 0 &&
                    (convs[v] == PYDNET_CONV_IM2COL || convs[v] == PYDNET_CONV_WINOGRAD)) {
                    continue;
                }
                pydnet_model *model =
                    load_arch_conv(mc->arch, 2, GEN_LAYOUT_CANONICAL, isas[i], 2, convs[v]);
                if (model == NULL) {
                    continue;
                }
                CHECK(pydnet_get_isa(model) == isas[i]);
                for (int32_t level = 1; level <= info.num_levels; level++) {
                    if (!level_tested(level, &info)) {
                        continue;
                    }
                    float *got = infer_float(model, image, mc->height, mc->width, level,
                                             mc->height, mc->width);
                    char what[128];
                    snprintf(what, sizeof what, "%s %dx%d level %d: %s %s vs scalar im2col",
                             mc->arch, (int)mc->height, (int)mc->width, (int)level,
                             pydnet_isa_name(isas[i]), conv_names[convs[v]]);
                    CHECK_CLOSE(got, want[level], pixels, 1e-5, what);
                    const double d = max_abs_diff(got, want[level], pixels);
                    worst = d > worst ? d : worst;
                    free(got);
                }
                pydnet_free(model);
            }
        }
        for (int32_t level = 1; level <= info.num_levels; level++) {
            free(want[level]);
        }
        pydnet_free(scalar);
        free(rgb);
        free(image);
    }
    printf("    every ISA x conv algorithm vs scalar im2col: worst difference %.3g (<= 1e-5)\n",
           worst);
}

/* ------------------------------------------------------------------ determinism */

static void test_threads_and_layouts_agree(void) {
    const int32_t h = 64, w = 128;
    uint8_t *rgb = xmalloc((size_t)h * w * 3);
    gen_image_u8(h, w, 23, rgb);
    float *image = to_float(rgb, (size_t)h * w * 3);
    /* The thread count, on PyD-Net itself; the file layouts, on the small model. */
    const char *archs[] = {"pydnet", "small"};
    for (int a = 0; a < 2; a++) {
        pydnet_model *one = load_arch(archs[a], 4, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 1);
        pydnet_model *two = load_arch(archs[a], 4, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
        pydnet_model *reversed =
            a == 1 ? load_arch(archs[a], 4, GEN_LAYOUT_REVERSED_TABLE, PYDNET_ISA_AUTO, 2) : NULL;
        pydnet_model *gaps =
            a == 1 ? load_arch(archs[a], 4, GEN_LAYOUT_GAPS, PYDNET_ISA_AUTO, 2) : NULL;
        pydnet_info info;
        if (one != NULL && two != NULL && pydnet_get_info(one, &info) == PYDNET_OK) {
            CHECK(pydnet_get_threads(one) == 1);
            CHECK(pydnet_get_threads(two) == 2);
            for (int32_t level = 1; level <= info.num_levels; level++) {
                if (!level_tested(level, &info)) {
                    continue;
                }
                const size_t n = (size_t)h * w;
                float *x1 = infer_float(one, image, h, w, level, h, w);
                float *x2 = infer_float(two, image, h, w, level, h, w);
                CHECK_MSG(max_abs_diff(x1, x2, n) == 0.0,
                          "%s level %d: 1 and 2 threads differ by %g", archs[a], (int)level,
                          max_abs_diff(x1, x2, n));
                if (reversed != NULL && gaps != NULL) {
                    float *xr = infer_float(reversed, image, h, w, level, h, w);
                    float *xg = infer_float(gaps, image, h, w, level, h, w);
                    CHECK_MSG(max_abs_diff(x2, xr, n) == 0.0, "level %d: a reversed tensor "
                              "table changes the output by %g", (int)level,
                              max_abs_diff(x2, xr, n));
                    CHECK_MSG(max_abs_diff(x2, xg, n) == 0.0, "level %d: gaps between tensors "
                              "change the output by %g", (int)level, max_abs_diff(x2, xg, n));
                    free(xr);
                    free(xg);
                }
                free(x1);
                free(x2);
            }
        }
        pydnet_free(one);
        pydnet_free(two);
        pydnet_free(reversed);
        pydnet_free(gaps);
    }
    free(rgb);
    free(image);
}

/* One workspace through growing and shrinking sizes gives what a fresh one gives. */
/* One thread of test_concurrent_inference: five inferences on its own workspace. */
typedef struct concurrent_run {
    const pydnet_model *model;
    const float *image;
    float *out;
    int32_t h, w, level;
    int status;
} concurrent_run;

static void *concurrent_main(void *argument) {
    concurrent_run *r = argument;
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    r->status = (int)pydnet_workspace_create(r->model, &ws, &error);
    for (int repeat = 0; repeat < 5 && r->status == PYDNET_OK; repeat++) {
        r->status = (int)pydnet_infer(r->model, ws, r->image, r->h, r->w, r->level, r->out, r->h,
                                      r->w, &error);
    }
    pydnet_workspace_free(ws);
    return NULL;
}

/* Two threads running one model at once, each with its own workspace (the documented thread
 * safety), give each the result of a run alone; on a model of 2 threads they also share (and
 * take turns with) the model's thread pool. */
static void test_concurrent_inference(void) {
    for (int32_t threads = 1; threads <= 2; threads++) {
        pydnet_model *model = load_arch("small", 6, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, threads);
        if (model == NULL) {
            return;
        }
        const int32_t h = 64, w = 128;
        float *images[2], *want[2], *got[2];
        for (int t = 0; t < 2; t++) {
            uint8_t *rgb = xmalloc((size_t)h * w * 3);
            gen_image_u8(h, w, 60 + (uint64_t)t, rgb);
            images[t] = to_float(rgb, (size_t)h * w * 3);
            free(rgb);
            want[t] = infer_float(model, images[t], h, w, 1 + t, h, w);
            got[t] = xmalloc((size_t)h * w * sizeof(float));
        }
        concurrent_run runs[2];
        pthread_t handles[2];
        int started[2];
        for (int t = 0; t < 2; t++) {
            runs[t] = (concurrent_run){model, images[t], got[t], h, w, 1 + t, -1};
            started[t] = pthread_create(&handles[t], NULL, concurrent_main, &runs[t]) == 0;
            CHECK(started[t]);
        }
        for (int t = 0; t < 2; t++) {
            if (started[t]) {
                pthread_join(handles[t], NULL);
            }
            CHECK(runs[t].status == PYDNET_OK);
            CHECK_MSG(max_abs_diff(got[t], want[t], (size_t)h * w) == 0.0,
                      "%d threads, caller %d: a concurrent run differs", (int)threads, t);
            free(images[t]);
            free(want[t]);
            free(got[t]);
        }
        pydnet_free(model);
    }
}

/* ------------------------------------------------------------------ frames */

/* A copy of an RGB picture as BGR bytes with `pad` bytes after each row. */
static uint8_t *as_bgr_padded(const uint8_t *rgb, int32_t h, int32_t w, size_t pad) {
    const size_t stride = (size_t)w * 3 + pad;
    uint8_t *bgr = xmalloc((size_t)h * stride);
    memset(bgr, 0xEE, (size_t)h * stride);
    for (int32_t y = 0; y < h; y++) {
        for (int32_t x = 0; x < w; x++) {
            const uint8_t *s = rgb + ((size_t)y * w + x) * 3;
            uint8_t *d = bgr + (size_t)y * stride + (size_t)x * 3;
            d[0] = s[2];
            d[1] = s[1];
            d[2] = s[0];
        }
    }
    return bgr;
}

static void test_frame_formats(void) {
    pydnet_model *model = load_arch("small", 8, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
    if (model == NULL) {
        return;
    }
    const int32_t h = 64, w = 128, level = 1;
    const size_t n = (size_t)h * w;
    uint8_t *rgb = xmalloc(n * 3);
    gen_image_u8(h, w, 70, rgb);
    float *image = to_float(rgb, n * 3);
    float *want = infer_float(model, image, h, w, level, h, w);

    const pydnet_frame f_rgb = {rgb, h, w, 0, PYDNET_FORMAT_RGB_U8};
    float *got = infer_frame(model, &f_rgb, h, w, level, h, w);
    CHECK_CLOSE(got, want, n, 1e-6, "RGB_U8 frame at the network size vs pydnet_infer");
    free(got);

    const pydnet_frame f_rgb_stride = {rgb, h, w, (int64_t)w * 3, PYDNET_FORMAT_RGB_U8};
    got = infer_frame(model, &f_rgb_stride, 0, 0, level, h, w);
    CHECK_CLOSE(got, want, n, 1e-6, "RGB_U8 frame, explicit stride, nominal size (0, 0)");
    free(got);

    uint8_t *bgr = as_bgr_padded(rgb, h, w, 13);
    const pydnet_frame f_bgr = {bgr, h, w, (int64_t)w * 3 + 13, PYDNET_FORMAT_BGR_U8};
    got = infer_frame(model, &f_bgr, h, w, level, h, w);
    CHECK_CLOSE(got, want, n, 1e-6, "BGR_U8 frame with 13 bytes of row padding");
    free(got);

    const size_t fstride = (size_t)w * 3 + 5; /* floats */
    float *f32 = xmalloc((size_t)h * fstride * sizeof(float));
    for (size_t i = 0; i < (size_t)h * fstride; i++) {
        f32[i] = NAN; /* the padding must not be read */
    }
    for (int32_t y = 0; y < h; y++) {
        memcpy(f32 + (size_t)y * fstride, image + (size_t)y * w * 3, (size_t)w * 3 * sizeof(float));
    }
    const pydnet_frame f_f32 = {f32, h, w, (int64_t)(fstride * sizeof(float)),
                                PYDNET_FORMAT_RGB_F32};
    got = infer_frame(model, &f_f32, h, w, level, h, w);
    CHECK_CLOSE(got, want, n, 1e-6, "RGB_F32 frame with padded rows");
    free(got);

    /* Output at other sizes: the level's disparity resized, as pydnet_infer does. */
    const int32_t outs[][2] = {{1, 1}, {7, 300}, {480, 640}};
    for (size_t i = 0; i < sizeof outs / sizeof outs[0]; i++) {
        const int32_t oh = outs[i][0], ow = outs[i][1];
        float *a = infer_float(model, image, h, w, 2, oh, ow);
        float *b = infer_frame(model, &f_bgr, 0, 0, 2, oh, ow);
        char what[64];
        snprintf(what, sizeof what, "BGR frame, output %dx%d", (int)oh, (int)ow);
        CHECK_CLOSE(b, a, (size_t)oh * ow, 1e-6, what);
        free(a);
        free(b);
    }
    free(want);
    free(bgr);
    free(f32);
    free(rgb);
    free(image);
    pydnet_free(model);
}

/* A frame of another size is resized to the network size with the model's convention: the
 * same as pydnet_resize_image then pydnet_infer. */
static void test_frame_resized(void) {
    const char *archs[] = {"small", "small_tf"};
    const int32_t frames[][2] = {{100, 150}, {37, 61}, {480, 640}, {64, 64}};
    for (size_t a = 0; a < 2; a++) {
        pydnet_model *model = load_arch(archs[a], 9, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
        pydnet_info info;
        if (model == NULL || !CHECK(pydnet_get_info(model, &info) == PYDNET_OK)) {
            pydnet_free(model);
            continue;
        }
        for (size_t i = 0; i < sizeof frames / sizeof frames[0]; i++) {
            const int32_t fh = frames[i][0], fw = frames[i][1];
            const int32_t nh = i == 3 ? 32 : 0, nw = i == 3 ? 96 : 0;
            const int32_t th = nh ? nh : info.input_height, tw = nw ? nw : info.input_width;
            uint8_t *rgb = xmalloc((size_t)fh * fw * 3);
            gen_image_u8(fh, fw, 80 + i, rgb);
            float *image = to_float(rgb, (size_t)fh * fw * 3);
            float *resized = xmalloc((size_t)th * tw * 3 * sizeof(float));
            pydnet_error error;
            CHECK_OK(pydnet_resize_image(image, fh, fw, 3, resized, th, tw, info.resize, 1, &error),
                     &error);
            for (int32_t level = 1; level <= 2; level++) {
                float *want = infer_float(model, resized, th, tw, level, fh, fw);
                const pydnet_frame frame = {rgb, fh, fw, 0, PYDNET_FORMAT_RGB_U8};
                float *got = infer_frame(model, &frame, nh, nw, level, fh, fw);
                char what[128];
                snprintf(what, sizeof what, "%s: %dx%d frame -> %dx%d network, level %d",
                         archs[a], (int)fh, (int)fw, (int)th, (int)tw, (int)level);
                CHECK_CLOSE(got, want, (size_t)fh * fw, 1e-5, what);
                float *buffered = infer_in_buffer(model, &frame, nh, nw, level, fh, fw, 3, 0x7F);
                snprintf(what, sizeof what, "%s: %dx%d frame, level %d: in_buffer vs infer_frame",
                         archs[a], (int)fh, (int)fw, (int)level);
                CHECK_CLOSE(buffered, got, (size_t)fh * fw, 0.0, what);
                free(want);
                free(got);
                free(buffered);
            }
            free(rgb);
            free(image);
            free(resized);
        }
        pydnet_free(model);
    }
}

/* pydnet_workspace_size: positive, 0 (0) means nominal, and enough at every level; the buffer
 * may have any alignment and any prior contents. */
static void test_workspace_size(void) {
    pydnet_model *model = load_arch("pydnet", 10, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
    if (model == NULL) {
        return;
    }
    for (int32_t level = 1; level <= 6; level++) {
        const size_t nominal = pydnet_workspace_size(model, level, 0, 0);
        CHECK_MSG(nominal > 0, "level %d: size 0", (int)level);
        CHECK(nominal == pydnet_workspace_size(model, level, 256, 512));
        CHECK(pydnet_workspace_size(model, level, 64, 128) > 0);
        CHECK(pydnet_workspace_size(model, level, 64, 128) < nominal);
    }
    printf("    pydnet_workspace_size at 256x512: level 1 %.2f MB, level 2 %.2f MB, level 3 %.2f MB\n",
           pydnet_workspace_size(model, 1, 0, 0) / 1e6, pydnet_workspace_size(model, 2, 0, 0) / 1e6,
           pydnet_workspace_size(model, 3, 0, 0) / 1e6);
    const int32_t h = 64, w = 128;
    uint8_t *rgb = xmalloc((size_t)h * w * 3);
    gen_image_u8(h, w, 90, rgb);
    const pydnet_frame frame = {rgb, h, w, 0, PYDNET_FORMAT_RGB_U8};
    for (int32_t level = 1; level <= 6; level += 2) {
        float *want = infer_frame(model, &frame, h, w, level, h, w);
        const size_t misaligns[] = {0, 1, 4, 60};
        const int fills[] = {0x00, 0xFF, 0x7F, 0xA5};
        for (size_t m = 0; m < 4; m++) {
            float *got = infer_in_buffer(model, &frame, h, w, level, h, w, misaligns[m], fills[m]);
            char what[96];
            snprintf(what, sizeof what, "level %d, buffer misaligned by %zu, filled with 0x%02x",
                     (int)level, misaligns[m], fills[m]);
            CHECK_CLOSE(got, want, (size_t)h * w, 0.0, what);
            free(got);
        }
        free(want);
    }
    free(rgb);
    pydnet_free(model);
}

/* ------------------------------------------------------------------ descriptor, hook, profile */

static void test_info(void) {
    for (int i = 0; gen_arch_name(i) != NULL; i++) {
        gen_arch a;
        gen_arch_by_name(gen_arch_name(i), &a);
        pydnet_model *model = load_arch(a.name, 1, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 1);
        pydnet_info info;
        if (model == NULL || !CHECK(pydnet_get_info(model, &info) == PYDNET_OK)) {
            pydnet_free(model);
            continue;
        }
        gen_tensor tensors[GEN_MAX_TENSORS];
        const int n = gen_tensors(&a, tensors);
        int64_t params = 0;
        for (int t = 0; t < n; t++) {
            params += (int64_t)tensors[t].elements;
        }
        CHECK(info.format_version == PYDNET_FORMAT_VERSION);
        CHECK(info.num_levels == a.num_levels);
        for (int l = 0; l < PYDNET_MAX_LEVELS; l++) {
            CHECK(info.encoder_channels[l] == (l < a.num_levels ? a.encoder[l] : 0));
        }
        for (int j = 0; j < 4; j++) {
            CHECK(info.decoder_channels[j] == a.decoder[j]);
        }
        CHECK(info.upsampler_channels == a.upsampler);
        CHECK(info.padding == a.padding && info.resize == a.resize);
        CHECK(info.leaky_alpha == a.leaky_alpha && info.output_scale == a.output_scale);
        CHECK(info.input_height == a.input_height && info.input_width == a.input_width);
        CHECK(info.flags == a.flags);
        CHECK(info.tensor_count == n);
        CHECK_MSG(info.parameter_count == params, "%s: %lld parameters, expected %lld", a.name,
                  (long long)info.parameter_count, (long long)params);
        CHECK(pydnet_get_isa(model) != PYDNET_ISA_AUTO);
        CHECK(pydnet_get_threads(model) == 1);
        pydnet_free(model);
    }
    /* PyD-Net (IROS 2018) has 1.97 M parameters in 82 tensors. */
    pydnet_model *model = load_arch("pydnet", 1, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 1);
    pydnet_info info;
    if (model != NULL && CHECK(pydnet_get_info(model, &info) == PYDNET_OK)) {
        CHECK(info.tensor_count == 82);
        CHECK(info.parameter_count == 1971624);
    }
    pydnet_free(model);
}

typedef struct hook_log {
    int count;
    int bad;
    char first[48], last[48];
    int saw_level_below;
} hook_log;

static void log_layer(void *user_data, const pydnet_tensor_view *view) {
    hook_log *log = user_data;
    if (log->count == 0) {
        snprintf(log->first, sizeof log->first, "%s", view->name);
    }
    snprintf(log->last, sizeof log->last, "%s", view->name);
    log->count++;
    if (view->data == NULL || view->height < 1 || view->width < 1 || view->channels < 1 ||
        view->pixel_stride < view->channels) {
        log->bad++;
    }
    if (strncmp(view->name, "L1.", 3) == 0 || strncmp(view->name, "L2.", 3) == 0) {
        log->saw_level_below = 1;
    }
}

static void test_hook_and_profile(void) {
    pydnet_model *model = load_arch("pydnet", 1, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
    if (model == NULL) {
        return;
    }
    const int32_t h = 64, w = 128;
    uint8_t *rgb = xmalloc((size_t)h * w * 3);
    gen_image_u8(h, w, 91, rgb);
    float *image = to_float(rgb, (size_t)h * w * 3);
    float *out = xmalloc((size_t)h * w * sizeof(float));
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    /* Level 3: the encoder (12 layers), decoders 6..3 (4 layers each), upsamplers 6..4, the head:
     * and nothing of levels 2 and 1. */
    hook_log log = {0, 0, "", "", 0};
    CHECK_OK(pydnet_infer_with_hook(model, ws, image, h, w, 3, out, h, w, log_layer, &log, &error),
             &error);
    CHECK_MSG(log.count == 12 + 16 + 3 + 1, "%d layers reported", log.count);
    CHECK(log.bad == 0);
    CHECK(strcmp(log.first, "pyramid.conv1a") == 0);
    CHECK(strcmp(log.last, "L3.disparity") == 0);
    CHECK_MSG(!log.saw_level_below, "level 3 ran a decoder of level 1 or 2");
    /* The same, but for rounding: without a hook the pass computes channel 0 of L3.disp6 alone
     * by dot products (pyd_conv3x3_channel0), with one the whole layer by its algorithm, which
     * sums the same 288 products in another order; 1e-6 is over ten times the difference such a
     * reordering makes here (the head's sigmoid scales it by at most 0.075). */
    float *plain = infer_float(model, image, h, w, 3, h, w);
    CHECK_CLOSE(out, plain, (size_t)h * w, 1e-6, "the hook changes the result");
    free(plain);

    pydnet_layer_profile rows[64];
    int32_t row_count = 0;
    double total = 0.0;
    CHECK_OK(pydnet_profile(model, ws, image, h, w, 1, 3, rows, 64, &row_count, &total, &error),
             &error);
    /* The pass outside its layers, then level 1's: the encoder (12), decoders 6..1 (4 each),
     * upsamplers 6..2, the head and the resize to the frame. */
    CHECK_MSG(row_count == 1 + 12 + 24 + 5 + 2, "%d rows", (int)row_count);
    CHECK(total > 0.0);
    CHECK(strcmp(rows[0].name, "pass") == 0 && rows[0].macs == 0);
    CHECK(strcmp(rows[1].name, "pyramid.conv1a") == 0 && rows[1].macs > 0);
    CHECK(strcmp(rows[row_count - 1].name, "resize") == 0);
    for (int32_t r = 0; r < row_count && r < 64; r++) {
        CHECK(rows[r].mean_ms >= 0.0);
    }
    pydnet_workspace_free(ws);
    free(rgb);
    free(image);
    free(out);
    pydnet_free(model);
}

/* pydnet_weights_size: im2col packs every weight and bias once (padded to the micro-kernel's
 * width), so at least the parameters' float32 bytes; Winograd keeps the same 9 values a 3x3
 * kernel (each pass transforms them into its workspace), so no more than im2col beyond the
 * alignment of each layer, not the 64 of F(6,3)'s transformed kernels. */
/* A layer hook that counts the views it sees. */
static void count_view(void *user_data, const pydnet_tensor_view *view) {
    (void)view;
    (*(int *)user_data)++;
}

/* One workspace through passes of every size, level and output size, against a fresh
 * workspace's each: it grows, and it keeps the plan of its last pass, so every change of what the
 * plan depends on (the network size, level, output size, a resized frame, a layer hook's unfused
 * pass) must plan anew, and the same pass twice must reuse it. */
static void test_workspace_reuse(void) {
    pydnet_model *model = load_arch("small", 9, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
    if (model == NULL) {
        return;
    }
    /* frame h, w; network h, w (0: the frame's); level; output h, w; layer hook */
    const int32_t passes[][8] = {
        {32, 48, 0, 0, 1, 32, 48, 0}, {32, 48, 0, 0, 1, 32, 48, 0},
        {32, 48, 0, 0, 2, 32, 48, 0}, {32, 48, 0, 0, 2, 16, 24, 0},
        {40, 56, 32, 48, 2, 16, 24, 0}, {40, 56, 32, 48, 2, 16, 24, 0},
        {32, 48, 0, 0, 2, 16, 24, 1}, {32, 48, 0, 0, 2, 16, 24, 0},
        {32, 48, 0, 0, 2, 16, 24, 1}, {96, 160, 0, 0, 2, 96, 160, 0},
        {96, 160, 0, 0, 1, 96, 160, 0}, {16, 16, 0, 0, 4, 16, 16, 0},
        {64, 128, 0, 0, 1, 64, 128, 0}, {32, 64, 0, 0, 1, 32, 48, 0},
        {32, 48, 0, 0, 3, 32, 48, 0}};
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    for (size_t i = 0; i < sizeof passes / sizeof passes[0] && ws != NULL; i++) {
        const int32_t *q = passes[i];
        const int32_t h = q[0], w = q[1], nh = q[2] ? q[2] : h, nw = q[3] ? q[3] : w;
        const int32_t level = q[4], oh = q[5], ow = q[6];
        const size_t n = (size_t)oh * ow;
        uint8_t *rgb = xmalloc((size_t)h * w * 3);
        gen_image_u8(h, w, 70 + i, rgb);
        float *image = to_float(rgb, (size_t)h * w * 3);
        float *reused = xmalloc(n * sizeof(float)), *fresh = xmalloc(n * sizeof(float));
        pydnet_workspace *other = NULL;
        CHECK_OK(pydnet_workspace_create(model, &other, &error), &error);
        if (q[7]) { /* the hook needs the network's size: no resize in these passes */
            int views = 0, fresh_views = 0;
            CHECK_OK(pydnet_infer_with_hook(model, ws, image, h, w, level, reused, oh, ow,
                                            count_view, &views, &error),
                     &error);
            CHECK_OK(pydnet_infer_with_hook(model, other, image, h, w, level, fresh, oh, ow,
                                            count_view, &fresh_views, &error),
                     &error);
            CHECK_MSG(views == fresh_views && views > 0, "pass %zu: %d views, a fresh one %d", i,
                      views, fresh_views);
        } else {
            const pydnet_frame frame = {rgb, h, w, 0, PYDNET_FORMAT_RGB_U8};
            CHECK_OK(pydnet_infer_frame(model, ws, &frame, nh, nw, level, reused, oh, ow, &error),
                     &error);
            CHECK_OK(pydnet_infer_frame(model, other, &frame, nh, nw, level, fresh, oh, ow,
                                        &error),
                     &error);
        }
        CHECK_MSG(memcmp(reused, fresh, n * sizeof(float)) == 0,
                  "pass %zu (%dx%d -> %dx%d, level %d, %dx%d out, hook %d): a reused workspace "
                  "gives another result",
                  i, (int)h, (int)w, (int)nh, (int)nw, (int)level, (int)oh, (int)ow, (int)q[7]);
        pydnet_workspace_free(other);
        free(rgb);
        free(image);
        free(reused);
        free(fresh);
    }
    pydnet_workspace_free(ws);
    pydnet_free(model);
}

/* The steps of the workspace's plan that keep their weights, only those in band-fused groups if
 * `grouped` (and *last, the last one's layer). */
static int kept_steps(const pydnet_workspace *ws, int grouped, pyd_conv_layer **last) {
    int count = 0;
    for (int32_t i = 0; ws != NULL && ws->plan != NULL && i < ws->plan->step_count; i++) {
        if (ws->plan->steps[i].kept && (!grouped || ws->plan->steps[i].group >= 0)) {
            *last = (pyd_conv_layer *)(uintptr_t)ws->plan->steps[i].conv;
            count++;
        }
    }
    return count;
}

/* A workspace object keeps the transformed weights of some Winograd layers between passes of one
 * plan (plan.c, keep_weights), within the bytes of the level-1 pass at that size. White-box: a
 * kept layer's compact weights are scribbled over after a pass; the next pass of the plan must
 * give the same result (it read the kept ones, not the model's), while a stateless pass
 * (pydnet_infer_frame_in_buffer) and a pass after a change of plan must not (they transform the
 * model's again). */
static void test_kept_weights(void) {
    pydnet_model *model = load_arch("pydnet", 12, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 2);
    if (model == NULL) {
        return;
    }
    const int32_t h = 256, w = 512, level = 3;
    const size_t n = (size_t)h * w;
    uint8_t *rgb = xmalloc(n * 3);
    gen_image_u8(h, w, 33, rgb);
    const pydnet_frame frame = {rgb, h, w, 0, PYDNET_FORMAT_RGB_U8};
    float *first = xmalloc(n * sizeof(float)), *again = xmalloc(n * sizeof(float));
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    CHECK_OK(pydnet_infer_frame(model, ws, &frame, h, w, level, first, h, w, &error), &error);
    pyd_conv_layer *kept = NULL;
    const int count = kept_steps(ws, 0, &kept);
    CHECK_MSG(count >= 2, "level %d at %dx%d keeps the weights of %d layers", (int)level, (int)h,
              (int)w, count);
    CHECK_MSG(pydnet_workspace_bytes(ws) <= pydnet_workspace_size(model, 1, h, w),
              "the workspace holds %zu bytes, level 1 needs %zu", pydnet_workspace_bytes(ws),
              pydnet_workspace_size(model, 1, h, w));
    if (kept != NULL) {
        const size_t floats = pyd_wino_raw_floats(kept->in_channels, kept->out_channels,
                                                  kept->ukernel->nr);
        float *saved = xmalloc(floats * sizeof(float));
        memcpy(saved, kept->packed, floats * sizeof(float));
        for (size_t i = 0; i < floats; i++) {
            kept->packed[i] *= -3.0f;
        }
        CHECK_OK(pydnet_infer_frame(model, ws, &frame, h, w, level, again, h, w, &error), &error);
        CHECK_MSG(memcmp(first, again, n * sizeof(float)) == 0,
                  "the second pass of a plan did not run on the weights it kept");
        float *stateless = infer_in_buffer(model, &frame, h, w, level, h, w, 0, 0);
        CHECK_MSG(memcmp(first, stateless, n * sizeof(float)) != 0,
                  "scribbled weights did not change a stateless pass");
        /* Another plan (level 1), then this one again: transformed anew, from the scribbled
         * weights, so the stateless result. */
        CHECK_OK(pydnet_infer_frame(model, ws, &frame, h, w, 1, again, h, w, &error), &error);
        CHECK_OK(pydnet_infer_frame(model, ws, &frame, h, w, level, again, h, w, &error), &error);
        CHECK_MSG(memcmp(stateless, again, n * sizeof(float)) == 0,
                  "a new plan ran on weights kept by the one before");
        memcpy(kept->packed, saved, floats * sizeof(float));
        CHECK_OK(pydnet_infer_frame(model, ws, &frame, h, w, 2, again, h, w, &error), &error);
        CHECK_OK(pydnet_infer_frame(model, ws, &frame, h, w, level, again, h, w, &error), &error);
        CHECK_MSG(memcmp(first, again, n * sizeof(float)) == 0,
                  "restored weights: another result than the first pass's");
        free(stateless);
        free(saved);
    }
    pydnet_workspace_free(ws);
    free(first);
    free(again);
    free(rgb);
    pydnet_free(model);
}

/* Kept weights on the other paths of a pass, each two passes of one plan on one workspace
 * against the stateless pass: band-fused groups (a plan of thin bands), a resized frame; a layer
 * hook's unfused pass keeps none, and no workspace grows past level 1's (fused) size. */
static void test_kept_weights_paths(void) {
    pydnet_options options;
    pydnet_options_init(&options);
    options.threads = 2;
    options.plan = "pyramid.conv2=rows4,L4.estimator=rows4,L3.estimator=rows4";
    pydnet_model *model = load_arch_options("pydnet", 13, GEN_LAYOUT_CANONICAL, &options);
    if (model == NULL) {
        return;
    }
    pydnet_error error;
    CHECK(pydnet_workspace_bytes(NULL) == 0);
    const int32_t nh = 192, nw = 320, level = 3;
    const int32_t frames[][2] = {{nh, nw}, {150, 260}}; /* in place, resized */
    for (int f = 0; f < 2; f++) {
        const int32_t h = frames[f][0], w = frames[f][1];
        const size_t n = (size_t)h * w;
        uint8_t *rgb = xmalloc(n * 3);
        gen_image_u8(h, w, 40 + f, rgb);
        const pydnet_frame frame = {rgb, h, w, 0, PYDNET_FORMAT_RGB_U8};
        float *want = infer_in_buffer(model, &frame, nh, nw, level, h, w, 0, 0);
        float *got = xmalloc(n * sizeof(float));
        pydnet_workspace *ws = NULL;
        CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
        CHECK(pydnet_workspace_bytes(ws) == 0);
        for (int pass = 0; pass < 2 && ws != NULL; pass++) {
            CHECK_OK(pydnet_infer_frame(model, ws, &frame, nh, nw, level, got, h, w, &error),
                     &error);
            CHECK_MSG(memcmp(got, want, n * sizeof(float)) == 0,
                      "frame %dx%d, pass %d: another result than the stateless pass", (int)h,
                      (int)w, pass);
        }
        pyd_conv_layer *last = NULL;
        const int grouped = kept_steps(ws, 1, &last);
        CHECK_MSG(grouped >= 1, "frame %dx%d: no kept layer in a band-fused group", (int)h,
                  (int)w);
        CHECK_MSG(pydnet_workspace_bytes(ws) <= pydnet_workspace_size(model, 1, nh, nw),
                  "frame %dx%d: the workspace holds %zu bytes, level 1 needs %zu", (int)h,
                  (int)w, pydnet_workspace_bytes(ws), pydnet_workspace_size(model, 1, nh, nw));
        pydnet_workspace_free(ws);
        free(want);
        free(got);
        free(rgb);
    }
    /* A hook's pass, on a fresh workspace: nothing kept. */
    const size_t n = (size_t)nh * nw;
    uint8_t *rgb = xmalloc(n * 3);
    gen_image_u8(nh, nw, 44, rgb);
    float *image = to_float(rgb, n * 3), *out = xmalloc(n * sizeof(float));
    pydnet_workspace *ws = NULL;
    int views = 0;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    CHECK_OK(pydnet_infer_with_hook(model, ws, image, nh, nw, level, out, nh, nw, count_view,
                                    &views, &error),
             &error);
    pyd_conv_layer *last = NULL;
    const int kept = kept_steps(ws, 0, &last);
    CHECK_MSG(views > 0 && kept == 0, "a hook's pass kept %d layers' weights", kept);
    pydnet_workspace_free(ws);
    free(image);
    free(out);
    free(rgb);
    pydnet_free(model);
}

static void test_weights_size(void) {
    CHECK(pydnet_weights_size(NULL) == 0);
    pydnet_model *im2col = load_arch_conv("pydnet", 4, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 1,
                                          PYDNET_CONV_IM2COL);
    pydnet_model *wino = load_arch_conv("pydnet", 4, GEN_LAYOUT_CANONICAL, PYDNET_ISA_AUTO, 1,
                                        PYDNET_CONV_WINOGRAD_F6);
    pydnet_info info;
    if (im2col != NULL && wino != NULL && CHECK(pydnet_get_info(im2col, &info) == PYDNET_OK)) {
        const size_t floats = (size_t)info.parameter_count * sizeof(float);
        CHECK(pydnet_weights_size(im2col) >= floats);
        CHECK(pydnet_weights_size(im2col) < 2 * floats);
        CHECK(pydnet_weights_size(wino) >= floats);
        CHECK(pydnet_weights_size(wino) <= pydnet_weights_size(im2col) + 64 * 64);
        printf("    packed weights: im2col %.2f MB, winograd6 %.2f MB (%.2f MB of float32)\n",
               pydnet_weights_size(im2col) / 1e6, pydnet_weights_size(wino) / 1e6, floats / 1e6);
    }
    pydnet_free(im2col);
    pydnet_free(wino);
}

const test_case model_tests[] = {
    {"golden_torch_reference", test_golden},
    {"isas_match_scalar", test_isas_match_scalar},
    {"threads_and_layouts_agree", test_threads_and_layouts_agree},
    {"workspace_reuse", test_workspace_reuse},
    {"kept_weights", test_kept_weights},
    {"kept_weights_paths", test_kept_weights_paths},
    {"concurrent_inference", test_concurrent_inference},
    {"frame_formats", test_frame_formats},
    {"frame_resized", test_frame_resized},
    {"workspace_size_and_buffer", test_workspace_size},
    {"weights_size", test_weights_size},
    {"info", test_info},
    {"hook_and_profile", test_hook_and_profile},
    {NULL, NULL},
};
