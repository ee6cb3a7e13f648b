/* dispatch.c: picks the kernels a model uses. The tables are constant; nothing here is mutable. */
#include "internal.h"

static const pyd_kernel_table scalar_kernels = {"scalar", pyd_f32_gemm__scalar};

const pyd_kernel_table *pyd_select_kernels(void) { return &scalar_kernels; }
