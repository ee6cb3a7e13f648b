/*
 * pydnet: PyD-Net monocular depth from the command line, on the C library alone.
 *
 *   pydnet -w weights.bin -i frame.ppm -o disp.pfm [--level 1] [--threads N] [--isa NAME]
 *          [--size HxW] [--repeat N] [--stats] [--quiet]
 *
 * Reads a binary (P6) or ASCII (P3) PPM with maxval 255, runs pydnet_infer_frame on it (the
 * frame as it is, RGB bytes with its row stride; the network at the model's nominal size unless
 * --size), and writes the disparity at the frame's size as PFM or 16-bit PGM, by the output's
 * extension. See usage() for the output conventions and exit codes.
 */
#define _POSIX_C_SOURCE 200809L

#include <ctype.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <time.h>

#include "pydnet.h"

#define PYDNET_CLI_VERSION "0.1.0"

enum { EXIT_OK = 0, EXIT_FAILED = 1, EXIT_USAGE = 2 };

/* Frames the CLI accepts: the library's output limit per side, and a sane total. */
#define MAX_SIDE 65536
#define MAX_PIXELS ((int64_t)1 << 27)
#define MAX_REPEAT 10000

static void usage(FILE *out) {
    fprintf(out,
            "usage: pydnet -w WEIGHTS -i INPUT.ppm -o OUTPUT.pfm|.pgm [options]\n"
            "\n"
            "PyD-Net (Poggi et al., IROS 2018) monocular depth: the disparity of one RGB image.\n"
            "\n"
            "  -w, --weights FILE   a weights.bin file (docs/weights-format.md)\n"
            "  -i, --input FILE     the image: binary (P6) or ASCII (P3) PPM, maxval 255\n"
            "  -o, --output FILE    the disparity, at the input's size, by extension:\n"
            "                         .pfm  32-bit float PFM (\"Pf\", little-endian, scale -1,\n"
            "                               rows bottom to top as the PFM format has them)\n"
            "                         .pgm  16-bit binary PGM (P5, maxval 65535, big-endian),\n"
            "                               value = round(65535 * disparity / output_scale):\n"
            "                               disparity lies in [0, output_scale) (output_scale is\n"
            "                               in the weights file, 0.3 for PyD-Net), so the scale\n"
            "                               is the same for every image and frames compare\n"
            "                               (PyDNet2's relu head, output_scale 1: values above 1\n"
            "                               are clamped, a disparity wider than the image)\n"
            "  -l, --level N        pyramid level 1 (half resolution, default) .. num_levels\n"
            "  -t, --threads N      threads (default 0: all cores)\n"
            "      --isa NAME       auto (default), scalar, avx2, avx512 or neon\n"
            "      --conv NAME      stride-1 convolutions: auto (default: Winograd on large\n"
            "                       maps), im2col (least memory), winograd, winograd4, winograd6\n"
            "      --size HxW       network input size (default: the model's nominal size,\n"
            "                       256x512 for PyD-Net); multiples of 2^num_levels\n"
            "      --repeat N       run N times; print the median time\n"
            "      --stats          print the peak resident memory and the workspace size\n"
            "  -q, --quiet          print nothing but errors\n"
            "  -h, --help           this help\n"
            "      --version        the program and weights-format versions\n"
            "\n"
            "Disparity is a fraction of the image width: depth = baseline * focal /\n"
            "(disparity * width).\n"
            "\n"
            "Exit status: 0 done; 1 the weights could not be loaded, inference failed or the\n"
            "output could not be written; 2 a bad command line or an unreadable or unsupported\n"
            "input image.\n");
}

static int fail(int code, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

static int fail(int code, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fputs("pydnet: ", stderr);
    vfprintf(stderr, format, args);
    fputc('\n', stderr);
    va_end(args);
    return code;
}

/* ---------------------------------------------------------------- arguments */

typedef struct options {
    const char *weights, *input, *output;
    int32_t level, threads, isa, conv;
    int32_t net_height, net_width;  /* 0, 0: nominal */
    int32_t repeat;
    int stats, quiet;
} options;

static int parse_int(const char *text, long lo, long hi, int32_t *value) {
    char *end;
    errno = 0;
    const long v = strtol(text, &end, 10);
    if (errno != 0 || end == text || *end != '\0' || v < lo || v > hi) {
        return -1;
    }
    *value = (int32_t)v;
    return 0;
}

static int parse_size(const char *text, int32_t *h, int32_t *w) {
    char copy[64];
    if (strlen(text) >= sizeof copy) {
        return -1;
    }
    strcpy(copy, text);
    char *x = strchr(copy, 'x');
    if (x == NULL) {
        x = strchr(copy, 'X');
    }
    if (x == NULL) {
        return -1;
    }
    *x = '\0';
    return parse_int(copy, 1, 16384, h) == 0 && parse_int(x + 1, 1, 16384, w) == 0 ? 0 : -1;
}

static const char *const conv_names[] = {"auto", "im2col", "winograd", "winograd4", "winograd6"};

static int parse_conv(const char *text, int32_t *conv) {
    for (int32_t i = 0; i < (int32_t)(sizeof conv_names / sizeof conv_names[0]); i++) {
        if (strcmp(text, conv_names[i]) == 0) {
            *conv = i;
            return 0;
        }
    }
    return -1;
}

static int parse_isa(const char *text, int32_t *isa) {
    for (int32_t i = PYDNET_ISA_AUTO; i <= PYDNET_ISA_NEON; i++) {
        if (strcmp(text, pydnet_isa_name(i)) == 0) {
            *isa = i;
            return 0;
        }
    }
    return -1;
}

/* 0: parsed; otherwise the exit code (EXIT_OK after --help or --version). */
static int parse_args(int argc, char **argv, options *o, int *done) {
    memset(o, 0, sizeof *o);
    o->level = 1;
    o->repeat = 1;
    *done = 0;
    for (int i = 1; i < argc; i++) {
        const char *arg = argv[i];
        const char *value = NULL;
        char name[32];
        /* --name=value */
        const char *eq = strncmp(arg, "--", 2) == 0 ? strchr(arg, '=') : NULL;
        if (eq != NULL) {
            const size_t n = (size_t)(eq - arg);
            if (n >= sizeof name) {
                return fail(EXIT_USAGE, "unknown option '%s' (see --help)", arg);
            }
            memcpy(name, arg, n);
            name[n] = '\0';
            value = eq + 1;
            arg = name;
        }
        const int is_flag = strcmp(arg, "-h") == 0 || strcmp(arg, "--help") == 0 ||
                            strcmp(arg, "--version") == 0 || strcmp(arg, "--stats") == 0 ||
                            strcmp(arg, "-q") == 0 || strcmp(arg, "--quiet") == 0;
        if (is_flag) {
            if (value != NULL) {
                return fail(EXIT_USAGE, "%s takes no value", arg);
            }
            if (strcmp(arg, "-h") == 0 || strcmp(arg, "--help") == 0) {
                usage(stdout);
                *done = 1;
                return EXIT_OK;
            }
            if (strcmp(arg, "--version") == 0) {
                printf("pydnet %s (weights format version %d)\n", PYDNET_CLI_VERSION,
                       PYDNET_FORMAT_VERSION);
                *done = 1;
                return EXIT_OK;
            }
            if (strcmp(arg, "--stats") == 0) {
                o->stats = 1;
            } else {
                o->quiet = 1;
            }
            continue;
        }
        if (arg[0] != '-' || arg[1] == '\0') {
            return fail(EXIT_USAGE, "unexpected argument '%s' (see --help)", arg);
        }
        static const char *const valued[] = {"-w", "--weights", "-i", "--input", "-o",
                                             "--output", "-l", "--level", "-t", "--threads",
                                             "--isa", "--conv", "--size", "--repeat"};
        int known = 0;
        for (size_t k = 0; k < sizeof valued / sizeof valued[0]; k++) {
            known |= strcmp(arg, valued[k]) == 0;
        }
        if (!known) {
            return fail(EXIT_USAGE, "unknown option '%s' (see --help)", arg);
        }
        if (value == NULL) {
            if (i + 1 >= argc) {
                return fail(EXIT_USAGE, "%s needs a value (see --help)", arg);
            }
            value = argv[++i];
        }
        if (strcmp(arg, "-w") == 0 || strcmp(arg, "--weights") == 0) {
            o->weights = value;
        } else if (strcmp(arg, "-i") == 0 || strcmp(arg, "--input") == 0) {
            o->input = value;
        } else if (strcmp(arg, "-o") == 0 || strcmp(arg, "--output") == 0) {
            o->output = value;
        } else if (strcmp(arg, "-l") == 0 || strcmp(arg, "--level") == 0) {
            if (parse_int(value, 1, PYDNET_MAX_LEVELS, &o->level) != 0) {
                return fail(EXIT_USAGE, "--level '%s': give an integer 1..%d", value,
                            PYDNET_MAX_LEVELS);
            }
        } else if (strcmp(arg, "-t") == 0 || strcmp(arg, "--threads") == 0) {
            if (parse_int(value, 0, 1024, &o->threads) != 0) {
                return fail(EXIT_USAGE, "--threads '%s': give 0 (all cores) or 1..1024", value);
            }
        } else if (strcmp(arg, "--conv") == 0) {
            if (parse_conv(value, &o->conv) != 0) {
                return fail(EXIT_USAGE,
                            "--conv '%s': give auto, im2col, winograd, winograd4 or winograd6",
                            value);
            }
        } else if (strcmp(arg, "--isa") == 0) {
            if (parse_isa(value, &o->isa) != 0) {
                return fail(EXIT_USAGE, "--isa '%s': give auto, scalar, avx2, avx512 or neon",
                            value);
            }
        } else if (strcmp(arg, "--size") == 0) {
            if (parse_size(value, &o->net_height, &o->net_width) != 0) {
                return fail(EXIT_USAGE, "--size '%s': give HxW, e.g. 256x512", value);
            }
        } else if (strcmp(arg, "--repeat") == 0) {
            if (parse_int(value, 1, MAX_REPEAT, &o->repeat) != 0) {
                return fail(EXIT_USAGE, "--repeat '%s': give an integer 1..%d", value, MAX_REPEAT);
            }
        } else {
            return fail(EXIT_USAGE, "unknown option '%s' (see --help)", arg);
        }
    }
    if (o->weights == NULL || o->input == NULL || o->output == NULL) {
        fail(EXIT_USAGE, "-w WEIGHTS, -i INPUT and -o OUTPUT are required");
        usage(stderr);
        return EXIT_USAGE;
    }
    return 0;
}

/* ---------------------------------------------------------------- PPM input */

typedef struct image {
    uint8_t *rgb;               /* height rows of width * 3 bytes */
    int32_t height, width;
} image;

/* The next character after whitespace and '#' comments, or EOF. */
static int skip_space(FILE *f) {
    int c = fgetc(f);
    for (;;) {
        while (c != EOF && isspace(c)) {
            c = fgetc(f);
        }
        if (c != '#') {
            return c;
        }
        while (c != EOF && c != '\n' && c != '\r') {
            c = fgetc(f);
        }
    }
}

/* A decimal header or sample value; -1 if there is none, -2 if it is too large. */
static long read_number(FILE *f, int *last) {
    int c = skip_space(f);
    if (c == EOF || !isdigit(c)) {
        *last = c;
        return -1;
    }
    long v = 0;
    while (c != EOF && isdigit(c)) {
        if (v > 100000000L) {
            return -2;
        }
        v = v * 10 + (c - '0');
        c = fgetc(f);
    }
    *last = c;
    return v;
}

static int read_ppm(const char *path, image *img) {
    FILE *f = fopen(path, "rb");
    if (f == NULL) {
        return fail(EXIT_USAGE, "cannot open the input '%s': %s", path, strerror(errno));
    }
    int code = EXIT_USAGE;
    uint8_t *rgb = NULL;
    char magic[2] = {0, 0};
    int last = 0;
    if (fread(magic, 1, 2, f) != 2 || magic[0] != 'P') {
        fail(code, "'%s' is not a PPM image (no P3/P6 magic); convert it, e.g. with "
                   "'convert in.png out.ppm'", path);
        goto done;
    }
    if (magic[1] == '1' || magic[1] == '2' || magic[1] == '4' || magic[1] == '5') {
        fail(code, "'%s' is a PBM/PGM (P%c) image; pydnet needs an RGB PPM (P6 or P3)", path,
             magic[1]);
        goto done;
    }
    if (magic[1] != '6' && magic[1] != '3') {
        fail(code, "'%s' is not a PPM image (magic P%c); pydnet reads P6 and P3", path,
             isprint((unsigned char)magic[1]) ? magic[1] : '?');
        goto done;
    }
    const int ascii = magic[1] == '3';
    const long width = read_number(f, &last), height = read_number(f, &last);
    const long maxval = read_number(f, &last);
    if (width < 0 || height < 0 || maxval < 0) {
        fail(code, "'%s': a malformed PPM header (width, height and maxval)", path);
        goto done;
    }
    if (width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE ||
        (int64_t)width * height > MAX_PIXELS) {
        fail(code, "'%s' is %ldx%ld; pydnet reads 1..%d pixels a side, at most %lld pixels",
             path, width, height, MAX_SIDE, (long long)MAX_PIXELS);
        goto done;
    }
    if (maxval != 255) {
        fail(code, "'%s' has maxval %ld; pydnet reads 8-bit PPM (maxval 255) only", path, maxval);
        goto done;
    }
    if (!ascii && (last == EOF || !isspace(last))) {
        fail(code, "'%s': a malformed PPM header (no whitespace after maxval)", path);
        goto done;
    }
    const size_t bytes = (size_t)width * (size_t)height * 3;
    rgb = malloc(bytes);
    if (rgb == NULL) {
        code = fail(EXIT_FAILED, "out of memory for a %ldx%ld image", width, height);
        goto done;
    }
    if (ascii) {
        for (size_t i = 0; i < bytes; i++) {
            const long v = read_number(f, &last);
            if (v < 0 || v > 255) {
                fail(code, "'%s': sample %zu of %zu is %s", path, i, bytes,
                     v == -1 ? "missing or not a number" : "above maxval 255");
                goto done;
            }
            rgb[i] = (uint8_t)v;
        }
    } else {
        const size_t got = fread(rgb, 1, bytes, f);
        if (got != bytes) {
            fail(code, "'%s' is truncated: %zu of %zu bytes of pixels", path, got, bytes);
            goto done;
        }
    }
    img->rgb = rgb;
    img->width = (int32_t)width;
    img->height = (int32_t)height;
    rgb = NULL;
    code = EXIT_OK;
done:
    free(rgb);
    fclose(f);
    return code;
}

/* ---------------------------------------------------------------- outputs */

enum { OUTPUT_PFM, OUTPUT_PGM };

static int output_kind(const char *path, int *kind) {
    const size_t n = strlen(path);
    if (n < 5) {
        return -1;
    }
    char ext[5];
    for (int i = 0; i < 4; i++) {
        ext[i] = (char)tolower((unsigned char)path[n - 4 + i]);
    }
    ext[4] = '\0';
    if (strcmp(ext, ".pfm") == 0) {
        *kind = OUTPUT_PFM;
    } else if (strcmp(ext, ".pgm") == 0) {
        *kind = OUTPUT_PGM;
    } else {
        return -1;
    }
    return 0;
}

/* PFM: "Pf\nW H\n-1.0\n", then rows from the bottom of the image up, float32 little-endian. */
static int write_pfm(FILE *f, const float *d, int32_t h, int32_t w) {
    if (fprintf(f, "Pf\n%d %d\n-1.0\n", (int)w, (int)h) < 0) {
        return -1;
    }
    uint8_t *row = malloc((size_t)w * 4);
    if (row == NULL) {
        return -1;
    }
    int status = 0;
    for (int32_t y = h - 1; y >= 0 && status == 0; y--) {
        for (int32_t x = 0; x < w; x++) {
            uint32_t bits;
            memcpy(&bits, &d[(size_t)y * w + x], sizeof bits);
            for (int b = 0; b < 4; b++) {
                row[(size_t)x * 4 + b] = (uint8_t)(bits >> (8 * b));
            }
        }
        status = fwrite(row, 4, (size_t)w, f) == (size_t)w ? 0 : -1;
    }
    free(row);
    return status;
}

/* 16-bit PGM: round(65535 * d / scale), clamped to 0..65535, big-endian, rows top to bottom. */
static int write_pgm(FILE *f, const float *d, int32_t h, int32_t w, float scale) {
    if (fprintf(f, "P5\n%d %d\n65535\n", (int)w, (int)h) < 0) {
        return -1;
    }
    uint8_t *row = malloc((size_t)w * 2);
    if (row == NULL) {
        return -1;
    }
    int status = 0;
    for (int32_t y = 0; y < h && status == 0; y++) {
        for (int32_t x = 0; x < w; x++) {
            const double v = floor(65535.0 * (double)d[(size_t)y * w + x] / (double)scale + 0.5);
            const unsigned q = !(v > 0.0) ? 0u : v >= 65535.0 ? 65535u : (unsigned)v;
            row[(size_t)x * 2] = (uint8_t)(q >> 8);
            row[(size_t)x * 2 + 1] = (uint8_t)(q & 0xFF);
        }
        status = fwrite(row, 2, (size_t)w, f) == (size_t)w ? 0 : -1;
    }
    free(row);
    return status;
}

static int write_output(const char *path, int kind, const float *d, int32_t h, int32_t w,
                        float scale) {
    FILE *f = fopen(path, "wb");
    if (f == NULL) {
        return fail(EXIT_FAILED, "cannot create the output '%s': %s", path, strerror(errno));
    }
    int status = kind == OUTPUT_PFM ? write_pfm(f, d, h, w) : write_pgm(f, d, h, w, scale);
    if (fclose(f) != 0) {
        status = -1;
    }
    if (status != 0) {
        remove(path);
        return fail(EXIT_FAILED, "cannot write the output '%s'", path);
    }
    return EXIT_OK;
}

/* ---------------------------------------------------------------- main */

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return 1e3 * (double)ts.tv_sec + 1e-6 * (double)ts.tv_nsec;
}

static int compare_doubles(const void *a, const void *b) {
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    options o;
    int done = 0;
    int code = parse_args(argc, argv, &o, &done);
    if (code != 0 || done) {
        return code;
    }
    int kind = OUTPUT_PFM;
    if (output_kind(o.output, &kind) != 0) {
        return fail(EXIT_USAGE, "the output '%s' must end in .pfm or .pgm", o.output);
    }
    image img = {NULL, 0, 0};
    code = read_ppm(o.input, &img);
    if (code != EXIT_OK) {
        return code;
    }

    pydnet_options popts;
    pydnet_options_init(&popts);
    popts.threads = o.threads;
    popts.isa = o.isa;
    popts.conv = o.conv;
    pydnet_model *model = NULL;
    pydnet_workspace *workspace = NULL;
    float *disparity = NULL;
    double *times = NULL;
    pydnet_error error;
    const double t_load = now_ms();
    pydnet_status status = pydnet_load_from_file(o.weights, &popts, &model, &error);
    const double load_ms = now_ms() - t_load;
    if (status != PYDNET_OK) {
        code = fail(status == PYDNET_ERROR_INVALID_ARGUMENT || status == PYDNET_ERROR_UNSUPPORTED
                        ? EXIT_USAGE
                        : EXIT_FAILED,
                    "cannot load the weights '%s': %s: %s", o.weights,
                    pydnet_status_string(status), error.message);
        goto done;
    }
    pydnet_info info;
    pydnet_get_info(model, &info);
    if (o.level > info.num_levels) {
        code = fail(EXIT_USAGE, "--level %d: this model has levels 1..%d", (int)o.level,
                    (int)info.num_levels);
        goto done;
    }
    const int32_t multiple = (int32_t)1 << info.num_levels;
    if (o.net_height != 0 && (o.net_height % multiple != 0 || o.net_width % multiple != 0)) {
        code = fail(EXIT_USAGE, "--size %dx%d: this model needs multiples of %d", (int)o.net_height,
                    (int)o.net_width, (int)multiple);
        goto done;
    }
    if (!o.quiet && (info.flags & PYDNET_FLAG_UNTRAINED)) {
        fprintf(stderr, "pydnet: warning: '%s' is an UNTRAINED model (random weights); its depth "
                        "maps are meaningless\n", o.weights);
    }
    status = pydnet_workspace_create(model, &workspace, &error);
    disparity = malloc((size_t)img.height * (size_t)img.width * sizeof(float));
    times = malloc((size_t)o.repeat * sizeof(double));
    if (status != PYDNET_OK || disparity == NULL || times == NULL) {
        code = fail(EXIT_FAILED, "out of memory");
        goto done;
    }
    /* The frame as it is in memory: RGB bytes, rows of width * 3 bytes. */
    const pydnet_frame frame = {img.rgb, img.height, img.width, (int64_t)img.width * 3,
                                PYDNET_FORMAT_RGB_U8};
    for (int32_t r = 0; r < o.repeat; r++) {
        const double t0 = now_ms();
        status = pydnet_infer_frame(model, workspace, &frame, o.net_height, o.net_width, o.level,
                                    disparity, img.height, img.width, &error);
        times[r] = now_ms() - t0;
        if (status != PYDNET_OK) {
            code = fail(status == PYDNET_ERROR_INVALID_ARGUMENT ? EXIT_USAGE : EXIT_FAILED,
                        "inference failed: %s: %s", pydnet_status_string(status), error.message);
            goto done;
        }
    }
    code = write_output(o.output, kind, disparity, img.height, img.width, info.output_scale);
    if (code != EXIT_OK) {
        goto done;
    }
    if (!o.quiet) {
        const int32_t nh = o.net_height ? o.net_height : info.input_height;
        const int32_t nw = o.net_width ? o.net_width : info.input_width;
        printf("pydnet: level %d, %dx%d image, %dx%d network, %d thread%s, %s: ", (int)o.level,
               (int)img.height, (int)img.width, (int)nh, (int)nw, (int)pydnet_get_threads(model),
               pydnet_get_threads(model) > 1 ? "s" : "", pydnet_isa_name(pydnet_get_isa(model)));
        if (o.repeat == 1) {
            printf("inference %.2f ms (the first call, which also sizes the workspace)\n",
                   times[0]);
        } else {
            const double first = times[0];
            qsort(times, (size_t)o.repeat, sizeof *times, compare_doubles);
            const double median = o.repeat % 2 ? times[o.repeat / 2]
                                               : 0.5 * (times[o.repeat / 2 - 1] + times[o.repeat / 2]);
            printf("inference median %.2f ms over %d runs (min %.2f, first %.2f)\n", median,
                   (int)o.repeat, times[0], first);
        }
        printf("pydnet: wrote %s (%s, %dx%d); weights loaded in %.1f ms\n", o.output,
               kind == OUTPUT_PFM ? "PFM" : "16-bit PGM", (int)img.width, (int)img.height,
               load_ms);
    }
    if (o.stats) {
        struct rusage usage;
        getrusage(RUSAGE_SELF, &usage);
        printf("pydnet: peak resident memory %.1f MB (%ld KiB); workspace %.1f MB; %lld "
               "parameters (%.1f MB of float32)\n",
               (double)usage.ru_maxrss * 1024.0 / 1e6, (long)usage.ru_maxrss,
               (double)pydnet_workspace_size(model, o.level, o.net_height, o.net_width) / 1e6,
               (long long)info.parameter_count, (double)info.parameter_count * 4.0 / 1e6);
    }
done:
    free(times);
    free(disparity);
    pydnet_workspace_free(workspace);
    pydnet_free(model);
    free(img.rgb);
    return code;
}
