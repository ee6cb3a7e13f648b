/* 3x3 convolution as im2col + GEMM. The patch matrix is built in panels of whole micro-kernel
 * tiles sized to stay in L2 (never the full im2col matrix), and multiplied by the weights packed
 * at load for the layer's micro-kernel, with bias and activation in the micro-kernel's epilogue. */
#include <string.h>

#include "../common/aligned_alloc.h"
#include "../common/copy_floats.h"
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

/* Floats of one im2col panel: 192 KiB, which leaves room in a 1-2 MiB L2 for a block of packed
 * weights (up to 9 * 192 * 32 floats). */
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
            for (size_t t = 0; t < 9; t++) {
                /* row (ky * 3 + kx) * cin + ci of the GEMM's B operand */
                block[(t * cin + ci) * nr] = weights_oihw[(co * cin + ci) * 9 + t];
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

/* Gathers the 3x3 patches of output pixels [first, first + count) into rows of `panel`, and
 * zero rows up to `rows` so that the last micro-kernel tile reads defined values. */
static void im2col_panel(const pyd_conv3x3_shape *s, const void *input, size_t first, size_t count,
                         size_t rows, float *panel) {
    const size_t cin = (size_t)s->in_channels;
    const size_t krow = 9 * cin;
    const int u8 = s->in_format != PYD_INPUT_F32, bgr = s->in_format == PYD_INPUT_BGR_U8;
    const size_t pixel = u8 ? 3 : (size_t)s->in_stride;
    const size_t row_stride =
        s->in_row_stride > 0 ? (size_t)s->in_row_stride : (size_t)s->in_width * pixel;
    int32_t oy = (int32_t)(first / (size_t)s->out_width);
    int32_t ox = (int32_t)(first % (size_t)s->out_width);
    /* When pixels are dense (in_stride == cin) a row of three taps is one contiguous run of
     * 3 * cin floats, whatever the stride. */
    const int dense_rows = !u8 && s->in_stride == s->in_channels;
    for (size_t p = 0; p < count; p++) {
        float *dst = panel + p * krow;
        const int32_t ix0 = ox * s->stride - s->pad_left;
        const int inside_x = ix0 >= 0 && ix0 + 2 < s->in_width;
        for (int32_t ky = 0; ky < 3; ky++) {
            const int32_t iy = oy * s->stride - s->pad_top + ky;
            float *taps = dst + (size_t)ky * 3 * cin;
            if (iy < 0 || iy >= s->in_height) {
                memset(taps, 0, 3 * cin * sizeof(float));
                continue;
            }
            if (u8) {
                const uint8_t *row = (const uint8_t *)input + (size_t)iy * row_stride;
                for (int32_t kx = 0; kx < 3; kx++) {
                    const int32_t ix = ix0 + kx;
                    if (ix < 0 || ix >= s->in_width) {
                        memset(taps + 3 * kx, 0, 3 * sizeof(float));
                    } else {
                        gather_u8(taps + 3 * kx, row + 3 * (size_t)ix, bgr);
                    }
                }
                continue;
            }
            const float *row = (const float *)input + (size_t)iy * row_stride;
            if (dense_rows && inside_x) {
                pyd_copy_floats(taps, row + (size_t)ix0 * cin, 3 * cin);
                continue;
            }
            for (int32_t kx = 0; kx < 3; kx++) {
                const int32_t ix = ix0 + kx;
                float *tap = taps + (size_t)kx * cin;
                if (ix < 0 || ix >= s->in_width) {
                    memset(tap, 0, cin * sizeof(float));
                } else {
                    pyd_copy_floats(tap, row + (size_t)ix * (size_t)s->in_stride, cin);
                }
            }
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

size_t pyd_conv3x3_job_init(pyd_conv3x3_job *job, int threads) {
    const pyd_conv3x3_shape *s = job->shape;
    const size_t pixels = (size_t)s->out_height * (size_t)s->out_width;
    const size_t k = 9 * (size_t)s->in_channels, mr = job->ukernel->mr;
    const size_t blocks = div_up((size_t)s->out_channels, job->ukernel->nr);
    /* Panels of whole tiles, at least four per thread where the layer is large enough (rounded
     * down: 10 tiles in panels of 2 gave 3 panels to one thread and 2 to the other), and for
     * small layers the output channel blocks split too so that every thread has work. */
    const size_t tiles = div_up(pixels, mr);
    size_t per_panel = tiles / (4 * (size_t)threads);
    const size_t cap = tiles_per_panel_max(k, mr);
    per_panel = per_panel < 1 ? 1 : per_panel > cap ? cap : per_panel;
    const size_t panels = div_up(tiles, per_panel);
    size_t groups = 1;
    if (panels < 2 * (size_t)threads) {
        groups = div_up(2 * (size_t)threads, panels);
        groups = groups > blocks ? blocks : groups;
    }
    job->panel_pixels = per_panel * mr;
    job->groups = groups;
    job->head_panels = panels;
    if (threads == 1 || groups > 1 || per_panel == 1) {
        return panels * groups;
    }
    /* The threads take the tasks in order as they come free, so they finish at most one task
     * apart: the last round of panels (one a thread) is cut into single micro-kernel tiles, as in
     * the Winograd blocks (conv3x3_winograd.c). */
    const size_t tail = (size_t)threads * per_panel;
    job->head_panels = tiles > tail ? (tiles - tail) / per_panel : 0;
    return job->head_panels + div_up(pixels - job->head_panels * job->panel_pixels, mr);
}

/* Task (panel, group): the panel's patches times the group's output channel blocks. A task of a
 * split panel gathers the patches itself: panels are split in the smallest layers only, where
 * that costs next to nothing. */
void pyd_conv3x3_task(void *context, uint32_t thread, size_t task) {
    const pyd_conv3x3_job *job = context;
    const pyd_conv3x3_shape *s = job->shape;
    const pyd_gemm_ukernel *uk = job->ukernel;
    const size_t pixels = (size_t)s->out_height * (size_t)s->out_width;
    const size_t k = 9 * (size_t)s->in_channels, mr = uk->mr, nr = uk->nr;
    const size_t cout = (size_t)s->out_channels, blocks = div_up(cout, nr);
    const size_t ldc = (size_t)s->out_stride;
    const float *bias = job->packed + blocks * k * nr;
    float *scratch = job->scratch + job->scratch_stride * thread;
    const size_t panel = task / job->groups, group = task % job->groups;
    const size_t head = job->head_panels;
    const size_t first = panel < head ? panel * job->panel_pixels
                                      : head * job->panel_pixels + (panel - head) * mr;
    const size_t size = panel < head ? job->panel_pixels : mr;
    const size_t count = pixels - first < size ? pixels - first : size;
    const size_t ntiles = div_up(count, mr);
    im2col_panel(s, job->input, first, count, ntiles * mr, scratch);
    const size_t block_begin = blocks * group / job->groups;
    const size_t block_end = blocks * (group + 1) / job->groups;
    for (size_t jb = block_begin; jb < block_end; jb++) {
        const size_t j = jb * nr;
        const float *b = job->packed + jb * k * nr;
        for (size_t t = 0; t < ntiles; t++) {
            const size_t row = t * mr;
            uk->fn(count - row < mr ? count - row : mr, cout - j, k, scratch + row * k, k, b,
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
