"""Writers that would destroy their own input: the converters (write_converted, through each
importer, and tools/convert.py), the ONNX exporter (write_onnx, export_onnx) and the check they
share (files.overwritten_source). Each refuses before it writes: the input stays as it was and
no temporary file is left."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import SMALL
from pydnet_engine import PyDNetError
from pydnet_engine.files import overwritten_source, write_atomically
from pydnet_engine.importers import common
from pydnet_engine.outputs import OutputError
from pydnet_engine.weights import encode_weights, random_state, read_weights

ROOT = Path(__file__).resolve().parents[1]
CONTENT = b"the model being converted"


def tensors() -> dict[str, np.ndarray]:
    return random_state(SMALL, seed=2)


def names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def other_names(tmp_path: Path, source: Path) -> dict[str, Path]:
    """The names of ``source``'s file besides its own path: a symbolic link, a hard link, and
    a path through a linked folder."""
    (tmp_path / "link.bin").symlink_to(source.name)
    os.link(source, tmp_path / "hard.bin")
    (tmp_path / "via").symlink_to(".", target_is_directory=True)
    return {
        "itself": source,
        "link": tmp_path / "link.bin",
        "hard link": tmp_path / "hard.bin",
        "linked folder": tmp_path / "via" / source.name,
    }


def test_overwritten_source_is_the_same_file_by_any_name(tmp_path):
    source = tmp_path / "in.bin"
    source.write_bytes(CONTENT)
    for how, output in other_names(tmp_path, source).items():
        assert overwritten_source(output, [tmp_path / "x", source]) == str(source), how
        assert overwritten_source(source, [output]) == str(output), how
    assert overwritten_source(tmp_path / "new.bin", [source]) is None
    assert overwritten_source(tmp_path / "sub" / "in.bin", [source]) is None
    assert overwritten_source(source, []) is None
    assert overwritten_source("in\0.bin", [source]) is None  # a NUL names no file


@pytest.mark.parametrize("how", ["itself", "link", "hard link", "linked folder"])
def test_write_converted_refuses_to_replace_its_source(tmp_path, how):
    source = tmp_path / "model.pt"
    source.write_bytes(CONTENT)
    output = other_names(tmp_path, source)[how]
    before = names(tmp_path)
    with pytest.raises(OutputError, match=f"is the input {source}.*give another output file"):
        common.write_converted(output, SMALL, tensors(), [], [source])
    assert source.read_bytes() == CONTENT and names(tmp_path) == before
    # an OSError, as write_converted's other output errors, and a PyDNetError
    assert issubclass(OutputError, OSError) and issubclass(OutputError, PyDNetError)
    summary = common.write_converted(tmp_path / "w.bin", SMALL, tensors(), [], [source])
    assert summary.descriptor == SMALL and read_weights(tmp_path / "w.bin")[0] == SMALL


def test_every_importer_names_its_sources(tmp_path, monkeypatch):
    """Each converter passes the files it read to write_converted (the readers are stubbed: the
    model formats have their own tests)."""
    from pydnet_engine.importers import onnx, tensorflow, tflite

    result = (SMALL, tensors(), [])
    monkeypatch.setattr(onnx, "onnx_to_weights", lambda *a, **k: result)
    monkeypatch.setattr(onnx, "_external_data_files", lambda path: [])  # no real ONNX file
    monkeypatch.setattr(tflite, "tflite_to_weights", lambda *a, **k: result)
    monkeypatch.setattr(tensorflow, "tf_checkpoint_to_tensors", lambda *a, **k: result)
    for name in ("m.onnx", "m.tflite", "ck.index", "ck.data-00000-of-00001"):
        (tmp_path / name).write_bytes(CONTENT)
    cases = [
        (onnx.convert_onnx, "m.onnx", "m.onnx"),
        (tflite.convert_tflite, "m.tflite", "m.tflite"),
        (tensorflow.convert_tf_checkpoint, "ck", "ck.index"),
        (tensorflow.convert_tf_checkpoint, "ck.index", "ck.data-00000-of-00001"),
        (tensorflow.convert_tf_checkpoint, "ck.data-00000-of-00001", "ck.index"),
    ]
    for convert, model, output in cases:
        with pytest.raises(OutputError, match="is the input"):
            convert(tmp_path / model, tmp_path / output)
    assert {p.read_bytes() for p in tmp_path.iterdir()} == {CONTENT}
    # a model given as bytes has no file to protect
    tflite.convert_tflite(CONTENT, tmp_path / "w.bin")
    assert read_weights(tmp_path / "w.bin")[0] == SMALL


def torch_checkpoint(path: Path) -> None:
    torch = pytest.importorskip("torch")
    torch.save({k: torch.from_numpy(v) for k, v in tensors().items()}, path)


def test_torch_conversion_onto_its_checkpoint(tmp_path):
    from pydnet_engine.importers.torch import convert_checkpoint

    checkpoint = tmp_path / "ck.pt"
    torch_checkpoint(checkpoint)
    before = checkpoint.read_bytes()
    with pytest.raises(OutputError, match=f"is the input {checkpoint}"):
        convert_checkpoint(checkpoint, checkpoint, SMALL)
    assert checkpoint.read_bytes() == before and names(tmp_path) == ["ck.pt"]


def test_convert_tool_onto_its_model_exits_2_with_one_line(tmp_path):
    checkpoint = tmp_path / "ck.pt"
    torch_checkpoint(checkpoint)
    before = checkpoint.read_bytes()
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "convert.py"), str(checkpoint), str(checkpoint)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2 and "Traceback" not in run.stderr
    assert run.stderr.strip().splitlines() == [
        f"convert.py: error: the output {checkpoint} is the input {checkpoint} (the same file): "
        "writing it would destroy the input; nothing was written: give another output file"
    ]
    assert checkpoint.read_bytes() == before and names(tmp_path) == ["ck.pt"]


@pytest.mark.parametrize("how", ["itself", "link", "hard link"])
def test_onnx_export_onto_its_weights(tmp_path, how):
    pytest.importorskip("onnx")
    from pydnet_engine.exporters.onnx import export_onnx, weights_to_onnx, write_onnx

    weights = tmp_path / "w.bin"
    weights.write_bytes(encode_weights(tensors(), SMALL))
    before = weights.read_bytes()
    output = other_names(tmp_path, weights)[how]
    listed = names(tmp_path)
    with pytest.raises(OutputError, match=f"is the input {weights}"):
        export_onnx(weights, output)
    with pytest.raises(OutputError, match=f"is the input {weights}"):
        write_onnx(weights_to_onnx(SMALL, tensors()), output, [weights])
    assert weights.read_bytes() == before and names(tmp_path) == listed
    export_onnx(weights, tmp_path / "m.onnx")
    assert (tmp_path / "m.onnx").stat().st_size > 0


def test_external_data_of_an_onnx_model_is_not_an_output(tmp_path):
    """An ONNX model's external data file is an input: converting onto it replaced the weights
    (and the next conversion failed with a baffling message)."""
    onnx = pytest.importorskip("onnx")
    from pydnet_engine.exporters.onnx import weights_to_onnx, write_onnx
    from pydnet_engine.importers.onnx import convert_onnx

    write_onnx(weights_to_onnx(SMALL, tensors(), level=1), tmp_path / "m0.onnx")
    onnx.save(
        onnx.load(str(tmp_path / "m0.onnx")), str(tmp_path / "m.onnx"),
        save_as_external_data=True, location="m.data", size_threshold=0,
    )  # fmt: skip
    data = (tmp_path / "m.data").read_bytes()
    with pytest.raises(OutputError, match="is the input"):
        convert_onnx(tmp_path / "m.onnx", tmp_path / "m.data")
    assert (tmp_path / "m.data").read_bytes() == data
    convert_onnx(tmp_path / "m.onnx", tmp_path / "ok.bin")
    got = read_weights(tmp_path / "ok.bin")[1]
    assert all(np.array_equal(got[name], value) for name, value in tensors().items())


@pytest.mark.parametrize("existing", [True, False])
def test_output_path_ending_in_a_separator_is_refused_unwritten(tmp_path, existing):
    """ "weights.bin/" was written as weights.bin (Path drops the slash), then reported as a
    failure."""
    target = tmp_path / "exist.bin"
    if existing:
        target.write_bytes(b"keep")
    with pytest.raises(OSError, match="ends with a path separator"):
        write_atomically(f"{target}/", b"new")
    assert (target.read_bytes() == b"keep") if existing else not target.exists()
    with pytest.raises(IsADirectoryError):
        write_atomically(f"{tmp_path}/", b"new")
