/* api.c: the public API around a model: status and enum names, options, loading (parse.c, then
 * prepack.c), the model's accessors, workspaces, and the image resize utility. Inference is in
 * forward.c, profiling in profile.c. */
#if defined(__linux__)
#define _DEFAULT_SOURCE /* open, fstat, fdopen, mmap and madvise under -std=c11 */
#include <sys/mman.h>
#else
#define _POSIX_C_SOURCE 200809L /* open, fstat, fdopen under -std=c11 */
#endif
#include <errno.h>
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/stat.h>
#include <unistd.h>

#include "../common/aligned_alloc.h"
#include "error.h"
#include "parse.h"
#include "prepack.h"

#define MAX_FILE_SIZE ((long)1 << 30)

/* What a failed open or read of the weights file means, for its message: strerror is not
 * thread-safe everywhere, and these are the causes a user can act on. */
static const char *errno_text(int e) {
    switch (e) {
    case ENOENT: return "no such file or folder";
    case EACCES:
    case EPERM: return "permission denied";
    case ENOTDIR: return "a part of the path is not a folder";
    case ENAMETOOLONG: return "the path is too long";
    case ELOOP: return "too many levels of symbolic links";
    case EMFILE:
    case ENFILE: return "too many open files";
    case ENOMEM: return "out of memory";
    case EIO: return "an input/output error";
    default: return "the system refused it";
    }
}

const char *pydnet_status_string(pydnet_status status) {
    switch (status) {
    case PYDNET_OK: return "PYDNET_OK";
    case PYDNET_ERROR_INVALID_ARGUMENT: return "PYDNET_ERROR_INVALID_ARGUMENT";
    case PYDNET_ERROR_UNSUPPORTED: return "PYDNET_ERROR_UNSUPPORTED";
    case PYDNET_ERROR_OUT_OF_MEMORY: return "PYDNET_ERROR_OUT_OF_MEMORY";
    case PYDNET_ERROR_IO: return "PYDNET_ERROR_IO";
    case PYDNET_ERROR_BAD_MAGIC: return "PYDNET_ERROR_BAD_MAGIC";
    case PYDNET_ERROR_BAD_VERSION: return "PYDNET_ERROR_BAD_VERSION";
    case PYDNET_ERROR_TRUNCATED: return "PYDNET_ERROR_TRUNCATED";
    case PYDNET_ERROR_CHECKSUM: return "PYDNET_ERROR_CHECKSUM";
    case PYDNET_ERROR_BAD_DESCRIPTOR: return "PYDNET_ERROR_BAD_DESCRIPTOR";
    case PYDNET_ERROR_BAD_TENSOR: return "PYDNET_ERROR_BAD_TENSOR";
    case PYDNET_ERROR_BAD_VALUE: return "PYDNET_ERROR_BAD_VALUE";
    }
    return "PYDNET_ERROR_UNKNOWN";
}

const char *pydnet_isa_name(int32_t isa) {
    switch (isa) {
    case PYDNET_ISA_AUTO: return "auto";
    case PYDNET_ISA_SCALAR: return "scalar";
    case PYDNET_ISA_AVX2: return "avx2";
    case PYDNET_ISA_AVX512: return "avx512";
    case PYDNET_ISA_NEON: return "neon";
    default: return "unknown";
    }
}

const char *pydnet_conv_name(int32_t conv) {
    switch (conv) {
    case PYDNET_CONV_AUTO: return "auto";
    case PYDNET_CONV_IM2COL: return "im2col";
    case PYDNET_CONV_WINOGRAD: return "winograd";
    case PYDNET_CONV_WINOGRAD_F4: return "winograd4";
    case PYDNET_CONV_WINOGRAD_F6: return "winograd6";
    case PYDNET_CONV_WINOGRAD_F2: return "winograd2";
    default: return "unknown";
    }
}

void pydnet_options_init(pydnet_options *options) {
    if (options != NULL) {
        options->threads = 0;
        options->isa = PYDNET_ISA_AUTO;
        options->conv = PYDNET_CONV_AUTO;
        options->plan = NULL;
    }
}

/* The CPUs this process may run on (at most 1024, the thread count's limit). */
static int32_t default_threads(void) {
    const uint32_t n = pyd_threadpool_cpus();
    return n < 1024 ? (int32_t)n : 1024;
}

/* pydnet_load_from_memory, telling `consumed` (may be NULL) when each tensor's bytes have been
 * packed. */
static pydnet_status load(const void *data, size_t size, const pydnet_options *options,
                          pyd_consumed_fn *consumed, pydnet_model **model, pydnet_error *error) {
    if (model == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "model must not be NULL");
    }
    *model = NULL;
    if (data == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "data must not be NULL");
    }
    pydnet_options opts;
    pydnet_options_init(&opts);
    if (options != NULL) {
        opts = *options;
    }
    if (opts.threads < 0 || opts.threads > 1024) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "threads is %d; use 0 for all cores or 1..1024", (int)opts.threads);
    }
    pydnet_model *m = calloc(1, sizeof *m);
    if (m == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    m->threads = opts.threads == 0 ? default_threads() : opts.threads;
    if (opts.isa == PYDNET_ISA_AUTO) {
        m->isa = pyd_best_isa();
    } else if (opts.isa < PYDNET_ISA_SCALAR || opts.isa > PYDNET_ISA_NEON) {
        pydnet_free(m);
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "isa is %d; use a pydnet_isa value", (int)opts.isa);
    } else if (!pyd_isa_supported(opts.isa) || pyd_select_gemm(opts.isa, 1) == NULL) {
        pydnet_free(m);
        return pyd_set_error(error, PYDNET_ERROR_UNSUPPORTED,
                             "this CPU or build cannot run %s kernels (the best here is %s)",
                             pydnet_isa_name(opts.isa), pydnet_isa_name(pyd_best_isa()));
    } else {
        m->isa = opts.isa;
    }
    if (opts.conv < PYDNET_CONV_AUTO || opts.conv > PYDNET_CONV_WINOGRAD_F2) {
        pydnet_free(m);
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "conv is %d; use a pydnet_conv value", (int)opts.conv);
    }
    m->conv = opts.conv;
    /* Parse and validate, then choose the kernels and pack the weights for them. */
    pyd_tensor *tensors = malloc(PYD_MAX_TENSORS * sizeof *tensors);
    if (tensors == NULL) {
        pydnet_free(m);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    size_t count = 0;
    pydnet_status status = pyd_parse_weights(data, size, m, tensors, &count, error);
    if (status == PYDNET_OK) {
        status = pyd_prepack(m, tensors, count, opts.plan, consumed, error);
    }
    free(tensors);
    if (status == PYDNET_OK && m->threads > 1) {
        m->pool = pyd_threadpool_create((uint32_t)m->threads);
        if (m->pool == NULL) {
            status = pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
        }
    }
    if (status != PYDNET_OK) {
        pydnet_free(m);
        return status;
    }
    *model = m;
    return pyd_set_ok(error);
}

pydnet_status pydnet_load_from_memory(const void *data, size_t size, const pydnet_options *options,
                                      pydnet_model **model, pydnet_error *error) {
    return load(data, size, options, NULL, model, error);
}

/* The file's bytes during a load. On Linux they are read into a private anonymous mapping whose
 * pages are given back as soon as the tensors on them are packed, so that the file and the
 * packed weights (about its size) are never both resident whole: with the whole file held to
 * the end, loading PyD-Net peaked at 25 MB when Winograd weights were transformed at load (2x
 * the file). Elsewhere, plain malloc. */
static uint8_t *file_buffer(size_t size) {
#if defined(__linux__)
    void *p = mmap(NULL, size, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    return p != MAP_FAILED ? p : NULL;
#else
    return malloc(size);
#endif
}

static void free_file_buffer(uint8_t *buffer, size_t size) {
#if defined(__linux__)
    munmap(buffer, size);
#else
    (void)size;
    free(buffer);
#endif
}

/* Gives back the whole pages inside [data, data + nbytes): nothing reads them again (a tensor's
 * bytes are packed once, and tensors never overlap, so no other tensor is on those pages). */
static void release_tensor(const uint8_t *data, uint64_t nbytes) {
#if defined(__linux__)
    const long page_size = sysconf(_SC_PAGESIZE);
    if (page_size <= 0) {
        return;
    }
    const uintptr_t page = (uintptr_t)page_size, start = (uintptr_t)data;
    const uintptr_t from = (start + page - 1) / page * page, to = (start + nbytes) / page * page;
    if (to > from) {
        (void)madvise((void *)from, to - from, MADV_DONTNEED); /* advice: failing costs memory */
    }
#else
    (void)data;
    (void)nbytes;
#endif
}

pydnet_status pydnet_load_from_file(const char *path, const pydnet_options *options,
                                    pydnet_model **model, pydnet_error *error) {
    if (model == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "model must not be NULL");
    }
    *model = NULL;
    if (path == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "path must not be NULL");
    }
    /* Non-blocking, so that opening a FIFO returns (to be refused) instead of waiting for a
     * writer; close-on-exec, so that a child the host execs does not inherit it. */
    const int fd = open(path, O_RDONLY | O_NONBLOCK | O_CLOEXEC);
    if (fd < 0) {
        const int e = errno;
        return pyd_set_error(error, PYDNET_ERROR_IO, "cannot open '%s': %s (errno %d)", path,
                             errno_text(e), e);
    }
    /* A device (/dev/zero reads as empty or endless), a FIFO or a folder is no weights file. */
    struct stat st;
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
        close(fd);
        return pyd_set_error(error, PYDNET_ERROR_IO,
                             "cannot read '%s': not a regular file (a device, FIFO or folder); "
                             "pass a weights.bin file",
                             path);
    }
    if (st.st_size > MAX_FILE_SIZE) {
        close(fd);
        return pyd_set_error(error, PYDNET_ERROR_IO,
                             "cannot read '%s': larger than 1 GiB, the most a weights file holds",
                             path);
    }
    const long size = (long)st.st_size;
    FILE *f = fdopen(fd, "rb");
    if (f == NULL) {
        close(fd);
        return pyd_set_error(error, PYDNET_ERROR_IO, "cannot open '%s'", path);
    }
    const size_t mapped = size > 0 ? (size_t)size : 1;
    uint8_t *buffer = file_buffer(mapped);
    if (buffer == NULL) {
        fclose(f);
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY,
                             "out of memory reading %ld bytes", size);
    }
    errno = 0;
    const size_t got = fread(buffer, 1, (size_t)size, f);
    const int failed = ferror(f), e = errno;
    fclose(f);
    if (failed || got != (size_t)size) {
        free_file_buffer(buffer, mapped);
        if (failed) {
            return pyd_set_error(error, PYDNET_ERROR_IO, "cannot read '%s': %s (errno %d)", path,
                                 errno_text(e), e);
        }
        return pyd_set_error(error, PYDNET_ERROR_IO, "cannot read '%s': it shrank while being read",
                             path);
    }
    const pydnet_status status =
        load(buffer, (size_t)size, options, release_tensor, model, error);
    free_file_buffer(buffer, mapped);
    return status;
}

void pydnet_free(pydnet_model *model) {
    if (model != NULL) {
        pyd_threadpool_destroy(model->pool);
        pyd_aligned_free(model->arena);
        free(model);
    }
}

pydnet_status pydnet_get_info(const pydnet_model *model, pydnet_info *info) {
    if (model == NULL || info == NULL) {
        return PYDNET_ERROR_INVALID_ARGUMENT;
    }
    *info = model->info;
    return PYDNET_OK;
}

int32_t pydnet_get_threads(const pydnet_model *model) { return model != NULL ? model->threads : 0; }

int32_t pydnet_get_isa(const pydnet_model *model) { return model != NULL ? model->isa : 0; }

int32_t pydnet_get_conv(const pydnet_model *model) { return model != NULL ? model->conv : 0; }

size_t pydnet_weights_size(const pydnet_model *model) {
    return model != NULL ? model->arena_bytes : 0;
}

size_t pydnet_get_plan(const pydnet_model *model, char *plan, size_t plan_size) {
    if (model == NULL) {
        if (plan != NULL && plan_size > 0) {
            plan[0] = '\0';
        }
        return 0;
    }
    return pyd_plan_string(model, plan_size > 0 ? plan : NULL, plan != NULL ? plan_size : 0);
}

pydnet_status pydnet_workspace_create(const pydnet_model *model, pydnet_workspace **workspace,
                                      pydnet_error *error) {
    if (workspace == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "workspace must not be NULL");
    }
    *workspace = NULL;
    if (model == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "model must not be NULL");
    }
    pydnet_workspace *ws = calloc(1, sizeof *ws);
    if (ws == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_OUT_OF_MEMORY, "out of memory");
    }
    ws->model = model;
    *workspace = ws;
    return pyd_set_ok(error);
}

size_t pydnet_workspace_bytes(const pydnet_workspace *workspace) {
    return workspace != NULL ? workspace->capacity : 0;
}

void pydnet_workspace_free(pydnet_workspace *workspace) {
    if (workspace != NULL) {
        pyd_aligned_free(workspace->buffer);
        free(workspace->plan);
        free(workspace);
    }
}

pydnet_status pydnet_resize_image(const float *src, int32_t src_height, int32_t src_width,
                                  int32_t channels, float *dst, int32_t dst_height,
                                  int32_t dst_width, int32_t mode, int32_t threads,
                                  pydnet_error *error) {
    if (src == NULL || dst == NULL) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT, "src and dst must not be NULL");
    }
    if (src_height <= 0 || src_width <= 0 || dst_height <= 0 || dst_width <= 0 || channels <= 0 ||
        channels > 4096 || src_height > PYDNET_MAX_FRAME_SIDE ||
        src_width > PYDNET_MAX_FRAME_SIDE || dst_height > PYDNET_MAX_FRAME_SIDE ||
        dst_width > PYDNET_MAX_FRAME_SIDE) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "sizes must be positive, at most 65536 a side and 4096 channels "
                             "(src %dx%d, dst %dx%d, %d channels)",
                             (int)src_height, (int)src_width, (int)dst_height, (int)dst_width,
                             (int)channels);
    }
    if (mode != PYDNET_RESIZE_HALF_PIXEL && mode != PYDNET_RESIZE_TF_LEGACY) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "resize mode %d; use 0 (half_pixel) or 1 (tf_legacy)", (int)mode);
    }
    if (threads < 0 || threads > 1024) {
        return pyd_set_error(error, PYDNET_ERROR_INVALID_ARGUMENT,
                             "threads is %d; use 0 for all cores or 1..1024", (int)threads);
    }
    pyd_resize_bilinear(src, src_height, src_width, channels, dst, dst_height, dst_width, mode,
                        threads == 0 ? default_threads() : threads);
    return pyd_set_ok(error);
}
