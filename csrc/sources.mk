# The C library's sources, relative to csrc/. Read by csrc's Makefile and by the Python build
# (build_ffi.py at the project root), so both compile the same files with the same per-file flags.

# The engine, one role a file; calls go one way: api -> parse, prepack; forward -> plan ->
# kernels; profile -> forward; tune -> api, profile. error.c is the leaf they all report through.
PYDNET_SOURCES = src/api.c src/parse.c src/prepack.c src/plan.c src/forward.c src/profile.c \
	src/tune.c \
	src/error.c src/threadpool.c \
	kernels/dispatch.c kernels/gemm_scalar.c kernels/conv3x3_im2col.c \
	kernels/conv3x3_winograd.c kernels/winograd_scalar.c kernels/deconv2x2_gemm.c \
	kernels/deconv2x2_scalar.c kernels/resize_scalar.c kernels/head_scalar.c \
	kernels/conv3x3_channel0.c kernels/dot3x3_scalar.c

# pydnet_version (include/pydnet_version.h).
PYDNET_SOURCES += src/version.c

# ISA-specific kernels: compiled only for their architecture, each with its own flags only, and
# called only when the CPU supports them (kernels/dispatch.c). Never -march=native.
PYDNET_SOURCES_X86_64 = kernels/gemm_avx2.c kernels/gemm_avx512.c \
	kernels/winograd_avx2.c kernels/winograd_avx512.c kernels/dot3x3_avx2.c \
	kernels/dot3x3_avx512.c kernels/conv3x3_rows_avx512.c
PYDNET_SOURCES_AARCH64 = kernels/gemm_neon.c kernels/winograd_neon.c kernels/dot3x3_neon.c

PYDNET_FLAGS_gemm_avx2 = -mavx2 -mfma
PYDNET_FLAGS_gemm_avx512 = -mavx512f -mfma
PYDNET_FLAGS_winograd_avx2 = -mavx2 -mfma
PYDNET_FLAGS_winograd_avx512 = -mavx512f -mfma
PYDNET_FLAGS_dot3x3_avx2 = -mavx2 -mfma
PYDNET_FLAGS_dot3x3_avx512 = -mavx512f -mfma
PYDNET_FLAGS_conv3x3_rows_avx512 = -mavx512f -mfma

PYDNET_CFLAGS = -std=c11 -O3 -pthread -fvisibility=hidden
