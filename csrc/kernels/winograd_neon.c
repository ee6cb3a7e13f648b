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
#define DVEC float64x2_t
#define DVL 2
#define DLOAD(p) vld1q_f64(p)
#define DSTORE(p, v) vst1q_f64(p, v)
#define DLOADF(p) vcvt_f64_f32(vld1_f32(p))
#define DSTOREF(p, v) vst1_f32(p, vcvt_f32_f64(v)) /* rounded to nearest */
#define DADD(a, b) vaddq_f64(a, b)
#define DSUB(a, b) vsubq_f64(a, b)
#define DMULS(a, s) vmulq_n_f64(a, s)
#include "winograd_transforms.inc"
