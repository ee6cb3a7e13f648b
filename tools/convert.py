#!/usr/bin/env python3
"""Converts a PyTorch PyD-Net checkpoint to weights.bin (docs/weights-format.md).

    python tools/convert.py ckpt.pt weights.bin [--padding torch|tf_same]
        [--resize half_pixel|tf_legacy] [--input-size 256x512] [--untrained]

Needs the package (pip install -e .) and PyTorch. Exit status: 0 on success, 2 for a bad
argument or a checkpoint that cannot be converted, 1 if the output cannot be written.
"""

from __future__ import annotations

import argparse
import sys

from pydnet_engine.convert import CheckpointError, convert_checkpoint
from pydnet_engine.weights import Descriptor

_MULTIPLE = 2 ** Descriptor().num_levels
_DEFAULT_RESIZE = {"torch": "half_pixel", "tf_same": "tf_legacy"}


def _input_size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH, e.g. 256x512, got {text!r}")
    height, width = (int(p) for p in parts)
    if height <= 0 or width <= 0 or height % _MULTIPLE or width % _MULTIPLE:
        raise argparse.ArgumentTypeError(
            f"height and width must be positive multiples of {_MULTIPLE}, got {height}x{width}"
        )
    return height, width


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="convert.py",
        description="Convert a PyTorch PyD-Net checkpoint (a state_dict of "
        "pydnet_engine.torch_reference.PyDNet, bare or under 'state_dict' or 'model', with or "
        "without a 'module.' prefix) to a weights.bin file.",
    )
    parser.add_argument("checkpoint", help="the PyTorch checkpoint (.pt, .pth)")
    parser.add_argument("output", help="the weights.bin file to write (replaced atomically)")
    parser.add_argument(
        "--padding",
        choices=("torch", "tf_same"),
        default="torch",
        help="the convolution padding the weights were trained with: torch (pad 1 on every "
        "side, the default) or tf_same (TensorFlow 'SAME', for weights ported from TensorFlow)",
    )
    parser.add_argument(
        "--resize",
        choices=("half_pixel", "tf_legacy"),
        default=None,
        help="the bilinear resize convention of the output: half_pixel (torch, "
        "align_corners=False) or tf_legacy (TF1 resize_images). Default: half_pixel with "
        "--padding torch, tf_legacy with --padding tf_same",
    )
    parser.add_argument(
        "--input-size",
        type=_input_size,
        default=(256, 512),
        metavar="HxW",
        help=f"the nominal input size the model was trained at, multiples of {_MULTIPLE} "
        "(default: 256x512)",
    )
    parser.add_argument(
        "--untrained",
        action="store_true",
        help="mark the weights as a random initialisation, not a trained model",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    resize = args.resize or _DEFAULT_RESIZE[args.padding]
    try:
        desc = Descriptor(
            padding=args.padding,
            resize=resize,
            input_height=args.input_size[0],
            input_width=args.input_size[1],
            untrained=args.untrained,
        )
    except ValueError as exc:
        print(f"convert.py: error: {exc}", file=sys.stderr)
        return 2
    try:
        summary = convert_checkpoint(args.checkpoint, args.output, desc)
    except CheckpointError as exc:
        print(f"convert.py: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(f"convert.py: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        reading = exc.filename is not None and str(exc.filename) == str(args.checkpoint)
        if exc.filename is None:
            message = str(exc)  # already says what it could not do
        elif reading:
            message = f"cannot read the checkpoint: {exc}"
        else:
            message = f"cannot write the output: {exc}"
        print(f"convert.py: error: {message}", file=sys.stderr)
        return 2 if reading else 1

    d = summary.descriptor
    print(f"wrote {summary.output} ({summary.file_size} bytes)")
    print(f"  tensors:            {summary.tensor_count}")
    print(f"  parameters:         {summary.parameter_count}")
    print(f"  num_levels:         {d.num_levels}")
    print(f"  encoder_channels:   {', '.join(map(str, d.encoder_channels))}")
    print(f"  decoder_channels:   {', '.join(map(str, d.decoder_channels))}")
    print(f"  upsampler_channels: {d.upsampler_channels}")
    print(f"  padding:            {d.padding}")
    print(f"  resize:             {d.resize}")
    print(f"  leaky_alpha:        {d.leaky_alpha}")
    print(f"  output_scale:       {d.output_scale}")
    print(f"  input size:         {d.input_height}x{d.input_width}")
    print(f"  untrained:          {'yes' if d.untrained else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
