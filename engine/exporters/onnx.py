"""ONNX export: a weights.bin model as an ONNX graph of one level, so that any ONNX runtime can
run it.

The graph is built with onnx.helper (no torch): explicit Conv pads for the static input size, the
head, and a final Resize whose coordinate transformation reproduces the model's resize
convention. The pydnet.* metadata records what the graph alone cannot say (the nominal input
size, 'untrained', the conventions), so that the importer gives back the same weights.bin.

The ``onnx`` package is imported only inside the functions that need it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..constants import MAX_INPUT_SIDE
from ..errors import InvalidInputError, import_optional
from ..files import refuse_overwriting, write_atomically
from ..weights import Descriptor, check_tensors, read_weights, size_pair, tf_same_pads

if TYPE_CHECKING:
    import onnx

__all__ = ["MIN_OPSET", "OnnxExportSummary", "export_onnx", "weights_to_onnx", "write_onnx"]

# Resize with optional roi/scales inputs and Slice/Split/Squeeze with tensor inputs: opset 13.
MIN_OPSET = 13
# The ONNX coordinate transformation of each of the engine's resize conventions.
_RESIZE_MODE = {"half_pixel": "half_pixel", "tf_legacy": "asymmetric"}
# The prefix of the metadata keys the graph carries (importers/onnx.py reads them back).
META_PREFIX = "pydnet."


def _import_onnx() -> Any:
    return import_optional("onnx", "ONNX export", "onnx", "onnx")


@dataclass(frozen=True)
class OnnxExportSummary:
    """What export_onnx wrote."""

    output: Path
    descriptor: Descriptor
    level: int
    input_shape: tuple[int, int, int, int]
    output_shape: tuple[int, int, int, int]
    resized: bool
    opset: int
    file_size: int


def _check_export_args(
    desc: Descriptor, level: Any, size: Any, opset: Any
) -> tuple[int, tuple[int, int], int]:
    onnx = _import_onnx()
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
        raise InvalidInputError(f"level must be an integer, got {level!r}")
    if not 1 <= level <= desc.levels_with_output:
        raise InvalidInputError(
            f"level must be between 1 and {desc.levels_with_output} (the levels with an output), "
            f"got {level}"
        )
    if size is None:
        size = (desc.input_height, desc.input_width)
    multiple = 2**desc.num_levels
    pair = size_pair(size)
    if pair is None or not all(0 < s <= MAX_INPUT_SIDE and s % multiple == 0 for s in pair):
        raise InvalidInputError(
            f"size must be (height, width), positive multiples of 2**num_levels = {multiple}, at "
            f"most {MAX_INPUT_SIDE}, got {size!r}"
        )
    newest = onnx.defs.onnx_opset_version()
    if isinstance(opset, bool) or not isinstance(opset, (int, np.integer)):
        raise InvalidInputError(f"opset must be an integer, got {opset!r}")
    if not MIN_OPSET <= opset <= newest:
        raise InvalidInputError(
            f"opset must be between {MIN_OPSET} and {newest} (this onnx package's newest), got "
            f"{opset}"
        )
    return int(level), pair, int(opset)


def weights_to_onnx(
    desc: Descriptor,
    tensors: Mapping[str, object],
    *,
    level: int = 1,
    size: tuple[int, int] | None = None,
    full_size: bool = True,
    opset: int = 17,
) -> onnx.ModelProto:
    """The ONNX model of one level of a PyD-Net (input "image", float32 1 x 3 x H x W RGB in
    [0, 1]; output "disparity", 1 x 1 x H x W with ``full_size``, else the level's own
    resolution H / 2**level x W / 2**level).

    ``size`` = (H, W) defaults to the descriptor's nominal input size; the 'SAME' pads of a
    tf_same model are computed for it, so the graph has a static shape. Only the decoders the
    level needs are included: re-import (onnx_to_weights) needs ``level=1``.
    """
    onnx = _import_onnx()
    from onnx import TensorProto, helper, numpy_helper

    if not isinstance(desc, Descriptor):
        raise InvalidInputError(f"desc must be a Descriptor, got {type(desc).__name__}")
    level, (height, width), opset = _check_export_args(desc, level, size, opset)
    arrays = check_tensors(tensors, desc)
    initializers: list[Any] = []
    nodes: list[Any] = []

    def const(name: str, values: Any, dtype: Any) -> str:
        initializers.append(numpy_helper.from_array(np.asarray(values, dtype=dtype), name))
        return name

    def conv3x3(x: str, hw: tuple[int, int], name: str, stride: int) -> tuple[str, tuple[int, int]]:
        if desc.padding == "torch":
            pads = [1, 1, 1, 1]
        else:
            (top, bottom) = tf_same_pads(hw[0], 3, stride)
            (left, right) = tf_same_pads(hw[1], 3, stride)
            pads = [top, left, bottom, right]
        out = f"{name}.out"
        nodes.append(
            helper.make_node(
                "Conv",
                [x, f"{name}.weight", f"{name}.bias"],
                [out],
                name=name,
                kernel_shape=[3, 3],
                strides=[stride, stride],
                pads=pads,
            )
        )
        out_hw = tuple((d + pads[i] + pads[i + 2] - 3) // stride + 1 for i, d in enumerate(hw))
        return out, out_hw  # type: ignore[return-value]

    def leaky(x: str, name: str) -> str:
        out = f"{name}.leaky"
        nodes.append(
            helper.make_node("LeakyRelu", [x], [out], name=out, alpha=float(desc.leaky_alpha))
        )
        return out

    h, hw = "image", (height, width)
    features: list[tuple[str, tuple[int, int]]] = []
    for i in range(1, desc.num_levels + 1):
        for suffix, stride in (("a", 2), ("b", 1)):
            name = f"pyramid.conv{i}{suffix}"
            h, hw = conv3x3(h, hw, name, stride)
            h = leaky(h, name)
        features.append((h, hw))

    upsampled: str | None = None
    for k in range(desc.num_levels, level - 1, -1):
        h, hw = features[k - 1]
        if upsampled is not None:
            concat = helper.make_node(
                "Concat", [h, upsampled], [f"L{k}.concat"], name=f"L{k}.concat", axis=1
            )
            nodes.append(concat)
            h = f"L{k}.concat"
        for name in ("disp3", "disp4", "disp5", "disp6"):
            prefix = f"L{k}.estimator.{name}"
            h, hw = conv3x3(h, hw, prefix, 1)
            if name != "disp6":
                h = leaky(h, prefix)
        if k > level:
            up = f"L{k}.upsampler"
            nodes.append(
                helper.make_node(
                    "ConvTranspose",
                    [h, f"{up}.weight", f"{up}.bias"],
                    [f"{up}.out"],
                    name=up,
                    kernel_shape=[2, 2],
                    strides=[2, 2],
                )
            )
            upsampled = leaky(f"{up}.out", up)

    if desc.head == "conv":
        # A 3x3 convolution to the one output channel, then the network's leaky ReLU.
        head, _ = conv3x3(h, hw, f"L{level}.estimator.head", 1)
        nodes.append(
            helper.make_node(
                "LeakyRelu", [head], ["head.act"], name="head.act", alpha=float(desc.leaky_alpha)
            )
        )
    else:
        starts = const("head.starts", [0], np.int64)
        ends = const("head.ends", [1], np.int64)
        axes = const("head.axes", [1], np.int64)
        nodes.append(
            helper.make_node("Slice", [h, starts, ends, axes], ["head.channel0"], name="head.slice")
        )
        activation = "Sigmoid" if desc.head == "sigmoid" else "Relu"
        nodes.append(helper.make_node(activation, ["head.channel0"], ["head.act"], name="head.act"))
    scale = const("head.scale", desc.output_scale, np.float32)
    out_hw = hw
    if full_size:
        nodes.append(helper.make_node("Mul", ["head.act", scale], ["head.out"], name="head.mul"))
        sizes = const("resize.sizes", [1, 1, height, width], np.int64)
        nodes.append(
            helper.make_node(
                "Resize",
                ["head.out", "", "", sizes],
                ["disparity"],
                name="resize",
                mode="linear",
                coordinate_transformation_mode=_RESIZE_MODE[desc.resize],
            )
        )
        out_hw = (height, width)
    else:
        nodes.append(helper.make_node("Mul", ["head.act", scale], ["disparity"], name="head.mul"))

    # The weights of the decoders this level needs, in the canonical order.
    used = {name for node in nodes for name in node.input}
    weights = [numpy_helper.from_array(a, n) for n, a in arrays.items() if n in used]
    graph = helper.make_graph(
        nodes,
        "pydnet",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, height, width])],
        [helper.make_tensor_value_info("disparity", TensorProto.FLOAT, [1, 1, *out_hw])],
        initializer=weights + initializers,
        doc_string=(
            f"PyD-Net level {level}: image = RGB in [0, 1], NCHW; disparity = "
            + (
                "a relative depth (larger is farther, no unit)"
                if desc.output == "relative_depth"
                else "fraction of the image width"
            )
        ),
    )
    opsets = [helper.make_opsetid("", opset)]
    model = helper.make_model(
        graph,
        opset_imports=opsets,
        ir_version=helper.find_min_ir_version_for(opsets),
        producer_name="pydnet-engine",
        producer_version=_package_version(),
    )
    metadata = {
        "format": "1",
        "untrained": "true" if desc.untrained else "false",
        "input_size": f"{desc.input_height}x{desc.input_width}",
        "padding": desc.padding,
        "resize": desc.resize,
        "head": desc.head,
        "level": str(level),
        "full_size": "true" if full_size else "false",
    }
    helper.set_model_props(model, {META_PREFIX + k: v for k, v in metadata.items()})
    onnx.checker.check_model(model)
    return model


def _package_version() -> str:
    from .. import __version__

    return __version__


def write_onnx(
    model: onnx.ModelProto,
    path: str | os.PathLike[str],
    sources: Iterable[str | os.PathLike[str]] = (),
) -> int:
    """Writes ``model`` to ``path`` atomically (a complete file or none); returns its size.
    sources: the files it was made from (its weights.bin): OutputError, before anything is
    written, when ``path`` is one of them."""
    refuse_overwriting(path, sources)
    data = model.SerializeToString()
    write_atomically(path, data)
    return len(data)


def export_onnx(
    weights_path: str | os.PathLike[str],
    onnx_path: str | os.PathLike[str],
    *,
    level: int = 1,
    size: tuple[int, int] | None = None,
    full_size: bool = True,
    opset: int = 17,
) -> OnnxExportSummary:
    """Exports a weights.bin file as an ONNX model (see ``weights_to_onnx``), written atomically."""
    desc, tensors = read_weights(weights_path)
    model = weights_to_onnx(desc, tensors, level=level, size=size, full_size=full_size, opset=opset)
    file_size = write_onnx(model, onnx_path, [weights_path])
    dims = [
        tuple(d.dim_value for d in v.type.tensor_type.shape.dim)
        for v in (model.graph.input[0], model.graph.output[0])
    ]
    return OnnxExportSummary(
        output=Path(onnx_path),
        descriptor=desc,
        level=int(level),
        input_shape=dims[0],  # type: ignore[arg-type]
        output_shape=dims[1],  # type: ignore[arg-type]
        resized=bool(full_size),
        opset=int(opset),
        file_size=file_size,
    )
