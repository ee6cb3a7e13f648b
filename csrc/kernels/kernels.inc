/*
 * The GEMM micro-kernels, one line each: PYD_GEMM_UKERNEL(isa, function, mr, nr).
 * This single list feeds the declarations (kernels.h), the dispatch table (dispatch.c) and the
 * tests' parametrisation (through pyd_gemm_ukernel_count / _info), so none can forget a kernel.
 * isa is a pydnet_isa value without its prefix; mr x nr is the register tile (output pixels x
 * output channels).
 */
PYD_GEMM_UKERNEL(SCALAR, pyd_f32_gemm_ukernel_8x8__scalar, 8, 8)
#if defined(__x86_64__) || defined(_M_X64)
PYD_GEMM_UKERNEL(AVX2, pyd_f32_gemm_ukernel_6x16__avx2, 6, 16)
PYD_GEMM_UKERNEL(AVX512, pyd_f32_gemm_ukernel_14x32__avx512, 14, 32)
PYD_GEMM_UKERNEL(AVX512, pyd_f32_gemm_ukernel_28x16__avx512, 28, 16)
#endif
#if defined(__aarch64__)
PYD_GEMM_UKERNEL(NEON, pyd_f32_gemm_ukernel_8x8__neon, 8, 8)
#endif
