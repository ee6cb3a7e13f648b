/* copy_floats.h: memcpy of floats, with the short runs of PyD-Net's layers as fixed-size copies
 * the compiler inlines as a few vector moves (a call to memcpy per run cost more than the copy):
 * the first layer's RGB taps (3 and 9 floats), 16-channel pixels and their three-tap rows (16 and
 * 48), and the upsamplers' 8-channel outputs. Header-only, for the kernels that gather or scatter
 * pixels. */
#ifndef PYD_COPY_FLOATS_H
#define PYD_COPY_FLOATS_H

#include <stddef.h>
#include <string.h>

static inline void pyd_copy_floats(float *dst, const float *src, size_t n) {
    switch (n) {
    case 3: memcpy(dst, src, 3 * sizeof(float)); break;
    case 8: memcpy(dst, src, 8 * sizeof(float)); break;
    case 9: memcpy(dst, src, 9 * sizeof(float)); break;
    case 16: memcpy(dst, src, 16 * sizeof(float)); break;
    case 48: memcpy(dst, src, 48 * sizeof(float)); break;
    default: memcpy(dst, src, n * sizeof(float)); break;
    }
}

#endif /* PYD_COPY_FLOATS_H */
