#!/usr/bin/env python3
"""Exports a weights.bin model as an ONNX graph, so that any ONNX runtime can run it.

    python tools/export_onnx.py weights.bin model.onnx [--level N] [--size HxW] [--no-resize]
        [--opset N]

The graph takes "image" (float32 1 x 3 x H x W, RGB in [0, 1]) and returns "disparity" (1 x 1 x
H x W, or the level's own resolution with --no-resize). Only a level-1 export converts back to
weights.bin (tools/convert.py model.onnx weights.bin): a level-k graph has no decoders below k.

Needs the package (pip install -e .) and onnx (pip install onnx). Exit status: 0 on success, 2 for
a bad argument or weights file, 1 if the output cannot be written.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from pydnet_engine import PyDNetError
from pydnet_engine.errors import shown
from pydnet_engine.exporters.onnx import weights_to_onnx, write_onnx
from pydnet_engine.inputs import parse_size
from pydnet_engine.weights import read_weights


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="export_onnx.py",
        description="Export a weights.bin model as an ONNX graph of one level (explicit pads, "
        "the head, and a final Resize in the model's resize convention).",
    )
    parser.add_argument("weights", help="the weights.bin file")
    parser.add_argument("output", help="the .onnx file to write (replaced atomically)")
    parser.add_argument(
        "--level",
        type=int,
        default=1,
        help="the pyramid level whose disparity the graph returns (default: 1, the finest; only "
        "a level-1 graph converts back to weights.bin)",
    )
    parser.add_argument(
        "--size",
        type=parse_size,
        default=None,
        metavar="HxW",
        help="the static input size, multiples of 2**num_levels (default: the model's nominal "
        "input size)",
    )
    parser.add_argument(
        "--no-resize",
        action="store_true",
        help="return the level's own resolution (H / 2**level x W / 2**level) instead of "
        "resizing the disparity to the input size",
    )
    parser.add_argument(
        "--opset", type=int, default=17, help="the ONNX opset to target (default: 17)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # Bad weights or arguments exit 2, an output that cannot be written 1.
    try:
        desc, tensors = read_weights(args.weights)
        model = weights_to_onnx(
            desc,
            tensors,
            level=args.level,
            size=args.size,
            full_size=not args.no_resize,
            opset=args.opset,
        )
    except PyDNetError as exc:
        print(f"export_onnx.py: error: {exc}", file=sys.stderr)
        return 2
    try:
        file_size = write_onnx(model, args.output, [args.weights])  # refuses to overwrite it
    except OSError as exc:
        print(f"export_onnx.py: error: cannot write the output: {exc}", file=sys.stderr)
        return 1

    def dims(value_info: Any) -> str:
        return "x".join(str(d.dim_value) for d in value_info.type.tensor_type.shape.dim)

    resized = "resized to the input size" if not args.no_resize else "at the level's resolution"
    print(f"wrote {shown(args.output)} ({file_size} bytes)")
    print(f"  level:     {args.level} ({resized}, {desc.resize} resize)")
    print(f"  input:     image {dims(model.graph.input[0])} float32, RGB in [0, 1]")
    print(f"  output:    disparity {dims(model.graph.output[0])} (fraction of the image width)")
    print(f"  padding:   {desc.padding}")
    print(f"  head:      {desc.head} x {desc.output_scale:g}")
    print(f"  opset:     {args.opset}")
    print(f"  untrained: {'yes' if desc.untrained else 'no'}")
    if args.level != 1:
        print("  note: a graph of level > 1 lacks the finer decoders; it does not convert back")
    return 0


if __name__ == "__main__":
    sys.exit(main())
