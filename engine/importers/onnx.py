"""ONNX import: a PyD-Net-family graph (an .onnx file or an onnx.ModelProto) to weights.bin.

The file is read with its sizes checked first (protobuf's 2 GiB, the external data) and checked
by onnx.checker; ``onnx_graph.Graph`` then folds its constants and computes the static shape of
every image-dependent tensor; each image-dependent node becomes an op of the format-neutral
recogniser (``recognise.Op``, NCHW as ONNX is), which finds the network by its structure. What a
graph cannot say (the nominal input size, 'untrained', the padding at a size where both
conventions pad alike, the resize of a graph without a final Resize) comes from the pydnet.*
metadata that the exporter writes, else from defaults.

The ``onnx`` package is imported only inside the functions that need it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..constants import MAX_INPUT_SIDE
from ..errors import InvalidInputError, OnnxImportError, import_optional
from ..exporters.onnx import META_PREFIX
from ..weights import PADDINGS, RESIZES, Descriptor, check_tensors, size_pair
from .common import ConversionSummary, one_line, write_converted
from .onnx_graph import (
    DEFAULT_SIZE,
    Graph,
    axis_of,
    conv_attrs,
    conv_pads,
    describe,
    gather_indices,
    metadata_size,
    pad_amounts,
    pad_mode_and_value,
    slice_params,
    split_sizes,
)
from .recognise import Op, OpGraph, Recognised, Recogniser

__all__ = ["convert_onnx", "onnx_to_weights"]

# protobuf cannot parse a message of 2 GiB or more: a bigger .onnx file is refused unread.
_MAX_ONNX_FILE = 2**31 - 1
# External data a model may reference in total (a PyD-Net is a few megabytes of weights).
_MAX_EXTERNAL_DATA = 4 * 2**30
# The recogniser's kinds of the ONNX operators that map one to one.
_KINDS = {"LeakyRelu": "leaky_relu", "Relu": "relu", "Sigmoid": "sigmoid", "Resize": "resize"}


def _import_onnx() -> Any:
    return import_optional("onnx", "ONNX import", "onnx", "onnx")


# --- reading the file ----------------------------------------------------------------------------


def _load_model(onnx: Any, model_or_path: Any) -> tuple[Any, str]:
    if isinstance(model_or_path, onnx.ModelProto):
        return model_or_path, "the ONNX model"
    if not isinstance(model_or_path, (str, os.PathLike)):
        raise InvalidInputError(
            f"expected an onnx.ModelProto or a path, got {type(model_or_path).__name__}"
        )
    path = Path(model_or_path)
    if not path.exists():
        raise OnnxImportError(f"{path}: no such ONNX file")
    if not path.is_file():
        raise OnnxImportError(f"{path}: not a file; pass the .onnx file itself")
    size = path.stat().st_size
    if size > _MAX_ONNX_FILE:
        raise OnnxImportError(
            f"{path}: {size} bytes, more than an ONNX file can hold (2 GiB, protobuf's limit; a "
            "bigger model stores its weights as external data); a PyD-Net is a few megabytes"
        )
    try:
        # External data is loaded only after its size is known (a crafted model could point
        # every tensor at the whole of a huge file).
        model = onnx.load(str(path), load_external_data=False)
        _load_external_data(model, path)
    except OnnxImportError:
        raise
    except OSError as exc:
        raise OnnxImportError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except Exception as exc:  # protobuf DecodeError, missing external data, ...
        raise OnnxImportError(
            f"{path}: not a readable ONNX model ({one_line(exc)}); is the file complete, and is "
            "it an .onnx file?"
        ) from None
    if not model.HasField("graph") or not model.graph.node:
        raise OnnxImportError(f"{path}: not an ONNX model (it holds no graph)")
    return model, str(path)


def _load_external_data(model: Any, path: Path) -> None:
    """Loads the external data of ``model`` (read from ``path``) once its total size is known
    to be sensible."""
    from onnx.external_data_helper import (
        ExternalDataInfo,
        load_external_data_for_tensor,
        uses_external_data,
    )

    external = [t for t in _model_tensors(model) if uses_external_data(t)]
    total = 0
    for tensor in external:
        info = ExternalDataInfo(tensor)
        if info.length is not None:
            total += int(info.length)
        else:
            location = path.parent / info.location
            if location.is_file():
                total += max(location.stat().st_size - int(info.offset or 0), 0)
        if total > _MAX_EXTERNAL_DATA:
            raise OnnxImportError(
                f"{path}: its tensors reference more than {_MAX_EXTERNAL_DATA // 2**30} GiB of "
                f"external data (the initializer {tensor.name!r} reaches past it); a PyD-Net is "
                "a few megabytes"
            )
    for tensor in external:
        load_external_data_for_tensor(tensor, str(path.parent))


def _model_tensors(model: Any) -> Iterator[Any]:
    """Every TensorProto of a model: initializers and attributes, subgraphs included."""
    graphs = [model.graph]
    while graphs:
        graph = graphs.pop()
        yield from graph.initializer
        for sparse in graph.sparse_initializer:
            yield from (sparse.values, sparse.indices)
        for node in graph.node:
            for attr in node.attribute:
                if attr.HasField("t"):
                    yield attr.t
                yield from attr.tensors
                if attr.HasField("g"):
                    graphs.append(attr.g)
                graphs.extend(attr.graphs)


# --- the recogniser's ops -----------------------------------------------------------------------


def _op_graph(g: Graph) -> OpGraph:
    """The image-dependent nodes of an evaluated graph as the recogniser's ops."""
    ops: list[Op] = []
    for node in g.data_nodes:
        if any(node.output):
            g.current = node
            ops.extend(_ops_of(g, node))
    g.current = None
    shape = g.shapes[g.input_name]
    return OpGraph(
        ops, g.input_name, (shape[0], shape[1], shape[2], shape[3]), (g.resolve(g.output_name),)
    )


def _ops_of(g: Graph, node: Any) -> list[Op]:
    """The op(s) of one image-dependent node (a Split gives one slice per output it feeds on);
    its parameters were checked when the graph was built."""
    op_type, attrs = node.op_type, g.attrs[id(node)]
    inputs = tuple(g.resolve(i) for i in node.input if i and g.resolve(i) in g.data)
    x = g.shape(inputs[0])
    out = node.output[0]
    common: dict[str, Any] = {
        "inputs": inputs[:1],
        "output": out,
        "shape": g.shapes.get(out, ()),
        "where": describe(node),
        "name": node.name,
    }
    if op_type in ("Conv", "ConvTranspose"):
        weight = g.required_const(node, 1, "weight")
        bias = g.optional_const(node, 2, "bias")
        a = conv_attrs(g, node, weight.shape[2:])
        fields: dict[str, Any] = {"weight": weight, "bias": bias, "strides": tuple(a["strides"])}
        if op_type == "Conv":
            fields["pads"] = tuple(conv_pads(node, a, x[2:], weight.shape[2:]))
            return [Op("conv", **common, **fields)]
        return [Op("deconv", **common, **fields)]
    if op_type in _KINDS:
        fields = {}
        if op_type == "LeakyRelu":
            fields["alpha"] = float(attrs.get("alpha", 0.01))
        elif op_type == "Resize":
            fields["transform"] = str(attrs.get("coordinate_transformation_mode", "half_pixel"))
        return [Op(_KINDS[op_type], **common, **fields)]
    if op_type == "Mul":
        other = next(i for i in node.input if i and g.resolve(i) not in g.data)
        return [Op("mul", **common, scale=g.const(other, node, "scale"))]
    if op_type == "Concat":
        axis = axis_of(node, attrs.get("axis", 0), len(x))
        return [Op("concat", **{**common, "inputs": inputs}, axis=axis)]
    if op_type == "Pad":
        mode, value = pad_mode_and_value(g, node)
        amounts = tuple((int(b), int(e)) for b, e in pad_amounts(g, node, len(x)))
        return [Op("pad", **common, amounts=amounts, mode=mode, value=value)]
    if op_type == "Slice":
        select = {
            axis: range(*slice(start, end, step).indices(x[axis]))
            for axis, start, end, step in slice_params(g, node, len(x))
        }
        return [Op("slice", **common, select=select)]
    if op_type == "Gather":
        axis = axis_of(node, attrs.get("axis", 0), len(x))
        indices = gather_indices(g, node, x[axis])
        if indices.ndim > 1:
            raise OnnxImportError(
                f"{describe(node)}: gathers with {indices.ndim}-D indices; a PyD-Net graph only "
                "selects channels"
            )
        picked = tuple(int(i) % x[axis] for i in indices.reshape(-1))
        return [Op("slice", **common, select={axis: picked})]
    if op_type == "Split":
        axis = axis_of(node, attrs.get("axis", 0), len(x))
        sizes = split_sizes(g, node, x[axis])
        named = [(j, name) for j, name in enumerate(node.output) if name]
        output = g.resolve(g.output_name)
        used = [(j, n) for j, n in named if g.data_consumers(n) or n == output] or named[:1]
        return [
            Op(
                "slice",
                **{**common, "output": name, "shape": g.shapes[name]},
                select={axis: range(sum(sizes[:j]), sum(sizes[: j + 1]))},
            )
            for j, name in used
        ]
    # Squeeze and Unsqueeze, the last operators the graph lets touch the image's features.
    return [Op("reshape", **common)]


# --- the import -------------------------------------------------------------------------------


def onnx_to_weights(
    model_or_path: Any,
    *,
    input_size: tuple[int, int] | None = None,
    untrained: bool | None = None,
) -> tuple[Descriptor, dict[str, np.ndarray], list[str]]:
    """The descriptor, weights.bin tensors (canonical names and order) and notes of a PyD-Net
    ONNX graph (an ``onnx.ModelProto`` or a path).

    The graph must compute the level-1 disparity (resized or not): a level-k output lacks the
    decoders below k. ``input_size`` overrides the nominal input size (else the pydnet.input_size
    metadata, else the graph input's static size when it is a multiple of 2**num_levels, else
    256x512); ``untrained`` overrides the pydnet.untrained metadata (default False). Raises
    OnnxImportError naming the node that does not fit.
    """
    onnx = _import_onnx()
    model, where = _load_model(onnx, model_or_path)
    try:
        onnx.checker.check_model(model)
    except Exception as exc:
        raise OnnxImportError(f"{where} is not a valid ONNX model: {one_line(exc)}") from None
    if input_size is not None:
        pair = size_pair(input_size)
        if pair is None or not all(0 < s <= MAX_INPUT_SIDE for s in pair):
            raise OnnxImportError(
                f"input_size must be (height, width), each between 1 and {MAX_INPUT_SIDE}, got "
                f"{input_size!r}"
            )
        input_size = pair
    return _interpret(model, where, onnx, input_size, untrained)


def _interpret(
    model: Any, where: str, onnx: Any, input_size: tuple[int, int] | None, untrained: bool | None
) -> tuple[Descriptor, dict[str, np.ndarray], list[str]]:
    """onnx_to_weights once the model is loaded and checked: every failure the importer did not
    foresee (numpy refusing some arithmetic, running out of memory or recursion on a crafted
    graph) becomes an OnnxImportError naming the node being interpreted."""
    g: Graph | None = None
    r: Recogniser | None = None
    try:
        g = Graph(onnx, model, input_size)
        g.build()
        r = Recogniser(_op_graph(g), OnnxImportError)
        return _weights_of(g, r.run(), input_size, untrained)
    except OnnxImportError:
        raise
    except Exception as exc:  # MemoryError and RecursionError included
        if r is not None and r.current is not None:
            what = r.current.where
        elif g is not None and g.current is not None:
            what = describe(g.current)
        else:
            what = "the graph"
        reason = one_line(exc, 300)
        reason = f"{type(exc).__name__}: {reason}" if str(exc).strip() else type(exc).__name__
        raise OnnxImportError(
            f"{where}: cannot interpret {what}: {reason}; this is not a PyD-Net graph this "
            "importer supports"
        ) from None


def _weights_of(
    g: Graph, found: Recognised, input_size: tuple[int, int] | None, untrained: bool | None
) -> tuple[Descriptor, dict[str, np.ndarray], list[str]]:
    """The descriptor of what the recogniser found, completed from the metadata."""
    model = g.model
    meta = g.metadata()
    fields = dict(found.fields)
    producer = f"{model.producer_name} {model.producer_version}".strip()
    notes = [
        f"ONNX graph {model.graph.name or '(unnamed)'!r}, opset {g.opset}"
        + (f", from {producer}" if producer else ""),
        *g.notes,
        *found.notes,
    ]
    multiple = 2 ** fields["num_levels"]

    if fields["padding"] is None:
        text = meta.get(META_PREFIX + "padding")
        fields["padding"] = text if text in PADDINGS else "torch"
        notes.append(
            f"padding {fields['padding']} "
            f"({'from the pydnet.padding metadata' if text else 'a guess'}: at this input size "
            "both conventions pad alike)"
        )

    resize = fields.pop("resize")
    meta_resize = meta.get(META_PREFIX + "resize")
    if resize is None:
        if meta_resize in RESIZES:
            resize = meta_resize
            notes.append(f"no final Resize: resize {resize} from the pydnet.resize metadata")
        else:
            resize = "half_pixel" if fields["padding"] == "torch" else "tf_legacy"
            notes.append(
                f"no final Resize: resize {resize}, the default for {fields['padding']} padding"
            )
    elif meta_resize is not None and meta_resize != resize:
        notes.append(f"the pydnet.resize metadata says {meta_resize}; the graph's Resize wins")

    if input_size is not None:
        size, how = input_size, "as given"
    elif META_PREFIX + "input_size" in meta:
        size = metadata_size(meta[META_PREFIX + "input_size"], "the pydnet.input_size metadata")
        how = "from the pydnet.input_size metadata"
    elif g.static_hw is not None and all(s % multiple == 0 for s in g.static_hw):
        size, how = g.static_hw, "from the graph input"
    elif g.static_hw is None:
        size, how = DEFAULT_SIZE, "the default, as the graph input's size is dynamic"
    else:
        size, how = DEFAULT_SIZE, f"the default: the graph input is not a multiple of {multiple}"
    input_shape = "x".join(str(d) for d in g.shape(g.input_name))
    notes.append(f"input {input_shape}, nominal input size {size[0]}x{size[1]} ({how})")

    if untrained is None:
        text = meta.get(META_PREFIX + "untrained", "false").strip().lower()
        untrained = text in ("1", "true", "yes")
        if untrained:
            notes.append("untrained (from the pydnet.untrained metadata)")
    try:
        desc = Descriptor(
            **fields,
            resize=resize,
            input_height=size[0],
            input_width=size[1],
            untrained=bool(untrained),
        )
    except InvalidInputError as exc:
        raise OnnxImportError(
            f"the recognised network is not a valid weights.bin model: {exc}"
        ) from None
    try:
        tensors = check_tensors(found.tensors, desc)
    except InvalidInputError as exc:
        raise OnnxImportError(f"the graph's weights do not fit weights.bin: {exc}") from None
    return desc, tensors, [n for n in notes if n]


def convert_onnx(
    path: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    input_size: tuple[int, int] | None = None,
    untrained: bool | None = None,
) -> ConversionSummary:
    """Converts a PyD-Net ONNX graph to a weights.bin file (written atomically); see
    ``onnx_to_weights`` for what is accepted."""
    desc, tensors, notes = onnx_to_weights(path, input_size=input_size, untrained=untrained)
    sources = []  # none for a ModelProto
    if isinstance(path, (str, os.PathLike)):
        sources = [Path(path), *_external_data_files(Path(path))]
    return write_converted(output, desc, tensors, [f"ONNX model {path}", *notes], sources)


def _external_data_files(path: Path) -> list[Path]:
    """The files holding the external data of the ONNX file at ``path`` (read before, so known
    to be sound): inputs too, which the output must not replace."""
    from onnx.external_data_helper import ExternalDataInfo, uses_external_data

    model = _import_onnx().load(str(path), load_external_data=False)
    return [
        path.parent / ExternalDataInfo(t).location
        for t in _model_tensors(model)
        if uses_external_data(t)
    ]
