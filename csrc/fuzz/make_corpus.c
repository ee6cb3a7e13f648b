/* make_corpus DIR: the seed corpus of fuzz_load. Valid weights files of several small
 * architectures (1 to 3 levels, both paddings and resizes, every layout the format allows) and
 * mutations of them (truncated, bad checksum, NaN, misaligned and hostile offsets, shapes), so
 * that the fuzzer starts from inputs that reach every check of the loader. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "weights_gen.h"

static int write_seed(const char *dir, const char *name, const uint8_t *data, size_t size) {
    char path[1024];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    FILE *f = fopen(path, "wb");
    if (f == NULL) {
        fprintf(stderr, "make_corpus: cannot create %s\n", path);
        return 1;
    }
    const int ok = fwrite(data, 1, size, f) == size;
    return fclose(f) != 0 || !ok;
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: make_corpus DIR\n");
        return 2;
    }
    const char *dir = argv[1];
    const char *archs[] = {"tiny1", "tiny2", "tiny3"};
    const char *layouts[] = {"canonical", "reversed", "gaps"};
    int failed = 0, count = 0;
    char name[128];
    for (int a = 0; a < 3; a++) {
        gen_arch arch;
        gen_arch_by_name(archs[a], &arch);
        for (int layout = 0; layout < 3; layout++) {
            size_t size = 0;
            uint8_t *file = gen_weights(&arch, (uint64_t)a + 1, layout, &size);
            if (file == NULL) {
                return 1;
            }
            snprintf(name, sizeof name, "%s-%s.bin", archs[a], layouts[layout]);
            failed |= write_seed(dir, name, file, size);
            count++;
            if (layout != 0) {
                free(file);
                continue;
            }
            /* Mutations of the canonical file, one per check of the loader. */
            uint8_t *m = malloc(size + 64);
            if (m == NULL) {
                return 1;
            }
            const int last = (int)gen_get_u32(file + 116) - 1;
            struct {
                const char *what;
                int kind;
            } mutations[] = {
                {"truncated", 0},    {"trailing", 1},   {"crc", 2},       {"version", 3},
                {"nan", 4},          {"misaligned", 5}, {"past-end", 6},  {"wrap", 7},
                {"in-header", 8},    {"shape", 9},      {"overlap", 10},  {"levels", 11},
                {"channels", 12},    {"dtype", 13},     {"name", 14},     {"count", 15},
            };
            for (size_t k = 0; k < sizeof mutations / sizeof mutations[0]; k++) {
                memcpy(m, file, size);
                size_t msize = size;
                uint8_t *e = m + gen_entry_offset(last), *e0 = m + gen_entry_offset(0);
                switch (mutations[k].kind) {
                case 0: msize = size / 2; break;
                case 1: memset(m + size, 0, 64); msize = size + 64; break;
                case 2: m[size - 1] ^= 1; break;
                case 3: gen_put_u32(m + 8, 2); break;
                case 4: gen_put_f32(m + gen_get_u64(e0 + 72), NAN); break;
                case 5: gen_put_u64(e + 72, gen_get_u64(e + 72) + 4); break;
                case 6: gen_put_u64(e + 72, (size + 127) / 64 * 64); break;
                case 7: gen_put_u64(e + 72, UINT64_MAX - 63); break;
                case 8: gen_put_u64(e + 72, 64); break;
                case 9: gen_put_u32(e0 + 56, gen_get_u32(e0 + 56) + 1); break;
                case 10: gen_put_u64(e + 72, gen_get_u64(e0 + 72)); break;
                case 11: gen_put_u32(m + 32, gen_get_u32(m + 32) + 1); break;
                case 12: gen_put_u32(m + 36, gen_get_u32(m + 36) + 1); break;
                case 13: gen_put_u32(e0 + 48, 2); break;
                case 14: e0[0] = 'q'; break;
                case 15: gen_put_u32(m + 116, gen_get_u32(m + 116) + 1); break;
                default: break;
                }
                if (mutations[k].kind >= 3) {
                    gen_fix_checksum(m, msize); /* past the checksum, to the check itself */
                }
                snprintf(name, sizeof name, "%s-bad-%s.bin", archs[a], mutations[k].what);
                failed |= write_seed(dir, name, m, msize);
                count++;
            }
            free(m);
            free(file);
        }
    }
    printf("make_corpus: %d seeds in %s\n", count, dir);
    return failed;
}
