#!/usr/bin/env python3
"""Compare the engine with the PyTorch reference on one input, at every level, per algorithm.

    python tools/check.py ckpt.pt weights.bin [--image PATH] [--layers] [--conv im2col winograd4]

The reference is pydnet_engine.torch_reference.PyDNet with the checkpoint's weights and the
conventions recorded in weights.bin, run in float64; the engine runs weights.bin once per
convolution algorithm (im2col, Winograd F(4,3), F(6,3), and the automatic per-layer choice). All
see the same network input (the image resized by the engine to the model's input size). Prints
the max abs and max relative error of the disparity per level and algorithm (and per layer with
--layers) and exits 1 when a level's max abs error exceeds its tolerance (1e-5 for im2col, 1e-4
for Winograd and auto, or --tolerance), 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings

import numpy as np

from pydnet_engine.constants import CONVS
from pydnet_engine.inputs import load_image, parse_size


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="PyTorch checkpoint (.pt) the weights came from")
    parser.add_argument("weights", help="weights.bin made from it by tools/convert.py")
    parser.add_argument("--image", help="input image (default: scikit-image's astronaut)")
    parser.add_argument("--size", type=parse_size, help="network input HxW (default: nominal)")
    parser.add_argument("--layers", action="store_true", help="also compare every layer")
    parser.add_argument(
        "--tolerance", type=float, help="max abs error allowed (default 1e-5 im2col, 1e-4 others)"
    )
    parser.add_argument(
        "--conv",
        nargs="+",
        default=["im2col", "winograd2", "winograd4", "winograd6", "auto"],
        choices=CONVS,
    )
    parser.add_argument("--threads", type=int, help="engine threads (default: all cores)")
    args = parser.parse_args(argv)
    # NaN would pass every comparison (abs_err > nan is False), infinity would pass everything
    if args.tolerance is not None and not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        parser.error(f"--tolerance must be a finite number >= 0, got {args.tolerance:g}")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads must be at least 1, got {args.threads}")

    import pydnet_engine
    from pydnet_engine.errors import import_optional

    try:
        torch = import_optional("torch", "tools/check.py", "torch", "torch")
    except pydnet_engine.MissingDependencyError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from pydnet_engine import torch_reference as ref
    from pydnet_engine.importers.torch import load_checkpoint, state_dict_to_tensors
    from pydnet_engine.weights import read_weights

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
            models = {
                c: pydnet_engine.load(args.weights, threads=args.threads, conv=c) for c in args.conv
            }
        model = models[args.conv[0]]
        desc, _ = read_weights(args.weights)
        tensors = state_dict_to_tensors(load_checkpoint(args.checkpoint), desc)
        img, source = load_image(args.image)
        x = model.prepare(img, size=args.size)
    except pydnet_engine.PyDNetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    net = ref.PyDNet.from_descriptor(desc)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in tensors.items()})
    net = net.double().eval()
    t = torch.from_numpy(x.astype(np.float64)).permute(2, 0, 1)[None]
    h, w = x.shape[:2]
    print(f"input: {source}, network size {h}x{w}, padding {desc.padding}, resize {desc.resize}")
    print(f"isa {model.isa}; max abs / max rel error of the disparity against float64 torch")
    print("level  " + "".join(f"{c:>24s}" for c in args.conv) + "   disparity range")
    failed = []
    for level in range(1, desc.levels_with_output + 1):
        with torch.no_grad():
            want = ref.resize_bilinear(net(t, level=level), (h, w), desc.resize)[0, 0].numpy()
        row = f"{level:5d}  "
        for conv, m in models.items():
            got = m.run_network(x, level).astype(np.float64)
            abs_err = float(np.abs(got - want).max())
            rel_err = float((np.abs(got - want) / np.maximum(np.abs(want), 1e-12)).max())
            limit = args.tolerance
            if limit is None:  # not `or`: --tolerance 0 is a tolerance
                limit = 1e-5 if conv == "im2col" else 1e-4
            if not abs_err <= limit:  # a NaN error fails too
                failed.append(f"level {level} {conv}: {abs_err:.3e} > {limit:g}")
            row += f"{abs_err:12.3e}/{rel_err:.2e}"
        print(row + f"   [{want.min():.4f}, {want.max():.4f}]")
        if args.layers:
            with torch.no_grad():
                reference = net.forward_layers(t, level)
            all_layers = {conv: m.layers(x, level) for conv, m in models.items()}
            for name, value in reference.items():
                r = value[0].permute(1, 2, 0).numpy()
                cells = ""
                for conv in models:
                    e = np.abs(all_layers[conv][name].astype(np.float64) - r)
                    cells += f"{e.max():12.3e}/{(e / np.maximum(np.abs(r), 1e-6)).max():.2e}"
                print(f"    {name:24s}{cells}   max |x| {np.abs(r).max():.3g}")
    for line in failed:
        print("ABOVE TOLERANCE:", line)
    print("OK" if not failed else "FAIL")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
