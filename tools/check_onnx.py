#!/usr/bin/env python3
"""Compare the engine with ONNX Runtime on a weights.bin, through both ONNX routes.

    python tools/check_onnx.py weights.bin [--image PATH] [--size HxW] [--no-torch]

Route 1: export_onnx (this package, no torch) writes the level-1 full-size graph; ONNX Runtime
runs it and the engine runs weights.bin on the same network input (the image resized by the
engine). Route 2 (needs torch): torch.onnx.export of the PyTorch reference wrapped to return
the same output. Each graph is converted back with convert.py's importer, which must give the
same architecture and bit-identical tensors (a torch export carries no 'untrained' flag or
nominal size, so those two are not compared for it). Prints the max abs difference of each
route; exits 1 if one exceeds --tolerance (1e-5) or a round trip differs, 2 on bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from pydnet_engine.inputs import load_image, parse_size


def _ort(path: Path, x: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    chw = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
    return session.run(None, {session.get_inputs()[0].name: chw})[0][0, 0]


def _torch_export(weights: Path, size: tuple[int, int], path: Path) -> None:
    import torch

    from pydnet_engine import torch_reference as ref

    net = ref.load_weights_file(weights)
    desc = net.descriptor
    assert desc is not None

    class FullSize(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return ref.resize_bilinear(self.net(x, 1), size, desc.resize)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            FullSize().eval(), (torch.zeros(1, 3, *size),), str(path), opset_version=17,
            dynamo=False,
        )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("weights", help="a weights.bin file")
    parser.add_argument("--image", help="input image (default: scikit-image's astronaut)")
    parser.add_argument("--size", type=parse_size, help="network input HxW (default: nominal)")
    parser.add_argument("--tolerance", type=float, default=1e-5, help="max abs difference")
    parser.add_argument("--no-torch", action="store_true", help="skip the torch.onnx route")
    args = parser.parse_args(argv)
    # NaN would fail every route and infinity pass any difference
    if not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        parser.error(f"--tolerance must be a finite number >= 0, got {args.tolerance:g}")

    import pydnet_engine
    from pydnet_engine.errors import import_optional
    from pydnet_engine.exporters.onnx import export_onnx
    from pydnet_engine.importers.onnx import convert_onnx
    from pydnet_engine.weights import read_weights

    try:
        # asked for first: each route needs them after the engine has run
        import_optional("onnx", "tools/check_onnx.py", "onnx", "onnx")
        import_optional("onnxruntime", "tools/check_onnx.py", "onnxruntime", "test")
        if not args.no_torch:
            import_optional("torch", "the torch.onnx route (or --no-torch)", "torch", "torch")
        model = pydnet_engine.load(args.weights)
        size = model.network_size(args.size)
        x = model.prepare(load_image(args.image)[0], size=size)
    except pydnet_engine.PyDNetError as exc:
        print(f"check_onnx.py: error: {exc}", file=sys.stderr)
        return 2
    original = read_weights(args.weights)
    engine = model.run_network(x, 1)
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        routes = [("export_onnx", Path(tmp, "export.onnx"))]
        export_onnx(args.weights, routes[0][1], size=size)
        if not args.no_torch:
            routes.append(("torch.onnx.export", Path(tmp, "torch.onnx")))
            _torch_export(Path(args.weights), size, routes[1][1])
        for name, path in routes:
            back = Path(tmp, "back.bin")
            try:
                convert_onnx(path, back)
                desc, tensors = read_weights(back)
                if name != "export_onnx":  # what a torch export cannot carry
                    desc = dataclasses.replace(
                        desc,
                        untrained=original[0].untrained,
                        input_height=original[0].input_height,
                        input_width=original[0].input_width,
                    )
                identical = desc == original[0] and all(
                    np.array_equal(tensors[k], v) for k, v in original[1].items()
                )
            except pydnet_engine.OnnxImportError as exc:
                print(f"{name}: the importer refused the graph: {exc}")
                identical = False
            err = float(np.max(np.abs(engine - _ort(path, x))))
            passed = err <= args.tolerance and identical
            ok &= passed
            print(
                f"{name:18s} max |engine - ONNX Runtime| {err:.2g} at {size[0]}x{size[1]}, "
                f"re-imported weights {'identical' if identical else 'DIFFERENT'}"
                f"{'' if passed else '  FAIL'}"
            )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
