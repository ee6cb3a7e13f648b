"""The Python API: what infer() accepts, what it refuses, and where its weights come from."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import pydnet_engine
from conftest import model_bytes, photograph, random_input
from pydnet_engine import InvalidInputError, PyDNetError, UntrainedModelWarning, WeightsError


@pytest.fixture(scope="module")
def model():
    return pydnet_engine.load_bytes(model_bytes(), threads=2)


def test_uint8_float_and_bgr_agree(model):
    img = photograph("coffee")
    a = model.infer(img, 3)
    b = model.infer(img.astype(np.float64) / 255.0, 3)
    c = model.infer(np.ascontiguousarray(img[:, :, ::-1]), 3, channels="bgr")
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_array_equal(a, c)
    assert a.shape == img.shape[:2] and a.dtype == np.float32


def test_image_at_network_size_is_used_as_is(model):
    x = random_input(256, 512)
    np.testing.assert_array_equal(model.infer(x, 2), model.run_network(x, 2))


def test_size_argument(model):
    img = photograph("astronaut")
    x = model.prepare(img, size=(128, 128))
    assert x.shape == (128, 128, 3)
    np.testing.assert_array_equal(
        model.infer(img, 2, size=(128, 128)), model.run_network(x, 2, out_size=img.shape[:2])
    )


def test_strided_and_non_contiguous_inputs(model):
    img = photograph("coffee")
    view = img[::2, ::2]  # not contiguous
    np.testing.assert_array_equal(model.infer(view, 4), model.infer(view.copy(), 4))


def test_input_is_not_modified(model):
    img = photograph("coffee").copy()
    before = img.copy()
    model.infer(img, 4, channels="bgr")
    np.testing.assert_array_equal(img, before)


BAD_IMAGES = {
    "list": [[[0, 0, 0]]],
    "2-d": np.zeros((64, 64), np.uint8),
    "4 channels": np.zeros((64, 64, 4), np.uint8),
    "channels first": np.zeros((3, 64, 64), np.uint8),
    "4-d": np.zeros((1, 64, 64, 3), np.uint8),
    "empty": np.zeros((0, 64, 3), np.uint8),
    "int16": np.zeros((64, 64, 3), np.int16),
    "bool": np.zeros((64, 64, 3), bool),
    "complex": np.zeros((64, 64, 3), np.complex64),
    "NaN": np.full((64, 64, 3), np.nan, np.float32),
    "inf": np.full((64, 64, 3), np.inf, np.float64),
    "0..255 floats": np.full((64, 64, 3), 200.0, np.float32),
    "negative": np.full((64, 64, 3), -0.5, np.float32),
}


@pytest.mark.parametrize("name", list(BAD_IMAGES))
def test_bad_images_are_refused(model, name):
    with pytest.raises(InvalidInputError) as info:
        model.infer(BAD_IMAGES[name])
    assert isinstance(info.value, ValueError) and str(info.value)


@pytest.mark.parametrize("level", [0, 7, -1, 1.0, True, "1", None])
def test_bad_levels_are_refused(model, level):
    with pytest.raises(InvalidInputError, match="level"):
        model.infer(np.zeros((64, 64, 3), np.uint8), level)


@pytest.mark.parametrize("size", [(100, 512), (256, 0), (-64, 64), (64,), "256x512", (64.0, 64)])
def test_bad_sizes_are_refused(model, size):
    with pytest.raises(InvalidInputError, match="size"):
        model.infer(np.zeros((64, 64, 3), np.uint8), size=size)


@pytest.mark.parametrize("threads", [0, -1, 1.5, True, "2", 100000])
def test_bad_threads_are_refused(threads):
    with pytest.raises(InvalidInputError, match="threads"):
        pydnet_engine.load_bytes(model_bytes(), threads=threads)


def test_bad_channels_are_refused(model):
    with pytest.raises(InvalidInputError, match="channels"):
        model.infer(np.zeros((64, 64, 3), np.uint8), channels="rgba")


def test_run_network_refuses_bad_input(model):
    with pytest.raises(InvalidInputError):
        model.run_network(np.zeros((100, 64, 3), np.float32))
    with pytest.raises(InvalidInputError):
        model.run_network(np.zeros((64, 64, 3), np.float64))
    x = np.zeros((64, 64, 3), np.float32)
    x[3, 4, 1] = np.nan
    with pytest.raises(InvalidInputError):
        model.run_network(x)


def test_c_library_refuses_nan_itself(model):
    """The C API checks its input too (for callers that do not go through Python)."""
    from pydnet_engine._pydnet import ffi, lib

    x = np.zeros((64, 64, 3), np.float32)
    x[10, 10, 2] = np.nan
    out = np.empty((64, 64), np.float32)
    ws = ffi.new("pydnet_workspace **")
    err = ffi.new("pydnet_error *")
    assert lib.pydnet_workspace_create(model._handle, ws, err) == lib.PYDNET_OK
    try:
        status = lib.pydnet_infer(
            model._handle, ws[0], ffi.from_buffer("float[]", x), 64, 64, 1,
            ffi.from_buffer("float[]", out, require_writable=True), 64, 64, err,
        )  # fmt: skip
        assert status == lib.PYDNET_ERROR_INVALID_ARGUMENT
        assert b"NaN" in ffi.string(err.message)
        # a workspace of another model is refused
        other = pydnet_engine.load_bytes(model_bytes(seed=3))
        status = lib.pydnet_infer(
            other._handle, ws[0], ffi.from_buffer("float[]", np.zeros_like(x)), 64, 64, 1,
            ffi.from_buffer("float[]", out, require_writable=True), 64, 64, err,
        )  # fmt: skip
        assert status == lib.PYDNET_ERROR_INVALID_ARGUMENT
    finally:
        lib.pydnet_workspace_free(ws[0])


def test_weights_argument_and_environment(tmp_path, monkeypatch):
    path = tmp_path / "w.bin"
    path.write_bytes(model_bytes(seed=5))
    img = photograph("coffee")
    explicit = pydnet_engine.infer(img, 4, weights=path)
    np.testing.assert_array_equal(pydnet_engine.infer(img, 4, weights=str(path)), explicit)
    monkeypatch.setenv("PYDNET_WEIGHTS", str(path))
    np.testing.assert_array_equal(pydnet_engine.infer(img, 4), explicit)
    monkeypatch.setenv("PYDNET_WEIGHTS", str(tmp_path / "missing.bin"))
    with pytest.raises(pydnet_engine.WeightsIOError):
        pydnet_engine.infer(img, 4)


def test_bad_weights_argument(tmp_path):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"not a weights file" * 10)
    img = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(WeightsError) as info:
        pydnet_engine.infer(img, weights=bad)
    assert info.value.status == "PYDNET_ERROR_BAD_MAGIC" and "convert" in str(info.value)
    with pytest.raises(pydnet_engine.WeightsIOError):
        pydnet_engine.infer(img, weights=tmp_path / "nope.bin")
    with pytest.raises(InvalidInputError):
        pydnet_engine.infer(img, weights=42)
    assert issubclass(WeightsError, PyDNetError)


def test_bundled_model_warns_that_it_is_untrained(monkeypatch):
    monkeypatch.delenv("PYDNET_WEIGHTS", raising=False)
    with pytest.warns(UntrainedModelWarning, match="UNTRAINED"):
        model = pydnet_engine.load_bundled()
    assert model.info.untrained and model.info.parameter_count == 1971624
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UntrainedModelWarning)
        d = pydnet_engine.infer(photograph("astronaut"), level=2)
    assert d.shape == (512, 512) and np.isfinite(d).all()


def test_info(model):
    i = model.info
    assert (i.num_levels, i.encoder_channels) == (6, (16, 32, 64, 96, 128, 192))
    assert (i.decoder_channels, i.upsampler_channels) == ((96, 64, 32, 8), 8)
    assert (i.padding, i.resize, i.input_size) == ("torch", "half_pixel", (256, 512))
    assert i.tensor_count == 82 and not i.untrained
    assert i.leaky_alpha == pytest.approx(0.2) and i.output_scale == pytest.approx(0.3)
    assert "1971624 parameters" in repr(model)


def test_isa_option(monkeypatch):
    from pydnet_engine._pydnet import lib

    data = model_bytes()
    auto = pydnet_engine.load_bytes(data, isa="auto")
    assert auto.isa in ("avx512", "avx2", "neon", "scalar")
    assert pydnet_engine.load_bytes(data, isa="scalar").isa == "scalar"
    monkeypatch.setenv("PYDNET_ISA", "scalar")
    assert pydnet_engine.load_bytes(data).isa == "scalar"
    monkeypatch.setenv("PYDNET_ISA", "sse9")
    with pytest.raises(InvalidInputError, match="isa"):
        pydnet_engine.load_bytes(data)
    monkeypatch.delenv("PYDNET_ISA")
    for isa in ("avx2", "avx512", "neon"):
        index = ("auto", "scalar", "avx2", "avx512", "neon").index(isa)
        if lib.pyd_isa_supported(index):
            assert pydnet_engine.load_bytes(data, isa=isa).isa == isa
        else:
            with pytest.raises(pydnet_engine.UnsupportedError, match=isa):
                pydnet_engine.load_bytes(data, isa=isa)
    with pytest.raises(InvalidInputError):
        pydnet_engine.load_bytes(data, isa=3)


def test_conv_names_come_from_the_library():
    """Every name the binding accepts for conv= is the library's: the model reports it back."""
    from pydnet_engine.constants import CONVS

    assert CONVS[0] == "auto" and "im2col" in CONVS and "unknown" not in CONVS
    for conv in CONVS:
        assert pydnet_engine.load_bytes(model_bytes(), threads=1, conv=conv).conv == conv


def test_size_limits_are_the_librarys(model):
    """Frames up to the library's frame limit (wider than the network's) are accepted and
    resized; past it, and for network sizes past the network's limit, a clear refusal."""
    from pydnet_engine._pydnet import lib

    frame, network = lib.PYDNET_MAX_FRAME_SIDE, lib.PYDNET_MAX_INPUT_SIDE
    assert frame > network
    wide = np.zeros((2, network + 1000, 3), np.uint8)
    wide[:, ::7] = 255
    assert model.infer(wide, size=(64, 128)).shape == (2, network + 1000)
    assert model.infer(wide.astype(np.float32) / 255, size=(64, 128)).shape == wide.shape[:2]
    for dtype in (np.uint8, np.float32):
        with pytest.raises(InvalidInputError, match=f"at most {frame} a side"):
            model.infer(np.zeros((1, frame + 1, 3), dtype), size=(64, 128))
    too_tall = network + model.info.size_multiple
    with pytest.raises(InvalidInputError, match=f"at most {network}"):
        model.infer(np.zeros((8, 8, 3), np.uint8), size=(too_tall, 64))


def test_profile_rows(model):
    """The per-layer profile lists the pass outside its layers, then every layer in execution
    order with its output shape and its multiply-accumulates, counted here independently from
    the architecture: the output level's last layer, on channel 0 alone (the sigmoid head reads
    nothing else), has an eighth of its layer's."""
    x = random_input(256, 512)
    result = model.profile(x, level=2, repeats=2)
    names = [r["name"] for r in result["layers"]]
    assert names == ["pass", *model.layers(x, level=2), "resize"]
    assert result["layers"][0]["macs"] == 0 and result["layers"][0]["shape"] == (256, 512, 3)
    enc, dec, up = (16, 32, 64, 96, 128, 192), (96, 64, 32, 8), 8
    expected = {}
    cin = 3
    for i, c in enumerate(enc, start=1):
        pixels = (256 >> i) * (512 >> i)
        expected[f"pyramid.conv{i}a"] = pixels * 9 * cin * c
        expected[f"pyramid.conv{i}b"] = pixels * 9 * c * c
        cin = c
    for k in range(6, 1, -1):
        pixels = (256 >> k) * (512 >> k)
        c = enc[k - 1] + (up if k < 6 else 0)
        for j, d in enumerate(dec):
            out = 1 if (k, j) == (2, 3) else d
            expected[f"L{k}.estimator.disp{j + 3}"] = pixels * 9 * c * out
            c = d
        if k > 2:
            expected[f"L{k}.upsampler"] = pixels * 4 * 8 * up
    rows = {r["name"]: r for r in result["layers"]}
    for name, macs in expected.items():
        assert rows[name]["macs"] == macs, name
    assert rows["L2.estimator.disp4"]["shape"] == (64, 128, 64)
    assert rows["L2.estimator.disp6"]["shape"] == (64, 128, 1)
    assert rows["L3.estimator.disp6"]["shape"] == (32, 64, 8)
    assert rows["resize"]["shape"] == (256, 512, 1)
    # The 128x256 decoder runs band-fused (its 96-, 64- and 32-channel maps take 25 MB whole),
    # the 64x128 one (6.3 MB) and every other layer one at a time.
    assert not any(", band " in r["kernel"] for r in result["layers"])
    fused = {r["name"]: r["kernel"] for r in model.profile(x, level=1, repeats=1)["layers"]}
    for name, kernel in fused.items():
        assert (", band " in kernel) == name.startswith("L1.estimator."), (name, kernel)
    assert all(r["mean_ms"] >= 0 for r in result["layers"]) and result["total_ms"] > 0
    with pytest.raises(InvalidInputError):
        model.profile(x, level=2, repeats=0)


def test_frames_in_every_layout(model):
    """uint8 frames go to C as they are: padded rows, BGR order, and frames at or off the network
    size all give what the float path gives."""
    img = photograph("coffee")  # 400x600, resized by C
    want = model.infer(img.astype(np.float32) / 255.0, 2)
    np.testing.assert_allclose(model.infer(img, 2), want, atol=1e-6)
    padded = np.zeros((img.shape[0], img.shape[1] + 5, 3), np.uint8)
    padded[:, : img.shape[1]] = img
    np.testing.assert_array_equal(model.infer(padded[:, : img.shape[1]], 2), model.infer(img, 2))
    bgr = np.ascontiguousarray(img[:, :, ::-1])
    np.testing.assert_array_equal(model.infer(bgr, 2, channels="bgr"), model.infer(img, 2))
    at_size = np.ascontiguousarray(photograph("astronaut")[:256])
    assert at_size.shape == (256, 512, 3)  # read in place by the first layer
    # The first layer normalises as v * (1/255) in float32: the same input, bitwise.
    x = at_size.astype(np.float32) * np.float32(1.0 / 255.0)
    np.testing.assert_array_equal(model.infer(at_size, 1), model.run_network(x, 1))
    np.testing.assert_array_equal(
        model.infer(np.ascontiguousarray(at_size[:, :, ::-1]), 1, channels="bgr"),
        model.run_network(x, 1),
    )


def test_caller_buffer_matches_workspace(model):
    """pydnet_infer_frame_in_buffer, in exactly pydnet_workspace_size bytes at an odd address,
    gives the workspace path's result; one byte less is refused."""
    from pydnet_engine._pydnet import ffi, lib

    img = photograph("coffee")
    for level in (1, 4):
        size = lib.pydnet_workspace_size(model._handle, level, 0, 0)
        assert size > 256 * 512 * 3 * 4
        raw = np.zeros(size + 1, np.uint8)
        buffer = ffi.from_buffer(raw[1:])  # deliberately misaligned
        frame = ffi.new("pydnet_frame *")
        frame.data = ffi.from_buffer(img)
        frame.height, frame.width, frame.format = img.shape[0], img.shape[1], 0
        out = np.empty(img.shape[:2], np.float32)
        err = ffi.new("pydnet_error *")
        outp = ffi.from_buffer("float[]", out, require_writable=True)
        status = lib.pydnet_infer_frame_in_buffer(
            model._handle, buffer, size, frame, 0, 0, level, outp, *img.shape[:2], err
        )
        assert status == lib.PYDNET_OK, ffi.string(err.message)
        np.testing.assert_array_equal(out, model.infer(img, level))
        status = lib.pydnet_infer_frame_in_buffer(
            model._handle, buffer, size - 1, frame, 0, 0, level, outp, *img.shape[:2], err
        )
        assert status == lib.PYDNET_ERROR_INVALID_ARGUMENT
        assert b"pydnet_workspace_size" in ffi.string(err.message)
    assert lib.pydnet_workspace_size(model._handle, 7, 0, 0) == 0
    assert lib.pydnet_workspace_size(model._handle, 1, 100, 64) == 0


# ------------------------------------------------------------------------------------------------
# disparity_to_depth


def test_disparity_to_depth_kitti_numbers() -> None:
    """depth = baseline * focal / (disparity * width): KITTI's rig (0.54 m, 721.5377 px at 1242
    px) at disparity 0.1 of the width is 124.2 px, so 0.54 * 721.5377 / 124.2 = 3.1371 m."""
    d = np.array([[0.1, 0.05], [0.3, 0.0]], dtype=np.float32)
    depth = pydnet_engine.disparity_to_depth(d, 0.54, 721.5377, width=1242)
    assert depth.dtype == np.float32 and depth.shape == d.shape
    assert depth[0, 0] == pytest.approx(3.13711, rel=1e-5)
    assert depth[0, 1] == pytest.approx(2 * 3.13711, rel=1e-5)  # half the disparity, twice as far
    assert depth[1, 0] == pytest.approx(3.13711 / 3, rel=1e-5)
    assert depth[1, 1] == np.inf  # zero disparity: at infinity
    clipped = pydnet_engine.disparity_to_depth(d, 0.54, 721.5377, width=1242, max_depth=80.0)
    assert clipped[1, 1] == 80.0 and clipped[0, 0] == depth[0, 0]


def test_disparity_to_depth_default_width_is_the_maps() -> None:
    d = np.full((4, 10), 0.2, dtype=np.float32)
    assert pydnet_engine.disparity_to_depth(d, 1.0, 10.0)[0, 0] == pytest.approx(10.0 / 2.0)


@pytest.mark.parametrize(
    "args,kwargs,message",
    [
        ((np.zeros((2, 2), np.uint8), 0.5, 700.0), {}, "HxW float array"),
        ((np.zeros((2, 2, 1), np.float32), 0.5, 700.0), {}, "HxW float array"),
        ((np.full((2, 2), -0.1, np.float32), 0.5, 700.0), {}, "non-negative"),
        ((np.full((2, 2), np.nan, np.float32), 0.5, 700.0), {}, "finite"),
        ((np.zeros((2, 2), np.float32), 0.0, 700.0), {}, "baseline must be positive"),
        ((np.zeros((2, 2), np.float32), 0.5, "700"), {}, "focal must be a number"),
        ((np.zeros((2, 2), np.float32), 0.5, 700.0), {"width": 0}, "width must be a positive"),
        ((np.zeros((2, 2), np.float32), 0.5, 700.0), {"max_depth": -1}, "max_depth"),
        ((np.zeros((2, 2), np.float32), 0.5, 700.0), {"max_depth": "80"}, "max_depth"),
        ((np.zeros((2, 2), np.float32), 0.5, 700.0), {"max_depth": True}, "max_depth"),
    ],
)
def test_disparity_to_depth_refuses_bad_input(args, kwargs, message) -> None:
    with pytest.raises(InvalidInputError, match=message):
        pydnet_engine.disparity_to_depth(*args, **kwargs)
