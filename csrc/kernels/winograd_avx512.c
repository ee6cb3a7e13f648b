/* Winograd transforms on AVX-512F: 16 channels a vector. Compiled with -mavx512f alone. */
#include <immintrin.h>

#define PYD_WINO_SUFFIX avx512
#define VEC __m512
#define VL 16
#define VLOAD(p) _mm512_loadu_ps(p)
#define VSTORE(p, v) _mm512_storeu_ps(p, v)
#define VLANES(n) ((__mmask16)((1u << (n)) - 1u)) /* the lanes below n (n < 16) */
#define VLOAD_N(p, n) _mm512_maskz_loadu_ps(VLANES(n), p)
#define VSTORE_N(p, v, n) _mm512_mask_storeu_ps(p, VLANES(n), v)
#define VZERO() _mm512_setzero_ps()
#define VADD(a, b) _mm512_add_ps(a, b)
#define VSUB(a, b) _mm512_sub_ps(a, b)
#define VMULS(a, s) _mm512_mul_ps(a, _mm512_set1_ps(s))
#define VFMAS(a, b, s) _mm512_fmadd_ps(b, _mm512_set1_ps(s), a) /* a + b * s */
#define VLEAKY(x, alpha) _mm512_max_ps(x, _mm512_mul_ps(x, _mm512_set1_ps(alpha)))
#define DVEC __m512d
#define DVL 8
#define DLOAD(p) _mm512_loadu_pd(p)
#define DSTORE(p, v) _mm512_storeu_pd(p, v)
#define DLOADF(p) _mm512_cvtps_pd(_mm256_loadu_ps(p))
#define DSTOREF(p, v) _mm256_storeu_ps(p, _mm512_cvtpd_ps(v)) /* rounded to nearest */
#define DADD(a, b) _mm512_add_pd(a, b)
#define DSUB(a, b) _mm512_sub_pd(a, b)
#define DMULS(a, s) _mm512_mul_pd(a, _mm512_set1_pd(s))
#include "winograd_transforms.inc"
