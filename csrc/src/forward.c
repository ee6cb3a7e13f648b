/* forward.c: the forward pass, the plan's steps one after the other, each on the model's threads,
 * and the infer entry points. The hot path allocates nothing: a workspace grows only when it is
 * too small. */
#include <stdatomic.h>
#include <stdint.h> /* PTRDIFF_MAX, UINTPTR_MAX */
#include <stdlib.h>
#include <string.h>

#include "../common/aligned_alloc.h"
#include "error.h"
#include "forward.h"

/* The internal format of a frame's pixel format. */
static int32_t input_format(int32_t format) {
    return format == PYDNET_FORMAT_RGB_U8   ? PYD_INPUT_RGB_U8
           : format == PYDNET_FORMAT_BGR_U8 ? PYD_INPUT_BGR_U8
                                            : PYD_INPUT_F32;
}

static size_t frame_element_size(const pydnet_frame *f) {
    return f->format == PYDNET_FORMAT_RGB_F32 ? sizeof(float) : 1;
}

/* A frame's row stride in elements (bytes or floats). */
static int64_t frame_row_elements(const pydnet_frame *f) {
    return f->row_stride > 0 ? f->row_stride / (int64_t)frame_element_size(f)
                             : (int64_t)f->width * 3;
}

/* The network input: a frame at the network size, read in place, or the resized frame. */
typedef struct network_input {
    const void *data;
    int32_t format;             /* a pyd_input_format */
    int64_t row_stride;         /* elements */
    const pydnet_frame *resize_from;    /* not NULL: resize this frame into `resized` first */
    float *resized;                     /* then data == resized */
} network_input;

typedef struct run_context {
    const pydnet_model *model;
    uint8_t *base;
    const pyd_plan *plan;
    const pyd_observer *observer;
    const network_input *input;
    float *disparity;
    int kept_ready;             /* the kept steps' weights are in the workspace (pyd_step.kept) */
} run_context;

/* A step's operand: a workspace buffer or the caller's disparity. */
static float *buffer_at(const run_context *rc, uint64_t offset) {
    return offset == PYD_PLAN_OUTPUT ? rc->disparity
                                     : (float *)(void *)(rc->base + (size_t)offset);
}

/* A step's job, which its tasks read: one of these, on this frame. */
typedef union step_job {
    pyd_conv3x3_job conv;
    pyd_wino_job wino;
    pyd_wino_ws_job ws;
    pyd_channel0_job channel0;
    pyd_deconv2x2_job deconv;
    pyd_head_job head;
    pyd_resize_job resize;
} step_job;

/* The shape of a conv step on its whole maps. */
static pyd_conv3x3_shape conv_shape(const run_context *rc, const pyd_step *st) {
    const int from_input = st->in == PYD_PLAN_INPUT;
    return (pyd_conv3x3_shape){
        .in_height = st->in_height,
        .in_width = st->in_width,
        .in_channels = st->conv->in_channels,
        .in_stride = st->in_stride,
        .out_height = st->out_height,
        .out_width = st->out_width,
        .out_channels = st->conv->out_channels,
        .out_stride = st->out_stride,
        .stride = st->conv->stride,
        .pad_top = st->pad_top,
        .pad_left = st->pad_left,
        .activation = st->activation,
        .alpha = rc->model->info.leaky_alpha,
        .in_format = from_input ? rc->input->format : PYD_INPUT_F32,
        .in_row_stride = from_input ? rc->input->row_stride : 0,
    };
}

/* The weights a conv step runs on: a Winograd layer's transformed into the workspace (they are
 * the compact 3x3 ones in the model: model.h), unless an earlier pass of the plan left them there
 * (a kept step), an im2col layer's as packed. */
static const float *step_weights(const run_context *rc, const pyd_step *st) {
    const pyd_conv_layer *c = st->conv;
    if (st->dot != NULL) {
        return c->channel0;
    }
    if (c->winograd == NULL || st->ws) {
        return c->packed;
    }
    const pydnet_model *m = rc->model;
    float *packed = buffer_at(rc, st->weights);
    if (st->kept && rc->kept_ready) {
        return packed;
    }
    pyd_wino_weights_job job = {.transforms = c->winograd, .in_channels = c->in_channels,
                                .out_channels = c->out_channels, .nr = c->ukernel->nr,
                                .raw = c->packed, .packed = packed,
                                .scratch = buffer_at(rc, rc->plan->scratch),
                                .scratch_stride = (size_t)rc->plan->scratch_per_thread};
    pyd_threadpool_parallelize(m->pool, pyd_wino_weights_task, &job,
                               pyd_wino_weights_job_init(&job));
    return packed;
}

/* Runs layer c with `weights` (step_weights) on shape s (which must outlive the call) from `in`
 * into `out`, on the model's threads. */
static void run_conv(const run_context *rc, const pyd_step *st, const float *weights,
                     const pyd_conv3x3_shape *s, const void *in, float *out) {
    const pydnet_model *m = rc->model;
    const pyd_conv_layer *c = st->conv;
    float *scratch = buffer_at(rc, rc->plan->scratch);
    const size_t scratch_stride = (size_t)rc->plan->scratch_per_thread;
    step_job job;
    if (st->dot != NULL) {
        job.channel0 = (pyd_channel0_job){.shape = s, .dot = st->dot, .input = in,
                                          .packed = weights, .output = out, .scratch = scratch,
                                          .scratch_stride = scratch_stride};
        pyd_threadpool_parallelize(m->pool, pyd_channel0_task, &job,
                                   pyd_channel0_job_init(&job.channel0, m->threads));
    } else if (st->ws) {
        job.ws = (pyd_wino_ws_job){.transforms = c->winograd, .shape = s, .ukernel = c->ukernel,
                                   .input = in, .raw = weights, .bias = c->bias, .output = out,
                                   .v = buffer_at(rc, st->weights), .scratch = scratch,
                                   .scratch_stride = scratch_stride};
        pyd_threadpool_parallelize(m->pool, pyd_wino_ws_input_task, &job,
                                   pyd_wino_ws_input_init(&job.ws));
        pyd_threadpool_parallelize(m->pool, pyd_wino_ws_task, &job,
                                   pyd_wino_ws_init(&job.ws, m->threads));
    } else if (c->winograd != NULL) {
        job.wino = (pyd_wino_job){.transforms = c->winograd, .shape = s, .ukernel = c->ukernel,
                                  .input = in, .packed = weights, .bias = c->bias,
                                  .output = out, .scratch = scratch,
                                  .scratch_stride = scratch_stride};
        pyd_threadpool_parallelize(m->pool, pyd_wino_task, &job,
                                   pyd_wino_job_init(&job.wino, m->threads));
    } else {
        job.conv = (pyd_conv3x3_job){.shape = s, .ukernel = c->ukernel, .input = in,
                                     .packed = weights, .output = out, .scratch = scratch,
                                     .scratch_stride = scratch_stride};
        pyd_threadpool_parallelize(m->pool, pyd_conv3x3_task, &job,
                                   pyd_conv3x3_job_init(&job.conv, m->threads));
    }
}

/* One step: its tasks on the model's threads, returning when all are done. */
static void run_step(const run_context *rc, const pyd_step *st) {
    const pydnet_model *m = rc->model;
    const pydnet_info *d = &m->info;
    const void *in = st->in == PYD_PLAN_INPUT ? rc->input->data : buffer_at(rc, st->in);
    float *out = buffer_at(rc, st->out);
    float *scratch = buffer_at(rc, rc->plan->scratch);
    const size_t scratch_stride = (size_t)rc->plan->scratch_per_thread;
    pyd_task_fn task = NULL;
    size_t tasks = 0;
    step_job job;
    switch (st->kind) {
    case PYD_STEP_CONV: {
        const pyd_conv3x3_shape s = conv_shape(rc, st);
        run_conv(rc, st, step_weights(rc, st), &s, in, out);
        return;
    }
    case PYD_STEP_DECONV: {
        const pyd_deconv_layer *u = st->deconv;
        job.deconv = (pyd_deconv2x2_job){.in_height = st->in_height, .in_width = st->in_width,
                                         .in_channels = u->in_channels,
                                         .in_stride = st->in_stride, .input = in,
                                         .ukernel = u->ukernel, .packed = u->packed,
                                         .out_channels = u->out_channels,
                                         .out_stride = st->out_stride, .output = out,
                                         .activation = st->activation, .alpha = d->leaky_alpha,
                                         .scratch = scratch, .scratch_stride = scratch_stride};
        task = pyd_deconv2x2_task;
        tasks = pyd_deconv2x2_job_init(&job.deconv, m->threads);
        break;
    }
    case PYD_STEP_HEAD:
        job.head = (pyd_head_job){.input = in, .height = st->in_height, .width = st->in_width,
                                  .in_stride = st->in_stride,
                                  .relu = (d->flags & PYDNET_FLAG_RELU_HEAD) != 0,
                                  .scale = d->output_scale, .output = out};
        task = pyd_head_task;
        tasks = pyd_head_job_init(&job.head, m->threads);
        break;
    case PYD_STEP_RESIZE:
        job.resize = (pyd_resize_job){.src = in, .src_height = st->in_height,
                                      .src_width = st->in_width, .channels = 1,
                                      .format = PYD_INPUT_F32, .dst = out,
                                      .dst_height = st->out_height, .dst_width = st->out_width,
                                      .mode = d->resize};
        task = pyd_resize_task;
        tasks = pyd_resize_job_init(&job.resize, m->threads);
        break;
    }
    pyd_threadpool_parallelize(m->pool, task, &job, tasks);
}

static double observer_now(const pyd_observer *obs) {
    return obs != NULL && obs->clock != NULL ? obs->clock() : 0.0;
}

/* Row `row` of a conv step's input `base` (shape s). */
static const void *input_row(const pyd_conv3x3_shape *s, const void *base, int32_t row) {
    const size_t element = s->in_format == PYD_INPUT_F32 ? sizeof(float) : 1;
    const size_t per_row = s->in_row_stride > 0 ? (size_t)s->in_row_stride
                                                : (size_t)s->in_width * (size_t)s->in_stride;
    return (const uint8_t *)base + (size_t)row * per_row * element;
}

/* A band-fused group (plan.h): every member's weights first, then band after band: in each,
 * every member first moves the rows its band buffer keeps to the front, then computes its new
 * rows from the rows of its input the schedule kept. */
static void run_group(const run_context *rc, const pyd_band_group *g) {
    const pyd_step *steps = rc->plan->steps + g->first;
    const int32_t count = g->count, height = steps[count - 1].out_height;
    const pyd_observer *obs = rc->observer;
    int32_t first[PYD_MAX_BAND_STEPS] = {0}, done[PYD_MAX_BAND_STEPS] = {0};
    double seconds[PYD_MAX_BAND_STEPS] = {0};
    const float *weights[PYD_MAX_BAND_STEPS];
    for (int32_t j = 0; j < count; j++) {
        const double t0 = observer_now(obs);
        weights[j] = step_weights(rc, &steps[j]);
        seconds[j] = observer_now(obs) - t0;
    }
    for (int32_t end = 0; end < height;) {
        end = end + g->band < height ? end + g->band : height;
        int32_t was_first[PYD_MAX_BAND_STEPS], was_done[PYD_MAX_BAND_STEPS];
        memcpy(was_first, first, sizeof first);
        memcpy(was_done, done, sizeof done);
        pyd_band_schedule(steps, count, end, first, done);
        for (int32_t j = 0; j < count; j++) {
            const pyd_step *st = &steps[j];
            const double t0 = observer_now(obs);
            const size_t out_row = (size_t)st->out_width * (size_t)st->out_stride;
            float *out = buffer_at(rc, st->out);
            if (first[j] > was_first[j]) {
                memmove(out, out + (size_t)(first[j] - was_first[j]) * out_row,
                        (size_t)(was_done[j] - first[j]) * out_row * sizeof(float));
            }
            if (done[j] > was_done[j]) {
                /* Input rows [lo, hi) for output rows [was_done, done), as a sub-map whose pad
                 * is the layer's only at the edges of the map. */
                pyd_conv3x3_shape s = conv_shape(rc, st);
                const int32_t top = was_done[j] * s.stride - st->pad_top;
                const int32_t bottom = (done[j] - 1) * s.stride - st->pad_top + 3;
                const int32_t lo = top > 0 ? top : 0;
                const int32_t hi = bottom < st->in_height ? bottom : st->in_height;
                const void *in = st->in == PYD_PLAN_INPUT ? rc->input->data
                                                          : buffer_at(rc, st->in);
                in = input_row(&s, in, lo - (j > 0 ? first[j - 1] : 0));
                s.in_height = hi - lo;
                s.out_height = done[j] - was_done[j];
                s.pad_top = lo - top;
                run_conv(rc, st, weights[j], &s, in,
                         out + (size_t)(was_done[j] - (j + 1 < count ? first[j] : 0)) * out_row);
            }
            seconds[j] += observer_now(obs) - t0;
        }
    }
    for (int32_t j = 0; obs != NULL && j < count; j++) {
        obs->on_layer(obs->state, &steps[j],
                      j + 1 < count ? NULL : buffer_at(rc, steps[j].out), seconds[j]);
    }
}

/* The whole forward pass: the frame resized if it must be, then the steps in order. */
static void forward(const run_context *rc, int32_t height, int32_t width) {
    const pydnet_model *m = rc->model;
    const network_input *input = rc->input;
    const pyd_observer *obs = rc->observer;
    if (input->resize_from != NULL) {
        const pydnet_frame *f = input->resize_from;
        pyd_resize_job job = {.src = f->data, .src_height = f->height, .src_width = f->width,
                              .channels = 3, .format = input_format(f->format),
                              .row_stride = frame_row_elements(f), .dst = input->resized,
                              .dst_height = height, .dst_width = width,
                              .mode = m->info.resize};
        pyd_threadpool_parallelize(m->pool, pyd_resize_task, &job,
                                   pyd_resize_job_init(&job, m->threads));
    }
    for (int32_t i = 0; i < rc->plan->step_count;) {
        const pyd_step *st = &rc->plan->steps[i];
        if (st->group >= 0) {
            const pyd_band_group *g = &rc->plan->groups[st->group];
            run_group(rc, g);
            i += g->count;
            continue;
        }
        const double t0 = observer_now(obs);
        run_step(rc, st);
        if (obs != NULL) {
            obs->on_layer(obs->state, st, buffer_at(rc, st->out), observer_now(obs) - t0);
        }
        i++;
    }
}

/* Whether no value is NaN or infinite, by the exponent bits: a branch-free loop that compilers
 * vectorise (isfinite() per element does not). */
static int all_finite(const float *values, size_t n) {
    uint32_t bad = 0;
    for (size_t i = 0; i < n; i++) {
        uint32_t bits;
        memcpy(&bits, &values[i], sizeof bits);
        bad |= (uint32_t)((bits & 0x7F800000u) == 0x7F800000u);
    }
    return bad == 0;
}

/* Rows a task of the finite check of a float frame: 24 K floats of a 512-wide one. The frame
 * comes from memory, so the threads' scans overlap their loads (60 us on one thread at 256x512,
 * about 1% of a level-3 pass). */
#define FINITE_ROWS 16

typedef struct finite_job {
    const float *data;
    size_t row_elements, values; /* floats from one row to the next, and checked in each */
    int32_t height;
    _Atomic int32_t first_bad;   /* the first row with a NaN or an infinity, else height */
} finite_job;

static void finite_task(void *context, uint32_t thread, size_t task) {
    (void)thread;
    finite_job *j = context;
    const int32_t begin = (int32_t)task * FINITE_ROWS;
    const int32_t end = j->height - begin < FINITE_ROWS ? j->height : begin + FINITE_ROWS;
    for (int32_t y = begin; y < end && y < atomic_load(&j->first_bad); y++) {
        if (!all_finite(j->data + (size_t)y * j->row_elements, j->values)) {
            int32_t seen = atomic_load(&j->first_bad);
            while (y < seen && !atomic_compare_exchange_weak(&j->first_bad, &seen, y)) {
            }
            return;
        }
    }
}

static pydnet_status check_frame(const pydnet_model *m, const pydnet_frame *f,
                                 pydnet_error *error) {
    if (f->data == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "the frame's data is NULL");
    }
    if (f->format != PYDNET_FORMAT_RGB_U8 && f->format != PYDNET_FORMAT_BGR_U8 &&
        f->format != PYDNET_FORMAT_RGB_F32) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "frame format %d; use a pydnet_pixel_format", (int)f->format);
    }
    if (f->height <= 0 || f->width <= 0 || f->height > PYDNET_MAX_FRAME_SIDE ||
        f->width > PYDNET_MAX_FRAME_SIDE) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "frame size %dx%d must be positive, at most %d a side",
                             (int)f->height, (int)f->width, PYDNET_MAX_FRAME_SIDE);
    }
    const size_t element = frame_element_size(f);
    if ((uintptr_t)f->data % element != 0) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "float frame data must be aligned to 4 bytes");
    }
    const int64_t row_bytes = (int64_t)f->width * 3 * (int64_t)element;
    if (f->row_stride != 0 && (f->row_stride < row_bytes || f->row_stride % (int64_t)element)) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "row_stride %lld: it must be 0 or at least %lld bytes (width x 3 x "
                             "%zu), a multiple of %zu",
                             (long long)f->row_stride, (long long)row_bytes, element, element);
    }
    /* The rows' extent must fit a pointer difference and not wrap past the end of memory: no
     * buffer has such a stride, and the row pointers made from it overflowed (reading at random). */
    const uint64_t stride = f->row_stride != 0 ? (uint64_t)f->row_stride : (uint64_t)row_bytes;
    const uint64_t before_last = (uint64_t)f->height - 1, room = (uint64_t)PTRDIFF_MAX - row_bytes;
    if ((before_last > 0 && stride > room / before_last) ||
        (uint64_t)(uintptr_t)f->data > (uint64_t)UINTPTR_MAX - (before_last * stride + row_bytes)) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "row_stride %lld: %d rows of it reach past the address space; pass "
                             "the buffer's row stride",
                             (long long)f->row_stride, (int)f->height);
    }
    if (f->format == PYDNET_FORMAT_RGB_F32) {
        finite_job job = {.data = f->data, .row_elements = (size_t)frame_row_elements(f),
                          .values = (size_t)f->width * 3, .height = f->height};
        atomic_init(&job.first_bad, f->height);
        pyd_threadpool_parallelize(m->pool, finite_task, &job,
                                   ((size_t)f->height + FINITE_ROWS - 1) / FINITE_ROWS);
        const int32_t y = atomic_load(&job.first_bad);
        if (y < f->height) {
            return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                                 "the image has a NaN or infinite value in row %d", (int)y);
        }
    }
    return PYDNET_OK;
}

pydnet_status pyd_run(const pydnet_model *model, pydnet_workspace *workspace,
                      const pydnet_frame *frame, int32_t height, int32_t width, int32_t level,
                      float *disparity, int32_t out_height, int32_t out_width,
                      const pyd_observer *obs, pydnet_error *error) {
    if (model == NULL || workspace == NULL || frame == NULL || disparity == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "model, workspace, frame and disparity must not be NULL");
    }
    if (workspace->model != model) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "the workspace was created for another model");
    }
    pydnet_status status = pyd_check_level(model, level, error);
    if (status == PYDNET_OK) {
        status = pyd_network_size(model, &height, &width, error);
    }
    if (status == PYDNET_OK) {
        status = check_frame(model, frame, error);
    }
    if (status != PYDNET_OK) {
        return status;
    }
    if (out_height <= 0 || out_width <= 0 || out_height > PYDNET_MAX_FRAME_SIDE ||
        out_width > PYDNET_MAX_FRAME_SIDE) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "output size %dx%d must be positive, at most %d", (int)out_height,
                             (int)out_width, PYDNET_MAX_FRAME_SIDE);
    }
    const int resize = frame->height != height || frame->width != width;
    const pyd_plan_key key = {height, width, level, out_height, out_width, resize,
                              obs == NULL || obs->clock != NULL};
    if (workspace->plan == NULL && !workspace->uncached) {
        workspace->plan = malloc(sizeof *workspace->plan); /* NULL: plan on the stack */
    }
    pyd_plan local;
    pyd_plan *p = workspace->plan != NULL ? workspace->plan : &local;
    if (p == &local || !workspace->plan_valid ||
        memcmp(&workspace->plan_key, &key, sizeof key) != 0) {
        /* A workspace object keeps the transformed weights of as many Winograd layers as fit in
         * the bytes that level 1 needs at this size beyond this level's own (the memory of the
         * deepest pass, which it may hold anyway): at level 3 and 256x512 a tenth of a pass on
         * one thread went to transforming them again. The caller's buffer holds no state. */
        uint64_t budget = 0;
        if (p != &local && level > 1 && key.fuse) { /* a hook's unfused pass: more already */
            pyd_make_plan(model, height, width, 1, out_height, out_width, resize, 1, 0, p);
            budget = p->total;
        }
        pyd_make_plan(model, height, width, level, out_height, out_width, resize, key.fuse,
                      budget, p);
        workspace->plan_key = key;
        workspace->plan_valid = p != &local;
        workspace->kept_ready = 0;
    }
    if (p->total > SIZE_MAX) {
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY,
                             "a %llu-byte workspace does not fit this target's address space",
                             (unsigned long long)p->total);
    }
    if (workspace->capacity < p->total) {
        void *grown = pyd_aligned_alloc((size_t)p->total);
        if (grown == NULL) {
            return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY,
                                 "out of memory allocating a %llu-byte workspace",
                                 (unsigned long long)p->total);
        }
        pyd_aligned_free(workspace->buffer);
        workspace->buffer = grown;
        workspace->capacity = (size_t)p->total;
        workspace->kept_ready = 0;
    }
    network_input input = {frame->data, input_format(frame->format), frame_row_elements(frame),
                           NULL, NULL};
    if (resize) {
        float *resized = (float *)(void *)((uint8_t *)workspace->buffer + (size_t)p->input);
        input = (network_input){resized, PYD_INPUT_F32, 0, frame, resized};
    }
    const run_context rc = {model, workspace->buffer, p, obs, &input, disparity,
                            workspace->kept_ready};
    forward(&rc, height, width);
    workspace->kept_ready = workspace->plan_valid;
    return pyd_set_ok(error);
}

typedef struct hook_state {
    pydnet_layer_hook hook;
    void *user_data;
} hook_state;

static void call_hook(void *state, const pyd_step *step, const float *data, double seconds) {
    (void)seconds;
    const hook_state *h = state;
    if (step->kind == PYD_STEP_RESIZE) {
        return; /* the output itself, not a layer of the network */
    }
    const pydnet_tensor_view view = {step->name,         step->out_height, step->out_width,
                                     step->out_channels, step->out_stride, data};
    h->hook(h->user_data, &view);
}

pydnet_status pydnet_infer_with_hook(const pydnet_model *model, pydnet_workspace *workspace,
                                     const float *image, int32_t height, int32_t width,
                                     int32_t level, float *disparity, int32_t out_height,
                                     int32_t out_width, pydnet_layer_hook hook, void *user_data,
                                     pydnet_error *error) {
    hook_state state = {hook, user_data};
    const pyd_observer obs = {call_hook, NULL, &state};
    const pydnet_status status = pyd_check_image_size(model, height, width, error);
    if (status != PYDNET_OK) {
        return status;
    }
    const pydnet_frame frame = pyd_image_frame(image, height, width);
    return pyd_run(model, workspace, &frame, height, width, level, disparity, out_height, out_width,
               hook != NULL ? &obs : NULL, error);
}

pydnet_status pydnet_infer(const pydnet_model *model, pydnet_workspace *workspace,
                           const float *image, int32_t height, int32_t width, int32_t level,
                           float *disparity, int32_t out_height, int32_t out_width,
                           pydnet_error *error) {
    return pydnet_infer_with_hook(model, workspace, image, height, width, level, disparity,
                                  out_height, out_width, NULL, NULL, error);
}

pydnet_status pydnet_infer_frame(const pydnet_model *model, pydnet_workspace *workspace,
                                 const pydnet_frame *frame, int32_t net_height, int32_t net_width,
                                 int32_t level, float *disparity, int32_t out_height,
                                 int32_t out_width, pydnet_error *error) {
    return pyd_run(model, workspace, frame, net_height, net_width, level, disparity, out_height,
               out_width, NULL, error);
}

pydnet_status pydnet_infer_frame_in_buffer(const pydnet_model *model, void *buffer,
                                           size_t buffer_size, const pydnet_frame *frame,
                                           int32_t net_height, int32_t net_width, int32_t level,
                                           float *disparity, int32_t out_height,
                                           int32_t out_width, pydnet_error *error) {
    if (model == NULL || buffer == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "model and buffer must not be NULL");
    }
    const size_t needed = pydnet_workspace_size(model, level, net_height, net_width);
    if (needed == 0) {
        pydnet_status status = pyd_check_level(model, level, error);
        if (status == PYDNET_OK) {
            status = pyd_network_size(model, &net_height, &net_width, error);
        }
        /* Valid arguments whose workspace exceeds the address space (a 32-bit target and a very
         * large network size): no buffer can hold it. */
        return status != PYDNET_OK
                   ? status
                   : pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY,
                                   "a workspace for a %dx%d network at level %d does not fit "
                                   "this target's address space; use a smaller network size",
                                   (int)net_height, (int)net_width, (int)level);
    }
    if (buffer_size < needed) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "the buffer has %zu bytes; this level and size need %zu "
                             "(pydnet_workspace_size)",
                             buffer_size, needed);
    }
    const uintptr_t address = (uintptr_t)buffer;
    const size_t skip = (PYD_ALIGNMENT - address % PYD_ALIGNMENT) % PYD_ALIGNMENT;
    /* A workspace on the stack over the caller's memory: its capacity covers the plan, so pyd_run
     * allocates nothing. */
    pydnet_workspace ws = {.model = model, .buffer = (uint8_t *)buffer + skip,
                           .capacity = buffer_size - skip, .uncached = 1};
    return pyd_run(model, &ws, frame, net_height, net_width, level, disparity, out_height, out_width,
               NULL, error);
}

