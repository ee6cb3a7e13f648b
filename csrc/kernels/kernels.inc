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
 *   PYD_DOT3X3(isa, suffix)                  the row function of the 3x3 convolution to one
 *                                            channel, pyd_dot3x3__suffix
 *   PYD_CONV_ROWS(isa, fn, mr, nr, cin, s)   a row kernel of the 3x3 convolution on three
 *                                            input rows: up to mr pixels of nr channels, for cin
 *                                            input channels and stride s, weights packed for
 *                                            the ISA's GEMM micro-kernel of the same nr
 * isa is a pydnet_isa value without its prefix. An ISA without transforms uses the portable ones,
 * and an ISA without a row function of its own (none today) the portable one.
 */
PYD_GEMM_UKERNEL(SCALAR, pyd_f32_gemm_ukernel_8x8__scalar, 8, 8)
PYD_WINO_TRANSFORMS(SCALAR, scalar)
PYD_DOT3X3(SCALAR, scalar)
#if defined(__x86_64__) || defined(_M_X64)
PYD_GEMM_UKERNEL(AVX2, pyd_f32_gemm_ukernel_6x16__avx2, 6, 16)
PYD_GEMM_UKERNEL(AVX2, pyd_f32_gemm_ukernel_12x8__avx2, 12, 8)
PYD_WINO_TRANSFORMS(AVX2, avx2)
PYD_DOT3X3(AVX2, avx2)
PYD_GEMM_UKERNEL(AVX512, pyd_f32_gemm_ukernel_14x32__avx512, 14, 32)
PYD_GEMM_UKERNEL(AVX512, pyd_f32_gemm_ukernel_28x16__avx512, 28, 16)
PYD_WINO_TRANSFORMS(AVX512, avx512)
PYD_DOT3X3(AVX512, avx512)
PYD_CONV_ROWS(AVX512, pyd_f32_conv3x3_rows_c3s2_24x16__avx512, 24, 16, 3, 2)
PYD_CONV_ROWS(AVX512, pyd_f32_conv3x3_rows_c3s1_24x16__avx512, 24, 16, 3, 1)
PYD_CONV_ROWS(AVX512, pyd_f32_conv3x3_rows_c16s1_24x16__avx512, 24, 16, 16, 1)
PYD_CONV_ROWS(AVX512, pyd_f32_conv3x3_rows_c16s2_24x16__avx512, 24, 16, 16, 2)
#endif
#if defined(__aarch64__)
PYD_GEMM_UKERNEL(NEON, pyd_f32_gemm_ukernel_8x8__neon, 8, 8)
PYD_WINO_TRANSFORMS(NEON, neon)
PYD_DOT3X3(NEON, neon)
#endif
