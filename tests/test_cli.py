"""python -m pydnet_engine (pydnet_engine.cli) and the atomic writer its outputs go through."""

from __future__ import annotations

import os
import stat
import warnings

import numpy as np
import pytest

import pydnet_engine
from conftest import photograph
from pydnet_engine.cli import main
from pydnet_engine.files import write_atomically

pytest.importorskip("skimage")
SIZE = ["--size", "128x256"]


def test_npy_output_is_the_api_disparity(tmp_path, capsys):
    out = tmp_path / "depth.npy"
    assert main(["--sample", "-o", str(out), *SIZE, "--threads", "2"]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", pydnet_engine.UntrainedModelWarning)
        want = pydnet_engine.load_bundled(threads=2).infer(photograph("astronaut"), size=(128, 256))
    got = np.load(out)
    assert got.dtype == np.float32 and got.shape == (512, 512)
    assert np.array_equal(got, want)
    assert "network input 128x256" in capsys.readouterr().out


def test_png_output(tmp_path):
    from PIL import Image

    out = tmp_path / "depth.png"
    assert main(["--sample", "-o", str(out), *SIZE]) == 0
    with Image.open(out) as im:
        # A palette PNG of the colour table (outputs.py), which viewers show as RGB.
        assert im.format == "PNG" and im.mode == "P" and im.size == (512, 512)
        assert np.asarray(im.convert("RGB")).std() > 1.0  # a colour map, not a flat image
    assert [p.name for p in tmp_path.iterdir()] == ["depth.png"]  # no temporary file left


def test_bad_image_and_unwritable_output(tmp_path, capsys):
    bad = tmp_path / "not-an-image.png"
    bad.write_bytes(b"not an image")
    assert main([str(bad), "-o", str(tmp_path / "out.png"), *SIZE]) == 1  # reported, skipped
    assert "cannot read image" in capsys.readouterr().err
    assert not (tmp_path / "out.png").exists()
    assert main(["--sample", "-o", str(tmp_path / "missing" / "out.npy"), *SIZE]) == 1
    assert "does not exist; create it first" in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()


@pytest.mark.parametrize(
    "name,fmt,message",
    [
        ("s.png", "mp4", "-o {out} is a .png file but --format is mp4"),
        ("s.npy", "png", "-o {out} is a .npy file but --format is png"),
        ("s.pfm", "png16", "-o {out} is a .pfm file but --format is png16"),
        ("s", "mp4", "--sample is a photograph: mp4 is for videos"),
        ("s", None, "-o {out}: name a .png, .npy or .pfm file"),
    ],
)
def test_sample_format_and_extension_must_agree(tmp_path, monkeypatch, capsys, name, fmt, message):
    """Checked as for one image input, before the model loads (which would take seconds)."""
    import pydnet_engine.cli as cli

    monkeypatch.setattr(cli, "load_model", lambda args: pytest.fail("the model was loaded"))
    out = tmp_path / name
    args = ["--sample", "-o", str(out), *SIZE] + (["--format", fmt] if fmt else [])
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message.format(out=out) in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_sample_png16_to_png_and_format_to_a_plain_name(tmp_path):
    from PIL import Image

    assert main(["--sample", "-o", str(tmp_path / "d.png"), "--format", "png16", *SIZE]) == 0
    assert main(["--sample", "-o", str(tmp_path / "d"), "--format", "npy", *SIZE]) == 0
    with Image.open(tmp_path / "d.png") as im:
        assert im.mode.startswith("I")  # 16-bit grayscale, not the colour map
    assert np.load(tmp_path / "d").shape == (512, 512)


def test_camera_file_onto_itself_is_refused(tmp_path, monkeypatch, capsys):
    import pydnet_engine.cli as cli

    monkeypatch.setattr(cli, "load_model", lambda args: pytest.fail("the model was loaded"))
    video = tmp_path / "drive.mp4"
    video.write_bytes(b"a video")
    assert main(["--camera", str(video), "--no-window", "-o", str(video)]) == 2
    assert f"would replace the input {video}" in capsys.readouterr().err
    assert video.read_bytes() == b"a video"


def test_atomic_writer_gives_the_permissions_of_open(tmp_path):
    umask = os.umask(0o022)
    os.umask(umask)
    path = tmp_path / "file.bin"
    write_atomically(path, b"first")
    write_atomically(path, b"second")  # replaces
    assert path.read_bytes() == b"second"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["file.bin"]


def test_download_is_a_subcommand_of_the_installed_command(capsys, tmp_path, monkeypatch):
    """pydnet-depth (cli.main) took "download" for an input path; it is the same subcommand as
    under python -m pydnet_engine, and --list needs no network."""
    from pydnet_engine.pretrained import MODELS

    monkeypatch.setenv("PYDNET_CACHE", str(tmp_path))
    assert main(["download", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    listed = [line.split(":")[0] for line in lines if not line.startswith(" ")]
    assert listed == list(MODELS)
    with pytest.raises(SystemExit) as exit_:
        main(["download", "--list", "--bogus"])
    assert exit_.value.code == 2
