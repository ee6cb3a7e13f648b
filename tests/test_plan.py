"""Per-layer plans: pydnet_options.plan, pydnet_get_plan, pydnet_measure_plan and the plan cache
of load(plan="measure"). Every plan must compute the network: mixed plans are checked against
the float64 reference with the tolerances of test_model.py."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import pydnet_engine
from conftest import SMALL, model_bytes, random_input, returns_soon
from pydnet_engine import plans
from pydnet_engine._pydnet import ffi, lib
from pydnet_engine.weights import encode_weights, random_state

ALGORITHMS = {
    "im2col": "im2col",
    "winograd2": "winograd F2",
    "winograd4": "winograd F4",
    "winograd6": "winograd F6",
}


def small_bytes() -> bytes:
    return encode_weights(random_state(SMALL, seed=3), SMALL)


def parse(plan: str) -> dict[str, str]:
    entries = [e.split("=") for e in plan.split(",")]
    assert all(len(e) == 2 for e in entries), plan
    return dict(entries)


# A level's last decoder layer at the output level of a sigmoid or relu head: channel 0 alone, by
# dot products (the head reads nothing else), whatever the layer's algorithm; that algorithm
# runs where all its channels are needed (a deeper level's upsampler, a layer hook).
CHANNEL0 = "channel 0 direct"


def profiled_algorithms(model, size=(256, 512)) -> dict[str, str]:
    """Each conv row's algorithm as the profile (the forward pass itself) reports it, at level 1:
    all but L1.estimator.disp6, which runs on channel 0 alone (CHANNEL0)."""
    x = random_input(*size, seed=1)
    rows = model.profile(x, level=1, repeats=1)["layers"]
    out = {}
    for r in rows:
        for name, shown in ALGORITHMS.items():
            if r["kernel"].startswith(shown + " ") or r["kernel"] == shown:
                out[r["name"]] = name
    return out


@pytest.mark.parametrize("conv", ["auto", "im2col", "winograd2", "winograd4", "winograd6"])
def test_plan_names_every_conv_layer_as_the_pass_runs_it(conv):
    model = pydnet_engine.load_bytes(model_bytes(), threads=2, conv=conv)
    plan = parse(model.plan)
    # 6 levels: 12 encoder layers and 4 decoder layers a level.
    assert len(plan) == 12 + 24
    assert plan == {**profiled_algorithms(model), "L1.estimator.disp6": plan["L1.estimator.disp6"]}
    rows = model.profile(random_input(64, 128), level=1, repeats=1)["layers"]
    (last,) = [r["kernel"] for r in rows if r["name"] == "L1.estimator.disp6"]
    assert last.startswith(CHANNEL0 + " dot3x3__"), last
    stride2 = {f"pyramid.conv{i}a" for i in range(1, 7)}
    assert {plan[n] for n in stride2} == {"im2col"}
    if conv != "auto":
        want = "im2col" if conv == "im2col" else conv
        assert {v for k, v in plan.items() if k not in stride2} == {want}


def test_a_plan_round_trips():
    auto = pydnet_engine.load_bytes(model_bytes(), threads=2)
    again = pydnet_engine.load_bytes(model_bytes(), threads=2, conv="im2col", plan=auto.plan)
    assert again.plan == auto.plan
    x = random_input(256, 512, seed=2)
    for level in (1, 3):
        np.testing.assert_array_equal(again.run_network(x, level), auto.run_network(x, level))


# Each fused group mixes algorithms: F(4,3) beside F(6,3) makes 12-row bands, im2col beside
# Winograd a band of any height; unlisted layers follow conv.
MIXED = (
    "pyramid.conv1b=winograd4,pyramid.conv2b=winograd6,pyramid.conv3b=im2col,"
    "L1.estimator.disp3=winograd4,L1.estimator.disp4=winograd6,L1.estimator.disp5=im2col,"
    "L1.estimator.disp6=winograd4,L2.estimator.disp3=winograd6,L2.estimator.disp4=im2col,"
    "L3.estimator.disp4=winograd6,L6.estimator.disp3=winograd4"
)


@pytest.mark.parametrize("size", [(256, 512), (320, 640)])
@pytest.mark.parametrize("padding,resize", [("torch", "half_pixel"), ("tf_same", "tf_legacy")])
def test_mixed_plan_matches_reference(padding, resize, size):
    torch = pytest.importorskip("torch")
    from pydnet_engine import torch_reference as ref

    model = pydnet_engine.load_bytes(
        model_bytes(padding, resize), threads=2, conv="im2col", plan=MIXED
    )
    ran = profiled_algorithms(model, size)
    for name, algorithm in parse(MIXED).items():
        if name != "L1.estimator.disp6":  # channel 0 alone at level 1 (CHANNEL0)
            assert ran[name] == algorithm, name
    assert ran["L4.estimator.disp3"] == "im2col"  # not in the plan: conv
    net = ref.load_weights_bytes(model_bytes(padding, resize)).double()
    x = random_input(*size, seed=4)
    t = torch.from_numpy(x.astype(np.float64)).permute(2, 0, 1)[None]
    for level in (1, 2, 4):
        with torch.no_grad():
            want = ref.resize_bilinear(net(t, level=level), size, resize)[0, 0].numpy()
        got = model.run_network(x, level)
        err = np.abs(got - want).max()
        assert err <= 1e-4, f"level {level}: max abs error {err:.3g}"  # test_model's Winograd
        assert want.std() > 1e-3


@pytest.mark.parametrize(
    "plan,message",
    [
        ("", None),  # empty: every layer follows conv
        ("L1.estimator.disp3", "is not name=algorithm"),
        ("=im2col", "is not name=algorithm"),
        ("L1.estimator.disp3=fft", "must be im2col, winograd2, winograd4 or winograd6"),
        (
            "L1.estimator.disp3=winograd6=im2col",
            "must be im2col, winograd2, winograd4 or winograd6",
        ),
        ("L1.estimator.disp3=Winograd6", "must be im2col, winograd2, winograd4 or winograd6"),
        ("L7.estimator.disp3=im2col", "no 3x3 convolution layer or chain 'L7.estimator.disp3'"),
        ("L7.estimator=whole", "no 3x3 convolution layer or chain 'L7.estimator'"),
        ("L0.estimator=whole", "no 3x3 convolution layer or chain"),
        ("L01.estimator=whole", "no 3x3 convolution layer or chain"),
        ("pyramid.conv+1=rows6", "no 3x3 convolution layer or chain"),
        ("L1.estimator=rows0", "a chain's band is whole or rows<n>"),
        ("L1.estimator=rows06", "a chain's band is whole or rows<n>"),
        ("L1.estimator=rows", "a chain's band is whole or rows<n>"),
        ("L1.estimator=rows99999", "a chain's band is whole or rows<n>"),
        ("L1.estimator=rows-6", "a chain's band is whole or rows<n>"),
        ("L1.estimator=im2col", "a chain's band is whole or rows<n>"),
        ("pyramid.conv1=Whole", "a chain's band is whole or rows<n>"),
        ("L1.estimator=whole,L1.estimator=rows6", "names chain 'L1.estimator' twice"),
        ("L1.upsampler=im2col", "has no 3x3 convolution layer"),
        (" L1.estimator.disp3=im2col", "has no 3x3 convolution layer"),
        ("pyramid.conv1a=winograd4", "a stride-2 layer runs im2col only"),
        ("L1.estimator.disp3=im2col,L1.estimator.disp3=im2col", "names layer"),
        ("L1.estimator.disp3=im2col,", "ends in a comma"),
        ("L1.estimator.disp3=im2col,,L1.estimator.disp4=im2col", "is not name=algorithm"),
        ("x" * 40 + "=im2col", "is not name=algorithm"),
        ("L1.disparity=im2col", "has no 3x3 convolution layer"),  # a sigmoid head: no conv
    ],
)
def test_bad_plans_are_refused(plan, message):
    if message is None:
        model = pydnet_engine.load_bytes(model_bytes(), threads=1, plan=plan)
        assert model.plan == pydnet_engine.load_bytes(model_bytes(), threads=1).plan
        return
    with pytest.raises(pydnet_engine.InvalidInputError, match=re.escape(message)) as e:
        pydnet_engine.load_bytes(model_bytes(), threads=1, plan=plan)
    assert e.value.status == "PYDNET_ERROR_INVALID_ARGUMENT"


@pytest.mark.parametrize(
    "plan,message",
    [
        (3, "plan must be a str"),
        (b"L1.estimator.disp3=im2col", "plan must be a str"),
        ("L1.estimator.disp3=im2col\u00e9", "is not ASCII"),
        ("L1.estimator.disp3=im2col\0", "no NUL"),
        ("L1.estimator.disp3=im2col," * 100, "under 2048 characters"),
    ],
)
def test_bad_plan_arguments_are_refused_in_python(plan, message):
    with pytest.raises(pydnet_engine.InvalidInputError, match=re.escape(message)):
        pydnet_engine.load_bytes(model_bytes(), threads=1, plan=plan)


def band_rows(model, size=(256, 512)) -> dict[str, int]:
    """The band of every band-fused layer, as the profile reports it (", band N")."""
    rows = model.profile(random_input(*size, seed=1), level=1, repeats=1)["layers"]
    return {
        r["name"]: int(r["kernel"].rsplit(", band ", 1)[1])
        for r in rows
        if ", band " in r["kernel"]
    }


def test_output_level_last_layer_sets_no_tile_of_the_band():
    """At its output level a decoder's last layer runs on channel 0 by dot products (CHANNEL0),
    whatever its algorithm, so the band is rounded to the other members' tiles alone, as
    pydnet_measure_plan, which reads them from a profile, counts them."""
    four = "L1.estimator.disp3=winograd4,L1.estimator.disp4=winograd4,L1.estimator.disp5=winograd4"
    decoder1 = {f"L1.estimator.disp{j}" for j in range(3, 7)}
    for conv, plan in [
        ("auto", four + ",L1.estimator=rows4"),  # disp6: F(6,3) by the rule
        ("auto", four + ",L1.estimator.disp6=im2col,L1.estimator=rows4"),
        ("im2col", "L1.estimator.disp6=winograd6,L1.estimator=rows4"),
    ]:
        model = pydnet_engine.load_bytes(model_bytes(), threads=2, conv=conv, plan=plan)
        assert band_rows(model) == dict.fromkeys(decoder1, 4), plan


def test_plan_sets_the_bands_of_chains():
    """At 256x512 the rule fuses the level-1 decoder alone (18 rows); a plan sets any chain's
    band (rounded up to whole tiles of its members) or runs it layer by layer, and the outputs
    agree within float32 rounding: every band computes the same tiles, but a micro-kernel's
    partial rows fall on other pixels (1e-6 measured; 1e-5 is test_model's im2col bound against
    float64, which test_mixed_plan_matches_reference applies to mixed plans)."""
    default = pydnet_engine.load_bytes(model_bytes(), threads=2)
    decoder1 = {f"L1.estimator.disp{j}" for j in range(3, 7)}
    assert band_rows(default) == dict.fromkeys(decoder1, 18)
    plan = "L1.estimator=rows7,L2.estimator=rows8,pyramid.conv1=rows5,pyramid.conv2=rows3"
    banded = pydnet_engine.load_bytes(model_bytes(), threads=2, plan=plan)
    # The rule runs F(6,3) from 96 pixels a side, from 64 with AVX2 and AVX-512 (prepack.c):
    # the 64x128 maps of conv2b and the level-2 decoder take 6-row tiles there, else 4-row ones.
    level2_tile = 6 if default.isa in ("avx2", "avx512") else 4
    want = dict.fromkeys(decoder1, 12)  # F(6,3): whole 6-row tiles
    want |= {f"L2.estimator.disp{j}": 2 * level2_tile for j in range(3, 7)}
    want |= {"pyramid.conv1a": 6, "pyramid.conv1b": 6}  # conv1b runs F(6,3)
    want |= {"pyramid.conv2a": level2_tile, "pyramid.conv2b": level2_tile}
    assert parse(default.plan)["pyramid.conv1b"] == "winograd6"
    assert parse(default.plan)["pyramid.conv2b"] == f"winograd{level2_tile}"
    assert band_rows(banded) == want
    assert set(plan.split(",")) <= set(banded.plan.split(","))
    whole = pydnet_engine.load_bytes(model_bytes(), threads=2, plan="L1.estimator=whole")
    assert band_rows(whole) == {} and "L1.estimator=whole" in whole.plan
    assert "estimator=" not in default.plan.replace("disp", "")  # the rule's bands: not listed
    x = random_input(256, 512, seed=3)
    for level in (1, 2):
        ref = default.run_network(x, level)
        np.testing.assert_allclose(banded.run_network(x, level), ref, rtol=0, atol=1e-5)
        np.testing.assert_allclose(whole.run_network(x, level), ref, rtol=0, atol=1e-5)
    # A band of the whole map, or more, is the layer-by-layer pass.
    tall = pydnet_engine.load_bytes(model_bytes(), threads=2, plan="L1.estimator=rows128")
    assert band_rows(tall) == {}
    # The caller-buffer size follows the plan: bands need less than whole maps.
    sizes = [lib.pydnet_workspace_size(m._handle, 1, 0, 0) for m in (banded, default, whole)]
    assert sizes[0] < sizes[1] < sizes[2]


def test_wide_maps_get_bands_within_the_budget():
    """A band's intermediate rows are held to 4 MiB (plan.c, BAND_BYTES), so that they stay in
    the L2s: at 512x1024 a sixteenth of the level-1 decoder's map (16 rows, 18 in whole 6-row
    tiles) would take 7.1 MB, so it gets the tiles that fit (6 rows, 2.4 MB), while the level-2
    decoder, a 128x256 map, keeps the 18 rows the level-1 decoder has at 256x512. The outputs
    agree with the layer-by-layer pass within float32 rounding (the bound of
    test_plan_sets_the_bands_of_chains). The workspace is no larger than with 18 rows (its peak
    is another step's there: 27.2 MB either way) and smaller than the layer-by-layer pass's."""
    size = (512, 1024)
    default = pydnet_engine.load_bytes(model_bytes(), threads=2)
    decoder1 = {f"L1.estimator.disp{j}" for j in range(3, 7)}
    decoder2 = {f"L2.estimator.disp{j}" for j in range(3, 7)}
    channels = sum(default.info.decoder_channels[:3])
    width = size[1] // 2
    assert 6 * width * channels * 4 <= 4 << 20 < 12 * width * channels * 4
    bands = band_rows(default, size)
    assert bands == dict.fromkeys(decoder1, 6) | dict.fromkeys(decoder2, 18), bands
    rows18 = pydnet_engine.load_bytes(model_bytes(), threads=2, plan="L1.estimator=rows18")
    assert band_rows(rows18, size) == dict.fromkeys(decoder1 | decoder2, 18)
    whole = pydnet_engine.load_bytes(
        model_bytes(), threads=2, plan="L1.estimator=whole,L2.estimator=whole"
    )
    assert band_rows(whole, size) == {}
    x = random_input(*size, seed=4)
    ref = whole.run_network(x, 1)
    for model in (default, rows18):
        np.testing.assert_allclose(model.run_network(x, 1), ref, rtol=0, atol=1e-5)
    sizes = [lib.pydnet_workspace_size(m._handle, 1, *size) for m in (default, rows18, whole)]
    assert 0 < sizes[0] <= sizes[1] < sizes[2]


def winograd_weight_bytes(model) -> dict[str, int]:
    """The bytes of each Winograd layer's weights as a pass transforms them into the workspace:
    alpha^2 frequencies of [cin][cout padded to the micro-kernel's width], then a zero row of that
    width, from the layer's algorithm (the plan), its kernel (a profile) and its channels."""
    info = model.info
    algorithms = dict(entry.split("=") for entry in model.plan.split(","))
    kernels = {
        row["name"]: row["kernel"] for row in model.profile(random_input(64, 128), 1, 1)["layers"]
    }
    widths = {
        ffi.string(lib.pyd_gemm_ukernel_name(i))
        .decode()
        .removeprefix("pyd_f32_gemm_ukernel_"): int(lib.pyd_gemm_ukernel_nr(i))
        for i in range(lib.pyd_gemm_ukernel_count())
    }
    channels = {}
    for i, c in enumerate(info.encoder_channels, start=1):
        channels[f"pyramid.conv{i}b"] = (c, c)
    for k in range(1, info.num_levels + 1):
        cin = info.encoder_channels[k - 1] + (info.upsampler_channels if k < info.num_levels else 0)
        for j, c in enumerate(info.decoder_channels):
            channels[f"L{k}.estimator.disp{j + 3}"] = (cin, c)
            cin = c
    sizes = {}
    for name, algorithm in algorithms.items():
        if not algorithm.startswith("winograd") or kernels[name].startswith(CHANNEL0):
            continue  # L1.estimator.disp6 at level 1: channel 0 alone, nothing transformed
        alpha = int(algorithm[-1]) + 2
        (nr,) = [n for kernel, n in widths.items() if kernel in kernels[name]]
        cin, cout = channels[name]
        padded = -(-cout // nr) * nr
        sizes[name] = -(-(alpha * alpha * cin * padded + padded) * 4 // 64) * 64
    return sizes


def fullest_step_bytes(
    info, level: int, height: int, width: int, weights: dict[str, int]
) -> tuple[int, int]:
    """The bytes of the maps live at the fullest step of a layer-by-layer pass (the encoder,
    then the decoders from the top level down to `level`), and of all its maps together. A map
    lives from the step that writes it to the last that reads it; the frame is read in place;
    a Winograd layer's transformed weights (`weights`, by layer name) live during its step. The
    output level's last layer writes channel 0 alone and transforms nothing (CHANNEL0)."""
    levels = info.num_levels
    maps: dict[str, int] = {}
    steps: list[tuple[str, ...]] = []  # the maps each step reads and writes

    def size(channels: int, i: int) -> int:
        return (height >> i) * (width >> i) * channels * 4

    def transformed(name: str) -> tuple[str, ...]:
        if name not in weights:
            return ()
        maps["weights of " + name] = weights[name]
        return ("weights of " + name,)

    previous: tuple[str, ...] = ()
    for i in range(1, levels + 1):
        c = info.encoder_channels[i - 1]
        upsampled = info.upsampler_channels if level <= i < levels else 0
        maps[f"conv{i}a"], maps[f"concat{i}"] = size(c, i), size(c + upsampled, i)
        steps += [
            (*previous, f"conv{i}a"),
            (f"conv{i}a", f"concat{i}", *transformed(f"pyramid.conv{i}b")),
        ]
        previous = (f"concat{i}",)
    for k in range(levels, level - 1, -1):
        source = f"concat{k}"
        for j, c in enumerate(info.decoder_channels):
            one = k == level and j == 3
            maps[f"L{k}.{j}"] = size(1 if one else c, k)
            name = f"L{k}.estimator.disp{j + 3}"
            steps.append((source, f"L{k}.{j}", *(() if one else transformed(name))))
            source = f"L{k}.{j}"
        if k > level:
            steps.append((source, f"concat{k - 1}"))  # the upsampler, beside the features
    maps["head"] = size(1, level)
    steps.append((f"L{level}.3", "head"))
    life: dict[str, tuple[int, int]] = {}
    for s, names in enumerate(steps):
        for name in names:
            first, last = life.get(name, (s, s))
            life[name] = (min(first, s), max(last, s))
    fullest = max(
        sum(maps[n] for n, (a, b) in life.items() if a <= s <= b) for s in range(len(steps))
    )
    return fullest, sum(maps.values())


@pytest.mark.parametrize("level", [1, 2, 3])
def test_buffers_that_never_live_together_share_the_workspace(level):
    """The workspace of a layer-by-layer pass is about its fullest step, not every map: at
    least the maps live then (less would overlap two that are), at most those plus the
    threads' scratch twice over (the layout's slack), under all the maps together. A Winograd
    layer's transformed weights are maps of its step."""
    sizes = {}
    for threads in (1, 2):
        model = pydnet_engine.load_bytes(
            model_bytes(), threads=threads, plan="L1.estimator=whole,L2.estimator=whole"
        )
        assert band_rows(model) == {}
        sizes[threads] = lib.pydnet_workspace_size(model._handle, level, 0, 0)
    weights = winograd_weight_bytes(model)
    # the rule's Winograd layers at 256x512: conv1b-conv4b and the decoders of levels 1-4, and
    # with AVX2 conv5b and the level-5 decoder (F(2,3), prepack.c); L1.estimator.disp6 runs on
    # channel 0 alone in the level-1 profile that shows them
    assert len(weights) == (24 if model.isa == "avx2" else 19)
    fullest, every = fullest_step_bytes(model.info, level, 256, 512, weights)
    scratch = 2 * (sizes[2] - sizes[1])  # both threads' shares
    assert scratch > 0
    assert fullest <= sizes[2] <= fullest + 2 * scratch
    assert sizes[2] < every  # giving every map its own bytes takes more than all the maps


def test_c_library_refuses_an_overlong_plan_itself():
    """A plan of PYDNET_PLAN_SIZE bytes or more, unterminated within that, is refused without
    reading past it."""
    data = model_bytes()
    options = ffi.new("pydnet_options *")
    lib.pydnet_options_init(options)
    text = ffi.new("char[]", b"L1.estimator.disp3=im2col," * 200)
    options.plan = text
    out = ffi.new("pydnet_model **")
    error = ffi.new("pydnet_error *")
    status = lib.pydnet_load_from_memory(data, len(data), options, out, error)
    assert status == lib.PYDNET_ERROR_INVALID_ARGUMENT and out[0] == ffi.NULL
    assert b"longer than 2047 bytes" in ffi.string(error.message)


def test_get_plan_truncates_and_reports_the_length():
    model = pydnet_engine.load_bytes(model_bytes(), threads=1)
    whole = model.plan
    small = ffi.new("char[]", 10)
    assert lib.pydnet_get_plan(model._handle, small, 10) == len(whole)
    assert ffi.string(small).decode() == whole[:9]
    assert lib.pydnet_get_plan(model._handle, ffi.NULL, 0) == len(whole)
    assert lib.pydnet_get_plan(ffi.NULL, small, 10) == 0 and ffi.string(small) == b""


def measure(data: bytes, rounds: int = 1, plan_size: int | None = None, **options):
    opts = ffi.new("pydnet_options *")
    lib.pydnet_options_init(opts)
    opts.threads = options.get("threads", 1)
    size = lib.PYDNET_PLAN_SIZE if plan_size is None else plan_size
    plan = ffi.new("char[]", max(size, 1))
    error = ffi.new("pydnet_error *")
    h, w = options.get("size", (0, 0))
    status = lib.pydnet_measure_plan(data, len(data), opts, h, w, rounds, plan, size, error)
    return status, ffi.string(plan).decode(), ffi.string(error.message).decode()


def test_measured_plan_is_a_valid_plan_of_every_stride1_layer():
    data = small_bytes()
    status, plan, _ = measure(data, rounds=2, threads=2)
    assert status == lib.PYDNET_OK
    entries = parse(plan)
    # SMALL: 2 levels, conv{1,2}b and 4 decoder layers a level; stride-2 layers are not listed,
    # nor L1.estimator.disp6, which a level-1 pass runs on channel 0 alone (CHANNEL0), whatever
    # its algorithm: the rule's stays.
    assert set(entries) == {"pyramid.conv1b", "pyramid.conv2b"} | {
        f"L{k}.estimator.disp{j}" for k in (1, 2) for j in range(3, 7)
    } - {"L1.estimator.disp6"}
    assert set(entries.values()) <= set(ALGORITHMS)
    model = pydnet_engine.load_bytes(data, threads=2, plan=plan)
    assert {k: v for k, v in parse(model.plan).items() if k in entries} == entries
    # ... and runs the same network as the im2col path, within the Winograd bound.
    x = random_input(32, 64, seed=6)
    want = pydnet_engine.load_bytes(data, threads=1, conv="im2col").run_network(x, 1)
    assert np.abs(model.run_network(x, 1) - want).max() <= 1e-4


@pytest.mark.parametrize(
    "kwargs,status,message",
    [
        ({"rounds": 0}, "INVALID_ARGUMENT", "rounds is 0"),
        ({"rounds": 101}, "INVALID_ARGUMENT", "rounds is 101"),
        ({"plan_size": 100}, "INVALID_ARGUMENT", "at least PYDNET_PLAN_SIZE"),
        ({"size": (30, 64)}, "INVALID_ARGUMENT", "network input size 30x64"),
        ({"size": (-4, 64)}, "INVALID_ARGUMENT", "network input size -4x64"),
        ({"data": b"not a weights file"}, "TRUNCATED", ""),
        ({"data": "flipped"}, "CHECKSUM", ""),
    ],
)
def test_measure_refuses_bad_arguments(kwargs, status, message):
    data = kwargs.pop("data", small_bytes())
    if data == "flipped":  # one byte of a tensor changed: the file's checksum catches it
        damaged = bytearray(small_bytes())
        damaged[len(damaged) // 2] ^= 0x40
        data = bytes(damaged)
    got, plan, text = measure(data, **kwargs)
    assert ffi.string(lib.pydnet_status_string(got)).decode() == f"PYDNET_ERROR_{status}"
    assert message in text and plan == ""


def test_load_measure_caches_the_plan(tmp_path, monkeypatch):
    monkeypatch.setenv("PYDNET_CACHE", str(tmp_path))
    path = tmp_path / "small.bin"
    path.write_bytes(small_bytes())
    calls = []
    real = plans.measure_plan

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(pydnet_engine.model, "measure_plan", counting)
    first = pydnet_engine.load(path, threads=2, plan="measure")
    cached = list((tmp_path / "plans").iterdir())
    assert len(calls) == 1 and len(cached) == 1
    assert set(parse(cached[0].read_text().strip()).items()) <= set(parse(first.plan).items())
    second = pydnet_engine.load_bytes(path.read_bytes(), threads=2, plan="measure")
    assert len(calls) == 1 and second.plan == first.plan
    # Another thread count, ISA or model is another entry.
    pydnet_engine.load(path, threads=1, plan="measure")
    assert len(calls) == 2 and len(list((tmp_path / "plans").iterdir())) == 2
    # A damaged entry is measured again and replaced.
    cached[0].write_bytes(b"\xff\xfegarbage")
    pydnet_engine.load(path, threads=2, plan="measure")
    assert len(calls) == 3
    assert set(parse(cached[0].read_text().strip())) <= set(parse(first.plan))
    cached[0].write_text("L9.estimator.disp3=im2col\n")
    pydnet_engine.load(path, threads=2, plan="measure")
    assert len(calls) == 4


def test_plan_cache_is_per_set_of_algorithms(monkeypatch):
    """A build that gains an algorithm (the version unchanged) measures again instead of reusing
    a plan measured without it, which names every layer and so would keep it from all of them."""
    data = small_bytes()
    before = plans.plan_cache_path(data, 2, "avx2", (0, 0))
    assert plans.plan_cache_path(data, 2, "avx2", (0, 0)) == before
    monkeypatch.setattr(plans, "CONVS", [c for c in plans.CONVS if c != "winograd2"])
    assert plans.plan_cache_path(data, 2, "avx2", (0, 0)) != before


def test_load_measure_without_a_writable_cache(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("PYDNET_CACHE", str(blocker))
    model = pydnet_engine.load_bytes(small_bytes(), threads=1, plan="measure")
    assert parse(model.plan)
    assert blocker.read_text() == "not a folder"


def test_load_measure_refuses_bad_input_before_measuring(tmp_path, monkeypatch):
    monkeypatch.setenv("PYDNET_CACHE", str(tmp_path))
    monkeypatch.setattr(pydnet_engine.model, "measure_plan", lambda *a, **k: pytest.fail("ran"))
    with pytest.raises(pydnet_engine.InvalidInputError, match="threads"):
        pydnet_engine.load_bytes(small_bytes(), threads=-1, plan="measure")
    with pytest.raises(pydnet_engine.WeightsIOError, match="cannot read weights file"):
        pydnet_engine.load(tmp_path / "missing.bin", plan="measure")


@pytest.mark.parametrize(
    "damage",
    ["nul", "nul inside", "plan size", "over plan size", "fifo"],
)
def test_damaged_cache_entry_is_measured_again(tmp_path, monkeypatch, damage):
    """What a crash or a stray writer leaves in the cache is no plan the user gave: measured
    again and replaced, never an error on every later load."""
    monkeypatch.setenv("PYDNET_CACHE", str(tmp_path))
    data = small_bytes()
    first = pydnet_engine.load_bytes(data, threads=1, plan="measure")
    (entry,) = (tmp_path / "plans").iterdir()
    good = entry.read_text()
    size = lib.PYDNET_PLAN_SIZE
    entry.unlink()
    if damage == "fifo":
        os.mkfifo(entry)  # would block a plain open() until a writer came
    else:
        entry.write_bytes(
            {
                "nul": b"\0" * 64,
                "nul inside": good.encode()[:20] + b"\0" + good.encode()[20:],
                "plan size": b"x" * size,
                "over plan size": b"x" * 3000,
            }[damage]
        )
    assert returns_soon(lambda: plans.read_cached(entry)) is None
    calls = []
    real = plans.measure_plan
    monkeypatch.setattr(
        pydnet_engine.model, "measure_plan", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    again = pydnet_engine.load_bytes(data, threads=1, plan="measure")
    assert len(calls) == 1 and parse(again.plan)
    if damage != "fifo":  # a FIFO is not replaced (the atomic writer leaves what is not a file)
        assert set(parse(entry.read_text().strip())) == set(parse(good.strip()))
        assert plans.read_cached(entry) is not None
    assert set(parse(again.plan)) == set(parse(first.plan))


def test_read_cached_takes_a_plan_of_any_valid_length(tmp_path):
    entry = tmp_path / "plan.txt"
    longest = "x" * (lib.PYDNET_PLAN_SIZE - 1)
    entry.write_text(longest + "\n")
    assert plans.read_cached(entry) == longest
    entry.write_text(" a=im2col \n")
    assert plans.read_cached(entry) == "a=im2col"
    entry.write_text("\n")
    assert plans.read_cached(entry) is None


def test_load_measure_reads_only_a_regular_file(tmp_path):
    """load(path, plan="measure") reads the file in Python: checked as load(path) checks it, so
    that a FIFO does not hang, /dev/zero does not fill memory and a sparse 1 GiB + 1 file is not
    read. In a child process with a bounded address space and a time limit, so that a regression
    fails instead of exhausting the machine."""
    os.mkfifo(tmp_path / "fifo.bin")
    big = tmp_path / "big.bin"
    with open(big, "wb") as f:
        f.truncate((1 << 30) + 1)  # sparse: no disk space
    script = textwrap.dedent(
        """
        import resource, sys
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))
        import pydnet_engine
        for path in sys.argv[1:]:
            try:
                pydnet_engine.load(path, threads=1, plan="measure")
                print(path, "loaded")
            except pydnet_engine.WeightsIOError as e:
                print(path, "refused:", e)
        """
    )
    paths = [str(tmp_path / "fifo.bin"), "/dev/zero", str(tmp_path), str(big)]
    env = {**os.environ, "PYDNET_CACHE": str(tmp_path / "cache")}
    run = subprocess.run(
        [sys.executable, "-c", script, *paths],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert len(lines) == 4, run.stdout
    for path, line in zip(paths[:3], lines):
        assert line == (
            f"{path} refused: cannot read weights file {path}: not a regular file (a device, "
            "FIFO or folder); pass a weights.bin file"
        )
    assert lines[3] == (
        f"{big} refused: cannot read weights file {big}: larger than 1 GiB, the most a weights "
        "file holds"
    )
    assert not (tmp_path / "cache").exists()  # refused before any measurement


def test_cpu_identity_names_this_cpu():
    identity = plans.cpu_identity()
    assert identity.split("; ")[0] == __import__("platform").machine()
    assert len(identity) > len(__import__("platform").machine())
