/* The portable row function of the 3x3 convolution to one channel (kernels.h: pyd_dot3x3_fn):
 * one pixel at a time, each dot product summed in order. */
#include "kernels.h"

void pyd_dot3x3__scalar(const float *const *rows, const float *const *weights, size_t nrows,
                        size_t cin, size_t n, float bias, float *out, size_t out_stride) {
    const size_t span = 3 * cin;
    for (size_t p = 0; p < n; p++) {
        float sum = 0.0f;
        for (size_t r = 0; r < nrows; r++) {
            const float *x = rows[r] + p * cin, *w = weights[r];
            for (size_t k = 0; k < span; k++) {
                sum += x[k] * w[k];
            }
        }
        out[p * out_stride] = sum + bias;
    }
}
