"""The peers' model files of tools/bench.py (tools/peers.py): each holds the network's operations
and nothing else, and each peer, set up as the bench sets it up, returns the engine's output.

The operation counts are read from the files with each format's own reader (onnx, ncnn's param
text, the TFLite interpreter) and compared with what the weights file's tensors need at that
level; the outputs are compared with the engine's im2col path (its 1e-5 path) on a photograph at
128 x 256, within 1e-5. A peer whose package is not installed is skipped. No timing here.
"""

from __future__ import annotations

import collections
import importlib.util
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import pydnet_engine
from conftest import PYDNET2, model_bytes, photograph
from pydnet_engine.weights import encode_weights, random_state, read_weights

ROOT = Path(__file__).resolve().parents[1]


def _load_tool(name: str):
    """tools/NAME.py as the module NAME, without putting tools/ on sys.path (its profile.py would
    hide the standard library's)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


peers = _load_tool("peers")  # first: bench imports it
bench = _load_tool("bench")

SIZE = (128, 256)
LEVELS = [1, 3]
TOLERANCE = 1e-5
CONVENTIONS = {"torch": ("torch", "half_pixel"), "tf_same": ("tf_same", "tf_legacy")}


def _need(*modules: str) -> None:
    for name in modules:
        if importlib.util.find_spec(name) is None:
            pytest.skip(f"{name} is not installed")


class _Network:
    """What one level of the weights file needs, counted from its tensor names."""

    def __init__(self, path: str, level: int) -> None:
        desc, tensors = read_weights(path)
        self.desc = desc
        names = [n[: -len(".weight")] for n in dict(tensors) if n.endswith(".weight")]

        def used(name: str) -> bool:
            if name.startswith("pyramid."):
                return True
            k = int(name.split(".")[0][1:])
            return k >= level if ".estimator." in name else k > level

        self.convs = [n for n in names if used(n) and "upsampler" not in n]
        self.stride2 = [n for n in self.convs if n.startswith("pyramid.") and n.endswith("a")]
        self.upsamplers = [n for n in names if used(n) and "upsampler" in n]
        # leaky ReLU after every encoder conv, disp3..disp5 and every upsampler
        self.leaky = len([n for n in self.convs if not n.endswith("disp6")]) + len(self.upsamplers)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_peers")
    images = {name: model_bytes(*convention) for name, convention in CONVENTIONS.items()}
    images["pydnet2"] = encode_weights(random_state(PYDNET2, seed=7), PYDNET2)
    paths = {}
    for name, data in images.items():
        paths[name] = str(root / f"{name}.bin")
        Path(paths[name]).write_bytes(data)
    return paths


@pytest.fixture(scope="module")
def model_file(weights, tmp_path_factory):
    """model_file(fmt, convention, level) -> the files tools/peers.py writes (made once)."""
    made: dict = {}

    def make(fmt: str, convention: str, level: int) -> tuple[str, ...]:
        key = (fmt, convention, level)
        if key not in made:
            directory = tmp_path_factory.mktemp(f"{fmt}_{convention}_{level}")
            made[key] = peers.write_model(fmt, weights[convention], level, SIZE, str(directory))
        return made[key]

    return make


@pytest.fixture(scope="module")
def engine_output(weights):
    """engine_output(convention, level) -> (network input, the engine's im2col disparity)."""
    cache: dict = {}

    def run(convention: str, level: int):
        if (convention, level) not in cache:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
                model = pydnet_engine.load(weights[convention], threads=1, conv="im2col")
            x = model.prepare(photograph("astronaut"), size=SIZE)
            cache[(convention, level)] = x, model.run_network(x, level)
        return cache[(convention, level)]

    return run


# ----------------------------------------------------------------------------- ONNX


@pytest.mark.parametrize("level", LEVELS)
@pytest.mark.parametrize("convention", CONVENTIONS)
def test_onnx_graph_pads_inside_conv(model_file, weights, convention, level):
    _need("onnx")
    import onnx
    from onnx import numpy_helper

    net = _Network(weights[convention], level)
    model = onnx.load(model_file("onnx", convention, level)[0])
    ops = collections.Counter(node.op_type for node in model.graph.node)
    assert "Pad" not in ops
    assert ops["Conv"] == len(net.convs) and ops["ConvTranspose"] == len(net.upsamplers)
    assert ops["LeakyRelu"] == net.leaky and ops["Concat"] == len(net.upsamplers)
    # the head (channel 0, activation, scale) and one Resize: nothing else
    network = {"Conv", "ConvTranspose", "LeakyRelu", "Concat"}
    assert set(ops) == network | {"Slice", "Sigmoid", "Mul", "Resize"}
    assert ops["Resize"] == ops["Mul"] == ops["Slice"] == ops["Sigmoid"] == 1
    assert model.graph.node[-1].op_type == "Resize"
    weights_of = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        attrs = {a.name: list(a.ints) for a in node.attribute}
        assert weights_of[node.input[1]].shape[2:] == (3, 3)
        # ONNX pads: [top, left, bottom, right]; 'SAME' on an even size at stride 2: 0 before
        want = [0, 0, 1, 1] if convention == "tf_same" and attrs["strides"] == [2, 2] else [1] * 4
        assert attrs["pads"] == want, node.name


# ----------------------------------------------------------------------------- ncnn


def _ncnn_layers(param: str) -> list[dict]:
    """The layers of an ncnn .param file: type, bottom and top blob names, params."""
    lines = Path(param).read_text().splitlines()
    assert lines[0].strip() == "7767517"
    layers = []
    for line in lines[2:]:
        fields = line.split()
        kind, n_in, n_out = fields[0], int(fields[2]), int(fields[3])
        bottoms, tops = fields[4 : 4 + n_in], fields[4 + n_in : 4 + n_in + n_out]
        params = dict(f.split("=", 1) for f in fields[4 + n_in + n_out :])
        layers.append({"type": kind, "bottoms": bottoms, "tops": tops, "params": params})
    return layers


@pytest.mark.parametrize("level", LEVELS)
@pytest.mark.parametrize("convention", CONVENTIONS)
def test_ncnn_graph_pads_inside_convolution(model_file, weights, convention, level):
    _need(*peers.NEEDS["ncnn"])
    net = _Network(weights[convention], level)
    layers = _ncnn_layers(model_file("ncnn", convention, level)[0])
    ops = collections.Counter(layer["type"] for layer in layers)
    assert ops["Convolution"] == len(net.convs) and ops["Deconvolution"] == len(net.upsamplers)
    # leaky ReLU is the convolutions' activation (9=2, slope 0.2), never a layer of its own
    assert "ReLU" not in ops and "BinaryOp" in ops and ops["BinaryOp"] == 1  # the head's scale
    leaky = [x for x in layers if x["params"].get("9") == "2"]
    assert len(leaky) == net.leaky
    assert all(x["params"]["-23310"] == "1,0.2" for x in leaky)
    producers = {top: layer for layer in layers for top in layer["tops"]}
    for layer in layers:
        if layer["type"] == "Padding":
            # only the tf_legacy resize pads (edge mode, 1 after), on the head's 1-channel output
            assert convention == "tf_same" and layer["params"]["4"] == "1"
        if layer["type"] not in ("Convolution", "Deconvolution"):
            continue
        assert all(producers.get(b, {}).get("type") != "Padding" for b in layer["bottoms"])
        if layer["type"] == "Convolution":
            p = layer["params"]
            left = int(p.get("4", 0))
            top = int(p.get("14", left))
            right, bottom = int(p.get("15", left)), int(p.get("16", top))
            stride2 = p.get("3") == "2"
            want = (0, 0, 1, 1) if convention == "tf_same" and stride2 else (1, 1, 1, 1)
            assert (top, left, bottom, right) == want
    assert ops["Padding"] == (1 if convention == "tf_same" else 0)


# ----------------------------------------------------------------------------- TFLite


def _tflite_ops(path: str):
    """(interpreter, op details) of a TFLite file, by ai-edge-litert's interpreter or, without
    it, TensorFlow's own (the same runtime)."""
    if importlib.util.find_spec("ai_edge_litert") is not None:
        from ai_edge_litert.interpreter import Interpreter
    else:
        import tensorflow as tf

        Interpreter = tf.lite.Interpreter
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # tf.lite.Interpreter's deprecation
        interpreter = Interpreter(model_path=path, num_threads=1)
    interpreter.allocate_tensors()
    return interpreter, interpreter._get_ops_details()


@pytest.mark.parametrize("level", LEVELS)
@pytest.mark.parametrize("convention", CONVENTIONS)
def test_tflite_file_has_only_the_network(model_file, weights, convention, level):
    _need("tensorflow")
    net = _Network(weights[convention], level)
    interpreter, details = _tflite_ops(model_file("tflite", convention, level)[0])
    ops = collections.Counter(op["op_name"] for op in details)
    assert ops["CONV_2D"] == len(net.convs) and ops["TRANSPOSE_CONV"] == len(net.upsamplers)
    assert ops["LEAKY_RELU"] == net.leaky  # one op each, not MUL + MAXIMUM
    assert ops["CONCATENATION"] == len(net.upsamplers)
    assert ops["MUL"] == ops["LOGISTIC"] == ops["RESIZE_BILINEAR"] == ops["STRIDED_SLICE"] == 1
    allowed = {"CONV_2D", "TRANSPOSE_CONV", "LEAKY_RELU", "CONCATENATION", "MUL", "LOGISTIC"}
    allowed |= {"RESIZE_BILINEAR", "STRIDED_SLICE", "PAD", "DELEGATE"}
    assert set(ops) <= allowed, ops
    # the transposed convolutions carry their bias (no ADD), so each has 4 inputs
    assert all(len(op["inputs"]) == 4 for op in details if op["op_name"] == "TRANSPOSE_CONV")
    # PAD only where CONV_2D cannot pad by itself: torch's 1-before-1-after at stride 2
    consumers = collections.defaultdict(list)
    for op in details:
        for t in op["inputs"]:
            consumers[int(t)].append(op["op_name"])
    pads = [op for op in details if op["op_name"] == "PAD"]
    assert len(pads) == (len(net.stride2) if convention == "torch" else 0)
    for pad in pads:
        assert [c for c in consumers[int(pad["outputs"][0])] if c != "DELEGATE"] == ["CONV_2D"]
    # the default delegate (XNNPACK) takes the whole graph: one node from input to output
    delegates = [op for op in details if op["op_name"] == "DELEGATE"]
    assert len(delegates) == 1
    assert interpreter.get_input_details()[0]["index"] in delegates[0]["inputs"]
    assert interpreter.get_output_details()[0]["index"] in delegates[0]["outputs"]


# ----------------------------------------------------------------------------- outputs


@pytest.mark.parametrize("kind", ["onnxruntime", "openvino", "ncnn", "tflite"])
@pytest.mark.parametrize("level", LEVELS)
@pytest.mark.parametrize("convention", CONVENTIONS)
def test_peer_matches_engine(model_file, engine_output, kind, convention, level):
    """Each peer as the bench sets it up (open_peer) on its file returns the engine's output."""
    _need(*peers.NEEDS[kind])
    x, want = engine_output(convention, level)
    files = model_file(peers.FORMATS[kind], convention, level)
    run, version = peers.open_peer(kind, files, x, 1)
    got = run()
    assert got.shape == want.shape == SIZE
    assert np.abs(got - want).max() <= TOLERANCE, version


# ----------------------------------------------------------------------------- the bench


@pytest.mark.parametrize("fmt", ["onnx", "ncnn", "tflite"])
def test_bench_fairness_check_agrees(model_file, weights, fmt):
    """The bench's own check of each file (peers.expected_ops) passes on the files it writes,
    for both conventions and PyDNet2 (relu head, no scale, 4 levels), so it warns only when a
    file really has other operations."""
    _need(*{"onnx": ["onnx"], "ncnn": peers.NEEDS["ncnn"], "tflite": peers.NEEDS["tflite"]}[fmt])
    for model in [*CONVENTIONS, "pydnet2"]:
        desc, _ = read_weights(weights[model])
        for level in LEVELS if model in CONVENTIONS else [1]:
            got = collections.Counter(peers.model_ops(fmt, model_file(fmt, model, level)))
            assert got == peers.expected_ops(fmt, desc, level), (model, level)


def test_disagreeing_peer_is_flagged(capsys):
    want = np.full(SIZE, 0.1, np.float32)
    outputs = {"engine": {1: want}, "onnxruntime": {1: want + 5e-5}, "ncnn": {1: want + 2e-4}}
    assert bench._report_differences(["engine", "onnxruntime", "ncnn"], outputs, [1]) == 1
    err = capsys.readouterr().err
    assert "ncnn DISAGREES" in err and "onnxruntime" not in err
    outputs["ncnn"] = {1: want + np.float32(np.nan)}
    assert bench._report_differences(["engine", "ncnn"], outputs, [1]) == 1
    assert bench._report_differences(["engine", "onnxruntime"], outputs, [1]) == 0


def test_bench_runs_end_to_end(weights):
    """tools/bench.py end to end (one block, one call) on the peers of the ONNX file, the
    quickest to make (the others' files and runners are tested above): every runtime reports a
    difference from the engine, none is flagged, exit status 0."""
    kinds = ["engine", "engine@1:im2col"] + [
        k for k in ("onnxruntime", "openvino") if all(map(importlib.util.find_spec, peers.NEEDS[k]))
    ]
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "bench.py"), weights["tf_same"], "--size",
         "128x256", "--levels", "2", "--threads", "1", "--blocks", "1", "--calls", "1",
         "--runtimes", *kinds],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert "DISAGREES" not in result.stderr and "!!" not in result.stdout
    differences = result.stdout.split("max abs difference")[1]
    for kind in kinds[1:]:
        assert f"  {kind} " in differences, result.stdout


def test_bench_busy_machine_mode(weights):
    """tools/bench.py --busy: the engine at 1 and 2 threads, idle and beside busy processes: a
    row of times per load, exit status 0."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "bench.py"), weights["torch"], "--size", "128x256",
         "--levels", "3", "--threads", "2", "--busy", "1", "--calls", "1"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    rows = [line.split() for line in result.stdout.splitlines() if line.startswith("    3")]
    loads = [0, 1, os.cpu_count() or 1]
    assert [int(row[1]) for row in rows] == loads, result.stdout
    assert all(float(v) > 0 for row in rows for v in row[2:]), result.stdout


def test_bench_scale_mode(weights):
    """tools/bench.py --scale: the engine at --size and at the larger size, each a worker: the
    two medians of each level, their ratio (the larger over the smaller, so above 1 for four
    times the pixels), exit status 0; --scale with --busy, or equal to --size, is refused."""
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "bench.py"), weights["torch"], "--size", "64x128",
         "--scale", "128x256", "--levels", "1", "2", "--threads", "1", "--blocks", "2",
         "--calls", "1", "--runtimes", "engine"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert "64x128 and 128x256 (4.00x the pixels)" in result.stdout, result.stdout
    rows = [line.split() for line in result.stdout.splitlines() if line[:5].strip().isdigit()]
    assert [int(row[0]) for row in rows] == [1, 2], result.stdout
    for _, small, large, ratio in rows:
        a, b = float(small), float(large)
        assert b > a > 0, result.stdout
        # the medians are printed to 0.01 ms, the ratio is of the unrounded ones
        assert abs(float(ratio) - b / a) <= b / a * (0.006 / a + 0.006 / b) + 0.001, result.stdout
    refused = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "bench.py"), weights["torch"], "--scale",
         "128x256", "--busy", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert refused.returncode == 2 and "--busy and --scale" in refused.stderr
    same = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "bench.py"), weights["torch"], "--size", "64x128",
         "--scale", "64x128"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert same.returncode == 2 and "is --size" in same.stderr


def test_profile_takes_the_algorithm_and_the_plan(weights):
    """tools/profile.py --conv and --plan are load()'s: every conv row names the algorithm asked
    for (stride-2 layers are always im2col), a plan overrides --conv for the layer it names, and a
    bad value is a one-line error with exit status 2."""

    def rows(*options: str) -> dict[str, str]:
        result = subprocess.run(
            [sys.executable, str(ROOT / "tools" / "profile.py"), weights["torch"], "--size",
             "64x128", "--level", "3", "--threads", "1", "--repeats", "1", *options],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr[-2000:]
        table = result.stdout.split("\n")[2:]
        return {r.split()[0]: r.split()[1] for r in table if ".conv" in r or ".estimator." in r}

    def output_level_last(kernels: dict[str, str]) -> str:
        # level 3's disp6: channel 0 alone, by dot products, whatever the algorithm (the head
        # reads nothing else)
        return kernels.pop("L3.estimator.disp6")

    kernels = rows("--conv", "winograd4")
    assert output_level_last(kernels) == "channel"
    assert {k for n, k in kernels.items() if not n.endswith("a")} == {"winograd"}
    assert {k for n, k in kernels.items() if n.startswith("pyramid.") and n.endswith("a")} == {
        "im2col"
    }
    im2col = rows("--conv", "im2col")
    assert output_level_last(im2col) == "channel" and set(im2col.values()) == {"im2col"}
    planned = rows("--conv", "im2col", "--plan", "L3.estimator.disp4=winograd4")
    assert output_level_last(planned) == "channel"
    assert planned.pop("L3.estimator.disp4") == "winograd"
    assert set(planned.values()) == {"im2col"}
    bad = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "profile.py"), weights["torch"], "--conv", "fft"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bad.returncode == 2 and bad.stderr.startswith("error:") and "conv" in bad.stderr
