"""TFLite files without an interpreter: a verified flatbuffer reader and the lowering of its
operators to the engine's layouts.

A .tflite file is a flatbuffer (schema: tensorflow/compiler/mlir/lite/schema/schema.fbs, read
through the accessors the ``tflite`` package generates from it). Those accessors check nothing: a
bad offset reads another part of the file, or wraps around to its end (Python's negative
indices). So every table, vector and string this module reads is verified first, as the C++
flatbuffers Verifier does (bounds, vtable sizes, field sizes, string terminators), with counts
bounded; a failure names where in the file it is. Any accessor error left is converted too: no
exception leaves this module but TFLiteImportError.

Weights are dequantised exactly as TFLite's own kernels do: float32(q - zero_point) * scale, per
tensor or per channel along ``quantized_dimension``; float16 constants (behind DEQUANTIZE) are
widened exactly. Lowering (``lower``) then turns the NHWC graph into the ops of the shared
recogniser (importers/recognise.py), NCHW, with the engine's weight layouts: CONV_2D kernels
OHWI -> OIHW, TRANSPOSE_CONV kernels OHWI -> [in, out, kh, kw]; the recogniser finds the
PyD-Net in them as it does in an ONNX graph.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InvalidInputError, TFLiteImportError, import_optional
from ..weights import Descriptor, check_tensors
from .common import ConversionSummary, one_line, write_converted
from .recognise import Op, OpGraph, Recogniser

__all__ = [
    "Operator",
    "Quantization",
    "TFLiteFile",
    "TFLiteImportError",
    "Tensor",
    "convert_tflite",
    "lower",
    "read_tflite",
    "tflite_to_weights",
]

IDENTIFIER = b"TFL3"
SCHEMA_VERSION = 3
MAX_FILE_SIZE = 2**31 - 1  # flatbuffers' 32-bit offsets
MAX_TENSORS = 1 << 16
MAX_OPERATORS = 1 << 16
MAX_BUFFERS = 1 << 16
MAX_OPERATOR_CODES = 1 << 10
MAX_OPERANDS = 1 << 10  # inputs or outputs of one operator
MAX_RANK = 8
MAX_NAME = 1 << 12


def _tflite() -> Any:
    return import_optional(
        "tflite", "reading .tflite files (the TFLite schema's accessors)", "tflite", "tflite"
    )


# --- verification ------------------------------------------------------------------------------
# The subset of the schema this module reads: for each table, field slot -> (name, kind).
# Scalars are struct codes; "str" a string; ("vec", size) a vector of scalars; ("table", T) and
# ("tables", T) an offset to a table or a vector of them (T None: presence only, never read);
# ("union", slot) the table whose type is the u8 in that slot. Slot n is vtable entry 4 + 2n.
_SCHEMA: dict[str, dict[int, tuple[str, Any]]] = {
    "Model": {
        0: ("version", "I"),
        1: ("operator_codes", ("tables", "OperatorCode")),
        2: ("subgraphs", ("tables", "SubGraph")),
        3: ("description", "str"),
        4: ("buffers", ("tables", "Buffer")),
    },
    "OperatorCode": {
        0: ("deprecated_builtin_code", "b"),
        1: ("custom_code", "str"),
        2: ("version", "i"),
        3: ("builtin_code", "i"),
    },
    "SubGraph": {
        0: ("tensors", ("tables", "Tensor")),
        1: ("inputs", ("vec", 4)),
        2: ("outputs", ("vec", 4)),
        3: ("operators", ("tables", "Operator")),
        4: ("name", "str"),
    },
    "Tensor": {
        0: ("shape", ("vec", 4)),
        1: ("type", "b"),
        2: ("buffer", "I"),
        3: ("name", "str"),
        4: ("quantization", ("table", "QuantizationParameters")),
        5: ("is_variable", "B"),
        6: ("sparsity", ("table", None)),  # refused
    },
    "QuantizationParameters": {
        2: ("scale", ("vec", 4)),
        3: ("zero_point", ("vec", 8)),
        4: ("details_type", "B"),  # custom quantisation, refused
        5: ("details", ("table", None)),
        6: ("quantized_dimension", "i"),
    },
    "Operator": {
        0: ("opcode_index", "I"),
        1: ("inputs", ("vec", 4)),
        2: ("outputs", ("vec", 4)),
        3: ("builtin_options_type", "B"),
        4: ("builtin_options", ("union", 3)),
        5: ("custom_options", ("vec", 1)),
        7: ("mutating_variable_inputs", ("vec", 1)),
        8: ("intermediates", ("vec", 4)),
        11: ("builtin_options_2_type", "B"),
        12: ("builtin_options_2", ("table", None)),
    },
    # Data in the flatbuffer, or at an absolute offset and size (files over 2 GB).
    "Buffer": {0: ("data", ("vec", 1)), 1: ("offset", "Q"), 2: ("size", "Q")},
    "Conv2DOptions": {
        0: ("padding", "b"),
        1: ("stride_w", "i"),
        2: ("stride_h", "i"),
        3: ("fused_activation_function", "b"),
        4: ("dilation_w_factor", "i"),
        5: ("dilation_h_factor", "i"),
    },
    "TransposeConvOptions": {
        0: ("padding", "b"),
        1: ("stride_w", "i"),
        2: ("stride_h", "i"),
        3: ("fused_activation_function", "b"),
    },
    "LeakyReluOptions": {0: ("alpha", "f")},
    "ConcatenationOptions": {0: ("axis", "i"), 1: ("fused_activation_function", "b")},
    "AddOptions": {0: ("fused_activation_function", "b")},
    "MulOptions": {0: ("fused_activation_function", "b")},
    "StridedSliceOptions": {
        0: ("begin_mask", "i"),
        1: ("end_mask", "i"),
        2: ("ellipsis_mask", "i"),
        3: ("new_axis_mask", "i"),
        4: ("shrink_axis_mask", "i"),
        5: ("offset", "B"),
    },
    "ResizeBilinearOptions": {2: ("align_corners", "B"), 3: ("half_pixel_centers", "B")},
}


@dataclass(frozen=True)
class _Op:
    """What this module knows of a builtin operator: its options table (union type and name)."""

    options: str | None
    union: int | None


# The operators a PyD-Net-family graph uses, with their BuiltinOptions union members.
_KNOWN_OPS = {
    "CONV_2D": _Op("Conv2DOptions", 1),
    "TRANSPOSE_CONV": _Op("TransposeConvOptions", 49),
    "LEAKY_RELU": _Op("LeakyReluOptions", 75),
    "CONCATENATION": _Op("ConcatenationOptions", 10),
    "ADD": _Op("AddOptions", 11),
    "MUL": _Op("MulOptions", 21),
    "MAXIMUM": _Op(None, 39),
    "STRIDED_SLICE": _Op("StridedSliceOptions", 32),
    "RESIZE_BILINEAR": _Op("ResizeBilinearOptions", 15),
    "DEQUANTIZE": _Op(None, 38),
    "PAD": _Op(None, 22),
    "RELU": _Op(None, None),
    "LOGISTIC": _Op(None, None),
}
_UNION_TABLES = {op.union: op.options for op in _KNOWN_OPS.values() if op.union is not None}

_SIZES = {"b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "q": 8, "Q": 8}


class _Verifier:
    """Checks that the tables, vectors and strings of _SCHEMA lie inside the buffer. Each table
    is verified once (shared offsets cost nothing more), so the work is bounded by the file."""

    def __init__(self, data: bytes, source: str) -> None:
        self.data = data
        self.size = len(data)
        self.source = source
        self.seen: set[tuple[int, str | None]] = set()

    def fail(self, where: str, what: str) -> TFLiteImportError:
        return TFLiteImportError(
            f"{self.source}: a malformed TFLite file: {where}: {what} (the file is truncated or "
            "corrupt; export it again with TensorFlow's TFLiteConverter)"
        )

    def need(self, pos: int, size: int, where: str) -> None:
        if pos < 0 or size < 0 or pos + size > self.size:
            raise self.fail(where, f"{size} bytes at offset {pos} lie outside the file")

    def scalar(self, code: str, pos: int, where: str) -> Any:
        self.need(pos, _SIZES[code], where)
        return struct.unpack_from("<" + code, self.data, pos)[0]

    def indirect(self, pos: int, where: str) -> int:
        target = pos + self.scalar("I", pos, where)
        self.need(target, 4, where)
        return target

    def vector(self, pos: int, elem: int, where: str, limit: int | None = None) -> tuple[int, int]:
        """(first element, length) of the vector at ``pos`` (the uoffset's target)."""
        length = self.scalar("I", pos, where)
        if limit is not None and length > limit:
            raise TFLiteImportError(
                f"{self.source}: {where}: {length} entries, more than the {limit} this importer "
                "reads (not a PyD-Net-sized graph)"
            )
        self.need(pos + 4, length * elem, f"{where} ({length} entries)")
        return pos + 4, length

    def string(self, pos: int, where: str) -> None:
        start, length = self.vector(pos, 1, where)
        self.need(start + length, 1, f"{where} (its terminator)")

    def table(self, pos: int, name: str | None, where: str) -> None:
        key = (pos, name)
        if key in self.seen:
            return
        self.seen.add(key)
        vtable = pos - self.scalar("i", pos, where)
        vsize = self.scalar("H", vtable, f"{where} (vtable)")
        tsize = self.scalar("H", vtable + 2, f"{where} (vtable)")
        if vsize < 4 or vsize % 2:
            raise self.fail(where, f"a vtable of {vsize} bytes")
        self.need(vtable, vsize, f"{where} (vtable)")
        if tsize < 4:
            raise self.fail(where, f"a table of {tsize} bytes")
        self.need(pos, tsize, where)
        if name is None:
            return
        fields = _SCHEMA[name]
        for slot, (field_name, kind) in fields.items():
            voff = 4 + 2 * slot
            if voff + 2 > vsize:
                continue
            offset = self.scalar("H", vtable + voff, f"{where} (vtable)")
            if offset == 0:
                continue
            at = f"{where}, its {field_name}"
            size = _SIZES[kind] if isinstance(kind, str) and kind in _SIZES else 4
            if offset + size > tsize:
                raise self.fail(at, f"field offset {offset} past the table's {tsize} bytes")
            fpos = pos + offset
            if isinstance(kind, str) and kind in _SIZES:
                continue
            target = self.indirect(fpos, at)
            if kind == "str":
                self.string(target, at)
            elif kind[0] == "vec":
                self.vector(target, kind[1], at)
            elif kind[0] == "table":
                self.table(target, kind[1], at)
            elif kind[0] == "tables":
                limit = {
                    "Tensor": MAX_TENSORS,
                    "Operator": MAX_OPERATORS,
                    "Buffer": MAX_BUFFERS,
                    "OperatorCode": MAX_OPERATOR_CODES,
                    "SubGraph": 16,
                }[kind[1]]
                start, length = self.vector(target, 4, at, limit)
                for i in range(length):
                    element = self.indirect(start + 4 * i, f"{at}[{i}]")
                    self.table(element, kind[1], f"{where} > {kind[1]} {i}")
            else:  # union: its type is a u8 in another slot
                type_slot = 4 + 2 * kind[1]
                union_type = 0
                if type_slot + 2 <= vsize:
                    type_off = self.scalar("H", vtable + type_slot, f"{where} (vtable)")
                    if type_off:
                        union_type = self.scalar("B", pos + type_off, at)
                self.table(target, _UNION_TABLES.get(union_type), at)


# --- the file ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Quantization:
    """Affine quantisation: real = scale * (q - zero_point), per tensor (one scale) or per slice
    along ``dimension``."""

    scale: np.ndarray  # float32
    zero_point: np.ndarray  # int64, as many as scale
    dimension: int


@dataclass(frozen=True)
class Tensor:
    index: int
    name: str
    shape: tuple[int, ...]
    dtype: str  # the TensorType name in lower case: "float32", "int8", ...
    buffer: int
    data: bytes | None  # a constant's bytes (little-endian), None for an activation
    quantization: Quantization | None
    variable: bool

    def describe(self) -> str:
        name = self.name if len(self.name) <= 120 else self.name[:117] + "..."
        return f"tensor {self.index} {name!r}"


@dataclass(frozen=True)
class Operator:
    index: int
    opcode: str  # the builtin operator's name, or "CUSTOM:<custom code>"
    version: int
    inputs: tuple[int, ...]  # tensor indices; -1 for an omitted optional input
    outputs: tuple[int, ...]
    options: dict[str, Any] = field(default_factory=dict)
    output_name: str = ""

    def describe(self) -> str:
        name = self.output_name if len(self.output_name) <= 120 else self.output_name[:117] + "..."
        return f"operator {self.index} ({self.opcode}{f', output {name!r}' if name else ''})"


# numpy dtypes of the tensor types a constant may have here (little-endian).
_NUMPY = {
    "float32": "<f4",
    "float16": "<f2",
    "float64": "<f8",
    "int8": "i1",
    "uint8": "u1",
    "int16": "<i2",
    "int32": "<i4",
    "int64": "<i8",
    "bool": "?",
}


@dataclass(frozen=True)
class TFLiteFile:
    """The one subgraph of a .tflite file: its tensors, operators (in execution order), inputs
    and outputs. ``source`` names the file in messages."""

    source: str
    version: int
    description: str
    tensors: tuple[Tensor, ...]
    operators: tuple[Operator, ...]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]

    def raw(self, index: int, user: Operator) -> np.ndarray:
        """The constant tensor ``index`` as stored (quantised values stay integers)."""
        tensor = self.tensors[index]
        if tensor.data is None:
            raise TFLiteImportError(
                f"{self.source}: {user.describe()}: its input {tensor.describe()} is computed "
                "at run time; it must be a constant"
            )
        dtype = _NUMPY.get(tensor.dtype)
        if dtype is None:
            raise TFLiteImportError(
                f"{self.source}: {tensor.describe()}: a {tensor.dtype} constant, read by "
                f"{user.describe()}; constants here are float or integer"
            )
        count = math.prod(tensor.shape)
        itemsize = np.dtype(dtype).itemsize
        if count * itemsize != len(tensor.data):
            raise TFLiteImportError(
                f"{self.source}: {tensor.describe()}: shape {list(tensor.shape)} of "
                f"{tensor.dtype} needs {count * itemsize} bytes, its buffer {tensor.buffer} "
                f"holds {len(tensor.data)}"
            )
        return np.frombuffer(tensor.data, dtype).reshape(tensor.shape)

    def constant(self, index: int, user: Operator) -> np.ndarray:
        """The constant tensor ``index`` as float32 (quantised integers dequantised exactly, the
        way TFLite's kernels do: float32(q - zero_point) * scale) or as int64 for an integer
        tensor without quantisation."""
        tensor = self.tensors[index]
        value = self.raw(index, user)
        q = tensor.quantization
        if tensor.dtype in ("int8", "uint8", "int16", "int32") and q is not None:
            return self._dequantize(tensor, value, q, user)
        if tensor.dtype in ("float16", "float32"):
            if q is not None:
                raise TFLiteImportError(
                    f"{self.source}: {tensor.describe()}: a {tensor.dtype} tensor with "
                    "quantisation parameters"
                )
            return value.astype(np.float32)
        if tensor.dtype == "float64":
            raise TFLiteImportError(
                f"{self.source}: {tensor.describe()}: a float64 constant, read by "
                f"{user.describe()}; TFLite models hold float32 (convert in float32)"
            )
        return value.astype(np.int64)

    def _dequantize(
        self, tensor: Tensor, value: np.ndarray, q: Quantization, user: Operator
    ) -> np.ndarray:
        where = f"{self.source}: {tensor.describe()} (read by {user.describe()})"
        n = q.scale.size
        if q.zero_point.size not in (0, n):
            raise TFLiteImportError(
                f"{where}: {n} scales but {q.zero_point.size} zero points; they come in pairs"
            )
        if not np.all(np.isfinite(q.scale)) or np.any(q.scale <= 0):
            raise TFLiteImportError(
                f"{where}: quantisation scales must be positive and finite, got "
                f"{q.scale[:4].tolist()}"
            )
        zero = q.zero_point if q.zero_point.size else np.zeros(n, np.int64)
        info = np.iinfo(value.dtype)
        if zero.size and (zero.min() < info.min or zero.max() > info.max):
            raise TFLiteImportError(
                f"{where}: zero points outside the {value.dtype} range [{info.min}, {info.max}] "
                f"(e.g. {int(zero[(zero < info.min) | (zero > info.max)][0])}); the file is damaged"
            )
        shape = [1] * value.ndim
        if n > 1:
            if not 0 <= q.dimension < value.ndim or value.shape[q.dimension] != n:
                raise TFLiteImportError(
                    f"{where}: {n} per-channel scales along dimension {q.dimension} of a tensor "
                    f"of shape {list(value.shape)}"
                )
            shape[q.dimension] = n
        # float32(q - z) is exact for these integer widths; one float32 product, as in TFLite.
        shifted = (value.astype(np.int64) - zero.reshape(shape)).astype(np.float32)
        with np.errstate(over="ignore"):  # an infinite weight is refused, by name, later
            return shifted * q.scale.reshape(shape)


def _enum_names(enum_class: type) -> dict[int, str]:
    return {
        v: k for k, v in vars(enum_class).items() if not k.startswith("_") and isinstance(v, int)
    }


def _read(data: bytes, source: str) -> TFLiteFile:
    tfl = _tflite()
    op_names = _enum_names(tfl.BuiltinOperator)
    type_names = {k: v.lower() for k, v in _enum_names(tfl.TensorType).items()}
    model = tfl.Model.GetRootAs(data, 0)
    if model.SubgraphsLength() != 1:
        raise TFLiteImportError(
            f"{source}: {model.SubgraphsLength()} subgraphs; a PyD-Net model has one (control "
            "flow and signatures with several subgraphs are not supported)"
        )
    schema = model.Version()
    if schema != SCHEMA_VERSION:
        raise TFLiteImportError(
            f"{source}: TFLite schema version {schema}; this importer reads version "
            f"{SCHEMA_VERSION} (every converter since TensorFlow 1.14 writes it)"
        )
    description = (model.Description() or b"").decode("utf-8", "replace")[:MAX_NAME]
    opcodes = []
    for i in range(model.OperatorCodesLength()):
        code = model.OperatorCodes(i)
        # The schema's rule: the builtin code is the larger of the two fields (codes >= 127 are
        # only in builtin_code, older files only fill deprecated_builtin_code).
        builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
        name = op_names.get(builtin, f"BUILTIN_{builtin}")
        if name == "CUSTOM":
            custom = (code.CustomCode() or b"").decode("utf-8", "replace")[:MAX_NAME]
            name = f"CUSTOM:{custom}"
        opcodes.append((name, code.Version()))

    buffers = model.BuffersLength()
    sub = model.Subgraphs(0)
    tensors = []
    for i in range(sub.TensorsLength()):
        t = sub.Tensors(i)
        name = (t.Name() or b"").decode("utf-8", "replace")[:MAX_NAME]
        where = f"{source}: tensor {i} {name[:120]!r}"
        if t.ShapeLength() > MAX_RANK:
            raise TFLiteImportError(f"{where}: rank {t.ShapeLength()}, at most {MAX_RANK} here")
        shape = tuple(int(d) for d in t.ShapeAsNumpy()) if t.ShapeLength() else ()
        if any(d < 0 for d in shape):
            raise TFLiteImportError(f"{where}: shape {list(shape)} has a negative dimension")
        if t.Sparsity() is not None:
            raise TFLiteImportError(f"{where}: a sparse tensor; PyD-Net models are dense")
        dtype = type_names.get(t.Type(), f"type {t.Type()}")
        buffer = t.Buffer()
        if buffer >= buffers:
            raise TFLiteImportError(f"{where}: buffer {buffer}, but the file has {buffers} buffers")
        tensors.append(
            Tensor(
                index=i,
                name=name,
                shape=shape,
                dtype=dtype,
                buffer=buffer,
                data=_buffer_data(model, buffer, data, where),
                quantization=_quantization(t.Quantization(), where),
                variable=bool(t.IsVariable()),
            )
        )
    count = len(tensors)

    def indices(vector: np.ndarray, where: str, optional: bool = False) -> tuple[int, ...]:
        if vector.size > MAX_OPERANDS:
            raise TFLiteImportError(f"{where}: {vector.size} operands, at most {MAX_OPERANDS}")
        lowest = -1 if optional else 0
        for j in vector.tolist():
            if not lowest <= j < count:
                raise TFLiteImportError(
                    f"{where}: tensor index {j}; the subgraph has {count} tensors"
                )
        return tuple(int(j) for j in vector.tolist())

    def as_numpy(obj: Any, what: str) -> np.ndarray:
        if getattr(obj, f"{what}Length")() == 0:
            return np.zeros(0, np.int32)
        return getattr(obj, f"{what}AsNumpy")()

    operators = []
    for i in range(sub.OperatorsLength()):
        op = sub.Operators(i)
        index = op.OpcodeIndex()
        if index >= len(opcodes):
            raise TFLiteImportError(
                f"{source}: operator {i}: operator code {index}, but the file has {len(opcodes)}"
            )
        name, version = opcodes[index]
        where = f"{source}: operator {i} ({name})"
        inputs = indices(as_numpy(op, "Inputs"), f"{where} inputs", optional=True)
        outputs = indices(as_numpy(op, "Outputs"), f"{where} outputs")
        out_name = tensors[outputs[0]].name if outputs else ""
        operator = Operator(i, name, version, inputs, outputs, {}, out_name)
        operators.append(replace(operator, options=_options(tfl, op, operator, source)))
    return TFLiteFile(
        source=source,
        version=schema,
        description=description,
        tensors=tuple(tensors),
        operators=tuple(operators),
        inputs=indices(as_numpy(sub, "Inputs"), f"{source}: the subgraph's inputs"),
        outputs=indices(as_numpy(sub, "Outputs"), f"{source}: the subgraph's outputs"),
    )


def _buffer_data(model: Any, index: int, data: bytes, where: str) -> bytes | None:
    """The bytes of buffer ``index`` (None when empty: an activation), inside the flatbuffer or,
    for files over 2 GB, at the absolute ``offset`` the buffer gives."""
    buffer = model.Buffers(index)
    if buffer.DataLength():
        return buffer.DataAsNumpy().tobytes()
    offset, size = buffer.Offset(), buffer.Size()
    if offset <= 1 or size == 0:  # 1 is the converter's placeholder for "no data"
        return None
    if offset + size > len(data):
        raise TFLiteImportError(
            f"{where}: buffer {index} holds {size} bytes at offset {offset}, past the end of "
            f"the file ({len(data)} bytes)"
        )
    return data[offset : offset + size]


def _quantization(q: Any, where: str) -> Quantization | None:
    if q is None or q.ScaleLength() == 0:
        return None
    if q.DetailsType() != 0 or q.Details() is not None:
        raise TFLiteImportError(f"{where}: custom quantisation; only affine scales are supported")
    scale = np.array(q.ScaleAsNumpy(), np.float32)
    zero = np.array(q.ZeroPointAsNumpy(), np.int64) if q.ZeroPointLength() else np.zeros(0)
    return Quantization(scale, zero.astype(np.int64), int(q.QuantizedDimension()))


_PADDINGS = {0: "SAME", 1: "VALID"}
_ACTIVATIONS = {0: "NONE", 1: "RELU", 2: "RELU_N1_TO_1", 3: "RELU6", 4: "TANH", 5: "SIGN_BIT"}


def _options(tfl: Any, op: Any, operator: Operator, source: str) -> dict[str, Any]:
    """The builtin options of a known operator, as plain values (None if it has none)."""
    known = _KNOWN_OPS.get(operator.opcode)
    if known is None:
        return {}
    where = f"{source}: {operator.describe()}"
    if op.CustomOptionsLength() or op.BuiltinOptions2Type():
        raise TFLiteImportError(f"{where}: options this builtin operator does not have")
    union = op.BuiltinOptionsType()
    if known.options is None:
        if union not in (0, known.union):
            raise TFLiteImportError(f"{where}: options of another operator (union type {union})")
        return {}
    if union != known.union:
        raise TFLiteImportError(
            f"{where}: its options are missing or of another operator (union type {union}, "
            f"expected {known.union}, {known.options})"
        )
    table = op.BuiltinOptions()
    opts = getattr(tfl, known.options)()
    opts.Init(table.Bytes, table.Pos)

    def activation() -> str:
        code = opts.FusedActivationFunction()
        return _ACTIVATIONS.get(code, f"activation {code}")

    if known.options in ("Conv2DOptions", "TransposeConvOptions"):
        values = {
            "padding": _PADDINGS.get(opts.Padding(), f"padding {opts.Padding()}"),
            "strides": (opts.StrideH(), opts.StrideW()),
            "activation": activation(),
        }
        if known.options == "Conv2DOptions":
            values["dilations"] = (opts.DilationHFactor(), opts.DilationWFactor())
        return values
    if known.options == "LeakyReluOptions":
        return {"alpha": float(opts.Alpha())}
    if known.options == "ConcatenationOptions":
        return {"axis": opts.Axis(), "activation": activation()}
    if known.options in ("AddOptions", "MulOptions"):
        return {"activation": activation()}
    if known.options == "StridedSliceOptions":
        return {
            "begin_mask": opts.BeginMask(),
            "end_mask": opts.EndMask(),
            "ellipsis_mask": opts.EllipsisMask(),
            "new_axis_mask": opts.NewAxisMask(),
            "shrink_axis_mask": opts.ShrinkAxisMask(),
            "offset": bool(opts.Offset()),
        }
    return {  # ResizeBilinearOptions
        "align_corners": bool(opts.AlignCorners()),
        "half_pixel_centers": bool(opts.HalfPixelCenters()),
    }


def read_tflite(source: str | os.PathLike[str] | bytes, name: str | None = None) -> TFLiteFile:
    """Reads a .tflite file (a path, or its bytes) after verifying its flatbuffer. Raises
    TFLiteImportError for anything that is not a readable TFLite model, naming where."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        where = name or "the TFLite data"
    else:
        path = Path(source)
        where = name or str(path)
        try:
            size = path.stat().st_size
            if not path.is_file():
                raise TFLiteImportError(f"{where}: not a file; pass the .tflite file itself")
            if size > MAX_FILE_SIZE:
                raise TFLiteImportError(
                    f"{where}: {size} bytes, more than a TFLite flatbuffer can address"
                )
            data = path.read_bytes()
        except OSError as exc:
            raise TFLiteImportError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    if len(data) > MAX_FILE_SIZE:
        raise TFLiteImportError(f"{where}: {len(data)} bytes, more than a TFLite file can hold")
    if len(data) < 8 or data[4:8] != IDENTIFIER:
        found = data[4:8] if len(data) >= 8 else b""
        raise TFLiteImportError(
            f"{where}: not a TFLite file (its bytes 4-7 are {found!r}, a .tflite flatbuffer "
            f"has {IDENTIFIER!r})"
        )
    verifier = _Verifier(data, where)
    root = verifier.indirect(0, "the root table offset")
    verifier.table(root, "Model", "the model")
    _tflite()  # here: a missing tflite package is that, not a malformed file
    try:
        return _read(data, where)
    except TFLiteImportError:
        raise
    except Exception as exc:  # a backstop: the verified accessors should not raise
        raise TFLiteImportError(
            f"{where}: a malformed TFLite file ({type(exc).__name__}: {exc})"
        ) from None


# --- lowering to the recogniser's ops ----------------------------------------------------------


def _nchw(shape: tuple[int, ...]) -> tuple[int, ...]:
    return (shape[0], shape[3], shape[1], shape[2]) if len(shape) == 4 else shape


_NCHW_AXIS = (0, 2, 3, 1)  # an NHWC axis -> the NCHW one


def _same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow 'SAME': out = ceil(in / s); pad_total = max((out - 1) s + k - in, 0),
    floor(pad_total / 2) before."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _broadcast_nchw(value: np.ndarray) -> np.ndarray:
    """A constant broadcast against an NHWC tensor, as the same broadcast against NCHW: one
    value stays a scalar, one per channel a vector (C,), as the recogniser takes them."""
    if value.size == 1:
        return value.reshape(())
    if value.ndim == 1 or all(d == 1 for d in value.shape[:-1]):
        return value.reshape(-1)
    padded = value.reshape((1,) * (4 - value.ndim) + value.shape) if value.ndim < 4 else value
    return padded.transpose(0, 3, 1, 2)


class _Lowering:
    """The recogniser's ops (importers/recognise.py) of a TFLite subgraph: NCHW shapes, the
    engine's weight layouts, explicit pads. Fusing max(x, alpha x) into a leaky ReLU and an ADD
    of a per-channel constant into the bias is the recogniser's, as for every format."""

    def __init__(self, f: TFLiteFile) -> None:
        self.f = f
        self.ops: list[Op] = []
        self.computed: set[int] = set()  # tensors an op (or the input) has written
        self.alias: dict[int, int] = {}  # a DEQUANTIZE's output -> its constant input

    def err(self, op: Operator, message: str) -> TFLiteImportError:
        return TFLiteImportError(f"{self.f.source}: {op.describe()}: {message}")

    def name(self, index: int) -> str:
        return f"{index}:{self.f.tensors[index].name}"

    def is_const(self, index: int) -> bool:
        return self.f.tensors[self.alias.get(index, index)].data is not None

    def const(self, op: Operator, position: int, what: str, kind: str = "float") -> np.ndarray:
        if position >= len(op.inputs) or op.inputs[position] < 0:
            raise self.err(op, f"its {what} (input {position}) is missing")
        index = op.inputs[position]
        if not self.is_const(index):
            raise self.err(
                op,
                f"its {what} ({self.f.tensors[index].describe()}) is computed at run time; it "
                "must be a constant",
            )
        value = self.f.constant(self.alias.get(index, index), op)
        if kind == "float" and value.dtype != np.float32:
            raise self.err(op, f"its {what} is an integer tensor, expected float values")
        if kind == "int" and (value.dtype != np.int64 or self.f.tensors[index].quantization):
            raise self.err(op, f"its {what} must be an integer tensor")
        if kind == "float" and not np.all(np.isfinite(value)):
            raise self.err(op, f"its {what} ({self.f.tensors[index].describe()}) is not finite")
        return value

    def optional_const(self, op: Operator, position: int, what: str) -> np.ndarray | None:
        if position >= len(op.inputs) or op.inputs[position] < 0:
            return None
        return self.const(op, position, what)

    def data(self, op: Operator, position: int) -> int:
        """The computed float32 tensor that ``op`` reads at ``position``."""
        if position >= len(op.inputs) or op.inputs[position] < 0:
            raise self.err(op, f"input {position} is missing")
        index = op.inputs[position]
        tensor = self.f.tensors[index]
        if self.is_const(index):
            raise self.err(op, f"input {position} ({tensor.describe()}) is a constant")
        if index not in self.computed:
            raise self.err(op, f"reads {tensor.describe()} before any operator computes it")
        self.check_float(op, index)
        return index

    def check_float(self, op: Operator, index: int) -> None:
        t = self.f.tensors[index]
        if t.dtype != "float32" or t.quantization is not None:
            raise self.err(
                op,
                f"{t.describe()} is {t.dtype}{' quantised' if t.quantization else ''}; the "
                "engine computes in float32 (a fully quantised model cannot be converted, only "
                "float or weight-quantised ones)",
            )

    def shape4(self, op: Operator, index: int) -> tuple[int, ...]:
        shape = self.f.tensors[index].shape
        if len(shape) != 4:
            raise self.err(
                op, f"{self.f.tensors[index].describe()} has shape {list(shape)}, expected NHWC"
            )
        return shape

    def emit(
        self,
        op: Operator,
        kind: str,
        inputs: Sequence[int],
        expected: Sequence[int] | None = None,
        output: str | None = None,
        **fields: Any,
    ) -> None:
        """Appends the op of ``op``; ``expected`` is the NHWC shape it computes (default: its
        first input's), which its output tensor must declare. ``output`` names an intermediate
        instead (before a fused activation)."""
        out = op.outputs[0]
        declared = self.f.tensors[out].shape
        if expected is None:
            expected = self.f.tensors[inputs[0]].shape
        if tuple(expected) != declared:
            raise self.err(
                op,
                f"its output {self.f.tensors[out].describe()} has shape {list(declared)}, but "
                f"the operator computes {list(expected)}",
            )
        self.check_float(op, out)
        self.ops.append(
            Op(
                kind,
                tuple(self.name(i) for i in inputs),
                output or self.name(out),
                _nchw(declared),
                op.describe(),
                name=self.f.tensors[out].name,
                **fields,
            )
        )
        if output is None:
            self.computed.add(out)

    def fused(self, op: Operator, kind: str, inputs: Sequence[int], expected: Any, **fields: Any):
        """``emit`` followed by the operator's fused activation (NONE or RELU)."""
        activation = op.options.get("activation", "NONE")
        if activation not in ("NONE", "RELU"):
            raise self.err(op, f"fused activation {activation}; PyD-Net uses none (or RELU)")
        if activation == "NONE":
            self.emit(op, kind, inputs, expected, **fields)
            return
        middle = self.name(op.outputs[0]) + "/before_relu"
        self.emit(op, kind, inputs, expected, output=middle, **fields)
        self.ops.append(
            Op("relu", (middle,), self.name(op.outputs[0]), self.ops[-1].shape, op.describe())
        )
        self.computed.add(op.outputs[0])

    def run(self) -> OpGraph:
        f = self.f
        if len(f.inputs) != 1:
            raise TFLiteImportError(
                f"{f.source}: {len(f.inputs)} inputs; a PyD-Net model has one, the image"
            )
        image = f.tensors[f.inputs[0]]
        if (
            len(image.shape) != 4
            or image.shape[0] != 1
            or image.shape[3] != 3
            or min(image.shape) < 1
            or image.dtype != "float32"
        ):
            raise TFLiteImportError(
                f"{f.source}: the input {image.describe()} is {image.dtype} {list(image.shape)}; "
                "expected a float32 RGB image [1, height, width, 3]"
            )
        self.computed.add(image.index)
        for op in f.operators:
            handler = getattr(self, f"op_{op.opcode.lower()}", None)
            if handler is None or op.opcode.startswith("CUSTOM"):
                raise self.err(
                    op,
                    "not an operator of the PyD-Net family (supported: "
                    + ", ".join(sorted(_KNOWN_OPS))
                    + ")",
                )
            if len(op.outputs) != 1:
                raise self.err(op, f"{len(op.outputs)} outputs, expected 1")
            handler(op)
        for index in f.outputs:
            if index not in self.computed:
                raise TFLiteImportError(
                    f"{f.source}: the output {f.tensors[index].describe()} is not computed by "
                    "any operator"
                )
        n, h, w, c = image.shape
        return OpGraph(
            self.ops, self.name(image.index), (n, c, h, w), tuple(self.name(i) for i in f.outputs)
        )

    # One method per TFLite operator.

    def op_dequantize(self, op: Operator) -> None:
        # Weights stored as float16 or int8 behind a DEQUANTIZE: the constant, widened.
        if len(op.inputs) != 1 or op.inputs[0] < 0 or not self.is_const(op.inputs[0]):
            raise self.err(op, "dequantises a tensor computed at run time; only weights may be")
        self.f.constant(self.alias.get(op.inputs[0], op.inputs[0]), op)  # checked here
        self.alias[op.outputs[0]] = self.alias.get(op.inputs[0], op.inputs[0])

    def kernel(self, op: Operator, bias_position: int, channels: int) -> tuple[Any, Any]:
        """(kernel [out, kh, kw, in], bias or None) of a convolution reading ``channels``."""
        weight = self.const(op, 1, "kernel")
        bias = self.optional_const(op, bias_position, "bias")
        if weight.ndim != 4 or weight.shape[3] != channels:
            raise self.err(
                op,
                f"kernel of shape {list(weight.shape)} for an input of {channels} channels "
                "(TFLite kernels are [out, kh, kw, in])",
            )
        if bias is not None and bias.shape != (weight.shape[0],):
            raise self.err(op, f"bias of shape {list(bias.shape)}, expected [{weight.shape[0]}]")
        if min(op.options["strides"]) < 1:
            raise self.err(op, f"strides {op.options['strides']} must be positive")
        return weight, bias

    def op_conv_2d(self, op: Operator) -> None:
        x = self.data(op, 0)
        n, h, w, c = self.shape4(op, x)
        weight, bias = self.kernel(op, 2, c)
        strides = op.options["strides"]
        if op.options["dilations"] != (1, 1):
            raise self.err(op, f"dilations {op.options['dilations']}; PyD-Net's are 1")
        pads = (0, 0, 0, 0)
        if op.options["padding"] == "SAME":
            (top, bottom), (left, right) = (
                _same_pads(size, k, s) for size, k, s in zip((h, w), weight.shape[1:3], strides)
            )
            pads = (top, left, bottom, right)
        elif op.options["padding"] != "VALID":
            raise self.err(op, f"{op.options['padding']}; TFLite pads SAME or VALID")
        expected = [n, 0, 0, weight.shape[0]]
        for axis, size, pad in ((1, h, pads[0] + pads[2]), (2, w, pads[1] + pads[3])):
            if size + pad < weight.shape[axis]:
                raise self.err(op, f"a {weight.shape[axis]}-wide kernel on {size + pad} pixels")
            expected[axis] = (size + pad - weight.shape[axis]) // strides[axis - 1] + 1
        weight = np.ascontiguousarray(weight.transpose(0, 3, 1, 2))
        self.fused(op, "conv", [x], expected, weight=weight, bias=bias, strides=strides, pads=pads)

    def op_transpose_conv(self, op: Operator) -> None:
        # Inputs: output_shape, kernel [out, kh, kw, in], data, optional bias.
        x = self.data(op, 2)
        _, h, w, c = self.shape4(op, x)
        weight, bias = self.kernel(op, 3, c)
        out_shape = tuple(int(v) for v in self.const(op, 0, "output shape", "int").reshape(-1))
        if len(out_shape) != 4 or out_shape[3] != weight.shape[0]:
            raise self.err(
                op, f"output shape {list(out_shape)} for a kernel of {weight.shape[0]} outputs"
            )
        for size, out, k, s in zip(
            (h, w), out_shape[1:3], weight.shape[1:3], op.options["strides"]
        ):
            # SAME or VALID, the output must be the uncropped transposed convolution.
            if out != (size - 1) * s + k:
                raise self.err(
                    op,
                    f"{op.options['padding']} padding from {size} to {out} pixels with a "
                    f"{k}-wide kernel, stride {s}: a cropped transposed convolution",
                )
        weight = np.ascontiguousarray(weight.transpose(3, 0, 1, 2))
        self.fused(
            op, "deconv", [x], out_shape, weight=weight, bias=bias, strides=op.options["strides"]
        )

    def op_leaky_relu(self, op: Operator) -> None:
        self.emit(op, "leaky_relu", [self.data(op, 0)], alpha=op.options["alpha"])

    def op_relu(self, op: Operator) -> None:
        self.emit(op, "relu", [self.data(op, 0)])

    def op_logistic(self, op: Operator) -> None:
        self.emit(op, "sigmoid", [self.data(op, 0)])

    def elementwise(self, op: Operator, kind: str) -> None:
        """MUL or ADD of a computed tensor and a constant."""
        if len(op.inputs) != 2 or sum(self.is_const(i) for i in op.inputs if i >= 0) != 1:
            raise self.err(op, "expected a computed tensor and one constant")
        position = 0 if self.is_const(op.inputs[1]) else 1
        x = self.data(op, position)
        value = _broadcast_nchw(self.const(op, 1 - position, "constant"))
        field_name = "scale" if kind == "mul" else "bias"
        self.fused(op, kind, [x], None, **{field_name: value})

    def op_mul(self, op: Operator) -> None:
        self.elementwise(op, "mul")

    def op_add(self, op: Operator) -> None:
        self.elementwise(op, "add")

    def op_maximum(self, op: Operator) -> None:
        if len(op.inputs) != 2:
            raise self.err(op, f"{len(op.inputs)} inputs, expected 2")
        a, b = self.data(op, 0), self.data(op, 1)
        if self.f.tensors[a].shape != self.f.tensors[b].shape:
            raise self.err(op, "the maximum of tensors of different shapes")
        self.emit(op, "maximum", [a, b])

    def op_concatenation(self, op: Operator) -> None:
        xs = [self.data(op, i) for i in range(len(op.inputs))]
        if not xs:
            raise self.err(op, "concatenates nothing")
        shapes = [self.f.tensors[i].shape for i in xs]
        rank = len(shapes[0])
        axis = op.options["axis"]
        if not -rank <= axis < rank:
            raise self.err(op, f"axis {axis} of a rank-{rank} tensor")
        axis %= rank
        if any(
            len(sh) != rank
            or sh[:axis] + sh[axis + 1 :] != shapes[0][:axis] + shapes[0][axis + 1 :]
            for sh in shapes
        ):
            raise self.err(op, f"concatenates shapes {[list(sh) for sh in shapes]} on axis {axis}")
        expected = list(shapes[0])
        expected[axis] = sum(sh[axis] for sh in shapes)
        self.fused(op, "concat", xs, expected, axis=_NCHW_AXIS[axis] if rank == 4 else axis)

    def op_strided_slice(self, op: Operator) -> None:
        x = self.data(op, 0)
        shape = self.f.tensors[x].shape
        o = op.options
        if o["ellipsis_mask"] or o["new_axis_mask"] or o["shrink_axis_mask"] or o["offset"]:
            raise self.err(op, "ellipsis, new-axis, shrink-axis or offset slicing")
        begin, end, step = (
            self.const(op, i, what, "int") for i, what in ((1, "begin"), (2, "end"), (3, "strides"))
        )
        rank = len(shape)
        if not begin.shape == end.shape == step.shape == (rank,):
            raise self.err(op, f"begin, end and strides must have {rank} entries")
        select = {}
        expected = []
        for a in range(rank):
            if step[a] == 0:
                raise self.err(op, f"stride 0 on axis {a}")
            start = None if o["begin_mask"] >> a & 1 else int(begin[a])
            stop = None if o["end_mask"] >> a & 1 else int(end[a])
            picked = range(*slice(start, stop, int(step[a])).indices(shape[a]))
            expected.append(len(picked))
            if picked != range(shape[a]):
                select[_NCHW_AXIS[a] if rank == 4 else a] = picked
        self.emit(op, "slice", [x], expected, select=select)

    def op_resize_bilinear(self, op: Operator) -> None:
        x = self.data(op, 0)
        n, _, _, c = self.shape4(op, x)
        size = tuple(int(v) for v in self.const(op, 1, "size", "int").reshape(-1))
        if len(size) != 2 or min(size) < 1:
            raise self.err(op, f"size {list(size)}; expected [height, width], both positive")
        o = op.options
        if o["align_corners"] and o["half_pixel_centers"]:
            raise self.err(op, "align_corners and half_pixel_centers together")
        # In ONNX's coordinate_transformation_mode names; neither flag is TF1's legacy resize.
        transform = (
            "align_corners"
            if o["align_corners"]
            else "half_pixel"
            if o["half_pixel_centers"]
            else "asymmetric"
        )
        self.emit(op, "resize", [x], (n, *size, c), transform=transform)

    def op_pad(self, op: Operator) -> None:
        x = self.data(op, 0)
        shape = self.shape4(op, x)
        pads = self.const(op, 1, "paddings", "int")
        if pads.shape != (4, 2) or np.any(pads < 0):
            raise self.err(op, f"paddings of shape {list(pads.shape)}, expected [4, 2] of >= 0")
        expected = [int(s + a + b) for s, (a, b) in zip(shape, pads)]
        amounts = tuple(tuple(int(v) for v in pads[a]) for a in (0, 3, 1, 2))
        self.emit(op, "pad", [x], expected, amounts=amounts, mode="constant", value=0.0)


def lower(f: TFLiteFile) -> OpGraph:
    """The recogniser's ops of a TFLite file (NCHW, the engine's weight layouts); refuses an
    operator it does not know with a TFLiteImportError naming it."""
    try:
        return _Lowering(f).run()
    except TFLiteImportError:
        raise
    except Exception as exc:  # a backstop: every check above should come first
        raise TFLiteImportError(
            f"{f.source}: the graph cannot be read ({type(exc).__name__}: {one_line(exc)})"
        ) from None


# --- the import -------------------------------------------------------------------------------


def tflite_to_weights(
    source: str | os.PathLike[str] | bytes, *, untrained: bool = False
) -> tuple[Descriptor, dict[str, np.ndarray], list[str]]:
    """The descriptor, weights.bin tensors (canonical names and order) and notes of a PyD-Net
    TFLite model (a path or the file's bytes), recognised by structure (importers/recognise.py).

    The nominal input size is the model's input size; the conventions are those the graph
    computes (TFLite's SAME padding is tf_same, RESIZE_BILINEAR without align_corners and
    half_pixel_centers tf_legacy); a graph with no final resize gets tf_legacy. Raises
    TFLiteImportError naming the operator or tensor that does not fit.
    """
    f = read_tflite(source)
    r: Recogniser | None = None
    try:
        r = Recogniser(lower(f), TFLiteImportError)
        found = r.run()
        fields = dict(found.fields)
        notes = [
            f"TFLite model {f.source} ({f.description or 'no description'}), "
            f"{len(f.operators)} operators, {len(f.tensors)} tensors",
            _weight_note(f),
            *found.notes,
        ]
        if fields["padding"] is None:
            fields["padding"] = "tf_same"
            notes.append("padding tf_same (TFLite's SAME: at this input size both pad alike)")
        if fields["resize"] is None:
            fields["resize"] = "tf_legacy"
            notes.append("no final resize: resize tf_legacy, TensorFlow's")
        _, _, height, width = r.input_shape
        desc = Descriptor(
            **fields, input_height=height, input_width=width, untrained=bool(untrained)
        )
        return desc, check_tensors(found.tensors, desc), [n for n in notes if n]
    except TFLiteImportError:
        raise
    except InvalidInputError as exc:
        raise TFLiteImportError(
            f"{f.source}: the recognised network is not a valid weights.bin model: {exc}"
        ) from None
    except Exception as exc:  # a backstop, naming the op being looked at
        what = r.current.where if r is not None and r.current is not None else "the graph"
        raise TFLiteImportError(
            f"{f.source}: cannot interpret {what}: {type(exc).__name__}: {one_line(exc, 300)}"
        ) from None


def _weight_note(f: TFLiteFile) -> str:
    """How the constants were stored, for the conversion's notes."""
    kinds: dict[str, int] = {}
    for t in f.tensors:
        if t.data is not None and t.dtype in ("int8", "uint8", "int16", "float16"):
            key = f"{t.dtype}{' quantised' if t.quantization else ''}"
            kinds[key] = kinds.get(key, 0) + 1
    if not kinds:
        return "weights stored as float32"
    listed = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
    return f"weights dequantised exactly to float32 from {listed} tensors"


def convert_tflite(
    path: str | os.PathLike[str], out_path: str | os.PathLike[str], *, untrained: bool = False
) -> ConversionSummary:
    """Converts a PyD-Net TFLite model (mobile PyDNet++ and the family) to a weights.bin file,
    written atomically; see ``tflite_to_weights`` for what is accepted."""
    desc, tensors, notes = tflite_to_weights(path, untrained=untrained)
    sources = [path] if isinstance(path, (str, os.PathLike)) else []  # not the file's bytes
    return write_converted(out_path, desc, tensors, notes, sources)
