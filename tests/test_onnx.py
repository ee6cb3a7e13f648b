"""ONNX import and export (pydnet_engine.onnx_io, tools/export_onnx.py).

Graphs exported from the torch reference (torch.onnx.export, TorchScript exporter, opset 17) and
graphs written by export_onnx are converted to weights.bin and run by the engine; ONNX Runtime
runs the same graphs. Tolerance: 1e-5 absolute on the disparity (the issue's number), on a real
photograph at 128 x 256 (resized by the engine's own pre-processing).
"""

from __future__ import annotations

import functools
import math
import re
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import pydnet_engine
from conftest import photograph
from pydnet_engine.weights import (
    Descriptor,
    encode_weights,
    random_state,
    read_weights,
    write_weights,
)

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from pydnet_engine.onnx_io import (  # noqa: E402
    OnnxImportError,
    convert_onnx,
    export_onnx,
    onnx_to_weights,
    weights_to_onnx,
)

ROOT = Path(__file__).resolve().parents[1]
TOLERANCE = 1e-5
HEIGHT, WIDTH = 128, 256
SEED = 7  # conftest's seed

# The relu head (PyDNet2) is unbounded. random_state scales disp6 for a sigmoid's logits, which
# gives this head peaks of 1 to 10 image widths on a photograph, where the float32 summation-order
# differences between ONNX Runtime and the engine measured 2e-6 to 5e-6 of the peak (up to 3e-5
# absolute). disp6 is divided by 8 (exactly: a power of two) so that the disparity lies in the
# range of a real one (a fraction of the width; here it peaks near 0.9) and the 1e-5 absolute
# bound means what it means for the sigmoid head, whose output is at most 0.3.
_RELU_DISP6_DIVISOR = 8.0
RELU_SEED = 3

CASES: dict[str, Descriptor] = {
    "torch": Descriptor(
        padding="torch", resize="half_pixel", input_height=HEIGHT, input_width=WIDTH
    ),
    "tf_same": Descriptor(
        padding="tf_same", resize="tf_legacy", input_height=HEIGHT, input_width=WIDTH
    ),
    "relu4": Descriptor(
        num_levels=4,
        encoder_channels=(16, 32, 64, 96),
        padding="tf_same",
        resize="tf_legacy",
        output_scale=1.0,
        head="relu",
        input_height=HEIGHT,
        input_width=WIDTH,
    ),
}


@functools.cache
def state(case: str) -> dict[str, np.ndarray]:
    desc = CASES[case]
    if desc.head == "sigmoid":
        return random_state(desc, seed=SEED)
    tensors = random_state(desc, seed=RELU_SEED)
    for name in tensors:
        if ".disp6." in name:
            tensors[name] = tensors[name] / np.float32(_RELU_DISP6_DIVISOR)
    return tensors


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx")


@pytest.fixture(scope="module")
def weights(workdir: Path):
    """weights(case) -> the path of its weights.bin."""

    def make(case: str) -> Path:
        path = workdir / f"{case}.bin"
        if not path.exists():
            write_weights(path, state(case), CASES[case])
        return path

    return make


@functools.cache
def engine(case: str) -> pydnet_engine.Model:
    desc = CASES[case]
    return pydnet_engine.load_bytes(encode_weights(state(case), desc), threads=2)


@functools.cache
def network_input(case: str) -> np.ndarray:
    """skimage's astronaut at the network size, resized by the engine with the case's resize."""
    return engine(case).prepare(photograph("astronaut"))


def run_ort(model: Any, x: np.ndarray) -> np.ndarray:
    """ONNX Runtime (CPU) on an HxWx3 input; the 2-D disparity."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    options.log_severity_level = 3
    source = str(model) if isinstance(model, (str, Path)) else model.SerializeToString()
    session = ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    chw = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
    out = session.run(None, {name: chw})[0]
    assert out.ndim == 4 and out.shape[:2] == (1, 1)
    return out[0, 0]


def assert_close(got: np.ndarray, want: np.ndarray, what: str) -> None:
    assert got.shape == want.shape, what
    err = float(np.abs(got - want).max())
    assert err <= TOLERANCE, f"{what}: max abs difference {err:.3g}"
    # The comparison means something only if the map is not flat.
    assert want.std() > 1e-3, f"{what}: the disparity map is flat"


# --- torch.onnx.export of the reference --------------------------------------------------------


@pytest.fixture(scope="module")
def torch_export(workdir: Path):
    """torch_export(case, level, full_size) -> the .onnx path of a wrapper returning
    model(x, level), resized to the input size (as infer() gives it) or not."""
    torch = pytest.importorskip("torch")
    from pydnet_engine import torch_reference as ref

    cache: dict[tuple[str, int, bool], Path] = {}

    def make(case: str, level: int, full_size: bool) -> Path:
        key = (case, level, full_size)
        if key in cache:
            return cache[key]
        desc = CASES[case]
        net = ref.PyDNet.from_descriptor(desc)
        net.load_state_dict({k: torch.from_numpy(v) for k, v in state(case).items()})

        class Level(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.net = net

            def forward(self, x: Any) -> Any:
                d = self.net(x, level)
                return ref.resize_bilinear(d, (HEIGHT, WIDTH), desc.resize) if full_size else d

        path = workdir / f"torch-{case}-L{level}-{'full' if full_size else 'own'}.onnx"
        example = torch.zeros(1, 3, HEIGHT, WIDTH)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracing
            torch.onnx.export(
                Level().eval(), (example,), str(path), input_names=["x"], output_names=["d"],
                opset_version=17, dynamo=False,
            )  # fmt: skip
        cache[key] = path
        return path

    return make


@pytest.mark.parametrize("full_size", [True, False], ids=["full", "own-resolution"])
@pytest.mark.parametrize("case", list(CASES))
def test_torch_export_converts(case, full_size, torch_export, workdir):
    """The level-1 graph torch.onnx.export gives for the reference converts to exactly the
    state_dict and descriptor, and the engine matches ONNX Runtime on it."""
    path = torch_export(case, 1, full_size)
    out = workdir / f"from-torch-{case}-{full_size}.bin"
    summary = convert_onnx(path, out)
    desc, tensors = read_weights(out)
    assert desc == CASES[case] == summary.descriptor
    assert list(tensors) == list(state(case))
    for name, array in state(case).items():
        assert tensors[name].dtype == np.float32
        assert np.array_equal(tensors[name], array), name

    x = network_input(case)
    want = run_ort(path, x)
    model = pydnet_engine.load(out, threads=2)
    got = model.run_network(x, 1, out_size=want.shape)
    expected_shape = (HEIGHT, WIDTH) if full_size else (HEIGHT // 2, WIDTH // 2)
    assert want.shape == expected_shape
    assert_close(got, want, f"{case} level 1")
    if full_size:
        assert_close(model.infer(x, 1), want, f"{case} infer() level 1")


def test_torch_export_notes(torch_export):
    _, _, notes = onnx_to_weights(torch_export("tf_same", 1, True))
    text = "\n".join(notes)
    assert "6 levels" in text
    assert "padding tf_same (from the stride-2 convolutions' pads)" in text
    assert "resize tf_legacy" in text and "align_corners" in text
    assert "head sigmoid x 0.3" in text
    assert "input 1x3x128x256" in text and "level 1 resized to 128x256" in text
    _, _, notes = onnx_to_weights(torch_export("relu4", 1, False))
    text = "\n".join(notes)
    assert "head relu x 1" in text and "level 1 at its own resolution 64x128" in text
    assert "no final Resize: resize tf_legacy, the default for tf_same padding" in text


@pytest.mark.parametrize("level", [2, 3])
@pytest.mark.parametrize("case", ["torch", "tf_same", "relu4"])
def test_engine_levels_match_torch_exports(case, level, torch_export):
    """Levels below 1: ONNX Runtime on the torch export of that level (which cannot be
    converted) against the engine running the level-1 conversion's weights."""
    want = run_ort(torch_export(case, level, True), network_input(case))
    got = engine(case).run_network(network_input(case), level)
    assert_close(got, want, f"{case} level {level}")


@pytest.mark.parametrize("level", [2, 3])
def test_level_k_graph_refused(level, torch_export):
    missing = "L1" if level == 2 else "L2..L1"
    with pytest.raises(OnnxImportError) as info:
        onnx_to_weights(torch_export("tf_same", level, True))
    message = str(info.value)
    assert f"disparity of level {level}" in message
    assert f"{missing} are missing" in message
    assert "Export the level-1 output" in message
    assert "(Conv)" in message  # names the node where the graph ends


# --- the tf_legacy resize of torch_reference ---------------------------------------------------


def _legacy_resize_reference(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """TF1's resize_images by its index formula, as the old gather implementation computed it:
    src = dst * (in / out) in x's precision, i0 = floor(src), i1 = min(i0 + 1, in - 1); along x
    first, then y (TF's order)."""

    def axis(out_size: int, in_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dst = np.arange(out_size, dtype=x.dtype)
        src = dst * np.asarray(in_size / out_size, dtype=x.dtype)
        i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
        i1 = np.minimum(i0 + 1, in_size - 1)
        return i0, i1, (src - i0).astype(np.float64)

    y0, y1, wy = axis(out_h, x.shape[2])
    x0, x1, wx = axis(out_w, x.shape[3])
    data = x.astype(np.float64)
    left, right = data[..., x0], data[..., x1]
    columns = left + (right - left) * wx
    top, bottom = columns[..., y0, :], columns[..., y1, :]
    return top + (bottom - top) * wy[:, None]


@pytest.mark.parametrize(
    ("src", "dst"),
    [
        ((7, 7), (3, 3)),
        ((256, 512), (100, 37)),
        ((8, 8), (33, 33)),
        ((4, 8), (128, 256)),
        ((64, 128), (256, 512)),
        ((5, 9), (13, 4)),
        ((33, 8), (8, 33)),
        ((1, 3), (5, 1)),
    ],
)
def test_tf_legacy_resize_is_the_index_formula(src, dst):
    """The Pad(replicate) -> interpolate(align_corners=True) -> crop form of the TF1 resize
    against its index formula, downscales included."""
    torch = pytest.importorskip("torch")
    from pydnet_engine.torch_reference import resize_bilinear

    rng = np.random.default_rng(11)
    x64 = rng.random((2, 3, *src))
    got64 = resize_bilinear(torch.from_numpy(x64), dst, "tf_legacy").numpy()
    np.testing.assert_allclose(got64, _legacy_resize_reference(x64, *dst), rtol=0, atol=1e-12)
    x32 = x64.astype(np.float32)
    got32 = resize_bilinear(torch.from_numpy(x32), dst, "tf_legacy")
    assert got32.dtype == torch.float32 and got32.is_contiguous()
    np.testing.assert_allclose(
        got32.numpy(), _legacy_resize_reference(x32, *dst), rtol=0, atol=1e-6
    )


def test_tf_legacy_resize_exports_as_resize(workdir):
    """torch.onnx.export turns the TF1 resize into Pad(edge) -> Resize -> Slice, not gathers."""
    torch = pytest.importorskip("torch")
    from pydnet_engine.torch_reference import resize_bilinear

    class Resize(torch.nn.Module):
        def forward(self, x: Any) -> Any:
            return resize_bilinear(x, (33, 40), "tf_legacy")

    path = workdir / "resize.onnx"
    x = np.random.default_rng(0).random((1, 2, 8, 10)).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Resize(), (torch.from_numpy(x),), str(path), opset_version=17,
                          dynamo=False)  # fmt: skip
    ops = {node.op_type for node in onnx.load(str(path)).graph.node}
    assert {"Pad", "Resize", "Slice"} <= ops and "Gather" not in ops
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {session.get_inputs()[0].name: x})[0]
    np.testing.assert_allclose(got, _legacy_resize_reference(x, 33, 40), rtol=0, atol=1e-6)


# --- export_onnx and the round trip ------------------------------------------------------------


@pytest.mark.parametrize("full_size", [True, False], ids=["full", "no-resize"])
@pytest.mark.parametrize("case", list(CASES))
def test_export_round_trip(case, full_size, weights, workdir):
    """weights.bin -> export_onnx -> ONNX Runtime matches the engine; -> onnx_to_weights gives
    back the same descriptor and bit-identical tensors (the same weights.bin bytes)."""
    source = weights(case)
    path = workdir / f"export-{case}-{full_size}.onnx"
    summary = export_onnx(source, path, full_size=full_size)
    assert summary.output_shape[2:] == ((HEIGHT, WIDTH) if full_size else (HEIGHT // 2, WIDTH // 2))
    x = network_input(case)
    want = run_ort(path, x)
    got = engine(case).run_network(x, 1, out_size=want.shape)
    assert_close(got, want, f"{case} export level 1")

    desc, tensors, notes = onnx_to_weights(path)
    assert desc == CASES[case]
    assert encode_weights(tensors, desc) == source.read_bytes()
    assert any("pydnet.resize metadata" in n for n in notes) == (not full_size)


@pytest.mark.parametrize("level", [2, 3])
@pytest.mark.parametrize("case", ["torch", "relu4"])
def test_export_other_levels_run(case, level):
    """A level > 1 export runs (and matches the engine) but does not convert back."""
    model = weights_to_onnx(CASES[case], state(case), level=level)
    used = {i.name for i in model.graph.initializer}
    assert "L1.estimator.disp3.weight" not in used  # only the decoders the level needs
    x = network_input(case)
    assert_close(engine(case).run_network(x, level), run_ort(model, x), f"{case} level {level}")
    with pytest.raises(OnnxImportError, match="are missing"):
        onnx_to_weights(model)


def test_export_size_and_metadata():
    desc = Descriptor(
        padding="tf_same", resize="tf_legacy", input_height=256, input_width=512, untrained=True
    )
    tensors = random_state(desc, seed=SEED)
    model = weights_to_onnx(desc, tensors, size=(HEIGHT, WIDTH), opset=13)
    dims = [d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, HEIGHT, WIDTH]
    assert model.opset_import[0].version == 13
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["pydnet.untrained"] == "true" and meta["pydnet.input_size"] == "256x512"
    back, _, _ = onnx_to_weights(model)
    assert back == desc  # the nominal size and the flag come from the metadata
    forced, _, _ = onnx_to_weights(model, input_size=(192, 384), untrained=False)
    assert (forced.input_height, forced.input_width, forced.untrained) == (192, 384, False)
    with pytest.raises(ValueError, match="multiples of 2\\*\\*num_levels = 64"):
        weights_to_onnx(desc, tensors, size=(100, 200))
    with pytest.raises(ValueError, match="level must be between 1 and 6"):
        weights_to_onnx(desc, tensors, level=7)
    with pytest.raises(ValueError, match="opset must be between 13"):
        weights_to_onnx(desc, tensors, opset=9)


def test_import_is_structural():
    """Every node and internal tensor renamed: the same weights come back."""
    model = weights_to_onnx(CASES["tf_same"], state("tf_same"), size=(HEIGHT, WIDTH))
    graph = model.graph
    keep = {graph.input[0].name, graph.output[0].name}
    names = {t.name: f"t{i}" for i, t in enumerate(graph.initializer)}
    for i, node in enumerate(graph.node):
        node.name = f"n{i}"
        for j, name in enumerate(node.output):
            names.setdefault(name, name if name in keep else f"v{i}_{j}")
    for tensor in graph.initializer:
        tensor.name = names[tensor.name]
    for node in graph.node:
        node.input[:] = [names.get(n, n) for n in node.input]
        node.output[:] = [names.get(n, n) for n in node.output]
    shuffled = list(graph.initializer)
    np.random.default_rng(0).shuffle(shuffled)
    del graph.initializer[:]
    graph.initializer.extend(shuffled)
    desc, tensors, _ = onnx_to_weights(model)
    assert desc == CASES["tf_same"]
    assert all(np.array_equal(tensors[n], a) for n, a in state("tf_same").items())


def _set_attribute(node: Any, name: str, value: Any) -> None:
    kept = [a for a in node.attribute if a.name != name]
    del node.attribute[:]
    node.attribute.extend(kept)
    if value is not None:
        node.attribute.append(helper.make_attribute(name, value))


def test_import_accepts_other_pad_forms():
    """The effective pads decide, whatever carries them: auto_pad SAME_UPPER (TensorFlow 'SAME')
    or a Pad node before a Conv without pads. A Conv without a bias gets zeros."""
    model = _exported("tf_same")
    for node in model.graph.node:
        if node.op_type == "Conv":
            _set_attribute(node, "pads", None)
            _set_attribute(node, "auto_pad", "SAME_UPPER")
    desc, tensors, _ = onnx_to_weights(model)
    assert desc == CASES["tf_same"]
    assert all(np.array_equal(tensors[n], a) for n, a in state("tf_same").items())

    model = _exported("torch")
    pads = numpy_helper.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], np.int64), "pads")
    model.graph.initializer.append(pads)
    for index, node in reversed(list(enumerate(model.graph.node))):
        if node.op_type == "Conv":
            _set_attribute(node, "pads", None)
            padded = node.input[0] + ".padded"
            pad = helper.make_node(
                "Pad", [node.input[0], "pads"], [padded], name=node.name + ".pad"
            )
            node.input[0] = padded
            model.graph.node.insert(index, pad)
    conv = _node(model, "L1.estimator.disp4")
    del conv.input[2]
    desc, tensors, notes = onnx_to_weights(model)
    assert desc == CASES["torch"]
    assert not tensors["L1.estimator.disp4.bias"].any()
    assert any("no bias (zeros used) in L1.estimator.disp4" in n for n in notes)


def _replace_head_slice(model: Any, nodes: list[Any], output: str) -> None:
    """Replaces the exporter's Slice of channel 0 by ``nodes``, which write ``output``."""
    index = next(i for i, n in enumerate(model.graph.node) if n.name == "head.slice")
    for node in model.graph.node:
        node.input[:] = [output if n == "head.channel0" else n for n in node.input]
    del model.graph.node[index]
    for offset, node in enumerate(nodes):
        model.graph.node.insert(index + offset, node)


def _int64(model: Any, name: str, values: Any) -> str:
    model.graph.initializer.append(numpy_helper.from_array(np.array(values, np.int64), name))
    return name


@pytest.mark.parametrize("form", ["gather", "gather-scalar", "split", "slice-twice", "scale-first"])
def test_import_accepts_other_channel_selections(form):
    """Channel 0 of disp6 taken by Gather, Split or two Slices rather than one Slice."""
    model = _exported("tf_same")
    d6 = "L1.estimator.disp6.out"
    if form == "gather":
        nodes = [helper.make_node("Gather", [d6, _int64(model, "i", [0])], ["c0"], axis=1)]
    elif form == "gather-scalar":
        nodes = [
            helper.make_node("Gather", [d6, _int64(model, "i", 0)], ["g"], axis=1),
            helper.make_node("Unsqueeze", ["g", _int64(model, "ax", [1])], ["c0"]),
        ]
    elif form == "split":
        split = _int64(model, "split", [1, 7])
        nodes = [helper.make_node("Split", [d6, split], ["c0", "rest"], axis=1)]
    elif form == "scale-first":  # Mul(scale, x) rather than Mul(x, scale)
        mul = _node(model, "head.mul")
        mul.input[:] = list(reversed(mul.input))
        starts, ends = _int64(model, "starts", [0]), _int64(model, "ends", [1])
        nodes = [helper.make_node("Slice", [d6, starts, ends, _int64(model, "axes", [1])], ["c0"])]
    else:  # the authors' x[..., 0:2], then channel 0
        one, two, zero = (
            _int64(model, "one", [1]),
            _int64(model, "two", [2]),
            _int64(model, "z", [0]),
        )
        nodes = [
            helper.make_node("Slice", [d6, zero, two, one], ["c01"]),
            helper.make_node("Slice", ["c01", zero, one, one], ["c0"]),
        ]
    _replace_head_slice(model, nodes, "c0")
    desc, tensors, _ = onnx_to_weights(model)
    assert desc == CASES["tf_same"]
    assert all(np.array_equal(tensors[n], a) for n, a in state("tf_same").items())


def test_refuses_a_head_on_another_channel():
    model = _exported("tf_same")
    one, two = _int64(model, "one", [1]), _int64(model, "two", [2])
    slice_ = helper.make_node("Slice", ["L1.estimator.disp6.out", one, two, one], ["c1"])
    _replace_head_slice(model, [slice_], "c1")
    _refused(model, "node 'head.act' (Sigmoid)", "channels [1]", "channel 0")


def test_export_cli(weights, workdir):
    """tools/export_onnx.py through a subprocess, once."""
    path = workdir / "cli.onnx"
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "export_onnx.py"), str(weights("tf_same")),
         str(path), "--no-resize", "--size", f"{HEIGHT}x{WIDTH}"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"wrote {path}" in result.stdout
    assert f"disparity 1x1x{HEIGHT // 2}x{WIDTH // 2}" in result.stdout
    x = network_input("tf_same")
    want = run_ort(path, x)
    assert_close(engine("tf_same").run_network(x, 1, out_size=want.shape), want, "CLI export")


def test_export_cli_bad_weights(workdir):
    bad = workdir / "not-weights.bin"
    bad.write_bytes(b"this is not a weights file" * 10)
    script = str(ROOT / "tools" / "export_onnx.py")
    result = subprocess.run(
        [sys.executable, script, str(bad), str(workdir / "x.onnx")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    assert "bad magic" in result.stderr and "Traceback" not in result.stderr
    assert not (workdir / "x.onnx").exists()


def test_importing_the_package_imports_neither_onnx_nor_torch():
    code = (
        "import sys, pydnet_engine, pydnet_engine.onnx_io; "
        "print(sorted(m for m in ('onnx', 'torch') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


# --- refusals ----------------------------------------------------------------------------------


def _exported(case: str = "tf_same") -> Any:
    """A fresh (mutable) export of a case at the test size."""
    return weights_to_onnx(CASES[case], state(case))


def _node(model: Any, name: str) -> Any:
    return next(n for n in model.graph.node if n.name == name)


def _insert_after(model: Any, tensor: str, node: Any) -> None:
    """Makes ``node`` (reading ``tensor``, writing ``tensor + '.x'``) the only reader of
    ``tensor``."""
    for other in model.graph.node:
        other.input[:] = [tensor + ".x" if n == tensor else n for n in other.input]
    index = next(i for i, n in enumerate(model.graph.node) if tensor in n.output)
    model.graph.node.insert(index + 1, node)


def _refused(model: Any, *fragments: str) -> str:
    with pytest.raises(OnnxImportError) as info:
        onnx_to_weights(model)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_refuses_a_graph_that_is_not_pydnet():
    weight = numpy_helper.from_array(np.ones((4, 3, 3, 3), np.float32), "w")
    graph = helper.make_graph(
        [
            helper.make_node("Conv", ["x", "w"], ["c"], name="conv", pads=[1, 1, 1, 1]),
            helper.make_node("Relu", ["c"], ["y"], name="relu"),
        ],
        "small",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 64, 64])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 64, 64])],
        initializer=[weight],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    _refused(model, "node 'conv' (Conv)", "expected a 3x3 stride-2 Conv")
    # The same with a stride of 2: the encoder starts, but a Relu is not its LeakyRelu.
    model.graph.node[0].attribute.append(helper.make_attribute("strides", [2, 2]))
    model.graph.output[0].type.tensor_type.shape.dim[2].dim_value = 32
    model.graph.output[0].type.tensor_type.shape.dim[3].dim_value = 32
    _refused(model, "node 'relu' (Relu)", "expected a LeakyRelu after pyramid.conv1a")


def test_refuses_a_small_torch_network(workdir):
    """A classifier-like network that starts like PyD-Net's encoder."""
    torch = pytest.importorskip("torch")
    nn = torch.nn
    small = nn.Sequential(
        nn.Conv2d(3, 8, 3, stride=2, padding=1),
        nn.LeakyReLU(0.2),
        nn.Conv2d(8, 8, 3, padding=1),
        nn.LeakyReLU(0.2),
        nn.AdaptiveAvgPool2d(1),
    )
    path = workdir / "small.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(small.eval(), (torch.zeros(1, 3, 64, 64),), str(path), opset_version=17,
                          dynamo=False)  # fmt: skip
    _refused(onnx.load(str(path)), "(GlobalAveragePool)", "not an operator of a PyD-Net graph")


@pytest.mark.parametrize("op", ["BatchNormalization", "Add"])
def test_refuses_an_inserted_operator(op):
    model = _exported()
    tensor = "pyramid.conv3b.leaky"
    c = CASES["tf_same"].encoder_channels[2]
    if op == "Add":
        model.graph.initializer.append(numpy_helper.from_array(np.float32(1.0), "one"))
        node = helper.make_node("Add", [tensor, "one"], [tensor + ".x"], name="extra")
    else:
        for name, value in (("scale", 1.0), ("shift", 0.0), ("mean", 0.0), ("var", 1.0)):
            array = np.full(c, value, np.float32)
            model.graph.initializer.append(numpy_helper.from_array(array, name))
        node = helper.make_node(
            op, [tensor, "scale", "shift", "mean", "var"], [tensor + ".x"], name="extra"
        )
    _insert_after(model, tensor, node)
    _refused(model, f"node 'extra' ({op})", "not an operator of a PyD-Net graph")


def test_refuses_different_leaky_alphas():
    model = _exported()
    node = _node(model, "L1.estimator.disp4.leaky")
    next(a for a in node.attribute if a.name == "alpha").f = 0.1
    _refused(model, "node 'L1.estimator.disp4.leaky' (LeakyRelu)", "alpha 0.1 differs")


def test_refuses_mixed_padding():
    model = _exported()
    pads = next(a for a in _node(model, "pyramid.conv3a").attribute if a.name == "pads")
    pads.ints[:] = [1, 1, 1, 1]  # torch's padding in a tf_same graph
    _refused(model, "node 'pyramid.conv3a' (Conv)", "torch padding", "uses tf_same")
    pads.ints[:] = [0, 0, 2, 2]  # neither convention
    _refused(model, "node 'pyramid.conv3a' (Conv)", "match neither")


def test_refuses_a_reversed_concat():
    model = _exported()
    concat = _node(model, "L2.concat")
    concat.input[:] = list(reversed(concat.input))
    _refused(model, "node 'L2.concat' (Concat)", "the order is reversed")


def test_refuses_an_extra_branch():
    model = _exported()
    model.graph.node.append(
        helper.make_node("Relu", ["pyramid.conv2b.leaky"], ["dangling"], name="branch")
    )
    _refused(model, "node 'branch' (Relu)", "extra branch")


def test_refuses_a_second_input():
    model = _exported()
    model.graph.input.append(helper.make_tensor_value_info("y", TensorProto.FLOAT, [1]))
    _refused(model, "2 inputs")


def test_refuses_files_that_are_not_onnx(workdir):
    text = workdir / "text.onnx"
    text.write_bytes(b"this is not an ONNX model\n" * 20)
    with pytest.raises(OnnxImportError, match="ONNX model"):
        onnx_to_weights(text)
    data = _exported().SerializeToString()
    for fraction in (0.5, 0.999):
        truncated = workdir / f"truncated-{fraction}.onnx"
        truncated.write_bytes(data[: math.floor(len(data) * fraction)])
        with pytest.raises(OnnxImportError, match=re.escape(str(truncated))):
            onnx_to_weights(truncated)
    with pytest.raises(OnnxImportError, match="no such ONNX file"):
        onnx_to_weights(workdir / "missing.onnx")
    with pytest.raises(OnnxImportError, match="no such ONNX file"):
        convert_onnx(workdir / "missing.onnx", workdir / "never.bin")
    assert not (workdir / "never.bin").exists()
