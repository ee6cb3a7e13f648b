/* test_threadpool.c: the library's thread pool (src/threadpool.c). Every item runs exactly once,
 * on a valid thread index, never twice at once on one index, with the results of a serial loop,
 * at 1..8 threads; thousands of tiny jobs in a row (a late worker touching a finished job shows
 * as an item run while its job is inactive, or twice); concurrent and nested callers; every
 * thread really running (a rendezvous that only completes when all of them hold an item at
 * once); fork after a job and during one, in the child and a grandchild, and into a new PID
 * namespace where the child has its parent's pid (1), each child reaped with
 * a timeout so that a hang fails instead of blocking; pthread_create failures, injected
 * through the link (-Wl,--wrap=pthread_create, see the Makefile), at creation and in a child;
 * and the busy-machine fallback to the caller alone after stragglers, at the first one beside
 * busy processes on every core but one (read from /proc/loadavg, whose parsing is tested too).
 *
 * Neither ThreadSanitizer nor qemu-user 7.2 supports threads created in the child of a
 * multi-threaded fork, so there the fork tests are skipped (fork_unsupported); they run in the
 * plain and AddressSanitizer builds. */
#define _GNU_SOURCE /* fork, waitpid, nanosleep, sched_yield, clock_gettime under -std=c11 */

#include <errno.h>
#include <fcntl.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/wait.h>
#if defined(__linux__)
#include <sys/prctl.h>
#endif
#include <time.h>
#include <unistd.h>

#include "../src/threadpool.h"
#include "check.h"
#include "suites.h"

#if defined(__SANITIZE_THREAD__)
#define UNDER_TSAN 1
#elif defined(__has_feature)
#if __has_feature(thread_sanitizer)
#define UNDER_TSAN 1
#endif
#endif
#ifndef UNDER_TSAN
#define UNDER_TSAN 0
#endif

#define MAX_THREADS 8
/* Long enough for 8 threads on a loaded 2-core machine under a sanitizer or qemu; a test only
 * waits this long when it is about to fail. */
#define WAIT_SECONDS 60

/* ---------------------------------------------------------------- pthread_create failures */

int __real_pthread_create(pthread_t *thread, const pthread_attr_t *attr, void *(*start)(void *),
                          void *argument);
int __wrap_pthread_create(pthread_t *thread, const pthread_attr_t *attr, void *(*start)(void *),
                          void *argument);

/* -1: every pthread_create goes through; n >= 0: the next n succeed, then each fails. */
static _Atomic int creates_left = -1;
static _Atomic int creates_refused;

int __wrap_pthread_create(pthread_t *thread, const pthread_attr_t *attr, void *(*start)(void *),
                          void *argument) {
    int left = atomic_load(&creates_left);
    while (left >= 0) {
        if (left == 0) {
            atomic_fetch_add(&creates_refused, 1);
            return EAGAIN;
        }
        if (atomic_compare_exchange_weak(&creates_left, &left, left - 1)) {
            break;
        }
    }
    return __real_pthread_create(thread, attr, start, argument);
}

static void limit_creates(int n) {
    atomic_store(&creates_refused, 0);
    atomic_store(&creates_left, n);
}

/* ---------------------------------------------------------------- helpers */

static double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static uint64_t mix(uint64_t x) { /* splitmix64's finaliser */
    x += 0x9E3779B97F4A7C15u;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9u;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBu;
    return x ^ (x >> 31);
}

/* An item's result. Every seventh item takes a hundred times longer, so that items are still
 * running on other threads when the caller runs out of items to claim. */
static uint64_t expected_out(uint64_t seed, size_t item) {
    uint64_t v = seed ^ item;
    for (int r = 0, rounds = item % 7 == 6 ? 2000 : 20; r < rounds; r++) {
        v = mix(v);
    }
    return v;
}

/* A job that records how each item ran. */
typedef struct count_job {
    uint32_t threads;
    uint64_t seed;
    _Atomic uint32_t *hits;         /* per item */
    uint64_t *out;                  /* per item, plain writes: the pool must order them */
    _Atomic int busy[MAX_THREADS];  /* an item of this thread index is running */
    _Atomic int active;             /* the call that owns this job has not returned */
    _Atomic int stale, bad_thread, overlap;
} count_job;

static void count_item(void *context, uint32_t thread, size_t item) {
    count_job *j = context;
    if (!atomic_load(&j->active)) {
        atomic_store(&j->stale, 1);
    }
    if (thread >= j->threads || thread >= MAX_THREADS) {
        atomic_store(&j->bad_thread, 1);
        return;
    }
    if (atomic_exchange(&j->busy[thread], 1)) {
        atomic_store(&j->overlap, 1);
    }
    atomic_fetch_add(&j->hits[item], 1);
    j->out[item] = expected_out(j->seed, item);
    atomic_store(&j->busy[thread], 0);
}

/* Runs a counting job of `items` on `pool` and returns the number of problems, each printed. */
static int run_count_job(pyd_threadpool *pool, size_t items, uint64_t seed, const char *what) {
    count_job j;
    memset(&j, 0, sizeof j);
    j.threads = pyd_threadpool_threads(pool);
    j.seed = seed;
    j.hits = calloc(items + 1, sizeof *j.hits);
    j.out = calloc(items + 1, sizeof *j.out);
    if (j.hits == NULL || j.out == NULL) {
        free((void *)j.hits);
        free(j.out);
        fprintf(stderr, "    %s: out of memory\n", what);
        return 1;
    }
    atomic_store(&j.active, 1);
    pyd_threadpool_parallelize(pool, count_item, &j, items);
    atomic_store(&j.active, 0);
    int problems = 0;
    size_t wrong_hits = 0, wrong_out = 0;
    for (size_t i = 0; i < items; i++) {
        wrong_hits += atomic_load(&j.hits[i]) != 1;
        wrong_out += j.out[i] != expected_out(seed, i);
    }
    if (wrong_hits != 0 || wrong_out != 0) {
        fprintf(stderr, "    %s: %zu items: %zu not run exactly once, %zu results differ from "
                        "the serial loop\n", what, items, wrong_hits, wrong_out);
        problems++;
    }
    if (atomic_load(&j.stale) || atomic_load(&j.bad_thread) || atomic_load(&j.overlap)) {
        fprintf(stderr, "    %s: stale item %d, thread index out of range %d, two items on "
                        "one index at once %d\n", what, atomic_load(&j.stale),
                atomic_load(&j.bad_thread), atomic_load(&j.overlap));
        problems++;
    }
    free((void *)j.hits);
    free(j.out);
    return problems;
}

/* Waits (yielding) until *word >= at_least; 0 if WAIT_SECONDS pass first. */
static int wait_for(_Atomic uint32_t *word, uint32_t at_least) {
    const double deadline = now_seconds() + WAIT_SECONDS;
    while (atomic_load(word) < at_least) {
        if (now_seconds() > deadline) {
            return 0;
        }
        sched_yield();
    }
    return 1;
}

/* Each item counts itself in `arrived`, then waits until *gate >= open_at: with gate = &arrived a
 * rendezvous of open_at items running at once, with another word a job held until released. */
typedef struct gate_job {
    _Atomic uint32_t arrived;
    _Atomic uint32_t *gate;
    uint32_t open_at;
    _Atomic int timed_out;
} gate_job;

static void gate_item(void *context, uint32_t thread, size_t item) {
    (void)thread;
    (void)item;
    gate_job *g = context;
    atomic_fetch_add(&g->arrived, 1);
    if (!wait_for(g->gate, g->open_at)) {
        atomic_store(&g->timed_out, 1);
    }
}

/* 0 if `threads` threads ran `threads` items of one job at the same time. */
static int run_meet(pyd_threadpool *pool, uint32_t threads, const char *what) {
    gate_job m = {0, NULL, threads, 0};
    m.gate = &m.arrived;
    pyd_threadpool_parallelize(pool, gate_item, &m, threads);
    if (atomic_load(&m.timed_out)) {
        fprintf(stderr, "    %s: %u threads did not all run at once\n", what, threads);
        return 1;
    }
    return 0;
}

static int in_child(int (*fn)(void *), void *arg);

static void *no_op(void *argument) { return argument; }

static int child_creates_a_thread(void *argument) {
    (void)argument;
    /* An emulator that fails here says so on stderr: the skip message says it better. */
    const int null = open("/dev/null", O_WRONLY);
    if (null >= 0) {
        dup2(null, STDERR_FILENO);
    }
    pthread_t t;
    return pthread_create(&t, NULL, no_op, NULL) != 0 || pthread_join(t, NULL) != 0;
}

/* 1 (after marking the test skipped) if threads cannot be created in the child of a
 * multi-threaded fork here, whatever the pool does: under ThreadSanitizer, and under qemu-user
 * 7.2, which aborts in that case (found by trying, with plain pthread_create, so that on real
 * hardware the pool's own tests always run). */
static int fork_unsupported(void) {
    if (UNDER_TSAN) {
        check_skip("ThreadSanitizer does not support threads created after a multi-threaded fork");
        return 1;
    }
    static int known = -1; /* the answer does not change within a run */
    if (known < 0) {
        pyd_threadpool *pool = pyd_threadpool_create(2); /* a live worker at the fork */
        known = pool != NULL && in_child(child_creates_a_thread, NULL) == 0;
        pyd_threadpool_destroy(pool);
    }
    if (!known) {
        check_skip("this platform (qemu-user?) cannot create a thread in the child of a "
                   "multi-threaded fork, even without the pool");
    }
    return !known;
}

/* Runs fn(arg) in a child process (exit status 0 if it returned 0) and reaps it within
 * WAIT_SECONDS; returns the child's exit status, or -1 (after killing it) on a hang or crash. */
static int in_child(int (*fn)(void *), void *arg) {
    fflush(stdout);
    fflush(stderr);
    const pid_t pid = fork();
    if (pid < 0) {
        return -1;
    }
    if (pid == 0) {
        _exit(fn(arg) == 0 ? 0 : 1);
    }
    const double deadline = now_seconds() + WAIT_SECONDS;
    int status = 0;
    for (;;) {
        const pid_t done = waitpid(pid, &status, WNOHANG);
        if (done == pid) {
            return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
        }
        if (done < 0 || now_seconds() > deadline) {
            fprintf(stderr, "    the child did not finish within %d s: killed\n", WAIT_SECONDS);
            kill(pid, SIGKILL);
            waitpid(pid, &status, 0);
            return -1;
        }
        const struct timespec pause = {0, 5000000};
        nanosleep(&pause, NULL);
    }
}

/* ---------------------------------------------------------------- tests */

static void test_every_item_once(void) {
    const size_t counts[] = {0, 1, 2, 3, 7, 8, 9, 64, 1000, 4099};
    for (uint32_t threads = 1; threads <= MAX_THREADS; threads++) {
        pyd_threadpool *pool = pyd_threadpool_create(threads);
        if (!CHECK(pool != NULL)) {
            continue;
        }
        CHECK(pyd_threadpool_threads(pool) == threads);
        for (size_t c = 0; c < sizeof counts / sizeof counts[0]; c++) {
            char what[64];
            snprintf(what, sizeof what, "%u threads, %zu items", threads, counts[c]);
            CHECK_MSG(run_count_job(pool, counts[c], 11 + c, what) == 0, "%s", what);
        }
        pyd_threadpool_destroy(pool);
    }
    /* No pool: the caller runs everything. */
    CHECK(pyd_threadpool_threads(NULL) == 1);
    CHECK(run_count_job(NULL, 100, 3, "NULL pool") == 0);
    pyd_threadpool_destroy(NULL);
}

static void test_all_threads_run(void) {
    for (uint32_t threads = 2; threads <= MAX_THREADS; threads++) {
        pyd_threadpool *pool = pyd_threadpool_create(threads);
        if (CHECK(pool != NULL)) {
            CHECK_MSG(run_meet(pool, threads, "pool") == 0, "%u threads", threads);
            pyd_threadpool_destroy(pool);
        }
    }
}

/* Back-to-back jobs of a few items, alternating between two contexts, so that a worker that
 * wakes late for one job meets the next one's (race hunting; most telling under TSan). */
static void test_tiny_jobs_in_a_row(void) {
    const uint32_t thread_counts[] = {2, 3, 8};
    for (size_t t = 0; t < sizeof thread_counts / sizeof thread_counts[0]; t++) {
        const uint32_t threads = thread_counts[t];
        pyd_threadpool *pool = pyd_threadpool_create(threads);
        if (!CHECK(pool != NULL)) {
            continue;
        }
        const int jobs = threads > 4 ? 2000 : 10000;
        int problems = 0;
        for (int job = 0; job < jobs && problems == 0; job++) {
            problems += run_count_job(pool, 1 + (size_t)job % (2 * threads + 1), (uint64_t)job,
                                      "tiny job");
        }
        CHECK_MSG(problems == 0, "%u threads: a tiny job went wrong", threads);
        pyd_threadpool_destroy(pool);
    }
}

typedef struct caller_args {
    pyd_threadpool *pool;
    int problems;
} caller_args;

static void *caller_main(void *argument) {
    caller_args *a = argument;
    for (int job = 0; job < 300; job++) {
        a->problems += run_count_job(a->pool, 5 + (size_t)job % 40, (uint64_t)job, "concurrent");
    }
    return NULL;
}

/* An item that calls the pool it runs on: the inner call runs alone, as thread 0. */
typedef struct nested_job {
    pyd_threadpool *pool;
    _Atomic int problems;
} nested_job;

static void nested_item(void *context, uint32_t thread, size_t item) {
    (void)thread;
    nested_job *n = context;
    atomic_fetch_add(&n->problems, run_count_job(n->pool, 10 + item, item, "nested"));
}

static void test_concurrent_and_nested_callers(void) {
    pyd_threadpool *pool = pyd_threadpool_create(3);
    if (!CHECK(pool != NULL)) {
        return;
    }
    caller_args args[3];
    pthread_t handles[3];
    int started = 0;
    for (int i = 0; i < 3; i++) {
        args[i] = (caller_args){pool, 0};
        started += CHECK(pthread_create(&handles[i], NULL, caller_main, &args[i]) == 0);
    }
    for (int i = 0; i < started; i++) {
        pthread_join(handles[i], NULL);
        CHECK_MSG(args[i].problems == 0, "concurrent caller %d", i);
    }
    nested_job n = {pool, 0};
    pyd_threadpool_parallelize(pool, nested_item, &n, 12);
    CHECK(atomic_load(&n.problems) == 0);
    pyd_threadpool_destroy(pool);
}

/* What a forked child checks: every thread runs, jobs are right, and so in a grandchild. */
typedef struct child_args {
    pyd_threadpool *pool;
    uint32_t threads;       /* that must run at once in the child */
    int grandchild;         /* fork once more from the child, after its jobs */
} child_args;

static int child_main(void *argument) {
    child_args *a = argument;
    int problems = run_meet(a->pool, a->threads, "child");
    for (int job = 0; job < 200; job++) {
        problems += run_count_job(a->pool, 1 + (size_t)job % 50, (uint64_t)job, "child");
    }
    if (a->grandchild) {
        child_args g = *a;
        g.grandchild = 0;
        if (in_child(child_main, &g) != 0) {
            fprintf(stderr, "    the grandchild failed\n");
            problems++;
        }
    }
    pyd_threadpool_destroy(a->pool);
    return problems;
}

/* The child frees a pool it inherited without ever using it. */
static int child_destroy_only(void *argument) {
    pyd_threadpool_destroy(argument);
    return 0;
}

static void test_fork_after_job(void) {
    if (fork_unsupported()) {
        return;
    }
    for (uint32_t threads = 2; threads <= 4; threads++) {
        pyd_threadpool *pool = pyd_threadpool_create(threads);
        if (!CHECK(pool != NULL)) {
            continue;
        }
        CHECK(run_count_job(pool, 100, 1, "parent") == 0);
        CHECK(run_meet(pool, threads, "parent") == 0);
        child_args a = {pool, threads, 1};
        CHECK_MSG(in_child(child_main, &a) == 0, "%u threads: the forked child failed", threads);
        CHECK(in_child(child_destroy_only, pool) == 0);
        /* The parent's pool is untouched by its children. */
        CHECK(run_meet(pool, threads, "parent after fork") == 0);
        CHECK(run_count_job(pool, 1000, 2, "parent after fork") == 0);
        pyd_threadpool_destroy(pool);
    }
}

/* Holds the pool (and its lock) with a job until the job's gate opens. */
typedef struct hold_args {
    pyd_threadpool *pool;
    gate_job *job;
    uint32_t items;
} hold_args;

static void *hold_main(void *argument) {
    hold_args *a = argument;
    pyd_threadpool_parallelize(a->pool, gate_item, a->job, a->items);
    return NULL;
}

/* Fork while another thread of the parent is inside a job: the child inherits a lock that no
 * thread of its own holds, and workers that are mid-job in the parent. */
static void test_fork_during_job(void) {
    if (fork_unsupported()) {
        return;
    }
    const uint32_t threads = 3;
    pyd_threadpool *pool = pyd_threadpool_create(threads);
    if (!CHECK(pool != NULL)) {
        return;
    }
    _Atomic uint32_t release = 0;
    gate_job job = {0, &release, 1, 0};
    hold_args args = {pool, &job, threads};
    pthread_t holder;
    if (!CHECK(pthread_create(&holder, NULL, hold_main, &args) == 0)) {
        pyd_threadpool_destroy(pool);
        return;
    }
    CHECK(wait_for(&job.arrived, threads));
    child_args a = {pool, threads, 0};
    CHECK_MSG(in_child(child_main, &a) == 0, "the child forked during a job failed");
    /* Meanwhile the parent's own caller runs alone on the busy pool. */
    CHECK(run_count_job(pool, 50, 9, "beside the held job") == 0);
    atomic_store(&release, 1);
    pthread_join(holder, NULL);
    CHECK(!atomic_load(&job.timed_out));
    CHECK(run_meet(pool, threads, "parent after the held job") == 0);
    pyd_threadpool_destroy(pool);
}

#if defined(__linux__)
/* ---- a child with its parent's pid: a PID namespace's first process (pid 1) that forks into a
 * new PID namespace, whose first process is pid 1 too. Only the memory wiped at fork can tell
 * the two apart. Needs PID namespaces (root, or user namespaces). */

static int is_pid_one(void *argument) {
    (void)argument;
    return getpid() != 1;
}

/* 0 if this process's next child goes into a new PID namespace (as root, or through a user
 * namespace where those are allowed). */
static int unshare_pid_namespace(void) {
    return unshare(CLONE_NEWPID) != 0 && unshare(CLONE_NEWUSER | CLONE_NEWPID) != 0;
}

/* 0 if this process can fork a child into a new PID namespace, where it is pid 1. */
static int try_pid_namespace(void *argument) {
    (void)argument;
    return unshare_pid_namespace() != 0 || in_child(is_pid_one, NULL) != 0;
}

/* In a process that is pid 1: forks into a new PID namespace, so that the child is pid 1. */
static int in_same_pid_child(int (*fn)(void *), void *arg) {
    if (getpid() != 1 || unshare(CLONE_NEWPID) != 0) {
        fprintf(stderr, "    pid %d: could not make a PID namespace\n", (int)getpid());
        return -1;
    }
    return in_child(fn, arg);
}

static int same_pid_child_main(void *argument) {
    if (getpid() != 1) {
        fprintf(stderr, "    the child is pid %d, not its parent's pid 1\n", (int)getpid());
        return 1;
    }
    return child_main(argument);
}

/* What a pid-1 parent does before its one fork into a new PID namespace (a process can unshare
 * that only once, and cannot make threads after it: the kernel refuses CLONE_THREAD). */
typedef struct same_pid_args {
    uint32_t threads;
    int during_job;         /* fork while another thread holds the pool with a job */
} same_pid_args;

static int same_pid_parent(void *argument) {
    const same_pid_args *s = argument;
    pyd_threadpool *pool = pyd_threadpool_create(s->threads);
    if (pool == NULL) {
        return 1;
    }
    int problems = run_meet(pool, s->threads, "pid 1");
    _Atomic uint32_t release = 0;
    gate_job job = {0, &release, 1, 0};
    hold_args held = {pool, &job, s->threads};
    pthread_t holder;
    if (s->during_job) {
        if (pthread_create(&holder, NULL, hold_main, &held) != 0) {
            pyd_threadpool_destroy(pool);
            return problems + 1;
        }
        problems += !wait_for(&job.arrived, s->threads);
    }
    child_args a = {pool, s->threads, 1};
    if (in_same_pid_child(same_pid_child_main, &a) != 0) {
        fprintf(stderr, "    the child with its parent's pid, forked %s a job, failed\n",
                s->during_job ? "during" : "after");
        problems++;
    }
    if (s->during_job) {
        atomic_store(&release, 1);
        pthread_join(holder, NULL);
    }
    problems += run_meet(pool, s->threads, "pid 1 after its child");
    pyd_threadpool_destroy(pool);
    return problems;
}

static int in_first_pid_namespace(void *argument) {
    if (unshare_pid_namespace() != 0) {
        return 1;
    }
    return in_child(same_pid_parent, argument); /* that child is pid 1 */
}

#if defined(MADV_WIPEONFORK) && !defined(PYD_THREADPOOL_NO_WIPEONFORK)
static int child_sees_zero(void *argument) { return *(volatile int *)argument != 0; }
#endif

/* 1 if a forked child sees a page advised MADV_WIPEONFORK as zeros (tried: an emulator can
 * accept the advice and ignore it), which the pool needs to tell such a child apart, and the
 * pool is built to use it. */
static int wipe_on_fork_available(void) {
#if defined(MADV_WIPEONFORK) && !defined(PYD_THREADPOOL_NO_WIPEONFORK)
    const size_t bytes = 4096;
    void *p = mmap(NULL, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (p == MAP_FAILED) {
        return 0;
    }
    int ok = madvise(p, bytes, MADV_WIPEONFORK) == 0;
    *(volatile int *)p = 42;
    ok = ok && in_child(child_sees_zero, p) == 0;
    munmap(p, bytes);
    return ok;
#else
    return 0;
#endif
}

static void test_fork_same_pid(void) {
    if (fork_unsupported()) {
        return;
    }
    if (!wipe_on_fork_available()) {
        check_skip("no MADV_WIPEONFORK here (Linux before 4.14, or an emulator): such a child "
                   "runs alone");
        return;
    }
    if (in_child(try_pid_namespace, NULL) != 0) {
        check_skip("PID namespaces are not available here (unshare refused)");
        return;
    }
    for (int during_job = 0; during_job <= 1; during_job++) {
        same_pid_args s = {3, during_job};
        CHECK_MSG(in_child(in_first_pid_namespace, &s) == 0,
                  "a child with its parent's pid, forked %s a job, did not run every thread, or "
                  "hung", during_job ? "during" : "after");
    }
}

#else
static void test_fork_same_pid(void) { check_skip("PID namespaces are Linux's"); }
#endif

static int child_without_threads(void *argument) {
    limit_creates(0); /* this process's pthread_create fails from here on */
    child_args *a = argument;
    int problems = run_meet(a->pool, 1, "child without threads");
    problems += run_count_job(a->pool, 300, 4, "child without threads");
    problems += atomic_load(&creates_refused) == 0; /* the rebuild must have tried */
    pyd_threadpool_destroy(a->pool);
    return problems;
}

static void test_pthread_create_failure(void) {
    const uint32_t threads = 4;
    for (int allowed = 0; allowed < (int)threads - 1; allowed++) {
        limit_creates(allowed);
        pyd_threadpool *pool = pyd_threadpool_create(threads);
        const int refused = atomic_load(&creates_refused);
        limit_creates(-1);
        if (!CHECK(pool != NULL)) {
            continue;
        }
        CHECK_MSG(refused >= 1, "%d allowed: no pthread_create was refused", allowed);
        CHECK(pyd_threadpool_threads(pool) == threads); /* indices stay 0..3 */
        CHECK_MSG(run_meet(pool, 1 + (uint32_t)allowed, "fewer threads") == 0, "%d workers",
                  allowed);
        CHECK_MSG(run_count_job(pool, 1000, 5, "fewer threads") == 0, "%d workers", allowed);
        pyd_threadpool_destroy(pool);
    }
    /* A forked child whose rebuild cannot create any thread. */
    if (fork_unsupported()) {
        return;
    }
    pyd_threadpool *pool = pyd_threadpool_create(threads);
    if (CHECK(pool != NULL)) {
        CHECK(run_meet(pool, threads, "parent") == 0);
        child_args a = {pool, 1, 0};
        CHECK_MSG(in_child(child_without_threads, &a) == 0, "the child without threads failed");
        pyd_threadpool_destroy(pool);
    }
}

/* A job whose item on a worker sleeps (a worker the OS descheduled while it held an item): the
 * caller, out of items, waits for it; the second such wait within 100 ms makes the pool run its
 * next jobs on the caller alone for a while (threadpool.c, SOLO_MIN_NS), then on every thread
 * again. */
typedef struct straggler_job {
    _Atomic int worker_started;
    _Atomic uint32_t on_worker;
} straggler_job;

static void straggler_item(void *context, uint32_t thread, size_t item) {
    (void)item;
    straggler_job *j = context;
    if (thread != 0) {
        atomic_store(&j->worker_started, 1);
        const struct timespec pause = {0, 40 * 1000 * 1000};
        nanosleep(&pause, NULL);
        return;
    }
    /* The caller's item waits (bounded) for a worker to hold the other one; none comes while the
     * pool already runs on the caller alone. */
    const double deadline = now_seconds() + 2.0;
    while (!atomic_load(&j->worker_started) && now_seconds() < deadline) {
        sched_yield();
    }
}

static void where_item(void *context, uint32_t thread, size_t item) {
    (void)item;
    straggler_job *j = context;
    if (thread != 0) {
        atomic_fetch_add(&j->on_worker, 1);
    }
    /* 100 us of work, time for an idle worker to wake and take some */
    const double end = now_seconds() + 1e-4;
    while (now_seconds() < end) {
    }
}

/* One straggler job: whether a worker held its item (else the pool ran it on the caller). */
static int straggle(pyd_threadpool *pool, straggler_job *j) {
    atomic_store(&j->worker_started, 0);
    atomic_store(&j->on_worker, 0);
    pyd_threadpool_parallelize(pool, straggler_item, j, 2);
    return atomic_load(&j->worker_started);
}

static int workers_run_again(pyd_threadpool *pool);

static void test_busy_machine_falls_back_to_the_caller(void) {
    pyd_threadpool *pool = pyd_threadpool_create(2);
    if (pool == NULL) {
        CHECK_MSG(0, "no pool");
        return;
    }
    /* On a loaded host a worker of the test can straggle by itself and start the fallback before
     * the test means to; the scenario is then set up again once the pool has been calm for a
     * second (threadpool.c, CALM_NS). */
    int set_up = 0;
    for (int attempt = 0; attempt < 5 && !set_up; attempt++) {
        if (attempt > 0) {
            const struct timespec calm = {1, 200 * 1000 * 1000};
            nanosleep(&calm, NULL);
        }
        straggler_job j = {0, 0};
        if (!straggle(pool, &j)) {
            continue;
        }
        /* One straggler alone is not a busy machine: the workers still run. */
        pyd_threadpool_parallelize(pool, where_item, &j, 64);
        if (atomic_load(&j.on_worker) == 0 || !straggle(pool, &j)) {
            continue;
        }
        /* A second within 100 ms is: right after it, every item on the caller. */
        set_up = 1;
        pyd_threadpool_parallelize(pool, where_item, &j, 64);
        CHECK_MSG(atomic_load(&j.on_worker) == 0, "%u of 64 items ran on a worker",
                  (unsigned)atomic_load(&j.on_worker));
    }
    if (set_up) {
        /* Later, the worker runs items again. (Polled for up to a second rather than met at a
         * rendezvous: should the host's own threads fill the run queue when the straggler
         * comes, one_core_left extends the fallback once more, and a rendezvous would wait for
         * the worker in vain.) */
        const struct timespec later = {0, 300 * 1000 * 1000};
        nanosleep(&later, NULL);
        CHECK_MSG(workers_run_again(pool) != 0, "after the fallback, the worker ran nothing");
    } else {
        check_skip("the host kept the test's own workers from running as the scenario needs");
    }
    pyd_threadpool_destroy(pool);
}

static void test_parse_runnable(void) {
    static const struct {
        const char *text;
        int ok;
        uint32_t runnable;
    } cases[] = {
        {"0.52 0.58 0.59 2/123 4567\n", 1, 2},
        {"12.00 9.31 4.07 17/2048 99", 1, 17},
        {"0.00 0.00 0.00 0/1 1", 1, 0},
        {"0.00  0.00 0.00   4294967295/5 1", 1, 4294967295u},
        {"0.00 0.00 0.00 4294967296/5 1", 0, 0},
        {"0.00 0.00 0.00 99999999999999999999999/5 1", 0, 0},
        {"0.00 0.00 0.00 /5 1", 0, 0},
        {"0.00 0.00 0.00 x/5 1", 0, 0},
        {"0.00 0.00 0.00 5 1", 0, 0},
        {"0.00 0.00 0.00 5", 0, 0},
        {"0.00 0.00 0.00", 0, 0},
        {"0.00 0.00", 0, 0},
        {"", 0, 0},
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        uint32_t runnable = 12345;
        const int ok = pyd_threadpool_parse_runnable(cases[i].text, &runnable);
        CHECK_MSG(ok == cases[i].ok, "'%s': %d", cases[i].text, ok);
        CHECK_MSG(runnable == (ok ? cases[i].runnable : 12345u), "'%s': %u", cases[i].text,
                  (unsigned)runnable);
    }
}

static void test_one_core_left(void) {
    static const uint32_t cases[][4] = {
        /* runnable, own, cpus: one core left? */
        {2, 1, 2, 1}, /* one busy process beside the caller on 2 cores */
        {3, 2, 2, 1}, /* the same, with a worker runnable too */
        {1, 1, 2, 0}, /* the pool alone */
        {0, 1, 2, 0}, /* a count taken before the caller ran */
        {3, 1, 2, 0}, /* one busy process per core: the workers' share is worth more */
        {4, 1, 4, 1},
        {3, 1, 4, 0}, /* two cores left: not the caller alone */
        {5, 1, 4, 0},
        {2, 1, 1, 0},
        {2, 1, 0, 0},
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        const int left = pyd_threadpool_one_core_left(cases[i][0], cases[i][1], cases[i][2]);
        CHECK_MSG(left == (int)cases[i][3], "runnable %u, own %u, cpus %u: %d", cases[i][0],
                  cases[i][1], cases[i][2], left);
    }
}

/* Spins, runnable all the time, until killed: by the test, or by the kernel when the test dies
 * (else after 30 s). */
static void busy_child_main(pid_t parent) {
#if defined(__linux__)
    prctl(PR_SET_PDEATHSIG, SIGKILL);
#endif
    if (getppid() != parent) { /* the test died before the line above */
        _exit(0);
    }
    const double end = now_seconds() + 30.0;
    while (now_seconds() < end) {
    }
    _exit(0);
}

/* The threads runnable now by /proc/loadavg, or UINT32_MAX. */
static uint32_t runnable_now(void) {
    char text[128];
    const int fd = open("/proc/loadavg", O_RDONLY);
    if (fd < 0) {
        return UINT32_MAX;
    }
    const ssize_t n = read(fd, text, sizeof text - 1);
    close(fd);
    uint32_t runnable;
    if (n <= 0) {
        return UINT32_MAX;
    }
    text[n] = '\0';
    return pyd_threadpool_parse_runnable(text, &runnable) ? runnable : UINT32_MAX;
}

/* A worker's item that stays runnable (spinning) for 40 ms: a straggler the OS could run. */
static void spinning_straggler_item(void *context, uint32_t thread, size_t item) {
    (void)item;
    straggler_job *j = context;
    if (thread != 0) {
        atomic_store(&j->worker_started, 1);
        const double end = now_seconds() + 0.04;
        while (now_seconds() < end) {
        }
        return;
    }
    const double deadline = now_seconds() + 2.0;
    while (!atomic_load(&j->worker_started) && now_seconds() < deadline) {
        sched_yield();
    }
}

/* The online CPUs if the busy-machine tests can run here (Linux's /proc/loadavg, 2-8 online
 * CPUs, all of them this process's, threads after fork), else 0 after marking the test skipped. */
static uint32_t crowd_cpus(void) {
    const long online = sysconf(_SC_NPROCESSORS_ONLN);
    if (online < 2 || online > 8 || pyd_threadpool_cpus() != (uint32_t)online ||
        runnable_now() == UINT32_MAX) {
        check_skip("needs /proc/loadavg and 2-8 online CPUs, all of them this process's");
        return 0;
    }
    return fork_unsupported() ? 0 : (uint32_t)online;
}

/* Starts n busy processes; returns how many started. */
static uint32_t start_busy(pid_t *busy, uint32_t n) {
    const pid_t parent = getpid();
    for (uint32_t i = 0; i < n; i++) {
        fflush(stdout);
        fflush(stderr);
        busy[i] = fork();
        if (busy[i] < 0) {
            return i;
        }
        if (busy[i] == 0) {
            busy_child_main(parent);
        }
    }
    return n;
}

static void stop_busy(const pid_t *busy, uint32_t n) {
    for (uint32_t i = 0; i < n; i++) {
        kill(busy[i], SIGKILL);
        waitpid(busy[i], NULL, 0);
    }
}

/* 1 if, after a pause for the pool's worker to fall asleep, the run queue holds `runnable`
 * threads. */
static int settled_at(uint32_t runnable) {
    const struct timespec settle = {0, 5 * 1000 * 1000};
    nanosleep(&settle, NULL);
    return runnable_now() == runnable;
}

/* Runs `items` where_items on the pool; whether every one ran on the caller. */
static int all_on_caller(pyd_threadpool *pool, size_t items) {
    straggler_job j = {0, 0};
    pyd_threadpool_parallelize(pool, where_item, &j, items);
    return atomic_load(&j.on_worker) == 0;
}

/* Polls, for up to 3 s, until a job of the pool runs an item on a worker: 1 if one did, else 0
 * (after marking the test skipped if other threads were runnable then, -1). */
static int workers_run_again(pyd_threadpool *pool) {
    const double deadline = now_seconds() + 3.0;
    while (now_seconds() < deadline) {
        if (!all_on_caller(pool, 64)) {
            return 1;
        }
        const struct timespec pause = {0, 10 * 1000 * 1000};
        nanosleep(&pause, NULL);
    }
    if (runnable_now() > 1) {
        check_skip("other threads kept the run queue full after the busy processes");
        return -1;
    }
    return 0;
}

/* Beside busy processes on every core but one, a fresh pool's first straggler starts the
 * fallback (the rule of two within 100 ms would not yet), the fallback is extended when it ends
 * while they run, and once they are gone the workers run again. An attempt counts only if the
 * run queue held just the busy processes and the test before and after each step; other
 * threads that come and go (a loaded host) make attempts not count, and a test with no attempt
 * that counts in ten skips. It fails on two attempts that count and fail, with none that passes. */
static void test_one_core_left_falls_back_at_once(void) {
    const uint32_t cpus = crowd_cpus();
    if (cpus == 0) {
        return;
    }
    pid_t busy[8];
    const uint32_t started = start_busy(busy, cpus - 1);
    int counted = 0, failed = 0, passed = 0, fell_back = 0, extended = 0;
    pyd_threadpool *pool = NULL;
    for (int attempt = 0; attempt < 10 && started == cpus - 1 && !passed && failed < 2;
         attempt++) {
        pyd_threadpool_destroy(pool);
        pool = pyd_threadpool_create(2);
        if (pool == NULL) {
            CHECK_MSG(0, "no pool");
            break;
        }
        straggler_job j = {0, 0};
        if (run_meet(pool, 2, "before the straggler") != 0 || !settled_at(cpus)) {
            continue;
        }
        pyd_threadpool_parallelize(pool, spinning_straggler_item, &j, 2);
        if (!atomic_load(&j.worker_started)) {
            continue;
        }
        const int first = all_on_caller(pool, 64);
        if (!settled_at(cpus)) {
            continue;
        }
        /* Past the first fallback (25 ms), still beside the busy processes. */
        const struct timespec pause = {0, 40 * 1000 * 1000};
        nanosleep(&pause, NULL);
        if (runnable_now() != cpus) {
            continue;
        }
        const int second = all_on_caller(pool, 64);
        if (!settled_at(cpus)) {
            continue;
        }
        counted++;
        fell_back = first;
        extended = second;
        passed = first && second;
        failed += !passed;
    }
    stop_busy(busy, started);
    if (counted == 0) {
        check_skip("the run queue never held just the busy processes and the test");
    } else {
        CHECK_MSG(passed || fell_back,
                  "one straggler beside %u busy processes did not start the fallback", cpus - 1);
        CHECK_MSG(passed || !fell_back || extended,
                  "the fallback was not extended beside busy processes");
    }
    if (passed) {
        /* Alone again: the extended fallback (50 ms) ends, finds no busy process, and the
         * workers run again. */
        CHECK_MSG(workers_run_again(pool) != 0, "the workers ran nothing once alone again");
    }
    pyd_threadpool_destroy(pool);
}

const test_case threadpool_tests[] = {
    {"every_item_once", test_every_item_once},
    {"all_threads_run", test_all_threads_run},
    {"tiny_jobs_in_a_row", test_tiny_jobs_in_a_row},
    {"concurrent_and_nested_callers", test_concurrent_and_nested_callers},
    {"fork_after_job", test_fork_after_job},
    {"fork_during_job", test_fork_during_job},
    {"fork_same_pid", test_fork_same_pid},
    {"pthread_create_failure", test_pthread_create_failure},
    {"busy_machine_falls_back_to_the_caller", test_busy_machine_falls_back_to_the_caller},
    {"parse_runnable", test_parse_runnable},
    {"one_core_left", test_one_core_left},
    {"one_core_left_falls_back_at_once", test_one_core_left_falls_back_at_once},
    {NULL, NULL},
};
