#!/usr/bin/env python3
"""Converts a PyD-Net model to weights.bin (docs/weights-format.md).

    python tools/convert.py MODEL weights.bin [--padding torch|tf_same]
        [--resize half_pixel|tf_legacy] [--head sigmoid|relu|conv] [--input-size 256x512]
        [--untrained]

MODEL is one of:
- a PyTorch checkpoint (.pt, .pth): a state_dict of pydnet_engine.torch_reference.PyDNet;
- a TensorFlow 1 checkpoint of the authors' graphs, read without TensorFlow: its prefix (e.g.
  checkpoint/IROS18/pydnet, the files pydnet.index and pydnet.data-00000-of-00001), its .index
  file or its directory. The variant (IROS18 PyD-Net or PyDNet2) is read from the variables;
- an ONNX graph (.onnx) of a PyD-Net-family network, e.g. exported from PyTorch (needs onnx);
- a TFLite model (.tflite), e.g. the authors' mobile PyDNet++, read without an interpreter
  (needs the tflite package); int8 and float16 weights are dequantised exactly.

Needs the package (pip install -e .); PyTorch only for .pt files. Exit status: 0 on success, 2
for a bad argument or a model that cannot be converted, 1 if the output cannot be written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pydnet_engine import ConversionError, PyDNetError
from pydnet_engine.errors import shown
from pydnet_engine.importers.common import ConversionSummary
from pydnet_engine.inputs import parse_size
from pydnet_engine.weights import HEADS, PADDINGS, RESIZES


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="convert.py",
        description="Convert a PyD-Net model to a weights.bin file: a PyTorch checkpoint (a "
        "state_dict of pydnet_engine.torch_reference.PyDNet, bare or under 'state_dict' or "
        "'model', with or without a 'module.' prefix), a TensorFlow 1 checkpoint of the authors' "
        "graphs (its prefix, .index or directory; no TensorFlow needed), an ONNX graph or a TFLite "
        "model.",
    )
    parser.add_argument(
        "model",
        help="the model: ckpt.pt, a TensorFlow checkpoint prefix, model.onnx or model.tflite",
    )
    parser.add_argument("output", help="the weights.bin file to write (replaced atomically)")
    parser.add_argument(
        "--padding",
        choices=PADDINGS,
        default=None,
        help="PyTorch checkpoints: the convolution padding the weights were trained with: torch "
        "(pad 1 on every side, the default) or tf_same (TensorFlow 'SAME', for weights ported "
        "from TensorFlow). TensorFlow checkpoints are always tf_same; ONNX graphs say theirs",
    )
    parser.add_argument(
        "--resize",
        choices=RESIZES,
        default=None,
        help="PyTorch checkpoints: the bilinear resize convention of the output: half_pixel "
        "(torch, align_corners=False) or tf_legacy (TF1 resize_images). Default: half_pixel with "
        "--padding torch, tf_legacy with --padding tf_same",
    )
    parser.add_argument(
        "--head",
        choices=HEADS,
        default=None,
        help="the head: sigmoid (0.3 * sigmoid, PyD-Net), relu (no scale, PyDNet2) or conv (a "
        "3x3 convolution to one channel and a leaky ReLU, mobile PyDNet++: relative depth). "
        "Default: sigmoid for PyTorch checkpoints; for TensorFlow checkpoints the variant's "
        "(relu for the 4-level PyDNet2, sigmoid otherwise)",
    )
    parser.add_argument(
        "--input-size",
        type=parse_size,
        default=None,
        metavar="HxW",
        help="the nominal input size the model was trained at, multiples of 2**levels "
        "(default: 256x512, or an ONNX graph's input size)",
    )
    parser.add_argument(
        "--untrained",
        action="store_true",
        help="mark the weights as a random initialisation, not a trained model",
    )
    return parser


def _kind(path: str) -> str:
    """'onnx', 'tflite', 'tensorflow' or 'torch', from the file name and what is next to it."""
    from pydnet_engine import TFCheckpointError
    from pydnet_engine.importers.tf_bundle import resolve_prefix

    p = Path(path)
    if p.suffix.lower() in (".onnx", ".tflite"):
        return p.suffix.lower()[1:]
    if p.is_dir():
        return "tensorflow"
    try:
        prefix = resolve_prefix(p)
    except TFCheckpointError:
        return "tensorflow"  # converting it gives the reason
    if Path(f"{prefix}.index").is_file() and not (p.is_file() and prefix == p):
        return "tensorflow"
    return "torch"


def _convert(args: argparse.Namespace, kind: str) -> ConversionSummary:
    """Reads the model and writes weights.bin; a PyDNetError means the model or the arguments,
    an OSError the output."""
    size = args.input_size or (256, 512)
    if kind == "torch":
        from pydnet_engine.importers.torch import convert_checkpoint

        return convert_checkpoint(
            args.model,
            args.output,
            padding=args.padding or "torch",
            resize=args.resize,
            head=args.head or "sigmoid",
            input_size=size,
            untrained=args.untrained,
        )
    given = [f"--{n}" for n in ("padding", "resize") if getattr(args, n) is not None]
    if given:
        what = {
            "tensorflow": "a TensorFlow checkpoint",
            "onnx": "an ONNX graph",
            "tflite": "a TFLite model",
        }[kind]
        raise ConversionError(
            f"{' and '.join(given)} {'apply' if len(given) > 1 else 'applies'} to PyTorch "
            f"checkpoints only: {what} carries its own conventions"
        )
    if kind == "tensorflow":
        from pydnet_engine.importers.tensorflow import convert_tf_checkpoint

        return convert_tf_checkpoint(
            args.model, args.output, head=args.head, input_size=size, untrained=args.untrained
        )
    if args.head is not None:
        raise ConversionError("--head applies to PyTorch and TensorFlow checkpoints only")
    if kind == "tflite":
        if args.input_size is not None:
            raise ConversionError("--input-size does not apply to a TFLite model: its input is")
        from pydnet_engine.importers.tflite import convert_tflite

        return convert_tflite(args.model, args.output, untrained=args.untrained)
    from pydnet_engine.importers.onnx import convert_onnx

    return convert_onnx(
        args.model, args.output, input_size=args.input_size, untrained=args.untrained or None
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    kind = _kind(args.model)
    # A model that cannot be converted exits 2, an output that cannot be written 1.
    try:
        summary = _convert(args, kind)
    except PyDNetError as exc:
        print(f"convert.py: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"convert.py: error: cannot write the output: {exc}", file=sys.stderr)
        return 1

    d = summary.descriptor
    print(f"wrote {shown(summary.output)} ({summary.file_size} bytes)")
    for note in summary.notes:
        print(f"  {note}")
    print(f"  tensors:            {summary.tensor_count}")
    print(f"  parameters:         {summary.parameter_count}")
    print(f"  num_levels:         {d.num_levels}")
    print(f"  encoder_channels:   {', '.join(map(str, d.encoder_channels))}")
    print(f"  decoder_channels:   {', '.join(map(str, d.decoder_channels))}")
    print(f"  upsampler_channels: {d.upsampler_channels}")
    print(f"  padding:            {d.padding}")
    print(f"  resize:             {d.resize}")
    print(f"  head:               {d.head}")
    print(f"  output:             {d.output}")
    print(f"  output levels:      1..{d.levels_with_output}")
    print(f"  leaky_alpha:        {d.leaky_alpha}")
    print(f"  output_scale:       {d.output_scale}")
    print(f"  input size:         {d.input_height}x{d.input_width}")
    print(f"  untrained:          {'yes' if d.untrained else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
