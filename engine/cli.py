"""python -m pydnet_engine INPUT... -o OUT (also installed as pydnet-depth): depth for images,
folders, globs, videos and cameras. The work is in batch (jobs and the pipeline), media
(decoding) and outputs (formats, atomic writes); this is the command line in front of them."""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import statistics
import sys
import threading
import time
import warnings
from typing import Any

import numpy as np

from . import (
    InvalidInputError,
    PyDNetError,
    UntrainedModelWarning,
    load,
    load_bundled,
    load_pretrained,
)
from .errors import shown
from .files import overwritten_source
from .inputs import load_image, parse_size
from .outputs import FORMATS, OutputError

EXAMPLES = """\
examples:
  one image, colour (near is bright):
    python -m pydnet_engine photo.jpg -o depth.png
  the raw float32 disparity (.npy or .pfm), or 16-bit with its scale in the PNG:
    python -m pydnet_engine photo.jpg -o depth.npy
    python -m pydnet_engine photo.jpg -o depth.png --format png16
  a folder tree (recursive; the outputs mirror it), resumable after an interruption:
    python -m pydnet_engine photos/ -o depths/ --skip-existing
  a glob, all on one colour scale:
    python -m pydnet_engine 'drives/**/*.jpg' -o depths/ --range 0:0.3
  a video, as a colour video, or beside its input, or frame by frame:
    python -m pydnet_engine drive.mp4 -o drive-depth.mp4
    python -m pydnet_engine drive.mp4 -o drive-depth.mp4 --side-by-side
    python -m pydnet_engine drive.mp4 -o frames/ --format npy
  a live camera (always the newest frame), in a window or written to disk:
    python -m pydnet_engine --camera 0
    python -m pydnet_engine --camera 0 --no-window -o live/ --max-frames 300
  a folder on a Ray cluster, the paths shared by every node (docs/distributed.md):
    python -m pydnet_engine /shared/photos/ -o /shared/depths/ --ray auto --skip-existing
  a sample photograph, with the time of every pyramid level:
    python -m pydnet_engine --sample -o depth.png --timing
  the authors' trained models (real depth; each downloaded once, then --model NAME):
    python -m pydnet_engine download --list

Formats: png (colour map), png16 (value * disparity_scale from the PNG's text = disparity),
npy, pfm, mp4 (videos). Videos and cameras need pip install 'pydnet-engine[video]'; the
camera window needs OpenCV's GUI build (opencv-python, not opencv-python-headless).
Exit status: 0 done, 1 some input failed or the output could not be written, 2 bad usage.
"""


def parse_range(text: str) -> tuple[float, float]:
    """MIN:MAX disparities of the colour map's two ends."""
    parts = text.split(":")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN:MAX, e.g. 0:0.3, got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise argparse.ArgumentTypeError(f"MIN and MAX must be finite, MIN < MAX, got {text!r}")
    return lo, hi


def _positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(text)


def _camera(text: str) -> int | str:
    return int(text) if text.isdigit() else text


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m pydnet_engine",
        description="Depth (disparity) with PyD-Net for images, folders, globs, videos and "
        "cameras.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "inputs",
        nargs="*",
        metavar="INPUT",
        help="images, videos, folders (recursive) or globs (quote them: '**' recurses)",
    )
    p.add_argument("--sample", action="store_true", help="a sample photograph instead")
    p.add_argument(
        "--camera",
        type=_camera,
        metavar="N",
        help="a camera by index (0 is the first), or a stream URL or video file played live",
    )
    p.add_argument(
        "-o",
        "--output",
        help="an output file (.png, .npy, .pfm, .mp4) for one input, else a folder",
    )
    p.add_argument("--format", choices=FORMATS, help="output format (default: png, mp4 for videos)")
    p.add_argument(
        "--side-by-side", action="store_true", help="the input beside the depth (png, mp4)"
    )
    p.add_argument(
        "--range",
        type=parse_range,
        metavar="MIN:MAX",
        help="fixed disparities of the colour map's ends (default: per image; per video from "
        "its first frames)",
    )
    p.add_argument(
        "--skip-existing", action="store_true", help="keep outputs that exist (resume a run)"
    )
    p.add_argument("--no-window", action="store_true", help="camera: write -o, show nothing")
    p.add_argument(
        "--max-frames", type=_positive, metavar="N", help="the first N frames of each video"
    )
    p.add_argument(
        "--allow-large-images",
        action="store_true",
        help="decode images over Pillow's decompression-bomb limit (89 megapixels)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--weights", help="weights.bin (default: $PYDNET_WEIGHTS, then bundled)")
    source.add_argument(
        "--model",
        metavar="NAME",
        help="a released model, downloaded once: pydnet, pydnet2 or pydnet++ "
        "(python -m pydnet_engine download --list)",
    )
    p.add_argument("--level", type=int, default=1, help="pyramid level 1 (best) .. 6")
    p.add_argument("--size", type=parse_size, help="network input size HxW (default 256x512)")
    p.add_argument("--threads", type=int, help="threads (default: all cores)")
    p.add_argument("--timing", action="store_true", help="also time every level (median of 5 runs)")
    cluster = p.add_argument_group("on a Ray cluster (pip install 'pydnet-engine[ray]')")
    cluster.add_argument(
        "--ray",
        nargs="?",
        const="",
        type=_ray_address,
        metavar="ADDRESS",
        help="spread INPUT... over a Ray cluster: auto, ray://HOST:PORT or HOST:PORT; alone, "
        "ray.init()'s choice ($RAY_ADDRESS, a cluster started here, else a local instance). "
        "Inputs and -o must be paths that every node sees",
    )
    cluster.add_argument(
        "--cpus-per-worker",
        type=_positive,
        metavar="N",
        help="--ray: the CPUs, and threads, of each worker (default 1)",
    )
    return p


def _ray_address(text: str) -> str:
    if text and not re.fullmatch(r"auto|local|ray://\S+|\S+:\d+", text):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a Ray address (auto, ray://HOST:PORT or HOST:PORT); to start a "
            "local Ray instance, put --ray after the inputs"
        )
    return text


def load_model(args: argparse.Namespace) -> Any:
    """The model the options ask for: --model, --weights, else $PYDNET_WEIGHTS, else the bundled
    one (with a note that it is untrained)."""
    if args.model:
        return load_pretrained(args.model, args.threads)
    weights = args.weights or os.environ.get("PYDNET_WEIGHTS")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UntrainedModelWarning)
        model = load(weights, args.threads) if weights else load_bundled(args.threads)
    if caught:
        print(
            "note: using the bundled UNTRAINED model (random weights): the output only shows "
            "that the engine runs. For real depth: --model pydnet (downloaded once).",
            file=sys.stderr,
        )
    return model


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    modes = sum((bool(args.inputs), args.sample, args.camera is not None))
    if modes != 1:
        parser.error("give INPUT..., --sample or --camera N (one of them)")
    if args.output is None and not (args.camera is not None and not args.no_window):
        parser.error("-o OUT is needed (only the camera window writes nothing)")
    if args.side_by_side and args.format not in (None, "png", "mp4"):
        parser.error("--side-by-side is for colour outputs (png, mp4)")
    if args.sample and args.output.lower().endswith(".mp4"):
        parser.error("--sample is a photograph: write .png, .npy or .pfm")
    if args.timing and args.camera is not None:
        parser.error("--timing is for images and videos")
    if args.ray is None:
        if args.cpus_per_worker is not None:
            parser.error("--cpus-per-worker is for --ray (locally, use --threads)")
    elif not args.inputs:
        parser.error("--ray is for INPUT... (not --sample or --camera)")
    elif args.threads is not None or args.timing:
        parser.error(
            "with --ray, each worker runs --cpus-per-worker threads (no --threads, no --timing)"
        )


def _first_frame(job: Any) -> np.ndarray:
    from .media import Video, read_image

    if job.kind == "image":
        return read_image(job.source)
    with Video(job.source) as video:
        return next(iter(video))


def _print_timing(model: Any, img: np.ndarray, size: Any) -> None:
    x = model.prepare(img, size=size)
    print("level  median ms (5 runs, network only)")
    for level in range(1, model.info.output_levels + 1):
        model.run_network(x, level)
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            model.run_network(x, level)
            times.append(time.perf_counter() - t0)
        print(f"{level:5d}  {statistics.median(times) * 1e3:9.1f}")


def _sample_format(output: str, fmt: str | None) -> str:
    """The format --sample writes to ``output``: as for one image input, the extension and
    --format must agree; InvalidInputError otherwise, before the model loads."""
    from .batch import named_format, output_format

    named = output_format(output)
    if named is not None:
        fmt = named_format(output, named, fmt)
    if fmt is None:
        raise InvalidInputError(
            f"-o {shown(output)}: name a .png, .npy or .pfm file (or give --format)"
        )
    if fmt == "mp4":
        raise InvalidInputError("--sample is a photograph: mp4 is for videos (use png)")
    return fmt


def _run_sample(model: Any, args: argparse.Namespace, options: Any, fmt: str) -> int:
    from .outputs import encode, write_file

    img = load_image(None)[0]
    start = time.perf_counter()
    disparity = model.infer(img, options.level, size=options.size)
    elapsed = time.perf_counter() - start
    data = encode(
        disparity,
        fmt,
        output_bound=model.info.output_bound,
        value_range=options.value_range,
        image=img if options.side_by_side else None,
    )
    write_file(args.output, data)
    h, w = model.network_size(options.size)
    print(
        f"scikit-image's astronaut photograph ({img.shape[0]}x{img.shape[1]}) -> "
        f"{shown(args.output)}: level {options.level}, network input {h}x{w}, {model.threads} "
        f"threads, {elapsed * 1e3:.1f} ms (first call)"
    )
    if args.timing:
        _print_timing(model, img, options.size)
    return 0


def _run(args: argparse.Namespace) -> int:
    from . import batch
    from .media import allow_large_images

    if args.allow_large_images:
        allow_large_images()
    options = batch.Options(
        level=args.level,
        size=args.size,
        value_range=args.range,
        side_by_side=args.side_by_side,
        skip_existing=args.skip_existing,
        max_frames=args.max_frames,
    )
    # Every argument is checked before the model loads (seconds, or a download).
    jobs = None
    if args.inputs:
        jobs = batch.expand(args.inputs, args.output, args.format)
    sample_format = _sample_format(args.output, args.format) if args.sample else None
    if isinstance(args.camera, str) and args.output is not None:
        played = overwritten_source(args.output, [args.camera])  # a video file played live
        if played is not None:
            raise InvalidInputError(
                f"the output {shown(args.output)} would replace the input {shown(played)} (the "
                "same file); nothing was written: write to another folder or file name with -o"
            )
    if args.ray is not None:
        from .distributed import require_ray

        require_ray()  # before the model loads, too
    model = load_model(args)
    batch.check_model(model, options)
    if sample_format is not None:
        return _run_sample(model, args, options, sample_format)
    if args.camera is not None:
        summary = batch.run_camera(
            model,
            args.camera,
            options,
            output=args.output,
            fmt=args.format,
            window=not args.no_window,
        )
        print(summary.text())
        return 0
    assert jobs is not None
    progress = False if args.no_progress else None
    if args.ray is not None:
        result = _run_ray(args, jobs, options, progress)
    else:
        result = batch.run(jobs, model, options, progress=progress)
    print(result.text())
    if result.aborted:
        print(f"error: {result.aborted}", file=sys.stderr)
    if args.timing:
        try:
            _print_timing(model, _first_frame(jobs[0]), args.size)
        except PyDNetError as e:
            print(f"note: no timing: {e}", file=sys.stderr)
    return result.exit_code


def _run_ray(args: argparse.Namespace, jobs: Any, options: Any, progress: Any) -> Any:
    from .distributed import run_jobs
    from .pretrained import download

    # The weights that load_model() has just loaded: the driver sends their file's bytes.
    if args.model:
        weights = download(args.model)
    else:
        weights = args.weights or os.environ.get("PYDNET_WEIGHTS")
    return run_jobs(
        jobs,
        weights,
        options,
        address=args.ray or None,
        cpus_per_worker=args.cpus_per_worker or 1,
        allow_large_images=args.allow_large_images,
        progress=progress,
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["download"]:  # pydnet-depth download, as python -m pydnet_engine download
        from .pretrained import main as download_main

        return download_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    _check(parser, args)
    # SIGTERM ends a run as Ctrl-C does, so that what is half-written is removed.
    restore = None
    if threading.current_thread() is threading.main_thread():
        restore = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with warnings.catch_warnings():
            from PIL import Image

            # Pillow only warns between its limit and twice it: refuse those images too.
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            return _run(args)
    except OutputError as e:  # the output could not be written: exit status 1, as documented
        print(f"error: {e}", file=sys.stderr)
        return 1
    except PyDNetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "interrupted: outputs written so far are complete; resume with --skip-existing",
            file=sys.stderr,
        )
        return 130
    finally:
        if restore is not None:
            signal.signal(signal.SIGTERM, restore)
