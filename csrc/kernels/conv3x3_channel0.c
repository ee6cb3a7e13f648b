/* The 3x3 convolution to one output channel (kernels.h): the layer, on an ISA's row function
 * (pyd_dot3x3_fn). A task is an output row: its pixels whose patch lies inside the input columns
 * run as one call of the row function on the input rows in place, the edge pixels each on a
 * zero-padded copy of their patch; input rows outside the map (the top and bottom padding, or a
 * band's) are left out of the sum rather than read as zeros. */
#include <string.h>

#include "../common/aligned_alloc.h"
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

size_t pyd_conv3x3_channel0_packed_floats(int32_t in_channels) {
    return 9u * (size_t)in_channels + 1u;
}

void pyd_conv3x3_channel0_pack(int32_t in_channels, const float *weights_oihw, const float *bias,
                               float *packed) {
    const size_t cin = (size_t)in_channels;
    for (size_t ky = 0; ky < 3; ky++) {
        for (size_t kx = 0; kx < 3; kx++) {
            for (size_t ci = 0; ci < cin; ci++) {
                packed[(ky * 3 + kx) * cin + ci] = weights_oihw[ci * 9 + ky * 3 + kx];
            }
        }
    }
    packed[9 * cin] = bias[0];
}

size_t pyd_conv3x3_channel0_scratch_floats(int32_t in_channels) {
    return 9u * (size_t)in_channels;
}

size_t pyd_channel0_job_init(const pyd_channel0_job *job, int threads) {
    (void)threads; /* a task a row suits every thread count */
    return (size_t)job->shape->out_height;
}

void pyd_channel0_task(void *context, uint32_t thread, size_t task) {
    const pyd_channel0_job *job = context;
    const pyd_conv3x3_shape *s = job->shape;
    const size_t cin = (size_t)s->in_channels, span = 3 * cin;
    const size_t row_floats = (size_t)s->in_width * cin, ostride = (size_t)s->out_stride;
    const int32_t oy = (int32_t)task, width = s->out_width, pad = s->pad_left;
    const float bias = job->packed[9 * cin];
    const float *rows[3], *weights[3];
    size_t nrows = 0;
    for (int32_t r = 0; r < 3; r++) {
        const int32_t iy = oy - s->pad_top + r;
        if (iy >= 0 && iy < s->in_height) {
            rows[nrows] = job->input + (size_t)iy * row_floats;
            weights[nrows] = job->packed + (size_t)r * span;
            nrows++;
        }
    }
    float *out = job->output + (size_t)oy * (size_t)width * ostride;
    /* Columns [lo, end): every tap inside the input. */
    const int32_t lo = pad > 0 ? pad : 0;
    int32_t end = s->in_width - 3 + pad + 1;
    end = end < width ? end : width;
    if (end > lo) {
        const float *shifted[3];
        for (size_t i = 0; i < nrows; i++) {
            shifted[i] = rows[i] + (size_t)(lo - pad) * cin;
        }
        job->dot->row(shifted, weights, nrows, cin, (size_t)(end - lo), bias,
                      out + (size_t)lo * ostride, ostride);
    }
    float *patch = job->scratch + job->scratch_stride * thread;
    for (int32_t ox = 0; ox < width; ox++) {
        if (ox == lo && end > lo) {
            ox = end - 1; /* the interior is done */
            continue;
        }
        const float *prows[3];
        for (size_t i = 0; i < nrows; i++) {
            float *dst = patch + i * span;
            for (int32_t kx = 0; kx < 3; kx++) {
                const int32_t ix = ox - pad + kx;
                if (ix >= 0 && ix < s->in_width) {
                    memcpy(dst + (size_t)kx * cin, rows[i] + (size_t)ix * cin, cin * sizeof(float));
                } else {
                    memset(dst + (size_t)kx * cin, 0, cin * sizeof(float));
                }
            }
            prows[i] = dst;
        }
        job->dot->row(prows, weights, nrows, cin, 1, bias, out + (size_t)ox * ostride, 1);
    }
}

int32_t pyd_conv3x3_channel0_run(int32_t isa, const pyd_conv3x3_shape *shape, const float *input,
                                 const float *weights_oihw, const float *bias, float *output,
                                 int32_t threads) {
    const pyd_dot3x3 *dot = pyd_select_dot3x3(isa);
    if (!pyd_isa_supported(isa) || dot == NULL || threads < 1 || shape->stride != 1 ||
        shape->in_format != PYD_INPUT_F32 || shape->in_stride != shape->in_channels ||
        shape->in_channels < 1 || shape->out_channels != 1 || shape->out_stride < 1 ||
        shape->activation != PYD_ACTIVATION_NONE ||
        (shape->in_row_stride != 0 &&
         shape->in_row_stride != (int64_t)shape->in_width * shape->in_channels)) {
        return -1;
    }
    const size_t packed_floats = pyd_conv3x3_channel0_packed_floats(shape->in_channels);
    const size_t per_thread = pyd_conv3x3_channel0_scratch_floats(shape->in_channels);
    float *packed =
        pyd_aligned_alloc((packed_floats + per_thread * (size_t)threads) * sizeof(float));
    if (packed == NULL) {
        return -1;
    }
    pyd_conv3x3_channel0_pack(shape->in_channels, weights_oihw, bias, packed);
    pyd_channel0_job job = {.shape = shape, .dot = dot, .input = input, .packed = packed,
                            .output = output, .scratch = packed + packed_floats,
                            .scratch_stride = per_thread};
    pyd_threadpool_run((uint32_t)threads, pyd_channel0_task, &job,
                       pyd_channel0_job_init(&job, threads));
    pyd_aligned_free(packed);
    return 0;
}
