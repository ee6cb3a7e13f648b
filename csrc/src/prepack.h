/* prepack.h: each layer's algorithm and kernels, and its weights packed for them, at load. */
#ifndef PYD_PREPACK_H
#define PYD_PREPACK_H

#include <stddef.h>
#include <stdint.h>

#include "model.h"
#include "parse.h"

/* Called with each tensor's bytes as soon as they have been read for packing, in packing order:
 * the loader may give their memory back (pydnet_load_from_file does). */
typedef void pyd_consumed_fn(const uint8_t *data, uint64_t nbytes);

/* Chooses every layer's algorithm (from `plan`, a pydnet_options.plan or NULL, else by
 * model->conv) and micro-kernel (model->isa), and packs the parsed tensors (pyd_parse_weights)
 * for them into one new arena, model->arena; `consumed` (may be NULL) sees each tensor once it
 * has been read. */
pydnet_status pyd_prepack(pydnet_model *model, const pyd_tensor *tensors, size_t count,
                          const char *plan, pyd_consumed_fn *consumed, pydnet_error *error);

/* The name of a conv layer of the model ("pyramid.conv1b", "L2.estimator.disp4",
 * "L1.disparity"), as in the plan and in pydnet_tensor_view. */
void pyd_conv_layer_name(const pydnet_model *model, const pyd_conv_layer *layer, char *name,
                         size_t size);

/* pydnet_get_plan: the model's layers and algorithms in the plan format, into plan (size bytes,
 * NUL-terminated, truncated to fit); returns the whole string's length. */
size_t pyd_plan_string(const pydnet_model *model, char *plan, size_t size);

#endif /* PYD_PREPACK_H */
