"""Each C kernel against an independent numpy float64 reference, over awkward shapes.

The kernels are called through the raw cffi binding (the region of kernels.h between the
PYDNET_KERNELS_CDEF markers). Every output buffer is pre-filled with a NaN of a recognisable bit
pattern: a kernel that leaves an element unwritten shows as that NaN inside the written region, and
one that writes outside its channel slice shows as a changed pattern outside it. Channels of the
input outside the slice a kernel should read are NaN too, so reading them poisons the result.
Scratch memory is NaN-filled for the same reason. All random data comes from fixed seeds.

The numpy references are written from the documented formulas (kernels.h, the conventions note),
not from the C code, and are themselves checked once against torch so that they do not merely
confirm the kernels' own reading of the spec.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import pydnet_engine
from conftest import model_bytes, random_input
from pydnet_engine._pydnet import ffi, lib

# ------------------------------------------------------------------------------------------------
# helpers

# A quiet NaN with a payload: an element still holding exactly these bits was never written.
SENTINEL_BITS = np.uint32(0x7FC0DEAD)
SENTINEL = SENTINEL_BITS.view(np.float32)

NONE, LEAKY = lib.PYD_ACTIVATION_NONE, lib.PYD_ACTIVATION_LEAKY_RELU
# (activation, alpha). NONE is given a non-zero alpha to check that alpha is then ignored.
ACTIVATIONS = [(NONE, 0.5), (LEAKY, 0.2), (LEAKY, 0.37)]
ACT_IDS = ["none", "leaky0.2", "leaky0.37"]


@dataclass(frozen=True)
class ConvKernel:
    """One GEMM micro-kernel of the build: its name, index in the kernel list, and tile of mr
    output pixels by nr output channels."""

    name: str
    index: int
    mr: int
    nr: int
    supported: bool


def _conv_kernels() -> list[ConvKernel]:
    kernels = []
    for i in range(lib.pyd_gemm_ukernel_count()):
        kernels.append(
            ConvKernel(
                ffi.string(lib.pyd_gemm_ukernel_name(i)).decode(),
                i,
                int(lib.pyd_gemm_ukernel_mr(i)),
                int(lib.pyd_gemm_ukernel_nr(i)),
                bool(lib.pyd_isa_supported(lib.pyd_gemm_ukernel_isa(i))),
            )
        )
    return kernels


CONV_KERNELS = _conv_kernels()
# Each kernel the build has; those whose ISA this CPU (or OS) lacks are skipped, visibly.
KERNEL_PARAMS = [
    pytest.param(k, id=k.name, marks=[] if k.supported else [pytest.mark.skip(f"no {k.name} here")])
    for k in CONV_KERNELS
]


def sentinel_buffer(n: int) -> np.ndarray:
    return np.full(n, SENTINEL, dtype=np.float32)


def is_sentinel(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32) == SENTINEL_BITS


def fptr(a: np.ndarray, offset: int = 0):
    """A float* to a[offset] (a C-contiguous float32 array)."""
    assert a.dtype == np.float32 and a.flags.c_contiguous
    return ffi.from_buffer("float[]", a, require_writable=a.flags.writeable) + offset


def dot_tolerance(absref: np.ndarray, k: int) -> np.ndarray:
    """Allowed error of an output that is bias + a K-term float32 dot product.

    The kernels accumulate in float32 (unit roundoff u = 2^-24 ~ 6e-8). Each of the K additions
    rounds by at most u times the running sum, and |running sum| <= S = |bias| + sum |a_k w_k|,
    so the error is at most K u S in the worst case and about sqrt(K) u S for independent
    roundings (the usual probabilistic bound; any blocked or vectorised order is no worse). The
    final float32 rounding and a leaky ReLU multiply add 2 u S. 1e-6 = 16 u, so
    1e-6 * sqrt(K) * S leaves a factor of 16 over the probabilistic bound, and still fails on
    any real indexing error (which is of the order of S itself). S is computed per element (the
    reference on |input| and |weights|), so cancellation in the result does not make the test
    tighter than the arithmetic allows.
    """
    return 1e-6 * math.sqrt(k) * absref + 1e-30


# Winograd's allowed error, as a multiple of the direct-convolution tolerance. The transforms
# multiply the rounding of the transformed input and weights by the norms of A, B and G
# (Barabasz et al., arXiv 1803.10986), more for F(6,3)'s larger matrices. Measured worst ratios
# over WINOGRAD_SIZES x WINOGRAD_CHANNELS and a 96 -> 64 layer, every micro-kernel here: 1.16
# (F(4,3)) and 5.3 (F(6,3)); the factors leave about 3.5x over that. F(2,3), whose matrices hold
# only 0, +-1 and +-1/2, stays below the direct tolerance: 0.099 at worst over the same cases and
# 8x16 and 16x32 maps of 96 -> 64 and 128 -> 128 channels (AVX2 and scalar kernels), so 0.4.
WINOGRAD_ERROR_FACTOR = {2: 0.4, 4: 4.0, 6: 20.0}


def assert_close(got, ref, tol, what: str) -> None:
    got = np.asarray(got, dtype=np.float64)
    assert got.shape == ref.shape, f"{what}: shape {got.shape} != {ref.shape}"
    assert not np.isnan(got).any(), f"{what}: NaN in the output (unwritten or poisoned element)"
    err = np.abs(got - ref)
    bad = err > tol
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        ratio = float(np.max(err / tol))
        pytest.fail(
            f"{what}: {int(bad.sum())} of {bad.size} elements out of tolerance; first at {idx}: "
            f"got {got[idx]!r}, expected {ref[idx]!r}, tol {np.broadcast_to(tol, ref.shape)[idx]!r}"
            f" (worst err/tol {ratio:.3g})"
        )


def leaky(v: np.ndarray, activation: int, alpha: float) -> np.ndarray:
    if activation == LEAKY:
        # alpha reaches C as a float32: use the same value.
        a = float(np.float32(alpha))
        return np.where(v > 0, v, v * a)
    return v


# ------------------------------------------------------------------------------------------------
# 3x3 convolution: reference


def conv_geometry(n: int, stride: int, padding: str) -> tuple[int, int]:
    """(output size, padding before) of a 3x3 convolution along one axis."""
    if padding == "tf_same":
        out = -(-n // stride)  # ceil(n / stride)
        total = max((out - 1) * stride + 3 - n, 0)
        return out, total // 2
    assert padding == "torch"
    return (n + 2 - 3) // stride + 1, 1


def conv3x3_ref(x, w, b, stride, pad_top, pad_left, out_h, out_w):
    """float64 3x3 convolution of x (H, W, Cin) with w (Cout, Cin, 3, 3): the sum and the sum of
    absolute terms (for the tolerance), both (out_h, out_w, Cout), before any activation."""
    h, wd, _ = x.shape
    x = x.astype(np.float64)
    w = w.astype(np.float64)
    acc = np.broadcast_to(b.astype(np.float64), (out_h, out_w, w.shape[0])).copy()
    absacc = np.abs(acc)
    for ky in range(3):
        rows = np.arange(out_h) * stride - pad_top + ky
        row_ok = (rows >= 0) & (rows < h)
        for kx in range(3):
            cols = np.arange(out_w) * stride - pad_left + kx
            col_ok = (cols >= 0) & (cols < wd)
            patch = x[np.clip(rows, 0, h - 1)][:, np.clip(cols, 0, wd - 1)]
            patch = patch * (row_ok[:, None] & col_ok[None, :])[:, :, None]
            tap = w[:, :, ky, kx].T  # (Cin, Cout)
            acc += patch @ tap
            absacc += np.abs(patch) @ np.abs(tap)
    return acc, absacc


def run_conv3x3(
    kernel: ConvKernel,
    x,
    w,
    b,
    *,
    stride,
    pad_top,
    pad_left,
    out_h,
    out_w,
    activation,
    alpha,
    threads,
    in_extra=0,
    in_offset=0,
    out_extra=0,
    out_offset=0,
    lead=0,
    winograd=0,
    ws=False,
):
    """Runs the convolution on the kernel: im2col, or with winograd = 2, 4 or 6 Winograd F(m, 3)
    (ws: by the weights-stationary schedule).
    The input is the channel slice [in_offset, in_offset + Cin) of a
    buffer with in_stride = Cin + in_extra (other channels NaN); the output is written to channels
    [out_offset, out_offset + Cout) of a buffer with out_stride = Cout + out_extra, starting `lead`
    floats in. Returns (the output slice (out_h, out_w, Cout), the whole output buffer)."""
    h, wd, cin = x.shape
    cout = w.shape[0]
    in_stride, out_stride = cin + in_extra, cout + out_extra
    assert in_offset + cin <= in_stride and out_offset + cout <= out_stride
    inbuf = np.full((h, wd, in_stride), np.nan, dtype=np.float32)
    inbuf[:, :, in_offset : in_offset + cin] = x
    inbuf_before = inbuf.copy()

    shape = ffi.new("pyd_conv3x3_shape *")
    shape.in_height, shape.in_width, shape.in_channels, shape.in_stride = h, wd, cin, in_stride
    shape.out_height, shape.out_width = out_h, out_w
    shape.out_channels, shape.out_stride = cout, out_stride
    shape.stride, shape.pad_top, shape.pad_left = stride, pad_top, pad_left
    shape.activation, shape.alpha = activation, alpha

    tail = 7  # floats after the last output pixel that must stay untouched
    pixels = out_h * out_w
    outbuf = sentinel_buffer(lead + pixels * out_stride + tail)
    weights = np.ascontiguousarray(w, np.float32)
    bias = np.ascontiguousarray(b, np.float32)
    if winograd:
        run = lib.pyd_conv3x3_winograd_ws_run if ws else lib.pyd_conv3x3_winograd_run
        status = run(
            winograd, kernel.index, shape, fptr(inbuf, in_offset), fptr(weights), fptr(bias),
            fptr(outbuf, lead + out_offset), threads,
        )  # fmt: skip
        assert status == 0, f"Winograd F({winograd}, 3) (ws {ws}) on {kernel.name} failed"
    else:
        status = lib.pyd_conv3x3_run(
            kernel.index,
            shape,
            fptr(inbuf, in_offset),
            fptr(weights),
            fptr(bias),
            fptr(outbuf, lead + out_offset),
            threads,
        )
        assert status == 0, f"pyd_conv3x3_run({kernel.name}) failed"
    assert np.array_equal(inbuf.view(np.uint32), inbuf_before.view(np.uint32)), "input modified"
    check_slice_only(outbuf, lead, pixels, out_stride, out_offset, cout, tail)
    body = outbuf[lead : lead + pixels * out_stride].reshape(out_h, out_w, out_stride)
    return body[:, :, out_offset : out_offset + cout], outbuf


def check_slice_only(outbuf, lead, pixels, stride, offset, channels, tail):
    """Everything outside channels [offset, offset + channels) of the `pixels` pixels is still the
    sentinel, and nothing inside is NaN."""
    assert outbuf.size == lead + pixels * stride + tail
    untouched = is_sentinel(outbuf)
    assert untouched[:lead].all(), "written before the output pointer's buffer start"
    assert untouched[lead + pixels * stride :].all(), "written past the last output pixel"
    body = untouched[lead : lead + pixels * stride].reshape(pixels, stride)
    inside = np.zeros(stride, dtype=bool)
    inside[offset : offset + channels] = True
    assert body[:, ~inside].all(), "a channel outside the output slice was written"
    values = outbuf[lead : lead + pixels * stride].reshape(pixels, stride)[:, inside]
    assert not np.isnan(values).any(), "an element of the output slice was not written (NaN)"


def conv_case(seed, h, wd, cin, cout):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (h, wd, cin)).astype(np.float32)
    w = (rng.standard_normal((cout, cin, 3, 3)) / math.sqrt(9 * cin)).astype(np.float32)
    b = (rng.standard_normal(cout) * 0.1).astype(np.float32)
    return x, w, b


def check_conv(
    kernel,
    x,
    w,
    b,
    stride,
    padding,
    activation,
    alpha,
    *,
    layouts=("dense", "sliced"),
    threads=(1, 2),
    winograd=0,
):
    h, wd, cin = x.shape
    cout = w.shape[0]
    out_h, pad_top = conv_geometry(h, stride, padding)
    out_w, pad_left = conv_geometry(wd, stride, padding)
    acc, absacc = conv3x3_ref(x, w, b, stride, pad_top, pad_left, out_h, out_w)
    ref = leaky(acc, activation, alpha)
    tol = dot_tolerance(absacc, 9 * cin) * WINOGRAD_ERROR_FACTOR.get(winograd, 1.0)
    geometry = dict(stride=stride, pad_top=pad_top, pad_left=pad_left, out_h=out_h, out_w=out_w)
    layout_args = {
        "dense": {},
        # A channel slice of wider buffers on both sides, the output pointer offset into its buffer.
        "sliced": dict(in_extra=5, in_offset=3, out_extra=6, out_offset=2, lead=3),
    }
    for layout in layouts:
        first = None
        for t in threads:
            got, whole = run_conv3x3(
                kernel,
                x,
                w,
                b,
                **geometry,
                activation=activation,
                alpha=alpha,
                threads=t,
                winograd=winograd,
                **layout_args[layout],
            )
            what = f"{kernel.name} F{winograd} {h}x{wd}x{cin}->{cout} s{stride} {padding}"
            what += f" act{activation} {layout} t{t}"
            assert_close(got, ref, tol, what)
            if first is None:
                first = whole
            else:
                assert np.array_equal(first.view(np.uint32), whole.view(np.uint32)), (
                    f"{what}: result differs bitwise from threads={threads[0]}"
                )


# ------------------------------------------------------------------------------------------------
# 3x3 convolution: tests

WINOGRAD_SIZES = [(1, 1), (2, 3), (4, 4), (5, 7), (6, 6), (7, 13), (12, 12), (13, 20), (31, 33)]
WINOGRAD_CHANNELS = [(1, 1), (3, 7), (8, 8), (16, 16), (17, 33), (24, 96)]


@pytest.mark.parametrize("m", [2, 4, 6])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
@pytest.mark.parametrize("h,w", WINOGRAD_SIZES, ids=[f"{h}x{w}" for h, w in WINOGRAD_SIZES])
def test_winograd_sweep(kernel, m, h, w):
    """Winograd F(m, 3) on each micro-kernel and its ISA's transforms, against the float64 direct
    convolution: sizes below, at and between whole tiles (the overhang of the last tile row and
    column must not be stored), channel counts off the vector width, slices of wider buffers,
    both activations, threads 1 and 2 bitwise equal."""
    for i, (cin, cout) in enumerate(WINOGRAD_CHANNELS):
        x, wt, b = conv_case(h * 1000 + w * 10 + i, h, w, cin, cout)
        activation, alpha = ACTIVATIONS[i % len(ACTIVATIONS)]
        check_conv(kernel, x, wt, b, 1, "torch", activation, alpha, winograd=m)


@pytest.mark.parametrize("m", [2, 4, 6])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_winograd_blocks_and_tail(kernel, m):
    """A layer of hundreds of tiles, so that 2 and 3 threads cut it into blocks of several
    micro-kernel tiles and then a tail of single ones: every tile computed once, against the
    float64 direct convolution, and the same bits at 1, 2 and 3 threads."""
    x, wt, b = conv_case(6100 + m, 61, 100, 24, 40)
    check_conv(kernel, x, wt, b, 1, "torch", LEAKY, 0.2, threads=(1, 2, 3), winograd=m)


# Small maps (whole and partial tiles, fewer tiles than a micro-kernel's rows), channel counts
# that make one output block or several, the last one partial.
WS_CASES = [(4, 8, 104, 96), (8, 16, 136, 96), (5, 7, 24, 40), (16, 32, 96, 64), (3, 3, 13, 8)]


@pytest.mark.parametrize("m", [2, 4, 6])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_winograd_ws_schedule(kernel, m):
    """The weights-stationary schedule of small maps against the float64 direct convolution, and
    bit for bit the tile schedule's output at 1 to 4 threads (the same arithmetic, split by
    output block and by tiles), in dense and sliced buffers (nothing outside the slice
    written)."""
    for i, (h, w, cin, cout) in enumerate(WS_CASES):
        x, wt, b = conv_case(7000 + 10 * m + i, h, w, cin, cout)
        activation, alpha = ACTIVATIONS[i % len(ACTIVATIONS)]
        acc, absacc = conv3x3_ref(x, wt, b, 1, 1, 1, h, w)
        ref = leaky(acc, activation, alpha)
        tol = dot_tolerance(absacc, 9 * cin) * WINOGRAD_ERROR_FACTOR[m]
        for layout in ({}, dict(in_extra=5, in_offset=3, out_extra=6, out_offset=2, lead=3)):
            args = dict(stride=1, pad_top=1, pad_left=1, out_h=h, out_w=w,
                        activation=activation, alpha=alpha, winograd=m, **layout)  # fmt: skip
            tiles, _ = run_conv3x3(kernel, x, wt, b, threads=1, **args)
            for t in (1, 2, 3, 4):
                got, _ = run_conv3x3(kernel, x, wt, b, threads=t, ws=True, **args)
                assert np.all(np.abs(got - ref) <= tol), (h, w, cin, cout, t)
                assert np.array_equal(got.view(np.uint32), tiles.view(np.uint32)), (
                    f"{h}x{w} {cin}->{cout}, {t} threads: not the tile schedule's bits"
                )


@pytest.mark.parametrize("m", [2, 4, 6])
def test_winograd_error_is_bounded(m):
    """The largest error of Winograd, relative to the direct-convolution tolerance, over whole
    tiles and every channel pairing: below WINOGRAD_ERROR_FACTOR, and that factor not 10x above
    it (else the sweep's tolerance would hide a lost digit)."""
    kernel = next(k for k in CONV_KERNELS if k.supported and k.name.endswith("scalar"))
    worst = 0.0
    for h, w in [(13, 20), (31, 33)]:
        for i, (cin, cout) in enumerate(WINOGRAD_CHANNELS):
            x, wt, b = conv_case(h * 1000 + w * 10 + i, h, w, cin, cout)
            acc, absacc = conv3x3_ref(x, wt, b, 1, 1, 1, h, w)
            got, _ = run_conv3x3(
                kernel, x, wt, b, stride=1, pad_top=1, pad_left=1, out_h=h, out_w=w,
                activation=NONE, alpha=0.0, threads=1, winograd=m,
            )  # fmt: skip
            ratio = float((np.abs(got - acc) / dot_tolerance(absacc, 9 * cin)).max())
            worst = max(worst, ratio)
    assert WINOGRAD_ERROR_FACTOR[m] / 10 < worst < WINOGRAD_ERROR_FACTOR[m], worst


def test_winograd_refuses_what_it_cannot_run():
    kernel = next(k for k in CONV_KERNELS if k.supported)
    shape = ffi.new("pyd_conv3x3_shape *")
    shape.in_height = shape.in_width = shape.out_height = shape.out_width = 4
    shape.in_channels = shape.in_stride = shape.out_channels = shape.out_stride = 1
    shape.stride, shape.pad_top, shape.pad_left = 1, 1, 1
    buf = np.zeros(64, np.float32)
    args = (shape, fptr(buf), fptr(buf), fptr(buf), fptr(buf), 1)
    for m in (0, 1, 3, 5, 8):
        assert lib.pyd_conv3x3_winograd_run(m, kernel.index, *args) == -1
    assert lib.pyd_conv3x3_winograd_run(4, -1, *args) == -1
    shape.stride = 2
    assert lib.pyd_conv3x3_winograd_run(4, kernel.index, *args) == -1


CONV_SIZES = [(1, 1), (1, 7), (2, 2), (5, 3), (9, 7), (18, 17), (33, 65)]
# Every in_channels and every out_channels value of the sweep, paired; the full cross product is
# run on one shape below.
CONV_CHANNELS = [(1, 1), (3, 7), (5, 8), (13, 13), (17, 16), (24, 33)]
CONV_IN = [1, 3, 5, 13, 17, 24]
CONV_OUT = [1, 7, 8, 13, 16, 33]


@pytest.mark.parametrize("activation,alpha", ACTIVATIONS, ids=ACT_IDS)
@pytest.mark.parametrize("padding", ["torch", "tf_same"])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("cin,cout", CONV_CHANNELS, ids=[f"c{i}-{o}" for i, o in CONV_CHANNELS])
@pytest.mark.parametrize("h,w", CONV_SIZES, ids=[f"{h}x{w}" for h, w in CONV_SIZES])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_sweep(kernel, h, w, cin, cout, stride, padding, activation, alpha):
    x, wt, b = conv_case(1000 * h + 10 * w + cin + 7 * cout, h, w, cin, cout)
    check_conv(kernel, x, wt, b, stride, padding, activation, alpha)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("cout", CONV_OUT)
@pytest.mark.parametrize("cin", CONV_IN)
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_channel_grid(kernel, cin, cout, stride):
    """Every (in_channels, out_channels) pair of the sweep on one awkward shape."""
    x, wt, b = conv_case(cin * 100 + cout, 9, 7, cin, cout)
    check_conv(kernel, x, wt, b, stride, "tf_same" if cout % 2 else "torch", LEAKY, 0.2)


def _factor(n: int) -> tuple[int, int]:
    """n as rows x cols with both > 1 where possible (e.g. 63 = 7x9, 65 = 5x13)."""
    best = (1, n)
    for r in range(2, math.isqrt(n) + 1):
        if n % r == 0:
            best = (r, n // r)
    return best


def _tile_shapes(mr: int) -> list[tuple[int, int]]:
    """Output shapes (stride 1: the input shapes) whose pixel counts lie just below, at and above
    1, 2 and 3 times the kernel's pixel tile (the im2col panel, or the micro-kernel's MR), as 1xN
    rows, Nx1 columns and 2-D shapes."""
    counts = {n for m in (1, 2, 3) for n in (m * mr - 1, m * mr, m * mr + 1) if n >= 1}
    shapes = {s for n in counts for s in ((1, n), (n, 1), _factor(n))}
    return sorted(shapes, key=lambda s: (s[0] * s[1], s))


TILE_CASES = [
    pytest.param(k, h, w, id=f"{k.name}-{h}x{w}", marks=p.marks)
    for p, k in zip(KERNEL_PARAMS, CONV_KERNELS)
    for h, w in _tile_shapes(k.mr)
]


@pytest.mark.parametrize("kernel,h,w", TILE_CASES)
def test_conv3x3_pixel_tile_boundary(kernel, h, w):
    x, wt, b = conv_case(h * 131 + w, h, w, 5, 7)
    check_conv(kernel, x, wt, b, 1, "torch", LEAKY, 0.2, threads=(1, 2, 3))


@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_channel_tile_boundary(kernel):
    """Output channel counts just below, at and above 1 and 2 times the micro-kernel's NR (the
    im2col kernel has no channel tile: 8, 16 and 32 then), with pixel counts off the tile too."""
    nr = kernel.nr or 16
    for cout in sorted({nr - 1, nr, nr + 1, 2 * nr - 1, 2 * nr, 2 * nr + 1} - {0}):
        x, wt, b = conv_case(cout, 3, kernel.mr + 1, 3, cout)
        check_conv(kernel, x, wt, b, 1, "tf_same", LEAKY, 0.2)


@pytest.mark.parametrize("cin", [100, 200])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_long_reduction(kernel, cin):
    """K = 9 * cin of 900 and 1800: panels hold few (or a single) tile(s) of patches."""
    x, wt, b = conv_case(cin, 7, 9, cin, 17)
    check_conv(kernel, x, wt, b, 2, "tf_same", LEAKY, 0.2, layouts=("sliced",))


@pytest.mark.parametrize(
    "in_hw,padding",
    [((8, 16), "torch"), ((8, 16), "tf_same"), ((6, 22), "torch"), ((16, 8), "tf_same")],
)
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_stride2_32_and_33_pixels(kernel, in_hw, padding):
    """Stride-2 shapes whose output has 32 or 33 pixels (one im2col panel exactly, and one pixel
    more; off every micro-kernel tile but 4x16's)."""
    out_h, _ = conv_geometry(in_hw[0], 2, padding)
    out_w, _ = conv_geometry(in_hw[1], 2, padding)
    assert out_h * out_w in (32, 33)
    x, wt, b = conv_case(in_hw[0] * in_hw[1], *in_hw, 13, 16)
    check_conv(kernel, x, wt, b, 2, padding, LEAKY, 0.37, threads=(1, 2, 3))


@pytest.mark.parametrize("padding", ["torch", "tf_same"])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_column_stacks(kernel, stride, padding):
    """Rows of 168 output pixels, whole tiles for every micro-kernel but 28x16, gathered as column
    stacks; with 200 input channels a row is several segments (a scratch holds 28 to 64 pixels'
    stack), whose edges must meet exactly. Threads 1, 2 and 3 bitwise equal."""
    in_w = 168 * stride if padding == "tf_same" else 168 * stride - (stride - 1)
    x, wt, b = conv_case(stride * 10 + len(padding), 2 * stride + 1, in_w, 200, 9)
    assert conv_geometry(in_w, stride, padding)[0] == 168
    check_conv(kernel, x, wt, b, stride, padding, LEAKY, 0.2, threads=(1, 2, 3))


@pytest.mark.parametrize("padding", ["tf_same", "torch"])
@pytest.mark.parametrize("cout", [7, 16])
@pytest.mark.parametrize("cin", [3, 16])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_row_kernels(kernel, stride, cin, cout, padding):
    """The layers of at most 16 output channels whose wide rows run as column stacks or, where
    AVX-512 has one, a row kernel on the input rows in place (conv1a and conv1b's channel
    counts: 3 or 16 in): rows of 56 and 250 output pixels (24-pixel calls ending in 8 and 10),
    the input's first column padded or not at stride 2 (torch's padding or TF's), threads 1, 2
    and 3 bitwise equal."""
    for out_w in (56, 250):
        in_w = out_w * stride if padding == "tf_same" else out_w * stride - (stride - 1)
        x, wt, b = conv_case(out_w + cin + cout, 2 * stride + 1, in_w, cin, cout)
        assert conv_geometry(in_w, stride, padding)[0] == out_w
        check_conv(kernel, x, wt, b, stride, padding, LEAKY, 0.2, threads=(1, 2, 3))


@pytest.mark.parametrize("out_h,out_w", [(4, 0), (0, 6), (0, 4)])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_empty_output(kernel, out_h, out_w):
    """An empty output map (the model never asks for one; a direct caller may) runs nothing and
    writes nothing, on the column-stack path (width 6) and the panel path alike: it divided by
    zero before."""
    x, wt, b = conv_case(3, 4, 4, 2, 3)
    shape = ffi.new("pyd_conv3x3_shape *")
    shape.in_height, shape.in_width, shape.in_channels, shape.in_stride = 4, 4, 2, 2
    shape.out_height, shape.out_width, shape.out_channels, shape.out_stride = out_h, out_w, 3, 3
    shape.stride, shape.pad_top, shape.pad_left, shape.activation = 1, 1, 1, LEAKY
    out = sentinel_buffer(8)
    for threads in (1, 2):
        status = lib.pyd_conv3x3_run(
            kernel.index, shape, ffi.from_buffer(x), fptr(wt), fptr(b), fptr(out), threads
        )
        assert status == 0 and is_sentinel(out).all()


@pytest.mark.parametrize("order", ["rgb", "bgr"])
@pytest.mark.parametrize("padding", ["torch", "tf_same"])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_8bit_frames(kernel, padding, order):
    """The first layer on an 8-bit frame, as the model runs it: stride 2, values read as
    v * float32(1/255), BGR reordered; wide rows (column stacks) and a narrow frame (patches)."""
    for h, wd in [(9, 335), (5, 9)]:
        rng = np.random.default_rng(h + len(order))
        frame = rng.integers(0, 256, (h, wd, 3), dtype=np.uint8)
        x = frame.astype(np.float32) * np.float32(1.0 / 255.0)
        _, wt, b = conv_case(wd, h, wd, 3, 16)
        out_h, pad_top = conv_geometry(h, 2, padding)
        out_w, pad_left = conv_geometry(wd, 2, padding)
        acc, absacc = conv3x3_ref(x, wt, b, 2, pad_top, pad_left, out_h, out_w)
        ref = leaky(acc, LEAKY, 0.2)
        shape = ffi.new("pyd_conv3x3_shape *")
        shape.in_height, shape.in_width, shape.in_channels, shape.in_stride = h, wd, 3, 3
        shape.out_height, shape.out_width, shape.out_channels, shape.out_stride = (
            out_h,
            out_w,
            16,
            16,
        )
        shape.stride, shape.pad_top, shape.pad_left = 2, pad_top, pad_left
        shape.activation, shape.alpha = LEAKY, 0.2
        shape.in_format = lib.PYD_INPUT_BGR_U8 if order == "bgr" else lib.PYD_INPUT_RGB_U8
        src = np.ascontiguousarray(frame[:, :, ::-1] if order == "bgr" else frame)
        outs = []
        for threads in (1, 2):
            out = np.full((out_h, out_w, 16), np.nan, np.float32)
            status = lib.pyd_conv3x3_run(
                kernel.index, shape, ffi.from_buffer(src), fptr(wt), fptr(b), fptr(out), threads
            )
            assert status == 0
            assert_close(out, ref, dot_tolerance(absacc, 27), f"{kernel.name} {h}x{wd} t{threads}")
            outs.append(out)
        assert np.array_equal(outs[0].view(np.uint32), outs[1].view(np.uint32))


@pytest.mark.parametrize("extra_in,offset_in", [(1, 0), (1, 1), (13, 0), (13, 7)])
@pytest.mark.parametrize(
    "extra_out,offset_out,lead", [(1, 0, 0), (1, 1, 0), (9, 4, 5), (17, 17, 1)]
)
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_channel_slices(kernel, extra_in, offset_in, extra_out, offset_out, lead):
    """Reading and writing channel slices at various strides and offsets, as the decoder's concat
    buffers do (the last case writes the top channels of a buffer twice as wide as the output)."""
    x, wt, b = conv_case(extra_in * 31 + extra_out, 9, 7, 13, 17)
    out_h, pt = conv_geometry(9, 1, "torch")
    out_w, pl = conv_geometry(7, 1, "torch")
    acc, absacc = conv3x3_ref(x, wt, b, 1, pt, pl, out_h, out_w)
    ref = leaky(acc, LEAKY, 0.2)
    for threads in (1, 2):
        got, _ = run_conv3x3(
            kernel,
            x,
            wt,
            b,
            stride=1,
            pad_top=pt,
            pad_left=pl,
            out_h=out_h,
            out_w=out_w,
            activation=LEAKY,
            alpha=0.2,
            threads=threads,
            in_extra=extra_in,
            in_offset=offset_in,
            out_extra=extra_out,
            out_offset=offset_out,
            lead=lead,
        )
        assert_close(got, ref, dot_tolerance(absacc, 9 * 13), f"slices t{threads}")


@pytest.mark.parametrize("alpha", [0.0, 0.2, 1.0])
@pytest.mark.parametrize("kernel", KERNEL_PARAMS)
def test_conv3x3_leaky_alpha_extremes(kernel, alpha):
    """alpha 0 is a ReLU and alpha 1 the identity."""
    x, wt, b = conv_case(5, 5, 3, 3, 8)
    check_conv(kernel, x, wt, b, 1, "torch", LEAKY, alpha, layouts=("dense",))
    if alpha == 1.0:
        out_h, pt = conv_geometry(5, 1, "torch")
        out_w, pl = conv_geometry(3, 1, "torch")
        args = dict(stride=1, pad_top=pt, pad_left=pl, out_h=out_h, out_w=out_w, threads=1)
        a, _ = run_conv3x3(kernel, x, wt, b, activation=LEAKY, alpha=1.0, **args)
        n, _ = run_conv3x3(kernel, x, wt, b, activation=NONE, alpha=0.0, **args)
        assert np.array_equal(a, n)


@pytest.mark.parametrize(
    "h,w,cin,cout,stride", [(9, 7, 3, 8, 1), (18, 17, 13, 7, 2), (2, 2, 5, 1, 2), (1, 7, 1, 16, 1)]
)
@pytest.mark.parametrize("padding", ["torch", "tf_same"])
def test_conv3x3_reference_matches_torch(h, w, cin, cout, stride, padding):
    """The numpy oracle (and the padding geometry computed here) against torch's conv2d."""
    x, wt, b = conv_case(h + w + cin, h, w, cin, cout)
    out_h, pt = conv_geometry(h, stride, padding)
    out_w, pl = conv_geometry(w, stride, padding)
    acc, _ = conv3x3_ref(x, wt, b, stride, pt, pl, out_h, out_w)
    xt = torch.from_numpy(x.astype(np.float64)).permute(2, 0, 1)[None]
    if padding == "torch":
        y = F.conv2d(
            xt,
            torch.from_numpy(wt.astype(np.float64)),
            torch.from_numpy(b.astype(np.float64)),
            stride=stride,
            padding=1,
        )
    else:
        pad_h = max((out_h - 1) * stride + 3 - h, 0)
        pad_w = max((out_w - 1) * stride + 3 - w, 0)
        xt = F.pad(xt, (pl, pad_w - pl, pt, pad_h - pt))
        y = F.conv2d(
            xt,
            torch.from_numpy(wt.astype(np.float64)),
            torch.from_numpy(b.astype(np.float64)),
            stride=stride,
        )
    y = y[0].permute(1, 2, 0).numpy()
    assert y.shape == acc.shape
    np.testing.assert_allclose(acc, y, rtol=1e-12, atol=1e-12)


def test_conv_geometry_conventions():
    """The geometry helper reproduces the conventions note: stride 2 on an even size pads 0 before
    under 'SAME' and 1 under torch; stride 1 pads 1 before under both."""
    assert conv_geometry(8, 2, "tf_same") == (4, 0)
    assert conv_geometry(8, 2, "torch") == (4, 1)
    assert conv_geometry(7, 2, "tf_same") == (4, 1)
    assert conv_geometry(7, 2, "torch") == (4, 1)
    assert conv_geometry(9, 1, "tf_same") == (9, 1)
    assert conv_geometry(9, 1, "torch") == (9, 1)
    assert conv_geometry(1, 2, "tf_same") == (1, 1)


# ------------------------------------------------------------------------------------------------
# 2x2 stride-2 transposed convolution


def deconv_ref(x, w, b):
    """float64 ConvTranspose2d(k=2, s=2) of x (H, W, Cin) with w (Cin, Cout, 2, 2): the sum and
    the sum of absolute terms, both (2H, 2W, Cout)."""
    h, wd, _ = x.shape
    cout = w.shape[1]
    x = x.astype(np.float64)
    w = w.astype(np.float64)
    # out[2y + dy, 2x + dx, co] = b[co] + sum_ci x[y, x, ci] w[ci, co, dy, dx]
    acc = np.einsum("yxi,iokl->ykxlo", x, w).reshape(2 * h, 2 * wd, cout) + b
    absacc = np.einsum("yxi,iokl->ykxlo", np.abs(x), np.abs(w)).reshape(2 * h, 2 * wd, cout)
    return acc, absacc + np.abs(b)


def run_deconv(
    x, w, b, activation, alpha, threads, in_extra=0, in_offset=0, out_extra=0, out_offset=0, lead=0,
    kernel=None,
):  # fmt: skip
    """The transposed convolution through the portable reference (kernel None) or through the
    model's GEMM path on a micro-kernel (a ConvKernel)."""
    h, wd, cin = x.shape
    cout = w.shape[1]
    in_stride, out_stride = cin + in_extra, cout + out_extra
    inbuf = np.full((h, wd, in_stride), np.nan, dtype=np.float32)
    inbuf[:, :, in_offset : in_offset + cin] = x
    inbuf_before = inbuf.copy()
    tail = 5
    pixels = 4 * h * wd
    outbuf = sentinel_buffer(lead + pixels * out_stride + tail)
    wf = np.ascontiguousarray(w, np.float32)
    bf = np.ascontiguousarray(b, np.float32)
    if kernel is None:
        packed = sentinel_buffer(4 * cin * cout)
        lib.pyd_deconv2x2_pack_weights(cin, cout, fptr(wf), fptr(packed))
        assert not is_sentinel(packed).any()
        lib.pyd_deconv2x2s2(
            h, wd, cin, in_stride, fptr(inbuf, in_offset), fptr(packed), fptr(bf), cout,
            out_stride, fptr(outbuf, lead + out_offset), activation, alpha, threads,
        )  # fmt: skip
    else:
        status = lib.pyd_deconv2x2s2_run(
            kernel.index, h, wd, cin, in_stride, fptr(inbuf, in_offset), fptr(wf), fptr(bf), cout,
            out_stride, fptr(outbuf, lead + out_offset), activation, alpha, threads,
        )  # fmt: skip
        assert status == 0
    assert np.array_equal(inbuf.view(np.uint32), inbuf_before.view(np.uint32)), "input modified"
    check_slice_only(outbuf, lead, pixels, out_stride, out_offset, cout, tail)
    body = outbuf[lead : lead + pixels * out_stride].reshape(2 * h, 2 * wd, out_stride)
    return body[:, :, out_offset : out_offset + cout], outbuf


def deconv_case(seed, h, wd, cin, cout):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (h, wd, cin)).astype(np.float32)
    w = (rng.standard_normal((cin, cout, 2, 2)) / math.sqrt(cin)).astype(np.float32)
    b = (rng.standard_normal(cout) * 0.1).astype(np.float32)
    return x, w, b


DECONV_SIZES = [(1, 1), (1, 5), (2, 3), (7, 9), (16, 17)]
DECONV_CHANNELS = [(1, 1), (3, 7), (8, 8), (13, 5), (17, 33)]


DECONV_KERNELS = [pytest.param(None, id="reference"), *KERNEL_PARAMS]


@pytest.mark.parametrize("kernel", DECONV_KERNELS)
@pytest.mark.parametrize("activation,alpha", ACTIVATIONS, ids=ACT_IDS)
@pytest.mark.parametrize("cin,cout", DECONV_CHANNELS, ids=[f"c{i}-{o}" for i, o in DECONV_CHANNELS])
@pytest.mark.parametrize("h,w", DECONV_SIZES, ids=[f"{h}x{w}" for h, w in DECONV_SIZES])
def test_deconv2x2s2_sweep(h, w, cin, cout, activation, alpha, kernel):
    x, wt, b = deconv_case(h * 100 + w * 10 + cin + cout, h, w, cin, cout)
    acc, absacc = deconv_ref(x, wt, b)
    ref = leaky(acc, activation, alpha)
    tol = dot_tolerance(absacc, cin)
    layouts = {
        "dense": {},
        "sliced": dict(in_extra=4, in_offset=1, out_extra=5, out_offset=3, lead=2),
    }
    for layout, kw in layouts.items():
        results = []
        for threads in (1, 2):
            got, whole = run_deconv(x, wt, b, activation, alpha, threads, kernel=kernel, **kw)
            assert_close(got, ref, tol, f"deconv {h}x{w}x{cin}->{cout} {layout} t{threads}")
            results.append(whole.view(np.uint32))
        assert np.array_equal(results[0], results[1]), "threads 1 and 2 differ bitwise"


@pytest.mark.parametrize("kernel", DECONV_KERNELS)
def test_deconv2x2s2_concat_slice(kernel):
    """The decoder's use: 8 upsampled channels written beside 16 encoder channels of a 24-channel
    concat buffer whose encoder part must survive untouched."""
    x, wt, b = deconv_case(3, 5, 6, 8, 8)
    acc, absacc = deconv_ref(x, wt, b)
    got, _ = run_deconv(x, wt, b, LEAKY, 0.2, 2, out_extra=16, out_offset=16, kernel=kernel)
    assert_close(got, leaky(acc, LEAKY, 0.2), dot_tolerance(absacc, 8), "concat slice")


def test_deconv2x2_pack_weights_layout():
    """packed[ci][(dy * 2 + dx) * cout + co] = w[ci][co][dy][dx], from kernels.h."""
    cin, cout = 3, 5
    w = np.arange(cin * cout * 4, dtype=np.float32).reshape(cin, cout, 2, 2)
    packed = sentinel_buffer(4 * cin * cout)
    lib.pyd_deconv2x2_pack_weights(cin, cout, fptr(w), fptr(packed))
    assert np.array_equal(packed.reshape(cin, 4 * cout), w.transpose(0, 2, 3, 1).reshape(cin, -1))


@pytest.mark.parametrize("h,w,cin,cout", [(1, 1, 1, 1), (3, 4, 8, 8), (5, 2, 13, 5)])
def test_deconv_reference_matches_torch(h, w, cin, cout):
    """The numpy oracle against torch's conv_transpose2d (stride 2), in float64."""
    x, wt, b = deconv_case(h * w + cin, h, w, cin, cout)
    acc, _ = deconv_ref(x, wt, b)
    y = F.conv_transpose2d(
        torch.from_numpy(x.astype(np.float64)).permute(2, 0, 1)[None],
        torch.from_numpy(wt.astype(np.float64)),
        torch.from_numpy(b.astype(np.float64)),
        stride=2,
    )[0].permute(1, 2, 0)
    np.testing.assert_allclose(acc, y.numpy(), rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# bilinear resize


def resize_coords(n_in: int, n_out: int, mode: int):
    """(i0, i1, frac, src) along one axis, from the spec: half-pixel (mode 0)
    src = (dst + 0.5) * in / out - 0.5 clamped at 0, TF1 legacy (mode 1) src = dst * in / out;
    i0 = floor(src) (at most in - 1), i1 = min(i0 + 1, in - 1).

    src is evaluated in float32, one rounding per operation, as the spec's float arithmetic
    does: a float32 coordinate near 60 is off the exact one by up to ~4e-6, which would move the
    interpolated value by as much and swamp a 1e-6 comparison with an exact float64 coordinate.
    The interpolation itself is then done in float64."""
    f = np.float32
    d = np.arange(n_out, dtype=np.float32)
    scale = f(n_in) / f(n_out)
    src = (d + f(0.5)) * scale - f(0.5) if mode == 0 else d * scale
    src = np.maximum(src, f(0.0)).astype(np.float64)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, src - i0, src


def resize_ref(x: np.ndarray, oh: int, ow: int, mode: int) -> np.ndarray:
    y0, y1, fy, _ = resize_coords(x.shape[0], oh, mode)
    x0, x1, fx, _ = resize_coords(x.shape[1], ow, mode)
    x = x.astype(np.float64)
    fx = fx[None, :, None]
    top = x[y0][:, x0] * (1.0 - fx) + x[y0][:, x1] * fx
    bottom = x[y1][:, x0] * (1.0 - fx) + x[y1][:, x1] * fx
    return top + (bottom - top) * fy[:, None, None]


def resize_tolerance(in_h: int, in_w: int, oh: int, ow: int, mode: int) -> float:
    """Values are in [0, 1]. The kernel's three float32 lerps round by at most ~2 ulp(1) each,
    3 * 2^-23 ~ 4e-7 in all: 1e-6 bounds that. On top, one ulp of each source coordinate (the
    largest on its axis), in case a compiler contracts the coordinate's multiply-add into an FMA:
    with neighbours at most 1 apart, that moves the value by at most that ulp."""
    slack = sum(
        float(np.spacing(np.float32(resize_coords(n, o, mode)[3].max())))
        for n, o in ((in_h, oh), (in_w, ow))
    )
    return 1e-6 + slack


def run_resize(x: np.ndarray, oh: int, ow: int, mode: int, threads: int) -> np.ndarray:
    x = np.ascontiguousarray(x, np.float32)
    before = x.copy()
    c = x.shape[2]
    tail = 5
    out = sentinel_buffer(oh * ow * c + tail)
    lib.pyd_resize_bilinear(fptr(x), x.shape[0], x.shape[1], c, fptr(out), oh, ow, mode, threads)
    assert np.array_equal(x, before), "the source was modified"
    assert is_sentinel(out[oh * ow * c :]).all(), "written past the end of dst"
    result = out[: oh * ow * c].reshape(oh, ow, c)
    assert not np.isnan(result).any(), "an output element was not written"
    return result


RESIZE_CASES = [
    # up-scaling
    ((3, 5), (7, 11)),
    ((2, 2), (5, 5)),
    ((1, 1), (4, 3)),
    ((4, 4), (8, 8)),
    # down-scaling
    ((17, 13), (5, 4)),
    ((33, 65), (8, 16)),
    ((9, 7), (4, 3)),
    ((8, 8), (4, 4)),
    ((5, 6), (1, 1)),
    # odd sizes, mixed directions
    ((5, 7), (9, 13)),
    ((4, 9), (7, 3)),
    # 1xN and Nx1
    ((1, 9), (1, 20)),
    ((1, 20), (1, 7)),
    ((9, 1), (20, 1)),
    ((20, 1), (3, 1)),
    ((1, 9), (5, 1)),
    # a level-3 disparity to 256x512 (8 rows from each source row) and rows of several column
    # chunks (256 columns)
    ((32, 64), (256, 512)),
    ((40, 300), (97, 700)),
]


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("mode", [0, 1], ids=["half_pixel", "tf_legacy"])
@pytest.mark.parametrize(
    "src,dst", RESIZE_CASES, ids=[f"{a}x{b}-{c}x{d}" for (a, b), (c, d) in RESIZE_CASES]
)
def test_resize_bilinear(src, dst, mode, channels):
    rng = np.random.default_rng(src[0] * 1000 + src[1] * 10 + dst[0] + channels)
    x = rng.random((*src, channels), dtype=np.float32)
    ref = resize_ref(x, *dst, mode)
    tol = resize_tolerance(*src, *dst, mode)
    first = run_resize(x, *dst, mode, 1)
    assert_close(first, ref, tol, f"resize {src}->{dst} mode {mode}")
    second = run_resize(x, *dst, mode, 2)
    assert np.array_equal(first.view(np.uint32), second.view(np.uint32)), "threads 1 and 2 differ"


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize(
    "src,dst", RESIZE_CASES, ids=[f"{a}x{b}-{c}x{d}" for (a, b), (c, d) in RESIZE_CASES]
)
def test_resize_half_pixel_matches_torch(src, dst, channels):
    """Mode 0 against torch.nn.functional.interpolate(bilinear, align_corners=False) directly.
    torch also computes float32 coordinates and lerps, with its own operation order: the same
    error budget as the numpy reference, applied twice (either side may round the other way)."""
    rng = np.random.default_rng(7 + src[0] * 31 + dst[1] + channels)
    x = rng.random((*src, channels), dtype=np.float32)
    expected = F.interpolate(
        torch.from_numpy(x).permute(2, 0, 1)[None], size=dst, mode="bilinear", align_corners=False
    )[0].permute(1, 2, 0)
    got = run_resize(x, *dst, 0, 1)
    tol = 2 * resize_tolerance(*src, *dst, 0)
    assert_close(got, expected.numpy().astype(np.float64), tol, f"resize vs torch {src}->{dst}")


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("mode", [0, 1])
@pytest.mark.parametrize("size", [(1, 1), (1, 6), (6, 1), (5, 7), (16, 9)])
def test_resize_identity_is_exact(size, mode, channels):
    rng = np.random.default_rng(size[0] * 10 + size[1])
    x = rng.standard_normal((*size, channels)).astype(np.float32)
    for threads in (1, 2):
        assert np.array_equal(run_resize(x, *size, mode, threads), x)


def test_resize_tf_legacy_integer_factors_are_exact():
    """TF1 legacy sampling: src = dst * in / out. Up by 2, even outputs are the source pixels;
    down by 2, every output is source pixel 2i. Both exactly (the weight is 0)."""
    rng = np.random.default_rng(11)
    x = rng.random((5, 7, 3), dtype=np.float32)
    up = run_resize(x, 10, 14, 1, 1)
    assert np.array_equal(up[::2, ::2], x)
    # odd outputs are midpoints, the last row/column repeats the edge (y1 clamped to in - 1)
    np.testing.assert_allclose(up[1::2, ::2][:-1], (x[:-1] + x[1:]) / 2, rtol=0, atol=1e-7)
    assert np.array_equal(up[-1, ::2], x[-1])
    big = rng.random((10, 14, 1), dtype=np.float32)
    assert np.array_equal(run_resize(big, 5, 7, 1, 1), big[::2, ::2])


def test_resize_modes_differ():
    """The two conventions are not the same map (a half-pixel shift)."""
    x = np.arange(8, dtype=np.float32).reshape(1, 8, 1)
    half = run_resize(x, 1, 4, 0, 1)[0, :, 0]
    legacy = run_resize(x, 1, 4, 1, 1)[0, :, 0]
    np.testing.assert_allclose(legacy, [0, 2, 4, 6], atol=0)
    np.testing.assert_allclose(half, [0.5, 2.5, 4.5, 6.5], atol=1e-6)


# ------------------------------------------------------------------------------------------------
# sigmoid head


def sigmoid_ref(x: np.ndarray, scale: float) -> np.ndarray:
    """scale * sigmoid(x) in float64, in the form that does not overflow for either sign."""
    x = x.astype(np.float64)
    with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
        e = np.exp(-np.abs(np.clip(x, -1e300, 1e300)))  # exp of a non-positive number
        pos = 1.0 / (1.0 + e)
        return float(np.float32(scale)) * np.where(x >= 0, pos, e * pos)


def run_head(x: np.ndarray, in_stride: int, scale: float, threads: int) -> np.ndarray:
    """Runs pyd_sigmoid_head on channel 0 of a buffer of in_stride floats per pixel whose other
    channels are NaN (so reading them shows)."""
    h, w = x.shape
    buf = np.full((h, w, in_stride), np.nan, dtype=np.float32)
    buf[:, :, 0] = x
    tail = 3
    out = sentinel_buffer(h * w + tail)
    lib.pyd_sigmoid_head(fptr(buf), h, w, in_stride, scale, fptr(out), threads)
    assert is_sentinel(out[h * w :]).all(), "written past the end of the output"
    return out[: h * w].reshape(h, w)


# Each with both signs; 88.7 is where expf overflows in float32, 103.9 where exp underflows.
MAGNITUDES = [0.0, 1e-30, 1.0, 15.0, 20.0, 80.0, 88.0, 88.8, 89.0, 100.0, 104.0, 1e4, 1e30, 3.4e38]
EXTREMES = np.array([s * m for m in [*MAGNITUDES, np.inf] for s in (1.0, -1.0)], dtype=np.float32)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("scale", [0.3, 1.0])
@pytest.mark.parametrize("in_stride", [1, 8, 9])
@pytest.mark.parametrize("h,w", [(1, 1), (5, 7), (1, 33), (130, 131)])
def test_sigmoid_head(h, w, in_stride, scale, threads):
    """Tolerance: float32 expf, the 1 + e and the division are each within ~1 ulp, so the result
    is within a few ulp relative (rtol 1e-6 = 16 u). Below x ~ -88.7, expf(-x) overflows to inf
    and the kernel returns 0 where the exact value is a float32 subnormal (< 1e-38): atol 1e-38.
    (130x131 is above the kernel's threshold for going parallel.)"""
    rng = np.random.default_rng(h * w + in_stride)
    x = (rng.standard_normal((h, w)) * 6.0).astype(np.float32)
    flat = x.reshape(-1)
    n = min(flat.size, EXTREMES.size)
    flat[:n] = EXTREMES[:n]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow warning in the reference fails the test
        ref = sigmoid_ref(x, scale)
    got = run_head(x, in_stride, scale, threads)
    assert_close(got, ref, 1e-6 * ref + 1e-38, f"sigmoid head {h}x{w} stride {in_stride}")
    s = np.float32(scale)
    assert (got >= 0).all() and (got <= s).all(), "values outside [0, scale]"
    assert np.isfinite(got).all()
    if threads == 2:
        assert np.array_equal(got, run_head(x, in_stride, scale, 1))


def test_sigmoid_head_dense():
    """The whole range of the kernel's exp (Cody-Waite reduction, a polynomial, 2^n by bits):
    2^21 evenly spaced points of [-95, 95] and the floats a few ulp around every boundary of the
    reduction ((k + 1/2) ln2) and of the cut-offs (87, 87.3), against float64; the same tolerance
    as test_sigmoid_head (measured over every float of [-90, 90]: 2.3e-7 relative)."""
    k = np.arange(-130, 131, dtype=np.float64)
    edges = np.concatenate([(k + 0.5) * np.log(2.0), [87.0, -87.0, 87.3, -87.3]]).astype(np.float32)
    around = (edges.view(np.int32)[:, None] + np.arange(-3, 4, dtype=np.int32)).view(np.float32)
    x = np.concatenate([np.linspace(-95, 95, 1 << 21, dtype=np.float32), around.ravel()])
    x = x.reshape(1, -1)
    ref = sigmoid_ref(x, 0.3)
    got = run_head(x, 1, 0.3, 2)
    assert_close(got, ref, 1e-6 * ref + 1e-38, "sigmoid head, dense")


def test_sigmoid_head_limits():
    """The saturated ends: 0 and exactly scale, not NaN, for huge and infinite inputs."""
    x = np.array([[-3.4e38, -np.inf, -1e4, 1e4, 3.4e38, np.inf]], dtype=np.float32)
    got = run_head(x, 1, 0.3, 1)[0]
    assert np.array_equal(got[:3], [0, 0, 0])
    assert np.array_equal(got[3:], np.full(3, np.float32(0.3)))
    assert run_head(np.zeros((1, 1), np.float32), 1, 0.3, 1)[0, 0] == np.float32(0.15)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("in_stride", [1, 8])
@pytest.mark.parametrize("h,w", [(1, 1), (5, 7), (130, 131)])
def test_relu_head(h, w, in_stride, threads):
    """pyd_relu_head = scale * max(x, 0) on channel 0: one float32 product, so exact against
    numpy's float32 product (and 0, not -0 or NaN, for every x <= 0 including -inf)."""
    rng = np.random.default_rng(h * w + in_stride)
    x = (rng.standard_normal((h, w)) * 3.0).astype(np.float32)
    flat = x.reshape(-1)
    n = min(flat.size, EXTREMES.size)
    flat[:n] = np.clip(EXTREMES[:n], -np.inf, 1e30)  # 1e30 * 0.5: no overflow
    scale = np.float32(0.5)
    h_, w_ = x.shape
    buf = np.full((h_, w_, in_stride), np.nan, dtype=np.float32)
    buf[:, :, 0] = x
    out = sentinel_buffer(h_ * w_ + 3)
    lib.pyd_relu_head(fptr(buf), h_, w_, in_stride, float(scale), fptr(out), threads)
    assert is_sentinel(out[h_ * w_ :]).all(), "written past the end of the output"
    got = out[: h_ * w_].reshape(h_, w_)
    ref = np.where(x > 0, x * scale, np.float32(0)).astype(np.float32)
    assert np.array_equal(got, ref)
    assert not np.signbit(got).any()


# ------------------------------------------------------------------------------------------------
# pydnet_resize_image: the public API's argument checks


def call_resize_image(
    src_h=4,
    src_w=5,
    channels=3,
    dst_h=3,
    dst_w=2,
    mode=0,
    threads=1,
    src_null=False,
    dst_null=False,
):
    src = np.random.default_rng(0).random(max(src_h * src_w * channels, 1), dtype=np.float32)
    dst = sentinel_buffer(max(dst_h * dst_w * channels, 1))
    error = ffi.new("pydnet_error *")
    error.status = -1
    status = lib.pydnet_resize_image(
        ffi.NULL if src_null else fptr(src),
        src_h,
        src_w,
        channels,
        ffi.NULL if dst_null else fptr(dst),
        dst_h,
        dst_w,
        mode,
        threads,
        error,
    )
    return status, error, dst


BAD_RESIZE_ARGS = [
    dict(src_null=True),
    dict(dst_null=True),
    dict(src_h=0),
    dict(src_h=-1),
    dict(src_w=0),
    dict(src_w=-5),
    dict(dst_h=0),
    dict(dst_h=-3),
    dict(dst_w=0),
    dict(channels=0),
    dict(channels=-1),
    dict(channels=4097),
    dict(mode=-1),
    dict(mode=2),
    dict(mode=1000),
    dict(threads=-1),
    dict(threads=1025),
]


@pytest.mark.parametrize(
    "kwargs",
    BAD_RESIZE_ARGS,
    ids=["-".join(f"{k}={v}" for k, v in a.items()) for a in BAD_RESIZE_ARGS],
)
def test_resize_image_rejects(kwargs):
    status, error, dst = call_resize_image(**kwargs)
    assert status == lib.PYDNET_ERROR_INVALID_ARGUMENT
    assert error.status == lib.PYDNET_ERROR_INVALID_ARGUMENT
    message = ffi.string(error.message).decode()
    assert message, "no error message"
    key = next(iter(kwargs)).split("_")[0]
    expected_word = {
        "src": "src",
        "dst": "dst",
        "channels": "channels",
        "mode": "mode",
        "threads": "threads",
    }[key]
    assert expected_word in message, message
    assert is_sentinel(dst).all(), "dst was written although the call was refused"


def test_resize_image_null_error_is_allowed():
    src = np.ones(12, np.float32)
    dst = sentinel_buffer(12)
    assert lib.pydnet_resize_image(ffi.NULL, 2, 2, 3, fptr(dst), 2, 2, 0, 1, ffi.NULL) == (
        lib.PYDNET_ERROR_INVALID_ARGUMENT
    )
    assert lib.pydnet_resize_image(fptr(src), 2, 2, 3, fptr(dst), 2, 2, 5, 1, ffi.NULL) == (
        lib.PYDNET_ERROR_INVALID_ARGUMENT
    )
    assert lib.pydnet_resize_image(fptr(src), 2, 2, 3, fptr(dst), 2, 2, 0, 1, ffi.NULL) == 0
    assert np.array_equal(dst, src)


@pytest.mark.parametrize("threads", [0, 1, 2, 1024])
@pytest.mark.parametrize("mode", [0, 1])
def test_resize_image_valid(mode, threads):
    """Valid calls (threads 0 = all cores) succeed, clear the error and match the kernel."""
    rng = np.random.default_rng(mode + threads)
    x = rng.random((5, 9, 3), dtype=np.float32)
    out = sentinel_buffer(4 * 6 * 3)
    error = ffi.new("pydnet_error *")
    error.status = -1
    error.message = b"stale"
    status = lib.pydnet_resize_image(fptr(x), 5, 9, 3, fptr(out), 4, 6, mode, threads, error)
    assert status == lib.PYDNET_OK and error.status == lib.PYDNET_OK
    assert ffi.string(error.message) == b""
    assert np.array_equal(out.reshape(4, 6, 3), run_resize(x, 4, 6, mode, 1))


# ------------------------------------------------------------------------------------------------
# GEMM micro-kernels, one call each (builds with the micro-kernel list)


def aligned(n: int, fill: float) -> np.ndarray:
    """n float32s at a 64-byte aligned address."""
    raw = np.full(n + 16, fill, dtype=np.float32)
    start = (-raw.ctypes.data % 64) // 4
    out = raw[start : start + n]
    assert out.ctypes.data % 64 == 0
    return out


UKERNEL_CASES = [
    pytest.param(k, mr, nr, kk, id=f"{k.name}-{mr}x{nr}-k{kk}", marks=p.marks)
    for p, k in zip(KERNEL_PARAMS, CONV_KERNELS)
    if k.index >= 0
    for mr in sorted({1, k.mr // 2 + 1, k.mr - 1, k.mr} - {0})  # tail-tile variants among them
    for nr in sorted({1, k.nr - 1, k.nr} - {0})
    for kk in (1, 9, 37)
]


@pytest.mark.parametrize("activation,alpha", ACTIVATIONS[:2], ids=ACT_IDS[:2])
@pytest.mark.parametrize("ukernel,mr,nr,k", UKERNEL_CASES)
def test_gemm_ukernel(ukernel, mr, nr, k, activation, alpha):
    """C[mr][nr] = act(bias + A B) for tiles at, below and far below MR x NR: A has MR readable
    rows of lda floats, B is [k][NR] and bias [NR], 64-byte aligned with zeros past nr. Exactly
    the mr x nr block of C (leading dimension ldc > NR) is written."""
    MR, NR = ukernel.mr, ukernel.nr
    rng = np.random.default_rng(mr * 1000 + nr * 10 + k)
    lda, ldc = k + 3, NR + 5
    a = rng.uniform(-1, 1, MR * lda).astype(np.float32)  # rows past mr: may be read, not stored
    b = aligned(k * NR, 0.0)
    b.reshape(k, NR)[:, :nr] = rng.standard_normal((k, nr)) / math.sqrt(k)
    bias = aligned(NR, 0.0)
    bias[:nr] = rng.standard_normal(nr) * 0.1
    c = sentinel_buffer(MR * ldc + 3)
    status = lib.pyd_gemm_ukernel_run(
        ukernel.index, mr, nr, k, fptr(a), lda, fptr(b), fptr(bias), fptr(c), ldc, activation, alpha
    )
    assert status == 0
    A = a.reshape(MR, lda)[:mr, :k].astype(np.float64)
    B = b.reshape(k, NR)[:, :nr].astype(np.float64)
    ref = leaky(A @ B + bias[:nr], activation, alpha)
    absref = np.abs(A) @ np.abs(B) + np.abs(bias[:nr].astype(np.float64))
    written = np.zeros(c.size, dtype=bool)
    written[: MR * ldc].reshape(MR, ldc)[:mr, :nr] = True
    assert is_sentinel(c[~written]).all(), "written outside the mr x nr block"
    got = c[: MR * ldc].reshape(MR, ldc)[:mr, :nr]
    assert_close(got, ref, dot_tolerance(absref, k), f"{ukernel.name} {mr}x{nr} k{k}")


def test_isa_queries():
    """The scalar reference is always there and runnable; an unknown ISA or index is refused."""
    names = [k.name for k in CONV_KERNELS]
    assert len(names) == len(set(names)) and any("scalar" in n for n in names)
    assert all(k.mr >= 1 and k.nr >= 1 for k in CONV_KERNELS)
    assert lib.pyd_isa_supported(lib.PYDNET_ISA_SCALAR) == 1
    assert lib.pyd_isa_supported(99) == 0 and lib.pyd_isa_supported(lib.PYDNET_ISA_AUTO) == 0
    count = lib.pyd_gemm_ukernel_count()
    shape = ffi.new("pyd_conv3x3_shape *")
    x = np.zeros(1, np.float32)
    assert lib.pyd_conv3x3_run(count, shape, fptr(x), fptr(x), fptr(x), fptr(x), 1) == -1
    assert lib.pyd_conv3x3_run(-1, shape, fptr(x), fptr(x), fptr(x), fptr(x), 1) == -1


@pytest.mark.parametrize("isa", ["avx2", "avx512", "neon", "scalar"])
def test_each_layer_runs_the_kernel_that_pads_its_channels_least(isa):
    """Every conv and upsampler of a pass uses, of its ISA's micro-kernels, the one whose width
    pads its output channels least (an upsampler runs one GEMM of cout columns per tap), the wider
    on a tie: the 8-channel last layer of each decoder and the 8-channel upsamplers get a narrow
    one where the ISA has it (AVX2 12x8)."""
    kernels = [k for k in CONV_KERNELS if k.name.endswith("__" + isa)]
    if not kernels or not kernels[0].supported:
        pytest.skip(f"this CPU or build has no {isa} kernels")
    model = pydnet_engine.load_bytes(model_bytes(), threads=1, isa=isa)
    rows = model.profile(random_input(64, 128), level=1, repeats=1)["layers"]
    chosen = 0
    for row in rows:
        used = [k for k in kernels if k.name.removeprefix("pyd_f32_gemm_ukernel_") in row["kernel"]]
        if not used:
            continue  # the head and the resize use no GEMM
        channels = row["shape"][2]
        padded = {k.name: -(-channels // k.nr) * k.nr for k in kernels}
        best = min(kernels, key=lambda k: (padded[k.name], -k.nr))
        assert used == [best], (row["name"], row["kernel"], channels)
        chosen += 1
    assert chosen >= 24


# The convolution to one channel (the output level's disp6 under a sigmoid or relu head): every
# ISA's row function, against the float64 reference of channel 0, with the direct tolerance.
# Widths around the AVX2 and NEON functions' 8 pixels a call, channel counts whose 3 * cin is and
# is not a multiple of 8 and 4, and sub-maps whose pad_top leaves rows of the patch out (a band).
CHANNEL0_ISAS = ["scalar", "avx2", "avx512", "neon"]
CHANNEL0_CASES = [
    # h, w, cin, pad_top, out_h, out_stride
    (1, 1, 1, 1, 1, 1),
    (3, 2, 3, 1, 3, 1),
    (4, 7, 2, 1, 4, 1),
    (5, 8, 32, 1, 5, 1),
    (6, 9, 5, 1, 6, 3),
    (2, 17, 32, 1, 2, 1),
    (7, 26, 13, 1, 7, 2),
    (9, 33, 32, 1, 9, 1),
    (4, 40, 8, 0, 2, 1),  # a band: no padding row above, the last output row's patch inside
    (6, 12, 24, 2, 5, 1),  # a band starting two rows above its first input row
]


def _isa_code(name: str) -> int:
    return {"scalar": 1, "avx2": 2, "avx512": 3, "neon": 4}[name]


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize(
    "case", CHANNEL0_CASES, ids=[f"{c[0]}x{c[1]}x{c[2]}" for c in CHANNEL0_CASES]
)
@pytest.mark.parametrize("isa", CHANNEL0_ISAS)
def test_conv3x3_channel0(isa, case, threads):
    if not lib.pyd_isa_supported(_isa_code(isa)):
        pytest.skip(f"this CPU or build has no {isa}")
    h, w, cin, pad_top, out_h, out_stride = case
    rng = np.random.default_rng(h * 1000 + w * 10 + cin)
    x = rng.standard_normal((h, w, cin)).astype(np.float32)
    weights = rng.standard_normal((8, cin, 3, 3)).astype(np.float32)  # channel 0 of eight
    bias = rng.standard_normal(8).astype(np.float32)
    ref, absref = conv3x3_ref(x, weights[:1], bias[:1], 1, pad_top, 1, out_h, w)
    shape = ffi.new("pyd_conv3x3_shape *")
    shape.in_height, shape.in_width, shape.in_channels, shape.in_stride = h, w, cin, cin
    shape.out_height, shape.out_width, shape.out_channels, shape.out_stride = (
        out_h,
        w,
        1,
        out_stride,
    )
    shape.stride, shape.pad_top, shape.pad_left = 1, pad_top, 1
    tail = 5
    out = sentinel_buffer(out_h * w * out_stride + tail)
    x_before = x.copy()
    status = lib.pyd_conv3x3_channel0_run(
        _isa_code(isa), shape, fptr(x), fptr(weights), fptr(bias), fptr(out), threads
    )
    assert status == 0
    assert np.array_equal(x, x_before), "input modified"
    body = out[: out_h * w * out_stride].reshape(out_h, w, out_stride)
    assert is_sentinel(body[:, :, 1:]).all(), "wrote between the output pixels"
    assert is_sentinel(out[out_h * w * out_stride :]).all(), "wrote past the output"
    assert_close(body[:, :, :1], ref, dot_tolerance(absref, 9 * cin), f"channel 0 on {isa}")


def test_conv3x3_channel0_refuses_what_it_cannot_run():
    x = np.zeros((4, 4, 8), np.float32)
    weights, bias, out = (
        np.zeros((1, 8, 3, 3), np.float32),
        np.zeros(1, np.float32),
        np.zeros(16, np.float32),
    )

    def run(isa: int = 1, **fields) -> int:
        shape = ffi.new("pyd_conv3x3_shape *")
        shape.in_height, shape.in_width, shape.in_channels, shape.in_stride = 4, 4, 8, 8
        shape.out_height, shape.out_width, shape.out_channels, shape.out_stride = 4, 4, 1, 1
        shape.stride, shape.pad_top, shape.pad_left = 1, 1, 1
        for key, value in fields.items():
            setattr(shape, key, value)
        return lib.pyd_conv3x3_channel0_run(
            isa, shape, fptr(x), fptr(weights), fptr(bias), fptr(out), 1
        )

    assert run() == 0
    # "auto", an unknown value and the ISAs this machine cannot run: refused, not run on another
    missing = [_isa_code(n) for n in CHANNEL0_ISAS if not lib.pyd_isa_supported(_isa_code(n))]
    for isa in (0, 99, *missing):
        assert run(isa) == -1, isa
    for bad in (
        {"stride": 2},
        {"in_stride": 9},
        {"out_channels": 2},
        {"activation": LEAKY},
        {"in_format": 1},
    ):
        assert run(**bad) == -1, bad


# Every function of the kernels' cffi region, in either build, and the tests that cover it.
COVERED = {
    "pyd_conv3x3_run": "test_conv3x3_sweep",
    "pyd_gemm_ukernel_run": "test_gemm_ukernel",
    "pyd_gemm_ukernel_count": "test_isa_queries",
    "pyd_gemm_ukernel_name": "test_isa_queries",
    "pyd_gemm_ukernel_isa": "test_isa_queries",
    "pyd_gemm_ukernel_mr": "test_isa_queries",
    "pyd_gemm_ukernel_nr": "test_isa_queries",
    "pyd_isa_supported": "test_isa_queries",
    "pyd_deconv2x2_pack_weights": "test_deconv2x2_pack_weights_layout",
    "pyd_deconv2x2s2_run": "test_deconv2x2s2_sweep",
    "pyd_conv3x3_winograd_run": "test_winograd_sweep",
    "pyd_conv3x3_winograd_ws_run": "test_winograd_ws_schedule",
    "pyd_conv3x3_channel0_run": "test_conv3x3_channel0",
    "pyd_deconv2x2s2": "test_deconv2x2s2_sweep",
    "pyd_resize_bilinear": "test_resize_bilinear",
    "pyd_sigmoid_head": "test_sigmoid_head",
    "pyd_relu_head": "test_relu_head",
}


def test_every_kernel_is_covered():
    """Every kernel function the binding exposes has a test here: a new one must get one."""
    exposed = {n for n in dir(lib) if n.startswith("pyd_") and callable(getattr(lib, n))}
    assert exposed <= set(COVERED), f"kernels without a test: {sorted(exposed - set(COVERED))}"
    assert all(name in globals() for name in COVERED.values())


def test_relu_head_nan_passes_through():
    """NaN stays NaN, as torch.relu keeps it (and the sigmoid head does), rather than turning
    into a plausible-looking 0."""
    x = np.array([[np.nan, -1.0, 2.0]], dtype=np.float32)
    out = np.empty(3, dtype=np.float32)
    lib.pyd_relu_head(fptr(x), 1, 3, 1, 0.5, fptr(out), 1)
    assert np.isnan(out[0]) and out[1] == 0.0 and out[2] == 1.0
