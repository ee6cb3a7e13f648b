/*
 * threadpool.h: the library's own thread pool (internal; pthreads and C11 atomics).
 *
 * A pool of N threads: the thread that calls pyd_threadpool_parallelize is thread 0 and N - 1
 * workers are created with the pool. A call runs fn(context, thread, item) once for every item,
 * items are claimed one at a time from a shared counter by whichever thread is running (so a
 * thread the OS deschedules holds up at most the one item it has claimed), and the call returns
 * as soon as every item is done, without waiting for workers that have not looked at the job yet.
 *
 * Waiting: a worker that has no item spins for a few tens of microseconds (with the CPU's pause
 * hint), so that back-to-back calls (the layers of one inference) cost no system call, then
 * sleeps on a futex (Linux) or a condition variable (elsewhere); the caller waits for the last
 * items the same way. No thread spins for long on a core that another thread needs. On a busy
 * machine a worker can be descheduled while it holds an item, and the caller then waits a whole
 * time slice for it: when such a wait (over a millisecond and three times the caller's own
 * items) comes twice within 100 ms, the pool runs its jobs on the caller alone for 25 ms, then
 * tries every thread again, the next fallback twice as long (up to 400 ms) while the stragglers
 * keep coming (so two threads are not slower than one beside a busy process per core). On Linux,
 * where the run queue (/proc/loadavg, read after such a wait) shows other threads holding every
 * core but one, the first such wait starts the fallback, and at its end the queue is read again:
 * while that is still so, the next fallback starts without trying the workers. The items and the
 * results are the same either way.
 *
 * Ownership: the model owns one pool, created at load with the model's thread count, and every
 * inference on the model uses it (see internal.h). One job runs on a pool at a time: a caller that
 * finds the pool busy with another thread's job runs its own items alone, as thread 0, instead of
 * waiting, so concurrent inferences on a shared model never block one another and each keeps its
 * own workspace (whose per-thread scratch is indexed by `thread`). A pool in every workspace
 * would give concurrent inferences a full set of threads each, but pydnet_infer_frame_in_buffer
 * has no workspace object and must allocate nothing, not even on its first call, so the threads
 * have to exist before it is called: the model is the one object that does.
 *
 * After creation the pool allocates nothing, with one exception: fork. A child process has only
 * the thread that called fork(), so the pool records the process its workers belong to, and the
 * first call in another process abandons the old workers' state (memory copied from the parent,
 * which it frees without touching any lock a vanished thread may hold) and creates a new set of
 * workers there. The lock and a "this crew is ours" mark live in a page advised MADV_WIPEONFORK
 * where the kernel has it, so a child whose pid equals its parent's is told apart as well. No
 * pthread_atfork handler and no global state are needed for this.
 *
 * A failed pthread_create leaves the pool with fewer workers (down to none: the caller alone);
 * nothing aborts. Threads may have indices up to pyd_threadpool_threads() - 1 whatever the number
 * actually running.
 */
#ifndef PYD_THREADPOOL_H
#define PYD_THREADPOOL_H

#include <stddef.h>
#include <stdint.h>

typedef struct pyd_threadpool pyd_threadpool;

/* One item of a job: `thread` (0 .. threads - 1) tells which per-thread scratch to use; two
 * items of one call with the same `thread` never run at the same time. */
typedef void (*pyd_task_fn)(void *context, uint32_t thread, size_t item);

/* A pool of `threads` threads in all (the caller included; 0 counts as 1). NULL only when out of
 * memory. The result is owned by the caller: free it with pyd_threadpool_destroy. */
pyd_threadpool *pyd_threadpool_create(uint32_t threads);

/* Stops and joins the workers, then frees the pool. NULL is accepted. No job may be running. */
void pyd_threadpool_destroy(pyd_threadpool *pool);

/* The thread count the pool was created with (1 for NULL): an upper bound on `thread` + 1. */
uint32_t pyd_threadpool_threads(const pyd_threadpool *pool);

/* Runs fn(context, thread, item) for item = 0 .. items - 1, each exactly once, on the pool's
 * threads and the caller, and returns when all are done; every write of an item happens before
 * the return. With a NULL pool, a pool of one thread, or a pool busy with another job (another
 * thread's, or the one this call is made from inside), the caller runs every item itself, as
 * thread 0 of this call. `context` is not kept. */
void pyd_threadpool_parallelize(pyd_threadpool *pool, pyd_task_fn fn, void *context,
                                size_t items);

/* pyd_threadpool_parallelize on a pool of `threads` made for this call and destroyed after it
 * (the caller alone if it cannot be made): for callers without a pool of their own, such as the
 * kernels' test entry points and pydnet_resize_image. */
void pyd_threadpool_run(uint32_t threads, pyd_task_fn fn, void *context, size_t items);

/* The busy-machine rule's two parts, for the tests. pyd_threadpool_parse_runnable reads the
 * threads runnable now from the NUL-terminated text of /proc/loadavg (the numerator of its fourth
 * field, "runnable/total"): 1 and *runnable on success, 0 if the text is not in that form. pyd_threadpool_one_core_left: 1 if,
 * of `runnable` threads on `cpus` CPUs, the `own` threads of the pool aside, the others hold
 * every core but one (at least one of them), else 0. */
int pyd_threadpool_parse_runnable(const char *text, uint32_t *runnable);
int pyd_threadpool_one_core_left(uint32_t runnable, uint32_t own, uint32_t cpus);

/* The number of CPUs this process may run on (its affinity mask, else the CPUs online), at
 * least 1: the default thread count. */
uint32_t pyd_threadpool_cpus(void);

#endif /* PYD_THREADPOOL_H */
