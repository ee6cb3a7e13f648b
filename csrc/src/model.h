/* model.h: the loaded model and the workspace, as every role of the library sees them. parse.c
 * fills the descriptor and each layer's shape, prepack.c its kernels and packed weights; the
 * forward pass only reads them. */
#ifndef PYD_MODEL_H
#define PYD_MODEL_H

#include <stddef.h>
#include <stdint.h>

#include "../include/pydnet.h"
#include "../kernels/kernels.h"
#include "threadpool.h"

typedef struct pyd_conv_layer {
    int32_t in_channels, out_channels;
    int32_t stride;
    int32_t level;                      /* its maps are the input's size / 2^level */
    int32_t head;                       /* a conv head: output_scale is in its packed weights */
    pyd_conv_algorithm algorithm;
    const pyd_gemm_ukernel *ukernel;    /* for this layer's width and the model's ISA */
    const pyd_wino_transforms *winograd; /* the algorithm's transforms on ukernel's ISA; NULL for
                                            im2col */
    float *packed;          /* pyd_conv3x3_pack or pyd_wino_pack_raw for ukernel, in the arena */
    float *bias;            /* the bias alone (Winograd applies it in the output transform) */
    /* A decoder's last layer (disp6) at a level with an output, when the head is a sigmoid or a
     * relu: channel 0 packed for the convolution to one channel (pyd_conv3x3_channel0_pack),
     * which a pass at that level runs instead (the head reads nothing else); else NULL. */
    float *channel0;
} pyd_conv_layer;

typedef struct pyd_deconv_layer {
    int32_t in_channels, out_channels;
    const pyd_gemm_ukernel *ukernel;    /* for N = 4 * out_channels */
    float *packed;          /* pyd_deconv2x2_pack, in the arena */
} pyd_deconv_layer;

#define PYD_BAND_WHOLE (-1)

struct pydnet_model {
    pydnet_info info;
    int32_t threads;
    int32_t isa;            /* a pydnet_isa, resolved (never AUTO) */
    int32_t conv;           /* the pydnet_conv asked for */
    pyd_conv_layer encoder[PYDNET_MAX_LEVELS][2];      /* conv{i}a (stride 2), conv{i}b */
    pyd_conv_layer decoder[PYDNET_MAX_LEVELS][4];      /* L{k}.estimator.disp3..disp6 */
    pyd_conv_layer head[PYDNET_MAX_LEVELS];            /* L{k}.estimator.head (conv head) */
    pyd_deconv_layer upsampler[PYDNET_MAX_LEVELS];     /* L{k}.upsampler, k >= 2 */
    /* The band height of the band-fused chains (an encoder level's two layers, a decoder's
     * four) from the plan: 0 = the rule (plan.c), PYD_BAND_WHOLE = layer by layer, > 0 rows. */
    int32_t encoder_band[PYDNET_MAX_LEVELS], decoder_band[PYDNET_MAX_LEVELS];
    const pyd_dot3x3 *dot3x3; /* the row function of the layers' channel0 (pyd_select_dot3x3) */
    void *arena;            /* one allocation holding every packed tensor */
    size_t arena_bytes;
    /* The threads of its inferences (NULL for one thread), owned by the model rather than by a
     * workspace: created at load, so that the caller-buffer entry point, which has no workspace
     * object, allocates nothing even on its first call, and shared by every inference on the
     * model. One inference uses it at a time; another that overlaps it runs its layer on its own
     * thread meanwhile (threadpool.h). */
    pyd_threadpool *pool;
};

/* What a pass's plan depends on besides the model (pyd_make_plan's arguments). */
typedef struct pyd_plan_key {
    int32_t height, width, level, out_height, out_width, resize, fuse;
} pyd_plan_key;

struct pydnet_workspace {
    const pydnet_model *model;
    void *buffer;           /* aligned, `capacity` bytes */
    size_t capacity;
    /* The plan of the last pass and its key, so that a stream of frames of one size plans once
     * (25-36 us a pass): allocated by the first pass, as the buffer is. The workspace that the
     * caller-buffer entry point makes on the stack allocates nothing (uncached) and plans every
     * pass. */
    struct pyd_plan *plan;
    pyd_plan_key plan_key;
    int plan_valid, uncached;
    /* The plan's kept Winograd weights (pyd_step.kept) are in the buffer, transformed by an
     * earlier pass of it: cleared when the plan or the buffer changes. */
    int kept_ready;
};

#endif /* PYD_MODEL_H */
