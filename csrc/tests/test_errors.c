/* test_errors.c: every error path of the public API. Each bad weights file of
 * docs/weights-format.md's table (truncated, oversized, wrong magic or version, wrong checksum,
 * every descriptor field, every tensor-table field, misaligned and hostile offsets, NaN and
 * infinite values) gives its status and a message that names the field; every bad argument of
 * every function gives PYDNET_ERROR_INVALID_ARGUMENT (or UNSUPPORTED) with a message, leaves
 * output handles NULL, and works with a NULL error too. */
#include <math.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../common/crc32.h"
#include "check.h"
#include "kernels.h"
#include "suites.h"
#include "weights_gen.h"

/* A valid file to mutate: 3 levels, upsamplers, odd channel counts; 11.8 KB. */
typedef struct sample {
    uint8_t *data;
    size_t size;
} sample;

/* The test build wraps pydnet_workspace_size (the Makefile's -Wl,--wrap), so that the library's
 * own calls can be shown what a 32-bit target computes for a huge network: 0 for valid
 * arguments, as the workspace's size does not fit a size_t. */
size_t __real_pydnet_workspace_size(const pydnet_model *model, int32_t level, int32_t net_height,
                                    int32_t net_width);
size_t __wrap_pydnet_workspace_size(const pydnet_model *model, int32_t level, int32_t net_height,
                                    int32_t net_width);
static _Atomic int workspace_overflows;

size_t __wrap_pydnet_workspace_size(const pydnet_model *model, int32_t level, int32_t net_height,
                                    int32_t net_width) {
    return atomic_load(&workspace_overflows)
               ? 0
               : __real_pydnet_workspace_size(model, level, net_height, net_width);
}

static sample make_sample(const char *arch) {
    gen_arch a;
    sample s = {NULL, 0};
    if (CHECK(gen_arch_by_name(arch, &a) == 0)) {
        s.data = gen_weights(&a, 3, GEN_LAYOUT_CANONICAL, &s.size);
        CHECK(s.data != NULL);
    }
    return s;
}

/* Loads an image; on failure *model must come back NULL. */
static pydnet_status try_load(const uint8_t *data, size_t size, pydnet_error *error) {
    pydnet_model *model = (pydnet_model *)(uintptr_t)0x1; /* overwritten either way */
    const pydnet_status status = pydnet_load_from_memory(data, size, NULL, &model, error);
    if (status != PYDNET_OK) {
        CHECK_MSG(model == NULL, "a failed load left *model = %p", (void *)model);
    } else {
        pydnet_free(model);
    }
    /* The same without an error struct: same status, no crash. */
    pydnet_model *again = NULL;
    CHECK(pydnet_load_from_memory(data, size, NULL, &again, NULL) == status);
    pydnet_free(again);
    return status;
}

typedef void (*mutator)(uint8_t *file, size_t *size, int arg);

typedef struct file_case {
    const char *what;
    mutator mutate;
    int arg;
    pydnet_status expected;
    const char *keyword;    /* the message names the field */
    int fix_crc;            /* recompute the checksum after mutating */
} file_case;

/* ---- mutators (file has room for size + 4096 bytes) */

static void m_size(uint8_t *f, size_t *size, int arg) {
    (void)f;
    *size = arg >= 0 ? (size_t)arg : *size + (size_t)arg;
}
static void m_append(uint8_t *f, size_t *size, int arg) {
    memset(f + *size, 0, (size_t)arg);
    *size += (size_t)arg;
}
static void m_header_only(uint8_t *f, size_t *size, int arg) {
    (void)arg;
    *size = GEN_HEADER_SIZE;
    gen_put_u64(f + 16, GEN_HEADER_SIZE);
}
static void m_file_size_field(uint8_t *f, size_t *size, int arg) {
    gen_put_u64(f + 16, (uint64_t)((int64_t)*size + arg));
}
static void m_byte(uint8_t *f, size_t *size, int arg) {
    (void)size;
    f[arg] ^= 0x01;
}
static void m_last_byte(uint8_t *f, size_t *size, int arg) {
    (void)arg;
    f[*size - 1] ^= 0x40;
}
static void m_u32(uint8_t *f, size_t *size, int arg) { /* arg: offset * 1000 + small value */
    (void)size;
    gen_put_u32(f + arg / 1000, (uint32_t)(arg % 1000));
}
static void m_version_and_data(uint8_t *f, size_t *size, int arg) {
    gen_put_u32(f + 8, (uint32_t)arg);
    f[*size - 1] ^= 0x40;
}
static void m_u32_big(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u32(f + arg, 0xFFFFFFFFu);
}
static void m_f32(uint8_t *f, size_t *size, int arg) { /* 96 / 100: alpha, scale */
    (void)size;
    const float values[] = {NAN, 1.5f, -0.1f, 0.0f, INFINITY, -1.0f};
    gen_put_f32(f + arg / 10, values[arg % 10]);
}
static void m_tensor_count(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u32(f + 116, (uint32_t)((int)gen_get_u32(f + 116) + arg));
}
static void m_input_size(uint8_t *f, size_t *size, int arg) {
    (void)size;
    const uint32_t values[] = {0, 20, 32768 + 8, 16384 + 8};
    gen_put_u32(f + (arg >= 10 ? 108 : 104), values[arg % 10]);
}

/* Entry `e` (of the sample, index given by arg / 100) field edits. */
static uint8_t *entry(uint8_t *f, int index) { return f + gen_entry_offset(index); }

static void m_name_unknown(uint8_t *f, size_t *size, int arg) {
    (void)size;
    memcpy(entry(f, arg), "pyramid.conv9a.weight", 21);
}
static void m_name_duplicate(uint8_t *f, size_t *size, int arg) {
    (void)size;
    memcpy(entry(f, arg), entry(f, 0), 48);
}
static void m_name_empty(uint8_t *f, size_t *size, int arg) {
    (void)size;
    memset(entry(f, arg), 0, 48);
}
static void m_name_unterminated(uint8_t *f, size_t *size, int arg) {
    (void)size;
    memset(entry(f, arg), 'x', 48);
}
static void m_name_garbage(uint8_t *f, size_t *size, int arg) {
    (void)size;
    entry(f, arg)[47] = 'z';
}
static void m_dtype(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u32(entry(f, arg) + 48, 2);
}
static void m_ndim(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u32(entry(f, arg) + 52, 3);
}
static void m_ndim_zero(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u32(entry(f, arg) + 52, 0);
}
/* A shape the descriptor does not imply, with nbytes consistent with it. */
static void m_shape(uint8_t *f, size_t *size, int arg) {
    (void)size;
    uint8_t *e = entry(f, arg);
    const uint32_t s0 = gen_get_u32(e + 56);
    gen_put_u32(e + 56, s0 - 1);
    uint64_t n = 1;
    for (uint32_t i = 0; i < gen_get_u32(e + 52); i++) {
        n *= gen_get_u32(e + 56 + 4 * i);
    }
    gen_put_u64(e + 80, n * 4);
}
static void m_shape_transposed(uint8_t *f, size_t *size, int arg) {
    (void)size;
    uint8_t *e = entry(f, arg); /* [out, in, 3, 3] -> [in, out, 3, 3]: same nbytes */
    const uint32_t s0 = gen_get_u32(e + 56), s1 = gen_get_u32(e + 60);
    gen_put_u32(e + 56, s1);
    gen_put_u32(e + 60, s0);
}
static void m_shape_tail(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u32(entry(f, arg) + 68, 1); /* shape[3] of a 1-d bias */
}
static void m_nbytes(uint8_t *f, size_t *size, int arg) {
    (void)size;
    uint8_t *e = entry(f, arg);
    gen_put_u64(e + 80, gen_get_u64(e + 80) - 4);
}
static void m_reserved(uint8_t *f, size_t *size, int arg) {
    (void)size;
    entry(f, arg)[95] = 1;
}
static void m_offset_add(uint8_t *f, size_t *size, int arg) { /* arg: index * 1000 + delta */
    (void)size;
    uint8_t *e = entry(f, arg / 1000);
    gen_put_u64(e + 72, gen_get_u64(e + 72) + (uint64_t)(arg % 1000));
}
static void m_offset_set(uint8_t *f, size_t *size, int arg) { /* the last entry's offset */
    const uint32_t count = gen_get_u32(f + 116);
    uint8_t *e = entry(f, (int)count - 1);
    uint64_t offset = 0;
    switch (arg) {
    case 0: offset = (*size + 63) / 64 * 64 + 64; break;            /* past the end */
    case 1: offset = UINT64_MAX - 63; break;                        /* offset + nbytes wraps */
    case 2: offset = (UINT64_MAX / 64) * 64 - 64 * 1024; break;     /* far past the end */
    case 3: offset = 64; break;                                     /* inside the header */
    case 4: offset = 0; break;                                      /* the magic */
    case 5: offset = GEN_HEADER_SIZE + 64; break;                   /* inside the table */
    case 6: offset = gen_get_u64(entry(f, 0) + 72); break;          /* on tensor 0: overlap */
    case 7: /* tensor 0 (216 bytes) at the last 64-byte boundary: it runs past the end */
        e = entry(f, 0);
        offset = (*size - 1) / 64 * 64;
        break;
    default: break;
    }
    gen_put_u64(e + 72, offset);
}
static void m_nbytes_huge(uint8_t *f, size_t *size, int arg) {
    (void)size;
    gen_put_u64(entry(f, arg) + 80, UINT64_MAX - 3);
}
static void m_value(uint8_t *f, size_t *size, int arg) { /* arg: index * 10 + kind */
    (void)size;
    const float values[] = {NAN, INFINITY, -INFINITY};
    uint8_t *e = entry(f, arg / 10);
    const uint64_t offset = gen_get_u64(e + 72), nbytes = gen_get_u64(e + 80);
    gen_put_f32(f + offset + nbytes - 4, values[arg % 10]); /* its last element */
}

static void test_bad_files(void) {
    sample s = make_sample("tiny3");
    if (s.data == NULL) {
        return;
    }
    const int n_entries = (int)gen_get_u32(s.data + 116);
    const int last = n_entries - 1;
    const int up = gen_find_entry(s.data, s.size, "L2.upsampler.weight");
    const int bias = gen_find_entry(s.data, s.size, "L1.estimator.disp6.bias");
    CHECK(up > 0 && bias > 0);
    const file_case cases[] = {
        /* sizes */
        {"empty", m_size, 0, PYDNET_ERROR_TRUNCATED, "header", 0},
        {"127 bytes", m_size, 127, PYDNET_ERROR_TRUNCATED, "header", 0},
        {"cut in half", m_size, (int)s.size / 2, PYDNET_ERROR_TRUNCATED, "bytes", 0},
        {"one byte short", m_size, -1, PYDNET_ERROR_TRUNCATED, "bytes", 0},
        {"header only", m_header_only, 0, PYDNET_ERROR_TRUNCATED, "table", 1},
        {"trailing bytes", m_append, 64, PYDNET_ERROR_BAD_DESCRIPTOR, "bytes", 0},
        {"one trailing byte", m_append, 1, PYDNET_ERROR_BAD_DESCRIPTOR, "bytes", 0},
        {"file_size too small", m_file_size_field, -1, PYDNET_ERROR_BAD_DESCRIPTOR, "bytes", 0},
        {"file_size too large", m_file_size_field, 1, PYDNET_ERROR_TRUNCATED, "bytes", 0},
        /* preamble */
        {"bad magic", m_byte, 0, PYDNET_ERROR_BAD_MAGIC, "magic", 0},
        {"version 2", m_u32, 8 * 1000 + 2, PYDNET_ERROR_BAD_VERSION, "version", 0},
        {"version 0", m_u32, 8 * 1000 + 0, PYDNET_ERROR_BAD_VERSION, "version", 0},
        {"header_size 64", m_u32, 12 * 1000 + 64, PYDNET_ERROR_BAD_DESCRIPTOR, "header_size", 0},
        {"reserved word", m_u32, 28 * 1000 + 1, PYDNET_ERROR_BAD_DESCRIPTOR, "reserved", 0},
        /* checksum */
        {"a weight byte flipped", m_last_byte, 0, PYDNET_ERROR_CHECKSUM, "checksum", 0},
        {"a descriptor byte flipped", m_byte, 40, PYDNET_ERROR_CHECKSUM, "checksum", 0},
        {"a table byte flipped", m_byte, 130, PYDNET_ERROR_CHECKSUM, "checksum", 0},
        {"the stored CRC flipped", m_byte, 24, PYDNET_ERROR_CHECKSUM, "checksum", 0},
        {"bad CRC and bad descriptor: CRC first", m_u32, 32 * 1000 + 0, PYDNET_ERROR_CHECKSUM,
         "checksum", 0},
        {"wrong version before wrong CRC", m_version_and_data, 3, PYDNET_ERROR_BAD_VERSION,
         "version", 0},
        /* descriptor fields */
        {"num_levels 0", m_u32, 32 * 1000 + 0, PYDNET_ERROR_BAD_DESCRIPTOR, "num_levels", 1},
        {"num_levels 9", m_u32, 32 * 1000 + 9, PYDNET_ERROR_BAD_DESCRIPTOR, "num_levels", 1},
        {"num_levels huge", m_u32_big, 32, PYDNET_ERROR_BAD_DESCRIPTOR, "num_levels", 1},
        {"encoder channel 0", m_u32, 40 * 1000 + 0, PYDNET_ERROR_BAD_DESCRIPTOR,
         "encoder_channels", 1},
        {"encoder channel huge", m_u32_big, 36, PYDNET_ERROR_BAD_DESCRIPTOR, "encoder_channels", 1},
        {"encoder channel past num_levels", m_u32, 48 * 1000 + 4, PYDNET_ERROR_BAD_DESCRIPTOR,
         "encoder_channels", 1},
        {"decoder channel 0", m_u32, 76 * 1000 + 0, PYDNET_ERROR_BAD_DESCRIPTOR, "decoder", 1},
        {"decoder channel huge", m_u32_big, 68, PYDNET_ERROR_BAD_DESCRIPTOR, "decoder", 1},
        {"upsampler_channels 0", m_u32, 84 * 1000 + 0, PYDNET_ERROR_BAD_DESCRIPTOR,
         "upsampler_channels", 1},
        {"padding 2", m_u32, 88 * 1000 + 2, PYDNET_ERROR_BAD_DESCRIPTOR, "padding", 1},
        {"resize 2", m_u32, 92 * 1000 + 2, PYDNET_ERROR_BAD_DESCRIPTOR, "resize", 1},
        {"leaky_alpha NaN", m_f32, 960, PYDNET_ERROR_BAD_DESCRIPTOR, "leaky_alpha", 1},
        {"leaky_alpha 1.5", m_f32, 961, PYDNET_ERROR_BAD_DESCRIPTOR, "leaky_alpha", 1},
        {"leaky_alpha negative", m_f32, 962, PYDNET_ERROR_BAD_DESCRIPTOR, "leaky_alpha", 1},
        {"output_scale 0", m_f32, 1003, PYDNET_ERROR_BAD_DESCRIPTOR, "output_scale", 1},
        {"output_scale infinite", m_f32, 1004, PYDNET_ERROR_BAD_DESCRIPTOR, "output_scale", 1},
        {"output_scale NaN", m_f32, 1000, PYDNET_ERROR_BAD_DESCRIPTOR, "output_scale", 1},
        {"output_scale negative", m_f32, 1005, PYDNET_ERROR_BAD_DESCRIPTOR, "output_scale", 1},
        {"input_height 0", m_input_size, 0, PYDNET_ERROR_BAD_DESCRIPTOR, "input size", 1},
        {"input_height not a multiple", m_input_size, 1, PYDNET_ERROR_BAD_DESCRIPTOR,
         "input size", 1},
        {"input_height too large", m_input_size, 2, PYDNET_ERROR_BAD_DESCRIPTOR, "input size", 1},
        {"input_width too large", m_input_size, 13, PYDNET_ERROR_BAD_DESCRIPTOR, "input size", 1},
        {"unknown flags", m_u32, 112 * 1000 + 256, PYDNET_ERROR_BAD_DESCRIPTOR, "flags", 1},
        {"relu and conv heads", m_u32, 112 * 1000 + 6, PYDNET_ERROR_BAD_DESCRIPTOR, "relu head", 1},
        {"output levels > num_levels", m_u32, 112 * 1000 + 0x50, PYDNET_ERROR_BAD_DESCRIPTOR,
         "output levels", 1},
        {"tensor_count + 1", m_tensor_count, 1, PYDNET_ERROR_BAD_DESCRIPTOR, "tensor_count", 1},
        {"tensor_count - 1", m_tensor_count, -1, PYDNET_ERROR_BAD_DESCRIPTOR, "tensor_count", 1},
        {"tensor_count huge", m_u32_big, 116, PYDNET_ERROR_BAD_DESCRIPTOR, "tensor_count", 1},
        {"tensor_table_offset 256", m_u32, 120 * 1000 + 256, PYDNET_ERROR_BAD_DESCRIPTOR,
         "tensor_table_offset", 1},
        /* tensor table entries */
        {"unknown name", m_name_unknown, 0, PYDNET_ERROR_BAD_TENSOR, "name", 1},
        {"repeated name", m_name_duplicate, 2, PYDNET_ERROR_BAD_TENSOR, "twice", 1},
        {"empty name", m_name_empty, 1, PYDNET_ERROR_BAD_TENSOR, "name", 1},
        {"unterminated name", m_name_unterminated, last, PYDNET_ERROR_BAD_TENSOR, "name", 1},
        {"garbage after the name's NUL", m_name_garbage, 3, PYDNET_ERROR_BAD_TENSOR, "name", 1},
        {"dtype 2", m_dtype, 0, PYDNET_ERROR_BAD_TENSOR, "dtype", 1},
        {"ndim 3 for a 4-d weight", m_ndim, 0, PYDNET_ERROR_BAD_TENSOR, "shape", 1},
        {"ndim 0", m_ndim_zero, 1, PYDNET_ERROR_BAD_TENSOR, "shape", 1},
        {"shape mismatch (nbytes consistent)", m_shape, 4, PYDNET_ERROR_BAD_TENSOR, "shape", 1},
        {"transposed shape", m_shape_transposed, 4, PYDNET_ERROR_BAD_TENSOR, "shape", 1},
        {"upsampler shape mismatch", m_shape, up, PYDNET_ERROR_BAD_TENSOR, "shape", 1},
        {"nonzero shape past ndim", m_shape_tail, 1, PYDNET_ERROR_BAD_TENSOR, "shape", 1},
        {"nbytes mismatch", m_nbytes, 0, PYDNET_ERROR_BAD_TENSOR, "nbytes", 1},
        {"nbytes huge", m_nbytes_huge, 5, PYDNET_ERROR_BAD_TENSOR, "nbytes", 1},
        {"reserved bytes", m_reserved, 2, PYDNET_ERROR_BAD_TENSOR, "reserved", 1},
        /* offsets */
        {"misaligned offset (+4)", m_offset_add, 0 * 1000 + 4, PYDNET_ERROR_BAD_TENSOR,
         "misaligned", 1},
        {"misaligned offset (+1)", m_offset_add, last * 1000 + 1, PYDNET_ERROR_BAD_TENSOR,
         "misaligned", 1},
        {"offset past the end", m_offset_set, 0, PYDNET_ERROR_BAD_TENSOR, "outside", 1},
        {"offset + nbytes overflows 2^64", m_offset_set, 1, PYDNET_ERROR_BAD_TENSOR, "offset", 1},
        {"offset near 2^64", m_offset_set, 2, PYDNET_ERROR_BAD_TENSOR, "outside", 1},
        {"offset inside the header", m_offset_set, 3, PYDNET_ERROR_BAD_TENSOR, "outside", 1},
        {"offset 0 (the magic)", m_offset_set, 4, PYDNET_ERROR_BAD_TENSOR, "outside", 1},
        {"offset inside the table", m_offset_set, 5, PYDNET_ERROR_BAD_TENSOR, "outside", 1},
        {"overlapping tensors", m_offset_set, 6, PYDNET_ERROR_BAD_TENSOR, "overlap", 1},
        {"data running past the end", m_offset_set, 7, PYDNET_ERROR_BAD_TENSOR, "outside", 1},
        /* values */
        {"a NaN weight", m_value, 0 * 10 + 0, PYDNET_ERROR_BAD_VALUE, "NaN", 1},
        {"an infinite weight", m_value, 4 * 10 + 1, PYDNET_ERROR_BAD_VALUE, "infinite", 1},
        {"a -infinite upsampler weight", m_value, up * 10 + 2, PYDNET_ERROR_BAD_VALUE,
         "infinite", 1},
        {"a NaN bias", m_value, bias * 10 + 0, PYDNET_ERROR_BAD_VALUE, "NaN", 1},
        {"a NaN in the last tensor", m_value, last * 10 + 0, PYDNET_ERROR_BAD_VALUE, "NaN", 1},
    };
    uint8_t *copy = xmalloc(s.size + 4096);
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        const file_case *c = &cases[i];
        memcpy(copy, s.data, s.size);
        size_t size = s.size;
        c->mutate(copy, &size, c->arg);
        if (c->fix_crc) {
            gen_fix_checksum(copy, size);
        }
        pydnet_error error;
        memset(&error, 0x55, sizeof error); /* the message must be written, NUL included */
        const pydnet_status status = try_load(copy, size, &error);
        if (!check_status_impl(status, &error, c->expected, c->keyword, c->what, __FILE__,
                               __LINE__)) {
            fprintf(stderr, "      (case '%s')\n", c->what);
        }
    }
    /* The unmutated sample loads, in every layout. */
    for (int layout = 0; layout < 3; layout++) {
        gen_arch a;
        gen_arch_by_name("tiny3", &a);
        size_t size = 0;
        uint8_t *file = gen_weights(&a, 3, layout, &size);
        pydnet_error error;
        CHECK_OK(try_load(file, size, &error), &error);
        free(file);
    }
    /* Flipping any single byte of a valid file never loads (all are covered by the CRC or the
     * magic) and never crashes. */
    int loaded = 0;
    for (size_t at = 0; at < s.size; at += 7) {
        memcpy(copy, s.data, s.size);
        copy[at] ^= 0x80;
        pydnet_error error;
        loaded += try_load(copy, s.size, &error) == PYDNET_OK;
    }
    CHECK_MSG(loaded == 0, "%d single-byte corruptions loaded", loaded);
    free(copy);
    free(s.data);
}

static void test_io_errors(void) {
    pydnet_model *model = (pydnet_model *)(uintptr_t)0x1;
    pydnet_error error;
    CHECK_STATUS(pydnet_load_from_file("/nonexistent/weights.bin", NULL, &model, &error), &error,
                 PYDNET_ERROR_IO, "cannot open");
    CHECK(strstr(error.message, "no such file") != NULL); /* the cause, not only the failure */
    CHECK(model == NULL);
    CHECK_STATUS(pydnet_load_from_file(test_data_dir(), NULL, &model, &error), &error,
                 PYDNET_ERROR_IO, "not a regular file");
    CHECK(model == NULL);
    /* A device reads as empty (/dev/null) or endless (/dev/zero): neither is a weights file. */
    CHECK_STATUS(pydnet_load_from_file("/dev/zero", NULL, &model, &error), &error,
                 PYDNET_ERROR_IO, "not a regular file");
    CHECK_STATUS(pydnet_load_from_file("/dev/null", NULL, &model, &error), &error,
                 PYDNET_ERROR_IO, "not a regular file");
    CHECK(model == NULL);
    CHECK_STATUS(pydnet_load_from_file(NULL, NULL, &model, &error), &error,
                 PYDNET_ERROR_INVALID_ARGUMENT, "path");
    CHECK_STATUS(pydnet_load_from_file("x", NULL, NULL, &error), &error,
                 PYDNET_ERROR_INVALID_ARGUMENT, "model");
    CHECK(pydnet_load_from_file("/nonexistent/weights.bin", NULL, &model, NULL) == PYDNET_ERROR_IO);
    /* A file that is there but is not weights: golden.bin. */
    char path[1024];
    snprintf(path, sizeof path, "%s/golden.bin", test_data_dir());
    CHECK_STATUS(pydnet_load_from_file(path, NULL, &model, &error), &error, PYDNET_ERROR_BAD_MAGIC,
                 "magic");
    CHECK(model == NULL);
}

/* ------------------------------------------------------------------ arguments */

static pydnet_model *load_arch(const char *name, int32_t threads, const char *plan) {
    gen_arch a;
    gen_arch_by_name(name, &a);
    size_t size = 0;
    uint8_t *file = gen_weights(&a, 1, GEN_LAYOUT_CANONICAL, &size);
    pydnet_options options;
    pydnet_options_init(&options);
    options.threads = threads;
    options.plan = plan;
    pydnet_model *model = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_load_from_memory(file, size, &options, &model, &error), &error);
    free(file);
    return model;
}

static pydnet_model *load_small(int32_t threads) { return load_arch("small", threads, NULL); }

static void test_load_arguments(void) {
    sample s = make_sample("tiny1");
    if (s.data == NULL) {
        return;
    }
    pydnet_model *model = (pydnet_model *)(uintptr_t)0x1;
    pydnet_error error;
    CHECK_STATUS(pydnet_load_from_memory(NULL, s.size, NULL, &model, &error), &error,
                 PYDNET_ERROR_INVALID_ARGUMENT, "data");
    CHECK(model == NULL);
    CHECK_STATUS(pydnet_load_from_memory(s.data, s.size, NULL, NULL, &error), &error,
                 PYDNET_ERROR_INVALID_ARGUMENT, "model");
    pydnet_options options;
    const int32_t bad_threads[] = {-1, 1025, INT32_MIN};
    for (size_t i = 0; i < 3; i++) {
        pydnet_options_init(&options);
        options.threads = bad_threads[i];
        model = (pydnet_model *)(uintptr_t)0x1;
        CHECK_STATUS(pydnet_load_from_memory(s.data, s.size, &options, &model, &error), &error,
                     PYDNET_ERROR_INVALID_ARGUMENT, "threads");
        CHECK(model == NULL);
    }
    const int32_t bad_isas[] = {-1, 5, 99};
    for (size_t i = 0; i < 3; i++) {
        pydnet_options_init(&options);
        options.isa = bad_isas[i];
        CHECK_STATUS(pydnet_load_from_memory(s.data, s.size, &options, &model, &error), &error,
                     PYDNET_ERROR_INVALID_ARGUMENT, "isa");
        CHECK(model == NULL);
    }
    const int32_t bad_convs[] = {-1, 6, 1000};
    for (size_t i = 0; i < 3; i++) {
        pydnet_options_init(&options);
        options.conv = bad_convs[i];
        CHECK_STATUS(pydnet_load_from_memory(s.data, s.size, &options, &model, &error), &error,
                     PYDNET_ERROR_INVALID_ARGUMENT, "conv");
        CHECK(model == NULL);
    }
    /* An ISA this CPU or build cannot run: valid, but unsupported. */
    for (int32_t isa = PYDNET_ISA_SCALAR; isa <= PYDNET_ISA_NEON; isa++) {
        int in_build = 0;
        for (int32_t u = 0; u < pyd_gemm_ukernel_count(); u++) {
            in_build |= pyd_gemm_ukernel_isa(u) == isa;
        }
        pydnet_options_init(&options);
        options.isa = isa;
        const pydnet_status st = pydnet_load_from_memory(s.data, s.size, &options, &model, &error);
        if (in_build && pyd_isa_supported(isa)) {
            CHECK_STATUS(st, &error, PYDNET_OK, NULL);
            CHECK(pydnet_get_isa(model) == isa);
            pydnet_free(model);
        } else {
            CHECK_STATUS(st, &error, PYDNET_ERROR_UNSUPPORTED, pydnet_isa_name(isa));
            CHECK(model == NULL);
        }
    }
    /* Defaults. */
    pydnet_options_init(&options);
    CHECK(options.threads == 0 && options.isa == PYDNET_ISA_AUTO &&
          options.conv == PYDNET_CONV_AUTO);
    pydnet_options_init(NULL);
    CHECK_OK(pydnet_load_from_memory(s.data, s.size, NULL, &model, &error), &error);
    CHECK(pydnet_get_threads(model) >= 1);
    CHECK(pydnet_get_isa(model) >= PYDNET_ISA_SCALAR && pydnet_get_isa(model) <= PYDNET_ISA_NEON);
    pydnet_free(model);
    free(s.data);
}

/* Plans: every malformed one is refused with a message and no model; a plan from
 * pydnet_get_plan or pydnet_measure_plan loads and round-trips. */
static void test_plans(void) {
    sample s = make_sample("tiny1");
    if (s.data == NULL) {
        return;
    }
    static const struct {
        const char *plan, *keyword;
    } bad[] = {
        {"pyramid.conv1b", "name=algorithm"},
        {"=im2col", "name=algorithm"},
        {",", "name=algorithm"},
        {"pyramid.conv1b=", "im2col, winograd2, winograd4 or winograd6"},
        {"pyramid.conv1b=winograd5", "im2col, winograd2, winograd4 or winograd6"},
        {"pyramid.conv9b=im2col", "no 3x3 convolution layer"},
        {"pyramid.conv1a=winograd6", "stride-2"},
        {"pyramid.conv1b=im2col,pyramid.conv1b=winograd4", "twice"},
        {"pyramid.conv1b=im2col,", "comma"},
    };
    pydnet_options options;
    pydnet_error error;
    pydnet_model *model = NULL;
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        pydnet_options_init(&options);
        options.plan = bad[i].plan;
        model = (pydnet_model *)(uintptr_t)0x1;
        CHECK_STATUS(pydnet_load_from_memory(s.data, s.size, &options, &model, &error), &error,
                     PYDNET_ERROR_INVALID_ARGUMENT, bad[i].keyword);
        CHECK(model == NULL);
    }
    /* Unterminated within PYDNET_PLAN_SIZE: refused without reading past it. */
    char *endless = malloc(PYDNET_PLAN_SIZE);
    if (CHECK(endless != NULL)) {
        memset(endless, 'a', PYDNET_PLAN_SIZE);
        pydnet_options_init(&options);
        options.plan = endless;
        CHECK_STATUS(pydnet_load_from_memory(s.data, s.size, &options, &model, &error), &error,
                     PYDNET_ERROR_INVALID_ARGUMENT, "longer than");
        free(endless);
    }
    /* Measured, then loaded and read back. */
    char plan[PYDNET_PLAN_SIZE], back[PYDNET_PLAN_SIZE];
    pydnet_options_init(&options);
    options.threads = 2;
    CHECK_STATUS(pydnet_measure_plan(s.data, s.size, &options, 0, 0, 0, plan, sizeof plan,
                                     &error),
                 &error, PYDNET_ERROR_INVALID_ARGUMENT, "rounds");
    CHECK_STATUS(pydnet_measure_plan(s.data, s.size, &options, 0, 0, 1, plan, 16, &error),
                 &error, PYDNET_ERROR_INVALID_ARGUMENT, "PYDNET_PLAN_SIZE");
    CHECK_STATUS(pydnet_measure_plan(s.data, s.size / 2, &options, 0, 0, 1, plan, sizeof plan,
                                     &error),
                 &error, PYDNET_ERROR_TRUNCATED, NULL);
    CHECK(plan[0] == '\0');
    CHECK_OK(pydnet_measure_plan(s.data, s.size, &options, 0, 0, 1, plan, sizeof plan, &error),
             &error);
    CHECK_MSG(strstr(plan, "pyramid.conv1b=") != NULL && strstr(plan, "conv1a") == NULL,
              "measured plan '%s'", plan);
    options.plan = plan;
    CHECK_OK(pydnet_load_from_memory(s.data, s.size, &options, &model, &error), &error);
    if (model != NULL) {
        const size_t length = pydnet_get_plan(model, back, sizeof back);
        CHECK(length == strlen(back) && length > strlen(plan));
        /* every measured entry is in the model's plan, which also lists the stride-2 layers */
        char copy[PYDNET_PLAN_SIZE];
        snprintf(copy, sizeof copy, "%s", plan);
        for (char *entry = strtok(copy, ","); entry != NULL; entry = strtok(NULL, ",")) {
            CHECK_MSG(strstr(back, entry) != NULL, "'%s' not in '%s'", entry, back);
        }
        CHECK(pydnet_get_plan(model, NULL, 0) == length);
        char tiny[4] = "xyz";
        CHECK(pydnet_get_plan(model, tiny, sizeof tiny) == length && strlen(tiny) == 3);
        pydnet_free(model);
    }
    CHECK(pydnet_get_plan(NULL, back, sizeof back) == 0 && back[0] == '\0');
    free(s.data);
}

static void test_small_functions(void) {
    const pydnet_status all[] = {
        PYDNET_OK, PYDNET_ERROR_INVALID_ARGUMENT, PYDNET_ERROR_UNSUPPORTED,
        PYDNET_ERROR_OUT_OF_MEMORY, PYDNET_ERROR_IO, PYDNET_ERROR_BAD_MAGIC,
        PYDNET_ERROR_BAD_VERSION, PYDNET_ERROR_TRUNCATED, PYDNET_ERROR_CHECKSUM,
        PYDNET_ERROR_BAD_DESCRIPTOR, PYDNET_ERROR_BAD_TENSOR, PYDNET_ERROR_BAD_VALUE,
    };
    const size_t n = sizeof all / sizeof all[0];
    for (size_t i = 0; i < n; i++) {
        const char *s = pydnet_status_string(all[i]);
        CHECK(s != NULL && strncmp(s, "PYDNET_", 7) == 0);
        CHECK_MSG((int)all[i] == (int)i, "status values are 0..%zu in order", n - 1);
        for (size_t j = 0; j < i; j++) {
            CHECK(strcmp(s, pydnet_status_string(all[j])) != 0);
        }
    }
    CHECK(strcmp(pydnet_status_string(PYDNET_OK), "PYDNET_OK") == 0);
    CHECK(strcmp(pydnet_status_string(PYDNET_ERROR_CHECKSUM), "PYDNET_ERROR_CHECKSUM") == 0);
    CHECK(strcmp(pydnet_status_string((pydnet_status)99), "PYDNET_ERROR_UNKNOWN") == 0);
    CHECK(strcmp(pydnet_isa_name(PYDNET_ISA_AUTO), "auto") == 0);
    CHECK(strcmp(pydnet_isa_name(PYDNET_ISA_SCALAR), "scalar") == 0);
    CHECK(strcmp(pydnet_isa_name(PYDNET_ISA_AVX2), "avx2") == 0);
    CHECK(strcmp(pydnet_isa_name(PYDNET_ISA_AVX512), "avx512") == 0);
    CHECK(strcmp(pydnet_isa_name(PYDNET_ISA_NEON), "neon") == 0);
    CHECK(strcmp(pydnet_isa_name(42), "unknown") == 0);
    /* The one CRC-32 of the parser, the tests' writer and the fuzz target: the check value of the
     * CRC catalogue's CRC-32/ISO-HDLC, and zlib's value of the empty string. */
    CHECK(pyd_crc32((const uint8_t *)"123456789", 9) == 0xCBF43926u);
    CHECK(pyd_crc32((const uint8_t *)"", 0) == 0u);
    pydnet_info info;
    CHECK(pydnet_get_info(NULL, &info) == PYDNET_ERROR_INVALID_ARGUMENT);
    pydnet_model *model = load_small(1);
    CHECK(pydnet_get_info(model, NULL) == PYDNET_ERROR_INVALID_ARGUMENT);
    CHECK(pydnet_get_threads(NULL) == 0);
    CHECK(pydnet_get_isa(NULL) == 0);
    CHECK(pydnet_get_conv(NULL) == 0);
    CHECK(pydnet_weights_size(NULL) == 0);
    pydnet_free(NULL);
    pydnet_workspace_free(NULL);
    pydnet_workspace *ws = (pydnet_workspace *)(uintptr_t)0x1;
    pydnet_error error;
    CHECK_STATUS(pydnet_workspace_create(NULL, &ws, &error), &error, PYDNET_ERROR_INVALID_ARGUMENT,
                 "model");
    CHECK(ws == NULL);
    CHECK_STATUS(pydnet_workspace_create(model, NULL, &error), &error,
                 PYDNET_ERROR_INVALID_ARGUMENT, "workspace");
    CHECK(pydnet_workspace_create(NULL, &ws, NULL) == PYDNET_ERROR_INVALID_ARGUMENT);
    pydnet_free(model);
}

static void test_infer_arguments(void) {
    pydnet_model *model = load_small(2), *other = load_small(1);
    if (model == NULL || other == NULL) {
        pydnet_free(model);
        pydnet_free(other);
        return;
    }
    const int32_t h = 64, w = 128;
    float *image = xmalloc((size_t)h * w * 3 * sizeof(float));
    for (size_t i = 0; i < (size_t)h * w * 3; i++) {
        image[i] = 0.5f;
    }
    float *out = xmalloc((size_t)h * w * sizeof(float));
    pydnet_workspace *ws = NULL, *other_ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    CHECK_OK(pydnet_workspace_create(other, &other_ws, &error), &error);
    const pydnet_status E = PYDNET_ERROR_INVALID_ARGUMENT;
#define INFER(m, wsp, img, hh, ww, lvl, o, oh, ow)                                                \
    pydnet_infer((m), (wsp), (img), (hh), (ww), (lvl), (o), (oh), (ow), &error)
    CHECK_STATUS(INFER(NULL, ws, image, h, w, 1, out, h, w), &error, E, "NULL");
    CHECK_STATUS(INFER(model, NULL, image, h, w, 1, out, h, w), &error, E, "NULL");
    CHECK_STATUS(INFER(model, ws, NULL, h, w, 1, out, h, w), &error, E, "NULL");
    CHECK_STATUS(INFER(model, ws, image, h, w, 1, NULL, h, w), &error, E, "NULL");
    CHECK_STATUS(INFER(model, other_ws, image, h, w, 1, out, h, w), &error, E, "another model");
    CHECK_STATUS(INFER(model, ws, image, h, w, 0, out, h, w), &error, E, "level");
    CHECK_STATUS(INFER(model, ws, image, h, w, 5, out, h, w), &error, E, "level");
    CHECK_STATUS(INFER(model, ws, image, h, w, -1, out, h, w), &error, E, "level");
    CHECK_STATUS(INFER(model, ws, image, 0, w, 1, out, h, w), &error, E, "size");
    CHECK_STATUS(INFER(model, ws, image, h, -16, 1, out, h, w), &error, E, "size");
    CHECK_STATUS(INFER(model, ws, image, 56, w, 1, out, h, w), &error, E, "multiples of 16");
    CHECK_STATUS(INFER(model, ws, image, h, 16384 + 16, 1, out, h, w), &error, E, "size");
    CHECK_STATUS(INFER(model, ws, image, h, w, 1, out, 0, w), &error, E, "output");
    CHECK_STATUS(INFER(model, ws, image, h, w, 1, out, h, -1), &error, E, "output");
    CHECK_STATUS(INFER(model, ws, image, h, w, 1, out, 100000, 1), &error, E, "output");
    image[1234] = NAN;
    CHECK_STATUS(INFER(model, ws, image, h, w, 1, out, h, w), &error, E, "NaN");
    image[1234] = INFINITY;
    CHECK_STATUS(INFER(model, ws, image, h, w, 1, out, h, w), &error, E, "infinite");
    image[1234] = 0.5f;
    CHECK_OK(INFER(model, ws, image, h, w, 1, out, h, w), &error);
    CHECK(pydnet_infer(model, ws, image, h, w, 0, out, h, w, NULL) == E);
#undef INFER
    CHECK_STATUS(pydnet_infer_with_hook(model, ws, image, h, w, 9, out, h, w, NULL, NULL, &error),
                 &error, E, "level");
    CHECK_OK(pydnet_infer_with_hook(model, ws, image, h, w, 2, out, h, w, NULL, NULL, &error),
             &error);

    /* pydnet_profile */
    pydnet_layer_profile rows[4];
    int32_t count = 0;
    double total = 0;
    CHECK_STATUS(pydnet_profile(model, ws, image, h, w, 1, 1, NULL, 4, &count, &total, &error),
                 &error, E, "rows");
    CHECK_STATUS(pydnet_profile(model, ws, image, h, w, 1, 0, rows, 4, &count, &total, &error),
                 &error, E, "repeats");
    CHECK_STATUS(pydnet_profile(model, ws, image, h, w, 1, 1, rows, -1, &count, &total, &error),
                 &error, E, "max_rows");
    CHECK_STATUS(pydnet_profile(model, ws, image, h, w, 7, 1, rows, 4, &count, &total, &error),
                 &error, E, "level");
    CHECK_STATUS(pydnet_profile(NULL, ws, image, h, w, 1, 1, rows, 4, &count, &total, &error),
                 &error, E, NULL);
    /* A table shorter than the layers: the first rows, and the full count. */
    CHECK_OK(pydnet_profile(model, ws, image, h, w, 1, 1, rows, 4, &count, &total, &error), &error);
    CHECK(count > 4);

    /* pydnet_resize_image */
    float dst[16];
    CHECK_STATUS(pydnet_resize_image(NULL, 2, 2, 1, dst, 4, 4, 0, 1, &error), &error, E, "NULL");
    CHECK_STATUS(pydnet_resize_image(image, 2, 2, 1, NULL, 4, 4, 0, 1, &error), &error, E, "NULL");
    CHECK_STATUS(pydnet_resize_image(image, 0, 2, 1, dst, 4, 4, 0, 1, &error), &error, E, "sizes");
    CHECK_STATUS(pydnet_resize_image(image, 2, 2, 1, dst, 4, -4, 0, 1, &error), &error, E, "sizes");
    CHECK_STATUS(pydnet_resize_image(image, 2, 2, 0, dst, 4, 4, 0, 1, &error), &error, E,
                 "channels");
    CHECK_STATUS(pydnet_resize_image(image, 2, 2, 1, dst, 4, 4, 2, 1, &error), &error, E, "mode");
    CHECK_STATUS(pydnet_resize_image(image, 2, 2, 1, dst, 4, 4, 0, -1, &error), &error, E,
                 "threads");
    CHECK_OK(pydnet_resize_image(image, 2, 2, 1, dst, 4, 4, 1, 0, &error), &error);

    pydnet_workspace_free(ws);
    pydnet_workspace_free(other_ws);
    pydnet_free(model);
    pydnet_free(other);
    free(image);
    free(out);
}

static void test_frame_arguments(void) {
    pydnet_model *model = load_small(2), *other = load_small(1);
    if (model == NULL || other == NULL) {
        pydnet_free(model);
        pydnet_free(other);
        return;
    }
    const int32_t h = 48, w = 72;
    uint8_t *rgb = xmalloc((size_t)h * w * 3);
    gen_image_u8(h, w, 1, rgb);
    float *f32 = xmalloc((size_t)h * w * 3 * sizeof(float));
    for (size_t i = 0; i < (size_t)h * w * 3; i++) {
        f32[i] = (float)rgb[i] / 255.0f;
    }
    float *out = xmalloc((size_t)h * w * sizeof(float));
    pydnet_workspace *ws = NULL, *other_ws = NULL;
    pydnet_error error;
    CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error);
    CHECK_OK(pydnet_workspace_create(other, &other_ws, &error), &error);
    const pydnet_status E = PYDNET_ERROR_INVALID_ARGUMENT;
    const pydnet_frame good = {rgb, h, w, 0, PYDNET_FORMAT_RGB_U8};
    pydnet_frame f;
    const size_t need = pydnet_workspace_size(model, 1, 0, 0);
    CHECK(need > 0);
    uint8_t *buffer = xmalloc(need);

    /* Each bad frame, through both entry points. */
    struct {
        const char *what;
        pydnet_frame frame;
        const char *keyword;
    } bad[] = {
        {"NULL data", {NULL, h, w, 0, PYDNET_FORMAT_RGB_U8}, "NULL"},
        {"height 0", {rgb, 0, w, 0, PYDNET_FORMAT_RGB_U8}, "frame"},
        {"negative width", {rgb, h, -3, 0, PYDNET_FORMAT_RGB_U8}, "frame"},
        {"format 3", {rgb, h, w, 0, 3}, "format"},
        {"format -1", {rgb, h, w, 0, -1}, "format"},
        {"row stride too small", {rgb, h, w, (int64_t)w * 3 - 1, PYDNET_FORMAT_RGB_U8}, "stride"},
        {"negative row stride", {rgb, h, w, -(int64_t)w * 3, PYDNET_FORMAT_RGB_U8}, "stride"},
        {"f32 row stride too small", {f32, h, w, (int64_t)w * 12 - 4, PYDNET_FORMAT_RGB_F32},
         "stride"},
        /* rows past the address space: they were read at random (a segfault) */
        {"row stride 2^62", {rgb, h, w, INT64_C(1) << 62, PYDNET_FORMAT_RGB_U8}, "address space"},
        {"f32 row stride 2^63 - 4", {f32, h, w, INT64_MAX - 3, PYDNET_FORMAT_RGB_F32},
         "address space"},
    };
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        f = bad[i].frame;
        if (!CHECK_STATUS(pydnet_infer_frame(model, ws, &f, 0, 0, 1, out, h, w, &error), &error, E,
                          bad[i].keyword) ||
            !CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, &f, 0, 0, 1, out, h, w,
                                                       &error),
                          &error, E, bad[i].keyword)) {
            fprintf(stderr, "      (frame case '%s')\n", bad[i].what);
        }
    }
    /* NaN in a float frame: resized (another size) and read in place (the network size). */
    f32[100] = NAN;
    f = (pydnet_frame){f32, h, w, 0, PYDNET_FORMAT_RGB_F32};
    CHECK_STATUS(pydnet_infer_frame(model, ws, &f, 0, 0, 1, out, h, w, &error), &error, E, "NaN");
    f32[100] = 0.5f;
    CHECK_OK(pydnet_infer_frame(model, ws, &f, 0, 0, 1, out, h, w, &error), &error);
    float *nominal = xmalloc((size_t)64 * 128 * 3 * sizeof(float));
    for (size_t i = 0; i < (size_t)64 * 128 * 3; i++) {
        nominal[i] = 0.25f;
    }
    nominal[64 * 128 * 3 - 1] = INFINITY;
    f = (pydnet_frame){nominal, 64, 128, 0, PYDNET_FORMAT_RGB_F32};
    CHECK_STATUS(pydnet_infer_frame(model, ws, &f, 64, 128, 1, out, h, w, &error), &error, E,
                 "infinite");
    nominal[64 * 128 * 3 - 1] = 0.25f;
    CHECK_OK(pydnet_infer_frame(model, ws, &f, 64, 128, 1, out, h, w, &error), &error);
    free(nominal);

    /* The other arguments. */
    CHECK_STATUS(pydnet_infer_frame(NULL, ws, &good, 0, 0, 1, out, h, w, &error), &error, E, NULL);
    CHECK_STATUS(pydnet_infer_frame(model, NULL, &good, 0, 0, 1, out, h, w, &error), &error, E,
                 NULL);
    CHECK_STATUS(pydnet_infer_frame(model, ws, NULL, 0, 0, 1, out, h, w, &error), &error, E,
                 "frame");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, 0, 0, 1, NULL, h, w, &error), &error, E,
                 NULL);
    CHECK_STATUS(pydnet_infer_frame(model, other_ws, &good, 0, 0, 1, out, h, w, &error), &error, E,
                 "another model");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, 0, 0, 0, out, h, w, &error), &error, E,
                 "level");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, 0, 0, 5, out, h, w, &error), &error, E,
                 "level");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, 40, 72, 1, out, h, w, &error), &error, E,
                 "size");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, 0, 128, 1, out, h, w, &error), &error, E,
                 "size");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, -64, 128, 1, out, h, w, &error), &error, E,
                 "size");
    CHECK_STATUS(pydnet_infer_frame(model, ws, &good, 0, 0, 1, out, 0, w, &error), &error, E,
                 "output");
    CHECK(pydnet_infer_frame(model, ws, NULL, 0, 0, 1, out, h, w, NULL) == E);
    CHECK_OK(pydnet_infer_frame(model, ws, &good, 0, 0, 1, out, h, w, &error), &error);

    /* pydnet_workspace_size: 0 for anything invalid. */
    CHECK(pydnet_workspace_size(NULL, 1, 0, 0) == 0);
    CHECK(pydnet_workspace_size(model, 0, 0, 0) == 0);
    CHECK(pydnet_workspace_size(model, 5, 0, 0) == 0);
    CHECK(pydnet_workspace_size(model, 1, 40, 64) == 0);
    CHECK(pydnet_workspace_size(model, 1, 0, 64) == 0);
    CHECK(pydnet_workspace_size(model, 1, -64, 64) == 0);
    CHECK(pydnet_workspace_size(model, 1, 16384 + 16, 64) == 0);
    CHECK(pydnet_workspace_size(model, 4, 16, 16) > 0);

    /* pydnet_infer_frame_in_buffer: the buffer. */
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, NULL, need, &good, 0, 0, 1, out, h, w, &error),
                 &error, E, "buffer");
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, 0, &good, 0, 0, 1, out, h, w, &error),
                 &error, E, "buffer");
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need - 1, &good, 0, 0, 1, out, h, w,
                                              &error),
                 &error, E, "buffer");
    /* A buffer sized for level 3 is too small for level 1. */
    const size_t need3 = pydnet_workspace_size(model, 3, 0, 0);
    CHECK(need3 < need);
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need3, &good, 0, 0, 1, out, h, w,
                                              &error),
                 &error, E, "buffer");
    CHECK_OK(pydnet_infer_frame_in_buffer(model, buffer, need3, &good, 0, 0, 3, out, h, w, &error),
             &error);
    CHECK_STATUS(pydnet_infer_frame_in_buffer(NULL, buffer, need, &good, 0, 0, 1, out, h, w,
                                              &error),
                 &error, E, NULL);
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, NULL, 0, 0, 1, out, h, w,
                                              &error),
                 &error, E, "frame");
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, &good, 0, 0, 9, out, h, w,
                                              &error),
                 &error, E, "level");
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, &good, 24, 0, 1, out, h, w,
                                              &error),
                 &error, E, "size");
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, &good, 0, 0, 1, NULL, h, w,
                                              &error),
                 &error, E, NULL);
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, &good, 0, 0, 1, out, h, 0,
                                              &error),
                 &error, E, "output");
    CHECK(pydnet_infer_frame_in_buffer(model, buffer, 1, &good, 0, 0, 1, out, h, w, NULL) == E);
    /* A buffer sized for this model may be too small for a wider one: the size is per model. */
    CHECK_OK(pydnet_infer_frame_in_buffer(model, buffer, need, &good, 0, 0, 1, out, h, w, &error),
             &error);
    /* Valid arguments whose workspace a size_t cannot count: an error, not PYDNET_OK without a
     * pass (the disparity untouched). */
    atomic_store(&workspace_overflows, 1);
    out[0] = -1.0f;
    CHECK_STATUS(pydnet_infer_frame_in_buffer(model, buffer, need, &good, 0, 0, 1, out, h, w,
                                              &error),
                 &error, PYDNET_ERROR_OUT_OF_MEMORY, "address space");
    atomic_store(&workspace_overflows, 0);

    free(buffer);
    pydnet_workspace_free(ws);
    pydnet_workspace_free(other_ws);
    pydnet_free(model);
    pydnet_free(other);
    free(rgb);
    free(f32);
    free(out);
}


/* Whether `error` is the refusal of a frame with a value that is not finite in row `row`, and
 * `out` (n floats) still holds the sentinel it was filled with. */
static int refused_at(pydnet_status status, const pydnet_error *error, int32_t row,
                      const float *out, size_t n, float sentinel) {
    char want[64];
    snprintf(want, sizeof want, "NaN or infinite value in row %d", (int)row);
    const size_t len = strlen(error->message), wlen = strlen(want);
    int untouched = 1;
    for (size_t i = 0; i < n; i++) {
        untouched &= out[i] == sentinel;
    }
    return status == PYDNET_ERROR_INVALID_ARGUMENT && len >= wlen &&
           strcmp(error->message + len - wlen, want) == 0 && untouched;
}

/* A NaN or an infinity anywhere in a float frame at the network size (read in place) is refused
 * naming its row, with the disparity left as it was: corners, edges and the middle, every
 * channel, every level with an output, both padding conventions, one and two threads, the first
 * encoder level run layer by layer and band-fused (a plan), through a workspace and a caller's
 * buffer. After it, the same frame with the value restored infers as a fresh workspace does; one
 * in a row stride's padding, which no layer reads, is no error. */
static void test_nonfinite_frames(void) {
    const int32_t h = 64, w = 128;
    const size_t n = (size_t)h * w * 3, pixels = (size_t)h * w;
    const char *archs[] = {"small", "small_tf", "small_conv"};
    const char *plans[] = {NULL, "pyramid.conv1=rows4"};
    const float bad[] = {NAN, INFINITY, -INFINITY};
    const int32_t where[][3] = {{0, 0, 0},      {0, w - 1, 2},  {h - 1, 0, 1},  {h - 1, w - 1, 2},
                                {0, w / 2, 1},  {h / 2, 0, 0},  {h / 2, w - 1, 2}, {h - 1, 61, 1},
                                {h / 2, 77, 1}, {1, 1, 2},      {h - 2, w - 2, 0}, {13, 100, 1},
                                {37, 3, 2},     {50, 126, 0}};
    const size_t count = sizeof where / sizeof where[0];
    float *image = xmalloc(n * sizeof(float));
    const int64_t padded_row = (int64_t)w * 3 + 5; /* floats */
    float *padded = xmalloc((size_t)h * (size_t)padded_row * sizeof(float));
    float *out = xmalloc(pixels * sizeof(float)), *want = xmalloc(pixels * sizeof(float));
    for (size_t i = 0; i < n; i++) {
        image[i] = (float)((i * 7919u) % 1000u) / 1000.0f;
    }
    for (size_t a = 0; a < sizeof archs / sizeof archs[0]; a++) {
        for (int32_t threads = 1; threads <= 2; threads++) {
            for (size_t q = 0; q < sizeof plans / sizeof plans[0]; q++) {
                pydnet_model *model = load_arch(archs[a], threads, plans[q]);
                pydnet_workspace *ws = NULL;
                pydnet_error error;
                if (model == NULL ||
                    !CHECK_OK(pydnet_workspace_create(model, &ws, &error), &error)) {
                    pydnet_free(model);
                    continue;
                }
                pydnet_info info;
                CHECK_OK(pydnet_get_info(model, &info), &error);
                const size_t need = pydnet_workspace_size(model, 1, h, w);
                uint8_t *buffer = xmalloc(need);
                const pydnet_frame frame = {image, h, w, 0, PYDNET_FORMAT_RGB_F32};
                for (size_t k = 0; k < count; k++) {
                    const int32_t y = where[k][0], x = where[k][1], c = where[k][2];
                    const int32_t level = 1 + (int32_t)(k % (size_t)info.output_levels);
                    const size_t at = ((size_t)y * (size_t)w + (size_t)x) * 3 + (size_t)c;
                    const float kept = image[at];
                    image[at] = bad[k % 3];
                    for (size_t i = 0; i < pixels; i++) {
                        out[i] = 7.0f;
                    }
                    pydnet_status s = pydnet_infer_frame(model, ws, &frame, 0, 0, level, out, h, w,
                                                         &error);
                    int ok = CHECK(refused_at(s, &error, y, out, pixels, 7.0f));
                    s = pydnet_infer_frame_in_buffer(model, buffer, need, &frame, 0, 0, level, out,
                                                     h, w, &error);
                    ok &= CHECK(refused_at(s, &error, y, out, pixels, 7.0f));
                    image[at] = kept;
                    ok &= CHECK_OK(pydnet_infer_frame(model, ws, &frame, 0, 0, level, out, h, w,
                                                      &error),
                                   &error);
                    pydnet_workspace *fresh = NULL;
                    ok &= CHECK_OK(pydnet_workspace_create(model, &fresh, &error), &error);
                    ok &= CHECK_OK(pydnet_infer_frame(model, fresh, &frame, 0, 0, level, want, h,
                                                      w, &error),
                                   &error);
                    pydnet_workspace_free(fresh);
                    ok &= CHECK(memcmp(out, want, pixels * sizeof(float)) == 0);
                    if (!ok) {
                        fprintf(stderr, "      (%s, %d threads, plan %s, value %g at (%d, %d, %d), "
                                        "level %d)\n",
                                archs[a], (int)threads, plans[q] ? plans[q] : "none",
                                (double)bad[k % 3], (int)y, (int)x, (int)c, (int)level);
                    }
                }
                /* Several bad rows, in one task's rows and in others' (the threads check rows
                 * in parallel): the first is named, whichever thread finds it. */
                const int32_t pairs[][2] = {{50, 20}, {63, 0}, {17, 18}, {40, 39}};
                for (size_t k = 0; k < sizeof pairs / sizeof pairs[0]; k++) {
                    const size_t at0 = (size_t)pairs[k][0] * (size_t)w * 3 + 4;
                    const size_t at1 = (size_t)pairs[k][1] * (size_t)w * 3 + 7;
                    const float kept0 = image[at0], kept1 = image[at1];
                    image[at0] = NAN;
                    image[at1] = INFINITY;
                    const int32_t first = pairs[k][0] < pairs[k][1] ? pairs[k][0] : pairs[k][1];
                    for (size_t i = 0; i < pixels; i++) {
                        out[i] = 7.0f;
                    }
                    const pydnet_status s =
                        pydnet_infer_frame(model, ws, &frame, 0, 0, 1, out, h, w, &error);
                    if (!CHECK(refused_at(s, &error, first, out, pixels, 7.0f))) {
                        fprintf(stderr, "      (%s, %d threads, bad rows %d and %d)\n", archs[a],
                                (int)threads, (int)pairs[k][0], (int)pairs[k][1]);
                    }
                    image[at0] = kept0;
                    image[at1] = kept1;
                }
                /* The row stride's padding, NaN, is not read: the dense frame's output. */
                for (int32_t y = 0; y < h; y++) {
                    memcpy(padded + (size_t)y * (size_t)padded_row, image + (size_t)y * w * 3,
                           (size_t)w * 3 * sizeof(float));
                    for (int64_t i = (int64_t)w * 3; i < padded_row; i++) {
                        padded[(size_t)y * (size_t)padded_row + (size_t)i] = NAN;
                    }
                }
                const pydnet_frame strided = {padded, h, w, padded_row * (int64_t)sizeof(float),
                                              PYDNET_FORMAT_RGB_F32};
                CHECK_OK(pydnet_infer_frame(model, ws, &frame, 0, 0, 1, want, h, w, &error),
                         &error);
                CHECK_OK(pydnet_infer_frame(model, ws, &strided, 0, 0, 1, out, h, w, &error),
                         &error);
                CHECK(memcmp(out, want, pixels * sizeof(float)) == 0);
                free(buffer);
                pydnet_workspace_free(ws);
                pydnet_free(model);
            }
        }
    }
    free(image);
    free(padded);
    free(out);
    free(want);
}

const test_case error_tests[] = {
    {"bad_files", test_bad_files},
    {"io", test_io_errors},
    {"load_arguments", test_load_arguments},
    {"plans", test_plans},
    {"small_functions", test_small_functions},
    {"infer_arguments", test_infer_arguments},
    {"frame_arguments", test_frame_arguments},
    {"nonfinite_frames", test_nonfinite_frames},
    {NULL, NULL},
};
