"""The whole network in C against the PyTorch reference (float64), every level, both conventions.

Tolerance: 1e-5 on the disparity, as the foundation issue requires for the im2col path. The C
library accumulates in float32; against float64 its error measured here is about 1e-6.
"""

from __future__ import annotations

import numpy as np
import pytest

import pydnet_engine
from conftest import CONVENTIONS, model_bytes, photograph, random_input

torch = pytest.importorskip("torch")
from pydnet_engine import torch_reference as ref  # noqa: E402

TOLERANCE = 1e-5  # im2col (the foundation issue)
WINOGRAD_TOLERANCE = 1e-4  # against float64, the Winograd issue's bound
LEVELS = range(1, 7)


def runnable_isas() -> list[str]:
    from pydnet_engine._pydnet import lib

    names = ["scalar", "avx2", "avx512", "neon"]
    return [n for i, n in enumerate(names, start=1) if lib.pyd_isa_supported(i)]


ISAS = runnable_isas()


def reference_model(padding: str, resize: str):
    return ref.load_weights_bytes(model_bytes(padding, resize)).double()


def reference_disparity(net, x: np.ndarray, level: int, out_size, resize: str) -> np.ndarray:
    """The torch reference on a prepared HxWx3 float input, resized to out_size."""
    t = torch.from_numpy(x.astype(np.float64)).permute(2, 0, 1)[None]
    with torch.no_grad():
        d = net(t, level=level)
        d = ref.resize_bilinear(d, out_size, resize)
    return d[0, 0].numpy()


@pytest.fixture(scope="module", params=CONVENTIONS, ids=lambda c: f"{c[0]}-{c[1]}")
def pair(request):
    padding, resize = request.param
    model = pydnet_engine.load_bytes(model_bytes(padding, resize), threads=2)
    return model, reference_model(padding, resize), resize


@pytest.mark.parametrize("conv", ["im2col", "winograd", "auto"])
@pytest.mark.parametrize("isa", ISAS)
@pytest.mark.parametrize("size", [(256, 512), (320, 640)])
def test_network_matches_reference(pair, size, isa, conv):
    """Every ISA path this CPU can run (each its own micro-kernels and transforms), with each
    convolution algorithm, against the float64 reference."""
    _, net, resize = pair
    model = pydnet_engine.load_bytes(
        model_bytes(net.descriptor.padding, resize), threads=2, isa=isa, conv=conv
    )
    assert (model.isa, model.conv) == (isa, conv)
    tolerance = TOLERANCE if conv == "im2col" else WINOGRAD_TOLERANCE
    x = random_input(*size, seed=size[0])
    for level in LEVELS:
        got = model.run_network(x, level)
        want = reference_disparity(net, x, level, size, resize)
        assert got.shape == size and got.dtype == np.float32
        err = np.abs(got - want).max()
        assert err <= tolerance, f"level {level}: max abs error {err:.3g}"
        # The comparison means something only if the map is neither flat nor saturated.
        assert want.std() > 1e-3 and 0.0 < want.min() and want.max() < 0.3


@pytest.mark.parametrize("conv", ["im2col", "auto"])
@pytest.mark.parametrize("padding,resize", CONVENTIONS)
def test_large_input_band_fused_matches_reference(padding, resize, conv):
    """At 768x1024 the first encoder level (conv1a's output: 12.6 MB), and the level-1, -2 and -3
    decoders run band-fused, a stride-2 first member among them, which the nominal sizes never
    fuse: against the float64 reference, as every other pass."""
    model = pydnet_engine.load_bytes(model_bytes(padding, resize), threads=2, conv=conv)
    net = reference_model(padding, resize)
    x = random_input(768, 1024, seed=5)
    kernels = {r["name"]: r["kernel"] for r in model.profile(x, level=1, repeats=1)["layers"]}
    fused = {name for name, kernel in kernels.items() if ", band " in kernel}
    assert {"pyramid.conv1a", "pyramid.conv1b"} <= fused
    assert {f"L{k}.estimator.disp{j}" for k in (1, 2, 3) for j in range(3, 7)} <= fused
    tolerance = TOLERANCE if conv == "im2col" else WINOGRAD_TOLERANCE
    for level in (1, 3):
        got = model.run_network(x, level)
        want = reference_disparity(net, x, level, (768, 1024), resize)
        err = np.abs(got - want).max()
        assert err <= tolerance, f"level {level}: max abs error {err:.3g}"
        assert want.std() > 1e-3
    # An 8-bit frame at the network size is read in place by the fused first layer, which
    # normalises as it gathers: the same values as numpy's conversion in prepare().
    frame = (np.random.default_rng(5).random((768, 1024, 3)) * 255).astype(np.uint8)
    np.testing.assert_array_equal(
        model.infer(frame, level=1, size=(768, 1024)),
        model.run_network(model.prepare(frame, size=(768, 1024)), 1),
    )


PHOTO_CASES = [("im2col", None), ("winograd6", None), ("winograd4", None), ("winograd2", None)] + [
    ("winograd", isa)
    for isa in ISAS  # F(6,3) on level 1, F(4,3) below, on each ISA's kernels
]


@pytest.mark.parametrize(
    "conv,isa", PHOTO_CASES, ids=[f"{c}-{i or 'auto'}" for c, i in PHOTO_CASES]
)
@pytest.mark.parametrize("name", ["astronaut", "coffee", "motorcycle_left"])
def test_photograph_resized_by_infer(pair, name, conv, isa):
    """infer() on a real photograph at its own size: the image resized to 256x512 with the model's
    convention, the network, the disparity resized back, all against torch (float64)."""
    _, net, resize = pair
    model = pydnet_engine.load_bytes(
        model_bytes(net.descriptor.padding, resize), conv=conv, isa=isa
    )
    tolerance = TOLERANCE if conv == "im2col" else WINOGRAD_TOLERANCE
    img = photograph(name)
    h, w = img.shape[:2]
    x = torch.from_numpy(img.astype(np.float64) / 255.0).permute(2, 0, 1)[None]
    x = ref.resize_bilinear(x, (256, 512), resize)[0].permute(1, 2, 0).numpy()
    for level in LEVELS:
        got = model.infer(img, level)
        want = reference_disparity(net, x, level, (h, w), resize)
        assert got.shape == (h, w)
        err = np.abs(got - want).max()
        assert err <= tolerance, f"{name} level {level}: max abs error {err:.3g}"


def test_mixed_conventions():
    """Padding and resize are independent descriptor fields."""
    model = pydnet_engine.load_bytes(model_bytes("torch", "tf_legacy"))
    net = reference_model("torch", "tf_legacy")
    x = random_input(128, 256, seed=3)
    for level in (1, 4):
        got = model.run_network(x, level, out_size=(100, 300))
        want = reference_disparity(net, x, level, (100, 300), "tf_legacy")
        assert np.abs(got - want).max() <= TOLERANCE


@pytest.mark.parametrize("padding,resize", CONVENTIONS)
def test_every_layer_matches_reference(padding, resize):
    """Each layer's output (the hook API) against the reference's, at level 2; relative to the
    layer's magnitude since activations grow to ~10."""
    model = pydnet_engine.load_bytes(model_bytes(padding, resize))
    net = reference_model(padding, resize)
    x = random_input(128, 256, seed=5)
    got = model.layers(x, level=2)
    with torch.no_grad():
        want = net.forward_layers(torch.from_numpy(x.astype(np.float64)).permute(2, 0, 1)[None], 2)
    assert list(got) == list(want)
    for name, value in want.items():
        w = value[0].permute(1, 2, 0).numpy()
        assert got[name].shape == w.shape, name
        scale = max(1.0, np.abs(w).max())
        assert np.abs(got[name] - w).max() <= 1e-5 * scale, name


def test_level_runs_only_its_decoders():
    model = pydnet_engine.load_bytes(model_bytes())
    x = random_input(128, 256)
    for level in LEVELS:
        names = list(model.layers(x, level))
        decoders = {int(n[1]) for n in names if ".estimator." in n}
        assert decoders == set(range(level, 7))
        upsamplers = {int(n[1]) for n in names if n.endswith(".upsampler")}
        assert upsamplers == set(range(level + 1, 7))
        assert names[-1] == f"L{level}.disparity"
        assert len([n for n in names if n.startswith("pyramid.")]) == 12


def test_threads_give_identical_results():
    data = model_bytes()
    x = random_input(256, 512, seed=11)
    one = pydnet_engine.load_bytes(data, threads=1)
    two = pydnet_engine.load_bytes(data, threads=2)
    assert one.threads == 1 and two.threads == 2
    for level in (1, 3):
        # Work is split by output pixels, each computed the same way whatever thread runs it.
        np.testing.assert_array_equal(one.run_network(x, level), two.run_network(x, level))


def test_concurrent_calls_on_one_model():
    """Two Python threads on one model (the GIL is released in C): each call gets a workspace."""
    from concurrent.futures import ThreadPoolExecutor

    model = pydnet_engine.load_bytes(model_bytes(), threads=1)
    inputs = [random_input(128, 256, seed=s) for s in range(4)]
    expected = [model.run_network(x, 2) for x in inputs]
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda x: model.run_network(x, 2), inputs * 3))
    for i, r in enumerate(results):
        np.testing.assert_array_equal(r, expected[i % 4])


def test_two_models_side_by_side():
    a = pydnet_engine.load_bytes(model_bytes(seed=1))
    b = pydnet_engine.load_bytes(model_bytes(seed=2))
    x = random_input(128, 256)
    da, db = a.run_network(x), b.run_network(x)
    assert np.abs(da - db).max() > 1e-3
    np.testing.assert_array_equal(a.run_network(x), da)
