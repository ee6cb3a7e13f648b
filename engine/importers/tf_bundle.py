"""A reader of TensorFlow's tensor-bundle checkpoints (format V2), with no TensorFlow.

A checkpoint ``PREFIX`` is ``PREFIX.index`` and the shards ``PREFIX.data-SSSSS-of-NNNNN``. The
index is a LevelDB-format sorted table: data blocks of prefix-compressed key/value entries, an
index block of block handles, and a 48-byte footer ending in the table magic. Every block is
followed by a type byte (0 = uncompressed) and a masked CRC-32C of the block and that byte. The
key "" holds a ``BundleHeaderProto`` (number of shards, endianness, version); every other key is
a tensor name whose value is a ``BundleEntryProto``: dtype, shape, shard, offset, size and the
masked CRC-32C of the tensor's bytes in its shard. Both protos are decoded here from the protobuf
wire format. Facts from TensorFlow's tensor_bundle.proto / tensor_bundle.cc and LevelDB's
table_format.md; the code is the project's own.

Only what a PyD-Net checkpoint needs is read: numeric tensors stored whole. Partitioned
(sliced) variables and strings are listed but cannot be read, and say so; the slices' own
entries (keys that begin with a NUL byte) are not listed.
"""

from __future__ import annotations

import codecs
import math
import os
import re
import stat
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import TFCheckpointError
from ..files import FileTooLargeError, NotRegularFileError, open_regular_file, read_regular_file

__all__ = ["BundleEntry", "TFCheckpoint", "crc32c", "resolve_prefix"]

_TABLE_MAGIC = 0xDB4775248B80FB57
_FOOTER_SIZE = 48
_BLOCK_TRAILER_SIZE = 5
_CRC_MASK_DELTA = 0xA282EAD8
_U64 = (1 << 64) - 1
# Limits on a tensor's shape, far above any model's, so that the sizes stay exact integers that
# numpy can reshape to.
_MAX_RANK = 32
# Read in full, so bounded: an index lists a few hundred tensors (kilobytes), a state file a
# few paths.
_MAX_INDEX_FILE = 256 << 20
_MAX_STATE_FILE = 1 << 20
_MAX_ELEMENTS = 1 << 48
# TensorFlow's tensor-bundle version (core/public/version.h: kTensorBundleVersion = 1).
_BUNDLE_VERSION = 1

# DataType enum values of types.proto that a numeric checkpoint tensor can have.
_DTYPES: dict[int, tuple[str, str]] = {
    1: ("float32", "f4"),
    2: ("float64", "f8"),
    3: ("int32", "i4"),
    4: ("uint8", "u1"),
    5: ("int16", "i2"),
    6: ("int8", "i1"),
    9: ("int64", "i8"),
    10: ("bool", "b1"),
    17: ("uint16", "u2"),
    19: ("float16", "f2"),
    22: ("uint32", "u4"),
    23: ("uint64", "u8"),
}
_OTHER_DTYPES = {7: "string", 8: "complex64", 14: "bfloat16", 18: "complex128", 20: "resource"}


# ------------------------------------------------------------------------------------------------
# CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as TensorFlow's crc32c::Value.


def _make_table() -> np.ndarray:
    table = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        table = np.where(table & 1, (table >> 1) ^ np.uint32(0x82F63B78), table >> 1)
    return table.astype(np.uint32)


_TABLE = _make_table()
_TABLE_LIST = [int(v) for v in _TABLE]


def _crc_bytes(register: int, data: bytes | memoryview) -> int:
    """The raw CRC register after ``data`` (no pre- or post-inversion), one byte at a time."""
    table = _TABLE_LIST
    for byte in bytes(data):
        register = table[(register ^ byte) & 0xFF] ^ (register >> 8)
    return register


def _shift_tables(length: int) -> list[list[int]]:
    """Four 256-entry tables of the linear map 'run the register over ``length`` zero bytes'.

    The map is linear over GF(2), so it is found from the 32 unit registers (all advanced at once
    with numpy) and then tabulated by byte of the input register.
    """
    basis = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
    for _ in range(length):
        basis = _TABLE[basis & 0xFF] ^ (basis >> 8)
    columns = [int(v) for v in basis]
    tables = []
    for byte_index in range(4):
        table = [0] * 256
        for value in range(1, 256):
            low = value & -value  # lowest set bit: table[v] = table[v - low] ^ column
            table[value] = table[value ^ low] ^ columns[8 * byte_index + low.bit_length() - 1]
        tables.append(table)
    return tables


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C of ``data`` (``crc32c(b"123456789") == 0xE3069283``).

    Large inputs are cut into equal chunks whose raw CRCs numpy computes side by side; the chunk
    CRCs are then joined with crc(A + B) = shift(crc(A), len(B)) ^ crc(B), the CRC being linear.
    A few megabytes take tens of milliseconds instead of seconds byte by byte.
    """
    view = memoryview(data).cast("B")
    n = len(view)
    if n < 65536:
        return _crc_bytes(0xFFFFFFFF, view) ^ 0xFFFFFFFF
    chunk = 1 << max(8, (n.bit_length() + 1) // 2)  # about sqrt(n) bytes per chunk
    count = n // chunk
    body = np.frombuffer(view[: count * chunk], dtype=np.uint8).reshape(count, chunk)
    columns = np.ascontiguousarray(body.T)  # one row per byte position, all chunks side by side
    registers = np.zeros(count, dtype=np.uint32)
    registers[0] = 0xFFFFFFFF  # the pre-inversion, carried by the first chunk only
    for row in columns:
        registers = _TABLE[(registers ^ row) & 0xFF] ^ (registers >> 8)
    t0, t1, t2, t3 = _shift_tables(chunk)
    register = int(registers[0])
    for value in registers[1:].tolist():
        register = (
            t0[register & 0xFF]
            ^ t1[(register >> 8) & 0xFF]
            ^ t2[(register >> 16) & 0xFF]
            ^ t3[register >> 24]
            ^ value
        )
    return _crc_bytes(register, view[count * chunk :]) ^ 0xFFFFFFFF


def _unmask(masked: int) -> int:
    """LevelDB / TensorFlow store CRCs masked: rotate right by 15 bits, plus a constant."""
    rot = (masked - _CRC_MASK_DELTA) & 0xFFFFFFFF
    return ((rot >> 17) | (rot << 15)) & 0xFFFFFFFF


# ------------------------------------------------------------------------------------------------
# Protobuf wire format and the LevelDB table


class _Truncated(Exception):
    pass


def _varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _Truncated
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result & _U64, pos  # a 10-byte varint holds 64 bits, the rest is dropped
        shift += 7


def _proto_fields(buf: bytes) -> dict[int, list[int | bytes]]:
    """Field number -> values (ints for varint/fixed, bytes for length-delimited)."""
    fields: dict[int, list[int | bytes]] = {}
    pos, end = 0, len(buf)
    while pos < end:
        key, pos = _varint(buf, pos, end)
        number, wire = key >> 3, key & 7
        value: int | bytes
        if wire == 0:
            value, pos = _varint(buf, pos, end)
        elif wire == 1:
            if pos + 8 > end:
                raise _Truncated
            value = int.from_bytes(buf[pos : pos + 8], "little")
            pos += 8
        elif wire == 2:
            length, pos = _varint(buf, pos, end)
            if pos + length > end:
                raise _Truncated
            value = buf[pos : pos + length]
            pos += length
        elif wire == 5:
            if pos + 4 > end:
                raise _Truncated
            value = int.from_bytes(buf[pos : pos + 4], "little")
            pos += 4
        else:
            raise _Truncated  # groups (3, 4) and 6, 7 do not occur in these messages
        if number == 0:
            raise _Truncated
        fields.setdefault(number, []).append(value)
    return fields


def _last_int(fields: dict[int, list[int | bytes]], number: int, default: int = 0) -> int:
    values = fields.get(number)
    if not values:
        return default
    value = values[-1]  # proto3: the last occurrence wins
    if not isinstance(value, int):
        raise _Truncated
    return value


def _varints(values: list[int | bytes]) -> list[int]:
    """The values of a repeated integer field, unpacked (proto3 packs them by default)."""
    out: list[int] = []
    for value in values:
        if isinstance(value, int):
            out.append(value)
            continue
        pos = 0
        while pos < len(value):
            item, pos = _varint(value, pos, len(value))
            out.append(item)
    return out


def _signed64(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


def _block_entries(block: bytes) -> Iterator[tuple[bytes, bytes]]:
    """The (key, value) pairs of one table block, keys rebuilt from their shared prefixes."""
    if len(block) < 4:
        raise _Truncated
    restarts = int.from_bytes(block[-4:], "little")
    limit = len(block) - 4 - 4 * restarts
    if restarts < 1 or limit < 0:
        raise _Truncated
    pos, key = 0, b""
    while pos < limit:
        shared, pos = _varint(block, pos, limit)
        unshared, pos = _varint(block, pos, limit)
        size, pos = _varint(block, pos, limit)
        if shared > len(key) or pos + unshared + size > limit:
            raise _Truncated
        key = key[:shared] + block[pos : pos + unshared]
        pos += unshared
        yield key, block[pos : pos + size]
        pos += size


@dataclass(frozen=True)
class BundleEntry:
    """One tensor of the checkpoint's index."""

    name: str
    dtype: str  # "float32", ..., or the name of a type this reader cannot read
    shape: tuple[int, ...]
    shard: int
    offset: int
    size: int  # bytes
    crc32c: int  # unmasked CRC-32C of the bytes
    sliced: bool  # a partitioned variable, stored as slices under other keys

    @property
    def readable(self) -> bool:
        return self.dtype in {name for name, _ in _DTYPES.values()} and not self.sliced


def resolve_prefix(path: str | os.PathLike[str]) -> Path:
    """The checkpoint prefix for ``path``: the prefix itself, its ``.index`` or a ``.data-``
    shard, or a directory holding a TensorFlow ``checkpoint`` state file or a single ``.index``.
    """
    path = Path(path)
    if path.is_dir():
        indexes = sorted(path.glob("*.index"))
        named = _state_file_prefix(path)
        if named is not None:
            if Path(f"{named}.index").is_file():
                return named
            # TensorFlow writes absolute paths: after the directory moved, the same name here.
            moved = path / named.name
            if Path(f"{moved}.index").is_file():
                return moved
        if len(indexes) == 1:
            return indexes[0].with_suffix("")
        if not indexes:
            raise TFCheckpointError(
                f"{path}: a directory without a TensorFlow checkpoint (no .index file); pass "
                "the checkpoint prefix, e.g. checkpoint/IROS18/pydnet"
            )
        names = ", ".join(p.name for p in indexes[:5])
        raise TFCheckpointError(
            f"{path}: holds several checkpoints ({names}); pass the prefix of one of them"
        )
    if path.suffix == ".index":
        return path.with_suffix("")
    match = re.fullmatch(r"(.*)\.data-\d{5}-of-\d{5}", path.name)
    if match:
        return path.with_name(match.group(1))
    return path


def _state_file_prefix(directory: Path) -> Path | None:
    """The latest checkpoint named by TensorFlow's ``checkpoint`` state file (a text-format
    CheckpointState proto) in ``directory``, or None if there is none or it cannot be read."""
    state = directory / "checkpoint"
    try:  # a FIFO or /dev/zero there is no state file (it was waited on, or read forever)
        text = read_regular_file(state, _MAX_STATE_FILE)
    except OSError:
        return None
    match = re.search(rb'^model_checkpoint_path:\s*"((?:[^"\\]|\\.)*)"', text, re.M)
    if match is None:
        return None
    try:  # text-format escapes (\", \\, octal, \x) to bytes; the bytes are the file name's
        raw = codecs.escape_decode(match.group(1))[0]
    except ValueError:
        return None
    named = Path(os.fsdecode(raw))
    return named if named.is_absolute() else directory / named


class TFCheckpoint:
    """The index of a TensorFlow V2 checkpoint, and its tensors read on demand.

    ``TFCheckpoint(prefix)`` reads and verifies ``prefix.index`` (every block checksum, the
    header, every entry) and checks that every shard the entries use exists and is long enough
    (``check_shards=False`` reads the index alone, e.g. to list a checkpoint's variables).
    ``read(name)`` returns one tensor as a numpy array after verifying its CRC-32C.
    """

    def __init__(self, path: str | os.PathLike[str], *, check_shards: bool = True) -> None:
        self.prefix = resolve_prefix(path)
        self.index_path = Path(f"{self.prefix}.index")
        try:
            data = read_regular_file(self.index_path, _MAX_INDEX_FILE)
        except FileNotFoundError:
            raise TFCheckpointError(
                f"{self.index_path}: no such file; a TensorFlow checkpoint PREFIX is the files "
                "PREFIX.index and PREFIX.data-00000-of-00001 (pass PREFIX)"
            ) from None
        except NotRegularFileError:
            raise TFCheckpointError(
                f"{self.index_path}: not a regular file (a device, FIFO or folder); pass the "
                "prefix of the checkpoint files that TensorFlow saved"
            ) from None
        except FileTooLargeError:
            raise TFCheckpointError(
                f"{self.index_path}: larger than {_MAX_INDEX_FILE >> 20} MiB, which no PyD-Net "
                "checkpoint's index is (a few kilobytes); is it the .index file?"
            ) from None
        except OSError as exc:
            raise TFCheckpointError(
                f"{self.index_path}: cannot read it ({exc.strerror or exc})"
            ) from None
        self.num_shards, self.big_endian, self.entries = self._parse_index(data)
        if check_shards:
            self._check_shards()

    # -- index ------------------------------------------------------------------------------

    def _error(self, message: str) -> TFCheckpointError:
        return TFCheckpointError(f"{self.index_path}: {message}")

    def _block(self, data: bytes, handle: bytes, what: str) -> bytes:
        try:
            offset, pos = _varint(handle, 0, len(handle))
            size, _ = _varint(handle, pos, len(handle))
        except _Truncated:
            raise self._error(f"a corrupt block handle in the {what}") from None
        end = offset + size + _BLOCK_TRAILER_SIZE
        if end > len(data) - _FOOTER_SIZE:
            raise self._error(f"the {what} block at {offset} (+{size} bytes) is past the file end")
        contents = data[offset : offset + size]
        kind = data[offset + size]
        stored = int.from_bytes(data[offset + size + 1 : end], "little")
        if crc32c(data[offset : offset + size + 1]) != _unmask(stored):
            raise self._error(f"checksum mismatch in the {what} block at offset {offset}")
        if kind != 0:
            raise self._error(
                f"the {what} block at offset {offset} is compressed (type {kind}); TensorFlow "
                "writes checkpoint indexes uncompressed, so this is not one this reader accepts"
            )
        return contents

    def _parse_index(self, data: bytes) -> tuple[int, bool, dict[str, BundleEntry]]:
        if len(data) < _FOOTER_SIZE:
            raise self._error(f"{len(data)} bytes, too short for a checkpoint index")
        footer = data[-_FOOTER_SIZE:]
        if int.from_bytes(footer[-8:], "little") != _TABLE_MAGIC:
            raise self._error("not a TensorFlow checkpoint index (no table magic at the end)")
        try:
            _, pos = _varint(footer, 0, 40)  # metaindex handle (unused by bundles)
            _, pos = _varint(footer, pos, 40)
            start = pos
            _, pos = _varint(footer, pos, 40)
            _, pos = _varint(footer, pos, 40)
        except _Truncated:
            raise self._error("a corrupt table footer") from None
        index_handle = footer[start:pos]
        index_block = self._block(data, index_handle, "index")
        raw: list[tuple[bytes, bytes]] = []
        # Data blocks follow one another in the file, each read once: a crafted index cannot make
        # the reader revisit a block (and grow quadratically) or go back in key order.
        block_end = 0
        try:
            for _, handle in _block_entries(index_block):
                offset, _ = _varint(handle, 0, len(handle))
                if offset < block_end:
                    raise self._error(f"data blocks overlap or are out of order at {offset}")
                block = self._block(data, handle, "data")
                block_end = offset + len(block) + _BLOCK_TRAILER_SIZE
                for key, value in _block_entries(block):
                    if raw and key <= raw[-1][0]:
                        raise self._error("the table's keys are not in strictly increasing order")
                    raw.append((key, value))
        except _Truncated:
            raise self._error("a corrupt table block (bad entry lengths)") from None
        if not raw or raw[0][0] != b"":
            raise self._error("no bundle header (the entry with the empty key)")
        try:
            header = _proto_fields(raw[0][1])
            num_shards = _last_int(header, 1)
            endianness = _last_int(header, 2)
            version_bytes = header.get(3, [b""])[-1]
            if not isinstance(version_bytes, bytes):
                raise _Truncated
            version = _proto_fields(version_bytes)
            min_consumer = _last_int(version, 2)
            bad_consumers = _varints(version.get(3, []))
        except _Truncated:
            raise self._error("a corrupt bundle header") from None
        if not 1 <= num_shards <= 100000:
            raise self._error(f"the header says {num_shards} shards")
        if endianness not in (0, 1):
            raise self._error(f"unknown endianness {endianness} in the header")
        if min_consumer > _BUNDLE_VERSION or _BUNDLE_VERSION in bad_consumers:
            raise self._error(
                f"written for bundle readers of version {min_consumer} or later; this reader is "
                f"version {_BUNDLE_VERSION}"
            )
        entries: dict[str, BundleEntry] = {}
        for key, value in raw[1:]:
            if key.startswith(b"\0"):
                continue  # a slice of a partitioned variable, under its own encoded key
            try:
                name = key.decode("utf-8")
            except UnicodeDecodeError:
                raise self._error(f"a tensor name that is not UTF-8: {key!r}") from None
            entries[name] = self._entry(name, value, num_shards)
        return num_shards, endianness == 1, entries

    def _entry(self, name: str, value: bytes, num_shards: int) -> BundleEntry:
        try:
            fields = _proto_fields(value)
            code = _last_int(fields, 1)
            shape_bytes = fields.get(2, [b""])[-1]
            if not isinstance(shape_bytes, bytes):
                raise _Truncated
            shape_fields = _proto_fields(shape_bytes)
            if _last_int(shape_fields, 3):
                raise self._error(f"{name}: the shape has an unknown rank")
            shape = []
            for dim in shape_fields.get(2, []):
                if not isinstance(dim, bytes):
                    raise _Truncated
                shape.append(_signed64(_last_int(_proto_fields(dim), 1)))
            shard = _last_int(fields, 3)
            offset = _signed64(_last_int(fields, 4))
            size = _signed64(_last_int(fields, 5))
            crc = _last_int(fields, 6)
            sliced = bool(fields.get(7))
        except _Truncated:
            raise self._error(f"{name}: a corrupt entry") from None
        if code in _DTYPES:
            dtype, _ = _DTYPES[code]
        else:
            dtype = _OTHER_DTYPES.get(code, f"dtype {code}")
        if any(d < 0 for d in shape):
            raise self._error(f"{name}: a negative dimension in shape {tuple(shape)}")
        if len(shape) > _MAX_RANK or math.prod(max(d, 1) for d in shape) > _MAX_ELEMENTS:
            raise self._error(f"{name}: an implausible shape {tuple(shape)}")
        if not 0 <= shard < num_shards:
            raise self._error(f"{name}: shard {shard}, but the header says {num_shards} shards")
        if not (0 <= offset < _MAX_ELEMENTS and 0 <= size < _MAX_ELEMENTS):
            raise self._error(f"{name}: an offset or size out of range ({offset}, {size})")
        entry = BundleEntry(name, dtype, tuple(shape), shard, offset, size, _unmask(crc), sliced)
        if entry.readable:
            itemsize = np.dtype(_DTYPES[code][1]).itemsize
            if size != math.prod(shape) * itemsize:
                raise self._error(
                    f"{name}: {size} bytes for a {dtype} tensor of shape {tuple(shape)}"
                )
        return entry

    # -- shards -----------------------------------------------------------------------------

    def shard_path(self, shard: int) -> Path:
        return Path(f"{self.prefix}.data-{shard:05d}-of-{self.num_shards:05d}")

    def _check_shards(self) -> None:
        needed: dict[int, int] = {}
        for entry in self.entries.values():
            if entry.size:
                end = entry.offset + entry.size
                needed[entry.shard] = max(needed.get(entry.shard, 0), end)
        for shard, end in sorted(needed.items()):
            path = self.shard_path(shard)
            try:
                st = path.stat()
            except OSError:
                st = None
            if st is None:
                raise TFCheckpointError(
                    f"{path}: missing; the checkpoint's data is in {self.num_shards} shard(s) "
                    f"next to {self.index_path.name}, copy them all"
                )
            if not stat.S_ISREG(st.st_mode):
                raise TFCheckpointError(
                    f"{path}: not a regular file (a device, FIFO or folder); the checkpoint's "
                    "data shards must be the files that TensorFlow saved"
                )
            size = st.st_size
            if size < end:
                raise TFCheckpointError(
                    f"{path}: {size} bytes, but the index has tensors up to byte {end}; the file "
                    "is truncated or belongs to another checkpoint"
                )

    def read(self, name: str) -> np.ndarray:
        """The tensor ``name`` (its own dtype and shape), its CRC-32C verified."""
        entry = self.entries.get(name)
        if entry is None:
            raise TFCheckpointError(f"{self.index_path}: no tensor {name!r}; see .entries")
        if entry.sliced:
            raise TFCheckpointError(
                f"{name}: a partitioned variable (stored as slices), which this reader does not "
                "support; save the checkpoint without variable partitioning"
            )
        if not entry.readable:
            raise TFCheckpointError(f"{name}: a {entry.dtype} tensor, which this reader skips")
        path = self.shard_path(entry.shard)
        try:
            # a FIFO swapped in since _check_shards is refused, not waited on
            with open_regular_file(path) as f:
                available = os.fstat(f.fileno()).st_size
                if entry.offset + entry.size > available:  # checked before allocating
                    raise TFCheckpointError(
                        f"{path}: {available} bytes, but {name} is at bytes {entry.offset} to "
                        f"{entry.offset + entry.size}; the file is truncated or belongs to "
                        "another checkpoint"
                    )
                f.seek(entry.offset)
                data = f.read(entry.size)
        except NotRegularFileError:
            raise TFCheckpointError(f"{path}: not a regular file; cannot read {name}") from None
        except OSError as exc:
            raise TFCheckpointError(f"{path}: cannot read {name}: {exc.strerror or exc}") from None
        if len(data) != entry.size:
            raise TFCheckpointError(f"{path}: truncated while reading {name}")
        if crc32c(data) != entry.crc32c:
            raise TFCheckpointError(
                f"{path}: checksum mismatch in tensor {name} (bytes {entry.offset} to "
                f"{entry.offset + entry.size}); the file is corrupt"
            )
        code = next(c for c, (n, _) in _DTYPES.items() if n == entry.dtype)
        order = ">" if self.big_endian else "<"
        array = np.frombuffer(data, dtype=np.dtype(order + _DTYPES[code][1]))
        return array.reshape(entry.shape).astype(array.dtype.newbyteorder("="))
