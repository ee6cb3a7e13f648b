"""The PyD-Net-family recogniser, one for every format, over a small list of operations.

Each format's reader turns its graph into an ``OpGraph``: the operations that compute the
image-dependent tensors, in execution order, with their constant operands as numpy arrays
(``importers/onnx.py`` does so for ONNX; a TFLite reader feeds the same interface).
``recognise`` then finds the network by its structure, never by names: the encoder is the chain
of 3x3 stride-2 / stride-1 convolution pairs (each followed by a leaky ReLU) that starts at the
image; the deepest encoder feature feeds the coarsest decoder (disp3..disp6, 3x3 stride 1); each
decoder's disp6 output feeds a 2x2 stride-2 transposed convolution and a leaky ReLU, concatenated
after the encoder feature of the level below; the level-1 decoder ends in the head (channel 0,
then sigmoid or relu, or a 3x3 convolution to one channel and a leaky ReLU; then an optional
constant scale), optionally resized. A graph may output several levels: each output is a head
on the disp6 output of its level, and levels 1..n must all be there.

The interface
-------------
``OpGraph(ops, input, input_shape, outputs)``: ``input`` names the image tensor, of static shape
``input_shape`` = N x 3 x H x W; ``outputs`` names the graph's outputs (in any order: which
level each is comes from the structure); ``ops`` lists every operation that reads the image or
another op's output, in execution order.

``Op(kind, inputs, output, shape, where, name, ...)``: ``inputs`` are the image-dependent tensors
it reads (constants are fields, below), ``output`` the tensor it writes, ``shape`` that tensor's
static shape; ``where`` names the source node in error messages ("node 'conv1' (Conv)") and
``name`` is the node's own name, if it has one. Errors are raised as the reader's class.

Layout: NCHW tensors, OIHW convolution weights, IOHW transposed-convolution weights (the layouts
of weights.bin, PyTorch and ONNX). A reader of an NHWC format converts: shapes (n, h, w, c) to
(n, c, h, w), axes 3, 1, 2 to 1, 2, 3; TFLite CONV_2D weights (OHWI) by ``transpose(0, 3, 1, 2)``,
TRANSPOSE_CONV weights (OHWI) by ``transpose(3, 0, 1, 2)``. Pads are explicit, computed by the
reader for the op's input size (TensorFlow 'SAME': ``weights.tf_same_pads``).

The kinds, with their fields:

- ``conv``: ``weight`` (O, I, kh, kw), ``bias`` (O,) or None, ``strides`` (sh, sw), ``pads``
  (top, left, bottom, right). The reader refuses dilated or grouped convolutions.
- ``deconv``: ``weight`` (I, O, kh, kw), ``bias`` (O,) or None, ``strides``; ``shape`` is what
  its padding and output size make (PyD-Net's upsampler gives exactly 2H x 2W).
- ``pad``: ``amounts`` ((before, after) per axis), ``mode`` ("constant", "edge", ...), ``value``.
- ``leaky_relu`` (``alpha``), ``relu``, ``sigmoid``.
- ``mul``: ``scale``, the constant factor. ``add``: ``bias``, the constant addend, as a vector
  (C,) when it is one per channel (a reader converts its layout's broadcast form).
- ``maximum``: of its two inputs.
- ``concat``: ``axis`` (non-negative).
- ``slice``: ``select`` = {axis: the input indices kept, a range or a tuple}, absent axes whole;
  an output of lower rank has dropped the (single-index) selected axis.
- ``reshape``: a view of the same data with the output ``shape`` (squeeze, unsqueeze, reshape).
- ``resize``: bilinear, ``transform`` in ONNX's coordinate_transformation_mode names:
  "half_pixel", "pytorch_half_pixel", "asymmetric" (TF1's legacy resize), "align_corners"
  (TFLite RESIZE_BILINEAR: half_pixel_centers gives "half_pixel", align_corners
  "align_corners", neither "asymmetric"). The reader refuses other interpolations.

Before the walk, ``maximum(x, mul(x, a))`` with 0 <= a <= 1 becomes ``leaky_relu(a)`` and an
``add`` of a per-channel constant right after a conv or deconv becomes its bias, the forms
TensorFlow graphs use.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConversionError
from ..weights import f32_to_float, tf_same_pads

__all__ = ["KINDS", "Op", "OpGraph", "Recognised", "Recogniser", "recognise"]

KINDS = frozenset(
    (
        "conv", "deconv", "pad", "leaky_relu", "relu", "sigmoid", "mul", "add", "maximum",
        "concat", "slice", "reshape", "resize",
    )
)  # fmt: skip
# The coordinate transformations that are the engine's half-pixel resize.
_HALF_PIXEL = ("half_pixel", "pytorch_half_pixel")


@dataclass(frozen=True, eq=False)
class Op:
    """One operation on image-dependent tensors; the module docstring lists the kinds."""

    kind: str
    inputs: tuple[str, ...]
    output: str
    shape: tuple[int, ...]
    where: str
    name: str = ""
    weight: np.ndarray | None = None
    bias: np.ndarray | None = None
    strides: tuple[int, int] = (1, 1)
    pads: tuple[int, int, int, int] = (0, 0, 0, 0)
    amounts: tuple[tuple[int, int], ...] = ()
    mode: str = "constant"
    value: float = 0.0
    alpha: float = 0.0
    scale: np.ndarray | None = None
    axis: int = 0
    select: Mapping[int, Sequence[int]] = field(default_factory=dict)
    transform: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:  # a reader's mistake, not the file's
            raise ValueError(f"unknown op kind {self.kind!r}; one of {sorted(KINDS)}")


@dataclass(frozen=True)
class OpGraph:
    """What a format's reader gives the recogniser (see the module docstring)."""

    ops: list[Op]
    input: str
    input_shape: tuple[int, int, int, int]
    outputs: tuple[str, ...]


@dataclass
class Recognised:
    """What recognise found: the Descriptor fields it determines, the weights.bin tensors
    (canonical names) and notes, one line each. ``fields["padding"]`` is None when the pads fit
    both conventions at this input size and ``fields["resize"]`` None when there is no final
    resize: the format's importer decides those (from metadata, or a default)."""

    fields: dict[str, Any]
    tensors: dict[str, np.ndarray]
    notes: list[str]


@dataclass
class _Conv:
    op: Op
    role: str  # the weights.bin prefix this convolution would be, for messages
    stride: int
    pad: Op | None
    input_hw: tuple[int, ...]
    pads: tuple[int, int, int, int]  # effective (top, left, bottom, right), pad op + conv


@dataclass
class _Head:
    """The head of one level's output, and the resize after it."""

    kind: str  # one of weights.HEADS
    scale: float
    first: Op  # for messages
    tensors: dict[str, np.ndarray]  # a conv head's weight and bias, by weights.bin name
    resize: str | None
    note: str


def _whole(indices: Sequence[int], length: int) -> bool:
    """Whether ``indices`` are 0, 1, .., length - 1 (without listing a range)."""
    if isinstance(indices, range):
        return indices == range(length)
    return len(indices) == length and all(i == j for j, i in enumerate(indices))


def _check_float(
    op: Op, weight: np.ndarray, bias: np.ndarray | None, error: type[ConversionError]
) -> None:
    for what, value in (("weight", weight), ("bias", bias)):
        if value is not None and value.dtype.kind != "f":
            raise error(
                f"{op.where}: its {what} is {value.dtype}; weights.bin holds float weights (a "
                "quantised graph cannot be converted)"
            )


class Recogniser:
    """Walks an OpGraph in execution order; ``current`` is the op being looked at (for the
    importer's message when something unforeseen fails)."""

    def __init__(self, graph: OpGraph, error: type[ConversionError] = ConversionError) -> None:
        self.error = error
        self.input = graph.input
        self.outputs = frozenset(graph.outputs)
        self.input_shape = graph.input_shape
        self.current: Op | None = None
        self.visited: set[int] = set()
        self.convs: list[_Conv] = []
        self.alphas: list[tuple[Op, float]] = []
        self.ops = _fuse(graph.ops, self.outputs)
        self.producer: dict[str, Op] = {op.output: op for op in self.ops}
        self.consumers: dict[str, list[Op]] = {}
        for op in self.ops:
            for name in dict.fromkeys(op.inputs):
                self.consumers.setdefault(name, []).append(op)

    # -- the graph
    def shape(self, tensor: str) -> tuple[int, ...]:
        return self.input_shape if tensor == self.input else self.producer[tensor].shape

    def users(self, tensor: str) -> list[Op]:
        return self.consumers.get(tensor, [])

    def fail(self, op: Op, message: str) -> ConversionError:
        return self.error(f"{op.where}: {message}")

    def visit(self, op: Op) -> None:
        self.visited.add(id(op))
        self.current = op

    def only_consumer(self, tensor: str, after: Op, expected: str) -> Op:
        """The single op that reads ``tensor`` (the output of ``after``)."""
        if tensor in self.outputs:
            raise self.error(
                f"the graph ends at the output of {after.where}, expected {expected} to follow"
            )
        consumers = self.users(tensor)
        if not consumers:
            raise self.error(
                f"the output of {after.where} is not used, expected {expected} to read it"
            )
        self.current = consumers[0]
        if len(consumers) > 1:
            names = ", ".join(c.where for c in consumers)
            raise self.error(
                f"the output of {after.where} feeds {len(consumers)} nodes ({names}); expected "
                f"only {expected}"
            )
        return consumers[0]

    def starts_stride2_conv(self, op: Op) -> bool:
        """Whether ``op`` is a stride-2 conv, or a chain of pads (each read by one op only) that
        ends in one."""
        seen: set[int] = set()
        while op.kind == "pad" and id(op) not in seen:
            seen.add(id(op))
            consumers = self.users(op.output)
            if len(consumers) != 1:
                return False
            op = consumers[0]
        return op.kind == "conv" and tuple(op.strides) == (2, 2)

    # -- the layers
    def conv(
        self, tensor: str, after: Op | None, stride: int, role: str, op: Op | None = None
    ) -> _Conv:
        expected = f"a 3x3 stride-{stride} Conv (optionally after a Pad), {role}"
        if op is None:
            assert after is not None
            op = self.only_consumer(tensor, after, expected)
        self.current = op
        pad = None
        input_hw = self.shape(tensor)[2:]
        amounts: tuple[tuple[int, int], ...] = ((0, 0),) * 4
        if op.kind == "pad":
            pad = op
            if op.mode != "constant" or op.value != 0.0:
                raise self.fail(
                    op,
                    f"pads with mode {op.mode!r} and value {op.value:g} before {role}; a "
                    "convolution's padding is constant 0",
                )
            amounts = op.amounts
            if len(amounts) != 4 or amounts[0] != (0, 0) or amounts[1] != (0, 0):
                raise self.fail(op, f"pads the batch or channel axis before {role}")
            if any(p < 0 for pair in amounts for p in pair):
                raise self.fail(op, f"negative pads (a crop) before {role}")
            self.visit(op)
            op = self.only_consumer(op.output, op, f"the Conv {role} after the Pad")
        if op.kind != "conv" or op.inputs[0] != (pad.output if pad is not None else tensor):
            raise self.fail(op, f"expected {expected}")
        weight, bias = op.weight, op.bias
        assert weight is not None
        _check_float(op, weight, bias, self.error)
        if weight.ndim != 4 or weight.shape[2:] != (3, 3):
            raise self.fail(
                op, f"a {'x'.join(map(str, weight.shape[2:]))} kernel where {role} has 3x3"
            )
        if tuple(op.strides) != (stride, stride):
            raise self.fail(op, f"strides {list(op.strides)} where {role} has stride {stride}")
        if bias is not None and bias.shape != (weight.shape[0],):
            raise self.fail(op, f"bias of shape {bias.shape}, expected ({weight.shape[0]},)")
        top, left, bottom, right = op.pads
        pads = (
            amounts[2][0] + top,
            amounts[3][0] + left,
            amounts[2][1] + bottom,
            amounts[3][1] + right,
        )
        self.visit(op)
        match = _Conv(op, role, stride, pad, input_hw, pads)
        self.convs.append(match)
        return match

    def leaky(self, tensor: str, after: Op, role: str) -> str:
        op = self.only_consumer(tensor, after, f"a LeakyRelu after {role}")
        if op.kind != "leaky_relu":
            raise self.fail(op, f"expected a LeakyRelu after {role}")
        self.alphas.append((op, float(np.float32(op.alpha))))
        self.visit(op)
        return op.output

    # -- the network
    def run(self) -> Recognised:
        tensors: dict[str, np.ndarray] = {}
        missing_bias: list[str] = []

        def keep(name: str, weight: np.ndarray, bias: np.ndarray | None, width: int) -> None:
            tensors[f"{name}.weight"] = weight
            if bias is None:
                missing_bias.append(name)
                bias = np.zeros(width, np.float32)
            tensors[f"{name}.bias"] = bias

        # The encoder: pairs of stride-2 and stride-1 convolutions from the image on.
        image = self.input
        consumers = self.users(image)
        if len(consumers) != 1 or not self.starts_stride2_conv(consumers[0]):
            found = ", ".join(c.where for c in consumers) or "nothing"
            raise self.error(
                f"the image input {image!r} feeds {found}; expected a 3x3 stride-2 Conv "
                "(optionally after a Pad), the first encoder convolution of PyD-Net"
            )
        features: list[str] = []
        encoder_channels: list[int] = []
        h, after = image, None
        while True:
            starts = [c for c in self.users(h) if self.starts_stride2_conv(c)]
            if not starts:
                break
            if len(starts) > 1:
                names = ", ".join(c.where for c in starts)
                raise self.error(
                    f"the encoder feature {h!r} feeds two stride-2 convolutions ({names}); "
                    "PyD-Net's encoder is a single chain"
                )
            i = len(features) + 1
            conv_a = self.conv(h, after, 2, f"pyramid.conv{i}a", op=starts[0])
            h = self.leaky(conv_a.op.output, conv_a.op, f"pyramid.conv{i}a")
            conv_b = self.conv(h, self.alphas[-1][0], 1, f"pyramid.conv{i}b")
            c = int(_weight(conv_a).shape[0])
            if _weight(conv_b).shape[0] != c:
                raise self.fail(
                    conv_b.op,
                    f"{_weight(conv_b).shape[0]} output channels where pyramid.conv{i}b has as "
                    f"many as pyramid.conv{i}a ({c})",
                )
            h = self.leaky(conv_b.op.output, conv_b.op, f"pyramid.conv{i}b")
            after = self.alphas[-1][0]
            for conv in (conv_a, conv_b):
                keep(conv.role, _weight(conv), conv.op.bias, c)
            features.append(h)
            encoder_channels.append(c)
        num_levels = len(features)

        # The decoders, from the coarsest level down to the one whose head is the output.
        decoder_channels: tuple[int, ...] | None = None
        upsampler_channels: int | None = None
        heads: dict[int, _Head] = {}  # by level
        level_input, level = features[-1], num_levels
        while True:
            convs = []
            t = level_input
            for name in ("disp3", "disp4", "disp5", "disp6"):
                role = f"L{level}.estimator.{name}"
                conv = self.conv(t, after, 1, role)
                convs.append(conv)
                keep(role, _weight(conv), conv.op.bias, _weight(conv).shape[0])
                t, after = conv.op.output, conv.op
                if name != "disp6":
                    t = self.leaky(t, after, role)
                    after = self.alphas[-1][0]
            channels = tuple(int(_weight(cv).shape[0]) for cv in convs)
            if decoder_channels is None:
                decoder_channels = channels
            elif channels != decoder_channels:
                bad = next(
                    cv for cv, c in zip(convs, decoder_channels) if _weight(cv).shape[0] != c
                )
                raise self.fail(
                    bad.op,
                    f"decoder L{level} has channels {channels}, but decoder L{num_levels} has "
                    f"{decoder_channels}; every level's decoder has the same widths",
                )
            disp6 = convs[-1].op
            if level == 1:
                break
            users = self.users(t)
            if not any(u.kind == "deconv" for u in users) and (users or t in self.outputs):
                missing = f"L{level - 1}..L1" if level > 2 else "L1"
                raise self.error(
                    f"the graph's output is the disparity of level {level} (the head after "
                    f"{disp6.where}, decoder L{level}): the exporter dropped the decoders a "
                    f"level-{level} output does not need, so {missing} are missing and "
                    "weights.bin needs all of them. Export the level-1 output (model(x, 1), "
                    "resized or not) and convert that; the engine still runs any level"
                )
            up_role = f"L{level}.upsampler"
            ups = [u for u in users if u.kind == "deconv"]
            if len(ups) == 1 and t not in self.outputs:
                # The other readers are this level's output head, if the graph has one.
                others = [u for u in users if u is not ups[0]]
                if others:
                    heads[level] = self.head(t, disp6, level, others)
                up = ups[0]
            else:
                up = self.only_consumer(t, disp6, f"the ConvTranspose {up_role}")
            if up.kind != "deconv":
                raise self.fail(up, f"expected the ConvTranspose {up_role}")
            weight, bias = up.weight, up.bias
            assert weight is not None
            _check_float(up, weight, bias, self.error)
            in_shape = self.shape(t)
            doubled = (in_shape[0], weight.shape[1], 2 * in_shape[2], 2 * in_shape[3])
            if weight.shape[2:] != (2, 2) or tuple(up.strides) != (2, 2) or up.shape != doubled:
                raise self.fail(
                    up,
                    f"kernel {list(weight.shape[2:])}, strides {list(up.strides)}, output "
                    f"{'x'.join(map(str, up.shape))} where {up_role} is a 2x2 stride-2 "
                    "ConvTranspose that doubles the size",
                )
            if bias is not None and bias.shape != (weight.shape[1],):
                raise self.fail(up, f"bias of shape {bias.shape}, expected ({weight.shape[1]},)")
            if upsampler_channels is None:
                upsampler_channels = int(weight.shape[1])
            elif weight.shape[1] != upsampler_channels:
                raise self.fail(
                    up,
                    f"{weight.shape[1]} output channels, but L{num_levels}.upsampler has "
                    f"{upsampler_channels}; every upsampler has the same width",
                )
            self.visit(up)
            keep(up_role, weight, bias, weight.shape[1])
            upsampled = self.leaky(up.output, up, up_role)
            concat = self.only_consumer(
                upsampled,
                self.alphas[-1][0],
                f"a Concat of the level-{level - 1} encoder feature and it",
            )
            below = features[level - 2]
            if concat.kind != "concat" or concat.axis != 1 or len(concat.inputs) != 2:
                raise self.fail(
                    concat,
                    f"expected a Concat (axis 1) of the encoder feature of level {level - 1} "
                    f"and the output of {up_role}",
                )
            if concat.inputs != (below, upsampled):
                reversed_ = concat.inputs == (upsampled, below)
                raise self.fail(
                    concat,
                    f"concatenates {list(concat.inputs)}; expected [encoder feature of level "
                    f"{level - 1} ({below!r}), upsampled ({upsampled!r})] in that order"
                    + (" (the order is reversed)" if reversed_ else ""),
                )
            self.visit(concat)
            level_input, after, level = concat.output, concat, level - 1

        heads[1] = self.head(t, disp6, 1, self.users(t))
        head, scale, output_levels, resize, head_notes = self.outputs_of(heads, num_levels)
        for found in heads.values():
            tensors.update(found.tensors)

        for op in self.ops:
            if id(op) in self.visited:
                continue
            source = op.inputs[0] if op.inputs else "?"
            producer = self.producer.get(source)
            origin = producer.where if producer is not None else f"the input {source!r}"
            raise self.error(
                f"{op.where} is not part of the PyD-Net structure: it reads the output of "
                f"{origin} (an extra branch)"
            )

        alpha_op, alpha = self.alphas[0]
        for op, value in self.alphas:
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise self.fail(
                    op,
                    f"alpha {f32_to_float(value)}: a leaky ReLU's slope is a number in [0, 1] "
                    "(PyD-Net's is 0.2); the file is damaged",
                )
        for op, value in self.alphas[1:]:
            if value != alpha:
                raise self.fail(
                    op,
                    f"alpha {f32_to_float(value)} differs from the first leaky ReLU's "
                    f"({alpha_op.where}: {f32_to_float(alpha)}); PyD-Net has one slope",
                )
        padding, padding_note = self.padding_convention()

        notes = [
            f"{num_levels} levels, encoder {', '.join(map(str, encoder_channels))}, decoders "
            f"{', '.join(map(str, decoder_channels or ()))}, upsamplers "
            f"{upsampler_channels or '-'}",
            padding_note,
            f"leaky ReLU alpha {f32_to_float(alpha)}",
            *head_notes,
        ]
        if missing_bias:
            notes.append(f"no bias (zeros used) in {', '.join(missing_bias)}")
        assert decoder_channels is not None and len(decoder_channels) == 4
        fields = {
            "num_levels": num_levels,
            "encoder_channels": tuple(encoder_channels),
            "decoder_channels": decoder_channels,
            # A 1-level network has no upsampler: the format still stores a width.
            "upsampler_channels": upsampler_channels if upsampler_channels is not None else 8,
            "padding": padding,
            "resize": resize,
            "leaky_alpha": f32_to_float(alpha),
            "output_scale": scale,
            "head": head,
            "output_levels": output_levels,
        }
        return Recognised(fields=fields, tensors=tensors, notes=[n for n in notes if n])

    def head(self, tensor: str, after: Op, level: int, users: list[Op]) -> _Head:
        """The head on ``level``'s disp6 output ``tensor`` (read by ``users``), and the resize
        after it: channel 0 then sigmoid or relu, or a 3x3 stride-1 convolution (of whose
        outputs channel 0 is kept) then a leaky ReLU; then an optional constant scale."""
        if len(users) > 1:
            names = ", ".join(u.where for u in users)
            also = f" and the ConvTranspose L{level}.upsampler" if level > 1 else ""
            raise self.error(
                f"the output of {after.where} feeds {len(users)} nodes ({names}) besides the "
                f"upsampler; expected only the head of level {level}{also}"
            )
        kind = ""
        tensors: dict[str, np.ndarray] = {}
        first = users[0] if users else after
        if users and users[0].kind == "conv":
            role = f"L{level}.estimator.head"
            conv = self.conv(tensor, after, 1, role, op=users[0])
            bias = conv.op.bias
            tensors[f"{role}.weight"] = _weight(conv)[:1]  # the channel kept, checked below
            tensors[f"{role}.bias"] = bias[:1] if bias is not None else np.zeros(1, np.float32)
            kind, tensor = "conv", conv.op.output
        activation_kinds = ("leaky_relu",) if kind == "conv" else ("sigmoid", "relu")
        channels = list(range(self.shape(tensor)[1]))
        has_channel_axis = True
        activations: list[Op] = []
        scale = 1.0
        scale_op = None
        while tensor not in self.outputs:
            users = self.users(tensor)
            if len(users) > 1:
                self.only_consumer(tensor, self.producer[tensor], "the disparity head")
            if not users or users[0].kind not in ("slice", "reshape", "mul", *activation_kinds):
                break
            op = self.current = users[0]
            shape = self.shape(tensor)
            if op.kind == "slice":
                if not has_channel_axis:
                    raise self.fail(op, "slices a 3-D tensor in the head")
                for axis, picked in sorted(op.select.items()):
                    if axis == 1:
                        channels = [channels[j] for j in picked]
                    elif not _whole(picked, shape[axis]):
                        raise self.fail(op, f"slices axis {axis}; the head only selects channels")
                if len(op.shape) < len(shape):  # the selected axis is dropped
                    if len(channels) != 1:
                        raise self.fail(op, "drops an axis of several entries in the head")
                    has_channel_axis = False
            elif op.kind == "reshape":
                squeezed = shape[:1] + shape[2:]
                if has_channel_axis and len(channels) == 1 and op.shape == squeezed:
                    has_channel_axis = False
                elif not has_channel_axis and op.shape == (*shape[:1], 1, *shape[1:]):
                    has_channel_axis = True
                else:
                    raise self.fail(
                        op,
                        f"reshapes {'x'.join(map(str, shape))} to "
                        f"{'x'.join(map(str, op.shape))} in the head; only the channel axis may "
                        "be removed and restored",
                    )
            elif op.kind in activation_kinds:
                if activations:
                    raise self.fail(
                        op, f"a second activation in the head (after {activations[0].where})"
                    )
                if op.kind == "leaky_relu":  # the network's one slope, checked with the others
                    self.alphas.append((op, float(np.float32(op.alpha))))
                activations.append(op)
            else:  # mul
                if not activations or scale_op is not None:
                    raise self.fail(op, "expected the head's scale after its activation")
                value = op.scale
                assert value is not None
                if value.size != 1 or not np.isfinite(value).all() or float(value.flat[0]) <= 0:
                    raise self.fail(
                        op,
                        f"multiplies by {value.reshape(-1)[:4]} (shape {value.shape}); the "
                        "head's scale is one positive constant",
                    )
                if op.shape != shape:
                    raise self.fail(op, "the scale changes the tensor's shape")
                scale = f32_to_float(float(value.flat[0]))
                scale_op = op
            self.visit(op)
            tensor = op.output
        if not activations:
            nxt = self.users(tensor)
            where = nxt[0].where if nxt else f"the graph output {tensor!r}"
            expected = (
                "a leaky ReLU after the head's convolution"
                if kind == "conv"
                else "the disparity head: channel 0 (Slice), then Sigmoid (x scale) or Relu "
                "(x scale), or a 3x3 convolution and a leaky ReLU"
            )
            raise self.error(f"{where}: expected {expected} after {after.where}")
        if channels != [0] or not has_channel_axis:
            raise self.fail(
                activations[0],
                f"the head reads channels {channels[:8]} of the level-{level} "
                f"{'head convolution' if kind == 'conv' else 'disp6 output'}; PyD-Net's output "
                "is channel 0 (N x 1 x H x W)",
            )
        kind = kind or activations[0].kind
        resize, note = self.tail(tensor, level)
        return _Head(kind, scale, first, tensors, resize, note)

    def outputs_of(
        self, heads: dict[int, _Head], num_levels: int
    ) -> tuple[str, float, int | None, str | None, list[str]]:
        """(head, scale, output_levels, resize, notes) of the heads found, which must be those
        of levels 1..n, all alike."""
        levels = sorted(heads)
        n = levels[-1]
        if levels != list(range(1, n + 1)):
            missing = ", ".join(str(k) for k in range(1, n + 1) if k not in heads)
            raise self.error(
                f"the graph outputs levels {levels} but not {missing}; a model's outputs are "
                f"levels 1..n (here 1..{n})"
            )
        one = heads[1]
        for level in levels[1:]:
            h = heads[level]
            if (h.kind, h.scale, h.resize) != (one.kind, one.scale, one.resize):
                raise self.fail(
                    h.first,
                    f"the output of level {level} has head {h.kind} x {h.scale:g} and resize "
                    f"{h.resize}, level 1's {one.kind} x {one.scale:g} and {one.resize}; a "
                    "model has one head",
                )
        # A disparity head has no weights, so every level has an output; a conv head has the
        # levels whose convolution the graph holds.
        output_levels = n if one.kind == "conv" and n < num_levels else None
        outputs = f"levels 1..{n}" if n > 1 else "level 1"
        notes = [f"head {one.kind} x {one.scale:g} at {outputs}"]
        return (
            one.kind,
            one.scale,
            output_levels,
            one.resize,
            notes + [heads[k].note for k in levels],
        )

    def tail(self, tensor: str, level: int) -> tuple[str | None, str]:
        """The optional resize after a head: (resize convention or None, note)."""
        shape = self.shape(tensor)
        if tensor in self.outputs:
            return None, f"output: level {level} at its own resolution {shape[2]}x{shape[3]}"
        op = self.only_consumer(
            tensor, self.producer[tensor], "a Resize to the input size or the graph output"
        )
        if op.kind == "resize":
            if op.shape[:2] != shape[:2]:
                raise self.fail(op, "resizes the batch or channel axis")
            transform = op.transform
            if transform in _HALF_PIXEL:
                if transform == "pytorch_half_pixel" and 1 in op.shape[2:]:
                    raise self.fail(
                        op,
                        "pytorch_half_pixel to a size of 1 is not the engine's half-pixel resize",
                    )
                resize, how = "half_pixel", f"Resize {transform}"
            elif transform == "asymmetric":
                resize, how = "tf_legacy", "Resize asymmetric"
            else:
                raise self.fail(
                    op,
                    f"coordinate_transformation_mode {transform!r}; the engine resizes with "
                    "half_pixel / pytorch_half_pixel (PyTorch) or asymmetric (TF1 "
                    "resize_images); align_corners is only recognised in torch_reference's "
                    "Pad(edge) -> Resize -> Slice form of the TF1 resize",
                )
            self.visit(op)
            final, out_hw = op.output, op.shape[2:]
        elif op.kind == "pad":
            final, out_hw = self.legacy_resize(op)
            resize = "tf_legacy"
            how = "Pad edge + Resize align_corners + crop, torch_reference's TF1"
        else:
            raise self.fail(op, "expected a Resize (or the graph output) after the disparity head")
        if final not in self.outputs:
            users = self.users(final)
            name = users[0].where if users else repr(final)
            raise self.error(f"{name}: expected the graph output after the resize")
        full = " (the input size)" if tuple(out_hw) == tuple(self.input_shape[2:]) else ""
        return resize, (
            f"resize {resize} ({how}); output: level {level} resized to {out_hw[0]}x{out_hw[1]}"
            f"{full}"
        )

    def legacy_resize(self, pad: Op) -> tuple[str, tuple[int, ...]]:
        """Pad(edge, one row and column at the bottom right) -> Resize(align_corners) to
        (h + 1, w + 1) -> Slice [:h, :w]: exactly TF1's legacy bilinear resize to (h, w)."""
        if pad.mode != "edge" or pad.amounts != ((0, 0), (0, 0), (0, 1), (0, 1)):
            raise self.fail(
                pad,
                "a Pad after the head; only torch_reference's TF1 resize (edge mode, one row "
                f"and column at the bottom right) is recognised, got mode {pad.mode!r} and pads "
                f"{[tuple(a) for a in pad.amounts]}",
            )
        self.visit(pad)
        resize = self.only_consumer(pad.output, pad, "a Resize (align_corners)")
        if resize.kind != "resize":
            raise self.fail(resize, "expected a Resize after the edge Pad")
        out = resize.shape
        if resize.transform != "align_corners" or out[:2] != pad.shape[:2]:
            raise self.fail(
                resize,
                f"coordinate_transformation_mode {resize.transform!r} after an edge Pad; "
                "torch_reference's TF1 resize uses align_corners on the padded map",
            )
        self.visit(resize)
        t = resize.output
        shape = list(out)
        crops: list[Op] = []
        while t not in self.outputs:
            op = self.only_consumer(t, resize, "the Slice that crops the resized map")
            if op.kind != "slice":
                break
            for axis, picked in sorted(op.select.items()):
                if not _whole(picked, len(picked)) or (axis < 2 and len(picked) != shape[axis]):
                    raise self.fail(
                        op,
                        f"slices axis {axis}; the crop after torch_reference's TF1 resize keeps "
                        "the first rows and columns",
                    )
                shape[axis] = len(picked)
            if len(op.shape) != len(shape):
                raise self.fail(op, "drops an axis in the crop after the resize")
            crops.append(op)
            self.visit(op)
            t = op.output
        if tuple(shape[2:]) != (out[2] - 1, out[3] - 1):
            where = crops[-1] if crops else resize
            raise self.fail(
                where,
                f"the map resized to {out[2]}x{out[3]} is cropped to {shape[2]}x{shape[3]}; "
                f"torch_reference's TF1 resize crops one row and one column "
                f"({out[2] - 1}x{out[3] - 1})",
            )
        return t, (shape[2], shape[3])

    def padding_convention(self) -> tuple[str | None, str]:
        """'torch' or 'tf_same' from the effective pads of every convolution, or None when
        both conventions pad alike at this input size."""
        candidates = {"torch", "tf_same"}
        decided_by: _Conv | None = None
        for conv in self.convs:
            self.current = conv.op
            top, bottom = tf_same_pads(conv.input_hw[0], 3, conv.stride)
            left, right = tf_same_pads(conv.input_hw[1], 3, conv.stride)
            fits = set()
            if conv.pads == (1, 1, 1, 1):
                fits.add("torch")
            if conv.pads == (top, left, bottom, right):
                fits.add("tf_same")
            source = "Conv pads" if conv.pad is None else f"{conv.pad.where} + Conv pads"
            if not fits:
                raise self.error(
                    f"{_role(conv)}: its effective pads (top, left, bottom, right) = {conv.pads} "
                    f"({source}) on a {conv.input_hw[0]}x{conv.input_hw[1]} input match neither "
                    f"PyTorch's (1, 1, 1, 1) nor TensorFlow 'SAME' ({top}, {left}, {bottom}, "
                    f"{right})"
                )
            if not fits & candidates:
                other = decided_by.role if decided_by is not None else "the earlier convolutions"
                raise self.error(
                    f"{_role(conv)}: pads {conv.pads} are {' / '.join(fits)} padding, but "
                    f"{other} uses {' / '.join(sorted(candidates))}; PyD-Net pads every "
                    "convolution the same way"
                )
            if len(fits & candidates) < len(candidates):
                decided_by = conv
            candidates &= fits
        if len(candidates) == 1:
            padding = next(iter(candidates))
            return padding, f"padding {padding} (from the stride-2 convolutions' pads)"
        return None, ""


def recognise(graph: OpGraph, error: type[ConversionError] = ConversionError) -> Recognised:
    """The PyD-Net in ``graph``, or ``error`` naming the op that does not fit."""
    return Recogniser(graph, error).run()


def _weight(conv: _Conv) -> np.ndarray:
    assert conv.op.weight is not None
    return conv.op.weight


def _role(conv: _Conv) -> str:
    """A convolution named for messages, with the weights.bin tensor it would be."""
    if conv.op.name == conv.role:
        return conv.op.where
    return f"{conv.op.where}, which would be {conv.role},"


def _fuse(ops: list[Op], outputs: frozenset[str]) -> list[Op]:
    """The op list with ``maximum(x, mul(x, a))`` as ``leaky_relu(a)`` and an ``add`` of a
    per-channel constant that is all a conv's or deconv's output feeds as its bias."""
    users: dict[str, list[Op]] = {}
    for op in ops:
        for name in dict.fromkeys(op.inputs):
            users.setdefault(name, []).append(op)
    producer = {op.output: op for op in ops}
    dropped: set[int] = set()
    replaced: dict[int, Op] = {}
    for op in ops:
        if op.kind == "maximum" and len(op.inputs) == 2:
            for x, m in (op.inputs, op.inputs[::-1]):
                mul = producer.get(m)
                if (
                    mul is not None
                    and mul.kind == "mul"
                    and mul.inputs == (x,)
                    and users[m] == [op]
                    and m not in outputs
                    and mul.scale is not None
                    and mul.scale.size == 1
                    and 0.0 <= float(mul.scale.flat[0]) <= 1.0
                ):
                    alpha = float(mul.scale.flat[0])
                    replaced[id(op)] = dataclasses.replace(
                        op, kind="leaky_relu", inputs=(x,), alpha=alpha
                    )
                    dropped.add(id(mul))
                    break
        elif op.kind == "add" and len(op.inputs) == 1 and op.bias is not None:
            conv = producer.get(op.inputs[0])
            if (
                conv is None
                or conv.kind not in ("conv", "deconv")
                or users[conv.output] != [op]
                or conv.output in outputs
                or op.bias.shape != (conv.shape[1],)
            ):
                continue
            bias = op.bias if conv.bias is None else conv.bias + op.bias
            replaced[id(conv)] = dataclasses.replace(
                conv, bias=bias, output=op.output, shape=op.shape
            )
            dropped.add(id(op))
    return [replaced.get(id(op), op) for op in ops if id(op) not in dropped]
