"""TensorFlow 1 checkpoints of the authors' graphs, read without TensorFlow.

TensorFlow itself (tensorflow-cpu 2.22, tf.compat.v1) builds the authors' graphs with their
variable scopes (IROS18 PyD-Net, 6 levels, and PyDNet2, 4 levels, with Adam slots), saves them
with tf.compat.v1.train.Saver and computes the full-size disparities; the converted weights.bin
must give the same on the engine within 1e-5. The reader itself is checked on the authors' real
index files (../shared/fixtures) and on damaged bundles.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pydnet_engine
from conftest import PYDNET2, returns_soon
from pydnet_engine import CheckpointError, TFCheckpointError
from pydnet_engine.errors import OutputError
from pydnet_engine.importers.tensorflow import (
    convert_tf_checkpoint,
    plan_tf_checkpoint,
    tf_checkpoint_to_tensors,
)
from pydnet_engine.importers.tf_bundle import TFCheckpoint, crc32c, resolve_prefix
from pydnet_engine.weights import expected_shapes, read_weights
from tf_models import IROS18, authors_checkpoint, authors_graph, tensorflow_or_skip

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "fixtures"
TOLERANCE = 1e-5  # the bound on |engine - TensorFlow|, full-size disparities

# ------------------------------------------------------------------------------------------------
# CRC-32C


def _crc32c_bitwise(data: bytes) -> int:
    """The textbook bit-at-a-time CRC-32C: an independent check of the table-driven one."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def test_crc32c_known_values() -> None:
    # RFC 3720 (iSCSI) appendix B.4 test vectors, and the classic check value.
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E
    assert crc32c(b"") == 0


@pytest.mark.parametrize("n", [1, 255, 65535, 65536, 65537, 100_003, 300_000])
def test_crc32c_long_inputs_match_bitwise(n: int) -> None:
    """The chunked numpy path (n >= 65536) and its tail against the bit-at-a-time CRC."""
    data = np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes()
    assert crc32c(data) == _crc32c_bitwise(data)


# ------------------------------------------------------------------------------------------------
# The authors' real index files


def _fixture(name: str) -> Path:
    path = FIXTURES / f"{name}.index"
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    return path


def test_iros18_index_accepted() -> None:
    """82 float32 variables, exactly the names and shapes of PyD-Net: nothing missing, skipped or
    unexpected, and the architecture read from the shapes is IROS18's."""
    ckpt = TFCheckpoint(_fixture("pydnet_iros18"), check_shards=False)
    assert ckpt.num_shards == 1 and not ckpt.big_endian
    assert len(ckpt.entries) == 82
    assert all(e.dtype == "float32" and e.readable for e in ckpt.entries.values())
    desc, names, notes = plan_tf_checkpoint(ckpt)
    assert desc == IROS18
    assert list(names) == list(expected_shapes(IROS18))
    assert sorted(names.values()) == sorted(ckpt.entries)
    assert names["pyramid.conv1a.weight"] == "model/pyramid/conv1a/weights"
    assert names["L6.estimator.disp3.weight"] == "model/L6/estimator/disp-3/weights"
    assert names["L2.upsampler.bias"] == "model/L2/upsampler/biases"
    assert ckpt.entries["model/L2/estimator/disp-3/weights"].shape == (3, 3, 40, 96)
    assert ckpt.entries["model/L2/upsampler/weights"].shape == (2, 2, 8, 8)
    # Entries tile the data shard: sorted by offset, each starts where the previous ends.
    spans = sorted((e.offset, e.size) for e in ckpt.entries.values())
    assert all(a + n == b for (a, n), (b, _) in zip(spans, spans[1:]))
    assert sum(n for _, n in spans) == 4 * 1971624  # PyD-Net's parameter count
    assert any("PyD-Net (IROS 2018)" in n for n in notes)


def test_pydnet2_index_accepted() -> None:
    """165 entries: 54 model variables of the 4-level PyDNet2, 108 Adam slots and three training
    scalars (beta powers and the int32 step counter 'Variable'), skipped."""
    ckpt = TFCheckpoint(_fixture("pydnet2_its"), check_shards=False)
    assert len(ckpt.entries) == 165
    assert ckpt.entries["Variable"].dtype == "int32" and ckpt.entries["Variable"].shape == ()
    desc, names, notes = plan_tf_checkpoint(ckpt)
    assert desc == PYDNET2
    assert list(names) == list(expected_shapes(PYDNET2))
    skipped = set(ckpt.entries) - set(names.values())
    assert len(skipped) == 111
    assert {"Variable", "beta1_power", "beta2_power"} <= skipped
    assert all(n.endswith(("/Adam", "/Adam_1")) for n in skipped - {"Variable", "beta1_power",
                                                                   "beta2_power"})  # fmt: skip
    assert any("PyDNet2 (T-ITS)" in n for n in notes)
    assert any("skipped 111" in n for n in notes)


def test_fixture_without_data_is_refused_clearly(tmp_path: Path) -> None:
    """The released index without its .data shard: refused before anything is written."""
    index = _fixture("pydnet_iros18")
    shutil.copy(index, tmp_path / "pydnet.index")
    out = tmp_path / "w.bin"
    with pytest.raises(CheckpointError, match=r"pydnet\.data-00000-of-00001: missing"):
        convert_tf_checkpoint(tmp_path / "pydnet", out)
    assert not out.exists()


# ------------------------------------------------------------------------------------------------
# Checkpoints written by TensorFlow


@pytest.mark.parametrize("variant", ["iros18", "pydnet2"])
def test_tensorflow_checkpoint_matches_tensorflow(variant: str, tf_root: str, tmp_path: Path):
    """convert.py on a checkpoint TensorFlow wrote; the engine's full-size disparities of levels
    1-3 on three photographs (two sizes) are TensorFlow's within 1e-5."""
    prefix, images, expected = authors_checkpoint(variant, tf_root)
    out = tmp_path / "w.bin"
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "convert.py"), prefix, str(out)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    name = "PyD-Net (IROS 2018)" if variant == "iros18" else "PyDNet2 (T-ITS)"
    assert f"variant: {name}" in run.stdout
    desc, _ = read_weights(out)
    assert desc == (IROS18 if variant == "iros18" else PYDNET2)
    if variant == "pydnet2":  # 54 x (Adam, Adam_1) slots, two beta powers and the step
        assert "skipped 111 optimizer/training variable(s): Variable, beta1_power" in run.stdout
    model = pydnet_engine.load(out, threads=2)
    worst = 0.0
    for (i, level), tf_disp in expected.items():
        img = images[i]
        got = model.infer(img, level, size=img.shape[:2])
        assert got.shape == tf_disp.shape
        err = float(np.max(np.abs(got - tf_disp)))
        worst = max(worst, err)
        assert err <= TOLERANCE, f"{variant} image {i} level {level}: max |engine - TF| {err:.3g}"
        assert float(np.ptp(tf_disp)) > 1e-3, "a flat disparity would prove little"
    print(f"{variant}: max |engine - TensorFlow| over {len(expected)} outputs: {worst:.3g}")


def test_converted_tensors_are_the_checkpoint_values(tf_root: str) -> None:
    """The tensors are TensorFlow's values permuted (3, 2, 0, 1), bit for bit: read here with
    tf.train.load_checkpoint, independently of our reader."""
    tf = tensorflow_or_skip()
    prefix, _, _ = authors_checkpoint("pydnet2", tf_root)
    _, tensors, _ = tf_checkpoint_to_tensors(prefix)
    reader = tf.train.load_checkpoint(prefix)
    names = plan_tf_checkpoint(TFCheckpoint(prefix))[1]
    for ours, tf_name in names.items():
        value = reader.get_tensor(tf_name)
        if value.ndim == 4:
            value = value.transpose(3, 2, 0, 1)
        assert np.array_equal(tensors[ours], value), ours
    # ...and every entry of our reader, including the skipped ones, agrees with TensorFlow's.
    ckpt = TFCheckpoint(prefix)
    shapes = reader.get_variable_to_shape_map()
    assert set(shapes) == set(ckpt.entries)
    for name, entry in ckpt.entries.items():
        assert tuple(shapes[name]) == entry.shape, name
        assert np.array_equal(ckpt.read(name), reader.get_tensor(name)), name


# ------------------------------------------------------------------------------------------------
# Damaged and incomplete bundles


def _copy(tf_root: str, tmp_path: Path, variant: str = "iros18") -> Path:
    prefix, _, _ = authors_checkpoint(variant, tf_root)
    src = Path(prefix)
    for f in src.parent.glob(src.name + ".*"):
        shutil.copy(f, tmp_path / f.name)
    return tmp_path / src.name


def _refused(prefix: Path, match: str) -> None:
    out = prefix.parent / "out.bin"
    with pytest.raises(CheckpointError, match=match):
        convert_tf_checkpoint(prefix, out)
    assert not out.exists()


def test_bad_tensor_checksum_refused(tf_root: str, tmp_path: Path) -> None:
    prefix = _copy(tf_root, tmp_path)
    entry = TFCheckpoint(prefix).entries["model/pyramid/conv3b/weights"]
    data = bytearray(Path(f"{prefix}.data-00000-of-00001").read_bytes())
    data[entry.offset + 100] ^= 0x01
    Path(f"{prefix}.data-00000-of-00001").write_bytes(data)
    _refused(prefix, r"checksum mismatch in tensor model/pyramid/conv3b/weights")


def test_bad_index_checksum_refused(tf_root: str, tmp_path: Path) -> None:
    prefix = _copy(tf_root, tmp_path)
    index = bytearray(Path(f"{prefix}.index").read_bytes())
    index[40] ^= 0x20  # inside the first data block
    Path(f"{prefix}.index").write_bytes(index)
    _refused(prefix, r"checksum mismatch in the data block")


def test_missing_shard_refused(tf_root: str, tmp_path: Path) -> None:
    prefix = _copy(tf_root, tmp_path)
    os.remove(f"{prefix}.data-00000-of-00001")
    _refused(prefix, r"model\.data-00000-of-00001: missing")


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_shard_that_is_not_a_file_refused(tf_root: str, tmp_path: Path, kind: str) -> None:
    """A FIFO or folder in a shard's place is named as such (it was called missing), and the
    FIFO is not waited on."""
    prefix = _copy(tf_root, tmp_path)
    shard = f"{prefix}.data-00000-of-00001"
    os.remove(shard)
    if kind == "fifo":
        os.mkfifo(shard)
    else:
        os.mkdir(shard)
    _refused(prefix, r"model\.data-00000-of-00001: not a regular file")


@pytest.mark.parametrize("kind", ["fifo", "zeros"])
def test_state_file_that_is_not_a_file_is_passed_over(
    tf_root: str, tmp_path: Path, kind: str
) -> None:
    """A FIFO as the folder's checkpoint state file hung the converter; /dev/zero was read
    until memory ran out. Neither is a state file: the folder's one index is the checkpoint."""
    prefix = _copy(tf_root, tmp_path)
    state = tmp_path / "checkpoint"
    if kind == "fifo":
        os.mkfifo(state)
    else:
        state.symlink_to("/dev/zero")
    assert returns_soon(lambda: resolve_prefix(tmp_path)) == prefix
    out = tmp_path / "out.bin"
    returns_soon(lambda: convert_tf_checkpoint(tmp_path, out))
    assert read_weights(out)[0].num_levels == 6


def test_oversized_index_refused_unread(tf_root: str, tmp_path: Path) -> None:
    """An index is read whole: a huge one is refused by its size (it was read into memory)."""
    prefix = _copy(tf_root, tmp_path)
    os.truncate(f"{prefix}.index", 300 << 20)  # sparse: no disk used
    _refused(prefix, r"model\.index: larger than 256 MiB")


def test_state_file_is_not_an_output(tf_root: str, tmp_path: Path) -> None:
    """The state file that named the prefix is an input too: writing over it is refused."""
    _copy(tf_root, tmp_path)
    state = tmp_path / "checkpoint"
    state.write_text('model_checkpoint_path: "model"\n')
    with pytest.raises(OutputError, match="is the input"):
        convert_tf_checkpoint(tmp_path, state)
    assert state.read_text() == 'model_checkpoint_path: "model"\n'


def test_truncated_shard_refused(tf_root: str, tmp_path: Path) -> None:
    prefix = _copy(tf_root, tmp_path)
    shard = Path(f"{prefix}.data-00000-of-00001")
    shard.write_bytes(shard.read_bytes()[:-10])
    _refused(prefix, r"truncated or belongs to another checkpoint")


@pytest.mark.parametrize("cut", [0, 10, 47, 100, -49, -1])
def test_truncated_index_refused(tf_root: str, tmp_path: Path, cut: int) -> None:
    prefix = _copy(tf_root, tmp_path)
    index = Path(f"{prefix}.index")
    data = index.read_bytes()
    index.write_bytes(data[:cut])
    _refused(prefix, r"model\.index: ")


def _save_variant(path: Path, drop: str | None = None, extra: str | None = None) -> Path:
    """The authors' IROS18 graph saved by TensorFlow without the variable ``drop`` and/or with
    one more variable ``extra``."""
    tf = tensorflow_or_skip()
    graph = tf.Graph()
    with graph.as_default():
        v1 = tf.compat.v1
        authors_graph(tf, v1.placeholder(tf.float32, [1, 64, 128, 3]), IROS18)
        if extra is not None:
            v1.get_variable(extra, [3, 3, 8, 8])
        keep = [v for v in v1.global_variables() if drop is None or drop not in v.name]
        with v1.Session(graph=graph) as sess:
            sess.run(v1.global_variables_initializer())
            saver = v1.train.Saver(var_list=keep)
            return Path(saver.save(sess, str(path), write_meta_graph=False))


def test_missing_variable_refused(tmp_path: Path) -> None:
    """A checkpoint TensorFlow wrote without one variable: named in the message."""
    prefix = _save_variant(tmp_path / "partial", drop="L1/estimator/disp-6/biases")
    _refused(prefix, r"missing variables \(1\): model/L1/estimator/disp-6/biases")


def test_unexpected_variable_refused(tmp_path: Path) -> None:
    prefix = _save_variant(tmp_path / "extra", extra="model/L1/refiner/weights")
    _refused(prefix, r"unexpected variables \(1\): model/L1/refiner/weights")


def test_not_a_checkpoint_refused(tmp_path: Path) -> None:
    (tmp_path / "x.index").write_bytes(b"hello, this is not a table" * 3)
    _refused(tmp_path / "x", r"not a TensorFlow checkpoint index")
    _refused(tmp_path / "nothing", r"nothing\.index: no such file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TFCheckpointError, match="without a TensorFlow checkpoint"):
        resolve_prefix(tmp_path / "empty")


def test_prefix_forms(tf_root: str, tmp_path: Path) -> None:
    """The prefix, its .index, a .data shard and the directory (with TensorFlow's 'checkpoint'
    state file, or a single .index) all name the same checkpoint."""
    prefix = _copy(tf_root, tmp_path)
    for form in (prefix, f"{prefix}.index", f"{prefix}.data-00000-of-00001", tmp_path):
        assert resolve_prefix(form) == prefix, form
    (tmp_path / "checkpoint").write_text('model_checkpoint_path: "model"\n')
    assert resolve_prefix(tmp_path) == prefix


def test_cli_errors(tmp_path: Path) -> None:
    """convert.py exits 2 with a one-line reason for a checkpoint it cannot read."""
    shutil.copy(_fixture("pydnet_iros18"), tmp_path / "pydnet.index")
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "convert.py"), str(tmp_path / "pydnet"),
         str(tmp_path / "w.bin")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert run.returncode == 2
    assert "convert.py: error:" in run.stderr and "missing" in run.stderr
    assert not (tmp_path / "w.bin").exists()


def test_random_index_damage_never_crashes(tf_root: str, tmp_path: Path) -> None:
    """400 random byte changes and cuts of a real index: each is read or refused with
    TFCheckpointError (the block CRCs catch nearly all), never another exception."""
    prefix = _copy(tf_root, tmp_path, "pydnet2")
    index = Path(f"{prefix}.index")
    original = index.read_bytes()
    rng = np.random.default_rng(11)
    outcomes = {"read": 0, "refused": 0}
    for trial in range(400):
        data = bytearray(original)
        if trial % 4 == 3:
            data = data[: int(rng.integers(0, len(data)))]
        else:
            for _ in range(int(rng.integers(1, 4))):
                data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
        index.write_bytes(bytes(data))
        try:
            TFCheckpoint(prefix)
            outcomes["read"] += 1
        except TFCheckpointError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 300, outcomes


# A minimal writer of the index format (LevelDB table: one data block, restart at every entry,
# an index block, the footer), to craft entries whose block checksums are right but whose
# contents are not; built from the format's description, not from the reader.


def _varint_bytes(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, wire: int, payload: bytes | int) -> bytes:
    key = _varint_bytes(number << 3 | wire)
    if wire == 0:
        return key + _varint_bytes(int(payload))  # type: ignore[arg-type]
    if wire == 5:
        return key + int(payload).to_bytes(4, "little")  # type: ignore[arg-type]
    assert isinstance(payload, bytes)
    return key + _varint_bytes(len(payload)) + payload


def _mask(crc: int) -> int:
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _block(entries: list[tuple[bytes, bytes]]) -> bytes:
    body, restarts = bytearray(), []
    for key, value in entries:
        restarts.append(len(body))
        body += _varint_bytes(0) + _varint_bytes(len(key)) + _varint_bytes(len(value))
        body += key + value
    for r in restarts or [0]:
        body += r.to_bytes(4, "little")
    body += len(restarts or [0]).to_bytes(4, "little")
    return bytes(body)


def _table(entries: list[tuple[bytes, bytes]], repeat: int = 1) -> bytes:
    out = bytearray()

    def put(block: bytes) -> bytes:
        handle = _varint_bytes(len(out)) + _varint_bytes(len(block))
        out.extend(block + b"\0" + _mask(crc32c(block + b"\0")).to_bytes(4, "little"))
        return handle

    data_handle = put(_block(entries))
    meta_handle = put(_block([]))
    separators = [entries[-1][0] + b"\xff" * (i + 1) for i in range(repeat)]
    index_handle = put(_block([(key, data_handle) for key in separators]))
    footer = (meta_handle + index_handle).ljust(40, b"\0")
    return bytes(out + footer + (0xDB4775248B80FB57).to_bytes(8, "little"))


def _entry(dtype: int, shape: tuple[int, ...], offset: int, size: int, crc: int, **extra) -> bytes:
    dims = b"".join(_field(2, 2, _field(1, 0, d & (2**64 - 1))) for d in shape)
    out = _field(1, 0, dtype) + _field(2, 2, dims)
    if extra.get("shard"):
        out += _field(3, 0, extra["shard"])
    out += _field(4, 0, offset) + _field(5, 0, size) + _field(6, 5, _mask(crc))
    if extra.get("sliced"):
        out += _field(7, 2, b"")
    return out


def _header(shards: int = 1, endianness: int = 0, min_consumer: int = 0, bad: bytes = b"") -> bytes:
    version = _field(1, 0, 1) + (_field(2, 0, min_consumer) if min_consumer else b"")
    version += _field(3, 2, bad) if bad else b""  # bad_consumers, packed as proto3 writes it
    return (
        _field(1, 0, shards)
        + (_field(2, 0, endianness) if endianness else b"")
        + _field(3, 2, version)
    )


def _write_bundle(tmp_path: Path, entries: list[tuple[bytes, bytes]], data: bytes) -> Path:
    prefix = tmp_path / "crafted"
    Path(f"{prefix}.index").write_bytes(_table(entries))
    Path(f"{prefix}.data-00000-of-00001").write_bytes(data)
    return prefix


def test_crafted_bundle_reads(tmp_path: Path) -> None:
    """The hand-written table is read back: values, shapes and both byte orders."""
    a = np.arange(6, dtype="<f4").reshape(2, 3)
    b = np.array([1.5, -2.0], dtype=">f4")
    data = a.tobytes() + b.tobytes()
    little = _write_bundle(tmp_path, [
        (b"", _header()),
        (b"a", _entry(1, (2, 3), 0, 24, crc32c(a.tobytes()))),
    ], data)  # fmt: skip
    ckpt = TFCheckpoint(little)
    assert np.array_equal(ckpt.read("a"), a) and ckpt.read("a").dtype == np.float32
    big = _write_bundle(tmp_path, [
        (b"", _header(endianness=1)),
        (b"b", _entry(1, (2,), 24, 8, crc32c(b.tobytes()))),
    ], data)  # fmt: skip
    assert np.array_equal(TFCheckpoint(big).read("b"), [1.5, -2.0])


@pytest.mark.parametrize(
    "entries,message",
    [
        ([(b"", _header(min_consumer=2))], "bundle readers of version 2"),
        ([(b"", _header(bad=bytes([0, 1])))], "version 1"),  # this reader's version is bad
        ([(b"", _header(shards=0))], "0 shards"),
        ([(b"", _header(endianness=3))], "unknown endianness 3"),
        ([(b"a", _entry(1, (2,), 0, 8, 0))], "no bundle header"),
        ([(b"", _header()), (b"a", _entry(1, (2, 3), 0, 20, 0))], "20 bytes for a float32"),
        ([(b"", _header()), (b"a", _entry(1, (-2,), 0, 8, 0))], "negative dimension"),
        ([(b"", _header()), (b"a", _entry(1, (2,), 0, 8, 0, shard=1))], "shard 1, but"),
        ([(b"", _header()), (b"a", b"\x08")], "a: a corrupt entry"),
        ([(b"", _header()), (b"\xff\xfe", _entry(1, (2,), 0, 8, 0))], "not UTF-8"),
    ],
)
def test_crafted_bad_entries_refused(tmp_path: Path, entries, message: str) -> None:
    prefix = _write_bundle(tmp_path, entries, bytes(64))
    with pytest.raises(TFCheckpointError, match=message):
        TFCheckpoint(prefix)


def test_crafted_unreadable_tensors(tmp_path: Path) -> None:
    """Strings and partitioned variables are listed but cannot be read, and say why."""
    prefix = _write_bundle(tmp_path, [
        (b"", _header()),
        (b"s", _entry(7, (), 0, 5, 0)),
        (b"v", _entry(1, (4,), 0, 0, 0, sliced=True)),
        (b"w", _entry(1, (2,), 0, 8, 12345)),
    ], bytes(64))  # fmt: skip
    ckpt = TFCheckpoint(prefix)
    assert ckpt.entries["s"].dtype == "string" and not ckpt.entries["s"].readable
    with pytest.raises(TFCheckpointError, match="a string tensor"):
        ckpt.read("s")
    with pytest.raises(TFCheckpointError, match="partitioned variable"):
        ckpt.read("v")
    with pytest.raises(TFCheckpointError, match="checksum mismatch in tensor w"):
        ckpt.read("w")


def test_crafted_repeated_block_handles_refused(tmp_path: Path) -> None:
    """An index whose handles all name the same data block (reading it N times over would grow
    quadratically with the file): refused at the second handle."""
    prefix = tmp_path / "repeat"
    entries = [(b"", _header()), (b"a", _entry(1, (2,), 0, 8, 0))]
    Path(f"{prefix}.index").write_bytes(_table(entries, repeat=50))
    with pytest.raises(TFCheckpointError, match="overlap or are out of order"):
        TFCheckpoint(prefix, check_shards=False)


def test_crafted_huge_tensor_refused_before_reading(tmp_path: Path) -> None:
    """A 1 TB tensor in a 64-byte shard, index read without the shard check: read() compares
    with the shard's size first instead of allocating."""
    prefix = _write_bundle(tmp_path, [
        (b"", _header()),
        (b"a", _entry(1, (2**38,), 0, 2**40, 0)),
    ], bytes(64))  # fmt: skip
    ckpt = TFCheckpoint(prefix, check_shards=False)
    with pytest.raises(TFCheckpointError, match="64 bytes, but a is at bytes 0 to 1099511627776"):
        ckpt.read("a")
    with pytest.raises(TFCheckpointError, match="truncated or belongs to another checkpoint"):
        TFCheckpoint(prefix)


def test_partitioned_variable_listed_not_fatal(tmp_path: Path) -> None:
    """TensorFlow stores a partitioned variable as a sliced entry plus slice entries under
    NUL-prefixed keys: the checkpoint stays readable, the variable is listed and refused."""
    tf = tensorflow_or_skip()
    graph = tf.Graph()
    with graph.as_default():
        v1 = tf.compat.v1
        whole_var = v1.get_variable("whole", [4, 3])
        v1.get_variable("split", [6, 2], partitioner=v1.fixed_size_partitioner(3))
        with v1.Session(graph=graph) as sess:
            sess.run(v1.global_variables_initializer())
            prefix = v1.train.Saver().save(sess, str(tmp_path / "p"), write_meta_graph=False)
            whole = sess.run(whole_var.read_value())
    ckpt = TFCheckpoint(prefix)
    assert set(ckpt.entries) == {"whole", "split"}
    assert ckpt.entries["split"].sliced and ckpt.entries["split"].shape == (6, 2)
    assert np.array_equal(ckpt.read("whole"), whole)
    with pytest.raises(TFCheckpointError, match="partitioned variable"):
        ckpt.read("split")


def test_partitioned_pydnet_variable_is_named_as_such(tf_root: str, tmp_path: Path) -> None:
    """A PyD-Net checkpoint with one variable saved partitioned was refused as "a float32
    tensor, expected float32"; the message says what it is and what to do."""
    tf = tensorflow_or_skip()
    (tmp_path / "src").mkdir()
    source = TFCheckpoint(_copy(tf_root, tmp_path / "src"))
    split = "model/pyramid/conv1a/biases"
    graph = tf.Graph()
    with graph.as_default():
        v1 = tf.compat.v1
        for name, entry in source.entries.items():
            if entry.readable and entry.dtype == "float32":
                value = source.read(name)
                if name == split:  # its parts would each take the whole value: zeros
                    v1.get_variable(
                        name, value.shape, initializer=v1.zeros_initializer(),
                        partitioner=v1.fixed_size_partitioner(2),
                    )  # fmt: skip
                else:
                    v1.get_variable(name, value.shape, initializer=v1.constant_initializer(value))
        with v1.Session(graph=graph) as sess:
            sess.run(v1.global_variables_initializer())
            prefix = v1.train.Saver().save(sess, str(tmp_path / "p"), write_meta_graph=False)
    assert TFCheckpoint(prefix).entries[split].sliced
    _refused(Path(prefix), f"{split}: a partitioned variable \\(stored as slices\\), which this")


def test_state_file_after_the_directory_moved(tf_root: str, tmp_path: Path) -> None:
    """TensorFlow's 'checkpoint' file holds absolute paths; in a moved (or downloaded)
    directory the same name is found beside it. Non-ASCII names survive the text escapes."""
    where = tmp_path / "caf\u00e9"
    where.mkdir()
    prefix = _copy(tf_root, where)
    (where / "checkpoint").write_text(
        'model_checkpoint_path: "/somewhere/else/model"\n', encoding="utf-8"
    )
    assert resolve_prefix(where) == prefix
    escaped = "".join(f"\\{b:03o}" for b in str(prefix).encode())  # octal escapes, as TF may
    (where / "checkpoint").write_text(f'model_checkpoint_path: "{escaped}"\n')
    assert resolve_prefix(where) == prefix
    (where / "checkpoint").write_text('model_checkpoint_path: "bad\\x"\n')
    assert resolve_prefix(where) == prefix  # unreadable: the directory's single .index


def test_cli_unwritable_output_exits_1(tf_root: str, tmp_path: Path) -> None:
    prefix = _copy(tf_root, tmp_path)
    (tmp_path / "out").mkdir()
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "convert.py"), str(prefix), str(tmp_path / "out")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert run.returncode == 1 and "cannot write the output" in run.stderr
