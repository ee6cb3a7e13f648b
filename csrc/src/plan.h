/* plan.h: one forward pass laid out before it runs: the byte offset of every buffer inside one
 * workspace block, and the layers in execution order (the steps), for a level and a network
 * input size. The forward pass executes the steps; the profile has a row per step. */
#ifndef PYD_PLAN_H
#define PYD_PLAN_H

#include <stdint.h>

#include "model.h"

typedef enum pyd_step_kind {
    PYD_STEP_CONV,      /* a 3x3 convolution layer */
    PYD_STEP_DECONV,    /* an upsampler: 2x2 stride-2 transposed convolution */
    PYD_STEP_HEAD,      /* the disparity head on channel 0 */
    PYD_STEP_RESIZE     /* the disparity resized to the caller's output (not a network layer) */
} pyd_step_kind;

/* Where a step reads or writes: a byte offset in the workspace, or one of these two. */
#define PYD_PLAN_INPUT UINT64_MAX           /* the network input: the frame in place, or resized */
#define PYD_PLAN_OUTPUT (UINT64_MAX - 1)    /* the caller's disparity */

/* Steps of the deepest pass: 2 per encoder level, 4 per decoder, the upsamplers between the
 * decoders, the head and the resize. */
#define PYD_MAX_STEPS (2 * PYDNET_MAX_LEVELS + 5 * PYDNET_MAX_LEVELS - 1 + 2)

typedef struct pyd_step {
    pyd_step_kind kind;
    char name[32];                      /* as in pydnet_tensor_view, e.g. "L3.estimator.disp4" */
    const char *algorithm;              /* e.g. "im2col", "winograd F4", "deconv gemm" */
    const pyd_gemm_ukernel *ukernel;    /* NULL for steps that use none */
    const pyd_dot3x3 *dot;              /* a PYD_STEP_CONV of its layer's channel 0 alone
                                           (pyd_conv_layer.channel0), else NULL */
    const pyd_conv_layer *conv;         /* PYD_STEP_CONV */
    const pyd_deconv_layer *deconv;     /* PYD_STEP_DECONV */
    uint64_t in, out;
    int32_t in_height, in_width, in_stride;     /* in_stride: floats (or bytes) a pixel */
    int32_t out_height, out_width, out_channels, out_stride;
    int32_t pad_top, pad_left;          /* PYD_STEP_CONV */
    uint64_t weights;                   /* a Winograd PYD_STEP_CONV: the workspace offset where
                                           the pass transforms its layer's weights (ws: its
                                           input) */
    int32_t ws;                         /* a Winograd step by the weights-stationary schedule
                                           (pyd_wino_ws_job) */
    int32_t kept;                       /* a Winograd step whose transformed weights a workspace
                                           object keeps from one pass to the next (their region
                                           lives through the whole pass) */
    int32_t activation;                 /* a pyd_activation */
    int64_t macs;                       /* multiply-accumulates */
    int32_t group;                      /* its pyd_band_group in the plan, or -1 */
    int32_t band_rows;                  /* > 0: `out` is a band buffer of this many rows (a
                                           member of a group but its last), not a whole map */
} pyd_step;

/* A band-fused group (the depth-first schedule of Alwani et al., "Fused-layer CNN
 * accelerators", MICRO 2016): steps [first, first + count), 3x3 convolutions each reading the one
 * before (all but the first stride 1), run band by band: every band computes the next `band`
 * rows of the last member's output, and of each member before it the rows the next one needs
 * for them (pyd_band_schedule). A member but the last writes into a band buffer that keeps the
 * rows of halo its reader still needs from the band before, so nothing is computed twice and a
 * band's activations stay in cache instead of filling whole maps. */
#define PYD_MAX_BAND_STEPS 4

typedef struct pyd_band_group {
    int32_t first, count;               /* count <= PYD_MAX_BAND_STEPS */
    int32_t band;                       /* rows of the last member's output a band */
} pyd_band_group;

/* Sizes are computed in 64 bits and checked against SIZE_MAX before use, so a large input on a
 * 32-bit target fails instead of wrapping (64-bit targets cannot reach the limit). */
typedef struct pyd_plan {
    uint64_t input;                 /* the resized frame, when there is one */
    uint64_t scratch;               /* im2col panels and Winograd blocks, one share per thread */
    uint64_t scratch_per_thread;    /* floats */
    uint64_t total;                 /* bytes of the whole block: buffers that never live at the
                                       same time share bytes */
    int32_t step_count, group_count;
    pyd_step steps[PYD_MAX_STEPS];
    pyd_band_group groups[2 * PYDNET_MAX_LEVELS];  /* an encoder level and a decoder each */
} pyd_plan;

/* The plan of a pass at `level` on a network input of height x width (valid: pyd_check_level,
 * pyd_network_size), ending in an out_height x out_width disparity; resize_input: the frame is
 * resized into the workspace first; fuse: the large decoders run as band-fused groups (else every
 * layer's output is a whole map, as a layer hook sees them). keep_budget: 0, or the bytes the
 * layout may reach by keeping Winograd steps' transformed weights (pyd_step.kept), the largest
 * first, while it stays within them. */
void pyd_make_plan(const pydnet_model *model, int32_t height, int32_t width, int32_t level,
                   int32_t out_height, int32_t out_width, int resize_input, int fuse,
                   uint64_t keep_budget, pyd_plan *plan);

/* The band schedule of a group's members `steps[0 .. count)`, shared by the plan (which sizes the
 * band buffers by it) and the forward pass: given first[j], the row at the start of member j's
 * band buffer, and done[j], the rows of its output computed, before a band, sets them to what
 * they are after the band that ends at row `end` of the last member's output. A member's buffer
 * drops the rows its reader no longer needs, and it computes the rows the next one needs. */
void pyd_band_schedule(const pyd_step *steps, int32_t count, int32_t end, int32_t *first,
                       int32_t *done);

/* The checks of a pass's geometry, each filling `error` (which may be NULL) when it fails. */
pydnet_status pyd_check_level(const pydnet_model *model, int32_t level, pydnet_error *error);
/* Resolves (0, 0) to the nominal size and checks a network input size. */
pydnet_status pyd_network_size(const pydnet_model *model, int32_t *height, int32_t *width,
                               pydnet_error *error);
/* pydnet_infer's contract: a non-NULL model and an image at a valid network size. */
pydnet_status pyd_check_image_size(const pydnet_model *model, int32_t height, int32_t width,
                                   pydnet_error *error);

#endif /* PYD_PLAN_H */
