#!/usr/bin/env python3
"""Per-layer profile of the engine, timed by the C library itself.

    python tools/profile.py weights.bin [--threads 2] [--level 1] [--size 256x512] [--repeats 60]
                            [--conv im2col] [--plan PLAN]

Runs the network `repeats` times and prints one row per layer in execution order: name, kernel
(algorithm and micro-kernel), output shape, multiply-accumulates, ms, GFLOP/s and share of the rows;
the first row, "pass", is the pass outside its layers (checks of the frame, the plan, the moments
between layers). Each round runs a profiled pass and a whole inference without the per-layer clock;
every time is a mean over the middle half of the rounds ranked by their time, so the rows add up to
the profiled passes' time; then the same mean of the whole inferences against the sum of the rows
(60 rounds by default: on a noisy host the two differed by up to 2.8% with 30, 1.7% with 60). A
layer's time runs from its start to the barrier that ends it, so it includes load imbalance between
threads. The layers of a band-fused group (kernel "..., band N": N rows of the group's last output a
band) run band by band, interleaved; each row sums its layer's share of every band, so the group's
rows add up to the group's time. $PYDNET_ISA forces an ISA; --conv and --plan are load()'s (the
algorithm of the stride-1 layers; per-layer algorithms, or "measure").
"""

from __future__ import annotations

import argparse
import sys
import warnings

import numpy as np

from pydnet_engine.inputs import parse_size


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("weights", help="weights.bin")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--level", type=int, default=1)
    parser.add_argument("--size", type=parse_size, default=(256, 512), help="HxW (256x512)")
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument(
        "--conv",
        default=None,
        help="auto, im2col, winograd, winograd2, winograd4 or winograd6 ($PYDNET_CONV)",
    )
    parser.add_argument("--plan", default=None, help="a Model's .plan, or 'measure'")
    args = parser.parse_args(argv)

    import pydnet_engine

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            model = pydnet_engine.load(
                args.weights, threads=args.threads, conv=args.conv, plan=args.plan
            )
        rng = np.random.default_rng(0)
        x = model.prepare((rng.random((*args.size, 3)) * 255).astype(np.uint8), size=args.size)
        result = model.profile(x, args.level, args.repeats)
    except pydnet_engine.PyDNetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    layers = result["layers"]
    total_rows = sum(r["mean_ms"] for r in layers)
    h, w = args.size
    print(
        f"{args.weights}: level {args.level}, {h}x{w}, {model.threads} threads, isa {model.isa}, "
        f"mean of the middle half of {args.repeats} rounds"
    )
    print(
        f"{'layer':22s} {'kernel':40s} {'output':>14s} {'MMAC':>8s} {'ms':>8s} "
        f"{'GFLOP/s':>8s} {'share':>6s}"
    )
    for r in layers:
        oh, ow, oc = r["shape"]
        ms = r["mean_ms"]
        gflops = 2 * r["macs"] / (ms * 1e6) if ms > 0 and r["macs"] else 0.0
        print(
            f"{r['name']:22s} {r['kernel']:40s} {f'{oh}x{ow}x{oc}':>14s} "
            f"{r['macs'] / 1e6:8.1f} {ms:8.3f} {gflops:8.1f} {100 * ms / total_rows:5.1f}%"
        )
    macs = sum(r["macs"] for r in layers)
    print(
        f"{'sum of rows':22s} {'':40s} {'':>14s} {macs / 1e6:8.1f} {total_rows:8.3f} "
        f"{2 * macs / (total_rows * 1e6):8.1f}"
    )
    print(
        f"whole network, the same rounds' inferences between the profiled ones: "
        f"{result['total_ms']:.3f} ms "
        f"({2 * macs / (result['total_ms'] * 1e6):.1f} GFLOP/s; rows sum to "
        f"{100 * total_rows / result['total_ms']:.1f}% of it)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
