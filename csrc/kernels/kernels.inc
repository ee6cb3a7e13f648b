/*
 * The kernels of each ISA, one line each. This single list feeds the declarations (kernels.h),
 * the dispatch tables (dispatch.c) and the tests' parametrisation (through
 * pyd_gemm_ukernel_count / _name / ...), so none of them can forget a kernel. A file that
 * includes it defines both macros:
 *   PYD_GEMM_UKERNEL(isa, function, mr, nr)  a GEMM micro-kernel; mr x nr is its register tile
 *                                            (output pixels x output channels)
 *   PYD_WINO_TRANSFORMS(isa, suffix)         the Winograd F(2,3), F(4,3) and F(6,3) input,
 *                                            output and kernel transforms
 *                                            pyd_wino{2,4,6}_{input,output,weights}__suffix
 * isa is a pydnet_isa value without its prefix. An ISA without transforms uses the portable ones.
 */
PYD_GEMM_UKERNEL(SCALAR, pyd_f32_gemm_ukernel_8x8__scalar, 8, 8)
PYD_WINO_TRANSFORMS(SCALAR, scalar)
#if defined(__x86_64__) || defined(_M_X64)
PYD_GEMM_UKERNEL(AVX2, pyd_f32_gemm_ukernel_6x16__avx2, 6, 16)
PYD_GEMM_UKERNEL(AVX2, pyd_f32_gemm_ukernel_12x8__avx2, 12, 8)
PYD_WINO_TRANSFORMS(AVX2, avx2)
PYD_GEMM_UKERNEL(AVX512, pyd_f32_gemm_ukernel_14x32__avx512, 14, 32)
PYD_GEMM_UKERNEL(AVX512, pyd_f32_gemm_ukernel_28x16__avx512, 28, 16)
PYD_WINO_TRANSFORMS(AVX512, avx512)
#endif
#if defined(__aarch64__)
PYD_GEMM_UKERNEL(NEON, pyd_f32_gemm_ukernel_8x8__neon, 8, 8)
PYD_WINO_TRANSFORMS(NEON, neon)
#endif
