"""The batch CLI on real files made here: a folder tree of awkward images, a 3-second MP4 and a
fake camera. Outputs are checked against infer() on the same frames decoded independently (PIL
and numpy, imageio, OpenCV): bit for bit for .npy and .pfm, within the stated scale for 16-bit
PNG; and the runs are interrupted, resumed, and pointed at full and read-only locations."""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import pydnet_engine
from conftest import random_input
from pydnet_engine import batch
from pydnet_engine.cli import main
from pydnet_engine.errors import InvalidInputError
from pydnet_engine.media import MediaError
from pydnet_engine.outputs import COLOUR_TABLE, SCALE_KEY
from pydnet_engine.weights import encode_weights, random_state

iio = pytest.importorskip("imageio.v3")
pytest.importorskip("imageio_ffmpeg")

pytestmark = pytest.mark.filterwarnings("ignore::pydnet_engine.UntrainedModelWarning")

SIZE = (128, 256)  # a small network input for the image tests: 4x faster than the nominal
SIZE_ARG = ["--size", "128x256"]


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> str:
    from conftest import model_bytes

    path = tmp_path_factory.mktemp("w") / "w.bin"
    path.write_bytes(model_bytes())
    return str(path)


@pytest.fixture(scope="module")
def model(weights):
    return pydnet_engine.load(weights, threads=2)


def photo(h: int, w: int, seed: int) -> np.ndarray:
    return (random_input(h, w, seed=seed) * 255).astype(np.uint8)


def cli(*args, weights: str) -> int:
    return main([*map(str, args), "--weights", weights, "--threads", "2", "--no-progress"])


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    """A folder tree of PNG and JPEG files, each with what a viewer shows (decoded here with
    PIL and numpy), keyed by path without extension; and files the batch must skip or fail."""
    root = tmp_path_factory.mktemp("tree") / "photos"
    (root / "sub" / "deep").mkdir(parents=True)
    shown = {}

    Image.fromarray(photo(90, 120, 1)).save(root / "a.jpg", quality=92)
    Image.fromarray(photo(70, 100, 2)).save(root / "b.png")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to view
    Image.fromarray(photo(60, 80, 3)).save(root / "rotated.jpg", exif=exif.tobytes())
    cmyk = np.random.default_rng(4).integers(0, 256, (50, 64, 4), dtype=np.uint8)
    Image.fromarray(cmyk, "CMYK").save(root / "sub" / "print.jpg", quality=95)
    gray16 = (random_input(64, 80, seed=5)[:, :, 0] * 65535).astype(np.uint16)
    Image.fromarray(gray16).save(root / "sub" / "deep" / "gray16.png")
    indices = np.random.default_rng(6).integers(0, 8, (40, 56), dtype=np.uint8)
    palette = np.random.default_rng(7).integers(0, 256, (8, 3), dtype=np.uint8)
    im = Image.fromarray(indices, "P")
    im.putpalette(palette.ravel().tolist())
    im.save(root / "sub" / "palette.png")
    (root / "sub" / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a JPEG")
    (root / "notes.txt").write_text("not an image")
    Image.fromarray(photo(20, 20, 8)).save(root / ".hidden.png")

    def rgb(name: str) -> np.ndarray:
        with Image.open(root / name) as im:
            return np.asarray(im.convert("RGB"))

    shown["a"] = rgb("a.jpg")
    shown["b"] = rgb("b.png")
    shown["rotated"] = np.rot90(rgb("rotated.jpg"), -1)
    with Image.open(root / "sub" / "print.jpg") as im:
        c = np.asarray(im).astype(np.int64)
    shown["sub/print"] = np.rint((255 - c[:, :, :3]) * (255 - c[:, :, 3:]) / 255).astype(np.uint8)
    g = gray16.astype(np.float32) / np.float32(65535)
    shown["sub/deep/gray16"] = np.repeat(g[:, :, None], 3, axis=2)
    shown["sub/palette"] = palette[indices]
    return root, shown


def files_under(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()}


def read_pfm(path: Path) -> np.ndarray:
    with Image.open(path) as im:  # Pillow's own PFM reader
        assert im.mode == "F"
        return np.asarray(im)


# ----------------------------------------------------------------------------- folders, images


def test_folder_to_npy_equals_infer(tree, model, weights, tmp_path, capsys):
    root, shown = tree
    out = tmp_path / "out"
    code = cli(root, "-o", out, "--format", "npy", *SIZE_ARG, weights=weights)
    captured = capsys.readouterr()
    assert code == 1  # the corrupt file
    assert "6 written, 0 skipped, 1 failed" in captured.out
    assert "failed: cannot read image" in captured.err and "corrupt.jpg" in captured.err
    assert "Traceback" not in captured.err
    assert files_under(out) == {f"{k}.npy" for k in shown}
    for key, image in shown.items():
        got = np.load(out / f"{key}.npy")
        np.testing.assert_array_equal(got, model.infer(image, 1, size=SIZE), err_msg=key)
    assert np.load(out / "rotated.npy").shape == (80, 60)  # upright, as viewers show it


def test_glob_to_pfm_equals_infer(tree, model, weights, tmp_path):
    root, shown = tree
    out = tmp_path / "out"
    code = cli(f"{root}/sub/**/*.png", "-o", out, "--format", "pfm", "--level", "2", *SIZE_ARG,
               weights=weights)  # fmt: skip
    assert code == 0
    # mirrored from the glob's folder before its first wildcard, photos/sub
    assert files_under(out) == {"palette.pfm", "deep/gray16.pfm"}
    for key in ("sub/palette", "sub/deep/gray16"):
        got = read_pfm(out / f"{key[4:]}.pfm")
        np.testing.assert_array_equal(got, model.infer(shown[key], 2, size=SIZE))


def test_png16_within_its_stated_scale(tree, model, weights, tmp_path):
    root, shown = tree
    out = tmp_path / "out"
    assert cli(root / "a.jpg", root / "b.png", "-o", out, "--format", "png16", *SIZE_ARG,
               weights=weights) == 0  # fmt: skip
    for key in ("a", "b"):
        with Image.open(out / f"{key}.png") as im:
            assert im.mode.startswith("I;16")
            scale = float(im.text[SCALE_KEY])
            values = np.asarray(im).astype(np.float64)
        assert scale == model.info.output_scale / 65535
        want = model.infer(shown[key], 1, size=SIZE).astype(np.float64)
        assert want.max() < model.info.output_scale  # no clamping in this test
        assert np.abs(values * scale - want).max() <= scale / 2 * (1 + 1e-9)


def test_png16_of_an_unbounded_head_is_scaled_by_its_own_maximum(tree, tmp_path):
    """A relu head (PyDNet2's) has no upper bound: each 16-bit PNG is scaled by the map's own
    largest value (written in the PNG), never clamped; a fixed --range scales them all alike."""
    from conftest import PYDNET2

    desc = dataclasses.replace(PYDNET2, output_scale=40.0, input_height=64, input_width=128)
    weights = tmp_path / "relu.bin"
    weights.write_bytes(encode_weights(random_state(desc, seed=3), desc))
    model = pydnet_engine.load(weights, threads=2)
    assert model.info.output_bound is None
    root, shown = tree
    want = model.infer(shown["a"], 1).astype(np.float64)
    assert want.max() > 1.0  # what a scale of output_scale / 65535 would clamp
    args = [root / "a.jpg", "--format", "png16"]
    for extra, top in (([], want.max()), (["--range", "0:500"], 500.0)):
        out = tmp_path / f"out{len(extra)}.png"
        assert cli(*args, *extra, "-o", out, weights=str(weights)) == 0
        with Image.open(out) as im:
            scale = float(im.text[SCALE_KEY])
            values = np.asarray(im).astype(np.float64)
        assert scale == np.float64(np.float32(top)) / 65535
        assert np.abs(values * scale - want).max() <= scale / 2 * (1 + 1e-9)
        if not extra:
            assert values.max() == 65535


def lut_index(path: Path) -> np.ndarray:
    """The colour table index of every pixel of a colour PNG, from the colours a viewer shows
    (each must be one of the table's)."""
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
    codes = COLOUR_TABLE.astype(np.int64) @ np.array([65536, 256, 1])
    lookup = {int(c): i for i, c in enumerate(codes)}
    pixels = rgb.reshape(-1, 3).astype(np.int64) @ np.array([65536, 256, 1])
    return np.array([lookup[int(p)] for p in pixels]).reshape(rgb.shape[:2])


def test_colour_png_near_is_bright_and_range_fixed(tree, model, weights, tmp_path):
    root, shown = tree
    d = model.infer(shown["b"], 1, size=SIZE)
    assert cli(root / "b.png", "-o", tmp_path / "auto.png", *SIZE_ARG, weights=weights) == 0
    index = lut_index(tmp_path / "auto.png")
    order = np.argsort(d, axis=None, kind="stable")
    assert np.all(np.diff(index.ravel()[order]) >= 0), "colour must rise with disparity"
    assert index.min() == 0 and index.max() == 255  # its own 1st..99th percentiles stretched

    lo, hi = float(np.percentile(d, 20)), float(np.percentile(d, 60))
    assert cli(root / "b.png", "-o", tmp_path / "fixed.png", "--range", f"{lo}:{hi}", *SIZE_ARG,
               weights=weights) == 0  # fmt: skip
    index = lut_index(tmp_path / "fixed.png")
    want = np.clip(np.floor((d.astype(np.float64) - lo) / (hi - lo) * 255 + 0.5), 0, 255)
    assert np.abs(index - want).max() <= 1  # float32 rounding at the boundaries only
    assert (index == want).mean() > 0.999


def test_side_by_side_png_has_the_input_on_the_left(tree, weights, tmp_path):
    root, shown = tree
    assert cli(root / "a.jpg", "-o", tmp_path / "s.png", "--side-by-side", *SIZE_ARG,
               weights=weights) == 0  # fmt: skip
    both = np.asarray(Image.open(tmp_path / "s.png"))
    assert both.shape == (90, 240, 3)
    np.testing.assert_array_equal(both[:, :120], shown["a"])


def test_single_file_outputs_by_extension(tree, model, weights, tmp_path, capsys):
    root, shown = tree
    want = model.infer(shown["rotated"], 3, size=SIZE)
    for name in ("r.npy", "r.pfm"):
        assert cli(root / "rotated.jpg", "-o", tmp_path / name, "--level", "3", *SIZE_ARG,
                   weights=weights) == 0  # fmt: skip
    np.testing.assert_array_equal(np.load(tmp_path / "r.npy"), want)
    np.testing.assert_array_equal(read_pfm(tmp_path / "r.pfm"), want)
    assert cli(root / "a.jpg", "-o", tmp_path / "x.npy", "--format", "pfm", weights=weights) == 2
    assert "is a .npy file but --format is pfm" in capsys.readouterr().err


def test_sample(model, weights, tmp_path, capsys):
    data = pytest.importorskip("skimage.data")
    assert cli("--sample", "-o", tmp_path / "d.npy", "--level", "4", weights=weights) == 0
    assert "astronaut photograph (512x512) -> " in capsys.readouterr().out
    np.testing.assert_array_equal(np.load(tmp_path / "d.npy"), model.infer(data.astronaut(), 4))
    assert cli("--sample", "-o", tmp_path / "absent" / "d.png", weights=weights) == 1
    assert "does not exist; create it first" in capsys.readouterr().err


def test_missing_folder_and_folder_in_the_way(tree, weights, tmp_path, capsys):
    root, _ = tree
    code = cli(root / "a.jpg", "-o", tmp_path / "absent" / "d.png", *SIZE_ARG, weights=weights)
    err = capsys.readouterr().err
    assert code == 1 and "does not exist; create it first" in err and "Traceback" not in err
    assert not (tmp_path / "absent").exists()

    out = tmp_path / "out"
    (out / "a.npy").mkdir(parents=True)
    code = cli(root / "a.jpg", root / "b.png", "-o", out, "--format", "npy", *SIZE_ARG,
               weights=weights)  # fmt: skip
    captured = capsys.readouterr()
    assert code == 1 and "1 written, 0 skipped, 1 failed" in captured.out
    assert "Is a directory" in captured.err
    assert files_under(out) == {"b.npy"}


def test_names_with_a_newline_or_escape_are_quoted(tree, weights, tmp_path, capsys):
    # Outputs are named after the inputs, which can hold a newline or a terminal escape: printed
    # raw, a failure about one would forge a line of the run's output.
    root, _ = tree
    work = tmp_path / "in"
    work.mkdir()
    forged = "a\nwrote x.npy \x1b[2J"
    (work / f"{forged}.png").write_bytes((root / "b.png").read_bytes())
    out = tmp_path / "out"
    (out / f"{forged}.npy").mkdir(parents=True)  # in the way of its output
    code = cli(work, "-o", out, "--format", "npy", *SIZE_ARG, weights=weights)
    captured = capsys.readouterr()
    assert code == 1 and "0 written, 0 skipped, 1 failed" in captured.out
    assert "Is a directory" in captured.err
    assert repr(str(out / f"{forged}.npy")) in captured.err
    assert "\x1b" not in captured.err and not any(
        line.startswith("wrote") for line in captured.err.splitlines()
    )


def test_process_per_input_equals_the_pipelined_run(tree, model, tmp_path):
    """What a worker process calls per input (expand, then process) writes what run writes."""
    root, _ = tree
    options = batch.Options(level=2, size=SIZE)
    jobs = batch.expand([str(root)], str(tmp_path / "piped"), "npy")
    assert batch.run(jobs, model, options, progress=False).written == 6
    one_by_one = batch.expand([str(root)], str(tmp_path / "single"), "npy")
    results = [batch.process(job, model, options, report=lambda _: None) for job in one_by_one]
    assert [r.written for r in results].count(1) == 6 and sum(r.failed for r in results) == 1
    for job in jobs:
        if job.source.endswith("corrupt.jpg"):
            continue
        twin = job.output.replace(str(tmp_path / "piped"), str(tmp_path / "single"))
        assert Path(job.output).read_bytes() == Path(twin).read_bytes()


# ----------------------------------------------------------------------------- expansion


def test_expand_mirrors_and_refuses_collisions(tmp_path):
    src = tmp_path / "in"
    (src / "x" / ".git").mkdir(parents=True)
    for name in ("x/a.jpg", "x/.git/b.jpg", "c.MP4", "d.png"):
        (src / name).write_bytes(b"")
    jobs = batch.expand([str(src)], str(tmp_path / "o"))
    assert [(Path(j.source).relative_to(src).as_posix(), j.kind, j.fmt,
             Path(j.output).relative_to(tmp_path / "o").as_posix()) for j in jobs] == [
        ("c.MP4", "video", "mp4", "c.mp4"),
        ("d.png", "image", "png", "d.png"),
        ("x/a.jpg", "image", "png", "x/a.png"),
    ]  # fmt: skip
    with pytest.raises(InvalidInputError, match="is a video"):
        batch.expand([str(src / "c.MP4")], str(tmp_path / "o.npy"))
    frames = batch.expand([str(src / "c.MP4")], str(tmp_path / "o"), "npy")
    assert frames[0].per_frame and frames[0].frame_output(7).endswith(
        os.path.join("c", "000007.npy")
    )

    (src / "d.jpg").write_bytes(b"")
    with pytest.raises(InvalidInputError, match="would both write"):
        batch.expand([str(src)], str(tmp_path / "o"))
    with pytest.raises(MediaError, match="no such file or folder"):
        batch.expand([str(tmp_path / "nothing")], str(tmp_path / "o"))
    with pytest.raises(MediaError, match="no file matches"):
        batch.expand([str(tmp_path / "*.tif")], str(tmp_path / "o"))
    (tmp_path / "empty" / ".cache").mkdir(parents=True)
    (tmp_path / "empty" / "notes.txt").write_text("no image here")
    (tmp_path / "empty" / ".cache" / "e.jpg").write_bytes(b"")
    with pytest.raises(MediaError, match="no image or video in the folder"):
        batch.expand([str(tmp_path / "empty")], str(tmp_path / "o"))
    # A FIFO would block the run and a device never ends: neither is read, listed or named.
    os.mkfifo(tmp_path / "empty" / "pipe.jpg")
    (tmp_path / "empty" / "zero.png").symlink_to("/dev/zero")
    with pytest.raises(MediaError, match="no image or video in the folder"):
        batch.expand([str(tmp_path / "empty")], str(tmp_path / "o"))
    for name in ("pipe.jpg", "zero.png"):
        with pytest.raises(MediaError, match="not a regular file"):
            batch.expand([str(tmp_path / "empty" / name)], str(tmp_path / "o"))
    with pytest.raises(InvalidInputError, match="mp4 is for videos"):
        batch.expand([str(src / "d.png")], str(tmp_path / "o"), "mp4")


def test_output_inside_the_input_tree_is_not_read_back(tree, weights, tmp_path, capsys):
    root, shown = tree
    work = tmp_path / "photos"
    shutil.copytree(root, work)
    (work / "sub" / "corrupt.jpg").unlink()
    for _ in range(2):
        assert cli(work, "-o", work / "depth", *SIZE_ARG, "--level", "5", weights=weights) == 0
        assert "6 written" in capsys.readouterr().out
    assert files_under(work / "depth") == {f"{k}.png" for k in shown}


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_an_output_onto_an_input_is_refused_before_anything(tree, weights, tmp_path, capsys):
    root, _ = tree
    work = tmp_path / "photos"
    work.mkdir()
    shutil.copy(root / "a.jpg", work / "a.jpg")
    shutil.copy(root / "b.png", work / "b.png")
    before = snapshot(work)
    # the folder into itself: b.png would be its own depth map (a.png would be new)
    assert cli(work, "-o", work, *SIZE_ARG, weights=weights) == 2
    err = capsys.readouterr().err
    assert f"the output {work / 'b.png'} would replace the input {work / 'b.png'}" in err
    assert "write to another folder or file name with -o" in err and "Traceback" not in err
    # a file onto itself, and onto a symbolic link to itself
    (work / "link.png").symlink_to("b.png")
    for output in (work / "b.png", work / "link.png"):
        assert cli(work / "b.png", "-o", output, *SIZE_ARG, weights=weights) == 2
        assert f"would replace the input {work / 'b.png'}" in capsys.readouterr().err
    (work / "link.png").unlink()
    assert snapshot(work) == before  # nothing written, not even a.png
    # the same file by another name: a hard link in the output folder
    out = tmp_path / "out"
    out.mkdir()
    os.link(work / "b.png", out / "b.png")
    assert cli(work, "-o", out, *SIZE_ARG, weights=weights) == 2
    assert f"the output {out / 'b.png'} would replace the input" in capsys.readouterr().err
    assert snapshot(work) == before and snapshot(out) == {"b.png": before["b.png"]}
    # writing into the input tree stays allowed where no input is replaced
    (out / "b.png").unlink()
    assert cli(work, "-o", work, "--format", "npy", *SIZE_ARG, weights=weights) == 0
    assert set(snapshot(work)) == {"a.jpg", "b.png", "a.npy", "b.npy"}


def test_expand_refuses_outputs_onto_inputs(tmp_path):
    src = tmp_path / "in"
    (src / "v").mkdir(parents=True)
    for name in ("v.mp4", "d.png", "v/000003.png", "v/7.png", "v/0000007.png"):
        (src / name).write_bytes(b"")
    with pytest.raises(InvalidInputError, match="would replace the input"):
        batch.expand([str(src / "d.png")], str(src / "d.png"))
    with pytest.raises(InvalidInputError, match="would replace the input"):
        batch.expand([str(src / "*.png")], str(src))  # a glob into its own folder
    # a video's frames (000000.png on) would replace the input v/000003.png
    with pytest.raises(InvalidInputError, match=r"v/000003\.png would replace the input"):
        batch.expand([str(src / "v.mp4"), str(src / "v" / "000003.png")], str(src), "png")
    # names its frames never have are no frames of it
    jobs = batch.expand([str(src / "v.mp4"), str(src / "v" / "7.png"),
                         str(src / "v" / "0000007.png")], str(src), "png")  # fmt: skip
    assert [Path(j.output).name for j in jobs] == ["v", "7.png", "0000007.png"]
    # a frame's name that links to an input elsewhere: the write would go through the link
    (tmp_path / "elsewhere.png").write_bytes(b"")
    (src / "v" / "000004.png").symlink_to(tmp_path / "elsewhere.png")
    with pytest.raises(
        InvalidInputError, match=r"v/000004\.png would replace the input .*/elsewhere"
    ):
        batch.expand([str(src / "v.mp4"), str(tmp_path / "elsewhere.png")], str(src), "png")
    assert batch.expand([str(src / "d.png")], str(tmp_path / "d.png"))[0].output == str(
        tmp_path / "d.png"
    )


# ----------------------------------------------------------------------------- videos, camera


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """A 3-second MP4 at 10 fps, 256x512 (the network size), made with imageio, and its frames
    as imageio decodes them."""
    path = tmp_path_factory.mktemp("clip") / "drive.mp4"
    frames = np.stack([photo(256, 512, seed=100 + k // 3) for k in range(30)])
    iio.imwrite(path, frames, fps=10, plugin="FFMPEG")
    return path, list(iio.imiter(path, plugin="FFMPEG"))


def test_video_frames_to_npy_equal_infer(clip, model, weights, tmp_path, capsys):
    path, frames = clip
    assert len(frames) == 30
    out = tmp_path / "out"
    assert cli(path, "-o", out, "--format", "npy", weights=weights) == 0
    assert "1 written, 0 skipped, 0 failed; 30 frames" in capsys.readouterr().out
    assert files_under(out) == {f"drive/{k:06d}.npy" for k in range(30)}
    for k in range(0, 30, 3):
        np.testing.assert_array_equal(
            np.load(out / "drive" / f"{k:06d}.npy"), model.infer(frames[k])
        )


def test_video_to_mp4_and_side_by_side(clip, model, weights, tmp_path):
    path, frames = clip
    ds = [model.infer(f, 3) for f in frames]
    lo, hi = np.percentile(np.concatenate([d.ravel() for d in ds[:10]]), [1.0, 99.0])
    want = [COLOUR_TABLE[np.clip(np.floor((d - lo) / (hi - lo) * 255 + 0.5), 0, 255).astype(int)]
            for d in ds]  # fmt: skip
    assert cli(path, "-o", tmp_path / "d.mp4", "--level", "3", weights=weights) == 0
    assert cli(path, "-o", tmp_path / "s.mp4", "--level", "3", "--side-by-side",
               weights=weights) == 0  # fmt: skip
    colour = list(iio.imiter(tmp_path / "d.mp4", plugin="FFMPEG"))
    both = list(iio.imiter(tmp_path / "s.mp4", plugin="FFMPEG"))
    assert len(colour) == len(both) == 30
    assert colour[0].shape == (256, 512, 3) and both[0].shape == (256, 1024, 3)
    for k in range(30):
        # H.264 is lossy: each frame is near its own colour map (one range for the whole video,
        # that of its first frames), nearer than to the frames 3 away (other input photos)
        error = np.abs(colour[k].astype(int) - want[k]).mean()
        assert error < 6, (k, error)
        for other in (k - 3, k + 3):
            if 0 <= other < 30:
                assert error < np.abs(colour[k].astype(int) - want[other]).mean()
        assert np.abs(both[k][:, :512].astype(int) - frames[k]).mean() < 6
        assert np.abs(both[k][:, 512:].astype(int) - want[k]).mean() < 6


def test_video_colour_frames_share_the_first_frames_range(clip, model, weights, tmp_path):
    path, frames = clip
    out = tmp_path / "out"
    assert cli(path, "-o", out, "--format", "png", "--max-frames", "14", "--level", "4",
               weights=weights) == 0  # fmt: skip
    assert files_under(out) == {f"drive/{k:06d}.png" for k in range(14)}
    ds = [model.infer(f, 4) for f in frames[:14]]
    lo, hi = np.percentile(np.concatenate([d.ravel() for d in ds[:10]]), [1.0, 99.0])
    for k in (0, 9, 10, 13):
        index = lut_index(out / "drive" / f"{k:06d}.png")
        want = np.clip(np.floor((ds[k].astype(np.float64) - lo) / (hi - lo) * 255 + 0.5), 0, 255)
        assert np.abs(index - want).max() <= 1 and (index == want).mean() > 0.999


def test_fake_camera_writes_the_newest_frames(clip, model, weights, tmp_path, capsys):
    """A video file behind the camera's reader (OpenCV's VideoCapture, played at its 10 fps):
    each frame processed is named by its capture index and equals infer() on that frame as
    OpenCV decodes it."""
    cv2 = pytest.importorskip("cv2")
    path, _ = clip
    capture = cv2.VideoCapture(str(path))
    decoded = []
    while (got := capture.read())[0]:
        decoded.append(cv2.cvtColor(got[1], cv2.COLOR_BGR2RGB))
    capture.release()
    out = tmp_path / "live"
    code = cli("--camera", path, "--no-window", "-o", out, "--format", "npy", "--level", "2",
               weights=weights)  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    names = sorted(files_under(out))
    indices = [int(n.split(".")[0]) for n in names]
    assert f"camera: 30 frames read, {len(names)} processed, {30 - len(names)} dropped" in text
    assert indices[-1] == 29 and len(set(indices)) == len(indices) > 0
    for k in indices[::3]:
        np.testing.assert_array_equal(np.load(out / f"{k:06d}.npy"), model.infer(decoded[k], 2))


def test_camera_window_without_a_gui_build_says_which_build(clip, weights, capsys):
    cv2 = pytest.importorskip("cv2")
    if "GUI:                           NONE" not in cv2.getBuildInformation():
        pytest.skip("this OpenCV has a GUI: the window would open")
    assert cli("--camera", clip[0], weights=weights) == 2
    assert "opencv-python" in capsys.readouterr().err


# ----------------------------------------------------------------------------- interruptions


def start_cli(*args, weights: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pydnet_engine", *map(str, args), "--weights", weights,
         "--threads", "2", "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def wait_for(condition, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def many(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("many") / "in"
    root.mkdir()
    images = {f"p{k:02d}": photo(48, 64, 200 + k) for k in range(40)}
    for name, image in images.items():
        Image.fromarray(image).save(root / f"{name}.png")
    return root, images


def test_skip_existing_finishes_a_killed_run(many, model, weights, tmp_path):
    root, images = many
    out = tmp_path / "out"
    proc = start_cli(root, "-o", out, "--format", "npy", weights=weights)
    wait_for(lambda: len(list(out.glob("*.npy"))) >= 5 or proc.poll() is not None)
    proc.kill()  # SIGKILL: no chance to clean up
    proc.communicate()
    done = {p.stem: p.stat().st_mtime_ns for p in out.glob("*.npy")}
    assert 5 <= len(done) < 40, "the run was not interrupted midway"
    for name in done:  # whatever has its final name is complete
        np.testing.assert_array_equal(np.load(out / f"{name}.npy"), model.infer(images[name]))
    # what a kill during a write leaves: a temporary of ours, and a hidden file of someone else
    (out / ".p39.npy.k2j4h1x0.tmp").write_bytes(b"half")
    (out / ".keep").write_bytes(b"")

    proc = start_cli(root, "-o", out, "--format", "npy", "--skip-existing", weights=weights)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert f"{40 - len(done)} written, {len(done)} skipped, 0 failed" in stdout
    assert files_under(out) == {f"{k}.npy" for k in images} | {".keep"}
    for name, mtime in done.items():
        assert (out / f"{name}.npy").stat().st_mtime_ns == mtime  # not written again
    for name, image in images.items():
        np.testing.assert_array_equal(np.load(out / f"{name}.npy"), model.infer(image))


def test_skip_existing_keeps_only_files(many, weights, tmp_path, capsys):
    """A folder at an output's name is no kept output: the run fails it, as without the flag."""
    root, _ = many
    src = tmp_path / "in"
    src.mkdir()
    shutil.copy(root / "p00.png", src / "a.png")
    out = tmp_path / "out"
    (out / "a.png").mkdir(parents=True)
    for flags in ([], ["--skip-existing"]):
        assert cli(src, "-o", out, *flags, weights=weights) == 1
        captured = capsys.readouterr()
        assert "0 written, 0 skipped, 1 failed" in captured.out, flags
        assert "Is a directory" in captured.err
    job = batch.expand([str(src)], str(out))[0]
    assert batch.frames_to_do(job, batch.Options(skip_existing=True)) == 1
    (out / "a.png").rmdir()
    (out / "a.png").write_bytes(b"kept")
    assert batch.frames_to_do(job, batch.Options(skip_existing=True)) == 0
    assert cli(src, "-o", out, "--skip-existing", weights=weights) == 0
    assert "0 written, 1 skipped, 0 failed" in capsys.readouterr().out
    assert (out / "a.png").read_bytes() == b"kept"


def test_sigterm_during_a_video_leaves_nothing_half_written(clip, weights, tmp_path):
    path, _ = clip
    out = tmp_path / "out"
    out.mkdir()
    proc = start_cli(path, "-o", out / "d.mp4", "--side-by-side", weights=weights)
    # the temporary video appears with the first frame's depth: 29 frames are still to come
    wait_for(lambda: any(out.glob(".d.mp4.*.tmp")) or proc.poll() is not None)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    assert files_under(out) == set()


# ----------------------------------------------------------------------------- bad locations


@pytest.fixture
def tiny_mount(tmp_path):
    """mount(options) -> a tmpfs mounted with those options (root only), unmounted after."""
    mounted = []

    def mount(options: str) -> Path:
        if os.geteuid() != 0 or shutil.which("mount") is None:
            pytest.skip("mounting a small tmpfs needs root")
        point = tmp_path / f"mnt{len(mounted)}"
        point.mkdir()
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)],
                                capture_output=True, text=True)  # fmt: skip
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], check=False)


def test_full_disk_stops_with_one_line_and_no_partial_file(many, model, weights, tiny_mount,
                                                           capsys):  # fmt: skip
    root, images = many
    disk = tiny_mount("size=64k")
    code = cli(root, "-o", disk / "out", "--format", "npy", weights=weights)  # 12 KiB each
    captured = capsys.readouterr()
    assert code == 1
    errors = [line for line in captured.err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "No space left on device" in errors[0]
    assert "free some space" in errors[0] and "Traceback" not in captured.err
    written = files_under(disk / "out")
    assert 0 < len(written) < 40 and all(name.endswith(".npy") for name in written)
    for name in written:
        np.testing.assert_array_equal(np.load(disk / "out" / name), model.infer(images[name[:-4]]))


def test_full_disk_during_a_video(clip, weights, tiny_mount, capsys):
    disk = tiny_mount("size=64k")
    code = cli(clip[0], "-o", disk / "d.mp4", "--side-by-side", "--level", "6", weights=weights)
    captured = capsys.readouterr()
    assert code == 1 and "cannot write" in captured.err and "Traceback" not in captured.err
    assert os.listdir(disk) == []


def test_read_only_location(tree, weights, tiny_mount, capsys):
    root, _ = tree
    disk = tiny_mount("ro,size=64k")
    code = cli(root, "-o", disk / "out", *SIZE_ARG, weights=weights)
    captured = capsys.readouterr()
    assert code == 1
    assert "error: cannot write" in captured.err and "Read-only file system" in captured.err
    assert "Traceback" not in captured.err


# ----------------------------------------------------------------------------- usage


def test_help_shows_every_mode_with_an_example():
    script = Path(sys.executable).parent / "pydnet-depth"  # what pip installs beside python
    for command in ([sys.executable, "-m", "pydnet_engine"], [str(script)]):
        if not os.path.exists(command[0]):
            continue  # not installed by pip (a bare checkout on PYTHONPATH)
        result = subprocess.run([*command, "--help"], capture_output=True, text=True)
        assert result.returncode == 0
        examples = ["photo.jpg -o depth.png", "--format png16", "photos/ -o depths/",
                    "'drives/**/*.jpg'", "drive.mp4 -o drive-depth.mp4", "--side-by-side",
                    "-o frames/ --format npy", "--camera 0", "--no-window", "--sample"]  # fmt: skip
        lines = [line for line in result.stdout.splitlines() if "python -m pydnet_engine " in line]
        for example in examples:
            assert any(example in line for line in lines), example


@pytest.mark.parametrize(
    "args",
    [
        [],
        ["--sample", "x.png", "-o", "y.png"],
        ["x.png"],
        ["x.png", "-o", "y", "--side-by-side", "--format", "npy"],
        ["x.png", "-o", "y", "--range", "3:1"],
        ["x.png", "-o", "y", "--max-frames", "0"],
    ],
)
def test_bad_usage_exits_2(args, capsys):
    with pytest.raises(SystemExit) as info:
        main(args)
    assert info.value.code == 2
