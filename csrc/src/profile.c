/* profile.c: pydnet_profile, the per-layer time of a pass, measured inside the library when each
 * layer ends (all its threads done). */
#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c11 */

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "../common/median.h"
#include "error.h"
#include "forward.h"

static double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

typedef struct profile_state {
    pydnet_layer_profile *rows;     /* one run's layers */
    double *times;                  /* [repeat][layer] seconds */
    int32_t layer, layers, repeat;
    const pyd_plan *plan;           /* the pass's: its band groups */
} profile_state;

static void record_layer(void *state, const pyd_step *step, const float *data, double seconds) {
    (void)data;
    profile_state *ps = state;
    if (ps->layer < ps->layers) {
        ps->times[(size_t)ps->repeat * (size_t)ps->layers + (size_t)ps->layer] = seconds;
        if (ps->repeat == 0) {
            pydnet_layer_profile *row = &ps->rows[ps->layer];
            snprintf(row->name, sizeof row->name, "%s", step->name);
            /* "im2col 14x32__avx512": the algorithm and the micro-kernel's tile and ISA */
            const char *shape = "";
            if (step->ukernel != NULL) {
                const char *u = strstr(step->ukernel->name, "ukernel_");
                shape = u != NULL ? u + strlen("ukernel_") : step->ukernel->name;
            }
            char band[24] = "";
            if (step->group >= 0) {
                snprintf(band, sizeof band, ", band %d", (int)ps->plan->groups[step->group].band);
            }
            snprintf(row->kernel, sizeof row->kernel, "%s%s%s%s", step->algorithm,
                     step->ukernel != NULL ? " " : "", shape, band);
            row->height = step->out_height;
            row->width = step->out_width;
            row->channels = step->out_channels;
            row->macs = step->macs;
        }
    }
    ps->layer++;
}

pydnet_status pydnet_profile(const pydnet_model *model, pydnet_workspace *workspace,
                             const float *image, int32_t height, int32_t width, int32_t level,
                             int32_t repeats, pydnet_layer_profile *rows, int32_t max_rows,
                             int32_t *row_count, double *total_median_ms, pydnet_error *error) {
    if ((rows == NULL && max_rows > 0) || row_count == NULL || total_median_ms == NULL ||
        max_rows < 0 || repeats < 1 || repeats > 100000) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "row_count and total_median_ms must not be NULL, rows only when "
                             "max_rows is 0, max_rows >= 0 and repeats 1..100000");
    }
    pydnet_status status = model == NULL ? pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                                         "model must not be NULL")
                                         : pyd_check_level(model, level, error);
    if (status == PYDNET_OK) {
        status = pyd_check_image_size(model, height, width, error);
    }
    if (status != PYDNET_OK) {
        return status;
    }
    /* A row per step of the pass's plan. */
    pyd_plan plan;
    pyd_make_plan(model, height, width, level, height, width, 0, 1, &plan);
    const int32_t layers = plan.step_count;
    const size_t out_floats = (size_t)height * (size_t)width;
    float *out = malloc(out_floats * sizeof(float));
    double *times = malloc(((size_t)repeats * (size_t)layers + (size_t)repeats) * sizeof(double));
    pydnet_layer_profile *all = calloc((size_t)layers, sizeof *all);
    if (out == NULL || times == NULL || all == NULL) {
        free(out);
        free(times);
        free(all);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    const pydnet_frame frame = pyd_image_frame(image, height, width);
    profile_state ps = {all, times, 0, layers, 0, &plan};
    const pyd_observer obs = {record_layer, now_seconds, &ps};
    /* One warm-up pass grows the workspace and the caches. */
    status = pyd_run(model, workspace, &frame, height, width, level, out, height, width, NULL,
                     error);
    /* The whole passes alternate with the profiled ones (each first in every other round), so
     * that both sample the same moments of the machine: timed in two runs one after the other,
     * a host whose speed changed in between made the rows sum to 118% of the total. */
    double *whole = times + (size_t)repeats * (size_t)layers;
    for (int32_t r = 0; r < repeats && status == PYDNET_OK; r++) {
        for (int32_t half = 0; half < 2 && status == PYDNET_OK; half++) {
            if ((half + r) % 2 == 0) {
                ps.repeat = r;
                ps.layer = 0;
                status = pyd_run(model, workspace, &frame, height, width, level, out, height,
                                 width, &obs, error);
            } else {
                const double t0 = now_seconds();
                status = pyd_run(model, workspace, &frame, height, width, level, out, height,
                                 width, NULL, error);
                whole[r] = now_seconds() - t0;
            }
        }
    }
    if (status == PYDNET_OK) {
        double *column = malloc((size_t)repeats * sizeof(double));
        if (column == NULL) {
            status = pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
        } else {
            for (int32_t l = 0; l < layers; l++) {
                for (int32_t r = 0; r < repeats; r++) {
                    column[r] = times[(size_t)r * (size_t)layers + (size_t)l];
                }
                all[l].median_ms = 1e3 * pyd_median(column, (size_t)repeats);
                if (l < max_rows) {
                    rows[l] = all[l];
                }
            }
            free(column);
            *row_count = layers;
            *total_median_ms = 1e3 * pyd_median(whole, (size_t)repeats);
        }
    }
    free(out);
    free(times);
    free(all);
    return status == PYDNET_OK ? pyd_set_ok(error) : status;
}

