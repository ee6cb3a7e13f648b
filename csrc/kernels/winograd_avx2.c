/* Winograd transforms on AVX2 + FMA: 8 channels a vector. Compiled with -mavx2 -mfma alone. */
#include <immintrin.h>

#define PYD_WINO_SUFFIX avx2
#define VEC __m256
#define VL 8
#define VLOAD(p) _mm256_loadu_ps(p)
#define VSTORE(p, v) _mm256_storeu_ps(p, v)
/* the lanes below n: maskload and maskstore touch only those, and fault on no other */
#define VLANES(n)                                                                                 \
    _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(n)), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
#define VLOAD_N(p, n) _mm256_maskload_ps(p, VLANES(n))
#define VSTORE_N(p, v, n) _mm256_maskstore_ps(p, VLANES(n), v)
#define VZERO() _mm256_setzero_ps()
#define VADD(a, b) _mm256_add_ps(a, b)
#define VSUB(a, b) _mm256_sub_ps(a, b)
#define VMULS(a, s) _mm256_mul_ps(a, _mm256_set1_ps(s))
#define VFMAS(a, b, s) _mm256_fmadd_ps(b, _mm256_set1_ps(s), a) /* a + b * s */
#define VLEAKY(x, alpha) _mm256_max_ps(x, _mm256_mul_ps(x, _mm256_set1_ps(alpha)))
#define DVEC __m256d
#define DVL 4
#define DLOAD(p) _mm256_loadu_pd(p)
#define DSTORE(p, v) _mm256_storeu_pd(p, v)
#define DLOADF(p) _mm256_cvtps_pd(_mm_loadu_ps(p))
#define DSTOREF(p, v) _mm_storeu_ps(p, _mm256_cvtpd_ps(v)) /* rounded to nearest */
#define DADD(a, b) _mm256_add_pd(a, b)
#define DSUB(a, b) _mm256_sub_pd(a, b)
#define DMULS(a, s) _mm256_mul_pd(a, _mm256_set1_pd(s))
#include "winograd_transforms.inc"
