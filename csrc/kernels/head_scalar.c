/* The disparity heads, on channel 0 only (channel 1, the right disparity, is used in training
 * alone): scale * sigmoid (PyD-Net, IROS 2018) and scale * relu (PyDNet2, T-ITS). */
#include <string.h>

#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

/* Pixels a task: the head is cheap, so its tasks are few and large. */
#define TASK_PIXELS 16384u

static uint32_t bits_of(float x) {
    uint32_t b;
    memcpy(&b, &x, sizeof b);
    return b;
}

static float float_of(uint32_t b) {
    float x;
    memcpy(&x, &b, sizeof x);
    return x;
}

/* b where mask is all ones, a where it is zero. */
static uint32_t select_bits(uint32_t mask, uint32_t b, uint32_t a) {
    return (b & mask) | (a & ~mask);
}

/* scale * sigmoid(x) in arithmetic and integer selections alone, with no branch, call or float
 * comparison, so that the compiler vectorises the head's loop (a float comparison may trap on NaN,
 * which keeps it from if-converting one; expf is a call: with the division, 6-10 ns a pixel, the
 * whole head, 0.3 ms of a level-1 pass on one thread).
 * e = exp(-|x|), which cannot overflow, by Cody-Waite reduction -|x| = n ln2 + r, |r| <= ln2 / 2
 * (ln2 split into a part of 9 significant bits, so that n * hi is exact, and the rest), exp(r) by
 * its Taylor polynomial of degree 7 (truncation below 6e-9 relative) and 2^n by its exponent
 * bits, n in [-126, 0]: within a few ulp of exp. Beyond |x| = 87.3 e is 0 (exp is a subnormal
 * there, which 1 + e cannot tell from 0). Then scale / (1 + e) for x >= 0 and scale * e / (1 + e)
 * below, by x's sign bit; a NaN x is returned as it is. Positive floats order as their bits. */
static inline float sigmoid_scaled(float x, float scale) {
    const uint32_t xb = bits_of(x), ab = xb & 0x7fffffffu;
    const uint32_t clamp = 0u - (uint32_t)(ab > 0x42ae0000u); /* |x| > 87 */
    const float c = float_of(select_bits(clamp, 0xc2ae0000u, ab | 0x80000000u)); /* -min(|x|, 87) */
    const float shifter = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer */
    const float k = c * 1.44269504f + shifter;
    const float n = k - shifter;
    const float r = (c - n * 0.693359375f) - n * -2.12194440e-4f;
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    const float two_n = float_of((bits_of(k) + 127u) << 23); /* k's low bits: 2^22 + n */
    const uint32_t tiny = 0u - (uint32_t)(ab > 0x42ae999au); /* |x| > 87.3 */
    const float e = float_of(select_bits(tiny, 0u, bits_of(p * two_n)));
    const float q = scale / (1.0f + e), qe = q * e;
    const uint32_t negative = 0u - (xb >> 31), nan = 0u - (uint32_t)(ab > 0x7f800000u);
    return float_of(select_bits(nan, xb, select_bits(negative, bits_of(qe), bits_of(q))));
}

/* scale * max(x, 0) by selections of bits, for the same reason: 0 (not -0) for every x <= 0, and
 * NaN passes, as torch's relu keeps it. */
static inline float relu_scaled(float x, float scale) {
    const uint32_t xb = bits_of(x), ab = xb & 0x7fffffffu;
    const uint32_t nonpositive = 0u - ((xb >> 31) | (uint32_t)(ab == 0u));
    const uint32_t nan = 0u - (uint32_t)(ab > 0x7f800000u);
    return float_of(select_bits(nan, xb, select_bits(nonpositive, 0u, bits_of(scale * x))));
}

size_t pyd_head_job_init(pyd_head_job *job, int threads) {
    (void)threads; /* tasks of a fixed size suit every thread count */
    const size_t n = (size_t)job->height * (size_t)job->width;
    return (n + TASK_PIXELS - 1) / TASK_PIXELS;
}

void pyd_head_task(void *context, uint32_t thread, size_t task) {
    (void)thread;
    const pyd_head_job *j = context;
    const size_t n = (size_t)j->height * (size_t)j->width, begin = task * TASK_PIXELS;
    const size_t end = n - begin < TASK_PIXELS ? n : begin + TASK_PIXELS;
    const size_t stride = (size_t)j->in_stride;
    const float scale = j->scale;
    if (j->relu) {
        for (size_t i = begin; i < end; i++) {
            j->output[i] = relu_scaled(j->input[i * stride], scale);
        }
    } else {
        for (size_t i = begin; i < end; i++) {
            j->output[i] = sigmoid_scaled(j->input[i * stride], scale);
        }
    }
}

static void run_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                     int32_t relu, float scale, float *output, int32_t threads) {
    pyd_head_job job = {.input = input, .height = height, .width = width,
                        .in_stride = in_stride, .relu = relu, .scale = scale, .output = output};
    const size_t tasks = pyd_head_job_init(&job, threads);
    pyd_threadpool_run(threads > 0 ? (uint32_t)threads : 1, pyd_head_task, &job, tasks);
}

void pyd_sigmoid_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                      float scale, float *output, int32_t threads) {
    run_head(input, height, width, in_stride, 0, scale, output, threads);
}

void pyd_relu_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                   float scale, float *output, int32_t threads) {
    run_head(input, height, width, in_stride, 1, scale, output, threads);
}
