/* 2x2 stride-2 transposed convolution as a GEMM on the conv micro-kernels: every input pixel owns
 * a disjoint 2x2 output block, so it is one GEMM row per input pixel, [pixels][cin] x
 * [cin][4 cout], whose 2x2 block of outputs is then scattered to its four pixels. */
#include <string.h>

#include "../common/aligned_alloc.h"
#include "../common/copy_floats.h"
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

size_t pyd_deconv2x2_packed_floats(int32_t in_channels, int32_t out_channels, uint32_t nr) {
    const size_t n = 4 * (size_t)out_channels, blocks = (n + nr - 1) / nr;
    return blocks * nr * ((size_t)in_channels + 1u);
}

void pyd_deconv2x2_pack(int32_t in_channels, int32_t out_channels, uint32_t nr,
                        const float *weights_iohw, const float *bias, float *packed) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels, n = 4 * cout;
    const size_t blocks = (n + nr - 1) / nr;
    memset(packed, 0, pyd_deconv2x2_packed_floats(in_channels, out_channels, nr) * sizeof(float));
    float *packed_bias = packed + blocks * cin * nr;
    for (size_t j = 0; j < n; j++) {
        const size_t t = j / cout, co = j % cout;
        float *column = packed + (j / nr) * cin * nr + j % nr;
        for (size_t ci = 0; ci < cin; ci++) {
            column[ci * nr] = weights_iohw[(ci * cout + co) * 4 + t];
        }
        packed_bias[j] = bias[co];
    }
}

size_t pyd_deconv2x2_scratch_floats(int32_t in_channels, int32_t out_channels, uint32_t mr) {
    return (size_t)mr * ((size_t)in_channels + 4u * (size_t)out_channels);
}

/* Micro-kernel tiles of mr input pixels a task. */
#define TASK_TILES 4

size_t pyd_deconv2x2_job_init(pyd_deconv2x2_job *job, int threads) {
    (void)threads; /* tasks of a fixed size: enough of them for any thread count here */
    const size_t pixels = (size_t)job->in_height * (size_t)job->in_width;
    const size_t per_task = TASK_TILES * (size_t)job->ukernel->mr;
    return (pixels + per_task - 1) / per_task;
}

void pyd_deconv2x2_task(void *context, uint32_t thread, size_t task) {
    const pyd_deconv2x2_job *job = context;
    const pyd_gemm_ukernel *uk = job->ukernel;
    const size_t cin = (size_t)job->in_channels, cout = (size_t)job->out_channels, n = 4 * cout;
    const size_t mr = uk->mr, nr = uk->nr, blocks = (n + nr - 1) / nr;
    const size_t pixels = (size_t)job->in_height * (size_t)job->in_width;
    const size_t in_width = (size_t)job->in_width, ow = 2 * in_width;
    const size_t in_stride = (size_t)job->in_stride, out_stride = (size_t)job->out_stride;
    const float *bias = job->packed + blocks * cin * nr;
    float *a_tail = job->scratch + job->scratch_stride * thread, *tile = a_tail + mr * cin;
    const size_t begin = task * TASK_TILES * mr;
    const size_t end = pixels - begin < TASK_TILES * mr ? pixels : begin + TASK_TILES * mr;
    for (size_t first = begin; first < end; first += mr) {
        const size_t rows = end - first < mr ? end - first : mr;
        const float *a = job->input + first * in_stride;
        size_t lda = in_stride;
        if (rows < mr) {
            /* The micro-kernel reads mr rows: give the last tile zero rows, not memory past the
             * tensor. */
            memset(a_tail, 0, mr * cin * sizeof(float));
            for (size_t r = 0; r < rows; r++) {
                memcpy(a_tail + r * cin, a + r * lda, cin * sizeof(float));
            }
            a = a_tail;
            lda = cin;
        }
        for (size_t jb = 0; jb < blocks; jb++) {
            uk->fn(rows, n - jb * nr, cin, a, lda, job->packed + jb * cin * nr, bias + jb * nr,
                   tile + jb * nr, n, job->activation, job->alpha);
        }
        for (size_t r = 0; r < rows; r++) {
            const size_t y = (first + r) / in_width, x = (first + r) % in_width;
            for (size_t q = 0; q < 4; q++) {
                pyd_copy_floats(job->output + ((2 * y + q / 2) * ow + 2 * x + q % 2) * out_stride,
                                tile + r * n + q * cout, cout);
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
    const size_t packed_floats = pyd_deconv2x2_packed_floats(in_channels, out_channels, uk->nr);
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
