/*
 * pydnet.h: the public C API of pydnet-engine, an inference engine for PyD-Net
 * (Poggi et al., "Towards real-time unsupervised monocular depth estimation on CPU", IROS 2018).
 *
 * Lifecycle: load a model (from a file or a memory buffer), create one workspace per thread that
 * runs inference, call pydnet_infer as often as needed, free the workspaces, then the model.
 * A model is read-only after loading: any number of threads may run inference on one model at
 * once, each with its own workspace. There is no global mutable state. A process may fork after
 * inferring: the child's first inference makes the model's threads anew there.
 *
 * Errors: every fallible function returns a pydnet_status and, when `error` is not NULL, fills it
 * with the status and a message saying what was wrong. Nothing aborts or exits the process.
 *
 * Pointers: unless written otherwise, a pointer argument is only read or written during the call
 * and not kept.
 */
#ifndef PYDNET_H
#define PYDNET_H

#include <stddef.h>
#include <stdint.h>

#include "pydnet_version.h"

#ifdef __cplusplus
extern "C" {
#endif

#if defined(_WIN32) && defined(PYDNET_BUILD_SHARED)
#define PYDNET_API __declspec(dllexport)
#elif defined(__GNUC__)
#define PYDNET_API __attribute__((visibility("default")))
#else
#define PYDNET_API
#endif

/* The lines between the CDEF markers are read by the Python binding's build (cffi) as they are:
 * no preprocessor directives there except integer #defines. */
/* PYDNET_CDEF_BEGIN */
#define PYDNET_FORMAT_VERSION 1
#define PYDNET_MAX_LEVELS 8
#define PYDNET_ERROR_MESSAGE_SIZE 256
/* The largest network input (the descriptor's nominal size, or infer's size), a side. */
#define PYDNET_MAX_INPUT_SIDE 16384
/* The largest image or camera frame the library resizes from or to, a side. */
#define PYDNET_MAX_FRAME_SIDE 65536

typedef enum pydnet_status {
    PYDNET_OK = 0,
    PYDNET_ERROR_INVALID_ARGUMENT = 1, /* a caller error: NULL pointer, size, level, NaN input */
    PYDNET_ERROR_UNSUPPORTED = 2,      /* valid, but not supported by this build */
    PYDNET_ERROR_OUT_OF_MEMORY = 3,
    PYDNET_ERROR_IO = 4,               /* the file could not be opened or read */
    PYDNET_ERROR_BAD_MAGIC = 5,        /* not a weights.bin file */
    PYDNET_ERROR_BAD_VERSION = 6,      /* a format version this build does not read */
    PYDNET_ERROR_TRUNCATED = 7,        /* the file is shorter than it says */
    PYDNET_ERROR_CHECKSUM = 8,         /* the CRC-32 of the contents does not match */
    PYDNET_ERROR_BAD_DESCRIPTOR = 9,   /* an architecture field out of range */
    PYDNET_ERROR_BAD_TENSOR = 10,      /* a tensor table entry: name, dtype, shape, range */
    PYDNET_ERROR_BAD_VALUE = 11        /* a NaN or infinite weight */
} pydnet_status;

typedef enum pydnet_padding {
    PYDNET_PADDING_TORCH = 0,   /* pad 1 on every side, as nn.Conv2d(padding=1) */
    PYDNET_PADDING_TF_SAME = 1  /* TensorFlow 'SAME': stride 2 on an even size pads 0 before, 1 after */
} pydnet_padding;

typedef enum pydnet_resize {
    PYDNET_RESIZE_HALF_PIXEL = 0, /* src = (dst + 0.5) * in / out - 0.5, as torch align_corners=False */
    PYDNET_RESIZE_TF_LEGACY = 1   /* src = dst * in / out, as TF1 resize_images */
} pydnet_resize;

typedef enum pydnet_isa {
    PYDNET_ISA_AUTO = 0,    /* the best this CPU supports */
    PYDNET_ISA_SCALAR = 1,  /* the portable C reference kernels */
    PYDNET_ISA_AVX2 = 2,    /* x86-64 AVX2 + FMA */
    PYDNET_ISA_AVX512 = 3,  /* x86-64 AVX-512F */
    PYDNET_ISA_NEON = 4     /* AArch64 NEON */
} pydnet_isa;

/* The convolution algorithm of the stride-1 3x3 layers. */
typedef enum pydnet_conv {
    PYDNET_CONV_AUTO = 0,           /* per layer, by a cost rule on its map size (src/prepack.c) */
    PYDNET_CONV_IM2COL = 1,         /* im2col + GEMM everywhere */
    PYDNET_CONV_WINOGRAD = 2,       /* Winograd on every stride-1 layer, F(6,3) or F(4,3) by size */
    PYDNET_CONV_WINOGRAD_F4 = 3,    /* Winograd F(4x4, 3x3) on every stride-1 layer */
    PYDNET_CONV_WINOGRAD_F6 = 4,    /* Winograd F(6x6, 3x3) on every stride-1 layer */
    PYDNET_CONV_WINOGRAD_F2 = 5     /* Winograd F(2x2, 3x3) on every stride-1 layer */
} pydnet_conv;

/* pydnet_info.flags bits (docs/weights-format.md). */
#define PYDNET_FLAG_UNTRAINED 1 /* a random initialisation, not a trained model */
#define PYDNET_FLAG_RELU_HEAD 2 /* disparity = output_scale * relu(x), PyDNet2; else sigmoid */
/* relative depth = output_scale * leaky_relu(conv3x3(disp6) to 1 channel), mobile PyDNet++ */
#define PYDNET_FLAG_CONV_HEAD 4
/* Bits 4-7: levels 1..n have an output (0: every level), see pydnet_info.output_levels. */
#define PYDNET_FLAG_OUTPUT_LEVELS_SHIFT 4
#define PYDNET_FLAG_OUTPUT_LEVELS_MASK 0xF0

/* Pixel formats of an input frame (pydnet_frame). */
typedef enum pydnet_pixel_format {
    PYDNET_FORMAT_RGB_U8 = 0,   /* interleaved 8-bit R, G, B (0..255) */
    PYDNET_FORMAT_BGR_U8 = 1,   /* interleaved 8-bit B, G, R, as OpenCV frames */
    PYDNET_FORMAT_RGB_F32 = 2   /* interleaved float R, G, B in [0, 1] */
} pydnet_pixel_format;

/* A camera frame as it is in memory. The model is trained on RGB; BGR frames are reordered as
 * they are read. */
typedef struct pydnet_frame {
    const void *data;           /* not kept */
    int32_t height, width;      /* any size */
    int64_t row_stride;         /* bytes from one row to the next; 0 = width * 3 * element size */
    int32_t format;             /* a pydnet_pixel_format */
} pydnet_frame;

typedef struct pydnet_error {
    int32_t status;                            /* a pydnet_status */
    char message[PYDNET_ERROR_MESSAGE_SIZE];   /* NUL-terminated */
} pydnet_error;

/* The architecture descriptor of a loaded model (see docs/weights-format.md). */
typedef struct pydnet_info {
    int32_t format_version;
    int32_t num_levels;
    int32_t encoder_channels[PYDNET_MAX_LEVELS]; /* 0 past num_levels */
    int32_t decoder_channels[4];
    int32_t upsampler_channels;
    int32_t padding;            /* a pydnet_padding */
    int32_t resize;             /* a pydnet_resize */
    float leaky_alpha;
    float output_scale;
    int32_t input_height;       /* the nominal input size the model was trained at */
    int32_t input_width;
    uint32_t flags;             /* PYDNET_FLAG_* */
    int32_t output_levels;      /* levels 1..output_levels can be run (from flags bits 4-7) */
    int32_t tensor_count;
    int64_t parameter_count;
} pydnet_info;

typedef struct pydnet_options {
    int32_t threads;            /* threads per inference; 0 = the CPUs the process may use */
    int32_t isa;                /* a pydnet_isa; a forced ISA the CPU lacks fails the load */
    int32_t conv;               /* a pydnet_conv; stride-2 layers always use im2col */
    /* NULL, or a per-layer plan as pydnet_measure_plan and pydnet_get_plan write it:
     * "name=algorithm" entries separated by commas, e.g.
     * "pyramid.conv1b=winograd4,L1.estimator.disp3=winograd6", each a 3x3 convolution layer
     * (names as in pydnet_tensor_view) and im2col, winograd2, winograd4 or winograd6 (stride-2
     * layers: im2col only), or a chain of layers run band-fused ("pyramid.conv<i>", an encoder
     * level's two layers; "L<k>.estimator", a decoder's four) and its band height, "rows<n>"
     * (rounded up to whole Winograd tiles) or "whole" (layer by layer: more memory). Listed
     * layers take their algorithm from it, the others from `conv`; unlisted chains, the
     * library's rule. Not kept past the load; a malformed plan fails the load with
     * PYDNET_ERROR_INVALID_ARGUMENT. */
    const char *plan;
} pydnet_options;

/* Bytes that always hold a plan string and its NUL (pydnet_measure_plan, pydnet_get_plan). */
#define PYDNET_PLAN_SIZE 2048

/* One row of pydnet_profile: a layer in execution order, or row 0, the pass outside its layers
 * (name "pass", kernel "checks, plan, between layers", the network input's shape, no macs). */
typedef struct pydnet_layer_profile {
    char name[32];              /* as in pydnet_tensor_view */
    char kernel[48];            /* the algorithm and micro-kernel that ran it */
    int32_t height, width, channels;   /* its output */
    int64_t macs;               /* multiply-accumulates */
    double mean_ms;             /* its mean time over the middle half of the rounds
                                   (pydnet_profile; a band-fused layer's summed over the
                                   bands of its group) */
} pydnet_layer_profile;

typedef struct pydnet_model pydnet_model;
typedef struct pydnet_workspace pydnet_workspace;

/* A view of one layer's output, passed to a pydnet_layer_hook. `data` points into the workspace
 * and is valid only during the hook call. Element (y, x, c) is data[(y * width + x) * pixel_stride + c]. */
typedef struct pydnet_tensor_view {
    const char *name;           /* e.g. "pyramid.conv1a", "L3.estimator.disp4", "L3.upsampler", "L1.disparity" */
    int32_t height;
    int32_t width;
    int32_t channels;
    int32_t pixel_stride;       /* floats from one pixel to the next */
    const float *data;
} pydnet_tensor_view;

typedef void (*pydnet_layer_hook)(void *user_data, const pydnet_tensor_view *view);

/* A static string naming a status, e.g. "PYDNET_ERROR_CHECKSUM". */
PYDNET_API const char *pydnet_status_string(pydnet_status status);

/* Sets `options` to the defaults (threads = 0: all cores; isa and conv = auto; no plan). */
PYDNET_API void pydnet_options_init(pydnet_options *options);

/* Loads a weights.bin file. `options` may be NULL for the defaults. On success *model is a new
 * model owned by the caller (free it with pydnet_free); on failure *model is NULL. The file is
 * read into memory, and on Linux each tensor's pages are given back once it is packed, so that
 * the load holds little more than the packed weights (pydnet_weights_size) at its peak. */
PYDNET_API pydnet_status pydnet_load_from_file(const char *path, const pydnet_options *options,
                                               pydnet_model **model, pydnet_error *error);

/* Loads a weights.bin image from memory. The buffer is not kept: the model holds its own copy of
 * the parameters, repacked for the kernels. */
PYDNET_API pydnet_status pydnet_load_from_memory(const void *data, size_t size,
                                                 const pydnet_options *options,
                                                 pydnet_model **model, pydnet_error *error);

/* Frees a model; NULL is allowed. Free its workspaces first. */
PYDNET_API void pydnet_free(pydnet_model *model);

/* Copies the model's descriptor into *info. */
PYDNET_API pydnet_status pydnet_get_info(const pydnet_model *model, pydnet_info *info);

/* The number of threads one inference on this model uses (the work is split for this many; if
 * the system refused some of them at load, the others do their share). */
PYDNET_API int32_t pydnet_get_threads(const pydnet_model *model);

/* The ISA whose kernels the model runs (a pydnet_isa, never AUTO). */
PYDNET_API int32_t pydnet_get_isa(const pydnet_model *model);

/* The pydnet_conv the model was loaded with (each layer's algorithm shows in pydnet_profile). */
PYDNET_API int32_t pydnet_get_conv(const pydnet_model *model);

/* Writes the algorithm of every 3x3 convolution layer of the model, in the format of
 * pydnet_options.plan, into `plan` (plan_size bytes, NUL-terminated, truncated if too small;
 * PYDNET_PLAN_SIZE is always enough). Returns the length of the whole string (without the NUL),
 * or 0 for a NULL model. */
PYDNET_API size_t pydnet_get_plan(const pydnet_model *model, char *plan, size_t plan_size);

/* The plan of this machine: loads the weights (as pydnet_load_from_memory, with `options`' threads
 * and ISA) once for each algorithm, times every layer of level-1 passes on a net_height x
 * net_width input (0, 0: the nominal size) in `rounds` alternating rounds (1..100; each a few
 * passes a model), and writes into `plan` (plan_size bytes, at least PYDNET_PLAN_SIZE) the
 * fastest algorithm of every stride-1 layer that a level-1 pass runs by one (not L1's last layer
 * under a sigmoid or relu head: a pass computes its channel 0 alone, by dot products, at its
 * output level); then, with those, times
 * every chain that the pass runs band-fused with up to four band heights (the rule's among
 * them) and adds the fastest. A candidate replaces the library's own rule only if it is 3%
 * faster in most rounds and fastest over all of them (noise flips a plain minimum). Holds the
 * model up to four times meanwhile. Load with it in pydnet_options.plan; cache it per model,
 * CPU, ISA and thread count (a few seconds).
 * The timings are those of this process's CPU at the time of the call: a busy machine gives a
 * worse plan, never a wrong result (every plan computes the same outputs within rounding). */
PYDNET_API pydnet_status pydnet_measure_plan(const void *data, size_t size,
                                             const pydnet_options *options, int32_t net_height,
                                             int32_t net_width, int32_t rounds, char *plan,
                                             size_t plan_size, pydnet_error *error);

/* Bytes of weights the model holds: every layer's weights packed for its micro-kernel (Winograd
 * layers keep theirs untransformed: an inference transforms a layer's into its workspace as it
 * reaches it, unless a workspace object kept them from its last pass); the file's own copy is not
 * kept. 0 for NULL. */
PYDNET_API size_t pydnet_weights_size(const pydnet_model *model);

/* A static name for a pydnet_isa: "auto", "scalar", "avx2", "avx512", "neon". */
PYDNET_API const char *pydnet_isa_name(int32_t isa);

/* The library's version, PYDNET_VERSION of the build ("MAJOR.MINOR.PATCH"), a static string: a
 * program can compare it with the header it was compiled against. */
PYDNET_API const char *pydnet_version(void);

/* A static name for a pydnet_conv: "auto", "im2col", "winograd", "winograd4", "winograd6",
 * "winograd2"; "unknown" past the last. */
PYDNET_API const char *pydnet_conv_name(int32_t conv);

/* Creates a workspace for inference on `model`: the scratch memory of one inference at a time.
 * It grows to the largest input size used and is then reused without allocating. Between passes
 * of one level and size it keeps the transformed weights of as many Winograd layers as fit in
 * the bytes that level 1 needs at that size beyond the pass's own, so that it holds no more than
 * a level-1 pass there would (pydnet_workspace_size(model, 1, ...); a layer hook's unfused
 * passes keep nothing and need more); the first pass after a change of level, size, output
 * size or frame size transforms them again. The model must outlive it. */
PYDNET_API pydnet_status pydnet_workspace_create(const pydnet_model *model,
                                                 pydnet_workspace **workspace, pydnet_error *error);

/* Frees a workspace; NULL is allowed. */
PYDNET_API void pydnet_workspace_free(pydnet_workspace *workspace);

/* Bytes of inference memory the workspace holds now (0 before its first pass, and for NULL). */
PYDNET_API size_t pydnet_workspace_bytes(const pydnet_workspace *workspace);

/* Runs PyD-Net at `level` (1 = half resolution .. num_levels) on an RGB image.
 *  image:     height x width x 3 floats, interleaved RGB in [0, 1]; height and width are positive
 *             multiples of 2^num_levels (the network's input size, not necessarily the nominal one).
 *  disparity: out_height x out_width floats, written with the level's disparity resized (bilinear,
 *             the model's resize convention) from (height, width) / 2^level to the output size.
 * Only the decoders of levels num_levels .. level run. `workspace` must have been created for
 * `model` and be used by one thread at a time. */
PYDNET_API pydnet_status pydnet_infer(const pydnet_model *model, pydnet_workspace *workspace,
                                      const float *image, int32_t height, int32_t width,
                                      int32_t level, float *disparity, int32_t out_height,
                                      int32_t out_width, pydnet_error *error);

/* pydnet_infer, calling `hook` (if not NULL) with every layer's output as soon as it is computed,
 * in execution order. For checking against a reference; `hook` must not call into the model.
 * With a hook every layer's output is a whole map, so the pass runs layer by layer instead of
 * band-fused, and the output level's last layer computes all its channels, not channel 0 alone
 * (same results within rounding), in a workspace larger than pydnet_workspace_size. */
PYDNET_API pydnet_status pydnet_infer_with_hook(const pydnet_model *model,
                                                pydnet_workspace *workspace, const float *image,
                                                int32_t height, int32_t width, int32_t level,
                                                float *disparity, int32_t out_height,
                                                int32_t out_width, pydnet_layer_hook hook,
                                                void *user_data, pydnet_error *error);

/* Runs PyD-Net on a frame of any size and pixel format. The frame is resized (bilinear, the
 * model's resize convention) to the network input size net_height x net_width (0, 0: the model's
 * nominal size), unless it already has that size, in which case the first layer reads it in place
 * and normalises 8-bit values (v / 255) as it gathers them: no copy. `disparity` is out_height x
 * out_width floats (typically the frame's size). */
PYDNET_API pydnet_status pydnet_infer_frame(const pydnet_model *model, pydnet_workspace *workspace,
                                            const pydnet_frame *frame, int32_t net_height,
                                            int32_t net_width, int32_t level, float *disparity,
                                            int32_t out_height, int32_t out_width,
                                            pydnet_error *error);

/* Bytes of memory pydnet_infer_frame_in_buffer needs at `level` for a network input of
 * net_height x net_width (0, 0: nominal), whatever the frame's size and format (the maps, the
 * threads' scratch and the transformed weights of the Winograd layers running at once); 0 for
 * invalid arguments, and for a size whose workspace a size_t cannot count (a very large network
 * on a 32-bit target; pydnet_infer_frame_in_buffer then fails with PYDNET_ERROR_OUT_OF_MEMORY). */
PYDNET_API size_t pydnet_workspace_size(const pydnet_model *model, int32_t level,
                                        int32_t net_height, int32_t net_width);

/* pydnet_infer_frame entirely in caller memory: `buffer` (any alignment, at least
 * pydnet_workspace_size bytes) holds every intermediate; the call allocates nothing (but for the
 * first multi-threaded call in a forked child, which makes the model's threads there). The buffer
 * is not kept, nor anything in it (every call transforms the Winograd weights anew); one buffer
 * serves one call at a time. */
PYDNET_API pydnet_status pydnet_infer_frame_in_buffer(const pydnet_model *model, void *buffer,
                                                      size_t buffer_size,
                                                      const pydnet_frame *frame,
                                                      int32_t net_height, int32_t net_width,
                                                      int32_t level, float *disparity,
                                                      int32_t out_height, int32_t out_width,
                                                      pydnet_error *error);

/* Profiles inference at `level`: runs it `repeats` times with a clock read when each layer's
 * threads are all done, alternating with as many whole pydnet_infer calls without that clock.
 * Returns the rows in execution order (at most max_rows; *row_count is the number of rows, which
 * may be larger): row 0, named "pass", the time of the pass outside its layers (the checks of
 * the arguments and the frame, the plan, the moments between layers), then one row per layer.
 * Each row's time, and *total_ms, the whole calls' time, are means over the middle half of the
 * rounds (a profiled pass and a whole call each) ranked by their time: repeats / 4 (rounded
 * down) left out at each end, so all rounds when repeats < 4. The rows add up to the profiled
 * passes' mean time; the total is that of the same rounds' passes without the per-layer clock.
 * Allocates for its bookkeeping; not for the hot path. */
PYDNET_API pydnet_status pydnet_profile(const pydnet_model *model, pydnet_workspace *workspace,
                                        const float *image, int32_t height, int32_t width,
                                        int32_t level, int32_t repeats,
                                        pydnet_layer_profile *rows, int32_t max_rows,
                                        int32_t *row_count, double *total_ms,
                                        pydnet_error *error);

/* Bilinear resize of an interleaved image (src_height x src_width x channels floats) to
 * dst_height x dst_width x channels, with a pydnet_resize convention. For preparing network input. */
PYDNET_API pydnet_status pydnet_resize_image(const float *src, int32_t src_height,
                                             int32_t src_width, int32_t channels, float *dst,
                                             int32_t dst_height, int32_t dst_width, int32_t mode,
                                             int32_t threads, pydnet_error *error);
/* PYDNET_CDEF_END */

#ifdef __cplusplus
}
#endif

#endif /* PYDNET_H */
