"""Writes csrc/tests/golden.bin: reference disparities from the PyTorch reference, for the C tests.

Run once (the output is committed; the C tests need no Python on the device):

    python csrc/tests/make_golden.py [--check-weights DIR]

The weights are those of csrc/tests/weights_gen.c (the same 64-bit LCG, values k * 2^-e exact in
float32), written here with pydnet_engine.weights.encode_weights, and the disparities are computed
by pydnet_engine.torch_reference in float64 on the test picture of gen_image_u8 (divided by 255
in float32). Nothing of the C library is used. Each record keeps the CRC-32 of the weights file,
so the C test first checks that its generator wrote the very same bytes.

--check-weights DIR compares the files with DIR/<arch>.bin written by the C generator
(`make_weights ARCH DIR/ARCH.bin --seed 1`), byte for byte.

golden.bin, little-endian: "PYDGOLD1", u32 record count, u32 0; then per record: char arch[16]
(NUL-padded), u32 weights seed, u32 weights CRC-32, u32 weights size, u32 image seed,
u32 net height, u32 net width, u32 level, u32 out height, u32 out width, u32 0, and
out height x out width float32 (the disparity, row-major).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import torch

from pydnet_engine.torch_reference import load_weights_bytes, resize_bilinear
from pydnet_engine.weights import Descriptor, encode_weights, expected_shapes

HERE = Path(__file__).resolve().parent
MASK64 = (1 << 64) - 1

# As known_archs in weights_gen.c.
_SMALL = Descriptor(
    num_levels=4,
    encoder_channels=(8, 13, 24, 35),
    decoder_channels=(24, 17, 12, 8),
    upsampler_channels=5,
    padding="torch",
    resize="half_pixel",
    leaky_alpha=0.2,
    output_scale=0.3,
    input_height=64,
    input_width=128,
    untrained=True,
)
ARCHS = {
    "small": _SMALL,
    "small_tf": dataclasses.replace(
        _SMALL, padding="tf_same", resize="tf_legacy", leaky_alpha=0.1, output_scale=0.25
    ),
    "small_relu": dataclasses.replace(
        _SMALL, padding="tf_same", resize="tf_legacy", output_scale=1.0, head="relu"
    ),
    "small_conv": dataclasses.replace(
        _SMALL,
        padding="tf_same",
        resize="tf_legacy",
        output_scale=0.5,
        head="conv",
        output_levels=3,
    ),
}

WEIGHTS_SEED = 1
IMAGE_SEED = 3
NET_SIZE = (64, 128)
# (arch, level, output size or None for the level's own resolution)
RECORDS = [
    ("small", 1, None),
    ("small", 3, None),
    ("small", 3, (24, 40)),
    ("small", 4, None),
    ("small_tf", 2, None),
    ("small_tf", 3, (24, 40)),
    ("small_relu", 1, None),
    ("small_relu", 2, (24, 40)),
    ("small_conv", 1, None),
    ("small_conv", 3, (24, 40)),
]


class Lcg:
    """weights_gen.c's lcg_next: state = state * 6364136223846793005 + 1442695040888963407."""

    def __init__(self, seed: int) -> None:
        self.state = seed & MASK64

    def next(self) -> int:
        self.state = (self.state * 6364136223846793005 + 1442695040888963407) & MASK64
        return self.state


def weight_exponent(fan_in: float, alpha: float) -> int:
    bound2 = 6.0 / ((1.0 + alpha * alpha) * fan_in)
    e = 0
    while math.ldexp(1.0, 30 - 2 * e) > bound2:
        e += 1
    return e


def generated_tensors(desc: Descriptor, seed: int) -> dict[str, np.ndarray]:
    """The tensors of gen_weights(desc, seed), in the canonical order."""
    rng = Lcg(seed)
    alpha = float(np.float32(desc.leaky_alpha))
    tensors = {}
    for name, shape in expected_shapes(desc).items():
        upsampler = ".upsampler." in name
        if name.endswith(".bias"):
            e = 18
        else:
            fan_in = float(shape[0]) if upsampler else float(shape[1] * shape[2] * shape[3])
            e = weight_exponent(fan_in, alpha) + (1 if upsampler else 0)
        if ".disp6." in name:
            e -= 1 if name.endswith(".bias") else 4
        count = math.prod(shape)
        ks = np.array([(rng.next() >> 48) - 32768 for _ in range(count)], dtype=np.float64)
        tensors[name] = (ks * 2.0**-e).astype(np.float32).reshape(shape)
    return tensors


def image_u8(height: int, width: int, seed: int) -> np.ndarray:
    """gen_image_u8: ramps, 8x8 checks and 5-bit noise."""
    rng = Lcg(seed)
    out = np.empty((height, width, 3), dtype=np.uint8)
    for y in range(height):
        for x in range(width):
            for c in range(3):
                noise = rng.next() >> 59
                ramp = (x * (c + 1) * 7 + y * (3 - c) * 5) & 127
                check = (((x >> 3) ^ (y >> 3)) & 1) * 64
                out[y, x, c] = ramp + check + noise
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output", type=Path, default=HERE / "golden.bin")
    parser.add_argument("--check-weights", type=Path, default=None)
    args = parser.parse_args()

    files = {}
    for arch, desc in ARCHS.items():
        data = encode_weights(generated_tensors(desc, WEIGHTS_SEED), desc)
        files[arch] = data
        if args.check_weights is not None:
            c_file = (args.check_weights / f"{arch}.bin").read_bytes()
            if c_file != data:
                raise SystemExit(f"{arch}: the C generator's file differs from encode_weights'")
            print(f"{arch}: the C generator's file is identical ({len(data)} bytes)")

    img = image_u8(*NET_SIZE, IMAGE_SEED)
    x32 = img.astype(np.float32) / np.float32(255.0)
    x = torch.from_numpy(x32).permute(2, 0, 1)[None].double()

    out = bytearray(b"PYDGOLD1" + struct.pack("<II", len(RECORDS), 0))
    for arch, level, size in RECORDS:
        data = files[arch]
        model = load_weights_bytes(data).double()
        with torch.no_grad():
            disparity = model(x, level)
            if size is not None:
                disparity = resize_bilinear(disparity, size, ARCHS[arch].resize)
        d = disparity[0, 0].numpy().astype(np.float32)
        out += struct.pack(
            "<16s10I",
            arch.encode(),
            WEIGHTS_SEED,
            zlib.crc32(data),
            len(data),
            IMAGE_SEED,
            NET_SIZE[0],
            NET_SIZE[1],
            level,
            d.shape[0],
            d.shape[1],
            0,
        )
        out += d.astype("<f4").tobytes()
        print(f"{arch} level {level} -> {d.shape[0]}x{d.shape[1]}: {d.min():.6f}..{d.max():.6f}")
    args.output.write_bytes(bytes(out))
    print(f"wrote {args.output} ({len(out)} bytes)")


if __name__ == "__main__":
    main()
