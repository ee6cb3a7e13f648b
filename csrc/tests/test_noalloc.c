/* test_noalloc.c: the caller-buffer path performs no allocation.
 *
 * Linked with -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=aligned_alloc,
 * --wrap=posix_memalign,--wrap=free (see the Makefile), so every call that the library's objects
 * (and this file's) make to those functions goes through the counters below. The test counts the
 * calls made during pydnet_infer_frame_in_buffer, on its first call and after a warm-up, at 1 and
 * 2 threads, for frames read in place and resized, in every pixel format; and during
 * pydnet_infer_frame / pydnet_infer on a workspace that has grown. As a control it checks that the
 * counters do see the allocations of a load and of a fresh workspace's first inference.
 *
 *   test_noalloc                 the test
 *   test_noalloc --control-fail  measures pydnet_infer on a fresh workspace in place of the
 *                                caller-buffer path, so the test must fail (exit 1): a test that
 *                                cannot fail proves nothing
 */
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "check.h"
#include "weights_gen.h"

extern int check_current_failed;

static atomic_long allocations, releases;

void *__real_malloc(size_t size);
void *__real_calloc(size_t count, size_t size);
void *__real_realloc(void *pointer, size_t size);
void *__real_aligned_alloc(size_t alignment, size_t size);
int __real_posix_memalign(void **pointer, size_t alignment, size_t size);
void __real_free(void *pointer);

void *__wrap_malloc(size_t size);
void *__wrap_calloc(size_t count, size_t size);
void *__wrap_realloc(void *pointer, size_t size);
void *__wrap_aligned_alloc(size_t alignment, size_t size);
int __wrap_posix_memalign(void **pointer, size_t alignment, size_t size);
void __wrap_free(void *pointer);

void *__wrap_malloc(size_t size) {
    atomic_fetch_add(&allocations, 1);
    return __real_malloc(size);
}

void *__wrap_calloc(size_t count, size_t size) {
    atomic_fetch_add(&allocations, 1);
    return __real_calloc(count, size);
}

void *__wrap_realloc(void *pointer, size_t size) {
    atomic_fetch_add(&allocations, 1);
    return __real_realloc(pointer, size);
}

void *__wrap_aligned_alloc(size_t alignment, size_t size) {
    atomic_fetch_add(&allocations, 1);
    return __real_aligned_alloc(alignment, size);
}

int __wrap_posix_memalign(void **pointer, size_t alignment, size_t size) {
    atomic_fetch_add(&allocations, 1);
    return __real_posix_memalign(pointer, alignment, size);
}

void __wrap_free(void *pointer) {
    if (pointer != NULL) {
        atomic_fetch_add(&releases, 1);
    }
    __real_free(pointer);
}

static void reset_counts(void) {
    atomic_store(&allocations, 0);
    atomic_store(&releases, 0);
}

static long counted(void) { return atomic_load(&allocations) + atomic_load(&releases); }

static pydnet_model *load(const char *arch, int32_t threads) {
    gen_arch a;
    gen_arch_by_name(arch, &a);
    size_t size = 0;
    uint8_t *file = gen_weights(&a, 1, GEN_LAYOUT_CANONICAL, &size);
    pydnet_options options;
    pydnet_options_init(&options);
    options.threads = threads;
    pydnet_model *model = NULL;
    pydnet_error error;
    reset_counts();
    CHECK_OK(pydnet_load_from_memory(file, size, &options, &model, &error), &error);
    /* Control: the counters see the library's allocations. */
    CHECK_MSG(atomic_load(&allocations) >= 1, "a load made no counted allocation: the --wrap "
              "counters do not work");
    free(file);
    return model;
}

int main(int argc, char **argv) {
    const int control_fail = argc > 1 && strcmp(argv[1], "--control-fail") == 0;
    int passed = 0, failed = 0;
    const char *archs[] = {"small", "pydnet"};
    /* The control needs one failing case; the small model runs every combination, PyD-Net
     * itself one frame of each kind. */
    const size_t arch_count = control_fail ? 1 : 2;
    for (size_t a = 0; a < arch_count; a++) {
        const int full = a == 0;
        for (int32_t threads = 1; threads <= (control_fail ? 1 : 2); threads++) {
            check_current_failed = 0;
            pydnet_model *model = load(archs[a], threads);
            pydnet_info info;
            if (model == NULL || pydnet_get_info(model, &info) != PYDNET_OK) {
                failed++;
                continue;
            }
            /* PyD-Net at its nominal 256x512, where its level-1 decoder runs band-fused. */
            const int32_t nh = info.num_levels == 6 ? 256 : 32;
            const int32_t nw = info.num_levels == 6 ? 512 : 128;
            /* frames: at the network size (read in place), and another size (resized) */
            const int32_t sizes[][2] = {{nh, nw}, {50, 70}};
            const int32_t formats[] = {PYDNET_FORMAT_RGB_U8, PYDNET_FORMAT_BGR_U8,
                                       PYDNET_FORMAT_RGB_F32};
            const size_t need = pydnet_workspace_size(model, 1, nh, nw);
            uint8_t *buffer = xmalloc(need + 1);
            float *out = xmalloc((size_t)nh * nw * sizeof(float));
            void *pixels = xmalloc((size_t)nh * nw * 3 * sizeof(float) + 64);
            memset(pixels, 0x40, (size_t)nh * nw * 3 * sizeof(float) + 64); /* f32: 3.0039 */
            float *fp = pixels;
            for (size_t i = 0; i < (size_t)nh * nw * 3; i++) {
                fp[i] = 0.25f + 0.5f * (float)(i % 7) / 7.0f;
            }
            for (size_t s = 0; s < 2; s++) {
                for (size_t f = 0; f < 3; f++) {
                    if (!full && f != (s == 0 ? 1 : 0)) {
                        continue; /* PyD-Net: BGR read in place, RGB resized */
                    }
                    const pydnet_frame frame = {pixels, sizes[s][0], sizes[s][1], 0, formats[f]};
                    for (int32_t level = 1; level <= (full ? 3 : 1); level += 2) {
                        pydnet_error error;
                        pydnet_workspace *fresh = NULL;
                        pydnet_status st = PYDNET_OK;
                        long calls[3];
                        for (int run = 0; run < 3; run++) { /* the first call, then warmed up */
                            if (control_fail) {
                                pydnet_workspace_create(model, &fresh, &error);
                            }
                            reset_counts();
                            if (control_fail) {
                                st = pydnet_infer_frame(model, fresh, &frame, nh, nw, level, out,
                                                        sizes[s][0], sizes[s][1], &error);
                            } else {
                                st = pydnet_infer_frame_in_buffer(
                                    model, buffer + (run & 1), need, &frame, nh, nw, level, out,
                                    sizes[s][0], sizes[s][1], &error);
                            }
                            calls[run] = counted();
                            pydnet_workspace_free(fresh);
                            fresh = NULL;
                            CHECK_OK(st, &error);
                        }
                        CHECK_MSG(calls[0] == 0 && calls[1] == 0 && calls[2] == 0,
                                  "%s, %d threads, %dx%d frame, format %d, level %d: %s made "
                                  "%ld, %ld, %ld allocation/free calls (first call, then warmed "
                                  "up)",
                                  archs[a], (int)threads, (int)sizes[s][0], (int)sizes[s][1],
                                  (int)formats[f], (int)level,
                                  control_fail ? "pydnet_infer_frame on a fresh workspace"
                                               : "pydnet_infer_frame_in_buffer",
                                  calls[0], calls[1], calls[2]);
                        /* An error of the same path allocates nothing either. */
                        reset_counts();
                        CHECK(pydnet_infer_frame_in_buffer(model, buffer, need / 2, &frame, nh,
                                                           nw, level, out, sizes[s][0],
                                                           sizes[s][1], &error) ==
                              PYDNET_ERROR_INVALID_ARGUMENT);
                        CHECK_MSG(counted() == 0, "a refused call allocated");
                    }
                }
            }
            /* A workspace, once grown, is reused without allocating (pydnet_infer_frame and
             * pydnet_infer), while its first inference does allocate (the control). */
            pydnet_workspace *ws = NULL;
            pydnet_error error;
            CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
            const pydnet_frame frame = {pixels, 50, 70, 0, PYDNET_FORMAT_RGB_U8};
            reset_counts();
            CHECK_OK(pydnet_infer_frame(model, ws, &frame, nh, nw, 1, out, 50, 70, &error), &error);
            CHECK_MSG(atomic_load(&allocations) >= 1,
                      "a fresh workspace's first inference made no counted allocation");
            for (int run = 0; run < 2; run++) {
                reset_counts();
                CHECK_OK(pydnet_infer_frame(model, ws, &frame, nh, nw, 1, out, 50, 70, &error),
                         &error);
                CHECK_OK(pydnet_infer(model, ws, fp, nh, nw, 2, out, nh, nw, &error), &error);
                CHECK_MSG(counted() == 0, "%s, %d threads: a grown workspace allocated (%ld "
                          "calls)", archs[a], (int)threads, counted());
            }
            pydnet_workspace_free(ws);
            pydnet_free(model);
            free(buffer);
            free(out);
            free(pixels);
            printf("[%s] no allocation: %s, %d thread%s\n", check_current_failed ? "FAIL" : " OK ",
                   archs[a], (int)threads, threads > 1 ? "s" : "");
            if (check_current_failed) {
                failed++;
            } else {
                passed++;
            }
        }
    }
    printf("test_noalloc: %d passed, %d failed\n", passed, failed);
    return failed == 0 && passed > 0 ? 0 : 1;
}
