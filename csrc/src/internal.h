/* internal.h: the model and workspace structures shared by the library's translation units. */
#ifndef PYD_INTERNAL_H
#define PYD_INTERNAL_H

#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>

#include "../include/pydnet.h"
#include "../kernels/kernels.h"

/* Alignment of every buffer the library allocates: a cache line, and an AVX-512 vector. */
#define PYD_ALIGNMENT 64

typedef struct pyd_conv_layer {
    int32_t in_channels, out_channels;
    int32_t stride;
    int32_t level;          /* its maps are the input's size / 2^level */
    int32_t winograd;       /* 0: im2col; 4 or 6: Winograd F(m, 3) */
    const pyd_gemm_ukernel *ukernel;  /* chosen at load for this layer's width and the ISA */
    float *packed;          /* pyd_conv3x3_pack or pyd_wino_pack for ukernel, in the arena */
    float *bias;            /* the bias alone (Winograd applies it in the output transform) */
} pyd_conv_layer;

typedef struct pyd_deconv_layer {
    int32_t in_channels, out_channels;
    const pyd_gemm_ukernel *ukernel;  /* for N = 4 * out_channels */
    float *packed;          /* pyd_deconv2x2_pack, in the arena */
} pyd_deconv_layer;

struct pydnet_model {
    pydnet_info info;
    int32_t threads;
    int32_t isa;            /* a pydnet_isa, resolved (never AUTO) */
    int32_t conv;           /* the pydnet_conv asked for */
    pyd_conv_layer encoder[PYDNET_MAX_LEVELS][2];      /* conv{i}a (stride 2), conv{i}b */
    pyd_conv_layer decoder[PYDNET_MAX_LEVELS][4];      /* L{k}.estimator.disp3..disp6 */
    pyd_deconv_layer upsampler[PYDNET_MAX_LEVELS];     /* L{k}.upsampler, k >= 2 */
    void *arena;            /* one allocation holding every packed tensor */
};

struct pydnet_workspace {
    const pydnet_model *model;
    void *buffer;           /* aligned, `capacity` bytes */
    size_t capacity;
};

/* Writes a formatted message into error (which may be NULL) and returns status. */
pydnet_status pyd_set_error(pydnet_error *error, pydnet_status status, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 3, 4)))
#endif
    ;

void *pyd_aligned_alloc(size_t size);
void pyd_aligned_free(void *pointer);

/* Reads and validates a weights.bin image into a new model (loader.c). */
pydnet_status pyd_parse_model(const uint8_t *data, size_t size, pydnet_model *model,
                              pydnet_error *error);

/* The best ISA this CPU supports, and the micro-kernel of an ISA for a layer width (dispatch.c). */
int32_t pyd_best_isa(void);
const pyd_gemm_ukernel *pyd_select_gemm(int32_t isa, int32_t out_channels);

int32_t pyd_choose_winograd(const pydnet_model *m, const pyd_conv_layer *c);

/* Output size and leading pad of a 3x3 convolution under a padding convention. */
void pyd_conv3x3_geometry(int32_t in, int32_t stride, int32_t padding, int32_t *out,
                          int32_t *pad_before);

#endif /* PYD_INTERNAL_H */
