/* prepack.c: the load-time half of the engine (as ncnn and XNNPACK do it): the algorithm and
 * micro-kernel of every layer, chosen once, and its weights packed once for them (a Winograd
 * layer's stay untransformed: each pass transforms them into its workspace). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../common/aligned_alloc.h"
#include "error.h"
#include "prepack.h"

/* The algorithm of a layer. Stride-2 layers use im2col.
 * The automatic rule comes from per-layer measurements of the algorithms on this engine
 * (tools/profile.py with $PYDNET_CONV, 2 threads, AVX-512, 256x512 input): Winograd needs enough
 * tiles to amortise its transforms, and its transformed weights take 4x (F(4,3)) or 7x (F(6,3))
 * the memory (in the workspace, while the layer runs: a pass transforms them). Maps under 16
 * pixels a side (at the model's nominal input) keep im2col (at 8 F(4,3) was no faster, and 4x
 * larger; but F(2,3) below); F(4,3) is fastest from 16 to 64 a side (at 16, since the transforms
 * handle partial channel vectors with masked moves, 11% less time for a whole level-3 pass on one
 * thread and 12% on two, in alternating runs), F(6,3) (fewer, larger tiles) by a few percent from
 * 128. With AVX2 (8 lanes) F(6,3) wins from 64 a side: on a Zen 3 EPYC, F(6,3) on the 64x128 maps
 * (conv2b and the level-2 decoder) took 3-5% less time for whole level-1 and level-2 passes
 * on one and on two threads (100 calls of each alternating), for 1.5 MB more transformed
 * weights (then kept from the load); F(6,3) at 32 and Winograd at 8 a side gained at most 1-3%
 * there, for 1.7 and 4.1 MB more. With AVX-512 too: on a Zen 5 EPYC the 64x128 layers took
 * 0.82-0.91x their F(4,3) time on one and two threads (tools/profile.py, the least of 6-8
 * alternating rounds), whole level-2 passes 0.91x on one thread and 0.98x on two (`pydnet
 * --repeat 20`, 6 alternating rounds), for 0.6 MB more peak memory at level 1, and on a Zen 4
 * the layers 0.87-0.93x; at 32 a side F(6,3) was 1-5% slower on two threads. (The Intel Xeon
 * measurement that set 96 was made before the transforms ran inside tiles as straight-line code,
 * and not repeated since.) NEON and the portable kernels, unmeasured, keep 96.
 * F(2,3) (16 floats a kernel instead of 36, and tiles enough for the micro-kernel's rows) takes
 * the 8-a-side maps (conv5b and the level-5 decoder) on AVX2: on the Zen 3 EPYC those layers
 * took 0.66-0.82x their im2col time on one thread and 0.81-1.00x on two (tools/profile.py, 6
 * alternating rounds), and F(4,3) 1.02-1.13x F(2,3)'s on one thread, 1.18-1.28x on two; on the
 * 4-a-side maps F(2,3) took 1.2-1.4x im2col's time, and on 16 a side 1.09-1.36x F(4,3)'s. Not
 * measured on the other ISAs, which keep im2col there.
 * Forced Winograd takes F(6,3) from the same side, else F(4,3). */
static pyd_conv_algorithm choose_algorithm(const pydnet_model *m, const pyd_conv_layer *c) {
    if (c->stride != 1 || m->conv == PYDNET_CONV_IM2COL) {
        return PYD_CONV_ALGORITHM_IM2COL;
    }
    const int32_t h = m->info.input_height >> c->level, w = m->info.input_width >> c->level;
    const int32_t side = h < w ? h : w;
    const int32_t f6_side = m->isa == PYDNET_ISA_AVX2 || m->isa == PYDNET_ISA_AVX512 ? 64 : 96;
    switch (m->conv) {
    case PYDNET_CONV_WINOGRAD_F4: return PYD_CONV_ALGORITHM_WINOGRAD_F4;
    case PYDNET_CONV_WINOGRAD_F6: return PYD_CONV_ALGORITHM_WINOGRAD_F6;
    case PYDNET_CONV_WINOGRAD_F2: return PYD_CONV_ALGORITHM_WINOGRAD_F2;
    case PYDNET_CONV_WINOGRAD:
        return side >= f6_side ? PYD_CONV_ALGORITHM_WINOGRAD_F6 : PYD_CONV_ALGORITHM_WINOGRAD_F4;
    default:
        return side >= f6_side                          ? PYD_CONV_ALGORITHM_WINOGRAD_F6
               : side >= 16                             ? PYD_CONV_ALGORITHM_WINOGRAD_F4
               : side >= 8 && m->isa == PYDNET_ISA_AVX2 ? PYD_CONV_ALGORITHM_WINOGRAD_F2
                                                        : PYD_CONV_ALGORITHM_IM2COL;
    }
}

void pyd_conv_layer_name(const pydnet_model *m, const pyd_conv_layer *c, char *name,
                         size_t size) {
    const pyd_conv_layer *encoder = &m->encoder[0][0], *decoder = &m->decoder[0][0];
    if (c >= encoder && c < encoder + 2 * PYDNET_MAX_LEVELS) {
        const int i = (int)(c - encoder);
        snprintf(name, size, "pyramid.conv%d%c", i / 2 + 1, i % 2 ? 'b' : 'a');
    } else if (c >= decoder && c < decoder + 4 * PYDNET_MAX_LEVELS) {
        const int i = (int)(c - decoder);
        snprintf(name, size, "L%d.estimator.disp%d", i / 4 + 1, i % 4 + 3);
    } else {
        snprintf(name, size, "L%d.disparity", (int)(c - m->head) + 1);
    }
}

static const char *algorithm_name(pyd_conv_algorithm a) {
    return a == PYD_CONV_ALGORITHM_WINOGRAD_F6   ? "winograd6"
           : a == PYD_CONV_ALGORITHM_WINOGRAD_F4 ? "winograd4"
           : a == PYD_CONV_ALGORITHM_WINOGRAD_F2 ? "winograd2"
                                                 : "im2col";
}

size_t pyd_plan_string(const pydnet_model *m, char *plan, size_t size) {
    size_t length = 0;
    const pyd_conv_layer *layers[2 * PYDNET_MAX_LEVELS + 5 * PYDNET_MAX_LEVELS];
    size_t n = 0;
    /* Execution order: the encoder, the decoders from the top level down, the heads. */
    for (int32_t i = 0; i < m->info.num_levels; i++) {
        layers[n++] = &m->encoder[i][0];
        layers[n++] = &m->encoder[i][1];
    }
    for (int32_t k = m->info.num_levels - 1; k >= 0; k--) {
        for (int j = 0; j < 4; j++) {
            layers[n++] = &m->decoder[k][j];
        }
    }
    for (int32_t k = 0; k < PYDNET_MAX_LEVELS; k++) {
        layers[n++] = &m->head[k];
    }
    if (size > 0) {
        plan[0] = '\0';
    }
    for (size_t i = 0; i < n; i++) {
        if (layers[i]->ukernel == NULL) {
            continue; /* not in this model (a head it has no output for) */
        }
        char name[32];
        pyd_conv_layer_name(m, layers[i], name, sizeof name);
        const int w = snprintf(length < size ? plan + length : NULL,
                               length < size ? size - length : 0, "%s%s=%s",
                               length > 0 ? "," : "", name,
                               algorithm_name(layers[i]->algorithm));
        length += w > 0 ? (size_t)w : 0;
    }
    /* The bands the plan set: "pyramid.conv1=rows12", "L1.estimator=whole". */
    for (int32_t k = 0; k < 2 * m->info.num_levels; k++) {
        const int encoder = k < m->info.num_levels;
        const int32_t level = encoder ? k + 1 : 2 * m->info.num_levels - k;
        const int32_t band = encoder ? m->encoder_band[level - 1] : m->decoder_band[level - 1];
        if (band == 0) {
            continue;
        }
        char name[32], value[16];
        snprintf(name, sizeof name, encoder ? "pyramid.conv%d" : "L%d.estimator", (int)level);
        snprintf(value, sizeof value, band > 0 ? "rows%d" : "whole", (int)band);
        const int w = snprintf(length < size ? plan + length : NULL,
                               length < size ? size - length : 0, "%s%s=%s",
                               length > 0 ? "," : "", name, value);
        length += w > 0 ? (size_t)w : 0;
    }
    return length;
}

/* The level of `name` if it is `prefix` then a level 1..levels then `suffix` (no sign, no
 * leading zero), else 0. */
static int32_t named_level(const char *name, size_t length, const char *prefix,
                           const char *suffix, int32_t levels) {
    const size_t p = strlen(prefix), q = strlen(suffix);
    if (length != p + 1 + q || memcmp(name, prefix, p) != 0 ||
        memcmp(name + p + 1, suffix, q) != 0 || name[p] < '1' || name[p] > '9') {
        return 0;
    }
    const int32_t level = name[p] - '0';
    return level <= levels ? level : 0;
}

/* A chain of the plan: "pyramid.conv<i>" (an encoder level) or "L<k>.estimator" (a decoder) of
 * this model, whose band is "whole" or "rows<n>". Returns 1 if `name` is a chain, with *band its
 * field in the model and *rows the value (-2 for a bad one), else 0. */
static int chain_entry(pydnet_model *m, const char *name, size_t name_length, const char *value,
                       size_t value_length, int32_t **band, int32_t *rows) {
    const int32_t levels = m->info.num_levels;
    int32_t level = named_level(name, name_length, "pyramid.conv", "", levels);
    if (level > 0) {
        *band = &m->encoder_band[level - 1];
    } else if ((level = named_level(name, name_length, "L", ".estimator", levels)) > 0) {
        *band = &m->decoder_band[level - 1];
    } else {
        return 0;
    }
    *rows = -2;
    if (value_length == 5 && memcmp(value, "whole", 5) == 0) {
        *rows = PYD_BAND_WHOLE;
    } else if (value_length > 4 && value_length <= 9 && memcmp(value, "rows", 4) == 0 &&
               value[4] != '0') {
        int32_t n = 0;
        for (size_t i = 4; i < value_length && n >= 0; i++) {
            n = value[i] >= '0' && value[i] <= '9' ? 10 * n + (value[i] - '0') : -1;
        }
        *rows = n >= 1 && n <= PYDNET_MAX_INPUT_SIDE ? n : -2;
    }
    return 1;
}

/* A layer's entry of the plan (`entry` bytes at `at`, its name the first name_length): sets
 * chosen[i] for its tensor i, or fails. */
static pydnet_status plan_layer(const pydnet_model *m, const char *at, size_t entry,
                                size_t name_length, const char *value, size_t value_length,
                                const pyd_tensor *list, size_t count, int32_t *chosen,
                                pydnet_error *error) {
    size_t found = count;
    for (size_t i = 0; i < count && found == count; i++) {
        if (list[i].kind == PYD_TENSOR_CONV_WEIGHT) {
            char name[32];
            pyd_conv_layer_name(m, list[i].conv, name, sizeof name);
            if (strlen(name) == name_length && memcmp(name, at, name_length) == 0) {
                found = i;
            }
        }
    }
    if (found == count) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "plan entry '%.*s': this model has no 3x3 convolution layer "
                             "or chain '%.*s' (pydnet_get_plan lists the layers)",
                             (int)(entry < 64 ? entry : 64), at, (int)name_length, at);
    }
    int32_t algorithm = -1;
    static const pyd_conv_algorithm algorithms[] = {
        PYD_CONV_ALGORITHM_IM2COL, PYD_CONV_ALGORITHM_WINOGRAD_F2, PYD_CONV_ALGORITHM_WINOGRAD_F4,
        PYD_CONV_ALGORITHM_WINOGRAD_F6};
    for (size_t a = 0; a < sizeof algorithms / sizeof algorithms[0]; a++) {
        const char *n = algorithm_name(algorithms[a]);
        if (value_length == strlen(n) && memcmp(value, n, value_length) == 0) {
            algorithm = (int32_t)algorithms[a];
        }
    }
    if (algorithm < 0) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "plan entry '%.*s': the algorithm must be im2col, winograd2, "
                             "winograd4 or winograd6",
                             (int)(entry < 64 ? entry : 64), at);
    }
    if (chosen[found] >= 0) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "plan names layer '%.*s' twice", (int)name_length, at);
    }
    if (list[found].conv->stride != 1 && algorithm != PYD_CONV_ALGORITHM_IM2COL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "plan entry '%.*s': a stride-2 layer runs im2col only",
                             (int)(entry < 64 ? entry : 64), at);
    }
    chosen[found] = algorithm;
    return PYDNET_OK;
}

/* Parses a plan (pydnet_options.plan) against the model's layers, list[0 .. count): chosen[i]
 * becomes the algorithm of the conv layer of tensor i that the plan names, else -1; the chains
 * it names get their band in the model (encoder_band, decoder_band). */
static pydnet_status parse_plan(pydnet_model *m, const char *plan, const pyd_tensor *list,
                                size_t count, int32_t *chosen, pydnet_error *error) {
    for (size_t i = 0; i < count; i++) {
        chosen[i] = -1;
    }
    if (plan == NULL) {
        return PYDNET_OK;
    }
    size_t length = 0;
    while (length < PYDNET_PLAN_SIZE && plan[length] != '\0') {
        length++;
    }
    if (length >= PYDNET_PLAN_SIZE) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "the plan is longer than %d bytes; give one that "
                             "pydnet_measure_plan or pydnet_get_plan wrote",
                             PYDNET_PLAN_SIZE - 1);
    }
    const char *at = plan;
    while (*at != '\0') {
        const char *end = strchr(at, ',');
        const size_t entry = end != NULL ? (size_t)(end - at) : strlen(at);
        const char *equals = memchr(at, '=', entry);
        const size_t name_length = equals != NULL ? (size_t)(equals - at) : 0;
        const char *value = equals != NULL ? equals + 1 : "";
        const size_t value_length = equals != NULL ? entry - name_length - 1 : 0;
        if (equals == NULL || name_length == 0 || name_length >= 32) {
            return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                 "plan entry '%.*s' is not name=algorithm (e.g. "
                                 "L1.estimator.disp3=winograd6)",
                                 (int)(entry < 64 ? entry : 64), at);
        }
        int32_t *band = NULL, rows = 0;
        if (chain_entry(m, at, name_length, value, value_length, &band, &rows)) {
            if (rows == -2) {
                return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                     "plan entry '%.*s': a chain's band is whole or rows<n>, n "
                                     "1..%d",
                                     (int)(entry < 64 ? entry : 64), at, PYDNET_MAX_INPUT_SIDE);
            }
            if (*band != 0) {
                return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                     "plan names chain '%.*s' twice", (int)name_length, at);
            }
            *band = rows;
        } else {
            const pydnet_status layer = plan_layer(m, at, entry, name_length, value,
                                                   value_length, list, count, chosen, error);
            if (layer != PYDNET_OK) {
                return layer;
            }
        }
        at += entry;
        if (*at == ',') {
            at++;
            if (*at == '\0') {
                return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                     "the plan ends in a comma");
            }
        }
    }
    return PYDNET_OK;
}

/* Floats a packed layer takes in the arena, rounded up to keep each layer 64-byte aligned. */
static size_t align_floats(size_t n) {
    const size_t per_line = PYD_ALIGNMENT / sizeof(float);
    return (n + per_line - 1) / per_line * per_line;
}

/* A Winograd layer keeps its weights compact (kernels.h): transformed at load, they took 4x
 * (F(4,3)) or 7.1x (F(6,3)) the memory: 13.0 of PyD-Net's 18.3 MB of packed weights with AVX2,
 * resident for the model's life, where a pass needs only the layers it is running. */
static size_t packed_conv_floats(const pyd_conv_layer *c) {
    return c->algorithm != PYD_CONV_ALGORITHM_IM2COL
               ? pyd_wino_raw_floats(c->in_channels, c->out_channels, c->ukernel->nr)
               : pyd_conv3x3_packed_floats(c->in_channels, c->out_channels, c->ukernel->nr);
}

/* Little-endian floats of a tensor (checked finite by the parser) into host floats. */
static void read_values(const pyd_tensor *t, float *dst) {
    const size_t n = (size_t)pyd_tensor_elements(t);
    for (size_t i = 0; i < n; i++) {
        dst[i] = pyd_read_f32(t->data + 4 * i);
    }
}

/* Whether layer c is a decoder's last at a level with an output whose head reads its channel 0
 * alone (a sigmoid or relu head: a conv head reads all of them), so that a pass at that level
 * computes only that channel (pyd_conv3x3_channel0_pack). */
static int has_channel0(const pydnet_model *m, const pyd_conv_layer *c) {
    const int32_t k = c->level;
    return (m->info.flags & PYDNET_FLAG_CONV_HEAD) == 0 && k >= 1 &&
           k <= m->info.output_levels && c == &m->decoder[k - 1][3];
}

/* Every layer is a weight tensor and its bias, adjacent in the list. */
pydnet_status pyd_prepack(pydnet_model *m, const pyd_tensor *list, size_t count,
                          const char *plan, pyd_consumed_fn *consumed, pydnet_error *error) {
    int32_t chosen[PYD_MAX_TENSORS];
    const pydnet_status parsed = parse_plan(m, plan, list, count, chosen, error);
    if (parsed != PYDNET_OK) {
        return parsed;
    }
    m->dot3x3 = pyd_select_dot3x3(m->isa);
    uint64_t arena_floats = 0; /* 64-bit, checked below: a 32-bit target must not wrap */
    size_t scratch_floats = 0;
    for (size_t i = 0; i + 1 < count; i += 2) {
        const pyd_tensor *w = &list[i];
        if (w->kind == PYD_TENSOR_CONV_WEIGHT) {
            pyd_conv_layer *c = w->conv;
            c->ukernel = pyd_select_gemm(m->isa, c->out_channels);
            c->algorithm =
                chosen[i] >= 0 ? (pyd_conv_algorithm)chosen[i] : choose_algorithm(m, c);
            c->winograd = c->algorithm != PYD_CONV_ALGORITHM_IM2COL
                              ? pyd_select_winograd(c->ukernel->isa, (int32_t)c->algorithm)
                              : NULL;
            arena_floats += align_floats(packed_conv_floats(c)) +
                            align_floats((size_t)c->out_channels);
            if (has_channel0(m, c)) {
                arena_floats += align_floats(pyd_conv3x3_channel0_packed_floats(c->in_channels));
            }
        } else {
            pyd_deconv_layer *d = w->deconv;
            d->ukernel = pyd_select_gemm(m->isa, d->out_channels); /* one GEMM a position */
            arena_floats += align_floats(
                pyd_deconv2x2_packed_floats(d->in_channels, d->out_channels, d->ukernel->nr));
        }
        const size_t both = (size_t)(pyd_tensor_elements(w) + pyd_tensor_elements(&list[i + 1]));
        scratch_floats = both > scratch_floats ? both : scratch_floats;
    }
    if (arena_floats > SIZE_MAX / sizeof(float)) {
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY,
                             "%llu floats of packed weights do not fit this target",
                             (unsigned long long)arena_floats);
    }
    m->arena_bytes = (size_t)arena_floats * sizeof(float);
    m->arena = pyd_aligned_alloc(m->arena_bytes);
    float *scratch = malloc(scratch_floats * sizeof(float));
    if (m->arena == NULL || scratch == NULL) {
        free(scratch);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY,
                             "out of memory allocating %llu bytes of weights",
                             (unsigned long long)arena_floats * sizeof(float));
    }
    float *next = m->arena;
    for (size_t i = 0; i + 1 < count; i += 2) {
        const pyd_tensor *w = &list[i], *b = &list[i + 1];
        float *bias = scratch + pyd_tensor_elements(w);
        read_values(w, scratch);
        read_values(b, bias);
        if (consumed != NULL) {
            consumed(w->data, w->nbytes);
            consumed(b->data, b->nbytes);
        }
        if (w->kind == PYD_TENSOR_CONV_WEIGHT) {
            pyd_conv_layer *c = w->conv;
            if (c->head && m->info.output_scale != 1.0f) {
                /* scale * leaky_relu(x) = leaky_relu(scale * x) for scale > 0: a conv head's
                 * output_scale goes into its weights and bias. */
                const size_t n = (size_t)pyd_tensor_elements(w);
                for (size_t j = 0; j < n; j++) {
                    scratch[j] *= m->info.output_scale;
                }
                bias[0] *= m->info.output_scale;
            }
            if (c->algorithm != PYD_CONV_ALGORITHM_IM2COL) {
                pyd_wino_pack_raw(c->in_channels, c->out_channels, c->ukernel->nr, scratch,
                                  next);
            } else {
                pyd_conv3x3_pack(c->in_channels, c->out_channels, c->ukernel->nr, scratch, bias,
                                 next);
            }
            c->packed = next;
            next += align_floats(packed_conv_floats(c));
            memcpy(next, bias, (size_t)c->out_channels * sizeof(float));
            c->bias = next;
            next += align_floats((size_t)c->out_channels);
            if (has_channel0(m, c)) {
                pyd_conv3x3_channel0_pack(c->in_channels, scratch, bias, next);
                c->channel0 = next;
                next += align_floats(pyd_conv3x3_channel0_packed_floats(c->in_channels));
            }
        } else {
            pyd_deconv_layer *d = w->deconv;
            pyd_deconv2x2_pack(d->in_channels, d->out_channels, d->ukernel->nr, scratch, bias,
                               next);
            d->packed = next;
            next += align_floats(
                pyd_deconv2x2_packed_floats(d->in_channels, d->out_channels, d->ukernel->nr));
        }
    }
    free(scratch);
    return PYDNET_OK;
}
