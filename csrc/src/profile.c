/* profile.c: pydnet_profile, the per-layer time of a pass, measured inside the library when each
 * layer ends (all its threads done), and the time of the pass outside its layers. */
#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c11 */

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "error.h"
#include "forward.h"

static double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Row 0 is the pass outside its layers (pyd_run's checks of the arguments and the frame, its
 * plan, the moments between layers); the layers follow from row 1. */
#define FIRST_LAYER_ROW 1

typedef struct profile_state {
    pydnet_layer_profile *rows;     /* one run's rows */
    double *times;                  /* [repeat][row] seconds */
    int32_t row, rows_count, repeat;
    const pyd_plan *plan;           /* the pass's: its band groups */
} profile_state;

static void record_layer(void *state, const pyd_step *step, const float *data, double seconds) {
    (void)data;
    profile_state *ps = state;
    if (ps->row < ps->rows_count) {
        ps->times[(size_t)ps->repeat * (size_t)ps->rows_count + (size_t)ps->row] = seconds;
        if (ps->repeat == 0) {
            pydnet_layer_profile *row = &ps->rows[ps->row];
            snprintf(row->name, sizeof row->name, "%s", step->name);
            /* "im2col 14x32__avx512": the algorithm and the micro-kernel's tile and ISA */
            const char *shape = "";
            if (step->ukernel != NULL) {
                const char *u = strstr(step->ukernel->name, "ukernel_");
                shape = u != NULL ? u + strlen("ukernel_") : step->ukernel->name;
            } else if (step->dot != NULL) {
                shape = step->dot->name + strlen("pyd_"); /* "dot3x3__avx2" */
            }
            char band[24] = "";
            if (step->group >= 0) {
                snprintf(band, sizeof band, ", band %d", (int)ps->plan->groups[step->group].band);
            } else if (step->ws) {
                snprintf(band, sizeof band, ", by block");
            }
            snprintf(row->kernel, sizeof row->kernel, "%s%s%s%s", step->algorithm,
                     *shape != '\0' ? " " : "", shape, band);
            row->height = step->out_height;
            row->width = step->out_width;
            row->channels = step->out_channels;
            row->macs = step->macs;
        }
    }
    ps->row++;
}

/* A round: a profiled pass and a whole one, and the time of both. */
typedef struct round_time {
    double seconds;
    int32_t repeat;
} round_time;

static int compare_rounds(const void *a, const void *b) {
    const double x = ((const round_time *)a)->seconds, y = ((const round_time *)b)->seconds;
    return (x > y) - (x < y);
}

static double row_sum(const double *row, int32_t count) {
    double sum = 0.0;
    for (int32_t l = 0; l < count; l++) {
        sum += row[l];
    }
    return sum;
}

pydnet_status pydnet_profile(const pydnet_model *model, pydnet_workspace *workspace,
                             const float *image, int32_t height, int32_t width, int32_t level,
                             int32_t repeats, pydnet_layer_profile *rows, int32_t max_rows,
                             int32_t *row_count, double *total_ms, pydnet_error *error) {
    if ((rows == NULL && max_rows > 0) || row_count == NULL || total_ms == NULL ||
        max_rows < 0 || repeats < 1 || repeats > 100000) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "row_count and total_ms must not be NULL, rows only when "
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
    /* A row for the pass outside its layers, then a row per step of the pass's plan. */
    pyd_plan plan;
    pyd_make_plan(model, height, width, level, height, width, 0, 1, 0, &plan);
    const int32_t count = FIRST_LAYER_ROW + plan.step_count;
    const size_t out_floats = (size_t)height * (size_t)width;
    float *out = malloc(out_floats * sizeof(float));
    double *times = malloc((size_t)repeats * ((size_t)count + 1) * sizeof(double));
    round_time *rounds = malloc((size_t)repeats * sizeof *rounds);
    pydnet_layer_profile *all = calloc((size_t)count, sizeof *all);
    if (out == NULL || times == NULL || rounds == NULL || all == NULL) {
        free(out);
        free(times);
        free(rounds);
        free(all);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    snprintf(all[0].name, sizeof all[0].name, "%s", "pass");
    snprintf(all[0].kernel, sizeof all[0].kernel, "%s", "checks, plan, between layers");
    all[0].height = height;
    all[0].width = width;
    all[0].channels = 3;
    const pydnet_frame frame = pyd_image_frame(image, height, width);
    profile_state ps = {all, times, 0, count, 0, &plan};
    const pyd_observer obs = {record_layer, now_seconds, &ps};
    /* One warm-up pass grows the workspace and the caches. */
    status = pyd_run(model, workspace, &frame, height, width, level, out, height, width, NULL,
                     error);
    /* The whole passes alternate with the profiled ones (each first in every other round), so
     * that both sample the same moments of the machine: timed in two runs one after the other,
     * a host whose speed changed in between made the rows sum to 118% of the total. */
    double *whole = times + (size_t)repeats * (size_t)count;
    for (int32_t r = 0; r < repeats && status == PYDNET_OK; r++) {
        for (int32_t half = 0; half < 2 && status == PYDNET_OK; half++) {
            const int profiled = (half + r) % 2 == 0;
            double *row = times + (size_t)r * (size_t)count;
            ps.repeat = r;
            ps.row = FIRST_LAYER_ROW;
            const double t0 = now_seconds();
            status = pyd_run(model, workspace, &frame, height, width, level, out, height, width,
                             profiled ? &obs : NULL, error);
            const double seconds = now_seconds() - t0;
            if (status != PYDNET_OK) {
                break;
            }
            if (!profiled) {
                whole[r] = seconds;
                continue;
            }
            /* Row 0: what the layers' rows leave of the pass. */
            const double layers = row_sum(row + FIRST_LAYER_ROW, count - FIRST_LAYER_ROW);
            row[0] = seconds > layers ? seconds - layers : 0.0;
        }
        if (status == PYDNET_OK) {
            const double *row = times + (size_t)r * (size_t)count;
            rounds[r] = (round_time){row_sum(row, count) + whole[r], r};
        }
    }
    if (status == PYDNET_OK) {
        /* Rows and total: their means over the middle half of the rounds ranked by the time of
         * both passes (a quarter, rounded down, left out at each end; so all rounds when fewer
         * than 4). Means over the same rounds add up, where medians of parts do not add up to
         * the median of the wholes (each part's median leaves out its own slow moments: the
         * rows summed to 95-103% of the total); and the same rounds make the profiled and the
         * whole passes sample the same moments of the host. */
        const int32_t lo = repeats / 4, hi = repeats - repeats / 4;
        qsort(rounds, (size_t)repeats, sizeof *rounds, compare_rounds);
        double total = 0.0;
        for (int32_t k = lo; k < hi; k++) {
            total += whole[rounds[k].repeat];
        }
        for (int32_t l = 0; l < count; l++) {
            double sum = 0.0;
            for (int32_t k = lo; k < hi; k++) {
                sum += times[(size_t)rounds[k].repeat * (size_t)count + (size_t)l];
            }
            all[l].mean_ms = 1e3 * sum / (double)(hi - lo);
            if (l < max_rows) {
                rows[l] = all[l];
            }
        }
        *row_count = count;
        *total_ms = 1e3 * total / (double)(hi - lo);
    }
    free(out);
    free(times);
    free(rounds);
    free(all);
    return status == PYDNET_OK ? pyd_set_ok(error) : status;
}
