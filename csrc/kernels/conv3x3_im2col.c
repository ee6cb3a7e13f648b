/* 3x3 convolution as im2col + GEMM, with bias and activation in the micro-kernel's epilogue.
 *
 * The GEMM's K runs over taps in (kx, ky, ci) order. With that order the patch of output pixel
 * (oy, ox) is three consecutive entries of its row's column stack, an entry being input column
 * ix's three rows of taps (3 * cin floats): so for a row of output pixels the GEMM reads the
 * patches in place, stride * 3 * cin floats apart, from a stack that holds each input value three
 * times, where an im2col matrix holds it nine times (gathering took 9% of a level-1 im2col pass,
 * 6.5% with stacks). Rows whose last micro-kernel tile would pad too much (the narrow maps of the
 * deepest levels) gather whole patches into a panel instead; both read the same values in the
 * same order, so the two give identical results. Both buffers are sized to stay in L2 (never the
 * whole im2col matrix). */
#include <string.h>

#include "../common/aligned_alloc.h"
#include "../common/copy_floats.h"
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

/* Floats of one im2col panel: 192 KiB, which leaves room in a 1-2 MiB L2 for a block of packed
 * weights (up to 9 * 192 * 32 floats). The column stacks use the same scratch. */
#define PANEL_FLOATS (48u * 1024u)

static size_t div_up(size_t a, size_t b) { return (a + b - 1) / b; }

size_t pyd_conv3x3_packed_floats(int32_t in_channels, int32_t out_channels, uint32_t nr) {
    const size_t blocks = div_up((size_t)out_channels, nr);
    return blocks * nr * (9u * (size_t)in_channels + 1u);
}

void pyd_conv3x3_pack(int32_t in_channels, int32_t out_channels, uint32_t nr,
                      const float *weights_oihw, const float *bias, float *packed) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels, k = 9 * cin;
    const size_t blocks = div_up(cout, nr);
    memset(packed, 0, pyd_conv3x3_packed_floats(in_channels, out_channels, nr) * sizeof(float));
    float *packed_bias = packed + blocks * k * nr;
    for (size_t co = 0; co < cout; co++) {
        float *block = packed + (co / nr) * k * nr + co % nr;
        for (size_t ci = 0; ci < cin; ci++) {
            for (size_t ky = 0; ky < 3; ky++) {
                for (size_t kx = 0; kx < 3; kx++) {
                    /* row (kx * 3 + ky) * cin + ci of the GEMM's B operand */
                    block[((kx * 3 + ky) * cin + ci) * nr] =
                        weights_oihw[(co * cin + ci) * 9 + ky * 3 + kx];
                }
            }
        }
        packed_bias[co] = bias[co];
    }
}

/* Whole micro-kernel tiles per panel: as many as fit PANEL_FLOATS, at least one. */
static size_t tiles_per_panel_max(size_t k, size_t mr) {
    const size_t n = PANEL_FLOATS / (k * mr);
    return n > 0 ? n : 1;
}

size_t pyd_conv3x3_scratch_floats(int32_t in_channels, uint32_t mr) {
    const size_t k = 9 * (size_t)in_channels;
    return tiles_per_panel_max(k, mr) * mr * k;
}

/* One tap of an 8-bit frame: three values normalised to [0, 1], BGR reordered to RGB. */
static inline void gather_u8(float *dst, const uint8_t *src, int bgr) {
    const float scale = 1.0f / 255.0f;
    dst[0] = (float)src[bgr ? 2 : 0] * scale;
    dst[1] = (float)src[1] * scale;
    dst[2] = (float)src[bgr ? 0 : 2] * scale;
}

/* Elements (floats or bytes) from one input row to the next. */
static size_t row_elements(const pyd_conv3x3_shape *s) {
    const size_t pixel = s->in_format != PYD_INPUT_F32 ? 3 : (size_t)s->in_stride;
    return s->in_row_stride > 0 ? (size_t)s->in_row_stride : (size_t)s->in_width * pixel;
}

/* Writes the cin taps of input pixel (iy, ix) to dst, zeros outside the input. */
static inline void gather_tap(const pyd_conv3x3_shape *s, const void *input, size_t row_stride,
                              int32_t iy, int32_t ix, float *dst) {
    const size_t cin = (size_t)s->in_channels;
    if (iy < 0 || iy >= s->in_height || ix < 0 || ix >= s->in_width) {
        memset(dst, 0, cin * sizeof(float));
    } else if (s->in_format != PYD_INPUT_F32) {
        gather_u8(dst, (const uint8_t *)input + (size_t)iy * row_stride + 3 * (size_t)ix,
                  s->in_format == PYD_INPUT_BGR_U8);
    } else {
        pyd_copy_floats(dst, (const float *)input + (size_t)iy * row_stride +
                                 (size_t)ix * (size_t)s->in_stride, cin);
    }
}

/* The channel counts of PyD-Net's layers, for which copy_runs and zero_runs loop over runs of a
 * constant size (a few moves each), chosen once, not a run: RUN(N) is each case's body. */
#define PYD_RUN_SIZES(RUN)                                                                        \
    case 3: RUN(3)                                                                                \
    case 16: RUN(16)                                                                              \
    case 24: RUN(24)                                                                              \
    case 32: RUN(32)

/* Copies `count` runs of n floats, src_step and dst_step floats apart. */
static void copy_runs(float *dst, size_t dst_step, const float *src, size_t src_step,
                      size_t count, size_t n) {
#define PYD_COPY_RUNS(N)                                                                          \
    for (size_t i = 0; i < count; i++) {                                                          \
        memcpy(dst + i * dst_step, src + i * src_step, (N) * sizeof(float));                      \
    }                                                                                             \
    break;
    switch (n) {
    PYD_RUN_SIZES(PYD_COPY_RUNS)
    default:
        for (size_t i = 0; i < count; i++) {
            pyd_copy_floats(dst + i * dst_step, src + i * src_step, n);
        }
        break;
    }
#undef PYD_COPY_RUNS
}

/* Zeros `count` runs of n floats, dst_step apart (a memset call a run took a seventh of conv1a's
 * time, cin = 3). */
static void zero_runs(float *dst, size_t dst_step, size_t count, size_t n) {
#define PYD_ZERO_RUNS(N)                                                                          \
    for (size_t i = 0; i < count; i++) {                                                          \
        memset(dst + i * dst_step, 0, (N) * sizeof(float));                                       \
    }                                                                                             \
    break;
    switch (n) {
    PYD_RUN_SIZES(PYD_ZERO_RUNS)
    default:
        for (size_t i = 0; i < count; i++) {
            memset(dst + i * dst_step, 0, n * sizeof(float));
        }
        break;
    }
#undef PYD_ZERO_RUNS
}

/* The entries [*lo, *hi) of `entries` input columns from column `first` on that lie inside the
 * input's columns (*lo <= *hi). */
static void inside_columns(const pyd_conv3x3_shape *s, int64_t first, size_t entries, size_t *lo,
                           size_t *hi) {
    *lo = first < 0 ? (size_t)-first : 0;
    const int64_t right = (int64_t)s->in_width - first;
    const size_t end = right < 0 ? 0 : (size_t)right < entries ? (size_t)right : entries;
    *hi = end < *lo ? *lo : end;
}

/* The column stack of output row oy: `entries` entries from input column ix_lo on, each the taps
 * of rows oy * stride - pad_top + 0..2 (3 * cin floats). Bounds are checked once a row, not a
 * tap: the first layer's 8-bit taps took nearly half its time gathered one by one. */
static void stack_columns(const pyd_conv3x3_shape *s, const void *input, int32_t oy, int32_t ix_lo,
                          size_t entries, float *stack) {
    const size_t cin = (size_t)s->in_channels, width = 3 * cin, row_stride = row_elements(s);
    size_t lo, hi;
    inside_columns(s, ix_lo, entries, &lo, &hi);
    for (int32_t ky = 0; ky < 3; ky++) {
        const int32_t iy = oy * s->stride - s->pad_top + ky;
        float *slot = stack + (size_t)ky * cin;
        const int inside = iy >= 0 && iy < s->in_height && lo < hi;
        /* Zeros before and after the input's columns, or all along a row outside it. */
        zero_runs(slot, width, inside ? lo : entries, cin);
        if (!inside) {
            continue;
        }
        zero_runs(slot + hi * width, width, entries - hi, cin);
        if (s->in_format != PYD_INPUT_F32) {
            const uint8_t *src = (const uint8_t *)input + (size_t)iy * row_stride;
            const int bgr = s->in_format == PYD_INPUT_BGR_U8;
            const float scale = 1.0f / 255.0f;
            /* Converted a run of pixels at a time, a loop that vectorises, then placed. */
            for (size_t e0 = lo; e0 < hi; e0 += 32) {
                const size_t n = hi - e0 < 32 ? hi - e0 : 32;
                const uint8_t *px = src + 3 * (size_t)(ix_lo + (int64_t)e0);
                float run[96];
                for (size_t i = 0; i < 3 * n; i++) {
                    run[i] = (float)px[i] * scale;
                }
                for (size_t i = 0; i < n; i++) {
                    float *dst = slot + (e0 + i) * width;
                    dst[0] = run[3 * i + (bgr ? 2 : 0)];
                    dst[1] = run[3 * i + 1];
                    dst[2] = run[3 * i + (bgr ? 0 : 2)];
                }
            }
        } else {
            const size_t pixel = (size_t)s->in_stride;
            const float *src = (const float *)input + (size_t)iy * row_stride;
            copy_runs(slot + lo * width, width, src + (size_t)(ix_lo + (int64_t)lo) * pixel, pixel,
                      hi - lo, cin);
        }
    }
}

/* The three input rows of a row kernel's call (kernels.h) on the pixels of output row oy from
 * column ox on: `entries` columns of cin floats each from input column ox * stride - pad_left
 * on. The input's own rows where every one of those columns is inside it and its pixels are cin
 * floats; else copies in `scratch` (3 * entries * cin floats), zero outside the input, 8-bit taps
 * converted, with the values a column stack holds. */
static void row_inputs(const pyd_conv3x3_shape *s, const void *input, int32_t oy, int32_t ox,
                       size_t entries, float *scratch, const float *in[3]) {
    const size_t cin = (size_t)s->in_channels, row_stride = row_elements(s);
    const int64_t ix0 = (int64_t)ox * s->stride - s->pad_left;
    size_t lo, hi;
    inside_columns(s, ix0, entries, &lo, &hi);
    const int direct = s->in_format == PYD_INPUT_F32 && s->in_stride == s->in_channels &&
                       lo == 0 && hi == entries;
    for (int32_t ky = 0; ky < 3; ky++) {
        const int32_t iy = oy * s->stride - s->pad_top + ky;
        const int inside = iy >= 0 && iy < s->in_height;
        if (direct && inside) {
            in[ky] = (const float *)input + (size_t)iy * row_stride + (size_t)ix0 * cin;
            continue;
        }
        float *dst = scratch + (size_t)ky * entries * cin;
        in[ky] = dst;
        if (!inside || lo == hi) {
            memset(dst, 0, entries * cin * sizeof(float));
            continue;
        }
        memset(dst, 0, lo * cin * sizeof(float));
        memset(dst + hi * cin, 0, (entries - hi) * cin * sizeof(float));
        const size_t first = (size_t)(ix0 + (int64_t)lo);
        if (s->in_format != PYD_INPUT_F32) {
            const uint8_t *src = (const uint8_t *)input + (size_t)iy * row_stride + 3 * first;
            const float scale = 1.0f / 255.0f;
            float *run = dst + 3 * lo;
            for (size_t i = 0; i < 3 * (hi - lo); i++) { /* a loop that vectorises */
                run[i] = (float)src[i] * scale;
            }
            if (s->in_format == PYD_INPUT_BGR_U8) {
                for (size_t i = 0; i < hi - lo; i++) {
                    const float blue = run[3 * i];
                    run[3 * i] = run[3 * i + 2];
                    run[3 * i + 2] = blue;
                }
            }
        } else {
            const size_t pixel = (size_t)s->in_stride;
            copy_runs(dst + lo * cin, cin, (const float *)input + (size_t)iy * row_stride +
                      first * pixel, pixel, hi - lo, cin);
        }
    }
}

/* Gathers the 3x3 patches of output pixels [first, first + count) into rows of `panel`, and
 * zero rows up to `rows` so that the last micro-kernel tile reads defined values. */
static void im2col_panel(const pyd_conv3x3_shape *s, const void *input, size_t first, size_t count,
                         size_t rows, float *panel) {
    const size_t cin = (size_t)s->in_channels, krow = 9 * cin, row_stride = row_elements(s);
    int32_t oy = (int32_t)(first / (size_t)s->out_width);
    int32_t ox = (int32_t)(first % (size_t)s->out_width);
    for (size_t p = 0; p < count; p++) {
        const int32_t ix0 = ox * s->stride - s->pad_left, iy0 = oy * s->stride - s->pad_top;
        for (int32_t t = 0; t < 9; t++) {
            gather_tap(s, input, row_stride, iy0 + t % 3, ix0 + t / 3,
                       panel + p * krow + (size_t)t * cin);
        }
        if (++ox == s->out_width) {
            ox = 0;
            oy++;
        }
    }
    if (rows > count) {
        memset(panel + count * krow, 0, (rows - count) * krow * sizeof(float));
    }
}

/* Stack entries a segment of `tiles` tiles reads, the rows past the last pixel included. */
static size_t stack_entries(size_t tiles, size_t mr, size_t stride) {
    return (tiles * mr - 1) * stride + 3;
}

size_t pyd_conv3x3_job_init(pyd_conv3x3_job *job, int threads) {
    const pyd_conv3x3_shape *s = job->shape;
    const size_t width = (size_t)s->out_width, height = (size_t)s->out_height;
    const size_t pixels = height * width;
    const size_t cin = (size_t)s->in_channels, k = 9 * cin, mr = job->ukernel->mr;
    const size_t blocks = div_up((size_t)s->out_channels, job->ukernel->nr);
    const size_t row_tiles = div_up(width, mr);
    size_t tasks;
    job->segment_tiles = 0;
    job->groups = 1;
    job->rows = NULL;
    if (pixels == 0) {
        return 0; /* an empty map (only pyd_conv3x3_run can ask for one): nothing to do */
    }
    /* Column stacks where a row's last tile pads it by at most an eighth: the stack wastes those
     * pixels' multiply-adds but reads each input row once (conv1a, 3 channels, took 0.41x the
     * tile-panel time at 256x512 on a Zen 5 and 0.47x on a Zen 4, one thread: 28-pixel tiles
     * padding its 256-pixel rows by 9%). */
    if (8 * (row_tiles * mr - width) <= width) {
        /* Column stacks, a task a segment of a row: the longest that fits the scratch, cut into
         * equal segments until there are four tasks a thread where the layer has the rows. */
        /* A row kernel where there is one (at most 16 output channels: one block), on the
         * input rows in place or on copies of a call's columns, which the scratch holds. */
        job->rows = blocks == 1 ? pyd_select_conv_rows(job->ukernel, s->in_channels, s->stride)
                                : NULL;
        if (job->rows != NULL &&
            3 * stack_entries(1, job->rows->mr, (size_t)s->stride) * cin >
                pyd_conv3x3_scratch_floats(s->in_channels, (uint32_t)mr)) {
            job->rows = NULL;
        }
        const size_t fit = pyd_conv3x3_scratch_floats(s->in_channels, (uint32_t)mr) / (3 * cin);
        size_t segment = ((fit - 3) / (size_t)s->stride + 1) / mr;
        segment = segment < 1 ? 1 : segment > row_tiles ? row_tiles : segment;
        size_t per_row = div_up(row_tiles, segment);
        const size_t want = div_up(4 * (size_t)threads, height);
        per_row = per_row < want ? (want < row_tiles ? want : row_tiles) : per_row;
        job->segment_tiles = div_up(row_tiles, per_row);
        job->segments_per_row = div_up(row_tiles, job->segment_tiles);
        tasks = height * job->segments_per_row;
    } else {
        /* Panels of whole tiles, at least four per thread where the layer is large enough
         * (rounded down: 10 tiles in panels of 2 gave 3 panels to one thread and 2 to the
         * other). But as large as the scratch holds on one thread, which has nothing to
         * balance, and where the weights outweigh the patches (no more output channels than
         * pixels: the 4x8 and 8x16 maps), since every panel streams all the weights; the
         * threads then split the output channels instead (groups, below). One thread of level 3
         * on a Zen 3: conv6a, conv6b and L6.estimator.disp3 took 0.90-0.92x their time. */
        const size_t tiles = div_up(pixels, mr);
        const size_t cap = tiles_per_panel_max(k, mr);
        size_t per_panel = threads == 1 || blocks * job->ukernel->nr >= pixels
                               ? cap
                               : tiles / (4 * (size_t)threads);
        per_panel = per_panel < 1 ? 1 : per_panel > cap ? cap : per_panel;
        job->panel_pixels = per_panel * mr;
        job->head_panels = tasks = div_up(tiles, per_panel);
        if (threads > 1 && tasks >= 2 * (size_t)threads && per_panel > 1) {
            /* The threads take the tasks in order as they come free, so they finish at most one
             * task apart: the last round of panels (one a thread) is cut into single
             * micro-kernel tiles, as in the Winograd blocks (conv3x3_winograd.c). */
            const size_t tail = (size_t)threads * per_panel;
            job->head_panels = tiles > tail ? (tiles - tail) / per_panel : 0;
            tasks = job->head_panels + div_up(pixels - job->head_panels * job->panel_pixels, mr);
        }
    }
    /* For small layers the output channel blocks split too, so that every thread has work. */
    if (tasks < 2 * (size_t)threads) {
        job->groups = div_up(2 * (size_t)threads, tasks);
        job->groups = job->groups > blocks ? blocks : job->groups;
    }
    return tasks * job->groups;
}

/* Task (part, group): a row segment's or a panel's patches times the group's output channel
 * blocks. Tasks that share a part gather its patches each: parts are shared in the smallest
 * layers only, where that costs next to nothing. */
void pyd_conv3x3_task(void *context, uint32_t thread, size_t task) {
    const pyd_conv3x3_job *job = context;
    const pyd_conv3x3_shape *s = job->shape;
    const pyd_gemm_ukernel *uk = job->ukernel;
    const size_t width = (size_t)s->out_width, pixels = (size_t)s->out_height * width;
    const size_t cin = (size_t)s->in_channels, k = 9 * cin, mr = uk->mr, nr = uk->nr;
    const size_t cout = (size_t)s->out_channels, blocks = div_up(cout, nr);
    const size_t ldc = (size_t)s->out_stride;
    const float *bias = job->packed + blocks * k * nr;
    float *scratch = job->scratch + job->scratch_stride * thread;
    const size_t part = task / job->groups, group = task % job->groups;
    size_t first, count, lda, step;
    if (job->segment_tiles > 0) {
        const size_t oy = part / job->segments_per_row, segment = job->segment_tiles * mr;
        const size_t ox = part % job->segments_per_row * segment;
        first = oy * width + ox;
        count = width - ox < segment ? width - ox : segment;
        lda = (size_t)s->stride * 3 * cin;
        step = mr * lda;
        if (job->rows != NULL) { /* one block of output channels (job init) */
            const size_t rmr = job->rows->mr;
            for (size_t p = 0; p < count; p += rmr) {
                const size_t n = count - p < rmr ? count - p : rmr;
                const float *in[3];
                row_inputs(s, job->input, (int32_t)oy, (int32_t)(ox + p),
                           ((n + 3) / 4 * 4 - 1) * (size_t)s->stride + 3, scratch, in);
                job->rows->fn(n, cout, in, job->packed, bias, job->output + (first + p) * ldc,
                              ldc, s->activation, s->alpha);
            }
            return;
        }
        stack_columns(s, job->input, (int32_t)oy, (int32_t)ox * s->stride - s->pad_left,
                      stack_entries(div_up(count, mr), mr, (size_t)s->stride), scratch);
    } else {
        const size_t head = job->head_panels;
        first = part < head ? part * job->panel_pixels
                            : head * job->panel_pixels + (part - head) * mr;
        const size_t size = part < head ? job->panel_pixels : mr;
        count = pixels - first < size ? pixels - first : size;
        lda = k;
        step = mr * k;
        im2col_panel(s, job->input, first, count, div_up(count, mr) * mr, scratch);
    }
    const size_t ntiles = div_up(count, mr);
    const size_t block_begin = blocks * group / job->groups;
    const size_t block_end = blocks * (group + 1) / job->groups;
    for (size_t jb = block_begin; jb < block_end; jb++) {
        const size_t j = jb * nr;
        const float *b = job->packed + jb * k * nr;
        for (size_t t = 0; t < ntiles; t++) {
            const size_t row = t * mr;
            uk->fn(count - row < mr ? count - row : mr, cout - j, k, scratch + t * step, lda, b,
                   bias + j, job->output + (first + row) * ldc + j, ldc, s->activation, s->alpha);
        }
    }
}

int32_t pyd_conv3x3_run(int32_t ukernel, const pyd_conv3x3_shape *shape, const void *input,
                        const float *weights_oihw, const float *bias, float *output,
                        int32_t threads) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(ukernel);
    if (uk == NULL || !pyd_isa_supported(uk->isa) || threads < 1 ||
        (shape->in_format != PYD_INPUT_F32 && shape->in_channels != 3)) {
        return -1;
    }
    const size_t packed_floats =
        pyd_conv3x3_packed_floats(shape->in_channels, shape->out_channels, uk->nr);
    const size_t per_thread = pyd_conv3x3_scratch_floats(shape->in_channels, uk->mr);
    /* Aligned, as the micro-kernels load packed weights with aligned loads. */
    const size_t bytes = (packed_floats + per_thread * (size_t)threads) * sizeof(float);
    float *packed = pyd_aligned_alloc(bytes);
    if (packed == NULL) {
        return -1;
    }
    pyd_conv3x3_pack(shape->in_channels, shape->out_channels, uk->nr, weights_oihw, bias, packed);
    pyd_conv3x3_job job = {.shape = shape, .ukernel = uk, .input = input, .packed = packed,
                           .output = output, .scratch = packed + packed_floats,
                           .scratch_stride = per_thread};
    const size_t tasks = pyd_conv3x3_job_init(&job, threads);
    pyd_threadpool_run((uint32_t)threads, pyd_conv3x3_task, &job, tasks);
    pyd_aligned_free(packed);
    return 0;
}
