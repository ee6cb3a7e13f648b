/* tune.c: pydnet_measure_plan, the plan of this machine: the algorithm of every stride-1 layer
 * that this CPU runs fastest, from level-1 passes of the model loaded once for each algorithm
 * and profiled (api.c, profile.c), in alternating rounds so that a slow spell of a shared
 * machine falls on every algorithm alike. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "error.h"

#define CANDIDATES 3
#define MAX_ROWS 128 /* more than the deepest pass's steps */

static const int32_t candidate_conv[CANDIDATES] = {PYDNET_CONV_IM2COL, PYDNET_CONV_WINOGRAD_F4,
                                                   PYDNET_CONV_WINOGRAD_F6};

typedef struct measurement {
    pydnet_model *model[CANDIDATES];
    pydnet_workspace *workspace[CANDIDATES];
    float *image;
    pydnet_layer_profile *rows;
    double *best;               /* [candidate][row]: the least of the rounds' medians, ms */
} measurement;

static void release(measurement *t) {
    for (int c = 0; c < CANDIDATES; c++) {
        pydnet_workspace_free(t->workspace[c]);
        pydnet_free(t->model[c]);
    }
    free(t->image);
    free(t->rows);
    free(t->best);
}

/* The rows of every candidate's pass, timed in `rounds` rounds that alternate the candidates. */
static pydnet_status time_rows(measurement *t, int32_t height, int32_t width, int32_t rounds,
                               int32_t *row_count, pydnet_error *error) {
    for (int32_t r = 0; r < rounds; r++) {
        for (int c = 0; c < CANDIDATES; c++) {
            pydnet_layer_profile *rows = t->rows + (size_t)c * MAX_ROWS;
            int32_t count = 0;
            double total = 0.0;
            const pydnet_status status =
                pydnet_profile(t->model[c], t->workspace[c], t->image, height, width, 1, 2, rows,
                               MAX_ROWS, &count, &total, error);
            if (status != PYDNET_OK) {
                return status;
            }
            if (count > MAX_ROWS || (c > 0 && count != *row_count)) {
                return pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED,
                                     "the passes to compare have %d and %d layers",
                                     (int)*row_count, (int)count);
            }
            *row_count = count;
            for (int32_t l = 0; l < count; l++) {
                double *best = &t->best[(size_t)c * MAX_ROWS + (size_t)l];
                *best = rows[l].median_ms < *best ? rows[l].median_ms : *best;
            }
        }
    }
    return PYDNET_OK;
}

pydnet_status pydnet_measure_plan(const void *data, size_t size, const pydnet_options *options,
                                  int32_t net_height, int32_t net_width, int32_t rounds,
                                  char *plan, size_t plan_size, pydnet_error *error) {
    if (plan == NULL || plan_size < PYDNET_PLAN_SIZE) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "plan must be a buffer of at least PYDNET_PLAN_SIZE (%d) bytes",
                             PYDNET_PLAN_SIZE);
    }
    plan[0] = '\0';
    if (rounds < 1 || rounds > 100) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "rounds is %d; use 1..100 (3 is enough on an idle machine)",
                             (int)rounds);
    }
    pydnet_options opts;
    pydnet_options_init(&opts);
    if (options != NULL) {
        opts = *options;
    }
    opts.plan = NULL;
    measurement t = {0};
    pydnet_status status = PYDNET_OK;
    for (int c = 0; c < CANDIDATES && status == PYDNET_OK; c++) {
        opts.conv = candidate_conv[c];
        status = pydnet_load_from_memory(data, size, &opts, &t.model[c], error);
        if (status == PYDNET_OK) {
            status = pydnet_workspace_create(t.model[c], &t.workspace[c], error);
        }
    }
    if (status != PYDNET_OK) {
        release(&t);
        return status;
    }
    pydnet_info info;
    pydnet_get_info(t.model[0], &info);
    if (net_height == 0 && net_width == 0) {
        net_height = info.input_height;
        net_width = info.input_width;
    }
    if (net_height <= 0 || net_width <= 0 || net_height > PYDNET_MAX_INPUT_SIDE ||
        net_width > PYDNET_MAX_INPUT_SIDE) {
        release(&t);
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "network input size %dx%d: give positive multiples of %d, at most %d",
                             (int)net_height, (int)net_width, 1 << info.num_levels,
                             PYDNET_MAX_INPUT_SIDE);
    }
    const size_t pixels = (size_t)net_height * (size_t)net_width;
    t.image = malloc(pixels * 3 * sizeof(float));
    t.rows = malloc(CANDIDATES * MAX_ROWS * sizeof *t.rows);
    t.best = malloc(CANDIDATES * MAX_ROWS * sizeof *t.best);
    if (t.image == NULL || t.rows == NULL || t.best == NULL) {
        release(&t);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    /* Any image times the same: a fixed pattern in [0, 1] (no denormals, no NaNs). */
    for (size_t i = 0; i < pixels * 3; i++) {
        t.image[i] = (float)((i * 37) % 256) / 255.0f;
    }
    for (size_t i = 0; i < CANDIDATES * MAX_ROWS; i++) {
        t.best[i] = HUGE_VAL;
    }
    int32_t count = 0;
    status = time_rows(&t, net_height, net_width, rounds, &count, error);
    size_t length = 0;
    for (int32_t l = 0; l < count && status == PYDNET_OK; l++) {
        /* A stride-1 convolution is what the Winograd candidates run by Winograd. */
        const pydnet_layer_profile *f4 = &t.rows[MAX_ROWS + (size_t)l];
        if (strncmp(f4->kernel, "winograd", strlen("winograd")) != 0) {
            continue;
        }
        int best = 0;
        for (int c = 1; c < CANDIDATES; c++) {
            if (t.best[(size_t)c * MAX_ROWS + (size_t)l] <
                t.best[(size_t)best * MAX_ROWS + (size_t)l]) {
                best = c;
            }
        }
        const int w = snprintf(plan + length, plan_size - length, "%s%s=%s",
                               length > 0 ? "," : "", f4->name,
                               pydnet_conv_name(candidate_conv[best]));
        if (w < 0 || (size_t)w >= plan_size - length) {
            status = pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED, "the plan does not fit");
            plan[0] = '\0';
        } else {
            length += (size_t)w;
        }
    }
    release(&t);
    return status == PYDNET_OK ? pyd_set_ok(error) : status;
}
