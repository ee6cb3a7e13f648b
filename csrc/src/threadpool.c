/*
 * threadpool.c: see threadpool.h for what the pool does; this file is how, and why it is safe.
 *
 * State. A pool is a lock word, its thread count and a pointer to its crew: the workers of one
 * process and everything they share (the job, the counters they wait on, their handles). The
 * crew is a separate allocation so that a forked child can drop it whole and make a new one.
 *
 * A job. The caller (holding the pool's lock) writes fn, context and items, sets `done` to 0,
 * publishes the claim word (generation << 32 | items not yet claimed) with a release store, then
 * the generation into `epoch`, which the workers wait on, and wakes the sleepers. Every thread,
 * the caller included, then claims items by compare-and-swap on the claim word (item
 * items - remaining), runs them and increments `done`; the caller returns when `done` reaches
 * `items`.
 *
 * The races, and why each is harmless:
 *  1. A late worker: one that read `epoch` (or the claim word) of job g, was descheduled, and runs
 *     again after job g finished, maybe while the caller is writing job g + 1's fn, context and
 *     items. The worker reads those fields only after an acquire load of the claim word, and
 *     runs an item only after a compare-and-swap that expects that same word. The word holds the
 *     generation and the count of unclaimed items together, so a CAS expecting (g, r > 0)
 *     succeeds only while job g still has an unclaimed item, that is while it is unfinished: the
 *     item's completion, which job g waits for, comes after the worker's reads, and the caller
 *     writes job g + 1's fields only after that, so what the worker read is job g's. Otherwise
 *     the CAS fails, the worker sees another generation or no item left and goes back to waiting
 *     without using what it read. (The job fields are atomics, read relaxed, so the read that
 *     turns out stale is not a data race either.) Neither a plain fetch-and-add (a late worker
 *     would take an item of the next job without running it) nor a word holding the next index,
 *     compared with a separately read `items`, would do: a late worker could read job g + 1's
 *     larger count while the word still holds exhausted job g's last index, and claim past its
 *     end. (The pool's test of many tiny jobs found exactly that.)
 *  2. `done` of the wrong job: only a thread whose CAS succeeded increments `done`, so every
 *     increment of job g is one of job g's items, and all of them happen before the caller sees
 *     `done == items` and, later, resets `done` for job g + 1 (before its release store of the
 *     claim word, which the next job's CAS acquires).
 *  3. Lost wake-ups. A worker about to sleep increments `sleepers`, then re-reads `epoch`; the
 *     caller stores `epoch`, then reads `sleepers`. All four are sequentially consistent, so
 *     either the worker sees the new epoch or the caller sees the sleeper and wakes it; and the
 *     futex (or the condition variable's mutex) makes a wake that comes between the re-read and
 *     the sleep return at once. The caller's wait for `done` is the mirror image, with the flag
 *     `caller_asleep` and the thread that completes the last item.
 *  4. Wrap-around. Generations are 32 bits: a late worker would have to stall between its read of
 *     the claim word and its CAS for exactly 2^32 jobs (hours of back-to-back jobs) to be fooled.
 *     A worker asleep on `epoch` while it wraps to the same value misses jobs, which the other
 *     threads and the caller run: nothing waits for a particular worker.
 *  5. A wake sent for job g arriving during job g + 1 is spurious: every wait re-checks its word.
 *  6. Two callers: the lock word lets one job run at a time; a caller that finds it taken runs
 *     its items alone. A call made from inside an item finds the lock taken by its own process and
 *     does the same, so nesting cannot deadlock.
 *  7. Fork. The child has only the thread that called fork(); the lock word may name the parent
 *     (a parent thread was inside a job at the time) and the crew's futexes, mutex and condition
 *     variable may be mid-use by threads that do not exist here. The lock word holds the pid of
 *     the process whose thread owns it, so a child sees a pid that is not its own and takes the
 *     lock over (by CAS, so one of several child threads wins; the others see their own pid and
 *     run alone). The crew records the pid it was made in; a crew from another process is
 *     abandoned: its memory is freed, its synchronisation objects never used, not even destroyed,
 *     and its threads never joined; a new crew is created. (glibc recycles the vanished threads'
 *     stacks itself.)
 *     A pid does not always tell a child from its parent: the first process of a PID namespace
 *     (pid 1) that forks into a new PID namespace has a child that is pid 1 too, and a pid can be
 *     reused by a descendant. So, where the kernel has it (Linux 4.14 on), the lock word and a
 *     "this crew is ours" mark live in a page of their own advised MADV_WIPEONFORK, which every
 *     child sees as zeros: a free lock and no crew of its own, whatever its pid. Without it
 *     (kernels before 4.14, other systems, an emulator that accepts the advice and ignores it),
 *     the pid alone decides, and such a child runs its jobs alone, correctly (a lock word naming
 *     its pid, or the parent's crew taken for its own, whose workers are gone); but destroying
 *     the pool there joins the parent's worker handles, which glibc may have handed to the
 *     child's own new threads, and the condition-variable build can wait forever on the
 *     vanished waiters. Only that case, which the pid cannot see, remains.
 */
#define _GNU_SOURCE /* syscall(), futex, sched_getaffinity, pthread_sigmask, clock_gettime */

#include "threadpool.h"

#include <errno.h>
#include <fcntl.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>

#include <sys/mman.h>
#if defined(MADV_WIPEONFORK) && !defined(PYD_THREADPOOL_NO_WIPEONFORK)
#define USE_WIPEONFORK 1
#else
#define USE_WIPEONFORK 0
#endif

#if defined(__linux__) && !defined(PYD_THREADPOOL_NO_FUTEX)
#include <linux/futex.h>
#include <sys/syscall.h>
#define USE_FUTEX 1
#else
#define USE_FUTEX 0
#endif

/* How long a thread polls before it sleeps: long enough to bridge the gap between the layers of
 * one inference, short enough to give up a core quickly on a busy machine. */
#define SPIN_NS 50000u

/* A busy machine (more runnable threads than cores): when the caller, out of items, waits for a
 * straggler much longer than its own items took (a worker the OS descheduled while it held an
 * item), twice within STRAGGLER_WINDOW_NS, the next jobs of the pool run on the caller alone for
 * a while, after which a job tries the workers again. The while starts at SOLO_MIN_NS and
 * doubles, up to SOLO_MAX_NS, each time the stragglers come back right after it: one within the
 * window after it ends starts the next at once (waiting for a second cost another time slice a
 * try: beside one busy process, 2 threads took 0.91-1.07x the idle 1-thread time in six runs on
 * a Zen 5, 0.99-1.18x before); a second (CALM_NS) without one starts it over. A straggler costs
 * a whole time slice (milliseconds) at every layer, which made two threads slower than one
 * beside one busy process per core; one thread is never slower than that. Idle, a wait lasts at
 * most about one item; a lone long one (a hypervisor's pause) does not trigger the fallback.
 * Where the system's run queue also shows other threads on every core but one (one_core_left),
 * the caller alone has a core and the crew would share one: the first straggler starts the
 * fallback, and the first job after its end reads the run queue again and, if that is still so,
 * starts the next without trying the workers. Those tries (a straggler each) had cost 1.09-1.12x
 * the 1-thread time beside one busy process on a Zen 5; with the reading, 1.01-1.06x, as the
 * caller alone (four runs of 20 alternating rounds in one process). Beside one busy process per
 * core, where the crew's share beats the caller's, the reading says no and nothing changes. */
#define STRAGGLER_NS 1000000u
#define STRAGGLER_WINDOW_NS 100000000u
#define SOLO_MIN_NS 25000000u
#define SOLO_MAX_NS 400000000u
#define CALM_NS 1000000000u

/* Keeps the words that every thread writes on cache lines of their own. */
#define CACHE_LINE 64

typedef struct crew crew;

typedef struct worker {
    crew *crew;
    uint32_t thread;        /* its index, 1 .. workers */
    pthread_t handle;
} worker;

struct crew {
    /* Written by the claims of every thread. */
    _Alignas(CACHE_LINE) _Atomic uint64_t claim;    /* generation << 32 | items unclaimed */
    _Alignas(CACHE_LINE) _Atomic uint32_t done;     /* items finished in this job */
    _Atomic uint32_t caller_asleep;                 /* the caller sleeps on `done` */
    /* Read by the waiting workers; written by the caller once a job. */
    _Alignas(CACHE_LINE) _Atomic uint32_t epoch;    /* the last job's generation */
    _Atomic uint32_t sleepers;                      /* workers asleep (or about to be) on it */
    _Atomic int stop;
    _Atomic(pyd_task_fn) fn;
    _Atomic(void *) context;
    _Atomic uint32_t items;
    pid_t pid;              /* the process these workers live in */
    uint32_t workers;       /* created (the caller is not one) */
#if !USE_FUTEX
    pthread_mutex_t mutex;  /* only to sleep and wake: no state is read or written under it */
    pthread_cond_t cond;
#endif
    worker worker[];
};

/* The words a forked child must not inherit (race 7): in a page wiped at fork when the kernel
 * can, else in the pool itself. */
typedef struct process_words {
    _Atomic int owner;      /* 0, or the pid of the process whose thread is running a job */
    _Atomic int crew_here;  /* the pool's crew was made in this process */
} process_words;

struct pyd_threadpool {
    process_words *words;   /* the wiped page, or &pool->fallback */
    process_words fallback;
    size_t page;            /* the wiped page's size, 0 without one */
    _Atomic uint64_t solo_until;    /* now_ns() until which jobs run on the caller alone */
    _Atomic uint64_t straggled;     /* now_ns() of the last straggler, 0 for none */
    _Atomic uint64_t solo_ns;       /* the next fallback's length */
    _Atomic uint64_t crowd_until;   /* solo_until, if one_core_left started that fallback */
    uint32_t threads;
    /* Replaced only by the lock's holder. Atomic because a fork may copy the pool at any point of
     * a replacement, and the child must then see either no crew or a complete one. */
    _Atomic(crew *) crew;
};

/* ---------------------------------------------------------------- waiting */

static inline void cpu_relax(void) {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__) || defined(__arm__)
    __asm__ __volatile__("yield");
#endif
}

static uint64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

/* Polls `word` for up to SPIN_NS until (*word == value) equals `until_equal`; returns the last
 * value read, which the caller checks (a timeout returns a value that does not satisfy it). */
static uint32_t spin(_Atomic uint32_t *word, uint32_t value, int until_equal) {
    uint64_t deadline = 0;
    for (uint32_t n = 0;; n++) {
        const uint32_t v = atomic_load_explicit(word, memory_order_acquire);
        if ((v == value) == until_equal) {
            return v;
        }
        if (n % 16 == 0) { /* the clock is read every few polls: it costs more than a poll */
            const uint64_t t = now_ns();
            if (deadline == 0) {
                deadline = t + SPIN_NS;
            } else if (t >= deadline) {
                return v;
            }
        }
        cpu_relax();
    }
}

/* Sleeps while *word == value (returning early is allowed: callers loop). */
static void sleep_while(crew *c, _Atomic uint32_t *word, uint32_t value) {
#if USE_FUTEX
    (void)c;
    /* An _Atomic uint32_t is a plain 32-bit word on Linux targets. EINTR and EAGAIN (the word
     * already changed) just return. */
    syscall(SYS_futex, (uint32_t *)word, FUTEX_WAIT_PRIVATE, value, NULL, NULL, 0);
#else
    pthread_mutex_lock(&c->mutex);
    while (atomic_load(word) == value) {
        pthread_cond_wait(&c->cond, &c->mutex);
    }
    pthread_mutex_unlock(&c->mutex);
#endif
}

static void wake_all(crew *c, _Atomic uint32_t *word) {
#if USE_FUTEX
    (void)c;
    syscall(SYS_futex, (uint32_t *)word, FUTEX_WAKE_PRIVATE, INT32_MAX, NULL, NULL, 0);
#else
    (void)word; /* one condition variable serves both words; every waiter re-checks its own */
    pthread_mutex_lock(&c->mutex);
    pthread_cond_broadcast(&c->cond);
    pthread_mutex_unlock(&c->mutex);
#endif
}

/* A worker's wait for a job newer than `seen`; returns the epoch it saw. */
static uint32_t await_job(crew *c, uint32_t seen) {
    uint32_t e = spin(&c->epoch, seen, 0);
    while (e == seen) {
        atomic_fetch_add(&c->sleepers, 1);
        if (atomic_load(&c->epoch) == seen) { /* race 3 */
            sleep_while(c, &c->epoch, seen);
        }
        atomic_fetch_sub(&c->sleepers, 1);
        e = atomic_load_explicit(&c->epoch, memory_order_acquire);
    }
    return e;
}

/* The caller's wait for the last items that other threads are running. */
static void await_done(crew *c, uint32_t items) {
    uint32_t d = spin(&c->done, items, 1);
    while (d != items) {
        atomic_store(&c->caller_asleep, 1);
        d = atomic_load(&c->done); /* race 3, mirrored */
        if (d != items) {
            sleep_while(c, &c->done, d);
        }
        atomic_store(&c->caller_asleep, 0);
        d = atomic_load_explicit(&c->done, memory_order_acquire);
    }
}

/* ---------------------------------------------------------------- running items */

/* Claims and runs items of the job whose claim word was `claim` until none is left or the job is
 * no longer current (race 1); returns how many it ran. */
static uint32_t run_items(crew *c, uint64_t claim, pyd_task_fn fn, void *context, uint32_t items,
                          uint32_t thread) {
    const uint32_t generation = (uint32_t)(claim >> 32);
    uint32_t ran = 0;
    for (;;) {
        const uint32_t remaining = (uint32_t)claim;
        if ((uint32_t)(claim >> 32) != generation || remaining == 0) {
            return ran;
        }
        /* acquire: the item sees what the caller wrote before publishing the job */
        if (!atomic_compare_exchange_weak_explicit(&c->claim, &claim, claim - 1,
                                                   memory_order_acquire, memory_order_relaxed)) {
            continue; /* `claim` now holds the current word */
        }
        fn(context, thread, items - remaining);
        ran++;
        /* seq_cst: the increment, then the read of the flag (race 3) */
        if (atomic_fetch_add(&c->done, 1) + 1 == items && atomic_load(&c->caller_asleep)) {
            wake_all(c, &c->done);
        }
        claim = atomic_load_explicit(&c->claim, memory_order_relaxed);
    }
}

static void *worker_main(void *argument) {
    const worker *w = argument;
    crew *c = w->crew;
    uint32_t seen = 0;
    for (;;) {
        seen = await_job(c, seen);
        if (atomic_load_explicit(&c->stop, memory_order_acquire)) {
            return NULL;
        }
        const uint64_t claim = atomic_load_explicit(&c->claim, memory_order_acquire);
        run_items(c, claim, atomic_load_explicit(&c->fn, memory_order_relaxed),
                  atomic_load_explicit(&c->context, memory_order_relaxed),
                  atomic_load_explicit(&c->items, memory_order_relaxed), w->thread);
    }
}

/* ---------------------------------------------------------------- crews */

/* A crew of up to `wanted` workers in this process (fewer if pthread_create fails); NULL only
 * when out of memory. */
static crew *crew_create(uint32_t wanted, pid_t pid) {
    const size_t bytes = sizeof(crew) + (size_t)wanted * sizeof(worker);
    crew *c = aligned_alloc(CACHE_LINE, (bytes + CACHE_LINE - 1) / CACHE_LINE * CACHE_LINE);
    if (c == NULL) {
        return NULL;
    }
    atomic_init(&c->claim, 0);
    atomic_init(&c->done, 0);
    atomic_init(&c->caller_asleep, 0);
    atomic_init(&c->epoch, 0);
    atomic_init(&c->sleepers, 0);
    atomic_init(&c->stop, 0);
    atomic_init(&c->fn, NULL);
    atomic_init(&c->context, NULL);
    atomic_init(&c->items, 0);
    c->pid = pid;
    c->workers = 0;
#if !USE_FUTEX
    if (pthread_mutex_init(&c->mutex, NULL) != 0) {
        free(c);
        return NULL;
    }
    if (pthread_cond_init(&c->cond, NULL) != 0) {
        pthread_mutex_destroy(&c->mutex);
        free(c);
        return NULL;
    }
#endif
    /* Workers start with every signal blocked, so that signals meant for the process reach the
     * embedding program's own threads, never a compute thread. */
    sigset_t all, saved;
    sigfillset(&all);
    const int masked = pthread_sigmask(SIG_SETMASK, &all, &saved) == 0;
    for (uint32_t i = 0; i < wanted; i++) {
        worker *w = &c->worker[i];
        w->crew = c;
        w->thread = i + 1;
        if (pthread_create(&w->handle, NULL, worker_main, w) != 0) {
            break; /* fewer threads: the others (and the caller) run every item */
        }
        c->workers++;
    }
    if (masked) {
        pthread_sigmask(SIG_SETMASK, &saved, NULL);
    }
    return c;
}

/* Stops and joins the workers of a crew of this process, and frees it. */
static void crew_destroy(crew *c) {
    atomic_store_explicit(&c->stop, 1, memory_order_release);
    atomic_fetch_add(&c->epoch, 1);
    wake_all(c, &c->epoch);
    for (uint32_t i = 0; i < c->workers; i++) {
        pthread_join(c->worker[i].handle, NULL);
    }
#if !USE_FUTEX
    pthread_cond_destroy(&c->cond);
    pthread_mutex_destroy(&c->mutex);
#endif
    free(c);
}

/* ---------------------------------------------------------------- the pool */

/* A page that forked children see as zeros, or NULL (`*size` 0) if this system has none. */
static process_words *wiped_page(size_t *size) {
    *size = 0;
#if USE_WIPEONFORK
    const long page = sysconf(_SC_PAGESIZE);
    const size_t bytes = page >= (long)sizeof(process_words) ? (size_t)page : 4096;
    void *p = mmap(NULL, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (p == MAP_FAILED) {
        return NULL;
    }
    if (madvise(p, bytes, MADV_WIPEONFORK) != 0) { /* a kernel before 4.14: the pid decides */
        munmap(p, bytes);
        return NULL;
    }
    *size = bytes;
    return p; /* zeros: a free lock, no crew */
#else
    return NULL;
#endif
}

/* 1 if the pool's crew was made in this process (`self`): its workers are alive here. */
static int crew_is_ours(const pyd_threadpool *pool, const crew *c, pid_t self) {
    return c != NULL && c->pid == self && atomic_load(&pool->words->crew_here);
}

pyd_threadpool *pyd_threadpool_create(uint32_t threads) {
    pyd_threadpool *pool = malloc(sizeof *pool);
    if (pool == NULL) {
        return NULL;
    }
    atomic_init(&pool->fallback.owner, 0);
    atomic_init(&pool->fallback.crew_here, 0);
    pool->words = &pool->fallback;
    pool->page = 0;
    atomic_init(&pool->solo_until, 0);
    atomic_init(&pool->straggled, 0);
    atomic_init(&pool->solo_ns, SOLO_MIN_NS);
    atomic_init(&pool->crowd_until, 0);
    pool->threads = threads > 0 ? threads : 1;
    crew *c = NULL;
    if (pool->threads > 1) {
        process_words *page = wiped_page(&pool->page);
        if (page != NULL) {
            pool->words = page;
        }
        c = crew_create(pool->threads - 1, getpid());
        if (c == NULL) {
            if (pool->page > 0) {
                munmap(page, pool->page);
            }
            free(pool);
            return NULL;
        }
        atomic_store(&pool->words->crew_here, 1);
    }
    atomic_init(&pool->crew, c);
    return pool;
}

void pyd_threadpool_destroy(pyd_threadpool *pool) {
    if (pool == NULL) {
        return;
    }
    crew *c = atomic_load(&pool->crew);
    if (c != NULL) {
        if (crew_is_ours(pool, c, getpid())) {
            crew_destroy(c);
        } else {
            free(c); /* race 7: a parent's crew, abandoned */
        }
    }
    if (pool->page > 0) {
        munmap(pool->words, pool->page);
    }
    free(pool);
}

uint32_t pyd_threadpool_threads(const pyd_threadpool *pool) {
    return pool != NULL ? pool->threads : 1;
}

/* Takes the lock for this process; 0 if another thread of this process holds it. */
static int try_lock(pyd_threadpool *pool, pid_t self) {
    _Atomic int *owner = &pool->words->owner;
    int held = atomic_load_explicit(owner, memory_order_relaxed);
    for (;;) {
        if (held == (int)self) {
            return 0;
        }
        /* 0 (free), or another process's pid (held at fork time: race 7) */
        if (atomic_compare_exchange_weak_explicit(owner, &held, (int)self,
                                                  memory_order_acquire, memory_order_relaxed)) {
            return 1;
        }
    }
}

int pyd_threadpool_parse_runnable(const char *text, uint32_t *runnable) {
    /* "0.52 0.58 0.59 2/123 4567": the fourth field's numerator (proc(5), /proc/loadavg) */
    const char *p = text;
    for (int field = 0; field < 3; field++) {
        while (*p == ' ') {
            p++;
        }
        if (*p == '\0' || *p == ' ') {
            return 0;
        }
        while (*p != '\0' && *p != ' ') {
            p++;
        }
    }
    while (*p == ' ') {
        p++;
    }
    uint64_t n = 0;
    const char *digits = p;
    while (*p >= '0' && *p <= '9' && n <= UINT32_MAX) {
        n = 10 * n + (uint64_t)(*p - '0');
        p++;
    }
    if (p == digits || *p != '/' || n > UINT32_MAX) {
        return 0;
    }
    *runnable = (uint32_t)n;
    return 1;
}

int pyd_threadpool_one_core_left(uint32_t runnable, uint32_t own, uint32_t cpus) {
    /* Others hold every core but one: the caller alone has a core, two threads share one. */
    const uint32_t others = runnable > own ? runnable - own : 0;
    return cpus >= 2 && others >= 1 && others == cpus - 1;
}

/* 1 if, by the system's run queue now, exactly one core is left to the pool; 0 if not or if the
 * system does not say (not Linux, no /proc or a sandbox that refuses to open it, a process
 * allowed fewer CPUs than are online, which the run queue counts all of). The pool's own
 * runnable threads are the caller and the workers not asleep; a worker that fell asleep during
 * the reading makes that count unsure, and the reading is taken again. Read only after a
 * straggler or at the end of a fallback, so the CPUs are looked up each time (affinity can
 * change). */
static int one_core_left(crew *c) {
#if defined(__linux__)
    const long online = sysconf(_SC_NPROCESSORS_ONLN);
    if (online < 2 || online > INT32_MAX || pyd_threadpool_cpus() != (uint32_t)online) {
        return 0;
    }
    /* No job is published while the lock is held, so a worker only goes from polling to asleep,
     * once: a reading during which one did is taken again, at most once a worker. */
    for (uint32_t attempt = 0; attempt <= c->workers && attempt < 8; attempt++) {
        const uint32_t asleep = atomic_load(&c->sleepers);
        const int fd = open("/proc/loadavg", O_RDONLY | O_CLOEXEC);
        if (fd < 0) {
            return 0;
        }
        char text[128];
        const ssize_t n = read(fd, text, sizeof text - 1);
        close(fd);
        uint32_t runnable;
        if (n <= 0) {
            return 0;
        }
        text[n] = '\0';
        if (!pyd_threadpool_parse_runnable(text, &runnable)) {
            return 0;
        }
        if (atomic_load(&c->sleepers) == asleep) {
            const uint32_t own = 1 + (c->workers > asleep ? c->workers - asleep : 0);
            return pyd_threadpool_one_core_left(runnable, own, (uint32_t)online);
        }
    }
    return 0;
#else
    (void)c;
    return 0;
#endif
}

/* Starts a fallback to the caller alone at time `now`, for the current length, and doubles the
 * next one's (up to SOLO_MAX_NS). */
static void fall_back(pyd_threadpool *pool, uint64_t now, uint64_t length) {
    atomic_store_explicit(&pool->solo_until, now + length, memory_order_relaxed);
    length = 2 * length < SOLO_MAX_NS ? 2 * length : SOLO_MAX_NS;
    atomic_store_explicit(&pool->solo_ns, length, memory_order_relaxed);
}

/* A straggler at time `now` (the pool's lock held): the second within the window, or the first
 * where one core is left to the pool, starts a fallback to the caller alone (see STRAGGLER_NS). */
static void straggler(pyd_threadpool *pool, crew *c, uint64_t now) {
    const uint64_t last = atomic_load_explicit(&pool->straggled, memory_order_relaxed);
    atomic_store_explicit(&pool->straggled, now, memory_order_relaxed);
    uint64_t length = atomic_load_explicit(&pool->solo_ns, memory_order_relaxed);
    if (last == 0 || now - last > CALM_NS) {
        length = SOLO_MIN_NS;
    }
    /* One core left; else the second within the window, or the first right after a fallback
     * ended. */
    const uint64_t until = atomic_load_explicit(&pool->solo_until, memory_order_relaxed);
    if (one_core_left(c)) {
        fall_back(pool, now, length);
        atomic_store_explicit(&pool->crowd_until, now + length, memory_order_relaxed);
    } else if ((last != 0 && now - last <= STRAGGLER_WINDOW_NS) ||
               (until != 0 && now >= until && now - until <= STRAGGLER_WINDOW_NS)) {
        fall_back(pool, now, length);
        atomic_store_explicit(&pool->crowd_until, 0, memory_order_relaxed);
    } else {
        atomic_store_explicit(&pool->solo_ns, length, memory_order_relaxed);
    }
}

/* Whether the caller runs this job alone (the pool's lock held, `now` its start): during a
 * fallback, and after one that began because one core was left to the pool, while that is still
 * so (read once, by the first job after its end). */
static int still_alone(pyd_threadpool *pool, crew *c, uint64_t now) {
    const uint64_t until = atomic_load_explicit(&pool->solo_until, memory_order_relaxed);
    if (now < until) {
        return 1;
    }
    if (until == 0 || atomic_load_explicit(&pool->crowd_until, memory_order_relaxed) != until) {
        return 0;
    }
    atomic_store_explicit(&pool->crowd_until, 0, memory_order_relaxed);
    if (!one_core_left(c)) {
        return 0;
    }
    const uint64_t length = atomic_load_explicit(&pool->solo_ns, memory_order_relaxed);
    fall_back(pool, now, length);
    atomic_store_explicit(&pool->crowd_until, now + length, memory_order_relaxed);
    return 1;
}

static void run_alone(pyd_task_fn fn, void *context, size_t items) {
    for (size_t i = 0; i < items; i++) {
        fn(context, 0, i);
    }
}

void pyd_threadpool_parallelize(pyd_threadpool *pool, pyd_task_fn fn, void *context,
                                size_t items) {
    /* (More than 2^32 - 1 items, which the claim word cannot count, also run on the caller.) */
    if (pool == NULL || pool->threads < 2 || items < 2 || items > UINT32_MAX) {
        run_alone(fn, context, items);
        return;
    }
    const pid_t self = getpid();
    if (!try_lock(pool, self)) {
        run_alone(fn, context, items); /* race 6 */
        return;
    }
    crew *c = atomic_load(&pool->crew);
    if (!crew_is_ours(pool, c, self)) { /* first job in a forked child (or after out of memory) */
        atomic_store(&pool->words->crew_here, 0);
        atomic_store(&pool->crew, NULL); /* before the free: a fork from here on sees no crew */
        free(c);
        c = crew_create(pool->threads - 1, self);
        atomic_store(&pool->crew, c);
        atomic_store(&pool->words->crew_here, c != NULL);
        atomic_store_explicit(&pool->solo_until, 0, memory_order_relaxed); /* a new process */
        atomic_store_explicit(&pool->straggled, 0, memory_order_relaxed);
        atomic_store_explicit(&pool->solo_ns, SOLO_MIN_NS, memory_order_relaxed);
        atomic_store_explicit(&pool->crowd_until, 0, memory_order_relaxed);
    }
    const uint64_t start = c != NULL && c->workers > 0 ? now_ns() : 0;
    if (c == NULL || c->workers == 0 || still_alone(pool, c, start)) {
        run_alone(fn, context, items);
    } else {
        const uint32_t generation = atomic_load_explicit(&c->epoch, memory_order_relaxed) + 1;
        const uint64_t claim = (uint64_t)generation << 32 | (uint32_t)items;
        atomic_store_explicit(&c->fn, fn, memory_order_relaxed);
        atomic_store_explicit(&c->context, context, memory_order_relaxed);
        atomic_store_explicit(&c->items, (uint32_t)items, memory_order_relaxed);
        atomic_store_explicit(&c->done, 0, memory_order_relaxed);
        atomic_store_explicit(&c->claim, claim, memory_order_release);
        atomic_store(&c->epoch, generation);
        if (atomic_load(&c->sleepers) > 0) {
            wake_all(c, &c->epoch);
        }
        const uint32_t mine = run_items(c, claim, fn, context, (uint32_t)items, 0);
        const uint64_t out_of_items = now_ns();
        await_done(c, (uint32_t)items);
        const uint64_t end = now_ns(), waited = end - out_of_items;
        if (mine > 0 && waited > STRAGGLER_NS && waited > 3 * ((out_of_items - start) / mine)) {
            straggler(pool, c, end);
        }
    }
    atomic_store_explicit(&pool->words->owner, 0, memory_order_release);
}

void pyd_threadpool_run(uint32_t threads, pyd_task_fn fn, void *context, size_t items) {
    pyd_threadpool *pool = threads > 1 && items > 1 ? pyd_threadpool_create(threads) : NULL;
    pyd_threadpool_parallelize(pool, fn, context, items);
    pyd_threadpool_destroy(pool);
}

uint32_t pyd_threadpool_cpus(void) {
#if defined(__linux__)
    cpu_set_t set;
    if (sched_getaffinity(0, sizeof set, &set) == 0 && CPU_COUNT(&set) > 0) {
        return (uint32_t)CPU_COUNT(&set); /* what taskset, cpusets and containers allow */
    }
#endif
    const long n = sysconf(_SC_NPROCESSORS_ONLN);
    return n > 0 ? (uint32_t)n : 1;
}
