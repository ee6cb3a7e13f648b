#!/usr/bin/env python3
"""Soak test: one model shared by several threads for a long time, every result checked.

    python tools/soak.py [--minutes 20] [--threads 4] [--model-threads 2] [--weights PATH]

A pool of cases is drawn once from a fixed seed: every level, network sizes from the smallest to
the nominal one, images of odd sizes as uint8 (contiguous, row-padded, strided, BGR) and float
(float16/32/64, big-endian, non-contiguous), and bad inputs (wrong shapes and dtypes, NaN, out of
range, masked arrays, bad levels and sizes) that must be refused with InvalidInputError. The
reference result of each good case is computed first by a second, single-threaded model (threads
=1) called from one thread. Then --threads threads call the shared model (its own thread pool of
--model-threads) on random cases until --minutes have passed, and every result is compared with
the reference bit for bit. The resident memory (RSS) is sampled every few seconds.

Prints the calls made, mismatches, expected refusals, other errors and the RSS at the start
(after a warm-up), the end and its maximum; exits 1 on a mismatch or an error other than the
expected refusals (or weights that cannot be loaded), 2 on a bad argument. Not part of the test
suite (it runs for minutes): run it under nice.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

import pydnet_engine
from pydnet_engine import InvalidInputError, Model

PAGE = 4096


def rss_mb() -> float:
    """This process's resident memory, in MiB (Linux: /proc/self/statm)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


@dataclass
class Case:
    name: str
    img: Any
    level: Any
    size: Any
    channels: str
    bad: bool  # must be refused with InvalidInputError

    def run(self, model: Model) -> np.ndarray:
        return model.infer(self.img, self.level, size=self.size, channels=self.channels)


def _image(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A smooth picture with noise (uint8 RGB), so that every level has structure."""
    coarse = rng.integers(0, 256, (h // 16 + 2, w // 16 + 2, 3)).astype(np.float32)
    ys = np.linspace(0, coarse.shape[0] - 1, h).astype(int)
    xs = np.linspace(0, coarse.shape[1] - 1, w).astype(int)
    noise = rng.integers(-20, 21, (h, w, 3))
    return np.clip(coarse[ys][:, xs] + noise, 0, 255).astype(np.uint8)


def _frame(rng: np.random.Generator, kind: str, h: int, w: int) -> tuple[Any, str]:
    """An image of this kind at h x w, and its channel order."""
    u8 = _image(rng, h, w)
    if kind == "uint8":
        return u8, "rgb"
    if kind == "bgr":
        return np.ascontiguousarray(u8[:, :, ::-1]), "bgr"
    if kind == "row-padded":
        wide = np.zeros((h, w + 7, 3), np.uint8)
        wide[:, :w] = u8
        return wide[:, :w], "rgb"
    if kind == "strided":
        big = np.zeros((2 * h, 2 * w, 3), np.uint8)
        big[::2, ::2] = u8
        return big[::2, ::2], "rgb"
    if kind == "channel-reversed-view":
        return u8[:, :, ::-1], "bgr"
    f = u8.astype(np.float64) / 255.0
    if kind == "transposed-float32":
        return np.ascontiguousarray(f.astype(np.float32).transpose(1, 0, 2)).transpose(
            1, 0, 2
        ), "rgb"
    return f.astype(kind), "rgb"  # float16, float32, float64, >f4, >f8


KINDS = (
    "uint8", "bgr", "row-padded", "strided", "channel-reversed-view", "float16", "float32",
    "float64", ">f4", ">f8", "transposed-float32",
)  # fmt: skip


def _bad_cases(rng: np.random.Generator, levels: int, multiple: int) -> list[Case]:
    good = _image(rng, 48, 80)
    nan = good.astype(np.float32) / 255
    nan[5, 7, 1] = np.nan
    masked = np.ma.masked_greater(np.where(good > 250, 200.0, good / 255.0), 1.0)
    cases = [
        ("grayscale", good[:, :, 0], 1, None),
        ("rgba", np.zeros((48, 80, 4), np.uint8), 1, None),
        ("empty", np.zeros((0, 80, 3), np.uint8), 1, None),
        ("int16", good.astype(np.int16), 1, None),
        ("0..255 float", good.astype(np.float32), 1, None),
        ("NaN", nan, 1, None),
        ("masked", masked, 1, None),
        ("list", good.tolist(), 1, None),
        ("level 0", good, 0, None),
        ("level too deep", good, levels + 1, None),
        ("level 1.0", good, 1.0, None),
        ("size not a multiple", good, 1, (multiple + 1, multiple)),
        ("size negative", good, 1, (-multiple, multiple)),
        ("size not a pair", good, 1, multiple),
    ]
    return [Case(f"bad: {name}", img, level, size, "rgb", True) for name, img, level, size in cases]


def make_cases(model: Model, seed: int, count: int) -> list[Case]:
    rng = np.random.default_rng(seed)
    info = model.info
    m = info.size_multiple
    sizes = sorted({(m, 2 * m), (2 * m, 2 * m), (2 * m, 4 * m), (3 * m, 5 * m), info.input_size})
    shapes = [(37, 51), (64, 128), (120, 161), (240, 320), (256, 512), (333, 500)]
    cases = []
    for i in range(count):
        kind = KINDS[i % len(KINDS)]
        h, w = shapes[int(rng.integers(len(shapes)))]
        img, channels = _frame(rng, kind, h, w)
        level = int(rng.integers(1, info.output_levels + 1))
        size = None if i % 5 == 0 else sizes[int(rng.integers(len(sizes)))]
        cases.append(
            Case(f"{kind} {h}x{w} L{level} size={size}", img, level, size, channels, False)
        )
    return cases + _bad_cases(rng, info.num_levels, m)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="soak.py", description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    parser.add_argument("--minutes", type=float, default=20.0, help="how long (default 20)")
    parser.add_argument("--threads", type=int, default=4, help="calling threads (default 4)")
    parser.add_argument(
        "--model-threads", type=int, default=2, help="the shared model's own threads (default 2)"
    )
    parser.add_argument("--weights", help="a weights.bin (default: the bundled model)")
    parser.add_argument("--cases", type=int, default=66, help="good cases in the pool (66)")
    parser.add_argument("--seed", type=int, default=15)
    args = parser.parse_args(argv)
    # Without these a soak would check nothing and still exit 0.
    if not (math.isfinite(args.minutes) and args.minutes > 0):
        parser.error(f"--minutes must be a positive number, got {args.minutes:g}")
    for name in ("threads", "model_threads", "cases"):
        if getattr(args, name) < 1:
            option = "--" + name.replace("_", "-")
            parser.error(f"{option} must be at least 1, got {getattr(args, name)}")
    if args.seed < 0:  # numpy's generators take no negative seed
        parser.error(f"--seed must not be negative, got {args.seed}")

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            if args.weights:
                shared = pydnet_engine.load(args.weights, threads=args.model_threads)
                single = pydnet_engine.load(args.weights, threads=1)
            else:
                shared = pydnet_engine.load_bundled(threads=args.model_threads)
                single = pydnet_engine.load_bundled(threads=1)
    except pydnet_engine.PyDNetError as e:
        print(f"soak.py: error: {e}", file=sys.stderr)
        return 1
    cases = make_cases(shared, args.seed, args.cases)
    print(f"soak.py: {shared!r}")
    print(f"  {len(cases)} cases ({sum(c.bad for c in cases)} bad), references from threads=1")
    start = time.perf_counter()
    reference: list[np.ndarray | None] = []
    for case in cases:
        if case.bad:
            reference.append(None)
            try:
                case.run(single)
            except InvalidInputError:
                continue
            print(f"soak.py: {case.name} was not refused", file=sys.stderr)
            return 1
        reference.append(case.run(single))
    print(f"  references took {time.perf_counter() - start:.1f} s")

    counts: Counter[str] = Counter()
    lock = threading.Lock()
    stop = threading.Event()
    problems: list[str] = []

    def worker(index: int) -> None:
        rng = np.random.default_rng(args.seed * 1000 + index)
        while not stop.is_set():
            i = int(rng.integers(len(cases)))
            case, want = cases[i], reference[i]
            detail = case.name
            try:
                got = case.run(shared)
            except InvalidInputError:
                outcome = "refused" if case.bad else "error"
                detail += f": refused\n{traceback.format_exc()}"
            except Exception:  # anything else is a finding
                outcome, detail = "error", f"{detail}:\n{traceback.format_exc()}"
            else:
                if case.bad:
                    outcome, detail = "error", f"{detail}: accepted"
                elif np.array_equal(got, want):
                    outcome = "ok"
                else:
                    outcome, detail = "mismatch", f"{detail}: differs from threads=1"
            with lock:
                counts[outcome] += 1
                if outcome in ("mismatch", "error") and len(problems) < 20:
                    problems.append(detail)

    # A warm-up: every thread runs every case once, so that the RSS at the start includes a
    # workspace per thread at the largest size, and numpy's caches.
    def warm_up() -> None:
        for case in cases:
            try:
                case.run(shared)
            except InvalidInputError:
                pass

    warmers = [threading.Thread(target=warm_up) for _ in range(args.threads)]
    for t in warmers:
        t.start()
    for t in warmers:
        t.join()
    rss_start = rss_mb()
    rss_max = rss_start
    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(args.threads)]
    began = time.perf_counter()
    for t in threads:
        t.start()
    deadline = began + args.minutes * 60
    next_report = began + 60
    while (now := time.perf_counter()) < deadline:
        time.sleep(min(2.0, deadline - now))
        rss_max = max(rss_max, rss_mb())
        if time.perf_counter() >= next_report:
            next_report += 60
            with lock:
                done = sum(counts.values())
            print(f"  {(time.perf_counter() - began) / 60:4.1f} min: {done} calls, "
                  f"RSS {rss_mb():.1f} MiB", flush=True)  # fmt: skip
    stop.set()
    for t in threads:
        t.join()
    rss_end = rss_mb()
    rss_max = max(rss_max, rss_end)
    elapsed = time.perf_counter() - began
    total = sum(counts.values())
    print(f"  {total} calls in {elapsed / 60:.1f} min from {args.threads} threads: "
          f"{counts['ok']} identical results, {counts['refused']} expected refusals, "
          f"{counts['mismatch']} mismatches, {counts['error']} other errors")  # fmt: skip
    print(f"  RSS: {rss_start:.1f} MiB at the start, {rss_end:.1f} at the end, "
          f"{rss_max:.1f} at most")  # fmt: skip
    for p in problems:
        print(p, file=sys.stderr)
    return 1 if counts["mismatch"] or counts["error"] else 0


if __name__ == "__main__":
    sys.exit(main())
