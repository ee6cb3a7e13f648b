/* dispatch.c: CPU detection and the kernel tables of kernels.inc. Detection runs at each load
 * (it is a few cpuid instructions); the tables are constant. Nothing here is mutable. The loader
 * resolves every layer's kernels here once, so the hot path calls through pointers only. */
#include "kernels.h"

#if defined(__x86_64__) || defined(_M_X64)
#define PYD_X86_64 1
#if defined(__GNUC__)
#include <cpuid.h>
#endif
#endif

static const pyd_gemm_ukernel ukernels[] = {
#define PYD_GEMM_UKERNEL(isa, fn, mr, nr) {PYDNET_ISA_##isa, #fn, fn, mr, nr},
#define PYD_WINO_TRANSFORMS(isa, suffix)
#define PYD_DOT3X3(isa, suffix)
#define PYD_CONV_ROWS(isa, fn, mr, nr, cin, stride)
#include "kernels.inc"
#undef PYD_GEMM_UKERNEL
#undef PYD_WINO_TRANSFORMS
#undef PYD_DOT3X3
#undef PYD_CONV_ROWS
};

static const pyd_wino_transforms wino_transforms[] = {
#define PYD_GEMM_UKERNEL(isa, fn, mr, nr)
#define PYD_WINO_TRANSFORMS(isa, suffix)                                                          \
    {PYDNET_ISA_##isa, 2, pyd_wino2_input__##suffix, pyd_wino2_output__##suffix,                  \
     pyd_wino2_weights__##suffix},                                                                \
    {PYDNET_ISA_##isa, 4, pyd_wino4_input__##suffix, pyd_wino4_output__##suffix,                  \
     pyd_wino4_weights__##suffix},                                                                \
    {PYDNET_ISA_##isa, 6, pyd_wino6_input__##suffix, pyd_wino6_output__##suffix,                  \
     pyd_wino6_weights__##suffix},
#define PYD_DOT3X3(isa, suffix)
#define PYD_CONV_ROWS(isa, fn, mr, nr, cin, stride)
#include "kernels.inc"
#undef PYD_GEMM_UKERNEL
#undef PYD_WINO_TRANSFORMS
#undef PYD_DOT3X3
#undef PYD_CONV_ROWS
};

static const pyd_dot3x3 dot3x3s[] = {
#define PYD_GEMM_UKERNEL(isa, fn, mr, nr)
#define PYD_WINO_TRANSFORMS(isa, suffix)
#define PYD_DOT3X3(isa, suffix) {PYDNET_ISA_##isa, "pyd_dot3x3__" #suffix, pyd_dot3x3__##suffix},
#define PYD_CONV_ROWS(isa, fn, mr, nr, cin, stride)
#include "kernels.inc"
#undef PYD_GEMM_UKERNEL
#undef PYD_WINO_TRANSFORMS
#undef PYD_DOT3X3
#undef PYD_CONV_ROWS
};

/* An ISA may have none: the table starts with an entry that no lookup matches. */
static const pyd_conv_rows conv_rows[] = {
    {-1, "", NULL, 0, 0, 0, 0},
#define PYD_GEMM_UKERNEL(isa, fn, mr, nr)
#define PYD_WINO_TRANSFORMS(isa, suffix)
#define PYD_DOT3X3(isa, suffix)
#define PYD_CONV_ROWS(isa, fn, mr, nr, cin, stride)                                               \
    {PYDNET_ISA_##isa, #fn, fn, mr, nr, cin, stride},
#include "kernels.inc"
#undef PYD_GEMM_UKERNEL
#undef PYD_WINO_TRANSFORMS
#undef PYD_DOT3X3
#undef PYD_CONV_ROWS
};

#define UKERNEL_COUNT ((int32_t)(sizeof ukernels / sizeof ukernels[0]))
#define WINO_COUNT (sizeof wino_transforms / sizeof wino_transforms[0])
#define DOT3X3_COUNT (sizeof dot3x3s / sizeof dot3x3s[0])
#define CONV_ROWS_COUNT ((int32_t)(sizeof conv_rows / sizeof conv_rows[0]) - 1)

int32_t pyd_gemm_ukernel_count(void) { return UKERNEL_COUNT; }

const pyd_gemm_ukernel *pyd_gemm_ukernel_at(int32_t index) {
    return index >= 0 && index < UKERNEL_COUNT ? &ukernels[index] : NULL;
}

const char *pyd_gemm_ukernel_name(int32_t index) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(index);
    return uk != NULL ? uk->name : "";
}

int32_t pyd_gemm_ukernel_isa(int32_t index) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(index);
    return uk != NULL ? uk->isa : -1;
}

int32_t pyd_gemm_ukernel_mr(int32_t index) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(index);
    return uk != NULL ? (int32_t)uk->mr : 0;
}

int32_t pyd_gemm_ukernel_nr(int32_t index) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(index);
    return uk != NULL ? (int32_t)uk->nr : 0;
}

int32_t pyd_gemm_ukernel_run(int32_t ukernel, size_t mr, size_t nr, size_t k, const float *a,
                             size_t lda, const float *b, const float *bias, float *c, size_t ldc,
                             int32_t activation, float alpha) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(ukernel);
    if (uk == NULL || !pyd_isa_supported(uk->isa)) {
        return -1;
    }
    uk->fn(mr, nr, k, a, lda, b, bias, c, ldc, activation, alpha);
    return 0;
}

#ifdef PYD_X86_64
/* XGETBV(0): which register states the OS saves on context switches. */
static uint64_t xgetbv0(void) {
    uint32_t eax, edx;
    __asm__ volatile("xgetbv" : "=a"(eax), "=d"(edx) : "c"(0));
    return (uint64_t)edx << 32 | eax;
}
#endif

int32_t pyd_isa_supported(int32_t isa) {
    switch (isa) {
    case PYDNET_ISA_SCALAR:
        return 1;
#ifdef PYD_X86_64
    case PYDNET_ISA_AVX2:
    case PYDNET_ISA_AVX512: {
        unsigned eax, ebx, ecx, edx;
        if (!__get_cpuid(1, &eax, &ebx, &ecx, &edx)) {
            return 0;
        }
        const int osxsave = (ecx >> 27) & 1, avx = (ecx >> 28) & 1, fma = (ecx >> 12) & 1;
        if (!osxsave || !avx || !fma) {
            return 0;
        }
        const uint64_t xcr0 = xgetbv0();
        if ((xcr0 & 0x6) != 0x6) { /* XMM and YMM state */
            return 0;
        }
        if (!__get_cpuid_count(7, 0, &eax, &ebx, &ecx, &edx)) {
            return 0;
        }
        const int avx2 = (ebx >> 5) & 1, avx512f = (ebx >> 16) & 1;
        if (isa == PYDNET_ISA_AVX2) {
            return avx2;
        }
        /* AVX-512 also needs the opmask and both halves of the ZMM state enabled by the OS. */
        return avx2 && avx512f && (xcr0 & 0xE0) == 0xE0;
    }
#endif
#if defined(__aarch64__)
    case PYDNET_ISA_NEON:
        return 1;
#endif
    default:
        return 0;
    }
}

int32_t pyd_best_isa(void) {
    static const int32_t preference[] = {PYDNET_ISA_AVX512, PYDNET_ISA_AVX2, PYDNET_ISA_NEON};
    for (size_t i = 0; i < sizeof preference / sizeof preference[0]; i++) {
        if (pyd_isa_supported(preference[i])) {
            return preference[i];
        }
    }
    return PYDNET_ISA_SCALAR;
}

const pyd_gemm_ukernel *pyd_select_gemm(int32_t isa, int32_t out_channels) {
    /* The ISA's micro-kernel that pads the output channels least; on a tie the wider one (fewer
     * weight loads per multiply-add), then the ISA's own. AVX-512 also takes AVX2's kernels,
     * which every AVX-512 CPU runs: on 8 output channels its 16-wide ones do half their
     * multiply-adds for nothing (with AVX2's 12x8 the upsamplers took 0.67-0.91x their time and
     * the decoders' 8-channel last layers 0.75-1.05x on a Zen 5, one thread, tools/profile.py;
     * those layers 0.54-0.97x on a Zen 4). */
    const int32_t also = isa == PYDNET_ISA_AVX512 ? PYDNET_ISA_AVX2 : isa;
    const pyd_gemm_ukernel *best = NULL;
    size_t best_padded = 0;
    for (int32_t i = 0; i < UKERNEL_COUNT; i++) {
        const pyd_gemm_ukernel *uk = &ukernels[i];
        if (uk->isa != isa && uk->isa != also) {
            continue;
        }
        const size_t padded = ((size_t)out_channels + uk->nr - 1) / uk->nr * uk->nr;
        if (best == NULL || padded < best_padded ||
            (padded == best_padded &&
             (uk->nr > best->nr || (uk->nr == best->nr && uk->isa == isa && best->isa != isa)))) {
            best = uk;
            best_padded = padded;
        }
    }
    return best;
}

const pyd_wino_transforms *pyd_select_winograd(int32_t isa, int32_t m) {
    const pyd_wino_transforms *portable = NULL;
    for (size_t i = 0; i < WINO_COUNT; i++) {
        const pyd_wino_transforms *t = &wino_transforms[i];
        if (t->m != m) {
            continue;
        }
        if (t->isa == isa) {
            return t;
        }
        if (t->isa == PYDNET_ISA_SCALAR) {
            portable = t;
        }
    }
    return portable;
}

const pyd_dot3x3 *pyd_select_dot3x3(int32_t isa) {
    const pyd_dot3x3 *portable = NULL;
    for (size_t i = 0; i < DOT3X3_COUNT; i++) {
        if (dot3x3s[i].isa == isa) {
            return &dot3x3s[i];
        }
        if (dot3x3s[i].isa == PYDNET_ISA_SCALAR) {
            portable = &dot3x3s[i];
        }
    }
    return portable;
}

const pyd_conv_rows *pyd_conv_rows_at(int32_t index) {
    return index >= 0 && index < CONV_ROWS_COUNT ? &conv_rows[index + 1] : NULL;
}

const pyd_conv_rows *pyd_select_conv_rows(const pyd_gemm_ukernel *ukernel, int32_t in_channels,
                                          int32_t stride) {
    for (int32_t i = 0; ukernel != NULL && i < CONV_ROWS_COUNT; i++) {
        const pyd_conv_rows *r = &conv_rows[i + 1];
        if (r->isa == ukernel->isa && r->nr == ukernel->nr && r->in_channels == in_channels &&
            r->stride == stride) {
            return r;
        }
    }
    return NULL;
}
