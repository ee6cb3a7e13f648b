/* NEON (AArch64) GEMM micro-kernel, 8 pixels x 8 channels: 16 q-register accumulators, fused
 * multiply-adds by a broadcast scalar. NEON is part of the AArch64 baseline: no extra flags. */
#include <arm_neon.h>

#include "kernels.h"

/* The first `rows` rows of a tile, a constant where the kernel below inlines it, so that a tail
 * tile of mr < 8 pixels does about mr pixels' multiply-adds, not 8 (as the x86 kernels do).
 * Rows past mr are not read. */
static inline __attribute__((always_inline)) void
tile_8x8(size_t rows, size_t mr, size_t nr, size_t k, const float *a, size_t lda, const float *b,
         const float *bias, float *c, size_t ldc, int32_t activation, float alpha) {
    float32x4_t acc[8][2];
    const float *ap[8];
    const float32x4_t bias0 = vld1q_f32(bias), bias1 = vld1q_f32(bias + 4);
    for (size_t i = 0; i < rows; i++) {
        acc[i][0] = bias0;
        acc[i][1] = bias1;
        ap[i] = i < mr ? a + i * lda : a;
    }
    for (size_t p = 0; p < k; p++) {
        const float32x4_t b0 = vld1q_f32(b), b1 = vld1q_f32(b + 4);
        b += 8;
        for (size_t i = 0; i < rows; i++) {
            const float av = ap[i][p];
            acc[i][0] = vfmaq_n_f32(acc[i][0], b0, av);
            acc[i][1] = vfmaq_n_f32(acc[i][1], b1, av);
        }
    }
    const float32x4_t va = vdupq_n_f32(alpha);
    const size_t stored = mr < rows ? mr : rows;
    for (size_t i = 0; i < stored; i++) {
        float32x4_t lo = acc[i][0], hi = acc[i][1];
        if (activation == PYD_ACTIVATION_LEAKY_RELU) {
            lo = vmaxq_f32(lo, vmulq_f32(lo, va));
            hi = vmaxq_f32(hi, vmulq_f32(hi, va));
        }
        if (nr >= 8) {
            vst1q_f32(c + i * ldc, lo);
            vst1q_f32(c + i * ldc + 4, hi);
        } else {
            float tile[8];
            vst1q_f32(tile, lo);
            vst1q_f32(tile + 4, hi);
            for (size_t j = 0; j < nr; j++) {
                c[i * ldc + j] = tile[j];
            }
        }
    }
}

void pyd_f32_gemm_ukernel_8x8__neon(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                    const float *b, const float *bias, float *c, size_t ldc,
                                    int32_t activation, float alpha) {
#define PYD_TILE(r) tile_8x8(r, mr, nr, k, a, lda, b, bias, c, ldc, activation, alpha)
    switch ((mr + 1) / 2) { /* in pairs: one row alone is bound by the multiply-add latency */
    case 0: /* fall through: nothing is stored */
    case 1: PYD_TILE(2); break;
    case 2: PYD_TILE(4); break;
    case 3: PYD_TILE(6); break;
    default: PYD_TILE(8); break;
    }
#undef PYD_TILE
}
