"""Reading and writing ``weights.bin`` (format version 1, see docs/weights-format.md).

This module needs only numpy (and the C library's size limit and format version, read from it): it
builds the bundled model at inference time and checks files in tests and tools. The C library has
its own reader; ``decode_weights`` here is an independent one that refuses the same files.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .constants import FORMAT_VERSION, MAX_INPUT_SIDE
from .errors import InvalidInputError, WeightsFormatError, WeightsIOError, shown
from .files import FileTooLargeError, NotRegularFileError, read_regular_file, write_atomically

__all__ = [
    "FORMAT_VERSION",
    "HEADS",
    "MAGIC",
    "OUTPUTS",
    "Descriptor",
    "TensorReport",
    "WeightsFormatError",
    "check_tensors",
    "decode_weights",
    "describe_architecture",
    "encode_weights",
    "expected_shapes",
    "f32_to_float",
    "inspect_tensors",
    "parameter_count",
    "random_state",
    "read_weights",
    "read_weights_file",
    "size_pair",
    "tf_same_pads",
    "write_weights",
]

MAGIC = b"PYDNETWB"
HEADER_SIZE = 128
ENTRY_SIZE = 96
ALIGNMENT = 64
MAX_LEVELS = 8
MAX_CHANNELS = 4096
NAME_SIZE = 48
DTYPE_FLOAT32 = 1
FLAG_UNTRAINED = 1
FLAG_RELU_HEAD = 2
FLAG_CONV_HEAD = 4
# Bits 4-7 of flags: the number of levels with an output (levels 1..n), 0 for all of them.
OUTPUT_LEVELS_SHIFT = 4
OUTPUT_LEVELS_MASK = 0xF << OUTPUT_LEVELS_SHIFT

# The conventions of the format, in the order of their stored values (pydnet_padding and
# pydnet_resize in csrc/include/pydnet.h): every module takes them from here.
PADDINGS = ("torch", "tf_same")
RESIZES = ("half_pixel", "tf_legacy")
# The head on the last decoder layer (disp6): output_scale * sigmoid(x) of its channel 0 (PyD-Net,
# IROS 2018), output_scale * max(x, 0) of it (PyDNet2, T-ITS, with output_scale 1), or
# output_scale * leaky_relu(conv3x3(disp6) + b), a 3x3 convolution to one channel (mobile
# PyDNet++, with output_scale 1).
HEADS = ("sigmoid", "relu", "conv")
# What a head's output means: a disparity as a fraction of the image width (larger is nearer),
# or a depth up to an unknown scale and shift (larger is farther).
OUTPUTS = {"sigmoid": "disparity", "relu": "disparity", "conv": "relative_depth"}

# Preamble (bytes 0-31): magic, version, header_size, file_size, checksum, reserved.
_PREAMBLE = struct.Struct("<8sIIQII")
# Descriptor (bytes 32-127): num_levels, encoder_channels[8], decoder_channels[4],
# upsampler_channels, padding, resize, leaky_alpha, output_scale, input_height, input_width,
# flags, tensor_count, tensor_table_offset.
_DESCRIPTOR = struct.Struct("<I8I4IIIIffIIIIQ")
# Tensor table entry: name[48], dtype, ndim, shape[4], data_offset, nbytes, reserved[8].
_ENTRY = struct.Struct("<48sII4IQQ8s")

assert _PREAMBLE.size + _DESCRIPTOR.size == HEADER_SIZE
assert _ENTRY.size == ENTRY_SIZE


def tf_same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow 'SAME' padding (the tf_same convention) of one spatial dimension: (before,
    after). out = ceil(size / stride); total = max((out - 1) * stride + kernel - size, 0);
    floor(total / 2) before, the rest after."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def size_pair(value: object) -> tuple[int, int] | None:
    """``value`` as a (height, width) pair of ints if it is a tuple or list of two integers,
    else None (the range is the caller's to check)."""
    if isinstance(value, (tuple, list)) and len(value) == 2 and all(_is_int(s) for s in value):
        return int(value[0]), int(value[1])
    return None


@dataclass(frozen=True)
class Descriptor:
    """The architecture of a PyD-Net model, as stored in the weights.bin header.

    The defaults are PyD-Net (IROS 2018). ``padding`` and ``resize`` select the conventions of
    the framework the weights were trained with; ``untrained`` marks a random initialisation;
    ``head`` is "sigmoid" (disparity = output_scale * sigmoid(x), PyD-Net), "relu"
    (output_scale * max(x, 0), PyDNet2) or "conv" (relative depth = output_scale *
    leaky_relu(conv3x3(disp6)), mobile PyDNet++). ``output_levels`` is the number of levels with
    an output, levels 1..output_levels (None: every level); a conv head has weights for those.
    """

    num_levels: int = 6
    encoder_channels: tuple[int, ...] = (16, 32, 64, 96, 128, 192)
    decoder_channels: tuple[int, int, int, int] = (96, 64, 32, 8)
    upsampler_channels: int = 8
    padding: str = "torch"
    resize: str = "half_pixel"
    leaky_alpha: float = 0.2
    output_scale: float = 0.3
    input_height: int = 256
    input_width: int = 512
    untrained: bool = False
    head: str = "sigmoid"
    output_levels: int | None = None

    def __post_init__(self) -> None:
        # Accept lists and numpy integers, store plain tuples of int (hashable, comparable).
        for name in ("encoder_channels", "decoder_channels"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise InvalidInputError(f"{name} must be a sequence of integers, got {value!r}")
            items = tuple(value)
            if not all(_is_int(c) for c in items):
                raise InvalidInputError(f"{name} must contain integers only, got {items!r}")
            object.__setattr__(self, name, tuple(int(c) for c in items))
        for name in ("num_levels", "upsampler_channels", "input_height", "input_width"):
            value = getattr(self, name)
            if not _is_int(value):
                raise InvalidInputError(f"{name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))

        if not 1 <= self.num_levels <= MAX_LEVELS:
            raise InvalidInputError(
                f"num_levels must be between 1 and {MAX_LEVELS}, got {self.num_levels}"
            )
        if len(self.encoder_channels) != self.num_levels:
            raise InvalidInputError(
                f"encoder_channels must have num_levels = {self.num_levels} entries, "
                f"got {len(self.encoder_channels)}: {self.encoder_channels}"
            )
        if len(self.decoder_channels) != 4:
            raise InvalidInputError(
                f"decoder_channels must have 4 entries (disp3..disp6), got {self.decoder_channels}"
            )
        channels = {
            "encoder_channels": self.encoder_channels,
            "decoder_channels": self.decoder_channels,
            "upsampler_channels": (self.upsampler_channels,),
        }
        for name, values in channels.items():
            for c in values:
                if not 1 <= c <= MAX_CHANNELS:
                    raise InvalidInputError(
                        f"{name} must be between 1 and {MAX_CHANNELS}, got {c} in {values}"
                    )
        if self.padding not in PADDINGS:
            raise InvalidInputError(f"padding must be one of {PADDINGS}, got {self.padding!r}")
        if self.resize not in RESIZES:
            raise InvalidInputError(f"resize must be one of {RESIZES}, got {self.resize!r}")
        for name in ("leaky_alpha", "output_scale"):
            value = getattr(self, name)
            if not isinstance(value, (int, float, np.floating)) or isinstance(value, bool):
                raise InvalidInputError(f"{name} must be a number, got {value!r}")
            object.__setattr__(self, name, float(value))
        # The format leaves these two ranges open; these are the ones this package enforces.
        # Both are stored as float32, so they are checked as float32 (1e-50 would become 0).
        with np.errstate(over="ignore", under="ignore"):
            alpha32, scale32 = np.float32(self.leaky_alpha), np.float32(self.output_scale)
        if not (np.isfinite(alpha32) and 0.0 <= alpha32 <= 1.0):
            raise InvalidInputError(f"leaky_alpha must be between 0 and 1, got {self.leaky_alpha}")
        if not (np.isfinite(scale32) and scale32 > 0.0):
            raise InvalidInputError(
                f"output_scale must be positive and finite as a float32, got {self.output_scale}"
            )
        multiple = 2**self.num_levels
        for name in ("input_height", "input_width"):
            value = getattr(self, name)
            if value <= 0 or value % multiple != 0 or value > MAX_INPUT_SIDE:
                raise InvalidInputError(
                    f"{name} must be a positive multiple of 2**num_levels = {multiple}, at most "
                    f"{MAX_INPUT_SIDE}, got {value}"
                )
        if not isinstance(self.untrained, (bool, np.bool_)):
            raise InvalidInputError(f"untrained must be a bool, got {self.untrained!r}")
        object.__setattr__(self, "untrained", bool(self.untrained))
        if self.head not in HEADS:
            raise InvalidInputError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.output_levels is not None:
            levels = self.output_levels
            if not _is_int(levels) or not 1 <= levels <= self.num_levels:
                raise InvalidInputError(
                    f"output_levels must be between 1 and num_levels = {self.num_levels}, or "
                    f"None for every level, got {levels!r}"
                )
            # Every level is None, one spelling of it (descriptors compare equal).
            object.__setattr__(
                self, "output_levels", None if levels == self.num_levels else int(levels)
            )

    @property
    def levels_with_output(self) -> int:
        """Levels 1..levels_with_output have an output."""
        return self.num_levels if self.output_levels is None else self.output_levels

    @property
    def output(self) -> str:
        """What the output means: "disparity" or "relative_depth" (see OUTPUTS)."""
        return OUTPUTS[self.head]


def expected_shapes(desc: Descriptor) -> dict[str, tuple[int, ...]]:
    """The name and shape of every tensor of ``desc``, in the canonical (file) order.

    The pyramid first (conv1a .. conv{L}b, weight then bias), then for each level k from
    num_levels down to 1 its estimator (disp3 .. disp6, then a conv head's ``head`` if k has an
    output) and, for k >= 2, its upsampler.
    """
    shapes: dict[str, tuple[int, ...]] = {}
    enc = (3, *desc.encoder_channels)
    d0, d1, d2, d3 = desc.decoder_channels
    u = desc.upsampler_channels
    for i in range(1, desc.num_levels + 1):
        shapes[f"pyramid.conv{i}a.weight"] = (enc[i], enc[i - 1], 3, 3)
        shapes[f"pyramid.conv{i}a.bias"] = (enc[i],)
        shapes[f"pyramid.conv{i}b.weight"] = (enc[i], enc[i], 3, 3)
        shapes[f"pyramid.conv{i}b.bias"] = (enc[i],)
    for k in range(desc.num_levels, 0, -1):
        c_in = enc[k] if k == desc.num_levels else enc[k] + u
        prefix = f"L{k}.estimator"
        for name, (c_out, c_prev) in zip(
            ("disp3", "disp4", "disp5", "disp6"), ((d0, c_in), (d1, d0), (d2, d1), (d3, d2))
        ):
            shapes[f"{prefix}.{name}.weight"] = (c_out, c_prev, 3, 3)
            shapes[f"{prefix}.{name}.bias"] = (c_out,)
        if desc.head == "conv" and k <= desc.levels_with_output:
            shapes[f"{prefix}.head.weight"] = (1, d3, 3, 3)
            shapes[f"{prefix}.head.bias"] = (1,)
        if k >= 2:
            shapes[f"L{k}.upsampler.weight"] = (d3, u, 2, 2)
            shapes[f"L{k}.upsampler.bias"] = (u,)
    return shapes


def parameter_count(desc: Descriptor) -> int:
    """The number of float parameters of ``desc``."""
    return sum(math.prod(shape) for shape in expected_shapes(desc).values())


def _fmt_shape(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(str(int(s)) for s in shape) + ")"


@dataclass
class TensorReport:
    """The result of ``inspect_tensors``: the arrays that passed, and every problem found."""

    arrays: dict[str, np.ndarray]  # little-endian float32, canonical order, the valid ones only
    missing: list[str]
    unexpected: list[str]
    problems: dict[str, str]  # tensor name -> what is wrong with it

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.problems)

    def lines(self) -> list[str]:
        """One line per problem (at most MAX_PROBLEM_LINES), for an error message."""
        out: list[str] = []
        if self.missing:
            out.append(f"missing tensors ({len(self.missing)}): {name_list(self.missing)}")
        if self.unexpected:
            out.append(f"unexpected tensors ({len(self.unexpected)}): {name_list(self.unexpected)}")
        out.extend(f"{shown_name(name)}: {problem}" for name, problem in self.problems.items())
        return capped_lines(out)


# How much of a model's problems an error message lists: a file with 200,000 stray tensors gave
# a message of 40 MB.
MAX_LISTED_NAMES = 12
MAX_PROBLEM_LINES = 20


def shown_name(name: object, limit: int = 120) -> str:
    """A tensor name from a file, for a message: as it is if printable and short, else its repr
    cut to ``limit`` characters (a name can hold a newline or a terminal escape)."""
    text = shown(name)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def name_list(names: Sequence[object]) -> str:
    """Names for a message: the first MAX_LISTED_NAMES, then how many more."""
    shown = ", ".join(shown_name(n) for n in names[:MAX_LISTED_NAMES])
    more = len(names) - MAX_LISTED_NAMES
    return shown + (f", and {more} more" if more > 0 else "")


def capped_lines(lines: Sequence[str]) -> list[str]:
    """The first MAX_PROBLEM_LINES of ``lines``, then how many more."""
    if len(lines) <= MAX_PROBLEM_LINES:
        return list(lines)
    return [*lines[:MAX_PROBLEM_LINES], f"... and {len(lines) - MAX_PROBLEM_LINES} more problems"]


def describe_architecture(desc: Descriptor) -> str:
    """The channel counts of ``desc``, for error messages."""
    return (
        f"num_levels={desc.num_levels}, encoder_channels={desc.encoder_channels}, "
        f"decoder_channels={desc.decoder_channels}, upsampler_channels={desc.upsampler_channels}"
    )


def inspect_tensors(tensors: Mapping[str, object], desc: Descriptor) -> TensorReport:
    """Compares ``tensors`` with ``expected_shapes(desc)`` without raising: names, dtypes
    (floating point), shapes and finiteness after conversion to float32."""
    if not isinstance(tensors, Mapping):
        raise InvalidInputError(
            f"tensors must be a mapping from tensor name to array, got {type(tensors).__name__}"
        )
    shapes = expected_shapes(desc)
    report = TensorReport(
        arrays={},
        missing=[n for n in shapes if n not in tensors],
        unexpected=[str(n) for n in tensors if n not in shapes],
        problems={},
    )
    for name, shape in shapes.items():
        if name not in tensors:
            continue
        try:
            array = np.asarray(tensors[name])
        except Exception as exc:  # anything numpy cannot turn into an array
            report.problems[name] = f"cannot be read as an array ({exc})"
            continue
        if array.dtype.kind != "f":
            report.problems[name] = f"expected floating-point values, got dtype {array.dtype}"
            continue
        if array.shape != shape:
            report.problems[name] = f"got {_fmt_shape(array.shape)} expected {_fmt_shape(shape)}"
            continue
        with np.errstate(over="ignore"):
            array32 = np.ascontiguousarray(array, dtype="<f4")
        bad = int(np.count_nonzero(~np.isfinite(array32)))
        if bad:
            report.problems[name] = f"{bad} NaN or infinite value(s) (as float32)"
            continue
        report.arrays[name] = array32
    return report


def check_tensors(tensors: Mapping[str, object], desc: Descriptor) -> dict[str, np.ndarray]:
    """Checks ``tensors`` against ``desc`` and returns them as little-endian float32 arrays in
    the canonical order.

    Raises InvalidInputError (a ValueError) listing every missing and unexpected name, every
    shape mismatch (``name: got (..) expected (..)``), every value that is not a floating-point
    array and every tensor with a NaN or infinite value.
    """
    report = inspect_tensors(tensors, desc)
    if not report.ok:
        raise InvalidInputError(
            f"the tensors do not match the PyD-Net architecture ({describe_architecture(desc)}):"
            "\n  " + "\n  ".join(report.lines())
        )
    return report.arrays


def _align(offset: int) -> int:
    return (offset + ALIGNMENT - 1) // ALIGNMENT * ALIGNMENT


def encode_weights(tensors: Mapping[str, object], desc: Descriptor) -> bytes:
    """The weights.bin image of ``tensors`` (names and shapes as ``expected_shapes(desc)``)."""
    if not isinstance(desc, Descriptor):
        raise InvalidInputError(f"desc must be a Descriptor, got {type(desc).__name__}")
    arrays = check_tensors(tensors, desc)
    count = len(arrays)
    table_end = HEADER_SIZE + ENTRY_SIZE * count
    entries: list[bytes] = []
    offsets: list[int] = []
    offset = _align(table_end)
    for name, array in arrays.items():
        shape = tuple(array.shape) + (0,) * (4 - array.ndim)
        entries.append(
            _ENTRY.pack(
                name.encode("ascii"),
                DTYPE_FLOAT32,
                array.ndim,
                *shape,
                offset,
                array.nbytes,
                bytes(8),
            )
        )
        offsets.append(offset)
        offset = _align(offset + array.nbytes)
    last = list(arrays.values())[-1]
    file_size = offsets[-1] + last.nbytes

    buffer = bytearray(file_size)
    encoder = tuple(desc.encoder_channels) + (0,) * (MAX_LEVELS - desc.num_levels)
    buffer[_PREAMBLE.size : HEADER_SIZE] = _DESCRIPTOR.pack(
        desc.num_levels,
        *encoder,
        *desc.decoder_channels,
        desc.upsampler_channels,
        PADDINGS.index(desc.padding),
        RESIZES.index(desc.resize),
        desc.leaky_alpha,
        desc.output_scale,
        desc.input_height,
        desc.input_width,
        _flags(desc),
        count,
        HEADER_SIZE,
    )
    buffer[HEADER_SIZE:table_end] = b"".join(entries)
    for start, array in zip(offsets, arrays.values()):
        buffer[start : start + array.nbytes] = array.tobytes()
    checksum = zlib.crc32(memoryview(buffer)[_PREAMBLE.size :])
    buffer[: _PREAMBLE.size] = _PREAMBLE.pack(
        MAGIC, FORMAT_VERSION, HEADER_SIZE, file_size, checksum, 0
    )
    return bytes(buffer)


def _flags(desc: Descriptor) -> int:
    """The descriptor's flags word; every level having an output is 0 in bits 4-7, as in the
    files from before output levels."""
    head = {"sigmoid": 0, "relu": FLAG_RELU_HEAD, "conv": FLAG_CONV_HEAD}[desc.head]
    levels = desc.output_levels or 0
    return (FLAG_UNTRAINED if desc.untrained else 0) | head | levels << OUTPUT_LEVELS_SHIFT


def write_weights(
    path: str | os.PathLike[str], tensors: Mapping[str, object], desc: Descriptor
) -> None:
    """Writes a weights.bin file atomically: a complete file or none at all appears at ``path``."""
    write_atomically(path, encode_weights(tensors, desc))


def f32_to_float(value: float) -> float:
    """The shortest decimal that rounds to the same float32, so that 0.2 reads back as 0.2."""
    return float(np.format_float_positional(np.float32(value), unique=True, trim="0"))


def _format_error(status: str, message: str) -> WeightsFormatError:
    return WeightsFormatError(message, status)


def _descriptor_error(message: str) -> WeightsFormatError:
    return WeightsFormatError(message, "PYDNET_ERROR_BAD_DESCRIPTOR")


def _tensor_error(message: str) -> WeightsFormatError:
    return WeightsFormatError(message, "PYDNET_ERROR_BAD_TENSOR")


def decode_weights(
    data: bytes | bytearray | memoryview,
) -> tuple[Descriptor, dict[str, np.ndarray]]:
    """Reads a weights.bin image, checking everything the C loader checks.

    Returns the descriptor and the tensors (float32 arrays, in the canonical order). Raises
    WeightsFormatError (a WeightsError, so a ValueError) naming the problem; its ``status`` is
    the C status name.
    """
    view = memoryview(data).cast("B")
    size = len(view)
    if size < HEADER_SIZE:
        raise _format_error(
            "PYDNET_ERROR_TRUNCATED",
            f"truncated: {size} bytes is less than the {HEADER_SIZE}-byte header of a weights.bin",
        )
    magic, version, header_size, file_size, checksum, reserved = _PREAMBLE.unpack_from(view, 0)
    if magic != MAGIC:
        raise _format_error(
            "PYDNET_ERROR_BAD_MAGIC",
            f"bad magic {magic!r}: not a weights.bin file (expected {MAGIC!r})",
        )
    if version != FORMAT_VERSION:
        raise _format_error(
            "PYDNET_ERROR_BAD_VERSION",
            f"format version {version} is not supported (this reader reads version "
            f"{FORMAT_VERSION}); convert the checkpoint again with this package's tools/convert.py",
        )
    if header_size != HEADER_SIZE:
        raise _descriptor_error(f"header_size is {header_size}, expected {HEADER_SIZE}")
    if reserved != 0:
        raise _descriptor_error(f"the preamble's reserved field is {reserved}, expected 0")
    if size < file_size:
        raise _format_error(
            "PYDNET_ERROR_TRUNCATED",
            f"truncated: the file has {size} bytes but its header says file_size = {file_size}",
        )
    if size > file_size:
        raise _descriptor_error(
            f"the file has {size} bytes, more than its header's file_size = {file_size}"
        )
    actual = zlib.crc32(view[_PREAMBLE.size :])
    if actual != checksum:
        raise _format_error(
            "PYDNET_ERROR_CHECKSUM",
            f"checksum mismatch: the header says CRC-32 0x{checksum:08x}, the contents give "
            f"0x{actual:08x}; the file is corrupt",
        )

    fields = _DESCRIPTOR.unpack_from(view, _PREAMBLE.size)
    num_levels = fields[0]
    encoder_all = fields[1:9]
    decoder = fields[9:13]
    (upsampler, padding, resize, alpha, scale, height, width, flags, count, table_offset) = fields[
        13:
    ]
    if not 1 <= num_levels <= MAX_LEVELS:
        raise _descriptor_error(f"num_levels is {num_levels}, must be between 1 and {MAX_LEVELS}")
    if any(c != 0 for c in encoder_all[num_levels:]):
        raise _descriptor_error(
            f"encoder_channels {encoder_all} has non-zero entries past num_levels = {num_levels}"
        )
    if padding >= len(PADDINGS):
        raise _descriptor_error(f"padding is {padding}, must be 0 (torch) or 1 (tf_same)")
    if resize >= len(RESIZES):
        raise _descriptor_error(f"resize is {resize}, must be 0 (half_pixel) or 1 (tf_legacy)")
    if flags & ~(FLAG_UNTRAINED | FLAG_RELU_HEAD | FLAG_CONV_HEAD | OUTPUT_LEVELS_MASK):
        raise _descriptor_error(
            f"flags is 0x{flags:x}: only bits 0 (untrained), 1 (relu head), 2 (conv head) and "
            "4-7 (output levels) are defined"
        )
    if flags & FLAG_RELU_HEAD and flags & FLAG_CONV_HEAD:
        raise _descriptor_error(f"flags is 0x{flags:x}: a relu head and a conv head at once")
    output_levels = (flags & OUTPUT_LEVELS_MASK) >> OUTPUT_LEVELS_SHIFT
    if output_levels > num_levels:
        raise _descriptor_error(
            f"flags give {output_levels} output levels, more than num_levels = {num_levels}"
        )
    try:
        desc = Descriptor(
            num_levels=num_levels,
            encoder_channels=tuple(encoder_all[:num_levels]),
            decoder_channels=tuple(decoder),
            upsampler_channels=upsampler,
            padding=PADDINGS[padding],
            resize=RESIZES[resize],
            leaky_alpha=f32_to_float(alpha),
            output_scale=f32_to_float(scale),
            input_height=height,
            input_width=width,
            untrained=bool(flags & FLAG_UNTRAINED),
            head="relu"
            if flags & FLAG_RELU_HEAD
            else "conv"
            if flags & FLAG_CONV_HEAD
            else "sigmoid",
            output_levels=output_levels or None,
        )
    except InvalidInputError as exc:
        raise _descriptor_error(f"bad descriptor: {exc}") from None
    shapes = expected_shapes(desc)
    if count != len(shapes):
        raise _descriptor_error(
            f"tensor_count is {count}, but this architecture has {len(shapes)} tensors"
        )
    if table_offset != HEADER_SIZE:
        raise _descriptor_error(f"tensor_table_offset is {table_offset}, expected {HEADER_SIZE}")
    table_end = HEADER_SIZE + ENTRY_SIZE * count
    if table_end > file_size:
        raise _format_error(
            "PYDNET_ERROR_TRUNCATED",
            f"the tensor table ({count} entries) ends at byte {table_end}, past the end of the "
            f"file ({file_size} bytes)",
        )

    ranges: list[tuple[int, int, str]] = []
    found: dict[str, tuple[int, int]] = {}
    for index in range(count):
        entry_offset = HEADER_SIZE + ENTRY_SIZE * index
        raw_name, dtype, ndim, s0, s1, s2, s3, data_offset, nbytes, entry_reserved = (
            _ENTRY.unpack_from(view, entry_offset)
        )
        where = f"tensor table entry {index}"
        nul = raw_name.find(b"\0")
        if nul < 0:
            raise _tensor_error(f"{where}: the name is not NUL-terminated within {NAME_SIZE} bytes")
        if nul == 0:
            raise _tensor_error(f"{where}: the name is empty")
        if any(raw_name[nul:]):
            raise _tensor_error(f"{where}: the name is not NUL-padded after its terminator")
        try:
            name = raw_name[:nul].decode("ascii")
        except UnicodeDecodeError:
            raise _tensor_error(f"{where}: the name {raw_name[:nul]!r} is not ASCII") from None
        where = f"tensor {name!r} (entry {index})"
        if name not in shapes:
            raise _tensor_error(f"{where}: unknown tensor name for this architecture")
        if name in found:
            raise _tensor_error(f"{where}: the name appears more than once")
        if dtype != DTYPE_FLOAT32:
            raise _tensor_error(f"{where}: dtype is {dtype}, only 1 (float32) is allowed")
        if not 1 <= ndim <= 4:
            raise _tensor_error(f"{where}: ndim is {ndim}, must be between 1 and 4")
        dims = (s0, s1, s2, s3)
        if any(d != 0 for d in dims[ndim:]):
            raise _tensor_error(f"{where}: shape entries past ndim = {ndim} must be 0, got {dims}")
        shape = dims[:ndim]
        if shape != shapes[name]:
            raise _tensor_error(
                f"{where}: shape {_fmt_shape(shape)}, the descriptor implies "
                f"{_fmt_shape(shapes[name])}"
            )
        if nbytes != math.prod(shape) * 4:
            raise _tensor_error(
                f"{where}: nbytes is {nbytes}, expected {math.prod(shape) * 4} for shape "
                f"{_fmt_shape(shape)} in float32"
            )
        if any(entry_reserved):
            raise _tensor_error(f"{where}: the reserved bytes are not 0")
        if data_offset % ALIGNMENT != 0:
            raise _tensor_error(
                f"{where}: data_offset {data_offset} is not a multiple of {ALIGNMENT}"
            )
        if data_offset < table_end:
            raise _tensor_error(
                f"{where}: data_offset {data_offset} is inside the header or tensor table "
                f"(which ends at byte {table_end})"
            )
        # Python integers do not overflow; the C loader must check this sum for overflow.
        if data_offset > file_size or nbytes > file_size - data_offset:
            raise _tensor_error(
                f"{where}: data [{data_offset}, {data_offset + nbytes}) is outside the file "
                f"({file_size} bytes)"
            )
        found[name] = (data_offset, nbytes)
        ranges.append((data_offset, data_offset + nbytes, name))

    ranges.sort()
    for (_, end_a, name_a), (start_b, _, name_b) in zip(ranges, ranges[1:]):
        if start_b < end_a:
            raise _tensor_error(f"tensors {name_a!r} and {name_b!r} overlap in the file")
    missing = [n for n in shapes if n not in found]
    if missing:  # cannot happen with count == len(shapes) and unique known names; kept for clarity
        raise _tensor_error(f"missing tensors: {', '.join(missing)}")

    tensors: dict[str, np.ndarray] = {}
    for name, shape in shapes.items():
        data_offset, nbytes = found[name]
        array = np.frombuffer(view, dtype="<f4", count=nbytes // 4, offset=data_offset)
        bad = int(np.count_nonzero(~np.isfinite(array)))
        if bad:
            raise _format_error(
                "PYDNET_ERROR_BAD_VALUE",
                f"tensor {name!r}: {bad} NaN or infinite value(s)",
            )
        tensors[name] = array.reshape(shape).astype(np.float32)  # a native-order copy
    return desc, tensors


# The largest weights file, as pydnet_load_from_file has it (MAX_FILE_SIZE in csrc/src/api.c).
MAX_FILE_SIZE = 1 << 30


def read_weights_file(path: str | os.PathLike[str]) -> bytes:
    """The bytes of the weights file at ``path``, checked as pydnet_load_from_file checks it: a
    regular file of at most MAX_FILE_SIZE bytes, else WeightsIOError (an OSError), before
    anything is read; /dev/zero would be read forever, a FIFO wait for a writer."""
    name = os.fsdecode(path)
    try:
        return read_regular_file(path, MAX_FILE_SIZE)
    except NotRegularFileError:
        problem = "not a regular file (a device, FIFO or folder); pass a weights.bin file"
    except FileTooLargeError:
        problem = "larger than 1 GiB, the most a weights file holds"
    except OSError as exc:
        problem = exc.strerror or str(exc)
    raise WeightsIOError(f"cannot read weights file {name}: {problem}")


def read_weights(path: str | os.PathLike[str]) -> tuple[Descriptor, dict[str, np.ndarray]]:
    """``decode_weights`` of the contents of the file at ``path``; its errors name the file, and
    a file that cannot be read raises WeightsIOError (an OSError; see read_weights_file)."""
    data = read_weights_file(path)
    try:
        return decode_weights(data)
    except WeightsFormatError as exc:
        raise WeightsFormatError(f"{path}: {exc}", exc.status) from None


# The random initialisation. A deep random leaky-ReLU network maps every pixel to nearly the same
# features, so with plain Kaiming weights the pre-sigmoid disparity varies little across an image
# (a standard deviation of about 0.1-0.5 on a photograph). The disp6 layers (weights and bias) are
# therefore multiplied by _HEAD_GAIN and the upsamplers' weights divided by it: every other
# activation is unchanged, and only the logits fed to the sigmoid are scaled.
_HEAD_GAIN = 3.0
_BIAS_STD = 0.1


def random_state(desc: Descriptor, seed: int = 0) -> dict[str, np.ndarray]:
    """A deterministic random initialisation of ``desc`` (float32 arrays in canonical order).

    Weights are Kaiming-normal for a leaky ReLU of slope ``desc.leaky_alpha``: standard deviation
    sqrt(2 / (1 + alpha^2)) / sqrt(fan_in), with fan_in = in_channels * kh * kw for a convolution
    and in_channels for the 2x2 stride-2 transposed convolution (each output pixel sees one input
    pixel). Biases are normal with standard deviation 0.1, so that bias code paths are exercised.
    The disp6 weights and biases are then scaled by 3 and the upsampler weights by 1/3, which
    leaves every other activation as it was. With seed 0 the pre-sigmoid channel 0 then has a
    standard deviation of 0.56-1.18 per level on skimage's astronaut photograph at 256x512 (other
    seeds: about 0.3-3), so the disparity map is neither flat nor saturated. The same seed and
    descriptor give the same arrays everywhere (numpy's PCG64).
    """
    if isinstance(seed, bool) or not _is_int(seed) or seed < 0:
        raise InvalidInputError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    gain = math.sqrt(2.0 / (1.0 + desc.leaky_alpha**2))
    state: dict[str, np.ndarray] = {}
    for name, shape in expected_shapes(desc).items():
        if name.endswith(".bias"):
            values = rng.standard_normal(shape) * _BIAS_STD
        else:
            if ".upsampler." in name:
                fan_in = shape[0]  # ConvTranspose2d layout [in, out, kh, kw]
            else:
                fan_in = shape[1] * shape[2] * shape[3]
            values = rng.standard_normal(shape) * (gain / math.sqrt(fan_in))
        if ".disp6." in name:
            values = values * _HEAD_GAIN
        elif name.endswith(".upsampler.weight"):
            values = values / _HEAD_GAIN
        state[name] = values.astype(np.float32)
    return state
