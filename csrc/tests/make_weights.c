/* make_weights: writes a deterministic weights.bin (tests/weights_gen.h) or a test picture.
 *
 *   make_weights ARCH OUT.bin [--seed N] [--layout canonical|reversed|gaps]
 *   make_weights --ppm HxW OUT.ppm [--seed N]
 *   make_weights --list
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "weights_gen.h"

static int usage(void) {
    fprintf(stderr,
            "usage: make_weights ARCH OUT.bin [--seed N] [--layout canonical|reversed|gaps]\n"
            "       make_weights --ppm HxW OUT.ppm [--seed N]\n"
            "       make_weights --list\n");
    return 2;
}

static int write_file(const char *path, const void *data, size_t size, const char *header) {
    FILE *f = fopen(path, "wb");
    if (f == NULL) {
        fprintf(stderr, "make_weights: cannot create '%s'\n", path);
        return 1;
    }
    const int ok = (header == NULL || fputs(header, f) >= 0) && fwrite(data, 1, size, f) == size;
    if (fclose(f) != 0 || !ok) {
        fprintf(stderr, "make_weights: cannot write '%s'\n", path);
        return 1;
    }
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "--list") == 0) {
        for (int i = 0; gen_arch_name(i) != NULL; i++) {
            printf("%s\n", gen_arch_name(i));
        }
        return 0;
    }
    if (argc < 3) {
        return usage();
    }
    unsigned long long seed = 1;
    int layout = GEN_LAYOUT_CANONICAL;
    const int ppm = strcmp(argv[1], "--ppm") == 0;
    if (ppm && argc < 4) {
        return usage();
    }
    for (int i = ppm ? 4 : 3; i < argc; i++) {
        if (strcmp(argv[i], "--seed") == 0 && i + 1 < argc) {
            char *end;
            seed = strtoull(argv[++i], &end, 10);
            if (*end != '\0') {
                return usage();
            }
        } else if (strcmp(argv[i], "--layout") == 0 && i + 1 < argc) {
            const char *name = argv[++i];
            if (strcmp(name, "canonical") == 0) {
                layout = GEN_LAYOUT_CANONICAL;
            } else if (strcmp(name, "reversed") == 0) {
                layout = GEN_LAYOUT_REVERSED_TABLE;
            } else if (strcmp(name, "gaps") == 0) {
                layout = GEN_LAYOUT_GAPS;
            } else {
                return usage();
            }
        } else {
            return usage();
        }
    }
    if (ppm) {
        int h = 0, w = 0;
        if (sscanf(argv[2], "%dx%d", &h, &w) != 2 || h <= 0 || w <= 0 || h > 16384 || w > 16384) {
            return usage();
        }
        uint8_t *rgb = malloc((size_t)h * (size_t)w * 3);
        if (rgb == NULL) {
            return 1;
        }
        gen_image_u8(h, w, seed, rgb);
        char header[64];
        snprintf(header, sizeof header, "P6\n%d %d\n255\n", w, h);
        const int status = write_file(argv[3], rgb, (size_t)h * (size_t)w * 3, header);
        free(rgb);
        return status;
    }
    gen_arch arch;
    if (gen_arch_by_name(argv[1], &arch) != 0) {
        fprintf(stderr, "make_weights: unknown architecture '%s' (see --list)\n", argv[1]);
        return 2;
    }
    size_t size = 0;
    uint8_t *file = gen_weights(&arch, seed, layout, &size);
    if (file == NULL) {
        fprintf(stderr, "make_weights: out of memory\n");
        return 1;
    }
    const int status = write_file(argv[2], file, size, NULL);
    free(file);
    return status;
}
