/*
 * fuzz_plan.c: libFuzzer target for pydnet_options.plan, the per-layer plan that a program reads
 * back from its own storage (build: make -C csrc fuzz; run: make -C csrc fuzz-run-plan
 * FUZZ_SECONDS=30), under AddressSanitizer and UndefinedBehaviorSanitizer.
 *
 * The input, as a NUL-terminated string in an exact-size copy (so that ASan sees any read past
 * its end), is the plan of a fixed small model with conv heads (tests/weights_gen.c's
 * "small_conv", 4 levels). A failed load must leave *model NULL with PYDNET_ERROR_INVALID_ARGUMENT
 * and a message. A model that loads must run both entry points at two sizes (its bands and
 * algorithms whatever the plan chose), and its own plan (pydnet_get_plan) must load again into
 * a model whose plan is the same string.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "pydnet.h"
#include "require.h"
#include "weights_gen.h"

static uint8_t *weights;
static size_t weights_size;

static void run(const pydnet_model *model) {
    pydnet_workspace *ws = NULL;
    pydnet_error error;
    if (pydnet_workspace_create(model, &ws, &error) != PYDNET_OK) {
        return;
    }
    static const int32_t sizes[2][2] = {{64, 128}, {48, 32}};
    float *image = malloc(64 * 128 * 3 * sizeof(float));
    float *out = malloc(64 * 128 * sizeof(float));
    if (image != NULL && out != NULL) {
        for (size_t i = 0; i < 64 * 128 * 3; i++) {
            image[i] = (float)(i % 23) / 22.0f;
        }
        for (int s = 0; s < 2; s++) {
            const int32_t h = sizes[s][0], w = sizes[s][1];
            pydnet_status st = pydnet_infer(model, ws, image, h, w, 1, out, h, w, &error);
            REQUIRE(st == PYDNET_OK || st == PYDNET_ERROR_OUT_OF_MEMORY);
            const size_t need = pydnet_workspace_size(model, 1, h, w);
            REQUIRE(need > 0);
            void *buffer = malloc(need);
            if (buffer != NULL) {
                const pydnet_frame frame = {image, h, w, 0, PYDNET_FORMAT_RGB_F32};
                st = pydnet_infer_frame_in_buffer(model, buffer, need, &frame, h, w, 1, out, h,
                                                  w, &error);
                REQUIRE(st == PYDNET_OK);
                free(buffer);
            }
        }
    }
    free(image);
    free(out);
    pydnet_workspace_free(ws);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    if (weights == NULL) {
        gen_arch arch;
        REQUIRE(gen_arch_by_name("small_conv", &arch) == 0);
        weights = gen_weights(&arch, 5, GEN_LAYOUT_CANONICAL, &weights_size);
        REQUIRE(weights != NULL);
    }
    char *plan = malloc(size + 1);
    if (plan == NULL) {
        return 0;
    }
    memcpy(plan, data, size);
    plan[size] = '\0';
    pydnet_options options;
    pydnet_options_init(&options);
    options.threads = 1 + (int32_t)(size % 2);
    options.plan = plan;
    pydnet_model *model = (pydnet_model *)(uintptr_t)1;
    pydnet_error error;
    const pydnet_status status =
        pydnet_load_from_memory(weights, weights_size, &options, &model, &error);
    free(plan);
    if (status != PYDNET_OK) {
        REQUIRE(model == NULL && status == PYDNET_ERROR_INVALID_ARGUMENT);
        REQUIRE(error.status == (int32_t)status && error.message[0] != '\0');
        REQUIRE(memchr(error.message, '\0', sizeof error.message) != NULL);
        return 0;
    }
    REQUIRE(model != NULL);
    run(model);
    /* Its own plan loads again, to the same plan. */
    char own[PYDNET_PLAN_SIZE], again[PYDNET_PLAN_SIZE];
    const size_t length = pydnet_get_plan(model, own, sizeof own);
    REQUIRE(length > 0 && length < sizeof own && strlen(own) == length);
    options.plan = own;
    pydnet_model *second = NULL;
    REQUIRE(pydnet_load_from_memory(weights, weights_size, &options, &second, &error) ==
            PYDNET_OK);
    REQUIRE(pydnet_get_plan(second, again, sizeof again) == length);
    REQUIRE(strcmp(own, again) == 0);
    pydnet_free(second);
    pydnet_free(model);
    return 0;
}
