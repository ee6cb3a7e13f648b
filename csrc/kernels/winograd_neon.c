/* Winograd transforms on NEON (AArch64): 4 channels a vector. */
#include <arm_neon.h>

#define PYD_WINO_SUFFIX neon
#define VEC float32x4_t
#define VL 4
#define VLOAD(p) vld1q_f32(p)
#define VSTORE(p, v) vst1q_f32(p, v)
#define VZERO() vdupq_n_f32(0.0f)
#define VADD(a, b) vaddq_f32(a, b)
#define VSUB(a, b) vsubq_f32(a, b)
#define VMULS(a, s) vmulq_n_f32(a, s)
#define VFMAS(a, b, s) vfmaq_n_f32(a, b, s) /* a + b * s */
#define VLEAKY(x, alpha) vmaxq_f32(x, vmulq_n_f32(x, alpha))
#include "winograd_transforms.inc"
