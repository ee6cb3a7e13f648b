/*
 * kernels.h: the engine's compute kernels, ISA-independent entry points.
 *
 * Every kernel works on channels-last (NHWC, batch 1) float32 tensors addressed with a pixel
 * stride, so that a layer can read or write a channel slice of a wider buffer (the decoder's
 * concat is two producers writing disjoint channel ranges of one buffer).
 *
 * Each kernel family has a portable reference (`__scalar`); per-ISA variants are added beside it
 * in their own files and picked through pyd_kernel_table at load time.
 *
 * The declarations between the CDEF markers are also exposed to the tests through the Python
 * binding, so that each kernel is checked against an independent numpy reference.
 */
#ifndef PYD_KERNELS_H
#define PYD_KERNELS_H

#include <stddef.h>
#include <stdint.h>

/* PYDNET_KERNELS_CDEF_BEGIN */
typedef enum pyd_activation {
    PYD_ACTIVATION_NONE = 0,
    PYD_ACTIVATION_LEAKY_RELU = 1   /* max(x, alpha * x) */
} pyd_activation;

/* One 3x3 convolution, channels-last. The output pixel (oy, ox) reads input rows
 * oy * stride - pad_top + 0..2 and columns ox * stride - pad_left + 0..2; taps outside the input
 * are zero. */
typedef struct pyd_conv3x3_shape {
    int32_t in_height, in_width, in_channels, in_stride;     /* in_stride: floats per input pixel */
    int32_t out_height, out_width, out_channels, out_stride;
    int32_t stride;                                          /* 1 or 2 */
    int32_t pad_top, pad_left;
    int32_t activation;                                      /* a pyd_activation */
    float alpha;
} pyd_conv3x3_shape;

/* Packs PyTorch-layout weights [cout][cin][3][3] into the GEMM operand [(ky, kx, ci)][cout]. */
void pyd_conv3x3_pack_weights(int32_t in_channels, int32_t out_channels, const float *weights_oihw,
                              float *packed);

/* Floats of scratch one thread needs for pyd_conv3x3_im2col on this shape. */
size_t pyd_conv3x3_scratch_floats(const pyd_conv3x3_shape *shape);

/* 3x3 convolution by im2col panels + GEMM, bias and activation fused in the GEMM's epilogue.
 * scratch: threads * pyd_conv3x3_scratch_floats(shape) floats. */
void pyd_conv3x3_im2col(const pyd_conv3x3_shape *shape, const float *input, const float *packed,
                        const float *bias, float *output, float *scratch, int32_t threads);

/* Packs ConvTranspose2d weights [cin][cout][2][2] into [ci][(dy, dx, co)]. */
void pyd_deconv2x2_pack_weights(int32_t in_channels, int32_t out_channels,
                                const float *weights_iohw, float *packed);

/* 2x2 transposed convolution with stride 2: output (2y + dy, 2x + dx) = bias + sum over ci of
 * input (y, x, ci) * w[ci][co][dy][dx], then the activation. Output is 2 * in_height x 2 * in_width. */
void pyd_deconv2x2s2(int32_t in_height, int32_t in_width, int32_t in_channels, int32_t in_stride,
                     const float *input, const float *packed, const float *bias,
                     int32_t out_channels, int32_t out_stride, float *output, int32_t activation,
                     float alpha, int32_t threads);

/* Bilinear resize of interleaved src (src_height x src_width x channels) into dst, mode a
 * pydnet_resize (0 half-pixel, 1 TF1 legacy). */
void pyd_resize_bilinear(const float *src, int32_t src_height, int32_t src_width, int32_t channels,
                         float *dst, int32_t dst_height, int32_t dst_width, int32_t mode,
                         int32_t threads);

/* out[y * width + x] = scale * sigmoid(input[(y * width + x) * in_stride]): the disparity head on
 * channel 0 only. */
void pyd_sigmoid_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                      float scale, float *output, int32_t threads);
/* PYDNET_KERNELS_CDEF_END */

/* GEMM micro-kernel contract: C[m][n] = act(bias[n] + sum_k A[m][k] * B[k][n]) for m < M, n < N.
 * A is row-major with leading dimension lda; B is packed [K][N]; C has leading dimension ldc. */
typedef void (*pyd_gemm_fn)(size_t m, size_t n, size_t k, const float *a, size_t lda,
                            const float *b, const float *bias, float *c, size_t ldc,
                            int32_t activation, float alpha);

void pyd_f32_gemm__scalar(size_t m, size_t n, size_t k, const float *a, size_t lda,
                          const float *b, const float *bias, float *c, size_t ldc,
                          int32_t activation, float alpha);

/* pyd_conv3x3_im2col with a given GEMM micro-kernel. */
void pyd_conv3x3_im2col_gemm(const pyd_conv3x3_shape *shape, const float *input,
                             const float *packed, const float *bias, float *output, float *scratch,
                             int32_t threads, pyd_gemm_fn gemm);

/* Rows of output pixels one im2col panel holds. */
#define PYD_IM2COL_PANEL_PIXELS 32

/* OpenMP helpers that also compile without OpenMP. */
#ifdef _OPENMP
#include <omp.h>
#define PYD_THREAD_ID() omp_get_thread_num()
#else
#define PYD_THREAD_ID() 0
#endif

#endif /* PYD_KERNELS_H */
