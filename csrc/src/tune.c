/* tune.c: pydnet_measure_plan, the plan of this machine, from level-1 passes of the model
 * loaded once per candidate and profiled (api.c, profile.c), in alternating rounds so that a slow
 * spell of a shared machine falls on every candidate alike. First the algorithm of every
 * stride-1 layer (one model per algorithm, each layer taking the fastest), then, with those
 * algorithms, the band height of every band-fused chain (one model per band candidate); each
 * keeps the library's own rule unless another candidate beats it by MARGIN in most rounds. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "error.h"

#define MAX_CANDIDATES 4
/* A candidate replaces the library's rule (plan.c, prepack.c) only if it takes less than this
 * share of the rule's time in most rounds, each round comparing passes run seconds apart: on a
 * noisy machine a plain minimum flips on noise, and the rule is right more often than not. */
#define MARGIN 0.97
#define MAX_ROUNDS 100
#define MAX_ROWS 128    /* more than the deepest pass's rows */
#define MAX_CHAINS 12   /* an encoder level and a decoder a level */

#define ALGORITHMS 4
static const int32_t algorithm_conv[ALGORITHMS] = {PYDNET_CONV_IM2COL, PYDNET_CONV_WINOGRAD_F2,
                                                   PYDNET_CONV_WINOGRAD_F4,
                                                   PYDNET_CONV_WINOGRAD_F6};

typedef struct measurement {
    int32_t candidates;
    pydnet_model *model[MAX_CANDIDATES];
    pydnet_workspace *workspace[MAX_CANDIDATES];
    pydnet_layer_profile rows[MAX_CANDIDATES][MAX_ROWS];
    double best[MAX_CANDIDATES][MAX_ROWS];  /* the least of the rounds' times, ms */
    double (*times)[MAX_CANDIDATES][MAX_ROWS]; /* [round]: each round's times, ms */
    int32_t row_count, rounds;
} measurement;

static void release(measurement *t) {
    for (int c = 0; c < MAX_CANDIDATES; c++) {
        pydnet_workspace_free(t->workspace[c]);
        pydnet_free(t->model[c]);
        t->workspace[c] = NULL;
        t->model[c] = NULL;
    }
}

/* Loads candidate c with `options` (its conv and plan set by the caller). */
static pydnet_status load(measurement *t, int c, const void *data, size_t size,
                          const pydnet_options *options, pydnet_error *error) {
    pydnet_status status = pydnet_load_from_memory(data, size, options, &t->model[c], error);
    if (status == PYDNET_OK) {
        status = pydnet_workspace_create(t->model[c], &t->workspace[c], error);
    }
    return status;
}

/* The rows of every candidate's pass, timed in `rounds` rounds that alternate the candidates. */
static pydnet_status time_rows(measurement *t, const float *image, int32_t height, int32_t width,
                               int32_t rounds, pydnet_error *error) {
    for (int c = 0; c < t->candidates; c++) {
        for (int32_t l = 0; l < MAX_ROWS; l++) {
            t->best[c][l] = HUGE_VAL;
        }
    }
    for (int32_t r = 0; r < rounds; r++) {
        for (int c = 0; c < t->candidates; c++) {
            int32_t count = 0;
            double total = 0.0;
            const pydnet_status status =
                pydnet_profile(t->model[c], t->workspace[c], image, height, width, 1, 2,
                               t->rows[c], MAX_ROWS, &count, &total, error);
            if (status != PYDNET_OK) {
                return status;
            }
            if (count > MAX_ROWS || (c > 0 && count != t->row_count)) {
                return pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED,
                                     "the passes to compare have %d and %d rows",
                                     (int)t->row_count, (int)count);
            }
            t->row_count = count;
            for (int32_t l = 0; l < count; l++) {
                const double ms = t->rows[c][l].mean_ms;
                t->best[c][l] = ms < t->best[c][l] ? ms : t->best[c][l];
                t->times[r][c][l] = ms;
            }
        }
    }
    t->rounds = rounds;
    return PYDNET_OK;
}

/* The time of candidate c's rows that `member` accepts (all of them: NULL), row `only` alone
 * if it is not negative, in round r, or the sum of their least over the rounds (r < 0);
 * *members counts them. */
typedef int member_fn(const pydnet_layer_profile *row, const void *context);

static double rows_ms(const measurement *t, int r, int c, member_fn *member, const void *context,
                      int32_t only, int32_t *members) {
    double sum = 0.0;
    *members = 0;
    for (int32_t l = only >= 0 ? only : 0; l < (only >= 0 ? only + 1 : t->row_count); l++) {
        if (member == NULL || member(&t->rows[c][l], context)) {
            sum += r < 0 ? t->best[c][l] : t->times[r][c][l];
            (*members)++;
        }
    }
    return sum;
}

/* 1 if candidate c beats candidate `ruled` by the margin in most rounds, on the rows chosen. */
static int beats(const measurement *t, int c, int ruled, member_fn *member, const void *context,
                 int32_t only) {
    int32_t wins = 0, n = 0;
    for (int r = 0; r < t->rounds; r++) {
        const double mine = rows_ms(t, r, c, member, context, only, &n);
        const double rule = rows_ms(t, r, ruled, member, context, only, &n);
        wins += n > 0 && mine < MARGIN * rule;
    }
    return 2 * wins > t->rounds;
}

/* Appends ",name=value" (no comma first) to plan; -1 if it does not fit. */
static int append(char *plan, size_t plan_size, const char *name, const char *value) {
    const size_t length = strlen(plan);
    const int w = snprintf(plan + length, plan_size - length, "%s%s=%s", length > 0 ? "," : "",
                           name, value);
    if (w < 0 || (size_t)w >= plan_size - length) {
        plan[length] = '\0';
        return -1;
    }
    return 0;
}

/* The algorithm (its index in algorithm_conv) that `rule`, a pydnet_get_plan string, gives
 * layer `name`; 0 (im2col) if it does not list it. */
static int rule_algorithm(const char *rule, const char *name) {
    const size_t n = strlen(name);
    for (const char *at = rule; (at = strstr(at, name)) != NULL; at += n) {
        if ((at == rule || at[-1] == ',') && at[n] == '=') {
            const char *value = at + n + 1;
            for (int a = 1; a < ALGORITHMS; a++) {
                const char *algorithm = pydnet_conv_name(algorithm_conv[a]);
                if (strncmp(value, algorithm, strlen(algorithm)) == 0) {
                    return a;
                }
            }
            return 0;
        }
    }
    return 0;
}

/* A band-fused chain of the pass: its name in the plan and its candidate bands. */
typedef struct chain {
    char name[32];          /* "pyramid.conv1", "L1.estimator" */
    int32_t bands[MAX_CANDIDATES], count;
} chain;

/* A row of chain `context` (its name) that ran band-fused. */
static int chain_member(const pydnet_layer_profile *row, const void *context) {
    const char *name = context;
    return strncmp(row->name, name, strlen(name)) == 0 && strstr(row->kernel, ", band ") != NULL;
}

/* The chains of a profile's rows (the fused ones show ", band N" in their kernel) and their
 * candidate bands: the rule's (plan.c), then multiples of the chain's tile (every member's
 * output tile) from 4 rows to a quarter of the map, spread, as the rule's own range. */
static int32_t find_chains(const pydnet_layer_profile *rows, int32_t count, chain *chains) {
    int32_t n = 0;
    for (int32_t l = 0; l < count; l++) {
        const char *band = strstr(rows[l].kernel, ", band ");
        if (band == NULL) {
            continue;
        }
        /* the chain's name: the layer's without "a"/"b" or ".disp<j>" */
        char name[32];
        snprintf(name, sizeof name, "%s", rows[l].name);
        char *cut = strstr(name, ".disp");
        if (cut != NULL) {
            *cut = '\0';
        } else if (strlen(name) > 0) {
            name[strlen(name) - 1] = '\0';
        }
        if (n > 0 && strcmp(chains[n - 1].name, name) == 0) {
            continue; /* a later member of the chain just found */
        }
        if (n == MAX_CHAINS) {
            break;
        }
        chain *c = &chains[n++];
        snprintf(c->name, sizeof c->name, "%s", name);
        /* the members' Winograd tiles (2, 4, 6): the least common multiple of theirs */
        int32_t tile = 1;
        for (int32_t j = l; j < count && chain_member(&rows[j], name); j++) {
            const char *f = strstr(rows[j].kernel, "winograd F");
            const int32_t digit = f != NULL ? f[strlen("winograd F")] - '0' : 1;
            const int32_t m = digit >= 1 && digit <= 9 ? digit : 1;
            int32_t lcm = tile;
            while (lcm % m != 0) {
                lcm += tile;
            }
            tile = lcm;
        }
        const int32_t rule = atoi(band + strlen(", band "));
        const int32_t least = (4 + tile - 1) / tile, most = rows[l].height / 4 / tile;
        c->bands[0] = rule;
        c->count = 1;
        const int32_t span = most - least;
        for (int32_t k = 0; k < 3 && span >= 0; k++) {
            const int32_t b = tile * (least + (span * k + 1) / 3);
            int seen = 0;
            for (int32_t i = 0; i < c->count; i++) {
                seen |= c->bands[i] == b;
            }
            if (!seen && b > 0) {
                c->bands[c->count++] = b;
            }
        }
    }
    return n;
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
    if (rounds < 1 || rounds > MAX_ROUNDS) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "rounds is %d; use 1..%d (5 for a shared machine)", (int)rounds,
                             MAX_ROUNDS);
    }
    pydnet_options opts;
    pydnet_options_init(&opts);
    if (options != NULL) {
        opts = *options;
    }
    opts.plan = NULL;
    measurement *t = calloc(1, sizeof *t);
    chain *chains = calloc(MAX_CHAINS, sizeof *chains);
    char *trial = malloc(PYDNET_PLAN_SIZE), *rule = malloc(PYDNET_PLAN_SIZE);
    float *image = NULL;
    if (t != NULL) {
        t->times = malloc((size_t)rounds * sizeof *t->times);
    }
    if (t == NULL || t->times == NULL || chains == NULL || trial == NULL || rule == NULL) {
        if (t != NULL) {
            free(t->times);
        }
        free(t);
        free(chains);
        free(trial);
        free(rule);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    /* The rule's algorithms, which a candidate must beat by the margin. */
    opts.conv = PYDNET_CONV_AUTO;
    pydnet_status status = load(t, 0, data, size, &opts, error);
    if (status == PYDNET_OK) {
        pydnet_get_plan(t->model[0], rule, PYDNET_PLAN_SIZE);
    }
    release(t);
    /* Phase 1: one model per algorithm. */
    t->candidates = ALGORITHMS;
    for (int c = 0; c < ALGORITHMS && status == PYDNET_OK; c++) {
        opts.conv = algorithm_conv[c];
        status = load(t, c, data, size, &opts, error);
    }
    if (status == PYDNET_OK) {
        pydnet_info info;
        pydnet_get_info(t->model[0], &info);
        if (net_height == 0 && net_width == 0) {
            net_height = info.input_height;
            net_width = info.input_width;
        }
        if (net_height <= 0 || net_width <= 0 || net_height > PYDNET_MAX_INPUT_SIDE ||
            net_width > PYDNET_MAX_INPUT_SIDE) {
            status = pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                   "network input size %dx%d: give positive multiples of %d, at "
                                   "most %d",
                                   (int)net_height, (int)net_width, 1 << info.num_levels,
                                   PYDNET_MAX_INPUT_SIDE);
        }
    }
    const size_t pixels = status == PYDNET_OK ? (size_t)net_height * (size_t)net_width : 0;
    if (status == PYDNET_OK) {
        image = malloc(pixels * 3 * sizeof(float));
        if (image == NULL) {
            status = pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
        }
    }
    if (status == PYDNET_OK) {
        /* Any image times the same: a fixed pattern in [0, 1] (no denormals, no NaNs). */
        for (size_t i = 0; i < pixels * 3; i++) {
            image[i] = (float)((i * 37) % 256) / 255.0f;
        }
        status = time_rows(t, image, net_height, net_width, rounds, error);
    }
    for (int32_t l = 0; l < t->row_count && status == PYDNET_OK; l++) {
        /* A stride-1 convolution is what the Winograd candidates run by Winograd. */
        const pydnet_layer_profile *wino = &t->rows[1][l];
        if (strncmp(wino->kernel, "winograd", strlen("winograd")) != 0) {
            continue;
        }
        const int ruled = rule_algorithm(rule, wino->name);
        int best = ruled;
        for (int c = 0; c < ALGORITHMS; c++) {
            if (c != ruled && beats(t, c, ruled, NULL, NULL, l) &&
                t->best[c][l] < t->best[best][l]) {
                best = c;
            }
        }
        if (append(plan, plan_size, wino->name, pydnet_conv_name(algorithm_conv[best])) != 0) {
            status = pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED, "the plan does not fit");
        }
    }
    release(t);
    /* Phase 2: with those algorithms, one model per band candidate of every fused chain. */
    int32_t chain_count = 0;
    if (status == PYDNET_OK) {
        opts.conv = PYDNET_CONV_AUTO;
        opts.plan = plan;
        t->candidates = 1;
        status = load(t, 0, data, size, &opts, error);
        int32_t count = 0;
        double total = 0.0;
        if (status == PYDNET_OK) {
            status = pydnet_profile(t->model[0], t->workspace[0], image, net_height, net_width,
                                    1, 1, t->rows[0], MAX_ROWS, &count, &total, error);
        }
        if (status == PYDNET_OK) {
            chain_count = find_chains(t->rows[0], count < MAX_ROWS ? count : MAX_ROWS, chains);
        }
        release(t);
    }
    int32_t candidates = 0;
    for (int32_t k = 0; k < chain_count; k++) {
        candidates = chains[k].count > candidates ? chains[k].count : candidates;
    }
    if (status == PYDNET_OK && candidates > 1) {
        t->candidates = candidates;
        for (int c = 0; c < candidates && status == PYDNET_OK; c++) {
            snprintf(trial, PYDNET_PLAN_SIZE, "%s", plan);
            for (int32_t k = 0; k < chain_count; k++) {
                const chain *ch = &chains[k];
                char value[16];
                snprintf(value, sizeof value, "rows%d",
                         (int)ch->bands[c < ch->count ? c : ch->count - 1]);
                if (append(trial, PYDNET_PLAN_SIZE, ch->name, value) != 0) {
                    status = pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED,
                                           "the plan does not fit");
                }
            }
            opts.plan = trial;
            if (status == PYDNET_OK) {
                status = load(t, c, data, size, &opts, error);
            }
        }
        if (status == PYDNET_OK) {
            status = time_rows(t, image, net_height, net_width, rounds, error);
        }
        for (int32_t k = 0; k < chain_count && status == PYDNET_OK; k++) {
            /* the chain's time: its members' rows */
            const chain *ch = &chains[k];
            int32_t best = ch->bands[0], n = 0;
            double least = rows_ms(t, -1, 0, chain_member, ch->name, -1, &n);
            for (int c = 1; c < ch->count; c++) {
                const double mine = rows_ms(t, -1, c, chain_member, ch->name, -1, &n);
                if (n > 0 && mine < least && beats(t, c, 0, chain_member, ch->name, -1)) {
                    best = ch->bands[c];
                    least = mine;
                }
            }
            char value[16];
            snprintf(value, sizeof value, "rows%d", (int)best);
            if (append(plan, plan_size, ch->name, value) != 0) {
                status = pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED, "the plan does not fit");
            }
        }
        release(t);
    }
    if (status != PYDNET_OK) {
        plan[0] = '\0';
    }
    free(image);
    free(t->times);
    free(t);
    free(chains);
    free(trial);
    free(rule);
    return status == PYDNET_OK ? pyd_set_ok(error) : status;
}
