"""Depth for a whole data set on a Ray cluster: the local batch runner's jobs, spread over actors.

The driver expands the inputs into jobs (``batch.expand``, the same output names as the local
command), puts the weights into Ray's object store once, and starts one actor per
``cpus_per_worker`` CPUs of each node. Each actor loads the model once and runs chunks of jobs
with the local pipelined runner (``batch.run``), reading the inputs and writing the outputs
itself: the driver sends paths and receives counts, never frames. So the outputs are the local
command's, byte for byte, and the inputs and the output folder must be paths that every node
sees (a shared file system).

Faults: actors are started with ``max_restarts=-1``, so Ray restarts one whose process dies (it
loads the model again from the object store); the driver resubmits the chunks that were on it,
up to ``max_attempts`` times each, and names them in its report. Outputs are written atomically
under deterministic names, so a retried input is rewritten whole, never duplicated nor left
half-written; what a killed attempt left (hidden ``.NAME.*.tmp`` files) is removed at the end,
when the driver also checks that every input has its one output.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import signal
import sys
import threading
import time
import warnings
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from . import batch
from .errors import (
    InvalidInputError,
    PyDNetError,
    UntrainedModelWarning,
    WeightsIOError,
    import_optional,
    shown,
)
from .model import load_bytes

CHUNK = 16  # images per task: enough to amortise a task's round trip and keep the pipeline busy
DEPTH = 2  # tasks queued per actor, so that it never waits for the driver between two
PROGRESS_PERIOD = 10.0  # seconds between progress lines when stderr is not a terminal


def require_ray() -> Any:
    """The ray module, or a MissingDependencyError that says how to install it."""
    return import_optional("ray", "running on a Ray cluster (--ray)", "ray", "ray")


class DepthWorker:
    """A Ray actor: the model, loaded once from the weights in the object store with
    ``threads`` threads, and the local batch runner for the chunks of jobs it is given."""

    def __init__(self, weights: bytes, threads: int, allow_large_images: bool) -> None:
        from PIL import Image

        from .media import allow_large_images as lift_limit

        if allow_large_images:
            lift_limit()
        # As the command line does: images between Pillow's limit and twice it are refused too.
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UntrainedModelWarning)  # the driver has said so
            self.model = load_bytes(weights, threads, source="the weights from the driver")

    def ready(self) -> str:
        """The id of the actor's node, once the model is loaded."""
        import ray

        return ray.get_runtime_context().get_node_id()

    def run(self, jobs: Sequence[batch.Job], options: batch.Options) -> batch.Summary:
        # Failures come back in the summary, for the driver to report.
        return batch.run(
            jobs, self.model, options, progress=False, report=_quiet, remove_stale=False
        )


def _quiet(message: str) -> None:
    pass


@dataclass
class ClusterSummary(batch.Summary):
    """The local runner's counts over the whole cluster, with what the faults cost: the inputs
    resubmitted after their worker died (input -> attempts it took), the workers that died, and
    the partial files their deaths left (removed). ``seconds`` runs from the first worker ready
    to the last result; ``startup`` is the time before (Ray, the actors, the model)."""

    workers: int = 0
    nodes: int = 0
    startup: float = 0.0
    retried: dict[str, int] = field(default_factory=dict)
    worker_deaths: int = 0
    removed_partial: int = 0

    def text(self) -> str:
        lines = [
            f"{super().text()}; {self.workers} worker{'s' * (self.workers != 1)} on "
            f"{self.nodes} node{'s' * (self.nodes != 1)}, {self.startup:.1f} s to start"
        ]
        if self.worker_deaths:
            line = f"{self.worker_deaths} worker death{'s' * (self.worker_deaths != 1)}: "
            if self.retried:
                line += f"{len(self.retried)} inputs resubmitted ({_names(self.retried)})"
            else:
                line += "no input was resubmitted"
            if self.removed_partial:
                line += f", {self.removed_partial} partial files removed"
            lines.append(line)
        if self.failures:
            lines.append(f"failed: {_names(dict(self.failures))}")
        return "\n".join(lines)


def _names(items: dict[str, Any], limit: int = 10) -> str:
    names = list(items)
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(shown(n) for n in names[:limit]) + more


class _Progress:
    """Frames done and frames per second on the driver: a tqdm bar on a terminal, else a line
    every PROGRESS_PERIOD seconds (what a submitted job's log shows)."""

    def __init__(self, frames: list[int], progress: bool | None) -> None:
        self.frames = frames  # of each chunk
        self.bar = batch.progress_bar(frames, progress)
        self.lines = self.bar is None and progress is not False
        self.total, self.done = sum(frames), 0
        self.start = self.last = time.perf_counter()

    def chunk_done(self, chunk: int) -> None:
        self.done += self.frames[chunk]
        if self.bar is not None:
            self.bar.update(self.frames[chunk])
            return
        now = time.perf_counter()
        if self.lines and now - self.last >= PROGRESS_PERIOD:
            self.last = now
            rate = self.done / (now - self.start)
            print(f"{self.done}/{self.total} frames, {rate:.1f} frames/s", file=sys.stderr)

    def write(self, message: str) -> None:
        if self.bar is not None:
            self.bar.write(message)
        else:
            print(message, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _weights_image(weights: str | os.PathLike[str] | bytes | None) -> bytes:
    if isinstance(weights, (bytes, bytearray)):
        return bytes(weights)
    if weights is None:
        from .bundled import bundled_weights

        return bundled_weights()
    try:
        return Path(weights).read_bytes()
    except OSError as e:
        raise WeightsIOError(f"cannot read weights file {os.fspath(weights)!r}: {e}") from None


def _chunks(jobs: Sequence[batch.Job], size: int) -> list[list[batch.Job]]:
    """Consecutive images in chunks of ``size``; each video alone (it is long already)."""
    chunks: list[list[batch.Job]] = []
    for job in jobs:
        if job.kind == "video" or not chunks or len(chunks[-1]) >= size:
            chunks.append([job])
            if job.kind == "video":
                chunks.append([])
        else:
            chunks[-1].append(job)
    return [c for c in chunks if c]


def _worker_slots(ray: Any, cpus_per_worker: int) -> int:
    """As many workers of cpus_per_worker CPUs as the alive nodes hold."""
    return sum(
        int(n["Resources"].get("CPU", 0) // cpus_per_worker) for n in ray.nodes() if n["Alive"]
    )


def _has_output(job: batch.Job) -> bool:
    """A file at the job's output name, or for frames written one by one, frames 0..n-1."""
    if not job.per_frame:
        return os.path.isfile(job.output)
    try:
        names = os.listdir(job.output)
    except OSError:
        return False
    pattern = re.compile(r"(\d{6})" + re.escape(batch.EXTENSIONS[job.fmt]))
    indices = sorted(int(m.group(1)) for m in map(pattern.fullmatch, names) if m)
    return bool(indices) and indices == list(range(len(indices)))


def run(
    inputs: Sequence[str],
    output: str,
    address: str | None = None,
    *,
    fmt: str | None = None,
    weights: str | os.PathLike[str] | bytes | None = None,
    options: batch.Options | None = None,
    **kwargs: Any,
) -> ClusterSummary:
    """Depth for ``inputs`` into ``output`` on a Ray cluster, as ``python -m pydnet_engine
    INPUT... -o OUTPUT --ray [ADDRESS]`` does. address: "auto", "ray://HOST:PORT" or
    "HOST:PORT" of a running cluster; None does as ray.init() does ($RAY_ADDRESS, else a cluster
    started on this machine, else a new local instance). weights: a weights.bin path or image
    (None: the bundled model). Other keyword arguments as for run_jobs."""
    jobs = batch.expand(inputs, output, fmt)
    return run_jobs(jobs, weights, options or batch.Options(), address=address, **kwargs)


def run_jobs(
    jobs: Sequence[batch.Job],
    weights: str | os.PathLike[str] | bytes | None,
    options: batch.Options,
    *,
    address: str | None = None,
    cpus_per_worker: int = 1,
    workers: int | None = None,
    chunk: int = CHUNK,
    max_attempts: int = 3,
    allow_large_images: bool = False,
    progress: bool | None = None,
    report: Callable[[str], None] | None = None,
) -> ClusterSummary:
    """Runs jobs (from batch.expand) on a Ray cluster; see the module's docstring.

    workers: at most this many actors (None: as many as the nodes' CPUs hold). chunk: images per
    task. max_attempts: the tries of a chunk whose worker dies before it fails for good.
    progress: as for batch.run. report: where failures are said (stderr by default). The model
    is checked on the driver first (size, level), so that a bad option fails before Ray starts.
    If Ray is already initialised in this process, its cluster is used and left running."""
    ray = require_ray()
    if min(cpus_per_worker, max_attempts, chunk, workers or 1) < 1:
        raise InvalidInputError("cpus_per_worker, workers, chunk and max_attempts must be >= 1")
    image = _weights_image(weights)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UntrainedModelWarning)  # the caller's to warn about
        batch.check_model(load_bytes(image, 1), options)
    start = time.perf_counter()
    batch.remove_stale_temporaries(jobs)
    # Workers do not share the driver's working directory: they get absolute paths, and what
    # they report is mapped back to the names the caller gave.
    given = {os.path.abspath(job.source): job.source for job in jobs}
    absolute = [
        dataclasses.replace(
            job, source=os.path.abspath(job.source), output=os.path.abspath(job.output)
        )
        for job in jobs
    ]
    chunks = _chunks(absolute, chunk)
    started_here = not ray.is_initialized()
    if started_here:
        local = {"include_dashboard": False} if address in (None, "local") else {}
        # Ray's driver replaces the SIGTERM handler with one that ends the process at once:
        # keep the caller's (the command line's stops the run as Ctrl-C does, workers and all).
        term = signal.getsignal(signal.SIGTERM)
        try:
            ray.init(address=address, logging_level=logging.WARNING, **local)
            if term is not None and threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, term)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"at {address}" if address else "(ray.init)"
            raise PyDNetError(
                f"cannot reach the Ray cluster {where}: {' '.join(str(e).split())}; check the "
                "address, or start one with ray start --head"
            ) from None
    actors: list[Any] = []
    try:
        slots = _worker_slots(ray, cpus_per_worker)
        if slots == 0:
            raise InvalidInputError(
                f"no node of the Ray cluster has {cpus_per_worker} CPUs for a worker: lower "
                "--cpus-per-worker"
            )
        count = min(slots, workers or slots, len(chunks))
        remote = ray.remote(DepthWorker).options(
            num_cpus=cpus_per_worker,
            max_restarts=-1,
            max_task_retries=0,
            scheduling_strategy="SPREAD",
        )
        # Into the object store once; each node fetches it once for its actors. (Ray logs that
        # a restartable actor has an argument there, in case it went out of scope: this one is
        # the driver's until the end.)
        stored = ray.put(image)
        actors = [remote.remote(stored, cpus_per_worker, allow_large_images) for _ in range(count)]
        summary = ClusterSummary(workers=count)
        bar = _Progress([sum(batch.frames_to_do(j, options) for j in c) for c in chunks], progress)
        say = report or bar.write
        try:
            _dispatch(ray, actors, chunks, options, max_attempts, summary, bar, say, start)
        finally:
            bar.close()
    finally:
        for actor in actors:
            ray.kill(actor, no_restart=True)
        if started_here:
            ray.shutdown()
    summary.failures = [(given.get(s, s), e) for s, e in summary.failures]
    summary.retried = {given.get(s, s): n for s, n in summary.retried.items()}
    summary.removed_partial = batch.remove_stale_temporaries(jobs)
    if not summary.aborted:
        _verify(jobs, summary, say)
    else:
        summary.not_done = len(jobs) - summary.written - summary.skipped - summary.failed
    return summary


def _dispatch(
    ray: Any,
    actors: list[Any],
    chunks: list[list[batch.Job]],
    options: batch.Options,
    max_attempts: int,
    summary: ClusterSummary,
    bar: _Progress,
    say: Callable[[str], None],
    start: float,
) -> None:
    """Hands chunks to the actors that are ready, DEPTH at a time, until every chunk is done or
    has failed for good; resubmits the chunks of an actor that died once Ray has restarted it."""
    options_ref = ray.put(options)
    todo = deque(range(len(chunks)))
    attempts = [0] * len(chunks)
    running: dict[Any, tuple[int, int]] = {}  # task -> (actor, chunk)
    starting = {_ready(actor): i for i, actor in enumerate(actors)}
    failed_starts = [0] * len(actors)
    alive: set[int] = set()
    load = [0] * len(actors)
    first_ready = None
    nodes: set[str] = set()
    while running or (todo and starting) or (todo and alive and not summary.aborted):
        for i in sorted(alive):
            while load[i] < DEPTH and todo and not summary.aborted:
                c = todo.popleft()
                attempts[c] += 1
                running[actors[i].run.remote(chunks[c], options_ref)] = (i, c)
                load[i] += 1
        [done], _ = ray.wait([*running, *starting], num_returns=1)
        if done in starting:
            i = starting.pop(done)
            try:
                nodes.add(ray.get(done))
            except ray.exceptions.RayActorError as e:
                if e.actor_init_failed:
                    raise PyDNetError(
                        "a Ray worker could not start (is pydnet-engine installed on every "
                        f"node?): {' '.join(str(e).split())}"
                    ) from None
                failed_starts[i] += 1  # died while starting: Ray restarts it, a few times
                if failed_starts[i] < max_attempts:
                    starting[_ready(actors[i])] = i
                continue
            alive.add(i)
            if first_ready is None:
                first_ready = time.perf_counter()
                summary.startup = first_ready - start
            continue
        i, c = running.pop(done)
        load[i] -= 1
        try:
            part = ray.get(done)
        except ray.exceptions.RayActorError:
            if i in alive:  # the first of its tasks to fail: the worker has died
                alive.discard(i)
                summary.worker_deaths += 1
                starting[_ready(actors[i])] = i
            if attempts[c] < max_attempts:
                todo.appendleft(c)
                continue
            part = _failed(chunks[c], f"its worker died {attempts[c]} times while processing it")
        except ray.exceptions.RayTaskError as e:  # an error in our code, not in an input
            part = _failed(chunks[c], " ".join(str(e.cause or e).split()))
        _merge(summary, part, say)
        bar.chunk_done(c)
    if todo and not summary.aborted:
        for c in todo:
            _merge(summary, _failed(chunks[c], "no Ray worker was left to run it"), say)
    summary.seconds = time.perf_counter() - (first_ready or start)
    summary.nodes = len(nodes)
    summary.retried = {j.source: n for c, n in zip(chunks, attempts) if n > 1 for j in c}


def _ready(actor: Any) -> Any:
    """A task that ends when the actor has (re)started: retried by Ray until then, since a task
    sent to a restarting actor would fail at once."""
    return actor.ready.options(max_task_retries=-1).remote()


def _failed(jobs: list[batch.Job], reason: str) -> batch.Summary:
    part = batch.Summary(failed=len(jobs))
    part.failures = [(job.source, f"{job.source!r}: {reason}") for job in jobs]
    return part


def _merge(summary: ClusterSummary, part: batch.Summary, say: Callable[[str], None]) -> None:
    summary.written += part.written
    summary.skipped += part.skipped
    summary.failed += part.failed
    summary.frames += part.frames
    summary.times += part.times
    summary.failures += part.failures
    for _, error in part.failures:
        say(f"failed: {error}")
    if part.aborted and not summary.aborted:
        summary.aborted = part.aborted


def _verify(jobs: Sequence[batch.Job], summary: ClusterSummary, say: Callable[[str], None]) -> None:
    """Every input that did not fail has its output, where the driver looks: an output that a
    worker wrote to a disk of its own (not shared) is a failure here."""
    failed = {source for source, _ in summary.failures}
    missing = [job for job in jobs if job.source not in failed and not _has_output(job)]
    for job in missing:
        error = (
            f"{job.source!r}: no output at {job.output} on the driver; -o must be a folder that "
            "every node of the cluster shares"
        )
        summary.failures.append((job.source, error))
        say(f"failed: {error}")
    summary.failed += len(missing)
    summary.written -= min(summary.written, len(missing))
