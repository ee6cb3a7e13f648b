/* plan.c: the workspace plan of a forward pass (plan.h), pydnet_workspace_size, and the checks of
 * a pass's level and size. */
#include <stdio.h>
#include <string.h>

#include "../common/aligned_alloc.h"
#include "error.h"
#include "plan.h"

static uint64_t align_up(uint64_t n) {
    return (n + PYD_ALIGNMENT - 1) / PYD_ALIGNMENT * PYD_ALIGNMENT;
}

static uint64_t max_size(uint64_t a, uint64_t b) { return a > b ? a : b; }

static size_t conv_scratch(const pyd_conv_layer *c) {
    if (c->algorithm == PYD_CONV_ALGORITHM_IM2COL) {
        return pyd_conv3x3_scratch_floats(c->in_channels, c->ukernel->mr);
    }
    const size_t blocks = pyd_wino_scratch_floats((int32_t)c->algorithm, c->in_channels,
                                                  c->out_channels, c->ukernel->mr);
    const size_t weights = pyd_wino_weights_scratch_floats((int32_t)c->algorithm, c->ukernel->nr);
    return blocks > weights ? blocks : weights;
}

/* Output size and leading pad of a 3x3 convolution under a padding convention. */
static void conv3x3_geometry(int32_t in, int32_t stride, int32_t padding, int32_t *out,
                             int32_t *pad_before) {
    if (padding == PYDNET_PADDING_TF_SAME) {
        /* TensorFlow 'SAME': out = ceil(in / s), the odd pad pixel after. */
        *out = (in + stride - 1) / stride;
        int32_t total = (*out - 1) * stride + 3 - in;
        *pad_before = (total > 0 ? total : 0) / 2;
    } else {
        *out = (in + 2 - 3) / stride + 1;
        *pad_before = 1;
    }
}

static pyd_step *add_step(pyd_plan *p, pyd_step_kind kind, const char *name, uint64_t in,
                          uint64_t out) {
    pyd_step *s = &p->steps[p->step_count++];
    memset(s, 0, sizeof *s);
    s->kind = kind;
    s->group = -1;
    snprintf(s->name, sizeof s->name, "%s", name);
    s->in = in;
    s->out = out;
    return s;
}

/* A 3x3 convolution of layer c on an in_height x in_width input of in_stride floats a pixel. */
static void add_conv(const pydnet_model *m, pyd_plan *p, const char *name, const pyd_conv_layer *c,
                     uint64_t in, int32_t in_height, int32_t in_width, int32_t in_stride,
                     uint64_t out, int32_t out_stride, int32_t activation) {
    pyd_step *s = add_step(p, PYD_STEP_CONV, name, in, out);
    s->algorithm = c->algorithm == PYD_CONV_ALGORITHM_WINOGRAD_F6   ? "winograd F6"
                   : c->algorithm == PYD_CONV_ALGORITHM_WINOGRAD_F4 ? "winograd F4"
                   : c->algorithm == PYD_CONV_ALGORITHM_WINOGRAD_F2 ? "winograd F2"
                                                                    : "im2col";
    s->ukernel = c->ukernel;
    s->conv = c;
    s->in_height = in_height;
    s->in_width = in_width;
    s->in_stride = in_stride;
    conv3x3_geometry(in_height, c->stride, m->info.padding, &s->out_height, &s->pad_top);
    conv3x3_geometry(in_width, c->stride, m->info.padding, &s->out_width, &s->pad_left);
    s->out_channels = c->out_channels;
    s->out_stride = out_stride;
    s->activation = activation;
    s->macs = (int64_t)s->out_height * s->out_width * 9 * c->in_channels * c->out_channels;
}

/* Whether a pass at `level` runs level k's last decoder layer on channel 0 alone: at the output
 * level, where the head reads nothing else (pyd_conv_layer.channel0), unless a layer hook sees
 * every layer's whole output (fuse = 0). */
static int channel0_at(const pydnet_model *m, int32_t k, int32_t level, int fuse) {
    return fuse && k == level && m->decoder[k - 1][3].channel0 != NULL;
}

static int32_t gcd(int32_t a, int32_t b) { return b == 0 ? a : gcd(b, a % b); }

static uint64_t div_up(uint64_t a, uint64_t b) { return (a + b - 1) / b; }

/* The share of micro-kernel rows doing useful work when a band of `band` rows of each member's
 * output (w wide) runs on `threads` threads, weighted by the members' multiply-accumulates. A
 * band's Winograd tiles (or im2col pixels) fill whole micro-kernel rows only if their count is
 * a multiple of MR, and those rows are shared among the threads: 43 F(6,3) tiles a row of 256
 * pixels fill 4 rows of 14 (77%), three tile rows 10 (92%). */
static double band_utilization(const pyd_conv_layer *const *chain, int32_t count, int32_t band,
                               int32_t w, uint64_t threads) {
    double useful = 0.0, weight = 0.0;
    for (int32_t j = 0; j < count; j++) {
        const pyd_conv_layer *c = chain[j];
        const uint64_t m = c->algorithm == PYD_CONV_ALGORITHM_IM2COL ? 1 : (uint64_t)c->algorithm;
        /* every member's output has the last one's size: those past the first have stride 1 */
        const uint64_t tiles = div_up((uint64_t)w, m) * div_up((uint64_t)band, m);
        const uint64_t mr = c->ukernel->mr, per_thread = div_up(div_up(tiles, mr), threads);
        const double macs = (double)c->in_channels * (double)c->out_channels;
        useful += macs * (double)tiles / (double)(per_thread * threads * mr);
        weight += macs;
    }
    return useful / weight;
}

/* The band of a chain of layers with h x w outputs whose intermediate outputs (all but the last
 * layer's) take row_bytes a row, or 0 to run it layer by layer: the smallest multiple of every
 * member's output tile (whole Winograd tiles in every band), from a sixteenth of the map (and 4
 * rows) to a quarter (at most 16 bands: each costs every member a handoff to the threads), that
 * keeps 90% of the micro-kernels' rows busy (band_utilization: a thinner band computes more
 * padding than it saves memory traffic), else the busiest above 75%, on one thread and on two
 * (this machine's cores). Not on the model's thread count: the band sets how every output is
 * computed, which must not depend on the threads. A 256x512 input's level-1 decoder gets 18
 * rows, 4.1 MB of band buffers: the two 2 MiB L2s of this machine. Chains whose intermediates
 * take at most 8 MiB run whole, and so do those whose bands would keep fewer than 75% of the
 * rows busy: at 256x512 the level-2 decoder (6.3 MB) ran 8-13% slower in bands (a handoff to
 * the threads per member and band, on maps that mostly stay in L3 anyway), while the level-1
 * decoder (25 MB) costs 0-2%, for 12 MB less memory. On wider maps a sixteenth of the rows
 * would take more than those L2s: the bands are thinner there, as many rows as BAND_BYTES holds
 * (rounded down to whole tiles, one tile at least; the busiest of those, even below 75%). At
 * 512x1024 the level-1 decoder's 18 rows take 7.1 MB, its 6 rows 2.4 MB. Medians of 15
 * alternating rounds of 3 passes on a Zen 5 whose host was busy (its other tenants share the
 * L3): at 512x1024, 18 rows took 1.35-1.44x the time of 6 at 1 thread, 1.00-1.07x at 2; at
 * 448x640 (6 rows there too) 0.97-1.16x; at 1024x2048, 36 rows 1.25x, at 1 and 2 threads.
 * `planned`, a band from the model's plan (model.h), overrides the rule: pydnet_measure_plan
 * measures the band on the machine. */
#define BAND_BYTES ((uint64_t)4 << 20)

static int32_t chain_band(const pyd_conv_layer *const *chain, int32_t count, int32_t h, int32_t w,
                          uint64_t row_bytes, int32_t planned) {
    int32_t tile = 1;
    for (int32_t j = 0; j < count; j++) {
        const pyd_conv_layer *c = chain[j];
        const int32_t t = c->algorithm == PYD_CONV_ALGORITHM_IM2COL ? 1 : (int32_t)c->algorithm;
        tile = tile / gcd(tile, t) * t;
        if (j > 0 && c->stride != 1) {
            return 0; /* a member past the first reads a band buffer: stride 1 only */
        }
    }
    if (planned != 0) {
        /* The plan's band (pydnet_options.plan), in whole tiles; one band of the whole map, or
         * none, is the layer-by-layer pass. */
        const int32_t band = planned > 0 ? (planned + tile - 1) / tile * tile : h;
        return band < h ? band : 0;
    }
    if ((uint64_t)h * row_bytes <= ((uint64_t)8 << 20)) {
        return 0;
    }
    const int32_t least = h / 16 > 4 ? h / 16 : 4;
    int32_t band = tile * (int32_t)div_up((uint64_t)least, (uint64_t)tile), most = h / 4;
    double best_utilization = 0.75;
    /* Rows of intermediates BAND_BYTES holds, in whole tiles. Where that is less than a quarter
     * of the map it bounds the band, down to one tile, and a band within it, however busy, is
     * taken over none (the whole map's layers, past the budget many times). */
    const uint64_t fit = BAND_BYTES / row_bytes;
    const int32_t budget = (int32_t)(fit < (uint64_t)h ? fit : (uint64_t)h) / tile * tile;
    if (budget < most) {
        band = budget < band ? tile * (int32_t)div_up(4, (uint64_t)tile) : band;
        most = budget > band ? budget : band;
        best_utilization = 0.0;
    }
    int32_t best = 0;
    for (; band <= most && band * 4 <= h; band += tile) {
        const double one = band_utilization(chain, count, band, w, 1);
        const double two = band_utilization(chain, count, band, w, 2);
        const double u = one < two ? one : two;
        if (u >= 0.9) {
            return band;
        }
        if (u > best_utilization + 1e-6) { /* a tie (up to rounding) keeps the thinner band */
            best = band;
            best_utilization = u;
        }
    }
    return best;
}

void pyd_band_schedule(const pyd_step *steps, int32_t count, int32_t end, int32_t *first,
                       int32_t *done) {
    for (int32_t j = 0; j + 1 < count; j++) {
        /* the first row member j + 1 reads for its next output rows */
        const int32_t keep = done[j + 1] * steps[j + 1].conv->stride - steps[j + 1].pad_top;
        first[j] = keep > first[j] ? (keep < done[j] ? keep : done[j]) : first[j];
    }
    int32_t need = end;
    for (int32_t j = count - 1; j >= 0; j--) {
        const int32_t rows = need < steps[j].out_height ? need : steps[j].out_height;
        done[j] = rows > done[j] ? rows : done[j];
        need = (rows - 1) * steps[j].conv->stride - steps[j].pad_top + 3;
    }
}

/* The buffers of a pass (regions) are laid out by their lifetimes: two that no step uses at the
 * same time may share bytes. Until the layout, a step's `in` and `out` name a region and a byte
 * offset inside it (ref()); pyd_make_plan turns them into workspace offsets at the end. Regions:
 * per level its concat buffer, its conv{i}a output and its decoder's four outputs, a band region
 * per fused group, the resized frame, the threads' scratch, the head's output, and the
 * transformed weights of each Winograd step. */
#define MAX_REGIONS (6 * PYDNET_MAX_LEVELS + 2 * PYDNET_MAX_LEVELS + 3 + PYD_MAX_STEPS)
#define REF_SHIFT 48

typedef struct region {
    uint64_t size;          /* bytes, a multiple of PYD_ALIGNMENT */
    int32_t first, last;    /* the steps that use it (a group's: all of them); first > last: none */
    uint64_t offset;
} region;

typedef struct layout {
    int32_t count;
    region regions[MAX_REGIONS];
} layout;

static int32_t new_region(layout *l, uint64_t bytes) {
    region *r = &l->regions[l->count];
    *r = (region){.size = align_up(bytes), .first = INT32_MAX, .last = -1, .offset = 0};
    return l->count++;
}

/* Far below PYD_PLAN_INPUT and PYD_PLAN_OUTPUT: a region id takes 15 bits, an offset 48. */
static uint64_t ref(int32_t region, uint64_t offset) {
    return ((uint64_t)(region + 1) << REF_SHIFT) | offset;
}

static int is_ref(uint64_t where) { return where != PYD_PLAN_INPUT && where != PYD_PLAN_OUTPUT; }

static region *region_of(layout *l, uint64_t where) {
    return &l->regions[(where >> REF_SHIFT) - 1];
}

static void use(layout *l, uint64_t where, int32_t first, int32_t last) {
    if (is_ref(where)) {
        region *r = region_of(l, where);
        r->first = first < r->first ? first : r->first;
        r->last = last > r->last ? last : r->last;
    }
}

static int lives_overlap(const region *a, const region *b) {
    return a->first <= b->last && b->first <= a->last;
}

/* Places the used regions in `order`, each at the start of the smallest gap it fits between the
 * regions placed before it that live at the same time, else past them. Returns the bytes of the
 * layout. */
static uint64_t place(layout *l, const int32_t *order, int32_t n) {
    int32_t placed[MAX_REGIONS]; /* in offset order */
    uint64_t total = 0;
    for (int32_t i = 0; i < n; i++) {
        region *r = &l->regions[order[i]];
        uint64_t at = 0, best = UINT64_MAX, best_gap = UINT64_MAX;
        for (int32_t j = 0; j < i; j++) {
            const region *q = &l->regions[placed[j]];
            if (!lives_overlap(r, q)) {
                continue;
            }
            if (q->offset >= at + r->size && q->offset - at < best_gap) {
                best = at;
                best_gap = q->offset - at;
            }
            at = q->offset + q->size > at ? q->offset + q->size : at;
        }
        r->offset = best != UINT64_MAX ? best : at;
        total = r->offset + r->size > total ? r->offset + r->size : total;
        int32_t k = i;
        for (; k > 0 && l->regions[placed[k - 1]].offset > r->offset; k--) {
            placed[k] = placed[k - 1];
        }
        placed[k] = order[i];
    }
    return total;
}

/* Appends region i to `order` (of *n) unless it is there, keeping [from, *n) largest first. */
static void add_in_size_order(const layout *l, int32_t *order, int32_t *n, int32_t from,
                              int32_t i) {
    for (int32_t j = 0; j < *n; j++) {
        if (order[j] == i) {
            return;
        }
    }
    int32_t k = (*n)++;
    for (; k > from && l->regions[order[k - 1]].size < l->regions[i].size; k--) {
        order[k] = order[k - 1];
    }
    order[k] = i;
}

/* The offsets of the used regions by the better of the two greedy orders of Pisarchyk and Lee
 * ("Efficient memory management for deep neural net inference", 2020): by size, the largest
 * first; by breadth, the regions of the step with most bytes live first, then those of the
 * next. By size alone, the threads' scratch, which lives throughout, came last at level 1 and
 * took 0.9 MB more than the 9.4 MB that the pass holds at its fullest step. Returns the bytes of
 * the whole layout. */
static uint64_t lay_out(layout *l, int32_t steps) {
    int32_t by_size[MAX_REGIONS], by_breadth[MAX_REGIONS], n = 0, m = 0;
    for (int32_t i = 0; i < l->count; i++) {
        if (l->regions[i].first <= l->regions[i].last) { /* else unused: a map a band replaced */
            add_in_size_order(l, by_size, &n, 0, i);
        }
    }
    uint64_t live[PYD_MAX_STEPS] = {0};
    int32_t step_order[PYD_MAX_STEPS];
    for (int32_t s = 0; s < steps; s++) {
        for (int32_t i = 0; i < n; i++) {
            const region *r = &l->regions[by_size[i]];
            live[s] += r->first <= s && s <= r->last ? r->size : 0;
        }
        int32_t k = s;
        for (; k > 0 && live[step_order[k - 1]] < live[s]; k--) {
            step_order[k] = step_order[k - 1];
        }
        step_order[k] = s;
    }
    for (int32_t k = 0; k < steps; k++) {
        const int32_t s = step_order[k], from = m;
        for (int32_t i = 0; i < n; i++) {
            const region *r = &l->regions[by_size[i]];
            if (r->first <= s && s <= r->last) {
                add_in_size_order(l, by_breadth, &m, from, by_size[i]);
            }
        }
    }
    const uint64_t breadth = place(l, by_breadth, m);
    const uint64_t size = place(l, by_size, n); /* the offsets are those of the last call */
    return size < breadth ? size : place(l, by_breadth, m);
}

static uint64_t resolve(layout *l, uint64_t where) {
    return is_ref(where) ? region_of(l, where)->offset + (where & (((uint64_t)1 << REF_SHIFT) - 1))
                         : where;
}

/* Makes steps [first, first + count) of p a band-fused group of `band` rows: every member but the
 * last writes a band buffer, in a region of the group's own, sized by running the schedule. */
static void add_group(pyd_plan *p, layout *l, int32_t first, int32_t count, int32_t band) {
    pyd_step *steps = &p->steps[first];
    int32_t start[PYD_MAX_BAND_STEPS] = {0}, done[PYD_MAX_BAND_STEPS] = {0};
    int32_t rows[PYD_MAX_BAND_STEPS] = {0};
    const int32_t height = steps[count - 1].out_height;
    for (int32_t end = 0; end < height;) {
        end = end + band < height ? end + band : height;
        pyd_band_schedule(steps, count, end, start, done);
        for (int32_t j = 0; j < count; j++) {
            rows[j] = done[j] - start[j] > rows[j] ? done[j] - start[j] : rows[j];
        }
    }
    const int32_t g = p->group_count++;
    p->groups[g] = (pyd_band_group){first, count, band};
    const int32_t buffers = new_region(l, 0);
    uint64_t at = 0;
    for (int32_t j = 0; j < count; j++) {
        steps[j].group = g;
        if (j + 1 < count) {
            steps[j].band_rows = rows[j];
            steps[j].out = steps[j + 1].in = ref(buffers, at);
            at += align_up((uint64_t)rows[j] * (uint64_t)steps[j].out_width *
                           (uint64_t)steps[j].out_stride * sizeof(float));
        }
    }
    l->regions[buffers].size = at;
}

/* Marks the Winograd steps whose transformed weights stay in the workspace between passes, the
 * largest first, each if the layout with it still takes at most `budget` bytes: a kept step's
 * weights region lives through the whole pass, so no other buffer shares its bytes. Leaves l
 * laid out and returns its bytes. */
static uint64_t keep_weights(pyd_plan *p, layout *l, uint64_t budget, uint64_t total) {
    int32_t order[PYD_MAX_STEPS], n = 0;
    for (int32_t i = 0; i < p->step_count; i++) {
        if (p->steps[i].weights == 0 || p->steps[i].ws) {
            continue;
        }
        const uint64_t size = region_of(l, p->steps[i].weights)->size;
        int32_t k = n++;
        for (; k > 0 && region_of(l, p->steps[order[k - 1]].weights)->size < size; k--) {
            order[k] = order[k - 1];
        }
        order[k] = i;
    }
    for (int32_t k = 0; k < n && total < budget; k++) {
        region *r = region_of(l, p->steps[order[k]].weights);
        if (total + r->size > budget) {
            continue; /* a region that lives throughout seldom fits in a gap: not tried */
        }
        const int32_t first = r->first, last = r->last;
        r->first = 0;
        r->last = p->step_count - 1;
        const uint64_t with = lay_out(l, p->step_count);
        if (with <= budget) {
            p->steps[order[k]].kept = 1;
            total = with;
        } else {
            r->first = first;
            r->last = last;
        }
    }
    return lay_out(l, p->step_count); /* the offsets of the regions as they stand */
}

void pyd_make_plan(const pydnet_model *m, int32_t height, int32_t width, int32_t level,
                   int32_t out_height, int32_t out_width, int resize_input, int fuse,
                   uint64_t keep_budget, pyd_plan *p) {
    const pydnet_info *d = &m->info;
    const int32_t levels = d->num_levels;
    /* concat[i]: the features of level i and, beside them, the upsampled decoder output of level
     * i + 1. first[i]: the output of conv{i}a; decoder[i][j]: the decoder's layer j. In a
     * band-fused group (conv{i}a and conv{i}b; a decoder's four layers) every layer but the last
     * writes a band buffer instead. */
    layout l = {0};
    int32_t concat[PYDNET_MAX_LEVELS + 1], first[PYDNET_MAX_LEVELS + 1];
    int32_t decoder[PYDNET_MAX_LEVELS + 1][4];
    int32_t concat_stride[PYDNET_MAX_LEVELS + 1];
    int32_t encoder_band[PYDNET_MAX_LEVELS + 1], decoder_band[PYDNET_MAX_LEVELS + 1];
    uint64_t scratch = 0;
    const uint64_t intermediate = (uint64_t)d->decoder_channels[0] + d->decoder_channels[1] +
                                  d->decoder_channels[2];
    memset(p, 0, sizeof *p);
    for (int32_t i = 1; i <= levels; i++) {
        const int32_t h = height >> i, w = width >> i;
        const uint64_t pixels = (uint64_t)h * (uint64_t)w;
        const int32_t c = d->encoder_channels[i - 1];
        /* Only a level whose decoder runs, below the top, receives upsampled channels. */
        concat_stride[i] = c + (i >= level && i < levels ? d->upsampler_channels : 0);
        concat[i] = new_region(&l, pixels * (uint64_t)concat_stride[i] * sizeof(float));
        first[i] = new_region(&l, pixels * (uint64_t)c * sizeof(float));
        const pyd_conv_layer *encoder[2] = {&m->encoder[i - 1][0], &m->encoder[i - 1][1]};
        encoder_band[i] =
            fuse ? chain_band(encoder, 2, h, w, (uint64_t)w * (uint64_t)c * sizeof(float),
                              m->encoder_band[i - 1])
                 : 0;
        scratch = max_size(scratch, conv_scratch(encoder[0]));
        scratch = max_size(scratch, conv_scratch(encoder[1]));
        decoder_band[i] = 0;
        if (i >= level) {
            /* At the output level the last member runs on channel 0 by dot products, a pixel a
             * row of output at a time (channel0_at): no tile to round the band to. */
            pyd_conv_layer direct = m->decoder[i - 1][3];
            direct.algorithm = PYD_CONV_ALGORITHM_IM2COL;
            direct.out_channels = 1;
            const pyd_conv_layer *layers[4] = {
                &m->decoder[i - 1][0], &m->decoder[i - 1][1], &m->decoder[i - 1][2],
                channel0_at(m, i, level, fuse) ? &direct : &m->decoder[i - 1][3]};
            decoder_band[i] =
                fuse ? chain_band(layers, 4, h, w, (uint64_t)w * intermediate * sizeof(float),
                                  m->decoder_band[i - 1])
                     : 0;
            for (int j = 0; j < 4; j++) {
                const uint64_t channels = j == 3 && channel0_at(m, i, level, fuse)
                                              ? 1
                                              : (uint64_t)d->decoder_channels[j];
                decoder[i][j] = new_region(&l, pixels * channels * sizeof(float));
                scratch = max_size(scratch, conv_scratch(layers[j]));
            }
            scratch = max_size(scratch, pyd_conv3x3_channel0_scratch_floats(
                                            m->decoder[i - 1][3].in_channels));
            if (i > level) {
                const pyd_deconv_layer *u = &m->upsampler[i - 1];
                scratch = max_size(scratch, pyd_deconv2x2_scratch_floats(
                                                u->in_channels, u->out_channels, u->ukernel->mr));
            }
        }
    }
    const int conv_head = (d->flags & PYDNET_FLAG_CONV_HEAD) != 0;
    if (conv_head) {
        scratch = max_size(scratch, conv_scratch(&m->head[level - 1]));
    }
    p->scratch_per_thread = align_up(scratch * sizeof(float)) / sizeof(float);
    const int32_t scratch_region =
        new_region(&l, p->scratch_per_thread * (uint64_t)m->threads * sizeof(float));
    const int32_t input_region =
        resize_input ? new_region(&l, (uint64_t)height * (uint64_t)width * 3 * sizeof(float))
                     : -1;
    const int32_t head = new_region(
        &l, (uint64_t)(height >> level) * (uint64_t)(width >> level) * sizeof(float));

    /* Encoder: conv{i}a (stride 2), then conv{i}b into the level's concat buffer. The first
     * layer reads the network input in its own format (8-bit frames in place). */
    char name[sizeof p->steps[0].name];
    uint64_t in = PYD_PLAN_INPUT;
    int32_t in_stride = 3;
    for (int32_t i = 1; i <= levels; i++) {
        const int32_t h = height >> i, w = width >> i, c = d->encoder_channels[i - 1];
        const int32_t step = p->step_count;
        snprintf(name, sizeof name, "pyramid.conv%da", (int)i);
        add_conv(m, p, name, &m->encoder[i - 1][0], in, h * 2, w * 2, in_stride,
                 ref(first[i], 0), c, PYD_ACTIVATION_LEAKY_RELU);
        snprintf(name, sizeof name, "pyramid.conv%db", (int)i);
        add_conv(m, p, name, &m->encoder[i - 1][1], ref(first[i], 0), h, w, c,
                 ref(concat[i], 0), concat_stride[i], PYD_ACTIVATION_LEAKY_RELU);
        if (encoder_band[i] > 0) {
            add_group(p, &l, step, 2, encoder_band[i]);
        }
        in = ref(concat[i], 0);
        in_stride = concat_stride[i];
    }

    /* Decoders from the top level down to `level`. Each reads its concat buffer, whose upsampled
     * channels the level above wrote, and ends in disp6 (no activation). */
    for (int32_t k = levels; k >= level; k--) {
        const int32_t h = height >> k, w = width >> k;
        const int32_t step = p->step_count;
        in = ref(concat[k], 0);
        in_stride = concat_stride[k];
        for (int j = 0; j < 4; j++) {
            snprintf(name, sizeof name, "L%d.estimator.disp%d", (int)k, j + 3);
            const int one = j == 3 && channel0_at(m, k, level, fuse);
            add_conv(m, p, name, &m->decoder[k - 1][j], in, h, w, in_stride,
                     ref(decoder[k][j], 0), one ? 1 : d->decoder_channels[j],
                     j < 3 ? PYD_ACTIVATION_LEAKY_RELU : PYD_ACTIVATION_NONE);
            if (one) {
                pyd_step *s = &p->steps[p->step_count - 1];
                s->algorithm = "channel 0 direct";
                s->ukernel = NULL;
                s->dot = m->dot3x3;
                s->out_channels = 1;
                s->macs /= d->decoder_channels[3];
            }
            in = ref(decoder[k][j], 0);
            in_stride = d->decoder_channels[j];
        }
        if (decoder_band[k] > 0) {
            add_group(p, &l, step, 4, decoder_band[k]);
        }
        if (k > level) {
            /* Into the channels of the level below past its features. */
            const int32_t below = k - 1;
            const pyd_deconv_layer *u = &m->upsampler[k - 1];
            snprintf(name, sizeof name, "L%d.upsampler", (int)k);
            pyd_step *s = add_step(
                p, PYD_STEP_DECONV, name, ref(decoder[k][3], 0),
                ref(concat[below], (uint64_t)d->encoder_channels[below - 1] * sizeof(float)));
            s->algorithm = "deconv gemm";
            s->ukernel = u->ukernel;
            s->deconv = u;
            s->in_height = h;
            s->in_width = w;
            s->in_stride = d->decoder_channels[3];
            s->out_height = 2 * h;
            s->out_width = 2 * w;
            s->out_channels = u->out_channels;
            s->out_stride = concat_stride[below];
            s->activation = PYD_ACTIVATION_LEAKY_RELU;
            s->macs = (int64_t)h * w * 4 * u->in_channels * u->out_channels;
        }
    }

    /* The head on the level's disp6 output, then the resize. A conv head is a 3x3
     * convolution to one channel with a leaky ReLU (output_scale is in its packed weights); the
     * others read channel 0. */
    const int32_t h = height >> level, w = width >> level;
    snprintf(name, sizeof name, "L%d.disparity", (int)level);
    pyd_step *s;
    if (conv_head) {
        add_conv(m, p, name, &m->head[level - 1], ref(decoder[level][3], 0), h, w,
                 d->decoder_channels[3], ref(head, 0), 1, PYD_ACTIVATION_LEAKY_RELU);
    } else {
        s = add_step(p, PYD_STEP_HEAD, name, ref(decoder[level][3], 0), ref(head, 0));
        s->algorithm = (d->flags & PYDNET_FLAG_RELU_HEAD) ? "relu head" : "sigmoid head";
        s->in_height = s->out_height = h;
        s->in_width = s->out_width = w;
        s->in_stride = channel0_at(m, level, level, fuse) ? 1 : d->decoder_channels[3];
        s->out_channels = s->out_stride = 1;
    }
    s = add_step(p, PYD_STEP_RESIZE, "resize", ref(head, 0), PYD_PLAN_OUTPUT);
    s->algorithm = "bilinear resize";
    s->in_height = h;
    s->in_width = w;
    s->in_stride = 1;
    s->out_height = out_height;
    s->out_width = out_width;
    s->out_channels = s->out_stride = 1;

    /* Lifetimes: a group's members run band by band, interleaved, so every buffer a member uses
     * lives through the whole group, its transformed weights too. The resized frame lives until
     * the first layer has read it (the pass resizes it before the first step); the scratch,
     * throughout. */
    for (int32_t i = 0; i < p->step_count; i++) {
        pyd_step *st = &p->steps[i];
        const pyd_band_group *g = st->group >= 0 ? &p->groups[st->group] : NULL;
        const int32_t from = g != NULL ? g->first : i;
        const int32_t to = g != NULL ? g->first + g->count - 1 : i;
        use(&l, st->in == PYD_PLAN_INPUT && input_region >= 0 ? ref(input_region, 0) : st->in,
            from, to);
        use(&l, st->out, from, to);
        const pyd_conv_layer *c = st->kind == PYD_STEP_CONV && st->dot == NULL ? st->conv : NULL;
        if (c != NULL && c->algorithm != PYD_CONV_ALGORITHM_IM2COL) {
            /* A small map's layer outside a group transforms its input into the buffer, not its
             * weights (pyd_wino_ws_job); in 64 bits, as every region: on a 32-bit target the
             * product could wrap. */
            const int32_t a = (int32_t)c->algorithm;
            st->ws = g == NULL && pyd_wino_ws_chosen(a, st->out_height, st->out_width,
                                                     c->in_channels, c->out_channels,
                                                     c->ukernel);
            const uint64_t floats =
                st->ws ? pyd_wino_ws_input_floats(a, st->out_height, st->out_width,
                                                  c->in_channels, c->ukernel->mr)
                       : pyd_wino_packed_floats(a, c->in_channels, c->out_channels,
                                                c->ukernel->nr);
            st->weights = ref(new_region(&l, floats * sizeof(float)), 0);
            use(&l, st->weights, from, to);
        }
    }
    use(&l, ref(scratch_region, 0), 0, p->step_count - 1);
    p->total = lay_out(&l, p->step_count);
    if (keep_budget > p->total) {
        p->total = keep_weights(p, &l, keep_budget, p->total);
    }
    for (int32_t i = 0; i < p->step_count; i++) {
        p->steps[i].in = resolve(&l, p->steps[i].in);
        p->steps[i].out = resolve(&l, p->steps[i].out);
        p->steps[i].weights = p->steps[i].weights != 0 ? resolve(&l, p->steps[i].weights) : 0;
    }
    p->scratch = l.regions[scratch_region].offset;
    p->input = input_region >= 0 ? l.regions[input_region].offset : 0;
}

pydnet_status pyd_check_level(const pydnet_model *model, int32_t level, pydnet_error *error) {
    const int32_t levels = model->info.num_levels, outputs = model->info.output_levels;
    if (level < 1 || level > levels) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "level %d is out of range; this model has levels 1..%d", (int)level,
                             (int)levels);
    }
    if (level > outputs) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "level %d has no output in this model: only levels 1..%d do (its "
                             "file holds their heads alone)",
                             (int)level, (int)outputs);
    }
    return PYDNET_OK;
}

pydnet_status pyd_network_size(const pydnet_model *model, int32_t *height, int32_t *width,
                               pydnet_error *error) {
    if (*height == 0 && *width == 0) {
        *height = model->info.input_height;
        *width = model->info.input_width;
    }
    const int32_t multiple = (int32_t)1 << model->info.num_levels;
    if (*height <= 0 || *width <= 0 || *height % multiple || *width % multiple ||
        *height > PYDNET_MAX_INPUT_SIDE || *width > PYDNET_MAX_INPUT_SIDE) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "network input size %dx%d: height and width must be positive "
                             "multiples of %d, at most %d",
                             (int)*height, (int)*width, (int)multiple, PYDNET_MAX_INPUT_SIDE);
    }
    return PYDNET_OK;
}

pydnet_status pyd_check_image_size(const pydnet_model *model, int32_t height, int32_t width,
                                   pydnet_error *error) {
    if (model == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "model must not be NULL");
    }
    if (height == 0 && width == 0) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "input size 0x0; resize the image to the network size first");
    }
    return pyd_network_size(model, &height, &width, error);
}

size_t pydnet_workspace_size(const pydnet_model *model, int32_t level, int32_t net_height,
                             int32_t net_width) {
    if (model == NULL || pyd_check_level(model, level, NULL) != PYDNET_OK ||
        pyd_network_size(model, &net_height, &net_width, NULL) != PYDNET_OK) {
        return 0;
    }
    /* The larger plan of a frame read in place and a resized one (whose buffer lives only until
     * the first layer has read it, so the layouts may differ either way); the output size does
     * not change it. */
    pyd_plan p;
    pyd_make_plan(model, net_height, net_width, level, 0, 0, 0, 1, 0, &p);
    const uint64_t in_place = p.total;
    pyd_make_plan(model, net_height, net_width, level, 0, 0, 1, 1, 0, &p);
    const uint64_t total = max_size(p.total, in_place);
    if (total > SIZE_MAX - PYD_ALIGNMENT) {
        return 0;
    }
    return (size_t)total + PYD_ALIGNMENT; /* room to align a buffer of any alignment */
}
