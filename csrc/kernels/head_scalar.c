/* The disparity heads, on channel 0 only (channel 1, the right disparity, is used in training
 * alone): scale * sigmoid (PyD-Net, IROS 2018) and scale * relu (PyDNet2, T-ITS). */
#include <math.h>

#include "kernels.h"

void pyd_sigmoid_head_worker(const float *input, int32_t height, int32_t width,
                             int32_t in_stride, float scale, float *output, int thread,
                             int threads) {
    size_t begin, end;
    pyd_share((size_t)height * (size_t)width, thread, threads, &begin, &end);
    for (size_t i = begin; i < end; i++) {
        const float x = input[i * (size_t)in_stride];
        output[i] = scale / (1.0f + expf(-x));
    }
}

void pyd_sigmoid_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                      float scale, float *output, int32_t threads) {
    (void)threads; /* used by OpenMP alone */
#pragma omp parallel num_threads(threads)
    pyd_sigmoid_head_worker(input, height, width, in_stride, scale, output, PYD_THREAD_ID(),
                            PYD_TEAM_SIZE());
}

void pyd_relu_head_worker(const float *input, int32_t height, int32_t width, int32_t in_stride,
                          float scale, float *output, int thread, int threads) {
    size_t begin, end;
    pyd_share((size_t)height * (size_t)width, thread, threads, &begin, &end);
    for (size_t i = begin; i < end; i++) {
        const float x = input[i * (size_t)in_stride];
        output[i] = x > 0.0f ? scale * x : x == x ? 0.0f : x; /* NaN passes, as torch's relu */
    }
}

void pyd_relu_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                   float scale, float *output, int32_t threads) {
    (void)threads; /* used by OpenMP alone */
#pragma omp parallel num_threads(threads)
    pyd_relu_head_worker(input, height, width, in_stride, scale, output, PYD_THREAD_ID(),
                         PYD_TEAM_SIZE());
}
