#!/usr/bin/env python3
"""The batch pipeline's frame rate against the network's own, interleaved in one process.

    python tools/bench_batch.py [weights.bin] [--threads 2] [--level 1] [--rounds 3]

Makes a 256x512 video (scikit-image's astronaut panned, 300 frames at 30 fps) and a folder of
its first 200 frames as JPEGs, then alternates, with one loaded model: the network alone on
100 decoded frames (what tools/bench.py times: Model.run_network at the network size), and
the batch runner on the video (MP4 of the colour depth, and .npy frames) or on the folder
(colour PNGs, and .npy), each run between two network blocks. Prints frames per second and
each run's ratio to the mean of the network blocks either side (the load of a shared machine
drifts), and the CPU time per frame (this process and ffmpeg), which the load changes less.
Needs the video extra and scikit-image.

Without weights it uses a smooth stand-in: random weights (seed 7) whose 3x3 kernels are
replaced by a binomial blur times each channel pair's kernel sum, and whose 2x2 upsamplers
are flat. Its network time is that of any other weights (same shapes, dense float32), but
its depth maps are smooth like a trained model's; plain random weights give a pixel-scale
checkerboard that is the worst case for PNG's zlib and for H.264, so the encoding stages
would cost more than they do on real output.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import threading
import time
import warnings

import numpy as np


def make_inputs(folder: str, frames: int, images: int) -> tuple[str, str]:
    import imageio.v3 as iio
    from PIL import Image
    from skimage import data

    wide = np.asarray(Image.fromarray(data.astronaut()).resize((1024, 512)))
    clip = np.stack([wide[128:384, k : k + 512] for k in range(frames)])
    video = os.path.join(folder, "pan.mp4")
    iio.imwrite(video, clip, fps=30, plugin="FFMPEG")
    jpegs = os.path.join(folder, "jpegs")
    os.makedirs(jpegs)
    for k in range(images):
        Image.fromarray(clip[k]).save(os.path.join(jpegs, f"{k:03d}.jpg"), quality=90)
    return video, jpegs


def smooth_stand_in() -> bytes:
    """Weights whose depth maps look like a trained model's (see the module's docstring)."""
    from pydnet_engine.weights import Descriptor, encode_weights, random_state

    desc = Descriptor(padding="torch", resize="half_pixel")
    state = random_state(desc, seed=7)
    blur = np.outer([1.0, 2.0, 1.0], [1.0, 2.0, 1.0]).astype(np.float32) / 16.0
    for name, value in state.items():
        if name.endswith(".weight"):
            kernel = blur if value.shape[2:] == (3, 3) else np.full(value.shape[2:], 0.25)
            # 1.2 keeps the activations away from the output sigmoid's flat ends
            state[name] = (1.2 * value.sum(axis=(2, 3), keepdims=True) * kernel).astype(np.float32)
    return encode_weights(state, desc)


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (ffmpeg), all threads."""
    return sum(
        r.ru_utime + r.ru_stime
        for r in (
            resource.getrusage(resource.RUSAGE_SELF),
            resource.getrusage(resource.RUSAGE_CHILDREN),
        )
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_batch.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("weights", nargs="?", help="weights.bin (default: the smooth stand-in)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--level", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    # the medians need a round at least, the model a thread; levels count from 1
    for name in ("threads", "level", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")

    import pydnet_engine
    from pydnet_engine import batch
    from pydnet_engine.errors import import_optional
    from pydnet_engine.media import Video

    try:
        # what make_inputs needs, asked for before the model is loaded
        for module, package, extra in (
            ("imageio.v3", "imageio", "video"),
            ("imageio_ffmpeg", "imageio-ffmpeg", "video"),
            ("skimage.data", "scikit-image", "sample"),
        ):
            import_optional(module, "tools/bench_batch.py", package, extra)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            if args.weights is None:
                model = pydnet_engine.load_bytes(smooth_stand_in(), threads=args.threads)
            else:
                model = pydnet_engine.load(args.weights, threads=args.threads)
    except pydnet_engine.PyDNetError as e:
        print(f"bench_batch.py: error: {e}", file=sys.stderr)
        return 1
    # checked before the inputs are made: a level without output would fail every run
    if args.level > model.info.output_levels:
        parser.error(
            f"--level {args.level}: this model has output levels 1..{model.info.output_levels}"
        )
    options = batch.Options(level=args.level)
    with tempfile.TemporaryDirectory() as work:
        video, jpegs = make_inputs(work, 300, 200)
        with Video(video) as v:
            prepared = [model.prepare(frame) for frame in v]
        cases = {
            "video -> mp4": ([video], "mp4"),
            "video -> npy": ([video], "npy"),
            "200 JPEGs -> png": ([jpegs], "png"),
            "200 JPEGs -> npy": ([jpegs], "npy"),
        }
        rates: dict[str, list[float]] = {name: [] for name in ["network", *cases]}
        cpu: dict[str, list[float]] = {name: [] for name in rates}
        ratios: dict[str, list[float]] = {name: [] for name in cases}

        def network_block() -> float:
            """The network alone on 100 of the frames; appends its rate and CPU per frame.
            In a thread of its own, as the batch runner's network stage is."""

            def block() -> None:
                for x in prepared[:100]:
                    model.run_network(x, args.level)

            start, used = time.perf_counter(), cpu_seconds()
            worker = threading.Thread(target=block)
            worker.start()
            worker.join()
            rates["network"].append(100 / (time.perf_counter() - start))
            cpu["network"].append((cpu_seconds() - used) / 100)
            return rates["network"][-1]

        for round_ in range(1, args.rounds + 1):
            before = network_block()
            line = [f"round {round_}: network {before:.2f} frames/s"]
            for name, (inputs, fmt) in cases.items():
                out = os.path.join(work, f"out-{round_}-{len(rates[name])}-{fmt}")
                jobs = batch.expand(inputs, out, fmt)
                start, used = time.perf_counter(), cpu_seconds()
                summary = batch.run(jobs, model, options, progress=False)
                if summary.failed or summary.aborted:
                    print(
                        f"bench_batch.py: error: {name} failed: {summary.text()}", file=sys.stderr
                    )
                    return 1
                rate = summary.frames / (time.perf_counter() - start)
                cpu[name].append((cpu_seconds() - used) / summary.frames)
                after = network_block()  # the load drifts: compare with the blocks either side
                rates[name].append(rate)
                ratios[name].append(rate / ((before + after) / 2))
                line.append(f"{name} {rate:.2f} ({ratios[name][-1]:.2f}), network {after:.2f}")
                before = after
            print("; ".join(line), flush=True)
        print(f"median of {args.rounds} rounds, {args.threads} threads, level {args.level}:")
        for name, values in rates.items():
            ratio = (
                f", {statistics.median(ratios[name]):.2f} of the network" if name in ratios else ""
            )
            print(
                f"  {name:18s} {statistics.median(values):6.2f} frames/s{ratio}; "
                f"{statistics.median(cpu[name]) * 1e3:.1f} ms CPU per frame"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
