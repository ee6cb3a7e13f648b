/* 3x3 stride-1 convolution by Winograd F(2x2, 3x3), F(4x4, 3x3) or F(6x6, 3x3), fused per block
 * of tiles: transform the input of a block of nt tiles (a linear tile index that crosses tile
 * rows), run one GEMM per frequency on the conv micro-kernels ([nt][cin] x [cin][cout], its rows
 * a tile apart in the tile-major buffers), and inverse-transform with bias and activation
 * straight into the output. A block's transformed input and GEMM output stay in L2; the whole layer's
 * transformed input is never materialised (../shared/notes/conv3x3.md). */
#include <string.h>

#include "../common/aligned_alloc.h"
#include "../src/threadpool.h" /* pyd_threadpool_run: the entry points that take a thread count */
#include "kernels.h"

/* Floats of one thread's block buffers: 512 KiB, a quarter of this machine's 2 MiB L2 (1 MiB
 * measured no faster on PyD-Net's layers, and it is workspace memory). */
#define BLOCK_FLOATS (128u * 1024u)

static size_t div_up(size_t a, size_t b) { return (a + b - 1) / b; }

static size_t alpha_of(int32_t m) { return (size_t)m + 2; }

/* Leading dimension of a block's GEMM output: padded to the transforms' 16 lanes. */
static size_t ldm_of(int32_t out_channels) { return div_up((size_t)out_channels, 16) * 16; }

size_t pyd_wino_packed_floats(int32_t m, int32_t in_channels, int32_t out_channels, uint32_t nr) {
    const size_t a = alpha_of(m), blocks = div_up((size_t)out_channels, nr);
    /* per frequency [blocks][cin][nr], then one zero bias row for the GEMMs */
    return a * a * blocks * (size_t)in_channels * nr + blocks * nr;
}

size_t pyd_wino_raw_floats(int32_t in_channels, int32_t out_channels, uint32_t nr) {
    return div_up((size_t)out_channels, nr) * (size_t)in_channels * 9 * nr;
}

void pyd_wino_pack_raw(int32_t in_channels, int32_t out_channels, uint32_t nr,
                       const float *weights_oihw, float *raw) {
    const size_t cin = (size_t)in_channels, cout = (size_t)out_channels;
    memset(raw, 0, pyd_wino_raw_floats(in_channels, out_channels, nr) * sizeof(float));
    for (size_t co = 0; co < cout; co++) {
        for (size_t ci = 0; ci < cin; ci++) {
            for (size_t k = 0; k < 9; k++) {
                raw[(((co / nr) * cin + ci) * 9 + k) * nr + co % nr] =
                    weights_oihw[(co * cin + ci) * 9 + k];
            }
        }
    }
}

/* Input channels a weights task transforms: its column pass (WEIGHT_CHUNK * 3 * alpha * nr
 * doubles, 96 KiB at nr = 32) stays in L2 until the row pass reads it. */
#define WEIGHT_CHUNK 16u

size_t pyd_wino_weights_scratch_floats(int32_t m, uint32_t nr) {
    return WEIGHT_CHUNK * 3 * alpha_of(m) * nr * (sizeof(double) / sizeof(float));
}

size_t pyd_wino_weights_job_init(const pyd_wino_weights_job *job) {
    return div_up((size_t)job->out_channels, job->nr) *
           div_up((size_t)job->in_channels, WEIGHT_CHUNK);
}

/* Task t: input channels [k * WEIGHT_CHUNK, ...) of block t / chunks, k = t % chunks; the
 * block's first task also zeroes its lanes of the zero row. */
void pyd_wino_weights_task(void *context, uint32_t thread, size_t task) {
    const pyd_wino_weights_job *job = context;
    const size_t a = alpha_of(job->transforms->m), cin = (size_t)job->in_channels;
    const size_t nr = job->nr, blocks = div_up((size_t)job->out_channels, nr);
    const size_t plane = blocks * cin * nr, chunks = div_up(cin, WEIGHT_CHUNK);
    const size_t jb = task / chunks, begin = task % chunks * WEIGHT_CHUNK;
    const size_t end = begin + WEIGHT_CHUNK < cin ? begin + WEIGHT_CHUNK : cin;
    job->transforms->weights(job->raw + jb * cin * 9 * nr, nr, plane, begin, end,
                             job->scratch + job->scratch_stride * thread,
                             job->packed + jb * cin * nr);
    if (begin == 0) {
        memset(job->packed + a * a * plane + jb * nr, 0, nr * sizeof(float));
    }
}

/* Floats from one tile to the next in a block's transformed input (alpha^2 x cin) or GEMM
 * output (alpha^2 x ldm). Tile-major, so that a tile's transforms read and write one contiguous
 * run (frequency-major made 64 streams of F(6,3) at every tile, which missed the caches on a
 * 512 KiB L2); the GEMM of a frequency reads its rows (tiles) this far apart. One cache line
 * more, so that those rows do not all fall in one L1 set (4 KiB multiples apart). */
static size_t tile_stride(size_t a, size_t channels) { return a * a * channels + 16; }

/* Tiles per block: whole micro-kernel tiles, as many as the buffers allow. */
static size_t block_tiles_max(int32_t m, int32_t in_channels, int32_t out_channels, size_t mr) {
    const size_t a = alpha_of(m);
    const size_t per_tile =
        tile_stride(a, (size_t)in_channels) + tile_stride(a, ldm_of(out_channels));
    const size_t n = BLOCK_FLOATS / (per_tile * mr);
    return (n > 0 ? n : 1) * mr;
}

size_t pyd_wino_scratch_floats(int32_t m, int32_t in_channels, int32_t out_channels,
                               uint32_t mr) {
    const size_t a = alpha_of(m), nt = block_tiles_max(m, in_channels, out_channels, mr);
    return nt * (tile_stride(a, (size_t)in_channels) + tile_stride(a, ldm_of(out_channels)));
}

size_t pyd_wino_job_init(pyd_wino_job *job, int threads) {
    const pyd_conv3x3_shape *s = job->shape;
    const int32_t m = job->transforms->m;
    const size_t mr = job->ukernel->mr;
    const size_t tiles = div_up((size_t)s->out_width, (size_t)m) *
                         div_up((size_t)s->out_height, (size_t)m);
    /* Blocks of whole micro-kernel tiles, small enough for at least four per thread: rounded
     * down, as a band of 129 tiles cut in 28s made 5 blocks, 3 for one thread and 2 for the
     * other, where 14s make 10. */
    const size_t nt = block_tiles_max(m, s->in_channels, s->out_channels, mr);
    const size_t share = tiles / (4 * (size_t)threads) / mr * mr;
    const size_t balanced = share > mr ? share : mr;
    job->block_tiles = balanced < nt ? balanced : nt;
    /* The threads take the tasks in order as they come free, so they finish at most one task
     * apart: the last round of blocks (a block a thread) is cut into single micro-kernel tiles.
     * A level-1 band of 129 tiles in blocks of 12 gave one of 2 threads 69 tiles, the other 60. */
    const size_t k = job->block_tiles / mr, rows = div_up(tiles, mr);
    if (threads == 1 || k == 1) {
        job->head_tasks = div_up(tiles, job->block_tiles);
        return job->head_tasks;
    }
    const size_t tail = (size_t)threads * k; /* micro-kernel tiles */
    job->head_tasks = rows > tail ? (rows - tail) / k : 0; /* so head_tasks * k < rows */
    return job->head_tasks + div_up(tiles - job->head_tasks * job->block_tiles, mr);
}

/* Task b: the block of tiles b * nt .. b * nt + nt - 1 (a linear tile index) for the first
 * head_tasks, then one micro-kernel tile of mr tiles each. */
void pyd_wino_task(void *context, uint32_t thread, size_t task) {
    const pyd_wino_job *job = context;
    const pyd_conv3x3_shape *s = job->shape;
    const pyd_gemm_ukernel *uk = job->ukernel;
    const int32_t m = job->transforms->m;
    const size_t a = alpha_of(m), cin = (size_t)s->in_channels, cout = (size_t)s->out_channels;
    const size_t mr = uk->mr, nr = uk->nr, blocks = div_up(cout, nr), ldm = ldm_of(s->out_channels);
    const size_t plane = blocks * cin * nr, nt = job->block_tiles;
    const float *zeros = job->packed + a * a * plane;
    const int32_t tiles_x = (int32_t)div_up((size_t)s->out_width, (size_t)m);
    const size_t tiles = (size_t)tiles_x * div_up((size_t)s->out_height, (size_t)m);
    const size_t sv = tile_stride(a, cin), sm = tile_stride(a, ldm);
    float *v = job->scratch + job->scratch_stride * thread, *mbuf = v + nt * sv;
    const size_t first = task < job->head_tasks
                             ? task * nt
                             : job->head_tasks * nt + (task - job->head_tasks) * mr;
    const size_t size = task < job->head_tasks ? nt : mr;
    const size_t count = tiles - first < size ? tiles - first : size;
    const size_t rows = div_up(count, mr) * mr;
    job->transforms->input(s, job->input, first, count, rows, sv, tiles_x, v);
    for (size_t f = 0; f < a * a; f++) {
        const float *vf = v + f * cin;
        float *mf = mbuf + f * ldm;
        for (size_t jb = 0; jb < blocks; jb++) {
            const float *u = job->packed + f * plane + jb * cin * nr;
            for (size_t r = 0; r < rows; r += mr) {
                uk->fn(count - r < mr ? count - r : mr, cout - jb * nr, cin, vf + r * sv, sv, u,
                       zeros, mf + r * sm + jb * nr, sm, PYD_ACTIVATION_NONE, 0.0f);
            }
        }
    }
    job->transforms->output(s, mbuf, ldm, sm, first, count, tiles_x, job->bias, job->output);
}

/* The weights-stationary schedule of a small map (kernels.h). A task's buffers in its thread's
 * scratch: its block's transformed weights, [alpha^2][cin][nr] then a zero row, the weights
 * transform's doubles, then the GEMM output of a chunk of tiles, nr channels a frequency. */
static size_t ws_weights_floats(size_t a, size_t cin, size_t nr) {
    return (a * a * cin * nr + nr + 15) / 16 * 16;
}

static size_t ws_fixed_floats(int32_t m, size_t cin, size_t nr) {
    return ws_weights_floats(alpha_of(m), cin, nr) +
           pyd_wino_weights_scratch_floats(m, (uint32_t)nr);
}

static size_t ws_tile_floats(int32_t m, size_t nr) {
    return tile_stride(alpha_of(m), ldm_of((int32_t)nr));
}

/* Tiles of a task's GEMM-output chunk: whole micro-kernel tiles, as many as `have` floats of
 * scratch leave; 0 if not one fits. */
static size_t ws_chunk_tiles(int32_t m, int32_t in_channels, size_t mr, size_t nr, size_t have) {
    const size_t fixed = ws_fixed_floats(m, (size_t)in_channels, nr);
    return have > fixed ? (have - fixed) / (ws_tile_floats(m, nr) * mr) * mr : 0;
}

static size_t ws_tiles(int32_t m, int32_t height, int32_t width) {
    return div_up((size_t)width, (size_t)m) * div_up((size_t)height, (size_t)m);
}

size_t pyd_wino_ws_input_floats(int32_t m, int32_t height, int32_t width, int32_t in_channels,
                                uint32_t mr) {
    return div_up(ws_tiles(m, height, width), mr) * mr *
           tile_stride(alpha_of(m), (size_t)in_channels);
}

/* Splits of the tiles per output block: enough tasks for two a thread when the blocks are few
 * (each split transforms its block's weights again), at least a micro-kernel tile each. */
static size_t ws_splits(size_t blocks, size_t tiles, size_t mr, int threads) {
    const size_t want = div_up(2 * (size_t)threads, blocks), most = div_up(tiles, mr);
    return threads == 1 ? 1 : want < most ? want : most;
}

int pyd_wino_ws_chosen(int32_t m, int32_t height, int32_t width, int32_t in_channels,
                       int32_t out_channels, const pyd_gemm_ukernel *ukernel) {
    /* The plan gives a layer at least the tile schedule's scratch. */
    const size_t have = pyd_wino_scratch_floats(m, in_channels, out_channels, ukernel->mr);
    if (ws_chunk_tiles(m, in_channels, ukernel->mr, ukernel->nr, have) == 0) {
        return 0;
    }
    /* Either schedule has every task read one operand whole: the tile schedule the transformed
     * weights, this one the transformed input (and the two have about as many tasks), so this
     * one where the weights are the larger. Measured on PyD-Net's layers at 256x512 (2 threads,
     * AVX2, 512 KiB L2): where the weights are 1.75-3.5x the input (levels 4 and 5, 96-136
     * channels in) it took 0.88-0.94x the time; where they were 0.5-0.9x (level 3, and the
     * 32-channel outputs) 1.05-1.25x. */
    const size_t a = alpha_of(m);
    const size_t weights = a * a * (size_t)in_channels * (size_t)out_channels;
    return weights > pyd_wino_ws_input_floats(m, height, width, in_channels, ukernel->mr);
}

/* Input tasks: blocks of four micro-kernel tiles; the last pads the buffer to whole ones. */
size_t pyd_wino_ws_input_init(const pyd_wino_ws_job *job) {
    const pyd_conv3x3_shape *s = job->shape;
    return div_up(ws_tiles(job->transforms->m, s->out_height, s->out_width),
                  4 * (size_t)job->ukernel->mr);
}

void pyd_wino_ws_input_task(void *context, uint32_t thread, size_t task) {
    (void)thread;
    const pyd_wino_ws_job *job = context;
    const pyd_conv3x3_shape *s = job->shape;
    const int32_t m = job->transforms->m;
    const size_t mr = job->ukernel->mr, tiles = ws_tiles(m, s->out_height, s->out_width);
    const size_t sv = tile_stride(alpha_of(m), (size_t)s->in_channels);
    const size_t first = task * 4 * mr, count = tiles - first < 4 * mr ? tiles - first : 4 * mr;
    const size_t rows = first + count == tiles ? div_up(count, mr) * mr : count;
    job->transforms->input(s, job->input, first, count, rows, sv,
                           (int32_t)div_up((size_t)s->out_width, (size_t)m), job->v + first * sv);
}

size_t pyd_wino_ws_init(pyd_wino_ws_job *job, int threads) {
    const pyd_conv3x3_shape *s = job->shape;
    const int32_t m = job->transforms->m;
    const size_t mr = job->ukernel->mr, nr = job->ukernel->nr;
    const size_t tiles = ws_tiles(m, s->out_height, s->out_width);
    const size_t blocks = div_up((size_t)s->out_channels, nr);
    job->splits = ws_splits(blocks, tiles, mr, threads);
    job->split_tiles = div_up(div_up(tiles, job->splits), mr) * mr;
    job->chunk_tiles = ws_chunk_tiles(m, s->in_channels, mr, nr, job->scratch_stride);
    return blocks * job->splits;
}

/* Task t: output block t / splits on its split of the tiles: the block's weights transformed
 * into this thread's L2, then chunk by chunk of tiles one GEMM a frequency and the output
 * transform of the block's channels. */
void pyd_wino_ws_task(void *context, uint32_t thread, size_t task) {
    const pyd_wino_ws_job *job = context;
    const pyd_conv3x3_shape *s = job->shape;
    const pyd_gemm_ukernel *uk = job->ukernel;
    const int32_t m = job->transforms->m;
    const size_t a = alpha_of(m), cin = (size_t)s->in_channels, cout = (size_t)s->out_channels;
    const size_t mr = uk->mr, nr = uk->nr, jb = task / job->splits;
    const size_t tiles = ws_tiles(m, s->out_height, s->out_width);
    const size_t sv = tile_stride(a, cin), ldm = ldm_of((int32_t)nr), sm = tile_stride(a, ldm);
    float *u = job->scratch + job->scratch_stride * thread;
    float *zeros = u + a * a * cin * nr;
    float *weights_scratch = u + ws_weights_floats(a, cin, nr);
    float *mbuf = weights_scratch + pyd_wino_weights_scratch_floats(m, (uint32_t)nr);
    for (size_t begin = 0; begin < cin; begin += WEIGHT_CHUNK) {
        const size_t end = begin + WEIGHT_CHUNK < cin ? begin + WEIGHT_CHUNK : cin;
        job->transforms->weights(job->raw + jb * cin * 9 * nr, nr, cin * nr, begin, end,
                                 weights_scratch, u);
    }
    memset(zeros, 0, nr * sizeof(float));
    /* The block's channels as a layer of their own: its bias and output slice. */
    pyd_conv3x3_shape block = *s;
    block.out_channels = (int32_t)(cout - jb * nr < nr ? cout - jb * nr : nr);
    const int32_t tiles_x = (int32_t)div_up((size_t)s->out_width, (size_t)m);
    const size_t lo = task % job->splits * job->split_tiles;
    const size_t hi = lo + job->split_tiles < tiles ? lo + job->split_tiles : tiles;
    for (size_t first = lo; first < hi; first += job->chunk_tiles) {
        const size_t count = hi - first < job->chunk_tiles ? hi - first : job->chunk_tiles;
        for (size_t f = 0; f < a * a; f++) {
            for (size_t r = 0; r < count; r += mr) {
                uk->fn(count - r < mr ? count - r : mr, (size_t)block.out_channels, cin,
                       job->v + (first + r) * sv + f * cin, sv, u + f * cin * nr, zeros,
                       mbuf + r * sm + f * ldm, sm, PYD_ACTIVATION_NONE, 0.0f);
            }
        }
        job->transforms->output(&block, mbuf, ldm, sm, first, count, tiles_x, job->bias + jb * nr,
                                job->output + jb * nr);
    }
}

/* The entry points for tests: the tile schedule, or (ws) the weights-stationary one. */
static int32_t winograd_run(int32_t m, int32_t ukernel, const pyd_conv3x3_shape *shape,
                            const float *input, const float *weights_oihw, const float *bias,
                            float *output, int32_t threads, int ws) {
    const pyd_gemm_ukernel *uk = pyd_gemm_ukernel_at(ukernel);
    if (uk == NULL || !pyd_isa_supported(uk->isa) || threads < 1 || (m != 2 && m != 4 && m != 6) ||
        shape->stride != 1 || shape->in_format != PYD_INPUT_F32 || shape->in_row_stride != 0) {
        return -1;
    }
    const pyd_wino_transforms *transforms = pyd_select_winograd(uk->isa, m);
    const size_t raw_floats = pyd_wino_raw_floats(shape->in_channels, shape->out_channels, uk->nr);
    /* The tile schedule's transformed weights, or this one's transformed input. */
    const size_t packed_floats =
        ws ? pyd_wino_ws_input_floats(m, shape->out_height, shape->out_width, shape->in_channels,
                                      uk->mr)
           : pyd_wino_packed_floats(m, shape->in_channels, shape->out_channels, uk->nr);
    const size_t conv_scratch =
        pyd_wino_scratch_floats(m, shape->in_channels, shape->out_channels, uk->mr);
    const size_t weights_scratch = pyd_wino_weights_scratch_floats(m, uk->nr);
    size_t per_thread = conv_scratch > weights_scratch ? conv_scratch : weights_scratch;
    if (ws) {
        /* At least one micro-kernel tile a chunk, where a model would not run this schedule. */
        const size_t least = ws_fixed_floats(m, (size_t)shape->in_channels, uk->nr) +
                             ws_tile_floats(m, uk->nr) * uk->mr;
        per_thread = per_thread > least ? per_thread : least;
    }
    /* The compact weights, the transformed ones (or input), then the scratch, each 64-byte
     * aligned. */
    const size_t packed_at = (raw_floats + 15) / 16 * 16;
    const size_t scratch_at = packed_at + (packed_floats + 15) / 16 * 16;
    float *raw = pyd_aligned_alloc((scratch_at + per_thread * (size_t)threads) * sizeof(float));
    if (raw == NULL) {
        return -1;
    }
    float *packed = raw + packed_at;
    pyd_wino_pack_raw(shape->in_channels, shape->out_channels, uk->nr, weights_oihw, raw);
    if (ws) {
        pyd_wino_ws_job job = {.transforms = transforms, .shape = shape, .ukernel = uk,
                               .input = input, .raw = raw, .bias = bias, .output = output,
                               .v = packed, .scratch = raw + scratch_at,
                               .scratch_stride = per_thread};
        pyd_threadpool_run((uint32_t)threads, pyd_wino_ws_input_task, &job,
                           pyd_wino_ws_input_init(&job));
        const size_t tasks = pyd_wino_ws_init(&job, threads);
        pyd_threadpool_run((uint32_t)threads, pyd_wino_ws_task, &job, tasks);
        pyd_aligned_free(raw);
        return 0;
    }
    pyd_wino_weights_job weights = {.transforms = transforms,
                                    .in_channels = shape->in_channels,
                                    .out_channels = shape->out_channels, .nr = uk->nr,
                                    .raw = raw, .packed = packed, .scratch = raw + scratch_at,
                                    .scratch_stride = per_thread};
    pyd_threadpool_run((uint32_t)threads, pyd_wino_weights_task, &weights,
                       pyd_wino_weights_job_init(&weights));
    pyd_wino_job job = {.transforms = transforms, .shape = shape, .ukernel = uk, .input = input,
                        .packed = packed, .bias = bias, .output = output,
                        .scratch = raw + scratch_at, .scratch_stride = per_thread};
    const size_t tasks = pyd_wino_job_init(&job, threads);
    pyd_threadpool_run((uint32_t)threads, pyd_wino_task, &job, tasks);
    pyd_aligned_free(raw);
    return 0;
}

int32_t pyd_conv3x3_winograd_run(int32_t m, int32_t ukernel, const pyd_conv3x3_shape *shape,
                                 const float *input, const float *weights_oihw, const float *bias,
                                 float *output, int32_t threads) {
    return winograd_run(m, ukernel, shape, input, weights_oihw, bias, output, threads, 0);
}

int32_t pyd_conv3x3_winograd_ws_run(int32_t m, int32_t ukernel, const pyd_conv3x3_shape *shape,
                                    const float *input, const float *weights_oihw,
                                    const float *bias, float *output, int32_t threads) {
    return winograd_run(m, ukernel, shape, input, weights_oihw, bias, output, threads, 1);
}
