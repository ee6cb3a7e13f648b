"""TFLite files of mobile PyDNet++, read without an interpreter, converted and run.

TensorFlow 2.22 builds a graph like the authors' (tests/tflite_models.py) and its TFLite converter
writes it in three forms (float32, int8 weights, leaky ReLU as MUL + MAXIMUM); the TFLite
interpreter and TensorFlow's own schema objects are the independent readers the reader is checked
against, and TensorFlow's float graph (with the file's dequantised weights) the reference of the
converted model on the engine. Damaged files must fail with TFLiteImportError only.
"""

from __future__ import annotations

import functools
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import pydnet_engine
import tflite_models as tm
from conftest import photograph, random_input
from pydnet_engine.errors import PyDNetError
from pydnet_engine.importers.tflite import (
    TFLiteImportError,
    convert_tflite,
    lower,
    read_tflite,
    tflite_to_weights,
)

pytest.importorskip("tflite")
pytest.importorskip("ai_edge_litert")

ROOT = Path(__file__).resolve().parents[1]
TOLERANCE = 1e-5  # of the output's largest magnitude


def _scope(op: Any) -> str:
    """The variable scope of a converted convolution, from its output tensor's name
    ('<scope>/BiasAdd;<scope>/Conv2D;...')."""
    return op.name.split("/BiasAdd")[0]


@pytest.fixture(scope="module")
def forms(tflite_forms: Any) -> tuple[dict[str, np.ndarray], dict[str, bytes]]:
    weights, paths = tflite_forms
    return weights, {name: path.read_bytes() for name, path in paths.items()}


@functools.cache
def _small(form: str = "maximum") -> bytes:
    """A small file of the same structure (64x64 input, narrow layers, some kernels still big
    enough for the converter to quantise): quick to read thousands of times."""
    weights = tm.random_weights(1, encoder=(8, 8, 16, 16, 16, 16), decoder=(16, 16, 16, 8))
    return tm.convert(weights, tm.FORMS[form], size=(64, 64))


# ------------------------------------------------------------------------------------------------
# What the converter writes, read by the reader and by the interpreter


@pytest.mark.parametrize("form", list(tm.FORMS))
def test_operators_and_tensors_match_the_interpreter(forms: Any, form: str) -> None:
    data = forms[1][form]
    f = read_tflite(data)
    interp = tm.interpreter(data)
    ops = interp._get_ops_details()
    assert [op.opcode for op in f.operators] == [op["op_name"] for op in ops]
    for op, ref in zip(f.operators, ops):
        assert op.inputs == tuple(ref["inputs"].tolist())
        assert op.outputs == tuple(ref["outputs"].tolist())
    details = interp.get_tensor_details()  # the file's tensors, then the interpreter's scratch
    assert len(details) >= len(f.tensors)
    for t, ref in zip(f.tensors, details):
        assert (t.name, t.shape) == (ref["name"], tuple(ref["shape"].tolist()))
        assert np.dtype(ref["dtype"]).name == t.dtype
        q = ref["quantization_parameters"]
        if t.quantization is None:
            assert len(q["scales"]) == 0
        else:
            np.testing.assert_array_equal(t.quantization.scale, q["scales"])
            np.testing.assert_array_equal(t.quantization.zero_point, q["zero_points"])
            assert t.quantization.dimension == q["quantized_dimension"]
    assert f.version == 3 and f.description == "MLIR Converted."
    assert f.inputs == tuple(d["index"] for d in interp.get_input_details())
    assert f.outputs == tuple(d["index"] for d in interp.get_output_details())

    counts: dict[str, int] = {}
    for op in f.operators:
        counts[op.opcode] = counts.get(op.opcode, 0) + 1
    leaky = {"MUL": 38, "MAXIMUM": 38} if form == "maximum" else {"LEAKY_RELU": 38}
    assert counts == {
        "CONV_2D": 39,
        "TRANSPOSE_CONV": 5,
        "CONCATENATION": 5,
        "STRIDED_SLICE": 3,
        "RESIZE_BILINEAR": 3,
        **leaky,
    }
    kernels = [f.tensors[op.inputs[1]] for op in f.operators if op.opcode == "CONV_2D"]
    quantised = [k for k in kernels if k.dtype == "int8"]
    if tm.FORMS[form].int8:
        # Dynamic-range quantisation: every kernel of 1024 elements or more, per output channel,
        # symmetric; the small ones (conv1a, the heads, the transposed convs) stay float32.
        assert {k.name for k in quantised} == {k.name for k in kernels if np.prod(k.shape) >= 1024}
        for k in quantised:
            q = k.quantization
            assert q.dimension == 0 and q.scale.shape == (k.shape[0],) and not q.zero_point.any()
    else:
        assert not quantised


@pytest.mark.parametrize("form", list(tm.FORMS))
def test_lowered_weights_equal_the_files_bit_for_bit(forms: Any, form: str) -> None:
    weights, files = forms
    data = files[form]
    graph = lower(read_tflite(data))
    kernels = tm.file_kernels(data)  # the interpreter's values, dequantised in numpy
    ops = [op for op in graph.ops if op.kind in ("conv", "deconv")]
    assert len(ops) == len(kernels) == 44
    for op in ops:
        scope = _scope(op)
        if op.kind == "conv":
            ref = kernels[f"{scope}/Conv2D"].transpose(0, 3, 1, 2)  # OHWI -> OIHW
        else:
            ref = kernels[f"{scope}/conv2d_transpose"].transpose(3, 0, 1, 2)  # -> [in, out, h, w]
        np.testing.assert_array_equal(op.weight, ref, strict=True)
        np.testing.assert_array_equal(op.bias, weights[f"{scope}/biases"], strict=True)
        if not tm.FORMS[form].int8:
            original = weights[f"{scope}/weights"]  # TF layouts -> the engine's: (3, 2, 0, 1)
            np.testing.assert_array_equal(op.weight, original.transpose(3, 2, 0, 1))


def _run(graph: Any, x: np.ndarray) -> list[np.ndarray]:
    """The lowered graph executed with torch (an independent implementation of each op)."""
    torch = pytest.importorskip("torch")
    f = torch.nn.functional
    values = {graph.input: torch.from_numpy(x.transpose(2, 0, 1)[None].copy())}
    for op in graph.ops:
        xs = [values[i] for i in op.inputs]
        if op.kind in ("conv", "deconv"):
            weight, bias = torch.from_numpy(op.weight), torch.from_numpy(op.bias)
        if op.kind == "conv":
            t, left, b, r = op.pads
            y = f.conv2d(f.pad(xs[0], (left, r, t, b)), weight, bias, op.strides)
        elif op.kind == "deconv":
            y = f.conv_transpose2d(xs[0], weight, bias, op.strides)
        elif op.kind == "leaky_relu":
            y = f.leaky_relu(xs[0], op.alpha)
        elif op.kind == "mul":
            y = xs[0] * torch.from_numpy(np.asarray(op.scale))
        elif op.kind == "maximum":
            y = torch.maximum(xs[0], xs[1])
        elif op.kind == "concat":
            y = torch.cat(xs, op.axis)
        elif op.kind == "slice":
            index = [slice(None)] * 4
            for axis, picked in op.select.items():
                index[axis] = slice(picked.start, picked.stop, picked.step)
            y = xs[0][tuple(index)]
        else:
            assert (op.kind, op.transform) == ("resize", "asymmetric")
            y = _tf1_resize(xs[0], op.shape[2:])
        assert tuple(y.shape) == op.shape
        values[op.output] = y
    return [values[o][0, 0].numpy() for o in graph.outputs]


def _tf1_resize(x: Any, size: tuple[int, int]) -> Any:
    """TF1 resize_images: src = dst * in / out, rows y0 = floor(src) and min(y0 + 1, in - 1)."""
    torch = pytest.importorskip("torch")
    for axis, out in ((2, size[0]), (3, size[1])):
        n = x.shape[axis]
        src = torch.arange(out, dtype=torch.float32) * np.float32(n / out)
        i0 = src.floor().long()
        i1 = (i0 + 1).clamp(max=n - 1)
        w = (src - i0).reshape([-1 if d == axis else 1 for d in range(4)])
        x = x.index_select(axis, i0) * (1 - w) + x.index_select(axis, i1) * w
    return x


@pytest.mark.parametrize("form", list(tm.FORMS))
def test_lowered_graph_computes_what_tensorflow_does(forms: Any, form: str) -> None:
    """Layouts, pads, crops and operator order of the lowering, checked end to end: the lowered
    graph (run with torch) against TensorFlow's float graph with the file's weights."""
    weights, files = forms
    data = files[form]
    x = random_input(*tm.INPUT_SIZE, seed=3)
    reference = tm.tf_levels(tm.dequantized_weights(data, weights), x, tm.FORMS[form].leaky)
    got = _run(lower(read_tflite(data)), x)
    scale = max(float(np.abs(r).max()) for r in reference)
    for level, (g, r) in enumerate(zip(got, reference), 1):
        assert np.abs(g - r).max() <= TOLERANCE * scale, level


# ------------------------------------------------------------------------------------------------
# Other ways the same graph is written


def test_bias_added_by_a_separate_add_is_folded(forms: Any) -> None:
    data = forms[1]["float32"]
    edited = tm.edit(data, tm.bias_as_add)
    x = random_input(*tm.INPUT_SIZE, seed=4)
    # The interpreter computes the same with the bias as an ADD: the edit is faithful.
    for a, b in zip(tm.interpreter_levels(edited, x), tm.interpreter_levels(data, x)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * np.abs(b).max())
    f = read_tflite(edited)
    assert sum(op.opcode == "ADD" for op in f.operators) == 5
    assert all(len(op.inputs) == 3 for op in f.operators if op.opcode == "TRANSPOSE_CONV")
    desc, tensors, _ = tflite_to_weights(edited)
    desc_original, original, _ = tflite_to_weights(data)
    assert desc == desc_original and list(tensors) == list(original)
    for name in tensors:
        np.testing.assert_array_equal(tensors[name], original[name], strict=True)


def test_float16_weights_behind_dequantize() -> None:
    tf = tm._tf()
    weights = tm.random_weights(2)
    graph, image, outputs = tm.build_graph(weights, (64, 64), "maximum")
    with tf.compat.v1.Session(graph=graph) as session:
        session.run(tf.compat.v1.global_variables_initializer())
        converter = tf.compat.v1.lite.TFLiteConverter.from_session(session, [image], outputs)
        converter.optimizations = [tf.lite.Optimize.DEFAULT]
        converter.target_spec.supported_types = [tf.float16]
        data = bytes(converter.convert())
    f = read_tflite(data)
    assert sum(op.opcode == "DEQUANTIZE" for op in f.operators) == 89  # 88 weights, the 0.2
    ops = [op for op in lower(f).ops if op.kind in ("conv", "deconv")]
    assert len(ops) == 44
    for op in ops:
        scope = _scope(op)
        expected = weights[f"{scope}/weights"].astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(op.weight, expected.transpose(3, 2, 0, 1))
        expected = weights[f"{scope}/biases"].astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(op.bias, expected)
    # The scalar 0.2 of max(x, 0.2 x) is float16 too: the model's slope is what the file holds.
    assert np.float32(tflite_to_weights(data)[0].leaky_alpha) == np.float32(np.float16(0.2))


def _dequantised(model: Any, tensor: Any) -> np.ndarray:
    """numpy's float32(q - zero_point) * scale from TensorFlow's object form of the file."""
    q = tensor.quantization
    values = tm.tensor_values(model, tensor).astype(np.int64)
    shape = [1] * values.ndim
    if len(q.scale) > 1:
        shape[q.quantizedDimension] = -1
    zero = np.asarray(q.zeroPoint, np.int64).reshape(shape)
    return (values - zero).astype(np.float32) * np.asarray(q.scale, np.float32).reshape(shape)


@pytest.mark.parametrize("variant", ["per_tensor", "zero_points"])
def test_dequantisation_is_exact(forms: Any, variant: str) -> None:
    def change(model: Any) -> None:
        for k, t in enumerate(tm.quantised_kernels(model)):
            q = t.quantization
            if variant == "per_tensor":
                q.scale = [float(np.float32(q.scale[0]) * np.float32(1.5))]
                q.zeroPoint = [0]
                q.quantizedDimension = 0
            else:
                q.zeroPoint = [(k + c) % 7 - 3 for c in range(len(q.scale))]

    data = tm.edit(forms[1]["int8"], change)
    from tensorflow.lite.tools import flatbuffer_utils

    model = flatbuffer_utils.convert_bytearray_to_object(bytearray(data))
    tensors = {t.name.decode(): t for t in tm.quantised_kernels(model)}
    checked = 0
    for op in lower(read_tflite(data)).ops:
        name = _scope(op) + "/Conv2D"
        if op.kind == "conv" and name in tensors:
            expected = _dequantised(model, tensors[name]).transpose(0, 3, 1, 2)
            np.testing.assert_array_equal(op.weight, expected, strict=True)
            checked += 1
    assert checked == len(tensors) == 35


@pytest.mark.parametrize("zero", [128, -129, 2**62])
def test_zero_points_outside_the_integer_range_are_refused(forms: Any, zero: int) -> None:
    """An int8 zero point of 2**62 was accepted, giving weights of 1.7e16."""

    def change(model: Any) -> None:
        q = tm.quantised_kernels(model)[0].quantization
        q.zeroPoint = [zero] * len(q.scale)

    exc = _refused(tm.edit(forms[1]["int8"], change))
    assert exc is not None and "zero points outside the int8 range [-128, 127]" in str(exc), exc


@pytest.mark.parametrize("alpha", [float("nan"), -0.2, 1.5])
def test_leaky_relu_slope_outside_0_1_is_refused(alpha: float) -> None:
    """A NaN slope was reported as differing from itself."""

    def change(model: Any) -> None:
        for op in model.subgraphs[0].operators:
            if tm.opcode_name(model, op) == "LEAKY_RELU":
                op.builtinOptions.alpha = alpha

    exc = _refused(tm.edit(_small("float32"), change))
    assert exc is not None and "a leaky ReLU's slope is a number in [0, 1]" in str(exc), exc


# ------------------------------------------------------------------------------------------------
# Refusals


def _refused(data: bytes) -> TFLiteImportError | None:
    """None if the data converts, else the TFLiteImportError; any other exception fails the
    test."""
    try:
        tflite_to_weights(data)
    except TFLiteImportError as exc:
        assert isinstance(exc, PyDNetError) and isinstance(exc, ValueError)
        assert str(exc)
        return exc
    return None


def test_not_a_tflite_file(tmp_path: Any) -> None:
    with pytest.raises(TFLiteImportError, match="not a TFLite file"):
        read_tflite(b"PYDNETWB" + bytes(200))
    with pytest.raises(TFLiteImportError, match="not a TFLite file"):
        read_tflite(b"")
    with pytest.raises(TFLiteImportError, match="cannot read it"):
        read_tflite(tmp_path / "missing.tflite")
    with pytest.raises(TFLiteImportError, match="not a file"):
        read_tflite(tmp_path)


def test_truncated_files_are_refused() -> None:
    data = _small()
    rng = np.random.default_rng(5)
    lengths = sorted({*range(0, 64), *rng.integers(64, len(data), 300).tolist(), len(data) - 1})
    for n in lengths:
        assert _refused(data[:n]) is not None, n


def test_bit_flips_never_escape_the_error_family() -> None:
    data = bytearray(_small())
    rng = np.random.default_rng(6)
    structure = _structure_bytes(bytes(data))
    refused = 0
    for pos in rng.choice(structure, 300):
        flipped = bytearray(data)
        flipped[pos] ^= 1 << int(rng.integers(8))
        refused += _refused(bytes(flipped)) is not None
    assert refused > 60  # most flips in the structure break it; the rest change a value


def test_random_mutations_never_escape_the_error_family() -> None:
    data = _small()
    rng = np.random.default_rng(7)
    structure = _structure_bytes(data)
    for _ in range(300):
        mutated = bytearray(data)
        for pos in rng.choice(structure, int(rng.integers(1, 8))):
            kind = rng.integers(3)
            if kind == 0:
                mutated[pos] = int(rng.integers(256))
            elif kind == 1 and pos + 4 <= len(mutated):
                value = int(rng.choice([0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, len(data)]))
                mutated[pos : pos + 4] = struct.pack("<I", value)
            else:
                mutated[pos] ^= 0xFF
        _refused(bytes(mutated))


def _structure_bytes(data: bytes) -> np.ndarray:
    """The offsets of the file outside its constant data: where damage changes the structure."""
    f = read_tflite(data)
    inside = np.zeros(len(data), bool)
    for t in f.tensors:
        if t.data and len(t.data) >= 64:  # (short ones could match elsewhere)
            start = data.find(t.data)
            inside[start : start + len(t.data)] = True
    return np.flatnonzero(~inside)


def _with_opcode(data: bytes, old: str, new: str, custom: bytes | None = None) -> bytes:
    def change(model: Any) -> None:
        for code in model.operatorCodes:
            if max(code.builtinCode, code.deprecatedBuiltinCode) == tm.builtin(old):
                code.builtinCode = tm.builtin(new)
                code.deprecatedBuiltinCode = min(tm.builtin(new), 127)
                code.customCode = custom

    return tm.edit(data, change)


def test_unknown_operators_are_named() -> None:
    data = _small()
    exc = _refused(_with_opcode(data, "MAXIMUM", "SOFTMAX"))
    assert exc is not None and "operator 2 (SOFTMAX" in str(exc) and "PyD-Net family" in str(exc)
    exc = _refused(_with_opcode(data, "MAXIMUM", "CUSTOM", b"MyMaximum"))
    assert exc is not None and "operator 2 (CUSTOM:MyMaximum" in str(exc)
    # Codes of 127 and above are only in builtin_code (deprecated_builtin_code holds 127).
    exc = _refused(_with_opcode(data, "MAXIMUM", "STABLEHLO_MAXIMUM"))
    assert exc is not None and "operator 2 (STABLEHLO_MAXIMUM" in str(exc)


def test_deprecated_builtin_codes_are_read() -> None:
    """Files from before schema 3a fill only deprecated_builtin_code."""

    def change(model: Any) -> None:
        for code in model.operatorCodes:
            code.builtinCode = 0

    data = _small()
    old = read_tflite(tm.edit(data, change))
    assert [op.opcode for op in old.operators] == [op.opcode for op in read_tflite(data).operators]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: setattr(m, "version", 2), "schema version 2"),
        (lambda m: m.subgraphs.append(m.subgraphs[0]), "2 subgraphs"),
        (lambda m: setattr(m.subgraphs[0].tensors[5], "buffer", 10**6), "buffer 1000000"),
        (lambda m: m.subgraphs[0].operators[0].inputs.__setitem__(0, 9999), "tensor index 9999"),
        (lambda m: setattr(m.subgraphs[0].operators[0], "opcodeIndex", 99), "operator code 99"),
        (lambda m: setattr(m.subgraphs[0].tensors[0], "type", 9), "int8 \\[1, 64, 64, 3\\]"),
    ],
)
def test_inconsistent_files_are_refused(change: Any, message: str) -> None:
    exc = _refused(tm.edit(_small(), change))
    assert exc is not None and __import__("re").search(message, str(exc)), exc


def test_fused_relu6_and_fully_quantised_tensors_are_refused() -> None:
    def relu6(model: Any) -> None:
        model.subgraphs[0].operators[0].builtinOptions.fusedActivationFunction = 3

    exc = _refused(tm.edit(_small(), relu6))
    assert exc is not None and "operator 0 (CONV_2D" in str(exc) and "RELU6" in str(exc)

    def quantised_activation(model: Any) -> None:
        sub = model.subgraphs[0]
        out = sub.operators[0].outputs[0]
        sub.tensors[out].type = 9  # int8

    exc = _refused(tm.edit(_small(), quantised_activation))
    assert exc is not None and "fully quantised" in str(exc)


# ------------------------------------------------------------------------------------------------
# Converted and run on the engine


@pytest.fixture(scope="module")
def converted(forms: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Each form converted to weights.bin with convert_tflite."""
    root = tmp_path_factory.mktemp("tflite-converted")
    out = {}
    for form, data in forms[1].items():
        source = root / f"{form}.tflite"
        source.write_bytes(data)
        summary = convert_tflite(source, root / f"{form}.bin")
        assert summary.descriptor.head == "conv" and summary.descriptor.output_levels == 3
        out[form] = summary.output
    return out


@pytest.mark.parametrize("size", [tm.INPUT_SIZE, (256, 512)], ids=["448x640", "256x512"])
@pytest.mark.parametrize("form", list(tm.FORMS))
def test_engine_matches_tensorflow(forms: Any, converted: Any, form: str, size: Any) -> None:
    """Levels 1-3 at full size against TensorFlow's float graph with the file's (dequantised)
    weights, on a real photograph prepared by the engine (its tf_legacy resize)."""
    weights, files = forms
    model = pydnet_engine.load(converted[form], threads=2)
    info = model.info
    assert (info.head, info.output, info.output_levels) == ("conv", "relative_depth", 3)
    assert info.input_size == tm.INPUT_SIZE and info.padding == "tf_same"
    x = model.prepare(photograph("astronaut"), size=size)
    reference = tm.tf_levels(tm.dequantized_weights(files[form], weights), x, tm.FORMS[form].leaky)
    scale = max(float(np.abs(r).max()) for r in reference)
    for level, r in zip(tm.OUTPUTS, reference):
        got = model.run_network(x, level)
        assert isinstance(got, pydnet_engine.RelativeDepth) and got.shape == r.shape
        error = float(np.abs(got - r).max())
        assert error <= TOLERANCE * scale, (level, error / scale)
    with pytest.raises(pydnet_engine.InvalidInputError, match="level 4 has no output"):
        model.run_network(x, 4)


def test_onnx_export_matches_tensorflow(forms: Any, converted: Any) -> None:
    """The converted file exported to ONNX, one graph per level: ONNX Runtime's full-size
    levels 1-3 against TensorFlow's float graph, as the engine's are."""
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from pydnet_engine.exporters.onnx import export_onnx

    weights, files = forms
    model = pydnet_engine.load(converted["maximum"], threads=2)
    x = model.prepare(photograph("coffee"))
    reference = tm.tf_levels(tm.dequantized_weights(files["maximum"], weights), x, "maximum")
    scale = max(float(np.abs(r).max()) for r in reference)
    image = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
    for level, r in zip(tm.OUTPUTS, reference):
        path = converted["maximum"].with_suffix(f".L{level}.onnx")
        export_onnx(converted["maximum"], path, level=level)
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        got = session.run(None, {"image": image})[0][0, 0]
        error = float(np.abs(got - r).max())
        assert error <= TOLERANCE * scale, (level, error / scale)


def test_tensorflow_checkpoint_of_the_same_graph(forms: Any, converted: Any, tmp_path: Path):
    """The graph saved as a TF1 checkpoint, with the authors' PSD/ scopes: the TensorFlow
    importer finds the conv head at levels 1-3 and writes the very weights.bin the float32
    TFLite file converts to. Without level 2's head it names the missing variables."""
    from pydnet_engine.errors import CheckpointError
    from pydnet_engine.importers.tensorflow import convert_tf_checkpoint

    tf1 = tm._tf().compat.v1
    weights = forms[0]
    graph, _, _ = tm.build_graph(weights, tm.INPUT_SIZE)
    with graph.as_default(), tf1.Session() as session:
        session.run(tf1.global_variables_initializer())
        prefix = tf1.train.Saver().save(session, str(tmp_path / "pydnet_pp"))
        partial = tf1.train.Saver(
            [
                v
                for v in tf1.global_variables()
                if not v.name.startswith("PSD/decoder/L2/estimator/w")
            ]
        ).save(session, str(tmp_path / "partial"))
    summary = convert_tf_checkpoint(prefix, tmp_path / "ckpt.bin", input_size=tm.INPUT_SIZE)
    assert (summary.descriptor.head, summary.descriptor.levels_with_output) == ("conv", 3)
    assert any("mobile PyDNet++" in note for note in summary.notes)
    assert (tmp_path / "ckpt.bin").read_bytes() == converted["float32"].read_bytes()
    with pytest.raises(
        CheckpointError, match="missing variables \\(1\\): PSD/decoder/L2/estimator/weights"
    ):
        convert_tf_checkpoint(partial, tmp_path / "never.bin", input_size=tm.INPUT_SIZE)
    assert not (tmp_path / "never.bin").exists()


def test_interpreter_agrees_with_tensorflow_on_the_float_file(forms: Any) -> None:
    weights, files = forms
    x = random_input(*tm.INPUT_SIZE, seed=5)
    reference = tm.tf_levels(weights, x)
    scale = max(float(np.abs(r).max()) for r in reference)
    for got, r in zip(tm.interpreter_levels(files["float32"], x), reference):
        assert float(np.abs(got - r).max()) <= TOLERANCE * scale


def test_int8_hybrid_kernels_are_far_from_the_float_result(
    forms: Any, converted: Any, record_property: Any
) -> None:
    """The interpreter's hybrid kernels quantise the activations to int8 as well: they differ
    from the float graph (with the same dequantised weights) by far more than the engine, which
    computes in float32. The distance is recorded and printed, not a pass mark."""
    weights, files = forms
    data = files["int8"]
    model = pydnet_engine.load(converted["int8"], threads=2)
    x = model.prepare(photograph("astronaut"))
    reference = tm.tf_levels(tm.dequantized_weights(data, weights), x)
    scale = max(float(np.abs(r).max()) for r in reference)
    hybrid = tm.interpreter_levels(data, x)
    for level, h, r in zip(tm.OUTPUTS, hybrid, reference):
        far = float(np.abs(h - r).max()) / scale
        mean = float(np.abs(h - r).mean()) / scale
        engine = float(np.abs(model.run_network(x, level) - r).max()) / scale
        record_property(f"hybrid_level{level}", f"max {far:.3g}, mean {mean:.3g}")
        print(
            f"level {level}: hybrid int8 vs float: max {far:.3g}, mean {mean:.3g} of the "
            f"largest output; engine {engine:.3g}"
        )
        assert engine <= TOLERANCE < far


def test_convert_tool_reads_tflite(forms: Any, tmp_path: Path) -> None:
    source = tmp_path / "pydnet_pp.tflite"
    source.write_bytes(forms[1]["maximum"])
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "convert.py"), str(source), str(tmp_path / "w.bin")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert (
        "head:               conv" in result.stdout and "output levels:      1..3" in result.stdout
    )
    bad = tmp_path / "bad.tflite"
    bad.write_bytes(forms[1]["maximum"][:5000])
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "convert.py"), str(bad), str(tmp_path / "x.bin")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2 and "malformed TFLite file" in result.stderr
    assert not (tmp_path / "x.bin").exists()


# ------------------------------------------------------------------------------------------------
# Structures the recogniser refuses


def _edited(change: Any) -> bytes:
    return tm.edit(_small("float32"), change)


def _head_ops(model: Any) -> list[Any]:
    """The LEAKY_RELU right after each head convolution (the 8 -> 1 convs)."""
    sub = model.subgraphs[0]
    producers = {int(op.outputs[0]): op for op in sub.operators}
    found = []
    for op in sub.operators:
        if tm.opcode_name(model, op) != "LEAKY_RELU":
            continue
        conv = producers.get(int(op.inputs[0]))
        if conv is not None and int(sub.tensors[int(conv.inputs[1])].shape[0]) == 1:
            found.append(op)
    return found


def test_a_head_slope_other_than_the_network_one_is_refused() -> None:
    def change(model: Any) -> None:
        _head_ops(model)[0].builtinOptions.alpha = 0.1

    exc = _refused(_edited(change))
    assert exc is not None and "differs from the first leaky ReLU" in str(exc), exc


def test_a_head_the_format_lacks_is_refused() -> None:
    def sigmoid(model: Any) -> None:
        for op in _head_ops(model):
            op.opcodeIndex = tm.opcode_index(model, "LOGISTIC")
            op.builtinOptionsType, op.builtinOptions = 0, None

    exc = _refused(_edited(sigmoid))
    assert exc is not None and "expected a leaky ReLU after the head's convolution" in str(exc)

    def second_channel(model: Any) -> None:
        # A head convolution to two channels whose channel 1 is the output.
        sub = model.subgraphs[0]
        for op in sub.operators:
            if tm.opcode_name(model, op) == "STRIDED_SLICE":
                begin, end = (sub.tensors[int(i)] for i in op.inputs[1:3])
                for t, value in ((begin, 1), (end, 2)):
                    values = tm.tensor_values_int(model, t).copy()
                    values[3] = value
                    model.buffers[t.buffer].data = np.frombuffer(values.tobytes(), np.uint8)
        producers = {int(op.outputs[0]): op for op in sub.operators}
        for op in _head_ops(model):
            conv = producers[int(op.inputs[0])]
            kernel, bias = (sub.tensors[int(i)] for i in conv.inputs[1:3])
            for t in (
                kernel,
                bias,
                sub.tensors[int(conv.outputs[0])],
                sub.tensors[int(op.outputs[0])],
            ):
                axis = 0 if t in (kernel, bias) else 3
                shape = list(t.shape)
                shape[axis] = 2
                stored = model.buffers[t.buffer].data
                if stored is not None and len(stored):
                    data = np.frombuffer(bytes(model.buffers[t.buffer].data), np.float32)
                    model.buffers[t.buffer].data = np.frombuffer(
                        np.concatenate([data, data * 2]).tobytes(), np.uint8
                    )
                t.shape = shape

    exc = _refused(_edited(second_channel))
    assert exc is not None and "the head reads channels [1]" in str(exc), exc


def test_swapped_concatenation_and_missing_level_1_are_refused() -> None:
    def swap(model: Any) -> None:
        sub = model.subgraphs[0]
        op = next(o for o in sub.operators if tm.opcode_name(model, o) == "CONCATENATION")
        op.inputs = list(op.inputs[::-1])

    exc = _refused(_edited(swap))
    assert exc is not None and "the order is reversed" in str(exc)

    def drop_level_1(model: Any) -> None:
        sub = model.subgraphs[0]
        sub.outputs = list(sub.outputs[1:])  # the converter writes L1, L2, L3

    exc = _refused(_edited(drop_level_1))
    # Level 1's resize now ends in no output: the recogniser walks to it and stops there.
    assert exc is not None and "expected the graph output after the resize" in str(exc)
