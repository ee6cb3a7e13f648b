"""The C loader (pydnet_load_from_memory / pydnet_load_from_file) on good and bad weights files.

Valid images come from pydnet_engine.weights (an independent Python writer); the tests corrupt
them one field at a time and check the exact status of docs/weights-format.md's "What the loader
checks" table, through the Python API (WeightsError.status) and the raw C API (status code, the
pydnet_error, and *model left NULL).

Every corruption of a byte after offset 32 is followed by recomputing the CRC-32 (`fix_crc`),
otherwise the loader would stop at the checksum and the check under test would never run.

Images are handed to the loader at the very end of a memory region followed by an inaccessible
page (where the platform allows it), so a read past the end of the buffer crashes the test run
instead of going unnoticed. Each load runs in-process: a crash kills pytest, which is the signal.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import mmap
import struct
import subprocess
import sys
import warnings
import zlib

import numpy as np
import pytest

import pydnet_engine
from pydnet_engine import WeightsError, WeightsIOError
from pydnet_engine import weights as W
from pydnet_engine._pydnet import ffi, lib

# ------------------------------------------------------------------------------------------------
# layout (docs/weights-format.md)

HEADER = 128
ENTRY = 96
OFF_MAGIC, OFF_VERSION, OFF_HEADER_SIZE, OFF_FILE_SIZE, OFF_CRC, OFF_RESERVED = 0, 8, 12, 16, 24, 28
OFF_LEVELS, OFF_ENCODER, OFF_DECODER, OFF_UPSAMPLER = 32, 36, 68, 84
OFF_PADDING, OFF_RESIZE, OFF_ALPHA, OFF_SCALE = 88, 92, 96, 100
OFF_HEIGHT, OFF_WIDTH, OFF_FLAGS, OFF_COUNT, OFF_TABLE = 104, 108, 112, 116, 120
# inside a table entry
E_NAME, E_DTYPE, E_NDIM, E_SHAPE, E_OFFSET, E_NBYTES, E_RESERVED = 0, 48, 52, 56, 72, 80, 88

FILE_STATUSES = {
    "PYDNET_ERROR_TRUNCATED",
    "PYDNET_ERROR_BAD_MAGIC",
    "PYDNET_ERROR_BAD_VERSION",
    "PYDNET_ERROR_CHECKSUM",
    "PYDNET_ERROR_BAD_DESCRIPTOR",
    "PYDNET_ERROR_BAD_TENSOR",
    "PYDNET_ERROR_BAD_VALUE",
}

# A small architecture (26 tensors, 12 kB) for the many corruption tests, and a few others.
SMALL = W.Descriptor(
    num_levels=2,
    encoder_channels=(4, 6),
    decoder_channels=(5, 4, 3, 2),
    upsampler_channels=3,
    input_height=8,
    input_width=12,
)
SMALL_TF = dataclasses.replace(
    SMALL, padding="tf_same", resize="tf_legacy", leaky_alpha=0.1, output_scale=1.0, untrained=True
)
ONE_LEVEL = W.Descriptor(
    num_levels=1,
    encoder_channels=(3,),
    decoder_channels=(4, 3, 2, 1),
    upsampler_channels=2,
    input_height=2,
    input_width=6,
)
EIGHT_LEVELS = W.Descriptor(
    num_levels=8,
    encoder_channels=(2, 3, 2, 3, 2, 3, 2, 3),
    decoder_channels=(3, 2, 2, 2),
    upsampler_channels=2,
    padding="tf_same",
    input_height=256,
    input_width=512,
)
DEFAULT = W.Descriptor()


def encode(desc: W.Descriptor, seed: int = 0) -> bytes:
    return W.encode_weights(W.random_state(desc, seed), desc)


@pytest.fixture(scope="module")
def small() -> bytes:
    return encode(SMALL)


@pytest.fixture(scope="module")
def default_file() -> bytes:
    return encode(DEFAULT)


def fix_crc(data: bytes | bytearray) -> bytes:
    """data with the preamble's checksum set to the CRC-32 of bytes [32:]."""
    buf = bytearray(data)
    struct.pack_into("<I", buf, OFF_CRC, zlib.crc32(buf[32:]))
    return bytes(buf)


def put(data: bytes, offset: int, fmt: str, *values, crc: bool = True) -> bytes:
    """data with struct `fmt` (little-endian) written at `offset`, the CRC fixed up by default."""
    buf = bytearray(data)
    struct.pack_into("<" + fmt, buf, offset, *values)
    return fix_crc(buf) if crc else bytes(buf)


def put_bytes(data: bytes, offset: int, raw: bytes, crc: bool = True) -> bytes:
    buf = bytearray(data)
    buf[offset : offset + len(raw)] = raw
    return fix_crc(buf) if crc else bytes(buf)


def entry_at(index: int) -> int:
    return HEADER + ENTRY * index


def entries(data: bytes) -> list[dict]:
    """The table, decoded with struct (independently of the C loader)."""
    count = struct.unpack_from("<I", data, OFF_COUNT)[0]
    out = []
    for i in range(count):
        name, dtype, ndim, *rest = struct.unpack_from("<48sII4IQQ8s", data, entry_at(i))
        shape, offset, nbytes, reserved = tuple(rest[:4]), rest[4], rest[5], rest[6]
        out.append(
            dict(
                index=i,
                name=name.rstrip(b"\0").decode(),
                dtype=dtype,
                ndim=ndim,
                shape=shape,
                offset=offset,
                nbytes=nbytes,
                reserved=reserved,
            )
        )
    return out


def table_end(data: bytes) -> int:
    return HEADER + ENTRY * struct.unpack_from("<I", data, OFF_COUNT)[0]


# ------------------------------------------------------------------------------------------------
# guarded memory: the image ends where an inaccessible page begins


class _Guarded:
    """A region of `capacity` bytes followed by a PROT_NONE page (Linux and macOS); elsewhere, a
    plain copy. Lives as long as the test process."""

    def __init__(self, capacity: int) -> None:
        page = mmap.PAGESIZE
        self.size = (capacity + page - 1) // page * page
        self.mm = mmap.mmap(-1, self.size + page)
        self.guarded = False
        if sys.platform.startswith(("linux", "darwin")):
            view = (ctypes.c_char * len(self.mm)).from_buffer(self.mm)
            self._keep = view  # the mapping must outlive every pointer into it
            libc = ctypes.CDLL(None, use_errno=True)
            libc.mprotect.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
            libc.mprotect.restype = ctypes.c_int
            self.guarded = libc.mprotect(ctypes.addressof(view) + self.size, page, 0) == 0

    def place(self, data: bytes) -> memoryview:
        assert len(data) <= self.size
        start = self.size - len(data)
        self.mm[start : self.size] = data
        return memoryview(self.mm)[start : self.size]


_ARENAS: dict[int, _Guarded] = {}


def guarded(data: bytes) -> memoryview:
    """data copied to the end of a guarded region (one region per size class, reused)."""
    size_class = 1 << max(16, (len(data) - 1).bit_length())
    if size_class not in _ARENAS:
        _ARENAS[size_class] = _Guarded(size_class)
    return _ARENAS[size_class].place(data)


def test_guard_page_is_active():
    """The over-read detection is in place on this platform (else the rest still runs)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("guard pages are only asserted on Linux")
    guarded(b"x")
    assert all(a.guarded for a in _ARENAS.values())


# ------------------------------------------------------------------------------------------------
# loading helpers


def raw_load(data: bytes, threads: int | None = None):
    """pydnet_load_from_memory on a guarded copy of data: (status, error, model pointer). *model
    is pre-set to a non-NULL value so that leaving it unchanged on failure shows."""
    view = guarded(data)
    out = ffi.new("pydnet_model **")
    out[0] = ffi.cast("pydnet_model *", 0x1000)
    error = ffi.new("pydnet_error *")
    error.status = -1
    options = ffi.NULL
    if threads is not None:
        options = ffi.new("pydnet_options *")
        lib.pydnet_options_init(options)
        options.threads = threads
    status = lib.pydnet_load_from_memory(ffi.from_buffer(view), len(data), options, out, error)
    return status, error, out[0]


def status_name(status: int) -> str:
    return ffi.string(lib.pydnet_status_string(status)).decode()


def load(data: bytes, **kwargs) -> pydnet_engine.Model:
    """pydnet_engine.load_bytes on a guarded copy, without the untrained warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
        return pydnet_engine.load_bytes(guarded(data), **kwargs)


def refused(data: bytes, status: str, *words: str) -> str:
    """Asserts that both the Python and the raw API refuse data with `status`, a message holding
    each of `words` (case-insensitive) and *model NULL. Returns the message."""
    with pytest.raises(WeightsError) as info:
        load(data)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.status == status, f"expected {status}, got {err.status}: {err}"
    message = str(err)
    assert message, "empty error message"
    for word in words:
        assert word.lower() in message.lower(), f"{word!r} not in the message {message!r}"

    code, error, model = raw_load(data)
    assert status_name(code) == status
    assert code == getattr(lib, status)
    assert error.status == code
    assert ffi.string(error.message).decode(errors="replace") == message
    assert model == ffi.NULL, "*model must be NULL on failure"
    return message


def small_input(desc: W.Descriptor, seed: int = 0, scale: int = 1) -> np.ndarray:
    m = 1 << desc.num_levels
    h, w = m * scale, 2 * m * scale
    return np.random.default_rng(seed).random((h, w, 3), dtype=np.float32)


# ------------------------------------------------------------------------------------------------
# valid files

DESCRIPTORS = {
    "small": SMALL,
    "small_tf": SMALL_TF,
    "one_level": ONE_LEVEL,
    "eight_levels": EIGHT_LEVELS,
    "default": DEFAULT,
}


@pytest.mark.parametrize("name", DESCRIPTORS)
def test_info_matches_descriptor(name):
    desc = DESCRIPTORS[name]
    data = encode(desc, seed=3)
    model = load(data)
    info = model.info
    shapes = W.expected_shapes(desc)
    assert info.format_version == 1
    assert info.num_levels == desc.num_levels
    assert info.encoder_channels == desc.encoder_channels
    assert info.decoder_channels == desc.decoder_channels
    assert info.upsampler_channels == desc.upsampler_channels
    assert info.padding == desc.padding
    assert info.resize == desc.resize
    assert info.leaky_alpha == float(np.float32(desc.leaky_alpha))
    assert info.output_scale == float(np.float32(desc.output_scale))
    assert info.input_size == (desc.input_height, desc.input_width)
    assert info.untrained == desc.untrained
    assert info.tensor_count == len(shapes) == struct.unpack_from("<I", data, OFF_COUNT)[0]
    assert info.parameter_count == sum(math.prod(s) for s in shapes.values())
    assert info.parameter_count == W.parameter_count(desc)
    assert info.size_multiple == 2**desc.num_levels
    # the raw info too: encoder channels past num_levels are 0
    raw = ffi.new("pydnet_info *")
    assert lib.pydnet_get_info(model._handle, raw) == lib.PYDNET_OK
    assert [raw.encoder_channels[i] for i in range(8)] == list(desc.encoder_channels) + [0] * (
        8 - desc.num_levels
    )
    assert raw.flags == (1 if desc.untrained else 0)
    # and the model runs at its smallest valid size, every level
    x = small_input(desc)
    for level in range(1, desc.num_levels + 1):
        out = model.run_network(x, level)
        assert out.shape == x.shape[:2] and np.isfinite(out).all()
        assert ((out >= 0) & (out <= np.float32(desc.output_scale))).all()


def test_default_descriptor_is_pydnet(default_file):
    """The default Descriptor is the IROS 2018 network: 82 tensors, 1,971,624 parameters."""
    info = load(default_file).info
    assert info.tensor_count == 82
    assert info.parameter_count == 1971624
    assert info.encoder_channels == (16, 32, 64, 96, 128, 192)
    assert (info.padding, info.resize, info.input_size) == ("torch", "half_pixel", (256, 512))


def test_untrained_flag_warns():
    with pytest.warns(pydnet_engine.UntrainedModelWarning):
        model = pydnet_engine.load_bytes(encode(SMALL_TF))
    assert model.info.untrained
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not pydnet_engine.load_bytes(encode(SMALL)).info.untrained


@pytest.mark.parametrize("name", ["small", "small_tf", "default"])
def test_file_equals_memory(name, tmp_path):
    """load(path) and load_bytes(data) give the same info and bitwise the same inference, and so
    do thread counts 1 and 2."""
    desc = DESCRIPTORS[name]
    data = encode(desc, seed=5)
    path = tmp_path / "weights.bin"
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
        from_str = pydnet_engine.load(str(path), threads=1)
        from_path = pydnet_engine.load(path, threads=2)
        from_bytes = pydnet_engine.load_bytes(data, threads=1)
        from_bytearray = pydnet_engine.load_bytes(bytearray(data), threads=2)
    assert from_str.info == from_path.info == from_bytes.info == from_bytearray.info
    assert (from_str.threads, from_path.threads) == (1, 2)
    x = small_input(desc, seed=1, scale=1 if desc.num_levels == 6 else 2)
    for level in (1, desc.num_levels):
        ref = from_bytes.run_network(x, level)
        for model in (from_str, from_path, from_bytearray):
            assert np.array_equal(model.run_network(x, level), ref)


LOAD_PEAK = """
import os, sys, warnings
import pydnet_engine
from pydnet_engine._pydnet import lib

def kib(field):
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(field + ":"))

with open("/proc/self/clear_refs", "w") as clear:
    clear.write("5")  # the peak (VmHWM) starts again from the resident size
before = kib("VmRSS")
with warnings.catch_warnings():
    warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
    model = pydnet_engine.load(sys.argv[1], threads=1)
print((kib("VmHWM") - before) * 1024, lib.pydnet_weights_size(model._handle),
      os.path.getsize(sys.argv[1]))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_file_load_never_holds_the_file_and_the_packed_weights_at_once(tmp_path):
    """pydnet_load_from_file gives each tensor's pages back as soon as it is packed, so the load's
    peak stays under the packed weights plus half the file; holding the whole file to the end,
    it would be both (the packed weights are about the file's size: im2col pads the channels,
    and Winograd layers keep their 3x3 weights untransformed until a pass)."""
    path = tmp_path / "weights.bin"
    path.write_bytes(encode(DEFAULT, seed=5))
    run = subprocess.run(
        [sys.executable, "-c", LOAD_PEAK, str(path)], capture_output=True, text=True, timeout=300
    )
    if run.returncode != 0 and "clear_refs" in run.stderr:
        pytest.skip("this kernel cannot reset the peak resident size")
    assert run.returncode == 0, run.stderr
    grown, packed, size = map(int, run.stdout.split())
    assert packed >= size * 0.9  # every weight packed, once
    assert grown < packed + size // 2, (grown, packed, size)


def test_raw_load_success(small):
    status, error, model = raw_load(small, threads=1)
    try:
        assert status == lib.PYDNET_OK
        assert error.status == lib.PYDNET_OK and ffi.string(error.message) == b""
        assert model != ffi.NULL
        assert lib.pydnet_get_threads(model) == 1
        info = ffi.new("pydnet_info *")
        assert lib.pydnet_get_info(model, info) == lib.PYDNET_OK
        assert info.tensor_count == 26 and info.num_levels == 2
    finally:
        if model != ffi.NULL:
            lib.pydnet_free(model)


def test_raw_load_argument_checks(small):
    buf = ffi.from_buffer(small)
    error = ffi.new("pydnet_error *")
    # model == NULL: refused, not dereferenced
    assert lib.pydnet_load_from_memory(buf, len(small), ffi.NULL, ffi.NULL, error) == (
        lib.PYDNET_ERROR_INVALID_ARGUMENT
    )
    assert ffi.string(error.message)
    out = ffi.new("pydnet_model **")
    out[0] = ffi.cast("pydnet_model *", 0x1000)
    assert lib.pydnet_load_from_memory(ffi.NULL, 100, ffi.NULL, out, error) == (
        lib.PYDNET_ERROR_INVALID_ARGUMENT
    )
    assert out[0] == ffi.NULL and b"NULL" in ffi.string(error.message)
    for threads in (-1, 1025):
        status, err, model = raw_load(small, threads=threads)
        assert status == lib.PYDNET_ERROR_INVALID_ARGUMENT and model == ffi.NULL
        assert b"threads" in ffi.string(err.message)
    # error == NULL is allowed, on success and on failure
    out[0] = ffi.NULL
    assert lib.pydnet_load_from_memory(buf, len(small), ffi.NULL, out, ffi.NULL) == lib.PYDNET_OK
    lib.pydnet_free(out[0])
    assert lib.pydnet_load_from_memory(buf, 10, ffi.NULL, out, ffi.NULL) == (
        lib.PYDNET_ERROR_TRUNCATED
    )
    assert out[0] == ffi.NULL
    lib.pydnet_free(ffi.NULL)  # allowed


def test_permuted_table_loads_the_same(small):
    """The table's order is free: a permuted table (same data) gives bitwise the same model."""
    rng = np.random.default_rng(0)
    count = len(entries(small))
    order = rng.permutation(count)
    buf = bytearray(small)
    for dst, src in enumerate(order):
        buf[entry_at(dst) : entry_at(dst) + ENTRY] = small[entry_at(src) : entry_at(src) + ENTRY]
    permuted = fix_crc(buf)
    assert permuted != small
    a, b = load(small), load(permuted)
    assert a.info == b.info
    x = small_input(SMALL, scale=2)
    assert np.array_equal(a.run_network(x), b.run_network(x))


def test_fix_crc_is_right(small):
    """The helper itself: a data change with the CRC fixed loads (and changes the result), the
    same change without the fix is a checksum error."""
    last = entries(small)[0]
    changed = bytearray(small)
    struct.pack_into("<f", changed, last["offset"], 0.75)
    a, b = load(small), load(fix_crc(changed))
    x = small_input(SMALL, scale=2)
    assert not np.array_equal(a.run_network(x), b.run_network(x))
    refused(bytes(changed), "PYDNET_ERROR_CHECKSUM", "checksum")
    assert fix_crc(small) == small


# ------------------------------------------------------------------------------------------------
# TRUNCATED, trailing bytes, IO


def test_truncated_at_every_cut(small):
    """Every prefix of a valid file (0 bytes, inside the preamble, the descriptor, the table, the
    data, one byte short) is TRUNCATED. The raw API on every cut; the Python API on a sample."""
    for cut in range(len(small)):
        status, error, model = raw_load(small[:cut])
        assert status == lib.PYDNET_ERROR_TRUNCATED, (cut, ffi.string(error.message))
        assert model == ffi.NULL and error.status == status and ffi.string(error.message)
    for cut in (0, 1, 8, 31, 32, 127, 128, 129, table_end(small), len(small) - 1):
        refused(small[:cut], "PYDNET_ERROR_TRUNCATED")


def test_truncated_default_file(default_file):
    data = default_file
    ents = entries(data)
    end = table_end(data)
    cuts = [0, 7, 31, 32, 100, 127, 128, 129, 128 + 96 * 41 + 50, end - 1, end]
    cuts += [ents[0]["offset"], ents[0]["offset"] + 1, ents[40]["offset"] + 3]
    cuts += [len(data) // 2, len(data) - 1]
    for cut in cuts:
        refused(data[:cut], "PYDNET_ERROR_TRUNCATED")


def test_truncated_with_consistent_header(small):
    """Cut files whose file_size (and CRC) were updated to the cut: inside the table that is "a
    table past the end of the file" (TRUNCATED), inside the data an out-of-file tensor range
    (BAD_TENSOR)."""
    end = table_end(small)
    for cut in range(HEADER, len(small)):
        data = put(small[:cut], OFF_FILE_SIZE, "Q", cut)
        status, error, model = raw_load(data)
        expected = lib.PYDNET_ERROR_TRUNCATED if cut < end else lib.PYDNET_ERROR_BAD_TENSOR
        assert status == expected, (cut, ffi.string(error.message))
        assert model == ffi.NULL and ffi.string(error.message)
    refused(put(small[: end - 1], OFF_FILE_SIZE, "Q", end - 1), "PYDNET_ERROR_TRUNCATED", "table")
    refused(put(small[:end], OFF_FILE_SIZE, "Q", end), "PYDNET_ERROR_BAD_TENSOR")


def test_file_size_field_too_large(small):
    for value in (len(small) + 1, len(small) + 64, len(small) + 2**32, 2**63, 2**64 - 1):
        refused(put(small, OFF_FILE_SIZE, "Q", value), "PYDNET_ERROR_TRUNCATED")


@pytest.mark.parametrize("extra", [b"\0", b"\0" * 63, b"\0" * 64, b"\xff" * 4096])
def test_trailing_bytes(small, extra):
    """More bytes than file_size: BAD_DESCRIPTOR (the header still says the original size)."""
    refused(fix_crc(small + extra), "PYDNET_ERROR_BAD_DESCRIPTOR")
    refused(small + extra, "PYDNET_ERROR_BAD_DESCRIPTOR")


def test_file_size_field_too_small(small):
    for value in (len(small) - 1, HEADER, 0):
        refused(put(small, OFF_FILE_SIZE, "Q", value), "PYDNET_ERROR_BAD_DESCRIPTOR")


def test_io_errors(tmp_path, small):
    missing = tmp_path / "does-not-exist.bin"
    with pytest.raises(WeightsIOError) as info:
        pydnet_engine.load(missing)
    assert info.value.status == "PYDNET_ERROR_IO"
    assert isinstance(info.value, OSError) and "does-not-exist.bin" in str(info.value)
    with pytest.raises(WeightsIOError) as info:
        pydnet_engine.load(tmp_path)  # a directory
    assert info.value.status == "PYDNET_ERROR_IO"
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    with pytest.raises(WeightsError) as info:
        pydnet_engine.load(empty)
    assert info.value.status == "PYDNET_ERROR_TRUNCATED"
    short = tmp_path / "short.bin"
    short.write_bytes(small[:1000])
    with pytest.raises(WeightsError) as info:
        pydnet_engine.load(short)
    assert info.value.status == "PYDNET_ERROR_TRUNCATED"
    corrupt = tmp_path / "corrupt.bin"
    corrupt.write_bytes(small[:-1] + bytes([small[-1] ^ 1]))
    with pytest.raises(WeightsError) as info:
        pydnet_engine.load(corrupt)
    assert info.value.status == "PYDNET_ERROR_CHECKSUM"


def test_raw_load_from_file_errors(tmp_path):
    for path in (str(tmp_path / "nope.bin").encode(), str(tmp_path).encode()):
        out = ffi.new("pydnet_model **")
        out[0] = ffi.cast("pydnet_model *", 0x1000)
        error = ffi.new("pydnet_error *")
        assert lib.pydnet_load_from_file(path, ffi.NULL, out, error) == lib.PYDNET_ERROR_IO
        assert out[0] == ffi.NULL and error.status == lib.PYDNET_ERROR_IO
        assert ffi.string(error.message)
    out = ffi.new("pydnet_model **")
    assert lib.pydnet_load_from_file(ffi.NULL, ffi.NULL, out, ffi.NULL) == (
        lib.PYDNET_ERROR_INVALID_ARGUMENT
    )
    assert lib.pydnet_load_from_file(b"x", ffi.NULL, ffi.NULL, ffi.NULL) == (
        lib.PYDNET_ERROR_INVALID_ARGUMENT
    )


@pytest.mark.parametrize("view", ["uint32", "cast_I", "2d"])
def test_load_bytes_accepts_any_memoryview(small, view):
    mv = {
        "uint32": lambda: memoryview(np.frombuffer(small, dtype=np.uint32)),
        "cast_I": lambda: memoryview(small).cast("I"),
        "2d": lambda: memoryview(np.frombuffer(small, dtype=np.uint8).reshape(-1, 8)),
    }[view]()
    assert mv.nbytes == len(small) != len(mv)
    assert pydnet_engine.load_bytes(mv).info.tensor_count == 26


def test_load_refuses_path_with_nul(tmp_path, small):
    path = tmp_path / "w.bin"
    path.write_bytes(small)
    with pytest.raises((ValueError, OSError)):
        pydnet_engine.load(str(path) + "\0.other")


# ------------------------------------------------------------------------------------------------
# BAD_MAGIC, BAD_VERSION, CHECKSUM


@pytest.mark.parametrize(
    "magic", [b"PYDNETWA", b"pydnetwb", b"\0" * 8, b"PYDNETW\0", b"\x89PNG\r\n\x1a\n", b"XYDNETWB"]
)
def test_bad_magic(small, magic):
    refused(put_bytes(small, OFF_MAGIC, magic), "PYDNET_ERROR_BAD_MAGIC", "magic")


def test_bad_magic_other_files():
    refused(b"\0" * 128, "PYDNET_ERROR_BAD_MAGIC")
    refused(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4, "PYDNET_ERROR_BAD_MAGIC")


@pytest.mark.parametrize("version", [0, 2, 0xFFFFFFFF, 0x100])
def test_bad_version(small, version):
    refused(put(small, OFF_VERSION, "I", version), "PYDNET_ERROR_BAD_VERSION", "version")


def test_checksum(small):
    ents = entries(small)
    positions = {
        "descriptor": OFF_LEVELS + 1,
        "input size": OFF_HEIGHT,
        "table name": entry_at(3) + 2,
        "table offset": entry_at(5) + E_OFFSET,
        "first data byte": ents[0]["offset"],
        "middle data byte": ents[10]["offset"] + 5,
        "last byte": len(small) - 1,
        "alignment gap": ents[0]["offset"] + ents[0]["nbytes"],
    }
    for where, pos in positions.items():
        for bit in (0x01, 0x80):
            bad = put_bytes(small, pos, bytes([small[pos] ^ bit]), crc=False)
            assert refused(bad, "PYDNET_ERROR_CHECKSUM", "checksum"), where
    # the stored CRC itself
    crc = struct.unpack_from("<I", small, OFF_CRC)[0]
    for value in (crc ^ 1, crc ^ 0x80000000, 0, 0xFFFFFFFF):
        refused(put(small, OFF_CRC, "I", value, crc=False), "PYDNET_ERROR_CHECKSUM")


def test_checksum_checked_before_the_descriptor(small):
    """A bad descriptor with a stale CRC is a checksum error: nothing after the preamble is
    interpreted before the CRC is verified."""
    refused(put(small, OFF_LEVELS, "I", 0, crc=False), "PYDNET_ERROR_CHECKSUM")
    refused(put(small, OFF_COUNT, "I", 10**6, crc=False), "PYDNET_ERROR_CHECKSUM")
    refused(put(small, entry_at(0) + E_OFFSET, "Q", 2**64 - 64, crc=False), "PYDNET_ERROR_CHECKSUM")


def test_check_order(small):
    """With two faults, the first check of the doc's table decides the status."""
    ents = entries(small)
    bad_magic = put_bytes(small, OFF_MAGIC, b"NOTPYDNT", crc=False)
    cases = [
        # (data, status)
        (bad_magic[:100], "PYDNET_ERROR_TRUNCATED"),
        (put(bad_magic, OFF_VERSION, "I", 2, crc=False), "PYDNET_ERROR_BAD_MAGIC"),
        (put(put(small, OFF_VERSION, "I", 2), OFF_HEADER_SIZE, "I", 9), "PYDNET_ERROR_BAD_VERSION"),
        # header_size and the reserved word come before file_size and the CRC
        (put(small, OFF_HEADER_SIZE, "I", 64)[:1000], "PYDNET_ERROR_BAD_DESCRIPTOR"),
        (put(small, OFF_RESERVED, "I", 1)[:1000], "PYDNET_ERROR_BAD_DESCRIPTOR"),
        (put(small, OFF_HEADER_SIZE, "I", 64) + b"\0", "PYDNET_ERROR_BAD_DESCRIPTOR"),
        (put(small, OFF_RESERVED, "I", 7, crc=False), "PYDNET_ERROR_BAD_DESCRIPTOR"),
        # file_size before the CRC (a cut or an extension also breaks the CRC)
        (small[:-1], "PYDNET_ERROR_TRUNCATED"),
        (small + b"\1", "PYDNET_ERROR_BAD_DESCRIPTOR"),
        # the CRC before the descriptor, the table and the values
        (put(small, OFF_PADDING, "I", 9, crc=False), "PYDNET_ERROR_CHECKSUM"),
        (put(small, entry_at(2) + E_DTYPE, "I", 9, crc=False), "PYDNET_ERROR_CHECKSUM"),
        (put(small, ents[0]["offset"], "f", math.nan, crc=False), "PYDNET_ERROR_CHECKSUM"),
        # the descriptor before the table
        (
            put(put(small, entry_at(0) + E_DTYPE, "I", 9), OFF_FLAGS, "I", 4),
            "PYDNET_ERROR_BAD_DESCRIPTOR",
        ),
        (
            put(put(small[:1000], OFF_FILE_SIZE, "Q", 1000), OFF_COUNT, "I", 3),
            "PYDNET_ERROR_BAD_DESCRIPTOR",
        ),
        # the table's extent before its entries
        (
            put(put(small[:1000], OFF_FILE_SIZE, "Q", 1000), entry_at(0) + E_DTYPE, "I", 9),
            "PYDNET_ERROR_TRUNCATED",
        ),
        # the entries before the values
        (
            put(put(small, entry_at(20) + E_NDIM, "I", 9), ents[0]["offset"], "f", math.inf),
            "PYDNET_ERROR_BAD_TENSOR",
        ),
    ]
    for data, status in cases:
        refused(data, status)


def test_gap_bytes_are_not_interpreted(small):
    """The bytes between tensors are covered by the CRC but not read as values: a NaN pattern in
    an alignment gap loads (with the CRC fixed) and does not change the model."""
    ents = sorted(entries(small), key=lambda e: e["offset"])
    gaps = [(a["offset"] + a["nbytes"], b["offset"]) for a, b in zip(ents, ents[1:])]
    gaps = [(start, stop) for start, stop in gaps if stop - start >= 4]
    assert gaps
    data = small
    for start, stop in gaps:
        data = put_bytes(data, start, b"\xff" * (stop - start))
    x = small_input(SMALL, scale=2)
    assert np.array_equal(load(data).run_network(x), load(small).run_network(x))


def test_input_size_limit(small):
    """The largest nominal input the inference accepts (16384 a side) loads. (The C loader refuses
    larger ones, which docs/weights-format.md does not state and weights.py accepts: see the
    report.)"""
    assert load(put(small, OFF_HEIGHT, "I", 16384)).info.input_size == (16384, 12)
    assert load(put(small, OFF_WIDTH, "I", 16384)).info.input_size == (8, 16384)


# ------------------------------------------------------------------------------------------------
# BAD_DESCRIPTOR

_NAN = struct.unpack("<f", struct.pack("<I", 0x7FC00000))[0]
BAD_DESCRIPTOR_FIELDS = [
    # (id, offset, format, value, word the message must contain)
    ("num_levels=0", OFF_LEVELS, "I", 0, "num_levels"),
    ("num_levels=9", OFF_LEVELS, "I", 9, "num_levels"),
    ("num_levels=max", OFF_LEVELS, "I", 0xFFFFFFFF, "num_levels"),
    # 3 levels: encoder_channels[2] is 0 inside the levels; 1 level: [1] is non-zero past them
    ("num_levels=3", OFF_LEVELS, "I", 3, "encoder_channels"),
    ("num_levels=1", OFF_LEVELS, "I", 1, "encoder_channels"),
    ("encoder0=0", OFF_ENCODER, "I", 0, "encoder_channels"),
    ("encoder0=5000", OFF_ENCODER, "I", 5000, "encoder_channels"),
    ("encoder0=4097", OFF_ENCODER, "I", 4097, "encoder_channels"),
    ("encoder1=0", OFF_ENCODER + 4, "I", 0, "encoder_channels"),
    ("encoder1=max", OFF_ENCODER + 4, "I", 0xFFFFFFFF, "encoder_channels"),
    ("encoder2=1_past_levels", OFF_ENCODER + 8, "I", 1, "encoder_channels"),
    ("encoder7=16_past_levels", OFF_ENCODER + 28, "I", 16, "encoder_channels"),
    *[(f"decoder{j}=0", OFF_DECODER + 4 * j, "I", 0, "decoder") for j in range(4)],
    *[(f"decoder{j}=5000", OFF_DECODER + 4 * j, "I", 5000, "decoder") for j in range(4)],
    ("upsampler=0", OFF_UPSAMPLER, "I", 0, "upsampler_channels"),
    ("upsampler=5000", OFF_UPSAMPLER, "I", 5000, "upsampler_channels"),
    ("padding=2", OFF_PADDING, "I", 2, "padding"),
    ("padding=max", OFF_PADDING, "I", 0xFFFFFFFF, "padding"),
    ("resize=2", OFF_RESIZE, "I", 2, "resize"),
    ("resize=max", OFF_RESIZE, "I", 0x80000000, "resize"),
    ("alpha=nan", OFF_ALPHA, "f", _NAN, "leaky_alpha"),
    ("alpha=-1", OFF_ALPHA, "f", -1.0, "leaky_alpha"),
    ("alpha=2", OFF_ALPHA, "f", 2.0, "leaky_alpha"),
    ("alpha=inf", OFF_ALPHA, "f", math.inf, "leaky_alpha"),
    ("alpha=-inf", OFF_ALPHA, "f", -math.inf, "leaky_alpha"),
    (
        "alpha=1+ulp",
        OFF_ALPHA,
        "f",
        float(np.nextafter(np.float32(1), np.float32(2))),
        "leaky_alpha",
    ),
    ("scale=0", OFF_SCALE, "f", 0.0, "output_scale"),
    ("scale=-0", OFF_SCALE, "f", -0.0, "output_scale"),
    ("scale=-0.3", OFF_SCALE, "f", -0.3, "output_scale"),
    ("scale=nan", OFF_SCALE, "f", _NAN, "output_scale"),
    ("scale=inf", OFF_SCALE, "f", math.inf, "output_scale"),
    ("height=0", OFF_HEIGHT, "I", 0, "input size"),
    ("height=10", OFF_HEIGHT, "I", 10, "input size"),  # not a multiple of 2^2
    ("height=6", OFF_HEIGHT, "I", 6, "input size"),
    ("height=2", OFF_HEIGHT, "I", 2, "input size"),
    ("width=0", OFF_WIDTH, "I", 0, "input size"),
    ("width=14", OFF_WIDTH, "I", 14, "input size"),
    ("width=max", OFF_WIDTH, "I", 0xFFFFFFFF, "input size"),
    ("flags=0x100", OFF_FLAGS, "I", 0x100, "flags"),
    ("flags=7", OFF_FLAGS, "I", 7, "flags"),  # a relu head and a conv head
    ("flags=0x50", OFF_FLAGS, "I", 0x50, "output levels"),  # 5 of 4 levels
    ("flags=bit31", OFF_FLAGS, "I", 0x80000000, "flags"),
    ("tensor_count=25", OFF_COUNT, "I", 25, "tensor_count"),
    ("tensor_count=27", OFF_COUNT, "I", 27, "tensor_count"),
    ("tensor_count=0", OFF_COUNT, "I", 0, "tensor_count"),
    ("tensor_count=max", OFF_COUNT, "I", 0xFFFFFFFF, "tensor_count"),
    ("table_offset=0", OFF_TABLE, "Q", 0, "tensor_table_offset"),
    ("table_offset=224", OFF_TABLE, "Q", 224, "tensor_table_offset"),
    ("table_offset=127", OFF_TABLE, "Q", 127, "tensor_table_offset"),
    ("table_offset=2^63", OFF_TABLE, "Q", 2**63, "tensor_table_offset"),
    ("table_offset=2^64-1", OFF_TABLE, "Q", 2**64 - 1, "tensor_table_offset"),
    ("table_offset=128+2^32", OFF_TABLE, "Q", 128 + 2**32, "tensor_table_offset"),
    ("header_size=0", OFF_HEADER_SIZE, "I", 0, "header_size"),
    ("header_size=127", OFF_HEADER_SIZE, "I", 127, "header_size"),
    ("header_size=256", OFF_HEADER_SIZE, "I", 256, "header_size"),
    ("preamble_reserved=1", OFF_RESERVED, "I", 1, "reserved"),
]


@pytest.mark.parametrize(
    "offset,fmt,value,word",
    [f[1:] for f in BAD_DESCRIPTOR_FIELDS],
    ids=[f[0] for f in BAD_DESCRIPTOR_FIELDS],
)
def test_bad_descriptor_field(small, offset, fmt, value, word):
    refused(put(small, offset, fmt, value), "PYDNET_ERROR_BAD_DESCRIPTOR", word)


def test_bad_descriptor_on_default_file(default_file):
    """A few of the same on the full-size file (6 levels): levels 0 and 9, encoder past 6."""
    refused(put(default_file, OFF_LEVELS, "I", 0), "PYDNET_ERROR_BAD_DESCRIPTOR", "num_levels")
    refused(put(default_file, OFF_LEVELS, "I", 9), "PYDNET_ERROR_BAD_DESCRIPTOR", "num_levels")
    refused(put(default_file, OFF_ENCODER + 24, "I", 8), "PYDNET_ERROR_BAD_DESCRIPTOR")
    refused(put(default_file, OFF_HEIGHT, "I", 256 + 32), "PYDNET_ERROR_BAD_DESCRIPTOR")


@pytest.mark.parametrize(
    "offset,fmt,value,check",
    [
        (OFF_ALPHA, "f", 0.0, lambda i: i.leaky_alpha == 0.0),
        (OFF_ALPHA, "f", 1.0, lambda i: i.leaky_alpha == 1.0),
        (OFF_SCALE, "f", 1.0, lambda i: i.output_scale == 1.0),
        (OFF_SCALE, "f", 1e-3, lambda i: i.output_scale == float(np.float32(1e-3))),
        (OFF_PADDING, "I", 1, lambda i: i.padding == "tf_same"),
        (OFF_RESIZE, "I", 1, lambda i: i.resize == "tf_legacy"),
        (OFF_FLAGS, "I", 1, lambda i: i.untrained),
        (OFF_HEIGHT, "I", 4, lambda i: i.input_size == (4, 12)),
        (OFF_WIDTH, "I", 1024, lambda i: i.input_size == (8, 1024)),
    ],
)
def test_descriptor_edges_that_load(small, offset, fmt, value, check):
    """In-range values at the edges of each field load (and are reported)."""
    assert check(load(put(small, offset, fmt, value)).info)


@pytest.mark.parametrize(
    "offset,value",
    [
        (OFF_ENCODER, 5),  # conv1a would be [5, 3, 3, 3]
        (OFF_ENCODER + 4, 7),
        (OFF_DECODER, 6),
        (OFF_DECODER + 12, 3),
        (OFF_UPSAMPLER, 4),
        (OFF_ENCODER, 4096),
    ],
)
def test_channel_change_is_a_shape_mismatch(small, offset, value):
    """A valid channel count that the tensors do not have: the shapes no longer match."""
    refused(put(small, offset, "I", value), "PYDNET_ERROR_BAD_TENSOR", "shape")


# ------------------------------------------------------------------------------------------------
# BAD_TENSOR: the table


def _entry_cases(small: bytes) -> dict[str, tuple[int, bytes]]:
    """Named corruptions of one table entry: {id: (entry index, new 96 bytes)}."""
    ents = entries(small)
    raw = {
        e["index"]: bytearray(small[entry_at(e["index"]) : entry_at(e["index"]) + ENTRY])
        for e in ents
    }
    cases: dict[str, tuple[int, bytes]] = {}

    def case(name, index, edit):
        b = bytearray(raw[index])
        edit(b)
        cases[name] = (index, bytes(b))

    def set_name(value: bytes):
        def edit(b):
            b[0:48] = value.ljust(48, b"\0")[:48]

        return edit

    def pack(fmt, offset, *values):
        return lambda b: struct.pack_into("<" + fmt, b, offset, *values)

    last = len(ents) - 1
    size = len(small)
    for i in (0, 13, 16, last):
        e = ents[i]
        case(f"unknown_name-{i}", i, set_name(b"pyramid.conv9a.weight"))
        case(f"bogus_name-{i}", i, set_name(b"bogus"))
        case(f"case_changed-{i}", i, set_name(e["name"].upper().encode()))
        case(f"non_ascii-{i}", i, set_name(b"\xffpyramid"))
        case(f"empty_name-{i}", i, set_name(b""))
        case(f"unterminated_48-{i}", i, set_name(b"p" * 48))
        case(f"unterminated_name-{i}", i, set_name(e["name"].encode().ljust(48, b"x")))
        case(f"garbage_after_nul-{i}", i, set_name(e["name"].encode() + b"\0junk"))
        case(f"byte_after_nul_at_47-{i}", i, set_name(e["name"].encode().ljust(47, b"\0") + b"\1"))
        case(f"dtype0-{i}", i, pack("I", E_DTYPE, 0))
        case(f"dtype2-{i}", i, pack("I", E_DTYPE, 2))
        case(f"dtype_max-{i}", i, pack("I", E_DTYPE, 0xFFFFFFFF))
        case(f"ndim0-{i}", i, pack("I", E_NDIM, 0))
        case(f"ndim_plus1-{i}", i, pack("I", E_NDIM, e["ndim"] + 1))
        case(f"ndim_minus1-{i}", i, pack("I", E_NDIM, e["ndim"] - 1))
        case(f"ndim5-{i}", i, pack("I", E_NDIM, 5))
        case(f"shape0_plus1-{i}", i, pack("I", E_SHAPE, e["shape"][0] + 1))
        case(f"shape0_zero-{i}", i, pack("I", E_SHAPE, 0))
        if e["ndim"] < 4:
            case(f"shape_past_ndim-{i}", i, pack("I", E_SHAPE + 4 * e["ndim"], 1))
        case(f"nbytes_plus4-{i}", i, pack("Q", E_NBYTES, e["nbytes"] + 4))
        case(f"nbytes_minus4-{i}", i, pack("Q", E_NBYTES, e["nbytes"] - 4))
        case(f"nbytes0-{i}", i, pack("Q", E_NBYTES, 0))
        case(f"nbytes_max-{i}", i, pack("Q", E_NBYTES, 2**64 - 4))
        case(f"offset_plus4-{i}", i, pack("Q", E_OFFSET, e["offset"] + 4))
        case(f"offset_plus32-{i}", i, pack("Q", E_OFFSET, e["offset"] + 32))
        case(f"offset_minus1-{i}", i, pack("Q", E_OFFSET, e["offset"] - 1))
        case(f"offset_past_end-{i}", i, pack("Q", E_OFFSET, (size + 63) // 64 * 64))
        case(f"offset_far_past_end-{i}", i, pack("Q", E_OFFSET, 2**40))
        case(f"offset_2^63-{i}", i, pack("Q", E_OFFSET, 2**63))
        # aligned, and offset + nbytes wraps around 2^64 to a small number
        case(f"offset_wraps-{i}", i, pack("Q", E_OFFSET, 2**64 - 64))
        case(
            f"offset_end_over_by_64-{i}",
            i,
            pack("Q", E_OFFSET, (size - e["nbytes"]) // 64 * 64 + 64),
        )
        case(f"offset0-{i}", i, pack("Q", E_OFFSET, 0))
        case(f"offset_in_header-{i}", i, pack("Q", E_OFFSET, 64))
        case(f"offset_table_start-{i}", i, pack("Q", E_OFFSET, 128))
        case(f"offset_in_table-{i}", i, pack("Q", E_OFFSET, (table_end(small) - 1) // 64 * 64))
        for k in (0, 3, 7):
            case(f"reserved{k}-{i}", i, lambda b, k=k: b.__setitem__(E_RESERVED + k, 1))
    # shape permuted with the same number of elements
    conv = next(e for e in ents if e["ndim"] == 4 and e["shape"][0] != e["shape"][1])
    s = conv["shape"]
    case("shape_transposed", conv["index"], pack("4I", E_SHAPE, s[1], s[0], s[2], s[3]))
    # a bias entry given ndim and shape of a weight (and the matching nbytes)
    w = ents[0]
    case(
        "bias_with_weight_shape",
        1,
        pack("II4IQQ", E_DTYPE, 1, 4, *w["shape"], ents[1]["offset"], w["nbytes"]),
    )
    return cases


_SMALL_ENTRY_CASES = _entry_cases(encode(SMALL))


@pytest.mark.parametrize("case", sorted(_SMALL_ENTRY_CASES))
def test_bad_table_entry(small, case):
    index, new = _SMALL_ENTRY_CASES[case]
    refused(put_bytes(small, entry_at(index), new), "PYDNET_ERROR_BAD_TENSOR")


@pytest.mark.parametrize("dst,src", [(1, 0), (0, 1), (0, 25), (25, 0), (13, 12), (17, 16)])
def test_duplicate_entry(small, dst, src):
    """Entry dst replaced by a copy of entry src (name, shape, range: only the repeat is wrong)."""
    bad = put_bytes(small, entry_at(dst), small[entry_at(src) : entry_at(src) + ENTRY])
    refused(bad, "PYDNET_ERROR_BAD_TENSOR", entries(small)[src]["name"])


@pytest.mark.parametrize("dst,src", [(1, 3), (0, 2), (25, 15)])
def test_duplicate_name_only(small, dst, src):
    """Entry dst given the name of entry src (same kind of tensor, so the shape may even fit)."""
    bad = put_bytes(small, entry_at(dst), small[entry_at(src) : entry_at(src) + 48])
    refused(bad, "PYDNET_ERROR_BAD_TENSOR")


def test_overlapping_tensors(small):
    ents = entries(small)
    first = ents[0]  # conv1a.weight, 432 bytes: several 64-byte lines
    assert first["nbytes"] > 128
    for index in (1, 2, 25):
        # the same start, and a start inside the first tensor's range
        for offset in (first["offset"], first["offset"] + 64, first["offset"] + 384):
            if offset + ents[index]["nbytes"] > len(small):
                continue
            bad = put(small, entry_at(index) + E_OFFSET, "Q", offset)
            refused(bad, "PYDNET_ERROR_BAD_TENSOR", "overlap")
    # the first tensor moved onto the last one's start (ranges overlap, both inside the file)
    last = ents[-1]
    start = last["offset"] - (first["nbytes"] // 64) * 64
    bad = put(small, entry_at(0) + E_OFFSET, "Q", start)
    refused(bad, "PYDNET_ERROR_BAD_TENSOR")


def test_adjacent_tensors_do_not_overlap(small):
    """Ranges that touch (one starts exactly where the other ends) are not an overlap: the
    encoder lays out conv1b.weight (576 bytes, a multiple of 64) and its bias back to back."""
    ents = entries(small)
    ends = {e["offset"] + e["nbytes"]: e["name"] for e in ents}
    touching = [(ends[e["offset"]], e["name"]) for e in ents if e["offset"] in ends]
    assert ("pyramid.conv1b.weight", "pyramid.conv1b.bias") in touching
    assert load(small).info.tensor_count == 26


# ------------------------------------------------------------------------------------------------
# BAD_VALUE


@pytest.mark.parametrize(
    "bits",
    [0x7FC00000, 0xFFC00000, 0x7F800001, 0x7F800000, 0xFF800000],
    ids=["nan", "-nan", "snan", "inf", "-inf"],
)
@pytest.mark.parametrize("where", ["first", "bias", "last"])
def test_non_finite_weight(small, bits, where):
    ents = entries(small)
    e = {"first": ents[0], "bias": ents[13], "last": ents[-1]}[where]
    element = {"first": 0, "bias": e["nbytes"] // 4 // 2, "last": e["nbytes"] // 4 - 1}[where]
    bad = put(small, e["offset"] + 4 * element, "I", bits)
    refused(bad, "PYDNET_ERROR_BAD_VALUE", e["name"])


def test_non_finite_weight_default_file(default_file):
    ents = entries(default_file)
    e = ents[-1]  # L2.upsampler.bias
    refused(put(default_file, e["offset"], "f", math.inf), "PYDNET_ERROR_BAD_VALUE", e["name"])
    e = ents[40]
    refused(
        put(default_file, e["offset"] + 8, "I", 0x7FC00000), "PYDNET_ERROR_BAD_VALUE", e["name"]
    )


def test_large_finite_weights_load(small):
    """Finite extremes are values, not errors (float32 max, subnormals, -0)."""
    e = entries(small)[0]
    data = small
    for k, value in enumerate((3.4028234663852886e38, -3.4028234663852886e38, 1e-45, -0.0)):
        data = put(data, e["offset"] + 4 * k, "f", value)
    load(data)


# ------------------------------------------------------------------------------------------------
# agreement with the independent Python reader


def test_python_reader_agrees_on_the_valid_file(small):
    desc, tensors = W.decode_weights(small)
    assert desc == SMALL
    assert load(small).info.parameter_count == sum(t.size for t in tensors.values())


# ------------------------------------------------------------------------------------------------
# random mutations


def _mutations(data: bytes, n: int, seed: int):
    """n (description, bytes) random mutations of data: byte flips, truncations and u32/u64
    overwrites of header and table fields, each with the CRC fixed up or not."""
    rng = np.random.default_rng(seed)
    end = table_end(data)
    size = len(data)
    interesting32 = [0, 1, 2, 3, 4, 8, 9, 63, 64, 127, 128, 4096, 4097]
    interesting32 += [2**31 - 1, 2**31, 2**32 - 1, 2**32 - 64]
    interesting64 = [0, 1, 64, 128, size, size - 64, size + 64, 2**32, 2**63]
    interesting64 += [2**64 - 1, 2**64 - 64, 2**64 - size]
    for i in range(n):
        buf = bytearray(data)
        kind = ("flip", "truncate", "u32", "u64", "multi")[i % 5]
        if kind == "flip":
            pos = int(rng.integers(0, len(buf)))
            buf[pos] ^= int(rng.integers(1, 256))
            what = f"flip@{pos}"
        elif kind == "truncate":
            cut = int(rng.integers(0, len(buf)))
            buf = buf[:cut]
            if rng.random() < 0.5 and cut >= 24:
                struct.pack_into("<Q", buf, OFF_FILE_SIZE, cut)
            what = f"truncate@{cut}"
        elif kind == "u32":
            pos = int(rng.integers(0, end // 4)) * 4
            old = struct.unpack_from("<I", buf, pos)[0]
            choice = rng.random()
            if choice < 0.4:
                value = interesting32[int(rng.integers(0, len(interesting32)))]
            elif choice < 0.7:
                value = (old + int(rng.integers(-3, 4))) % 2**32
            else:
                value = int(rng.integers(0, 2**32))
            struct.pack_into("<I", buf, pos, value)
            what = f"u32@{pos}={value}"
        elif kind == "u64":
            if rng.random() < 0.8:  # a table entry's data_offset or nbytes
                index = int(rng.integers(0, (end - HEADER) // ENTRY))
                pos = entry_at(index) + (E_OFFSET if rng.random() < 0.5 else E_NBYTES)
            else:
                pos = (OFF_FILE_SIZE, OFF_TABLE)[int(rng.integers(0, 2))]
            old = struct.unpack_from("<Q", buf, pos)[0]
            choice = rng.random()
            if choice < 0.5:
                value = interesting64[int(rng.integers(0, len(interesting64)))]
            elif choice < 0.8:
                value = (old + 64 * int(rng.integers(-3, 4)) + int(rng.integers(0, 2)) * 4) % 2**64
            else:
                value = int(rng.integers(0, 2**63)) * 2 + int(rng.integers(0, 2))
            struct.pack_into("<Q", buf, pos, value)
            what = f"u64@{pos}={value}"
        else:
            positions = rng.integers(0, len(buf), size=int(rng.integers(2, 9)))
            for pos in positions:
                buf[int(pos)] = int(rng.integers(0, 256))
            what = f"bytes@{sorted(int(p) for p in positions)}"
        fixed = len(buf) >= 32 and rng.random() < 0.6
        yield f"{what}{' +crc' if fixed else ''}", (fix_crc(buf) if fixed else bytes(buf))


def test_random_mutations_never_crash(small):
    """300 random corruptions: each loads (and then runs) or raises WeightsError with a
    file-format status, through the guarded buffer; never a crash, a hang or another error."""
    x = small_input(SMALL, scale=2)
    outcomes: dict[str, int] = {}
    for what, data in _mutations(small, 300, seed=2024):
        try:
            model = load(data)
        except WeightsError as err:
            assert err.status in FILE_STATUSES, f"{what}: {err.status}: {err}"
            assert str(err), what
            outcomes[err.status] = outcomes.get(err.status, 0) + 1
            code, _, ptr = raw_load(data)
            assert status_name(code) == err.status and ptr == ffi.NULL, what
            continue
        outcomes["loaded"] = outcomes.get("loaded", 0) + 1
        assert model.info.num_levels == SMALL.num_levels, what
        model.run_network(x)  # may be non-finite with mutated weights; must not crash
    # the mutations reach past the checksum: every refusal class but the magic/version shows up
    for status in (
        "PYDNET_ERROR_TRUNCATED",
        "PYDNET_ERROR_CHECKSUM",
        "PYDNET_ERROR_BAD_DESCRIPTOR",
        "PYDNET_ERROR_BAD_TENSOR",
    ):
        assert outcomes.get(status, 0) > 0, outcomes
    assert outcomes.get("loaded", 0) > 0, outcomes


def test_random_mutations_agree_with_python_reader(small):
    """The C loader and weights.py's independent reader (docs: "gives the same status names")
    agree on every mutated file: the same status, or both accept."""
    disagreements = []
    for what, data in _mutations(small, 300, seed=7):
        try:
            W.decode_weights(data)
            python = "PYDNET_OK"
        except W.WeightsFormatError as err:
            python = err.status
        code, _, ptr = raw_load(data)
        if ptr != ffi.NULL:
            lib.pydnet_free(ptr)
        c = status_name(code)
        if c == python:
            continue
        disagreements.append(f"{what}: C {c}, Python {python}")
    assert not disagreements, "\n".join(disagreements)
