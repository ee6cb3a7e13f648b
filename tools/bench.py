#!/usr/bin/env python3
"""The engine side by side with its peers, each at its best float32 configuration, interleaved.

    python tools/bench.py weights.bin [--threads 2] [--levels 1 2 3] [--size 256x512]
        [--model-shape mobile] [--runtimes engine engine:im2col onnxruntime openvino ...]
    python tools/bench.py weights.bin --busy 4 --levels 1 [--runtimes engine:CONV]
    python tools/bench.py weights.bin --scale 512x1024 --levels 1 [--runtimes engine:CONV]

Every runtime computes the same thing from the same weights: the disparity of one level resized
to the input size (network, head and resize), in float32. Each peer runs its own model file, which
holds the network's operations and nothing else (tools/peers.py builds them and says how), at the
settings that make it fastest:

- onnxruntime: the ONNX graph of pydnet_engine.exporters.onnx (padding inside each Conv, asymmetric
  pads for tf_same, no Pad node), ORT_ENABLE_ALL, intra_op_num_threads N, inter_op 1, sequential,
  and session.intra_op.allow_spinning 1 or 0, whichever runs faster when the worker starts.
- openvino: the same ONNX file, CPU plugin, INFERENCE_NUM_THREADS N, PERFORMANCE_HINT LATENCY,
  NUM_STREAMS 1 and INFERENCE_PRECISION_HINT f32, ENABLE_CPU_PINNING on or off, whichever runs
  faster. f32 is forced: on a CPU with AVX512_BF16 or AMX (this one) OpenVINO otherwise computes
  in bf16, which is not a float32 comparison.
- ncnn: pnnx of the torch reference (pnnx folds every pad into its Convolution), fp16 and bf16
  off, packing layout, Winograd and sgemm on, num_threads N.
- tflite: a TFLite file of the same model (TensorFlow's converter, float32, no quantisation) run
  by ai-edge-litert's interpreter with its default XNNPACK delegate, num_threads N; the bench
  refuses to time it unless XNNPACK runs the whole graph.
- torch: the reference module (F.pad before each conv), a reference runtime, not a peer the
  engine is measured against ("fastest peer" leaves it out).

--model-shape mobile measures the authors' mobile model's shape: a 448x640 input. That model
(PyDNet++) has the IROS18 encoder and decoders with another head; until its head lands here, an
IROS18 weights file at 448x640 stands in for it (the head is a few ops on one channel).

--busy ROUNDS measures how the engine bears a busy machine instead: at 1 and at --threads threads,
idle, beside one busy process and beside one per core (Python loops), alternating in ROUNDS rounds.

--scale HxW measures how the engine's time grows with the input instead: the first engine of
--runtimes at --size and at HxW, each in its own worker, alternating in --blocks blocks as the
peers do; it prints both medians and their ratio beside the ratio of the pixels.

Each runtime lives in its own worker process, and the runs alternate in blocks with a pause between
them: thread pools spin for a while after their work (libomp for about 200 ms) and would otherwise
steal the cores of whichever runtime runs next. Prints the median ms of each runtime per level, the
ratio of each engine variant to each peer and to the fastest peer, and the largest difference of
each output from the engine's; a peer more than 1e-4 away is flagged and makes the exit status 1
(its times are not of the same computation). The peers are bench dependencies only: pip install
torch onnx onnxruntime openvino ncnn pnnx tensorflow ai-edge-litert.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
from peers import (
    FORMATS,
    NEEDS,
    expected_ops,
    model_ops,
    open_peer,
    read_weights,
    write_model,
)

from pydnet_engine.constants import CONVS
from pydnet_engine.inputs import load_image, parse_size

PAUSE_S = 0.3  # between blocks: longer than the peers' thread-pool spin (libomp: 200 ms)
DISAGREE = 1e-4  # max abs difference from the engine's output beyond which a peer is flagged
MOBILE_SIZE = (448, 640)  # the authors' mobile model's input (mobilePydnet)
IROS18 = {"encoder_channels": (16, 32, 64, 96, 128, 192), "decoder_channels": (96, 64, 32, 8)}


# ----------------------------------------------------------------------------- workers


def _parse_kind(kind: str) -> tuple[str, str, str]:
    """A runtime kind "base@N:CONV" as (base, N, CONV), the last two "" where absent."""
    head, _, conv = kind.partition(":")
    base, _, count = head.partition("@")
    return base, count, conv


def _runner(kind: str, spec: dict):
    """A dict level -> run() (returns the HxW output) for one runtime, set up in the worker, and
    its version. A kind "engine@N:CONV" is the engine at N threads with convolution algorithm CONV
    (both optional), to compare thread counts and algorithms in the same run; CONV "measure" is
    the plan of this machine (load(plan="measure"), measured or taken from the plan cache)."""
    threads, levels = spec["threads"], spec["levels"]
    x = np.load(spec["input"])  # HxWx3 float32 at the network size
    base, count, conv = _parse_kind(kind)
    if count:
        threads = int(count)
    runs = {}
    if base == "engine":
        import pydnet_engine

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            if conv == "measure":
                model = pydnet_engine.load(spec["weights"], threads=threads, plan="measure")
            else:
                model = pydnet_engine.load(spec["weights"], threads=threads, conv=conv or None)
        for level in levels:
            runs[level] = lambda level=level: model.run_network(x, level)
        setting = "measured plan" if conv == "measure" else model.conv
        return runs, f"pydnet_engine {pydnet_engine.__version__} (isa {model.isa}, {setting})"
    version = ""
    for level in levels:
        files = spec["models"].get((FORMATS[base], level))
        runs[level], version = open_peer(
            base, files, x, threads, weights=spec["weights"], level=level
        )
    return runs, version


def _worker(kind: str, spec: dict, conn) -> None:
    try:
        runs, version = _runner(kind, spec)
        outputs = {level: np.asarray(run(), dtype=np.float32) for level, run in runs.items()}
        conn.send(("ready", version, outputs))
    except Exception as e:  # reported to the parent, which drops this runtime
        conn.send(("error", f"{type(e).__name__}: {e}", None))
        return
    while True:
        message = conn.recv()
        if message is None:
            return
        level, calls = message
        runs[level]()  # warm-up of the block
        times = []
        for _ in range(calls):
            t0 = time.perf_counter()
            runs[level]()
            times.append(time.perf_counter() - t0)
        conn.send(times)


# ----------------------------------------------------------------------------- model files


def _write_models(weights: str, levels, size, tmp: str, kinds: list[str]) -> tuple[dict, list]:
    """The model files of every peer format the runtimes need, per level, and the peers whose
    files could not be made (with the reason printed). Checks that each file holds exactly the
    network's operations, and says so loudly if not."""
    desc, _ = read_weights(weights)
    models: dict = {}
    failed: list[str] = []
    formats = sorted({FORMATS[k] for k in kinds if FORMATS.get(k)})
    for fmt in formats:
        users = [k for k in kinds if FORMATS.get(k) == fmt]
        try:
            for level in levels:
                models[(fmt, level)] = write_model(fmt, weights, level, size, tmp)
                got = collections.Counter(model_ops(fmt, models[(fmt, level)]))
                want = expected_ops(fmt, desc, level)
                if got != want:
                    extra = dict(got - want)
                    missing = dict(want - got)
                    print(
                        f"!! {fmt} level {level}: the model file is not the network "
                        f"(extra ops {extra}, missing {missing}): {users} are not measured fairly"
                    )
        except Exception as e:
            print(
                f"note: making the {fmt} files failed ({type(e).__name__}: {e}); skipping {users}"
            )
            failed += users
    return models, failed


def _available(kind: str) -> bool:
    base = _parse_kind(kind)[0]
    needs = ["pydnet_engine"] if base == "engine" else NEEDS[base]
    return all(importlib.util.find_spec(n) is not None for n in needs)


def _check_runtime(kind: str) -> bool:
    base, count, conv = _parse_kind(kind)
    if base != "engine":
        return base in FORMATS and not (count or conv)
    return (not count or (count.isdigit() and int(count) >= 1)) and (
        not conv or conv in CONVS or conv == "measure"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("weights", help="weights.bin")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument(
        "--size", type=parse_size, default=None,
        help="HxW (default 256x512, or 448x640 with --model-shape mobile)",
    )  # fmt: skip
    parser.add_argument(
        "--model-shape", choices=["file", "mobile"], default="file",
        help="file: the weights file's network; mobile: the authors' mobile model's shape "
        "(448x640; IROS18 layers, which the weights file must have)",
    )  # fmt: skip
    parser.add_argument("--blocks", type=int, default=8, help="blocks per runtime and level")
    parser.add_argument("--calls", type=int, default=5, help="timed calls per block")
    parser.add_argument(
        "--busy", type=int, default=0, metavar="ROUNDS",
        help="instead of the peers: the first engine of --runtimes at 1 and --threads threads, "
        "idle and beside 1 and one-per-core busy processes, in ROUNDS alternating rounds",
    )  # fmt: skip
    parser.add_argument(
        "--scale", type=parse_size, default=None, metavar="HxW",
        help="instead of the peers: the first engine of --runtimes at --size and at HxW, "
        "alternating, and the ratio of their times",
    )  # fmt: skip
    parser.add_argument(
        "--runtimes", nargs="+",
        default=["engine", "torch", "onnxruntime", "openvino", "ncnn", "tflite"],
        help=f"engine, {', '.join(FORMATS)}, or engine@N:CONV: the engine at N threads and/or "
        f"with convolution algorithm CONV ({', '.join(CONVS)}, or measure: the plan of this "
        "machine)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    for kind in args.runtimes:
        if not _check_runtime(kind):
            parser.error(f"unknown runtime {kind!r}")
    if args.threads < 1 or args.blocks < 1 or args.calls < 1 or args.busy < 0:
        parser.error("--threads, --blocks and --calls must be positive, --busy not negative")
    if args.busy and args.scale is not None:
        parser.error("--busy and --scale are two different measurements: pass one")
    if args.size is None:
        args.size = MOBILE_SIZE if args.model_shape == "mobile" else (256, 512)
    if args.scale is not None and tuple(args.scale) == tuple(args.size):
        parser.error(f"--scale {args.scale[0]}x{args.scale[1]} is --size: pass another size")
    kinds = [k for k in dict.fromkeys(args.runtimes) if _available(k)]
    skipped = [k for k in args.runtimes if k not in kinds]
    if "engine" not in kinds:
        parser.error("pydnet_engine is not installed, or --runtimes lacks engine")

    import pydnet_engine

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            model = pydnet_engine.load(args.weights, threads=1)
        info = model.info
        if args.model_shape == "mobile" and any(
            tuple(getattr(info, k)) != v for k, v in IROS18.items()
        ):
            print(
                f"error: --model-shape mobile needs a weights file with the IROS18 layers "
                f"(encoder {IROS18['encoder_channels']}, decoders {IROS18['decoder_channels']}); "
                f"{args.weights} has {info.encoder_channels} and {info.decoder_channels}: drop "
                "--model-shape or pass such a file",
                file=sys.stderr,
            )
            return 2
        photo = load_image(None)[0]
        x = model.prepare(photo, size=args.size)
        scaled = model.prepare(photo, size=args.scale) if args.scale is not None else None
        for level in args.levels:
            model.run_network(x[:64, :64].copy(), min(level, info.output_levels))
    except (pydnet_engine.PyDNetError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # A level without output would make every engine worker fail, and nothing be measured.
    bad = [level for level in args.levels if not 1 <= level <= info.output_levels]
    if bad:
        parser.error(f"--levels {bad}: this model has output levels 1..{info.output_levels}")
    with tempfile.TemporaryDirectory() as tmp:
        x_path = os.path.join(tmp, "input.npy")
        np.save(x_path, x)
        spec = {
            "weights": os.path.abspath(args.weights), "threads": args.threads,
            "levels": list(args.levels), "input": x_path,
        }  # fmt: skip
        if args.busy:
            first = next(k for k in kinds if k.startswith("engine"))
            return _measure_busy(_parse_kind(first)[2], spec, args)
        if scaled is not None:
            scaled_path = os.path.join(tmp, "scaled.npy")
            np.save(scaled_path, scaled)
            first = next(k for k in kinds if k.startswith("engine"))
            return _measure_scale(first, spec, dict(spec, input=scaled_path), args)
        spec["models"], failed = _write_models(
            spec["weights"], args.levels, tuple(args.size), tmp, kinds
        )
        kinds = [k for k in kinds if k not in failed]
        return _measure(kinds, skipped + failed, spec, args)


def _measure(kinds, skipped, spec, args) -> int:
    workers, versions, outputs = _start_workers({k: (k, spec) for k in kinds})
    skipped += [k for k in kinds if k not in workers]
    kinds = list(workers)
    times: dict = {(k, level): [] for k in kinds for level in args.levels}
    for block in range(args.blocks):
        order = kinds[block % len(kinds) :] + kinds[: block % len(kinds)]
        for level in args.levels:
            for kind in order:
                times[(kind, level)] += _block(workers, kind, level, args.calls)
                time.sleep(PAUSE_S)
    _stop_workers(workers)
    med = {(k, lv): 1e3 * statistics.median(times[(k, lv)]) for k in kinds for lv in args.levels}
    _report(kinds, skipped, versions, med, spec, args)
    return _report_differences(kinds, outputs, args.levels)


def _start_workers(jobs: dict) -> tuple[dict, dict, dict]:
    """One worker process per label of jobs, {label: (runtime kind, spec)} (a label is the kind,
    or names one of several workers of a kind on different inputs), ready: {label: (process,
    conn)}, versions and outputs; a runtime that fails to start is dropped with a note. They
    start one after the other, so that a peer choosing its fastest settings at start measures
    them on an otherwise idle bench."""
    ctx = mp.get_context("spawn")
    workers: dict = {}
    versions, outputs = {}, {}
    for kind, (runtime, worker_spec) in jobs.items():
        parent, child = ctx.Pipe()
        process = ctx.Process(target=_worker, args=(runtime, worker_spec, child), daemon=True)
        process.start()
        child.close()  # so that a worker that dies is an EOFError here, not a hang
        workers[kind] = (process, parent)
        try:
            status, version, out = parent.recv()
        except EOFError:
            process.join(10)
            status, version = "error", f"the worker died (exit code {process.exitcode})"
        if status != "ready":
            print(f"note: {kind} failed to start ({version}); running without it")
            workers.pop(kind)[0].terminate()
            continue
        versions[kind], outputs[kind] = version, out
    return workers, versions, outputs


def _stop_workers(workers: dict) -> None:
    for process, conn in workers.values():
        conn.send(None)
        process.join(timeout=10)


def _block(workers: dict, kind: str, level: int, calls: int) -> list[float]:
    workers[kind][1].send((level, calls))
    return workers[kind][1].recv()


def _measure_busy(conv: str, spec: dict, args) -> int:
    """The engine at 1 and at --threads threads, idle and beside busy processes (one, then one
    per core: each a Python loop), alternating in rounds; prints the medians and the ratios the
    issue sets bounds on."""
    suffix = f":{conv}" if conv else ""
    one, many = f"engine@1{suffix}", f"engine@{args.threads}{suffix}"
    workers, versions, _ = _start_workers({one: (one, spec), many: (many, spec)})
    if len(workers) != 2:
        return 2
    loads = [0, 1, os.cpu_count() or 1]
    times: dict = collections.defaultdict(list)
    for _ in range(args.busy):
        for busy in loads:
            spinners = [
                subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)
            ]
            try:
                time.sleep(PAUSE_S)  # the spinners are running before the first call
                for level in args.levels:
                    for kind in (one, many):
                        times[(busy, kind, level)] += _block(workers, kind, level, args.calls)
                        time.sleep(PAUSE_S)
            finally:
                for spinner in spinners:
                    spinner.kill()
                    spinner.wait()
            time.sleep(PAUSE_S)
    _stop_workers(workers)
    h, w = args.size
    print(f"{h}x{w} input, {args.busy} rounds x {args.calls} calls; {versions[many]}")
    print(
        f"median ms beside busy processes (Python loops; {loads[-1]} = one per core); N = "
        f"{args.threads}: N / idle 1 is the N-thread time over the idle 1-thread time"
    )
    print(f"level  busy  {'1 thread':>9s}  {f'{args.threads} threads':>10s}  "
          f"{'N / idle 1':>10s}  {'N / 1 (same load)':>17s}")  # fmt: skip
    for level in args.levels:
        idle = 1e3 * statistics.median(times[(0, one, level)])
        for busy in loads:
            t1 = 1e3 * statistics.median(times[(busy, one, level)])
            tn = 1e3 * statistics.median(times[(busy, many, level)])
            print(
                f"{level:5d}  {busy:4d}  {t1:9.2f}  {tn:10.2f}  {tn / idle:10.3f}  {tn / t1:17.3f}"
            )
    return 0


def _measure_scale(kind: str, spec: dict, scaled_spec: dict, args) -> int:
    """The engine `kind` at --size and at --scale, one worker each, alternating in --blocks
    blocks of --calls calls with pauses between them (as the peers are measured); prints the
    medians and the ratio of the times beside the ratio of the pixels."""
    (h, w), (sh, sw) = args.size, args.scale
    small, large = f"{h}x{w}", f"{sh}x{sw}"
    threads = _parse_kind(kind)[1] or args.threads
    workers, versions, _ = _start_workers({small: (kind, spec), large: (kind, scaled_spec)})
    if len(workers) != 2:
        return 2
    times: dict = collections.defaultdict(list)
    for block in range(args.blocks):
        order = [small, large] if block % 2 == 0 else [large, small]
        for level in args.levels:
            for label in order:
                times[(label, level)] += _block(workers, label, level, args.calls)
                time.sleep(PAUSE_S)
    _stop_workers(workers)
    print(
        f"{small} and {large} ({sh * sw / (h * w):.2f}x the pixels), {threads} threads, "
        f"{args.blocks} blocks x {args.calls} calls; {versions[small]}"
    )
    print(f"median ms:\nlevel  {small:>10s}  {large:>10s}  {'ratio':>7s}")
    for level in args.levels:
        a = 1e3 * statistics.median(times[(small, level)])
        b = 1e3 * statistics.median(times[(large, level)])
        print(f"{level:5d}  {a:10.2f}  {b:10.2f}  {b / a:7.3f}")
    return 0


def _report(kinds, skipped, versions, med, spec, args) -> None:
    h, w = args.size
    shape = " (the mobile model's shape, IROS18 layers)" if args.model_shape == "mobile" else ""
    print(
        f"{h}x{w} input{shape}, {args.threads} threads, {args.blocks} blocks x {args.calls} calls"
    )
    for kind in kinds:
        print(f"  {kind:14s} {versions[kind]}")
    if skipped:
        print(f"  not run (not installed or failed): {', '.join(skipped)}")
    width = max(10, *(len(k) + 2 for k in kinds))
    print("median ms:")
    print("level " + "".join(f"{k:>{width}s}" for k in kinds))
    for level in args.levels:
        print(f"{level:5d} " + "".join(f"{med[(k, level)]:{width}.2f}" for k in kinds))
    engines = [k for k in kinds if k.startswith("engine")]
    peers = [k for k in kinds if not k.startswith("engine")]
    measured = [k for k in peers if k != "torch"]  # torch is a reference, not a peer
    if not peers:
        return
    print("engine / peer (< 1: the engine is faster); fastest: of " + ", ".join(measured or ["-"]))
    variant = max(len(e) for e in engines) + 2
    print("level " + f"{'':{variant}s}" + "".join(f"{p:>{width}s}" for p in peers) + "  fastest")
    for level in args.levels:
        for e in engines:
            cells = "".join(f"{med[(e, level)] / med[(p, level)]:{width}.3f}" for p in peers)
            fastest = ""
            if measured:
                best = min(measured, key=lambda p: med[(p, level)])
                fastest = f"  {med[(e, level)] / med[(best, level)]:.3f} ({best})"
            print(f"{level:5d} {e:{variant}s}{cells}{fastest}")


def _report_differences(kinds, outputs, levels) -> int:
    print("max abs difference of each output from the engine's:")
    status = 0
    for kind in kinds:
        if kind == "engine" or "engine" not in outputs:
            continue
        diffs = {
            lv: float(np.abs(outputs[kind][lv] - outputs["engine"][lv]).max()) for lv in levels
        }
        cells = "  ".join(f"L{lv}: {d:.2e}" for lv, d in diffs.items())
        print(f"  {kind:14s} {cells}")
        bad = [lv for lv, d in diffs.items() if not d <= DISAGREE]
        if bad:
            print(
                f"!! {kind} DISAGREES with the engine at level(s) {bad} (more than {DISAGREE:g}): "
                "its times are not of the same computation",
                file=sys.stderr,
            )
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
