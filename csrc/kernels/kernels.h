/*
 * kernels.h: the engine's compute kernels, ISA-independent entry points.
 *
 * Every kernel works on channels-last (NHWC, batch 1) float32 tensors addressed with a pixel
 * stride, so that a layer can read or write a channel slice of a wider buffer (the decoder's
 * concat is two producers writing disjoint channel ranges of one buffer).
 *
 * Each kernel family has a portable reference (`__scalar`); per-ISA variants are added beside it
 * in their own files, listed in kernels.inc, and picked at load time (dispatch.c).
 *
 * The declarations between the CDEF markers are also exposed to the tests through the Python
 * binding, so that each kernel is checked against an independent numpy reference.
 */
#ifndef PYD_KERNELS_H
#define PYD_KERNELS_H

#include <stddef.h>
#include <stdint.h>

#include "pydnet.h"

/* PYDNET_KERNELS_CDEF_BEGIN */
typedef enum pyd_activation {
    PYD_ACTIVATION_NONE = 0,
    PYD_ACTIVATION_LEAKY_RELU = 1   /* max(x, alpha * x) */
} pyd_activation;

/* One 3x3 convolution, channels-last. The output pixel (oy, ox) reads input rows
 * oy * stride - pad_top + 0..2 and columns ox * stride - pad_left + 0..2; taps outside the input
 * are zero. */
typedef enum pyd_input_format {
    PYD_INPUT_F32 = 0,      /* floats, in_stride a pixel */
    PYD_INPUT_RGB_U8 = 1,   /* 8-bit RGB, 3 bytes a pixel, read as v / 255 */
    PYD_INPUT_BGR_U8 = 2    /* 8-bit BGR, reordered to RGB as read */
} pyd_input_format;

typedef struct pyd_conv3x3_shape {
    int32_t in_height, in_width, in_channels, in_stride;     /* in_stride: floats per input pixel */
    int32_t out_height, out_width, out_channels, out_stride;
    int32_t stride;                                          /* 1 or 2 */
    int32_t pad_top, pad_left;
    int32_t activation;                                      /* a pyd_activation */
    float alpha;
    int32_t in_format;          /* a pyd_input_format; 8-bit formats need in_channels == 3 */
    int64_t in_row_stride;      /* elements (floats or bytes) a row; 0: in_width * pixel size */
} pyd_conv3x3_shape;

/* The GEMM micro-kernels of this build (kernels.inc), for tests and tools: index 0..count-1. */
int32_t pyd_gemm_ukernel_count(void);
const char *pyd_gemm_ukernel_name(int32_t index);
int32_t pyd_gemm_ukernel_isa(int32_t index);     /* a pydnet_isa */
int32_t pyd_gemm_ukernel_mr(int32_t index);
int32_t pyd_gemm_ukernel_nr(int32_t index);
/* 1 if this CPU (and OS) can run code of the ISA (a pydnet_isa), else 0. */
int32_t pyd_isa_supported(int32_t isa);

/* Runs one 3x3 convolution with micro-kernel `ukernel` (an index as above) on `threads` threads,
 * packing the PyTorch-layout weights [cout][cin][3][3] first. Returns 0, or -1 if the kernel
 * cannot run here or memory ran out. For tests; models pack once at load. */
int32_t pyd_conv3x3_run(int32_t ukernel, const pyd_conv3x3_shape *shape, const void *input,
                        const float *weights_oihw, const float *bias, float *output,
                        int32_t threads);

/* Runs one micro-kernel call: C[mr][nr] = act(bias + A[mr][k] B[k][nr]); A has MR readable rows of
 * lda floats (rows past mr are read, not stored); B is [k][NR] and bias [NR], both 64-byte
 * aligned, zero past nr. Returns -1 if the kernel cannot run here. */
int32_t pyd_gemm_ukernel_run(int32_t ukernel, size_t mr, size_t nr, size_t k, const float *a,
                             size_t lda, const float *b, const float *bias, float *c, size_t ldc,
                             int32_t activation, float alpha);

/* Runs one stride-1 3x3 convolution by Winograd F(m x m, 3 x 3), m = 2, 4 or 6, with micro-kernel
 * `ukernel` for the per-frequency GEMMs and the transforms of its ISA, packing (transforming) the
 * weights first. Returns 0, or -1 if it cannot run here or memory ran out. For tests. */
int32_t pyd_conv3x3_winograd_run(int32_t m, int32_t ukernel, const pyd_conv3x3_shape *shape,
                                 const float *input, const float *weights_oihw, const float *bias,
                                 float *output, int32_t threads);
/* The same by the weights-stationary schedule of small maps (pyd_wino_ws_job). For tests. */
int32_t pyd_conv3x3_winograd_ws_run(int32_t m, int32_t ukernel, const pyd_conv3x3_shape *shape,
                                    const float *input, const float *weights_oihw,
                                    const float *bias, float *output, int32_t threads);

/* Packs ConvTranspose2d weights [cin][cout][2][2] into [ci][(dy, dx, co)]. */
void pyd_deconv2x2_pack_weights(int32_t in_channels, int32_t out_channels,
                                const float *weights_iohw, float *packed);

/* 2x2 transposed convolution with stride 2: output (2y + dy, 2x + dx) = bias + sum over ci of
 * input (y, x, ci) * w[ci][co][dy][dx], then the activation. Output is 2 * in_height x 2 * in_width. */
void pyd_deconv2x2s2(int32_t in_height, int32_t in_width, int32_t in_channels, int32_t in_stride,
                     const float *input, const float *packed, const float *bias,
                     int32_t out_channels, int32_t out_stride, float *output, int32_t activation,
                     float alpha, int32_t threads);

/* The model's transposed convolution (a GEMM on micro-kernel `ukernel`), packing the weights
 * first; returns 0, or -1 if the kernel cannot run here or memory ran out. For tests. */
int32_t pyd_deconv2x2s2_run(int32_t ukernel, int32_t in_height, int32_t in_width,
                            int32_t in_channels, int32_t in_stride, const float *input,
                            const float *weights_iohw, const float *bias, int32_t out_channels,
                            int32_t out_stride, float *output, int32_t activation, float alpha,
                            int32_t threads);

/* Bilinear resize of interleaved src (src_height x src_width x channels) into dst, mode a
 * pydnet_resize (0 half-pixel, 1 TF1 legacy). */
void pyd_resize_bilinear(const float *src, int32_t src_height, int32_t src_width, int32_t channels,
                         float *dst, int32_t dst_height, int32_t dst_width, int32_t mode,
                         int32_t threads);

/* out[y * width + x] = scale * sigmoid(input[(y * width + x) * in_stride]): the disparity head on
 * channel 0 only. */
void pyd_sigmoid_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                      float scale, float *output, int32_t threads);
/* out = scale * max(input channel 0, 0): the PyDNet2 head (PYDNET_FLAG_RELU_HEAD). */
void pyd_relu_head(const float *input, int32_t height, int32_t width, int32_t in_stride,
                   float scale, float *output, int32_t threads);
/* The 3x3 convolution to one output channel (conv3x3_channel0.c) with the row function of `isa`
 * (a pydnet_isa), packing channel 0 of the PyTorch-layout weights first: output channel 0 of the
 * convolution, no activation, stride 1, float input with in_stride == in_channels. Returns 0, or
 * -1 if the ISA cannot run here, the shape is not one of those, or memory ran out. For tests. */
int32_t pyd_conv3x3_channel0_run(int32_t isa, const pyd_conv3x3_shape *shape, const float *input,
                                 const float *weights_oihw, const float *bias, float *output,
                                 int32_t threads);
/* PYDNET_KERNELS_CDEF_END */

/* GEMM micro-kernel contract (see pyd_gemm_ukernel_run): one MR x NR register tile. */
typedef void pyd_gemm_ukernel_fn(size_t mr, size_t nr, size_t k, const float *a, size_t lda,
                                 const float *b, const float *bias, float *c, size_t ldc,
                                 int32_t activation, float alpha);

/* Winograd F(m, 3) transforms of one block of tiles (winograd_transforms.inc). Both buffers
 * are tile-major, `ld` floats from one tile to the next: tile t's alpha^2 frequencies of cin (v)
 * or ldm (m) floats each, so that a tile's transform reads or writes one contiguous run.
 * input:  tiles [first, first + count) of the input into v; tiles up to `rows` get zeros, so
 *         that whole micro-kernel tiles read defined values.
 * output: m of those tiles to the output, with bias and activation. */
typedef void pyd_wino_input_fn(const pyd_conv3x3_shape *s, const float *input, size_t first,
                               size_t count, size_t rows, size_t ld, int32_t tiles_x, float *v);
typedef void pyd_wino_output_fn(const pyd_conv3x3_shape *s, const float *m, size_t ldm, size_t ld,
                                size_t first, size_t count, int32_t tiles_x, const float *bias,
                                float *output);
/* weights: U = G w G^T for one block of nr output channels (a micro-kernel's width, a multiple
 *          of VL) and input channels [ci_begin, ci_end): raw is the block's compact weights
 *          [cin][9][nr] (pyd_wino_pack_raw), frequency (i, j) of input channel ci goes to
 *          u + (i * alpha + j) * plane + ci * nr, and scratch (8-byte aligned) holds
 *          (ci_end - ci_begin) * 3 * alpha * nr doubles. */
typedef void pyd_wino_weights_fn(const float *raw, size_t nr, size_t plane, size_t ci_begin,
                                 size_t ci_end, void *scratch, float *u);

typedef struct pyd_gemm_ukernel {
    int32_t isa;            /* a pydnet_isa */
    const char *name;
    pyd_gemm_ukernel_fn *fn;
    uint32_t mr, nr;
} pyd_gemm_ukernel;

/* Row kernel contract (conv3x3_rows_*.c): n <= mr consecutive output pixels of one row, pixel
 * p's patch being columns p * stride .. p * stride + 2 of the three input rows in[0], in[1],
 * in[2] (ky = 0, 1, 2), cin floats a column; each row holds the columns of the pixels up to n
 * rounded up to a multiple of 4. b: the layer's im2col-packed weights of one block
 * (pyd_conv3x3_pack at nr); c: n rows of ldc floats, nr channels each, written with bias and
 * activation. */
typedef void pyd_conv_rows_fn(size_t n, size_t nr, const float *const *in, const float *b,
                              const float *bias, float *c, size_t ldc, int32_t activation,
                              float alpha);

typedef struct pyd_conv_rows {
    int32_t isa;            /* a pydnet_isa */
    const char *name;
    pyd_conv_rows_fn *fn;
    uint32_t mr, nr;        /* at most mr pixels a call, packed weights of nr channels a row */
    int32_t in_channels, stride;
} pyd_conv_rows;

typedef struct pyd_wino_transforms {
    int32_t isa;            /* a pydnet_isa */
    int32_t m;              /* the output tile: F(m x m, 3 x 3), 2, 4 or 6 */
    pyd_wino_input_fn *input;
    pyd_wino_output_fn *output;
    pyd_wino_weights_fn *weights;
} pyd_wino_transforms;

/* One output row of the 3x3 convolution to one channel: out[p * out_stride] = bias + the sum
 * over r < nrows of the dot product of rows[r] + p * cin and weights[r], 3 * cin floats each (an
 * input row's three taps of pixel p, channels-last), for p < n. */
typedef void pyd_dot3x3_fn(const float *const *rows, const float *const *weights, size_t nrows,
                           size_t cin, size_t n, float bias, float *out, size_t out_stride);

typedef struct pyd_dot3x3 {
    int32_t isa;            /* a pydnet_isa */
    const char *name;       /* e.g. "pyd_dot3x3__avx2" */
    pyd_dot3x3_fn *row;
} pyd_dot3x3;

#define PYD_GEMM_UKERNEL(isa, fn, mr, nr) pyd_gemm_ukernel_fn fn;
#define PYD_WINO_TRANSFORMS(isa, suffix)                                                          \
    pyd_wino_input_fn pyd_wino2_input__##suffix, pyd_wino4_input__##suffix,                       \
        pyd_wino6_input__##suffix;                                                                \
    pyd_wino_output_fn pyd_wino2_output__##suffix, pyd_wino4_output__##suffix,                    \
        pyd_wino6_output__##suffix;                                                               \
    pyd_wino_weights_fn pyd_wino2_weights__##suffix, pyd_wino4_weights__##suffix,                 \
        pyd_wino6_weights__##suffix;
#define PYD_DOT3X3(isa, suffix) pyd_dot3x3_fn pyd_dot3x3__##suffix;
#define PYD_CONV_ROWS(isa, fn, mr, nr, cin, stride) pyd_conv_rows_fn fn;
#include "kernels.inc"
#undef PYD_GEMM_UKERNEL
#undef PYD_WINO_TRANSFORMS
#undef PYD_DOT3X3
#undef PYD_CONV_ROWS

/* The kernel tables of this build, built from kernels.inc (dispatch.c). The loader resolves each
 * layer's kernels through these once; the forward pass calls the pointers.
 * pyd_gemm_ukernel_at: the micro-kernel at `index` in kernels.inc order, NULL past the end. */
const pyd_gemm_ukernel *pyd_gemm_ukernel_at(int32_t index);
/* The ISA's micro-kernel for a layer of `out_channels` outputs (the GEMM's N), NULL if the build
 * has none for the ISA. */
const pyd_gemm_ukernel *pyd_select_gemm(int32_t isa, int32_t out_channels);
/* The Winograd F(m, 3) transforms of the ISA (the portable ones if it has none); m is 2, 4 or
 * 6. */
const pyd_wino_transforms *pyd_select_winograd(int32_t isa, int32_t m);
/* The row function of the 3x3 convolution to one channel for the ISA (the portable one if it
 * has none). */
const pyd_dot3x3 *pyd_select_dot3x3(int32_t isa);
/* The row kernel for a layer of `in_channels` inputs and `stride` whose GEMM micro-kernel is
 * `ukernel` (same ISA and nr), NULL if the build has none. pyd_conv_rows_at: the row kernel at
 * `index` in kernels.inc order, NULL past the end (for tests). */
const pyd_conv_rows *pyd_select_conv_rows(const pyd_gemm_ukernel *ukernel, int32_t in_channels,
                                          int32_t stride);
const pyd_conv_rows *pyd_conv_rows_at(int32_t index);
/* The best ISA this CPU supports. */
int32_t pyd_best_isa(void);

/* The algorithm of a 3x3 convolution layer, chosen at load. Winograd's value is its tile m. */
typedef enum pyd_conv_algorithm {
    PYD_CONV_ALGORITHM_IM2COL = 0,          /* im2col + GEMM (every stride-2 layer) */
    PYD_CONV_ALGORITHM_WINOGRAD_F2 = 2,     /* Winograd F(2x2, 3x3) */
    PYD_CONV_ALGORITHM_WINOGRAD_F4 = 4,     /* Winograd F(4x4, 3x3) */
    PYD_CONV_ALGORITHM_WINOGRAD_F6 = 6      /* Winograd F(6x6, 3x3) */
} pyd_conv_algorithm;

/* Packed 3x3 weights for a micro-kernel of width nr: ceil(cout / nr) blocks of [9 * cin][nr], K
 * in (kx, ky, ci) order, then the bias padded to ceil(cout / nr) * nr; zeros past cout. */
size_t pyd_conv3x3_packed_floats(int32_t in_channels, int32_t out_channels, uint32_t nr);
void pyd_conv3x3_pack(int32_t in_channels, int32_t out_channels, uint32_t nr,
                      const float *weights_oihw, const float *bias, float *packed);

/* Floats of im2col scratch one thread needs for a convolution of this shape and micro-kernel. */
size_t pyd_conv3x3_scratch_floats(int32_t in_channels, uint32_t mr);

/* ---------------------------------------------------------------- layers as jobs
 *
 * A layer runs on a thread pool (src/threadpool.h) as a job cut into tasks: pyd_X_job_init sets
 * the job's derived fields for the thread count the work is split for and returns the number of
 * tasks, and pyd_X_task(job, thread, task) computes one of them with thread `thread`'s scratch
 * (scratch + thread * scratch_stride floats). The caller runs every task once, in any order, on
 * any threads, never two tasks of one thread index at once. Each output is computed by one task,
 * the same way whichever thread runs it and whatever the thread count: results do not depend on
 * the schedule. Tasks are taken dynamically, so a thread that the OS preempts delays its layer by
 * one task rather than by a whole static share. The task functions have the pool's pyd_task_fn
 * signature. */

typedef struct pyd_conv3x3_job {
    const pyd_conv3x3_shape *shape;
    const pyd_gemm_ukernel *ukernel;
    const void *input;
    const float *packed;        /* pyd_conv3x3_pack for ukernel */
    float *output;
    float *scratch;             /* pyd_conv3x3_scratch_floats a thread, scratch_stride apart */
    size_t scratch_stride;
    /* Set by the init. Column stacks (conv3x3_im2col.c): segment_tiles > 0 micro-kernel tiles a
     * task, segments_per_row a row; else panels, head_panels of panel_pixels before the tail. */
    size_t segment_tiles, segments_per_row;
    size_t panel_pixels, head_panels;
    size_t groups;
    const pyd_conv_rows *rows;  /* set by the init: the wide rows' row kernel, NULL: the GEMM */
} pyd_conv3x3_job;
size_t pyd_conv3x3_job_init(pyd_conv3x3_job *job, int threads);
void pyd_conv3x3_task(void *job, uint32_t thread, size_t task);

/* Winograd F(m, 3) layers (conv3x3_winograd.c). A model keeps each layer's 3x3 weights compact,
 * [ceil(cout / nr)][cin][9][nr] (pyd_wino_pack_raw: 9 floats a kernel, where the transformed
 * ones take 36 or 64), and every pass transforms them (U = G w G^T, a weights job) into its
 * workspace, packed per frequency as [ceil(cout / nr)][cin][nr] then a zero row
 * (pyd_wino_packed_floats), just before the layer runs. Scratch per thread for the block
 * buffers. A job has the layer's unpadded bias and the transforms (m included) of the
 * micro-kernel's ISA, both resolved at load. Stride 1, dense float rows (in_row_stride 0) only. */
size_t pyd_wino_raw_floats(int32_t in_channels, int32_t out_channels, uint32_t nr);
void pyd_wino_pack_raw(int32_t in_channels, int32_t out_channels, uint32_t nr,
                       const float *weights_oihw, float *raw);
size_t pyd_wino_packed_floats(int32_t m, int32_t in_channels, int32_t out_channels, uint32_t nr);
size_t pyd_wino_scratch_floats(int32_t m, int32_t in_channels, int32_t out_channels, uint32_t mr);
size_t pyd_wino_weights_scratch_floats(int32_t m, uint32_t nr);

typedef struct pyd_wino_weights_job {
    const pyd_wino_transforms *transforms;
    int32_t in_channels, out_channels;
    uint32_t nr;
    const float *raw;           /* pyd_wino_pack_raw */
    float *packed;              /* pyd_wino_packed_floats */
    float *scratch;             /* pyd_wino_weights_scratch_floats a thread, scratch_stride apart */
    size_t scratch_stride;
} pyd_wino_weights_job;
size_t pyd_wino_weights_job_init(const pyd_wino_weights_job *job);
void pyd_wino_weights_task(void *job, uint32_t thread, size_t task);

typedef struct pyd_wino_job {
    const pyd_wino_transforms *transforms;
    const pyd_conv3x3_shape *shape;
    const pyd_gemm_ukernel *ukernel;
    const float *input;
    const float *packed;        /* transformed by a weights job for ukernel */
    const float *bias;
    float *output;
    float *scratch;             /* pyd_wino_scratch_floats a thread, scratch_stride apart */
    size_t scratch_stride;
    size_t block_tiles;         /* set by the init: tiles a block */
    size_t head_tasks;          /* set by the init: the tasks of whole blocks, before the tail */
} pyd_wino_job;
size_t pyd_wino_job_init(pyd_wino_job *job, int threads);
void pyd_wino_task(void *job, uint32_t thread, size_t task);

/* The weights-stationary schedule of a Winograd layer on a small map, where the tile schedule's
 * every task reads all the transformed weights (1.3 MB at level 4, 96 channels, F(4,3)) from
 * beyond L2, and 2 threads made 6 such tasks of 32 tiles: an input job transforms the whole
 * layer's input into v (pyd_wino_ws_input_floats, in the step's weights buffer), then a task
 * per output block of nr channels (and split of the tiles, when the blocks are fewer than two a
 * thread) transforms that block's weights into its thread's scratch, where they stay while it
 * runs every tile of its split against them, and writes the block's channels. The same
 * arithmetic as the tile schedule, so the same results, bit for bit. pyd_wino_ws_chosen: whether
 * a layer's transformed weights outweigh its transformed input (what each task of either schedule
 * reads whole) and this schedule fits the scratch the tile schedule has
 * (pyd_wino_scratch_floats). */
int pyd_wino_ws_chosen(int32_t m, int32_t height, int32_t width, int32_t in_channels,
                       int32_t out_channels, const pyd_gemm_ukernel *ukernel);
size_t pyd_wino_ws_input_floats(int32_t m, int32_t height, int32_t width, int32_t in_channels,
                                uint32_t mr);

typedef struct pyd_wino_ws_job {
    const pyd_wino_transforms *transforms;
    const pyd_conv3x3_shape *shape;
    const pyd_gemm_ukernel *ukernel;
    const float *input;
    const float *raw;           /* pyd_wino_pack_raw */
    const float *bias;
    float *output;
    float *v;                   /* pyd_wino_ws_input_floats */
    float *scratch;             /* a thread's: at least pyd_wino_scratch_floats, scratch_stride
                                   apart (the more, the larger the chunks of tiles) */
    size_t scratch_stride;
    size_t splits, split_tiles, chunk_tiles;    /* set by pyd_wino_ws_init */
} pyd_wino_ws_job;
size_t pyd_wino_ws_input_init(const pyd_wino_ws_job *job);
void pyd_wino_ws_input_task(void *job, uint32_t thread, size_t task);
size_t pyd_wino_ws_init(pyd_wino_ws_job *job, int threads);
void pyd_wino_ws_task(void *job, uint32_t thread, size_t task);

/* The 3x3 convolution to one output channel (conv3x3_channel0.c): at a pass's output level, a
 * sigmoid or relu head reads channel 0 of the level's last layer (disp6) and nothing reads its
 * other channels, so the pass computes that one alone, by direct dot products, where a GEMM or
 * Winograd would compute all eight (in vector lanes that one channel cannot fill). Weights:
 * channel 0's [ky][kx][ci] (9 * cin floats), then its bias. Stride 1, no activation, float input
 * with in_stride == in_channels (a pixel's channels, then the next pixel's), out_channels 1;
 * scratch per thread for an edge pixel's zero-padded patch. A task is an output row. */
size_t pyd_conv3x3_channel0_packed_floats(int32_t in_channels);
void pyd_conv3x3_channel0_pack(int32_t in_channels, const float *weights_oihw, const float *bias,
                               float *packed);
size_t pyd_conv3x3_channel0_scratch_floats(int32_t in_channels);

typedef struct pyd_channel0_job {
    const pyd_conv3x3_shape *shape;
    const pyd_dot3x3 *dot;
    const float *input;
    const float *packed;        /* pyd_conv3x3_channel0_pack */
    float *output;
    float *scratch;             /* pyd_conv3x3_channel0_scratch_floats a thread, scratch_stride
                                   apart */
    size_t scratch_stride;
} pyd_channel0_job;
size_t pyd_channel0_job_init(const pyd_channel0_job *job, int threads);
void pyd_channel0_task(void *job, uint32_t thread, size_t task);

/* The model's transposed convolution (deconv2x2_gemm.c), a GEMM on a conv micro-kernel for each
 * output position (dy, dx) of a pixel, writing in place: weights packed per position as
 * ceil(cout / nr) blocks of [cin][nr], then the bias padded to those blocks; scratch per thread:
 * pyd_deconv2x2_scratch_floats. The input needs no padding. */
size_t pyd_deconv2x2_packed_floats(int32_t in_channels, int32_t out_channels, uint32_t nr);
void pyd_deconv2x2_pack(int32_t in_channels, int32_t out_channels, uint32_t nr,
                        const float *weights_iohw, const float *bias, float *packed);
size_t pyd_deconv2x2_scratch_floats(int32_t in_channels, int32_t out_channels, uint32_t mr);

typedef struct pyd_deconv2x2_job {
    int32_t in_height, in_width, in_channels, in_stride;
    const float *input;
    const pyd_gemm_ukernel *ukernel;
    const float *packed;        /* pyd_deconv2x2_pack for ukernel */
    int32_t out_channels, out_stride;
    float *output;
    int32_t activation;
    float alpha;
    float *scratch;             /* pyd_deconv2x2_scratch_floats a thread, scratch_stride apart */
    size_t scratch_stride;
} pyd_deconv2x2_job;
size_t pyd_deconv2x2_job_init(pyd_deconv2x2_job *job, int threads);
void pyd_deconv2x2_task(void *job, uint32_t thread, size_t task);

/* A bilinear resize of src into floats: `channels` floats a pixel (format PYD_INPUT_F32), or
 * 3 channels of 8-bit RGB/BGR (normalised to [0, 1], reordered to RGB); rows row_stride elements
 * apart (0: src_width * channels). */
typedef struct pyd_resize_job {
    const void *src;
    int32_t src_height, src_width, channels, format;
    int64_t row_stride;
    float *dst;
    int32_t dst_height, dst_width, mode;
    size_t rows;                /* set by the init: destination rows a task */
} pyd_resize_job;
size_t pyd_resize_job_init(pyd_resize_job *job, int threads);
void pyd_resize_task(void *job, uint32_t thread, size_t task);

/* The disparity head on channel 0 of input: scale * sigmoid, or scale * relu if `relu`. */
typedef struct pyd_head_job {
    const float *input;
    int32_t height, width, in_stride, relu;
    float scale;
    float *output;
} pyd_head_job;
size_t pyd_head_job_init(pyd_head_job *job, int threads);
void pyd_head_task(void *job, uint32_t thread, size_t task);

#endif /* PYD_KERNELS_H */
