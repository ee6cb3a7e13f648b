#!/usr/bin/env python3
"""The Ray runner's frame rate on Ray clusters of this machine against the local batch runner.

    python tools/bench_distributed.py [--weights weights.bin] [--images 400] [--size 256x512]

Writes a folder of JPEG crops of scikit-image's photographs (--size each, the network's input
size by default, so nothing is resized), then runs, one after the other, on that folder with
.npy outputs: the local runner (what ``python -m pydnet_engine DIR -o OUT`` runs) with
--threads CPUs, before and after the others (its drift is the machine's load); the Ray runner
on one node of --threads CPUs, as one worker of --threads threads and as --threads workers of
one; and on --threads nodes of one CPU each. Prints, for each, the frames per second once the
workers are ready, the CPU time per frame of every process involved (Ray's included, and the
workers' start), what Ray adds to the first local run in both, the time the workers took to
start (and the cluster before them), whether every output equals the local runner's, and the
load average before and after. The CPU time is what a busy machine changes least. Needs ray
and scikit-image.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
import warnings
from typing import Any, Callable

import numpy as np

from pydnet_engine.inputs import parse_size


def make_images(folder: str, count: int, size: tuple[int, int]) -> str:
    from PIL import Image
    from skimage import data

    photos = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket()]
    h, w = size
    root = os.path.join(folder, "images")
    os.makedirs(root)
    for k in range(count):
        photo = photos[k % len(photos)]
        if photo.shape[0] < h or photo.shape[1] < w:
            scale = max(h / photo.shape[0], w / photo.shape[1])
            shape = (round(photo.shape[1] * scale) + 1, round(photo.shape[0] * scale) + 1)
            photo = np.asarray(Image.fromarray(photo).resize(shape))
        y = (k * 7) % (photo.shape[0] - h + 1)
        x = (k * 11) % (photo.shape[1] - w + 1)
        crop = photo[y : y + h, x : x + w]
        Image.fromarray(crop).save(os.path.join(root, f"{k:04d}.jpg"), quality=90)
    return root


def _tree_ticks() -> dict[int, int]:
    """user + system clock ticks of each process below this one (a cluster started here: its
    raylets, its workers), from /proc."""
    parents, ticks = {}, {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            fields = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone
        parents[int(entry)] = int(fields[1])
        ticks[int(entry)] = int(fields[11]) + int(fields[12])
    tree, frontier = set(), {os.getpid()}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - tree
        tree |= frontier
    return {p: ticks[p] for p in tree}


class CpuTime:
    """CPU time of this process and of the processes below it during a ``with`` block, all
    threads: the others are sampled every 0.1 s, so a process that ends (a worker killed at the
    end of a run) counts up to its last sample."""

    def __enter__(self) -> CpuTime:
        self.first, self.last = _tree_ticks(), {}
        self.own = time.process_time()
        self._done = threading.Event()
        self._sampler = threading.Thread(target=self._sample)
        self._sampler.start()
        return self

    def _sample(self) -> None:
        while not self._done.wait(0.1):
            self.last.update(_tree_ticks())

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._sampler.join()
        self.last.update(_tree_ticks())
        ticks = sum(t - self.first.get(p, 0) for p, t in self.last.items())
        self.seconds = time.process_time() - self.own + ticks / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="bench_distributed.py", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--weights", help="weights.bin (default: the bundled model)")
    parser.add_argument("--images", type=int, default=400)
    parser.add_argument(
        "--size", type=parse_size, default="256x512", help="HxW of the images (default 256x512)"
    )
    parser.add_argument("--threads", type=int, default=2, help="CPUs of each setup (default 2)")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be at least 1, got {args.threads}")
    if args.images < 10:  # the CPU per frame is that of a run less that of a first run
        parser.error(
            f"--images must be at least 10 (each setup first runs on a tenth of them), got "
            f"{args.images}"
        )

    import pydnet_engine
    from pydnet_engine import batch, distributed
    from pydnet_engine.errors import import_optional

    size = args.size
    n = args.threads
    # Loaded (and the dependencies asked for) before the images are made, so that bad weights
    # or a missing package stop here.
    try:
        import_optional("ray", "tools/bench_distributed.py", "ray", "ray")
        import_optional("skimage.data", "tools/bench_distributed.py", "scikit-image", "sample")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            model = (
                pydnet_engine.load(args.weights, n)
                if args.weights
                else pydnet_engine.load_bundled(n)
            )
    except pydnet_engine.PyDNetError as e:
        print(f"bench_distributed.py: error: {e}", file=sys.stderr)
        return 1
    try:
        model.network_size(size)
    except pydnet_engine.InvalidInputError as e:
        parser.error(str(e))

    import ray
    from ray.cluster_utils import Cluster

    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="pydnet-bench-", dir="/tmp") as work:
        images = make_images(work, args.images, size)
        options = batch.Options(size=size)
        local: list[float] = []  # the first local run's seconds and CPU seconds per frame

        def measure(name: str, run: Callable[[list[batch.Job]], Any]) -> tuple[Any, str]:
            """A run on all the images, after one on a tenth of them: the difference of their
            CPU times is that of the frames alone, without what a run costs to start."""
            cpu = []
            for part, count in (("short", args.images // 10), ("", args.images)):
                jobs = batch.expand([images], os.path.join(work, name + part), "npy")[:count]
                with CpuTime() as time_of_run:
                    summary = run(jobs)
                cpu.append(time_of_run.seconds)
            frame = summary.seconds / summary.frames
            frame_cpu = (cpu[1] - cpu[0]) / (args.images - args.images // 10)
            line = f"{name}: {1 / frame:.1f} frames/s, {frame_cpu * 1e3:.1f} ms CPU per frame"
            if local:
                line += (
                    f" ({local[0] / frame:.2f} x local: {(frame - local[0]) * 1e3:+.1f} ms and "
                    f"{(frame_cpu - local[1]) * 1e3:+.1f} ms CPU per frame)"
                )
            else:
                local[:] = [frame, frame_cpu]
            return summary, line

        def locally(jobs: list[batch.Job]) -> batch.Summary:
            return batch.run(jobs, model, options, progress=False)

        print(measure(f"local runner, {n} threads", locally)[1])
        setups = [
            (f"ray, 1 node of {n} CPUs, 1 worker x {n} threads", [n], n),
            (f"ray, 1 node of {n} CPUs, {n} workers x 1 thread", [n], 1),
            (f"ray, {n} nodes of 1 CPU, {n} workers x 1 thread", [1] * n, 1),
        ]
        # Ray's files (and sockets, whose paths are limited to 107 bytes) in a short folder
        os.environ["RAY_TMPDIR"] = os.path.join(work, "ray")
        os.makedirs(os.environ["RAY_TMPDIR"])
        for name, nodes, cpus in setups:
            began = time.perf_counter()
            cluster = Cluster(enable_token_auth=False)
            try:
                for cpus_of_node in nodes:
                    cluster.add_node(num_cpus=cpus_of_node, include_dashboard=False)
                cluster.wait_for_nodes()
                started = time.perf_counter() - began
                summary, line = measure(
                    name,
                    lambda jobs, cpus=cpus, address=cluster.address: distributed.run_jobs(
                        jobs, args.weights, options, address=address, cpus_per_worker=cpus,
                        progress=False,
                    ),
                )  # fmt: skip
                print(
                    f"{line}; {summary.startup:.1f} s to start the workers (the cluster "
                    f"{started:.1f} s before)"
                )
                if name == setups[0][0]:
                    chunk = batch.expand([images], work, "npy")[: distributed.CHUNK]
                    print(round_trip(ray, cluster.address, chunk, options))
            finally:
                ray.shutdown()
                cluster.shutdown()
        print(measure(f"local runner again, {n} threads", locally)[1])
        local_files = _read(work, f"local runner, {n} threads")
        same = all(_read(work, name) == local_files for name, _, _ in setups)
        print(f"every run's {len(local_files)} outputs equal to the local runner's: {same}")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


class _Echo:
    def __init__(self, summary: Any) -> None:
        self.summary = summary

    def run(self, jobs: list[Any], options: Any) -> Any:
        return self.summary


def round_trip(ray: Any, address: str, jobs: list[Any], options: Any, calls: int = 200) -> str:
    """The time of one task of the Ray runner without its work: a chunk of jobs sent to an
    actor and a summary of as many frames back, one call after the other."""
    import pickle

    from pydnet_engine import batch

    summary = batch.Summary(written=len(jobs), frames=len(jobs), times=[0.05] * len(jobs))
    ray.init(address=address, logging_level="WARNING")
    try:
        actor = ray.remote(_Echo).options(num_cpus=0).remote(summary)
        stored = ray.put(options)
        ray.get(actor.run.remote(jobs, stored))
        start = time.perf_counter()
        for _ in range(calls):
            ray.get(actor.run.remote(jobs, stored))
        seconds = (time.perf_counter() - start) / calls
    finally:
        ray.shutdown()
    sizes = len(pickle.dumps(jobs)), len(pickle.dumps(summary))
    return (
        f"a task's round trip without work: {seconds * 1e3:.2f} ms for {len(jobs)} jobs "
        f"({sizes[0]} bytes out, {sizes[1]} back), {seconds / len(jobs) * 1e3:.3f} ms per frame"
    )


def _read(work: str, name: str) -> list[bytes]:
    root = os.path.join(work, name)
    return [open(os.path.join(root, f), "rb").read() for f in sorted(os.listdir(root))]


if __name__ == "__main__":
    sys.exit(main())
