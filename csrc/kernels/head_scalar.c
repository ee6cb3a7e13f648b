/* The disparity head: scale * sigmoid of channel 0 only (channel 1, the right disparity, is used
 * in training alone). */
#include <math.h>

#include "kernels.h"

void pyd_sigmoid_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                      float scale, float *output, int32_t threads) {
    const long n = (long)height * (long)width;
#pragma omp parallel for num_threads(threads) schedule(static) if (threads > 1 && n > 16384)
    for (long i = 0; i < n; i++) {
        const float x = input[(size_t)i * (size_t)in_stride];
        output[i] = scale / (1.0f + expf(-x));
    }
}
