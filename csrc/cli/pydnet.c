/*
 * pydnet: PyD-Net monocular depth from the command line, on the C library alone.
 *
 *   pydnet -w weights.bin -i frame.ppm -o disp.pfm [--level 1] [--threads N] [--isa NAME]
 *          [--size HxW] [--repeat N] [--stats] [--quiet]
 *
 * Reads a binary (P6) or ASCII (P3) PPM with maxval 255, runs pydnet_infer_frame on it (the
 * frame as it is, RGB bytes with its row stride; the network at the model's nominal size unless
 * --size), and writes the disparity at the frame's size as PFM or 16-bit PGM, by the output's
 * extension (the files: netpbm.c). See usage() for the output conventions and exit codes.
 */
#define _XOPEN_SOURCE 700 /* POSIX 2008 and realpath, mkstemp, fchmod */

#include <ctype.h>
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include "median.h"
#include "netpbm.h"
#include "pydnet.h"

#define PYDNET_CLI_VERSION "0.1.0"

enum { EXIT_OK = 0, EXIT_FAILED = 1, EXIT_USAGE = 2 };

/* Frames the CLI accepts: the library's limit per side (PYDNET_MAX_FRAME_SIDE), and a sane
 * total. */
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
            "                               are clamped, a disparity wider than the image);\n"
            "                               a relative depth (a conv head, mobile PyDNet++) is\n"
            "                               mapped from its own range to 65535..0, near bright\n"
            "  -l, --level N        pyramid level 1 (half resolution, default) .. num_levels\n"
            "  -t, --threads N      threads (default 0: all cores)\n"
            "      --isa NAME       auto (default), scalar, avx2, avx512 or neon\n"
            "      --conv NAME      stride-1 convolutions: auto (default: Winograd on large\n"
            "                       maps), im2col (least memory), winograd, winograd2,\n"
            "                       winograd4, winograd6\n"
            "      --plan PLAN      per-layer algorithms and band heights, as 'measure' prints\n"
            "                       them (layers it does not name follow --conv); 'measure': time\n"
            "                       every layer with each algorithm on this machine first (a few\n"
            "                       seconds), print the fastest as a plan to reuse, and run\n"
            "                       with it\n"
            "      --size HxW       network input size (default: the model's nominal size,\n"
            "                       256x512 for PyD-Net); multiples of 2^num_levels\n"
            "      --repeat N       run N times; print the median time\n"
            "      --stats          print the peak resident memory, the workspace size and the\n"
            "                       packed weights' size\n"
            "  -q, --quiet          print nothing but errors\n"
            "  -h, --help           this help\n"
            "      --version        the program and weights-format versions\n"
            "\n"
            "Disparity is a fraction of the image width: depth = baseline * focal /\n"
            "(disparity * width).\n"
            "\n"
            "Exit status: 0 done; 1 the weights could not be loaded, inference failed or the\n"
            "output could not be written; 2 a bad command line (also an option that the model or\n"
            "this CPU cannot take: --isa, --plan, --level) or an unreadable or unsupported input\n"
            "image.\n");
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
    const char *plan;               /* NULL, "measure" or a plan string */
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
    return parse_int(copy, 1, PYDNET_MAX_INPUT_SIDE, h) == 0 &&
                   parse_int(x + 1, 1, PYDNET_MAX_INPUT_SIDE, w) == 0
               ? 0
               : -1;
}

/* A name of the library's list (pydnet_isa_name or pydnet_conv_name) to its value. */
static int parse_name(const char *text, const char *(*name_of)(int32_t), int32_t last,
                      int32_t *value) {
    for (int32_t i = 0; i <= last; i++) {
        if (strcmp(text, name_of(i)) == 0) {
            *value = i;
            return 0;
        }
    }
    return -1;
}

/* Options without a short form. */
enum { OPT_ISA = 256, OPT_CONV, OPT_PLAN, OPT_SIZE, OPT_REPEAT, OPT_STATS, OPT_VERSION };

static const struct option long_options[] = {
    {"weights", required_argument, NULL, 'w'},
    {"input", required_argument, NULL, 'i'},
    {"output", required_argument, NULL, 'o'},
    {"level", required_argument, NULL, 'l'},
    {"threads", required_argument, NULL, 't'},
    {"isa", required_argument, NULL, OPT_ISA},
    {"conv", required_argument, NULL, OPT_CONV},
    {"plan", required_argument, NULL, OPT_PLAN},
    {"size", required_argument, NULL, OPT_SIZE},
    {"repeat", required_argument, NULL, OPT_REPEAT},
    {"stats", no_argument, NULL, OPT_STATS},
    {"quiet", no_argument, NULL, 'q'},
    {"help", no_argument, NULL, 'h'},
    {"version", no_argument, NULL, OPT_VERSION},
    {NULL, 0, NULL, 0},
};

/* '+': stop at the first argument that is not an option (there are none to take); ':': report a
 * missing value as ':', and print no message of getopt's own. */
static const char short_options[] = "+:w:i:o:l:t:qh";

/* The option getopt_long just refused, as the user wrote it: "--name" without "=value" (the
 * argument getopt_long has just passed), or "-x". */
static const char *refused_option(char **argv, int is_long, char *buffer, size_t size) {
    if (is_long) {
        const char *arg = argv[optind - 1];
        snprintf(buffer, size, "%.*s", (int)strcspn(arg, "="), arg);
    } else {
        snprintf(buffer, size, "-%c", optopt);
    }
    return buffer;
}

/* 0: parsed; otherwise the exit code (EXIT_OK after --help or --version). */
static int parse_args(int argc, char **argv, options *o, int *done) {
    memset(o, 0, sizeof *o);
    o->level = 1;
    o->repeat = 1;
    *done = 0;
    opterr = 0;
    char name[64];
    int c;
    while ((c = getopt_long(argc, argv, short_options, long_options, NULL)) != -1) {
        const char *value = optarg;
        switch (c) {
        case 'h':
            usage(stdout);
            *done = 1;
            return EXIT_OK;
        case OPT_VERSION:
            printf("pydnet %s (weights format version %d)\n", PYDNET_CLI_VERSION,
                   PYDNET_FORMAT_VERSION);
            *done = 1;
            return EXIT_OK;
        case OPT_STATS: o->stats = 1; break;
        case 'q': o->quiet = 1; break;
        case 'w': o->weights = value; break;
        case 'i': o->input = value; break;
        case 'o': o->output = value; break;
        case 'l':
            if (parse_int(value, 1, PYDNET_MAX_LEVELS, &o->level) != 0) {
                return fail(EXIT_USAGE, "--level '%s': give an integer 1..%d", value,
                            PYDNET_MAX_LEVELS);
            }
            break;
        case 't':
            if (parse_int(value, 0, 1024, &o->threads) != 0) {
                return fail(EXIT_USAGE, "--threads '%s': give 0 (all cores) or 1..1024", value);
            }
            break;
        case OPT_CONV:
            if (parse_name(value, pydnet_conv_name, PYDNET_CONV_WINOGRAD_F2, &o->conv) != 0) {
                return fail(EXIT_USAGE,
                            "--conv '%s': give auto, im2col, winograd, winograd2, winograd4 or "
                            "winograd6",
                            value);
            }
            break;
        case OPT_PLAN:
            if (strlen(value) >= PYDNET_PLAN_SIZE) {
                return fail(EXIT_USAGE, "--plan: at most %d characters", PYDNET_PLAN_SIZE - 1);
            }
            o->plan = value;
            break;
        case OPT_ISA:
            if (parse_name(value, pydnet_isa_name, PYDNET_ISA_NEON, &o->isa) != 0) {
                return fail(EXIT_USAGE, "--isa '%s': give auto, scalar, avx2, avx512 or neon",
                            value);
            }
            break;
        case OPT_SIZE:
            if (parse_size(value, &o->net_height, &o->net_width) != 0) {
                return fail(EXIT_USAGE, "--size '%s': give HxW, e.g. 256x512", value);
            }
            break;
        case OPT_REPEAT:
            if (parse_int(value, 1, MAX_REPEAT, &o->repeat) != 0) {
                return fail(EXIT_USAGE, "--repeat '%s': give an integer 1..%d", value, MAX_REPEAT);
            }
            break;
        case ':': /* a short option's value is missing only at the end of the last argument */
            return fail(EXIT_USAGE, "%s needs a value (see --help)",
                        refused_option(argv, strncmp(argv[optind - 1], "--", 2) == 0, name,
                                       sizeof name));
        default: /* '?': an unknown option (optopt 0 if long), or a value given to a flag */
            if (optopt == OPT_STATS || optopt == OPT_VERSION || optopt == 'q' || optopt == 'h') {
                return fail(EXIT_USAGE, "%s takes no value",
                            refused_option(argv, 1, name, sizeof name));
            }
            return fail(EXIT_USAGE, "unknown option '%s' (see --help)",
                        refused_option(argv, optopt == 0, name, sizeof name));
        }
    }
    if (optind < argc) {
        return fail(EXIT_USAGE, "unexpected argument '%s' (see --help)", argv[optind]);
    }
    if (o->weights == NULL || o->input == NULL || o->output == NULL) {
        fail(EXIT_USAGE, "-w WEIGHTS, -i INPUT and -o OUTPUT are required");
        usage(stderr);
        return EXIT_USAGE;
    }
    return 0;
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

/* Writes the disparity to `f`; 0, or the errno of the failure (EIO when none was set). */
static int write_disparity(FILE *f, int kind, const float *d, int32_t h, int32_t w, float scale) {
    errno = 0;
    int status = kind == OUTPUT_PFM ? netpbm_write_pfm(f, d, h, w)
                                     : netpbm_write_pgm16(f, d, h, w, scale);
    if (status == 0 && fflush(f) != 0) {
        status = -1;
    }
    return status == 0 ? 0 : errno != 0 ? errno : EIO;
}

/* A failure (a full disk, a file size limit, a kill) must neither leave a partial output nor
 * destroy what the path held: a regular file, or nothing, at the path is replaced by a rename()
 * from a temporary file beside it, written and synced first. A FIFO or a device is written in
 * place, as there is nothing to replace there and a rename would put a file in its stead. */
static int write_output(const char *path, int kind, const float *d, int32_t h, int32_t w,
                        float scale) {
    struct stat st;
    const int exists = stat(path, &st) == 0;
    if (exists && S_ISDIR(st.st_mode)) {
        return fail(EXIT_FAILED, "cannot create the output '%s': it is a folder", path);
    }
    if (exists && !S_ISREG(st.st_mode)) {
        FILE *f = fopen(path, "wb");
        if (f == NULL) {
            return fail(EXIT_FAILED, "cannot open the output '%s': %s", path, strerror(errno));
        }
        int err = write_disparity(f, kind, d, h, w, scale);
        if (fclose(f) != 0 && err == 0) {
            err = errno != 0 ? errno : EIO;
        }
        return err == 0 ? EXIT_OK
                        : fail(EXIT_FAILED, "cannot write the output '%s': %s", path,
                               strerror(err));
    }
    /* A file the user may not write stays as it is, as it would if written in place. */
    if (exists && access(path, W_OK) != 0) {
        return fail(EXIT_FAILED, "cannot write the output '%s': %s", path, strerror(errno));
    }
    /* A symbolic link's target is what gets replaced, as writing through the link would. */
    char *resolved = exists ? realpath(path, NULL) : NULL;
    const char *target = resolved != NULL ? resolved : path;
    const size_t n = strlen(target);
    char *temporary = malloc(n + sizeof ".XXXXXX");
    if (temporary == NULL) {
        free(resolved);
        return fail(EXIT_FAILED, "out of memory");
    }
    memcpy(temporary, target, n);
    memcpy(temporary + n, ".XXXXXX", sizeof ".XXXXXX");
    const int fd = mkstemp(temporary);
    if (fd < 0) {
        const int err = errno;
        free(temporary);
        free(resolved);
        return fail(EXIT_FAILED, "cannot create the output '%s': %s", path, strerror(err));
    }
    /* mkstemp makes the file private (0600): give it the mode of the file it replaces, or what
     * a new file would get under the umask. */
    const mode_t mask = umask(0);
    umask(mask);
    int err = fchmod(fd, exists ? st.st_mode & 07777 : 0666 & ~mask) != 0 ? errno : 0;
    FILE *f = err == 0 ? fdopen(fd, "wb") : NULL;
    if (f == NULL) {
        err = err != 0 ? err : errno;
        close(fd);
    } else {
        err = write_disparity(f, kind, d, h, w, scale);
        if (err == 0 && fsync(fileno(f)) != 0) {
            err = errno;
        }
        if (fclose(f) != 0 && err == 0) {
            err = errno != 0 ? errno : EIO;
        }
    }
    if (err == 0 && rename(temporary, target) != 0) {
        err = errno;
    }
    if (err != 0) {
        unlink(temporary);
    }
    free(temporary);
    free(resolved);
    return err == 0 ? EXIT_OK
                    : fail(EXIT_FAILED, "cannot write the output '%s': %s", path, strerror(err));
}

/* ---------------------------------------------------------------- main */

static double now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return 1e3 * (double)ts.tv_sec + 1e-6 * (double)ts.tv_nsec;
}

/* --plan measure: the weights file read whole, then pydnet_measure_plan into plan. Opened and
 * checked as pydnet_load_from_file does: non-blocking, so that a FIFO is refused instead of
 * waited on, and only a regular file of at most 1 GiB (a device like /dev/zero reads forever). */
static int measure_plan(const char *path, const pydnet_options *popts, int32_t net_height,
                        int32_t net_width, char plan[PYDNET_PLAN_SIZE]) {
    const int fd = open(path, O_RDONLY | O_NONBLOCK | O_CLOEXEC);
    if (fd < 0) {
        return fail(EXIT_FAILED, "cannot open the weights '%s': %s", path, strerror(errno));
    }
    struct stat st;
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
        close(fd);
        return fail(EXIT_FAILED, "cannot read the weights '%s': not a regular file (a device, "
                                 "FIFO or folder); pass a weights.bin file", path);
    }
    if (st.st_size > ((off_t)1 << 30)) {
        close(fd);
        return fail(EXIT_FAILED, "cannot read the weights '%s': larger than 1 GiB, the most a "
                                 "weights file holds", path);
    }
    const size_t size = (size_t)st.st_size;
    unsigned char *data = malloc(size > 0 ? size : 1);
    if (data == NULL) {
        close(fd);
        return fail(EXIT_FAILED, "out of memory reading the weights '%s'", path);
    }
    size_t got = 0;
    int err = 0;
    while (got < size && err == 0) {
        const ssize_t r = read(fd, data + got, size - got);
        if (r > 0) {
            got += (size_t)r;
        } else if (r == 0) {
            break; /* the file shrank since fstat */
        } else if (errno != EINTR) {
            err = errno;
        }
    }
    close(fd);
    if (got != size) {
        free(data);
        return fail(EXIT_FAILED, "cannot read the weights '%s': %s", path,
                    err != 0 ? strerror(err) : "it shrank while being read");
    }
    pydnet_error error;
    const pydnet_status status = pydnet_measure_plan(data, size, popts, net_height, net_width, 5,
                                                     plan, PYDNET_PLAN_SIZE, &error);
    free(data);
    if (status != PYDNET_OK) {
        return fail(status == PYDNET_ERROR_INVALID_ARGUMENT || status == PYDNET_ERROR_UNSUPPORTED
                        ? EXIT_USAGE
                        : EXIT_FAILED,
                    "cannot measure a plan for '%s': %s: %s", path, pydnet_status_string(status),
                    error.message);
    }
    return EXIT_OK;
}

/* The exit status once stdout is flushed: a plan, the help or the statistics that could not be
 * written (a full disk, a closed pipe) are a failure too. */
static int finish(int code) {
    errno = 0;
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fail(EXIT_FAILED, "cannot write to standard output: %s",
             errno != 0 ? strerror(errno) : "a write failed");
        return code != EXIT_OK ? code : EXIT_FAILED;
    }
    return code;
}

int main(int argc, char **argv) {
#ifdef SIGXFSZ
    /* Past a file size limit (ulimit -f) a write then fails with EFBIG, which write_output
     * reports and cleans up after, instead of the signal killing the program mid-write. */
    signal(SIGXFSZ, SIG_IGN);
#endif
    options o;
    int done = 0;
    int code = parse_args(argc, argv, &o, &done);
    if (code != 0 || done) {
        return finish(code);
    }
    int kind = OUTPUT_PFM;
    if (output_kind(o.output, &kind) != 0) {
        return fail(EXIT_USAGE, "the output '%s' must end in .pfm or .pgm", o.output);
    }
    netpbm_image img = {NULL, 0, 0};
    char message[8192];
    const netpbm_status got = netpbm_read_ppm(o.input, PYDNET_MAX_FRAME_SIDE, MAX_PIXELS, &img,
                                              message, sizeof message);
    if (got != NETPBM_OK) {
        return fail(got == NETPBM_NO_MEMORY ? EXIT_FAILED : EXIT_USAGE, "%s", message);
    }

    pydnet_options popts;
    pydnet_options_init(&popts);
    popts.threads = o.threads;
    popts.isa = o.isa;
    popts.conv = o.conv;
    char measured[PYDNET_PLAN_SIZE];
    if (o.plan != NULL && strcmp(o.plan, "measure") == 0) {
        code = measure_plan(o.weights, &popts, o.net_height, o.net_width, measured);
        if (code != EXIT_OK) {
            free(img.rgb);
            return code;
        }
        if (!o.quiet) {
            printf("pydnet: plan: %s\n", measured);
        }
        popts.plan = measured;
    } else {
        popts.plan = o.plan;
    }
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
    float scale = info.output_scale;
    if (kind == OUTPUT_PGM && (info.flags & PYDNET_FLAG_CONV_HEAD)) {
        /* A relative depth has no fixed range and grows away from the camera: the PGM gets
         * (max - d) / (max - min), near as bright (the PFM keeps the values). */
        const size_t n = (size_t)img.height * (size_t)img.width;
        float lo = disparity[0], hi = disparity[0];
        for (size_t i = 1; i < n; i++) {
            lo = disparity[i] < lo ? disparity[i] : lo;
            hi = disparity[i] > hi ? disparity[i] : hi;
        }
        const float range = hi > lo ? hi - lo : 1.0f;
        for (size_t i = 0; i < n; i++) {
            disparity[i] = (hi - disparity[i]) / range;
        }
        scale = 1.0f;
    }
    code = write_output(o.output, kind, disparity, img.height, img.width, scale);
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
            const double median = pyd_median(times, (size_t)o.repeat); /* sorts: [0] is the min */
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
        printf("pydnet: peak resident memory %.1f MB (%ld KiB); workspace %.1f MB (%.1f MB in a "
               "caller's buffer); packed weights %.1f MB (%lld parameters, %.1f MB of float32)\n",
               (double)usage.ru_maxrss * 1024.0 / 1e6, (long)usage.ru_maxrss,
               (double)pydnet_workspace_bytes(workspace) / 1e6,
               (double)pydnet_workspace_size(model, o.level, o.net_height, o.net_width) / 1e6,
               (double)pydnet_weights_size(model) / 1e6, (long long)info.parameter_count,
               (double)info.parameter_count * 4.0 / 1e6);
    }
done:
    free(times);
    free(disparity);
    pydnet_workspace_free(workspace);
    pydnet_free(model);
    free(img.rgb);
    return finish(code);
}
