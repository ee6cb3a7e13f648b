/* netpbm.c: see netpbm.h. The Netpbm formats are small enough to read and write here, which
 * keeps the CLI free of image libraries. */
#include "netpbm.h"

#include <ctype.h> /* isprint, for naming a bad magic */
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>

static void say(char *message, size_t size, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 3, 4)))
#endif
    ;

static void say(char *message, size_t size, const char *format, ...) {
    va_list args;
    va_start(args, format);
    vsnprintf(message, size, format, args);
    va_end(args);
}

/* The Netpbm grammar (netpbm.sourceforge.net/doc/ppm.html, pbm.html): tokens are separated by
 * whitespace, which is blanks, TABs, CRs and LFs only; a '#' through the next CR or LF is a
 * comment, and it stands for that CR or LF, so a comment may come wherever whitespace may,
 * right after a number included (libnetpbm's pm_getc reads it so). */
static int is_space(int c) { return c == ' ' || c == '\t' || c == '\r' || c == '\n'; }

/* The next character, a comment read as the CR or LF that ends it; EOF at the end of the file
 * (a comment that the file ends in included). */
static int next_char(FILE *f) {
    int c = fgetc(f);
    if (c == '#') {
        do {
            c = fgetc(f);
        } while (c != EOF && c != '\n' && c != '\r');
    }
    return c;
}

/* A decimal number after whitespace; -1 if there is none, -2 if it is too large. *last is the
 * character after it, which the caller checks (whitespace, or EOF after the last sample). */
static long read_number(FILE *f, int *last) {
    int c = next_char(f);
    while (is_space(c)) {
        c = next_char(f);
    }
    if (c < '0' || c > '9') {
        *last = c;
        return -1;
    }
    long v = 0;
    while (c >= '0' && c <= '9') {
        if (v > 100000000L) {
            *last = c;
            return -2;
        }
        v = v * 10 + (c - '0');
        c = next_char(f);
    }
    *last = c;
    return v;
}

netpbm_status netpbm_read_ppm(const char *path, int32_t max_side, int64_t max_pixels,
                              netpbm_image *image, char *message, size_t message_size) {
    FILE *f = fopen(path, "rb");
    if (f == NULL) {
        say(message, message_size, "cannot open the input '%s': %s", path, strerror(errno));
        return NETPBM_BAD_FILE;
    }
    /* A folder opens but does not read (EISDIR): say so rather than "not a PPM image". */
    errno = 0;
    const int first = getc(f);
    if (first == EOF && ferror(f)) {
        say(message, message_size, "cannot read the input '%s': %s", path,
            errno != 0 ? strerror(errno) : "a read failed");
        fclose(f);
        return NETPBM_BAD_FILE;
    }
    ungetc(first, f);
    const netpbm_status code =
        netpbm_read_ppm_stream(f, path, max_side, max_pixels, image, message, message_size);
    fclose(f);
    return code;
}

netpbm_status netpbm_read_ppm_stream(FILE *f, const char *path, int32_t max_side,
                                     int64_t max_pixels, netpbm_image *image, char *message,
                                     size_t message_size) {
    netpbm_status code = NETPBM_BAD_FILE;
    uint8_t *rgb = NULL;
    char magic[2] = {0, 0};
    int last = 0;
    if (fread(magic, 1, 2, f) != 2 || magic[0] != 'P') {
        say(message, message_size,
            "'%s' is not a PPM image (no P3/P6 magic); convert it, e.g. with "
            "'convert in.png out.ppm'",
            path);
        goto done;
    }
    if (magic[1] == '1' || magic[1] == '2' || magic[1] == '4' || magic[1] == '5') {
        say(message, message_size,
            "'%s' is a PBM/PGM (P%c) image; pydnet needs an RGB PPM (P6 or P3)", path, magic[1]);
        goto done;
    }
    if (magic[1] != '6' && magic[1] != '3') {
        say(message, message_size, "'%s' is not a PPM image (magic P%c); pydnet reads P6 and P3",
            path, isprint((unsigned char)magic[1]) ? magic[1] : '?');
        goto done;
    }
    const int ascii = magic[1] == '3';
    if (!is_space(next_char(f))) {
        say(message, message_size, "'%s': a malformed PPM header (no whitespace after P%c)", path,
            magic[1]);
        goto done;
    }
    /* Width, height and maxval, each followed by whitespace (for P6, maxval by exactly one
     * whitespace character, or a comment and its end of line, before the raster). */
    static const char *const fields[3] = {"width", "height", "maxval"};
    long header[3];
    for (int i = 0; i < 3; i++) {
        header[i] = read_number(f, &last);
        if (header[i] < 0 || !is_space(last)) {
            say(message, message_size,
                "'%s': a malformed PPM header: the %s is %s (Netpbm separates the width, height "
                "and maxval by whitespace and '#' comments only)",
                path, fields[i],
                header[i] == -2 ? "too large"
                : header[i] == -1 ? "missing or not a decimal number"
                                  : "followed by something other than whitespace");
            goto done;
        }
    }
    const long width = header[0], height = header[1], maxval = header[2];
    if (width == 0 || height == 0 || width > max_side || height > max_side ||
        (int64_t)width * height > max_pixels) {
        say(message, message_size,
            "'%s' is %ldx%ld; pydnet reads 1..%d pixels a side, at most %lld pixels", path, width,
            height, (int)max_side, (long long)max_pixels);
        goto done;
    }
    if (maxval != 255) {
        say(message, message_size, "'%s' has maxval %ld; pydnet reads 8-bit PPM (maxval 255) only",
            path, maxval);
        goto done;
    }
    const size_t bytes = (size_t)width * (size_t)height * 3;
    rgb = malloc(bytes);
    if (rgb == NULL) {
        say(message, message_size, "out of memory for a %ldx%ld image", width, height);
        code = NETPBM_NO_MEMORY;
        goto done;
    }
    if (ascii) {
        for (size_t i = 0; i < bytes; i++) {
            const long v = read_number(f, &last);
            if (v < 0 || v > 255) {
                say(message, message_size, "'%s': sample %zu of %zu is %s", path, i, bytes,
                    v == -1 ? "missing or not a number" : "above maxval 255");
                goto done;
            }
            if (!is_space(last) && !(last == EOF && i + 1 == bytes)) {
                say(message, message_size,
                    "'%s': sample %zu of %zu is followed by something other than whitespace",
                    path, i, bytes);
                goto done;
            }
            rgb[i] = (uint8_t)v;
        }
    } else {
        const size_t got = fread(rgb, 1, bytes, f);
        if (got != bytes) {
            say(message, message_size, "'%s' is truncated: %zu of %zu bytes of pixels", path, got,
                bytes);
            goto done;
        }
    }
    image->rgb = rgb;
    image->width = (int32_t)width;
    image->height = (int32_t)height;
    rgb = NULL;
    code = NETPBM_OK;
done:
    free(rgb);
    return code;
}

/* Writes `header`, then the rows of d (top to bottom, or bottom up), each sample as `sample_bytes`
 * bytes from `encode`. */
static int write_image(FILE *f, const char *header, const float *d, int32_t height, int32_t width,
                       int bottom_up, size_t sample_bytes, float scale,
                       void (*encode)(uint8_t *out, float value, float scale)) {
    if (fputs(header, f) < 0) {
        return -1;
    }
    uint8_t *row = malloc((size_t)width * sample_bytes);
    if (row == NULL) {
        return -1;
    }
    int status = 0;
    for (int32_t r = 0; r < height && status == 0; r++) {
        const int32_t y = bottom_up ? height - 1 - r : r;
        for (int32_t x = 0; x < width; x++) {
            encode(row + (size_t)x * sample_bytes, d[(size_t)y * (size_t)width + (size_t)x], scale);
        }
        status = fwrite(row, sample_bytes, (size_t)width, f) == (size_t)width ? 0 : -1;
    }
    free(row);
    return status;
}

static void encode_f32_le(uint8_t *out, float value, float scale) {
    (void)scale;
    uint32_t bits;
    memcpy(&bits, &value, sizeof bits);
    for (int b = 0; b < 4; b++) {
        out[b] = (uint8_t)(bits >> (8 * b));
    }
}

static void encode_u16_be(uint8_t *out, float value, float scale) {
    const double v = floor(65535.0 * (double)value / (double)scale + 0.5);
    const unsigned q = !(v > 0.0) ? 0u : v >= 65535.0 ? 65535u : (unsigned)v;
    out[0] = (uint8_t)(q >> 8);
    out[1] = (uint8_t)(q & 0xFF);
}

int netpbm_write_pfm(FILE *f, const float *d, int32_t height, int32_t width) {
    char header[64];
    snprintf(header, sizeof header, "Pf\n%d %d\n-1.0\n", (int)width, (int)height);
    return write_image(f, header, d, height, width, 1, 4, 1.0f, encode_f32_le);
}

int netpbm_write_pgm16(FILE *f, const float *d, int32_t height, int32_t width, float scale) {
    char header[64];
    snprintf(header, sizeof header, "P5\n%d %d\n65535\n", (int)width, (int)height);
    return write_image(f, header, d, height, width, 0, 2, scale, encode_u16_be);
}
