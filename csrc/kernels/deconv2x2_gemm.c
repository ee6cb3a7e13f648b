/* 2x2 stride-2 transposed convolution as GEMMs on the conv micro-kernels: every input pixel owns
 * a disjoint 2x2 output block, so each of the four positions (dy, dx) of the block is one GEMM,
 * [pixels][cin] x [cin][cout]. Consecutive input pixels of a row land two output pixels apart, so
 * a micro-kernel tile of pixels within one input row writes its outputs in place, rows
 * 2 * out_stride apart, into the (concatenated) output: no scatter and no copy. A kernel whose nr
 * is cout (12x8 for PyD-Net's 8 channels on AVX2) makes that one call a position. */
#include <string.h>

#include "../common/aligned_alloc.h"
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

/* Column blocks of one position: cout padded to nr. */
static size_t blocks_of(int32_t out_channels, uint32_t nr) {
    return ((size_t)out_channels + nr - 1) / nr;
}

size_t pyd_deconv2x2_packed_floats(int32_t in_channels, int32_t out_channels, uint32_t nr) {
    const size_t b = blocks_of(out_channels, nr);
    return 4 * b * nr * (size_t)in_channels + b * nr;
}

void pyd_deconv2x2_pack(int32_t in_channels, int32_t out_channels, uint32_t nr,
                        const float *weights_iohw, const float *bias, float *packed) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels;
    const size_t b = blocks_of(out_channels, nr);
    memset(packed, 0, pyd_deconv2x2_packed_floats(in_channels, out_channels, nr) * sizeof(float));
    float *packed_bias = packed + 4 * b * nr * cin;
    for (size_t t = 0; t < 4; t++) {
        for (size_t co = 0; co < cout; co++) {
            float *column = packed + (t * b + co / nr) * cin * nr + co % nr;
            for (size_t ci = 0; ci < cin; ci++) {
                column[ci * nr] = weights_iohw[(ci * cout + co) * 4 + t];
            }
        }
    }
    for (size_t co = 0; co < cout; co++) {
        packed_bias[co] = bias[co];
    }
}

size_t pyd_deconv2x2_scratch_floats(int32_t in_channels, int32_t out_channels, uint32_t mr) {
    (void)out_channels; /* the outputs go in place */
    return (size_t)mr * (size_t)in_channels;
}

/* Micro-kernel tiles a task. */
#define TASK_TILES 4

/* Tiles of mr pixels along each input row, the last one of a row shorter. */
static size_t tiles_x_of(const pyd_deconv2x2_job *job) {
    const size_t mr = job->ukernel->mr;
    return ((size_t)job->in_width + mr - 1) / mr;
}

size_t pyd_deconv2x2_job_init(pyd_deconv2x2_job *job, int threads) {
    (void)threads; /* tasks of a fixed size: enough of them for any thread count here */
    const size_t tiles = (size_t)job->in_height * tiles_x_of(job);
    return (tiles + TASK_TILES - 1) / TASK_TILES;
}

void pyd_deconv2x2_task(void *context, uint32_t thread, size_t task) {
    const pyd_deconv2x2_job *job = context;
    const pyd_gemm_ukernel *uk = job->ukernel;
    const size_t cin = (size_t)job->in_channels, cout = (size_t)job->out_channels;
    const size_t mr = uk->mr, nr = uk->nr, b = blocks_of(job->out_channels, uk->nr);
    const size_t in_width = (size_t)job->in_width, ow = 2 * in_width;
    const size_t pixels = (size_t)job->in_height * in_width;
    const size_t in_stride = (size_t)job->in_stride, out_stride = (size_t)job->out_stride;
    const size_t tiles_x = tiles_x_of(job), tiles = (size_t)job->in_height * tiles_x;
    const float *bias = job->packed + 4 * b * nr * cin;
    float *a_tail = job->scratch + job->scratch_stride * thread;
    const size_t end = tiles - task * TASK_TILES < TASK_TILES ? tiles : (task + 1) * TASK_TILES;
    for (size_t tile = task * TASK_TILES; tile < end; tile++) {
        const size_t y = tile / tiles_x, x = tile % tiles_x * mr;
        const size_t rows = in_width - x < mr ? in_width - x : mr, first = y * in_width + x;
        const float *a = job->input + first * in_stride;
        size_t lda = in_stride;
        if (first + mr > pixels) {
            /* The micro-kernel reads mr rows (past the row is the next row's pixels, whose
             * outputs it does not store): give the tensor's last tile zero rows, not memory past
             * it. */
            memset(a_tail, 0, mr * cin * sizeof(float));
            for (size_t r = 0; r < rows; r++) {
                memcpy(a_tail + r * cin, a + r * lda, cin * sizeof(float));
            }
            a = a_tail;
            lda = cin;
        }
        for (size_t t = 0; t < 4; t++) {
            float *c = job->output + ((2 * y + t / 2) * ow + 2 * x + t % 2) * out_stride;
            for (size_t jb = 0; jb < b; jb++) {
                uk->fn(rows, cout - jb * nr, cin, a, lda, job->packed + (t * b + jb) * cin * nr,
                       bias + jb * nr, c + jb * nr, 2 * out_stride, job->activation, job->alpha);
            }
        }
    }
}

int32_t pyd_deconv2x2s2_run(int32_t ukernel, int32_t in_height, int32_t in_width,
                            int32_t in_channels, int32_t in_stride, const float *input,
                            const float *weights_iohw, const float *bias, int32_t out_channels,
                            int32_t out_stride, float *output, int32_t activation, float alpha,
                            int32_t threads) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(ukernel);
    if (uk == NULL || !pyd_isa_supported(uk->isa) || threads < 1) {
        return -1;
    }
    const size_t packed_floats =
        (pyd_deconv2x2_packed_floats(in_channels, out_channels, uk->nr) + 15) / 16 * 16;
    const size_t per_thread = pyd_deconv2x2_scratch_floats(in_channels, out_channels, uk->mr);
    const size_t bytes = (packed_floats + per_thread * (size_t)threads) * sizeof(float);
    float *packed = pyd_aligned_alloc(bytes);
    if (packed == NULL) {
        return -1;
    }
    pyd_deconv2x2_pack(in_channels, out_channels, uk->nr, weights_iohw, bias, packed);
    pyd_deconv2x2_job job = {.in_height = in_height, .in_width = in_width,
                             .in_channels = in_channels, .in_stride = in_stride, .input = input,
                             .ukernel = uk, .packed = packed, .out_channels = out_channels,
                             .out_stride = out_stride, .output = output, .activation = activation,
                             .alpha = alpha, .scratch = packed + packed_floats,
                             .scratch_stride = per_thread};
    const size_t tasks = pyd_deconv2x2_job_init(&job, threads);
    pyd_threadpool_run((uint32_t)threads, pyd_deconv2x2_task, &job, tasks);
    pyd_aligned_free(packed);
    return 0;
}
