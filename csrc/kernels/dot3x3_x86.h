/* dot3x3_x86.h: the end of a row of the x86 row functions of the convolution to one channel
 * (dot3x3_avx2.c, dot3x3_avx512.c): eight pixels' sums, each a vector of 8 partial sums, reduced
 * together and stored. Header-only, for files compiled with AVX2 or more. */
#ifndef PYD_DOT3X3_X86_H
#define PYD_DOT3X3_X86_H

#include <immintrin.h>
#include <stddef.h>

/* The eight lanes of a[i] summed, for i < 8, as one vector. */
static inline __m256 pyd_dot3x3_reduce8(const __m256 a[8]) {
    const __m256 t0 = _mm256_hadd_ps(a[0], a[1]), t1 = _mm256_hadd_ps(a[2], a[3]);
    const __m256 t2 = _mm256_hadd_ps(a[4], a[5]), t3 = _mm256_hadd_ps(a[6], a[7]);
    const __m256 u0 = _mm256_hadd_ps(t0, t1), u1 = _mm256_hadd_ps(t2, t3);
    return _mm256_add_ps(_mm256_permute2f128_ps(u0, u1, 0x20),
                         _mm256_permute2f128_ps(u0, u1, 0x31));
}

/* out[i * out_stride] = sums[i], i < 8. */
static inline void pyd_dot3x3_store8(float *out, size_t out_stride, __m256 sums) {
    if (out_stride == 1) {
        _mm256_storeu_ps(out, sums);
        return;
    }
    float s[8];
    _mm256_storeu_ps(s, sums);
    for (size_t i = 0; i < 8; i++) {
        out[i * out_stride] = s[i];
    }
}

#endif /* PYD_DOT3X3_X86_H */
