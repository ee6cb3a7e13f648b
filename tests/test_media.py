"""Decoding as a person expects (EXIF orientation, 16-bit and float, palette, CMYK, alpha, bomb
refusal), video and camera readers, and the colour map; each against a reference computed
here with numpy from the file's raw content. Also what the colour map and outputs.encode refuse."""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from pydnet_engine import InvalidInputError, MissingDependencyError, PyDNetError, media
from pydnet_engine.media import Camera, MediaError, Video, read_image
from pydnet_engine.outputs import COLOUR_TABLE, colorize, colour_index, encode, percentile_range

iio = pytest.importorskip("imageio.v3")
pytest.importorskip("imageio_ffmpeg")


def pattern(h: int, w: int, seed: int = 0) -> np.ndarray:
    """An asymmetric RGB test image (every orientation of it differs)."""
    y, x = np.mgrid[0:h, 0:w]
    rng = np.random.default_rng(seed)
    base = np.stack([x * 255 // max(w - 1, 1), y * 255 // max(h - 1, 1), (x * y) % 256], -1)
    return np.clip(base + rng.integers(-20, 20, base.shape), 0, 255).astype(np.uint8)


# What a viewer shows for each EXIF orientation, from the stored pixels S (the EXIF 2.3 table):
# 2 mirrored, 3 rotated 180, 4 flipped, 5 transposed, 6 rotated 90 clockwise, 7 transverse,
# 8 rotated 90 counter-clockwise.
SHOWN = {
    1: lambda s: s,
    2: lambda s: s[:, ::-1],
    3: lambda s: s[::-1, ::-1],
    4: lambda s: s[::-1],
    5: lambda s: s.transpose(1, 0, 2),
    6: lambda s: np.rot90(s, -1),
    7: lambda s: s.transpose(1, 0, 2)[::-1, ::-1],
    8: lambda s: np.rot90(s, 1),
}


@pytest.mark.parametrize("orientation", sorted(SHOWN))
def test_exif_orientation_is_applied(tmp_path, orientation):
    path = tmp_path / "photo.jpg"
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(pattern(40, 64)).save(path, quality=95, exif=exif.tobytes())
    with Image.open(path) as im:
        stored = np.asarray(im.convert("RGB"))  # the pixels as stored, before any turn
    got = read_image(path)
    np.testing.assert_array_equal(got, SHOWN[orientation](stored))
    assert got.shape[:2] == ((64, 40) if orientation >= 5 else (40, 64))


def test_16_bit_png_is_scaled_not_clipped(tmp_path):
    """Today's convert("RGB") made this 99.6% white; the real range is 0..65535."""
    ramp = (np.arange(48 * 64, dtype=np.float64).reshape(48, 64) * 65535 / (48 * 64 - 1)).astype(
        np.uint16
    )
    path = tmp_path / "depth16.png"
    Image.fromarray(ramp).save(path)
    got = read_image(path)
    assert got.dtype == np.float32 and got.shape == (48, 64, 3)
    expected = ramp.astype(np.float32) / np.float32(65535)
    for c in range(3):
        np.testing.assert_array_equal(got[:, :, c], expected)
    assert got.min() == 0.0 and got.max() == 1.0
    assert (got[:, :, 0] >= 0.996).mean() < 0.01


def test_float_tiff_is_scaled_from_its_own_range(tmp_path):
    values = np.linspace(-3.0, 7.0, 30 * 40, dtype=np.float32).reshape(30, 40)
    path = tmp_path / "float.tiff"
    Image.fromarray(values).save(path)
    got = read_image(path)
    expected = ((values.astype(np.float64) + 3.0) / 10.0).astype(np.float32)
    np.testing.assert_allclose(got[:, :, 1], expected, atol=1e-7)
    assert got.min() == 0.0 and got.max() == 1.0


def test_float_image_within_0_1_is_kept(tmp_path):
    values = np.linspace(0.2, 0.6, 20 * 20, dtype=np.float32).reshape(20, 20)
    path = tmp_path / "float.tiff"
    Image.fromarray(values).save(path)
    np.testing.assert_array_equal(read_image(path)[:, :, 2], values)


def test_cmyk_jpeg(tmp_path):
    rng = np.random.default_rng(3)
    cmyk = rng.integers(0, 256, (32, 48, 4), dtype=np.uint8)
    path = tmp_path / "print.jpg"
    Image.fromarray(cmyk, "CMYK").save(path, quality=95)
    with Image.open(path) as im:
        assert im.mode == "CMYK"
        stored = np.asarray(im).astype(np.int64)
    # naive CMYK -> RGB (no ICC profile): (255 - C) * (255 - K) / 255, rounded
    expected = np.rint((255 - stored[:, :, :3]) * (255 - stored[:, :, 3:]) / 255.0)
    np.testing.assert_array_equal(read_image(path), expected.astype(np.uint8))


def test_palette_png(tmp_path):
    rng = np.random.default_rng(4)
    palette = rng.integers(0, 256, (16, 3), dtype=np.uint8)
    indices = rng.integers(0, 16, (24, 36), dtype=np.uint8)
    im = Image.fromarray(indices, "P")
    im.putpalette(palette.ravel().tolist())
    path = tmp_path / "palette.png"
    im.save(path)
    np.testing.assert_array_equal(read_image(path), palette[indices])


def test_grayscale_and_alpha(tmp_path):
    gray = pattern(20, 30)[:, :, 0]
    Image.fromarray(gray, "L").save(tmp_path / "gray.png")
    np.testing.assert_array_equal(
        read_image(tmp_path / "gray.png"), np.repeat(gray[:, :, None], 3, 2)
    )
    rgba = np.concatenate([pattern(20, 30), np.full((20, 30, 1), 7, np.uint8)], axis=2)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    np.testing.assert_array_equal(read_image(tmp_path / "alpha.png"), rgba[:, :, :3])


def test_corrupt_truncated_and_missing(tmp_path):
    (tmp_path / "noise.jpg").write_bytes(b"this is not a JPEG")
    Image.fromarray(pattern(64, 64)).save(tmp_path / "whole.jpg")
    data = (tmp_path / "whole.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    for name, words in [("noise.jpg", "cannot identify"), ("cut.jpg", "truncated"),
                        ("absent.png", "no such file")]:  # fmt: skip
        with pytest.raises(MediaError, match=words) as info:
            read_image(tmp_path / name)
        assert name in str(info.value) and "\n" not in str(info.value)


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
def test_decompression_bomb_is_refused_before_decoding(tmp_path):
    path = tmp_path / "bomb.png"
    side = 9500  # 90.25 megapixels, over Pillow's 89.5: one bit each, a small file
    Image.new("1", (side, side)).save(path)
    assert path.stat().st_size < 2_000_000
    with pytest.raises(MediaError, match="allow-large-images"):
        read_image(path)


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")
def test_allowing_large_images(tmp_path, monkeypatch):
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)
    Image.fromarray(pattern(40, 50)).save(tmp_path / "big.png")
    with pytest.raises(MediaError, match="2000 pixels, over the limit of 1000"):
        read_image(tmp_path / "big.png")
    media.allow_large_images()
    assert read_image(tmp_path / "big.png").shape == (40, 50, 3)


# ---------------------------------------------------------------------------- video, camera


def moving(frames: int, h: int = 64, w: int = 96) -> np.ndarray:
    """A moving gradient: each frame different, smooth enough for H.264 to keep it close."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack(
        [
            np.stack([(x * 2 + 7 * k) % 256, (y * 3 + 5 * k) % 256, (x + y + 11 * k) % 256], -1)
            for k in range(frames)
        ]
    ).astype(np.uint8)


@pytest.fixture(scope="module")
def video_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    iio.imwrite(path, moving(30), fps=10, plugin="FFMPEG")  # 3 seconds
    return path


def test_video_frames_equal_imageio_decoding(video_file):
    want = list(iio.imiter(video_file, plugin="FFMPEG"))
    with Video(video_file) as video:
        assert (video.info.width, video.info.height, video.info.fps) == (96, 64, 10.0)
        assert video.info.frames == 30
        got = list(video)
    assert len(got) == len(want) == 30
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)


def test_corrupt_video(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"\x00" * 4096)
    with pytest.raises(MediaError, match=r"broken\.mp4") as info:
        Video(tmp_path / "broken.mp4")
    assert "\n" not in str(info.value)
    with pytest.raises(MediaError, match="no such file"):
        Video(tmp_path / "absent.mp4")


def test_camera_on_a_video_file_is_paced_like_a_live_camera(video_file):
    cv2 = pytest.importorskip("cv2")
    capture = cv2.VideoCapture(str(video_file))
    want = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        want.append(bgr[:, :, ::-1])
    capture.release()
    with Camera(str(video_file)) as camera:
        assert camera.fps == 10.0
        got = list(camera)
        assert camera.index == len(got) == len(want) == 30
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)


def test_missing_camera():
    pytest.importorskip("cv2")
    with pytest.raises(MediaError, match="cannot open"):
        Camera("/nonexistent/device.mp4")


def test_missing_extra_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import raises ImportError
    with pytest.raises(
        MissingDependencyError, match=r"imageio-ffmpeg.*pydnet-engine\[video\]"
    ) as e:
        Video("any.mp4")
    assert isinstance(e.value, PyDNetError)


def test_package_imports_and_runs_images_without_the_video_extra(tmp_path):
    """import pydnet_engine, its batch modules and the CLI on an image need none of imageio,
    imageio-ffmpeg, OpenCV or tqdm (here made unimportable)."""
    Image.fromarray(pattern(64, 64)).save(tmp_path / "a.png")
    code = (
        "import sys\n"
        "for name in ('imageio', 'imageio_ffmpeg', 'cv2', 'tqdm'): sys.modules[name] = None\n"
        "import pydnet_engine, pydnet_engine.batch, pydnet_engine.cli\n"
        "from pydnet_engine.cli import main\n"
        f"code = main([{str(tmp_path / 'a.png')!r}, '-o', {str(tmp_path / 'out')!r},"
        " '--level', '4', '--format', 'npy'])\n"
        "sys.exit(code)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "out" / "a.npy").exists()


# ---------------------------------------------------------------------------- colour map


def test_colour_map_lightness_rises_from_far_to_near():
    """CIELAB lightness (scikit-image's conversion) of the 256 colours strictly increases:
    near (large disparity) is bright, and no two disparities look alike."""
    color = pytest.importorskip("skimage.color")
    lab = color.rgb2lab(COLOUR_TABLE[None].astype(np.float64) / 255.0)[0]
    assert np.all(np.diff(lab[:, 0]) > 0)
    assert lab[0, 0] < 10 and lab[-1, 0] > 90


def test_colorize_range():
    d = np.linspace(0.0, 0.4, 101, dtype=np.float32).reshape(1, 101)
    got = colorize(d, (0.1, 0.3))
    np.testing.assert_array_equal(got[0, :26], np.repeat(COLOUR_TABLE[:1], 26, 0))  # <= 0.1
    np.testing.assert_array_equal(got[0, 75:], np.repeat(COLOUR_TABLE[-1:], 26, 0))  # >= 0.3
    index = np.clip(np.floor((d[0].astype(np.float64) - 0.1) / 0.2 * 255 + 0.5), 0, 255)
    np.testing.assert_array_equal(got[0], COLOUR_TABLE[index.astype(int)])


# ---------------------------------------------------------------------------- bad maps


@pytest.mark.parametrize(
    "disparity, match",
    [
        (np.zeros((0, 0), np.float32), "non-empty 2-D"),
        (np.zeros((0, 5), np.float32), "non-empty 2-D"),
        (np.zeros((4, 5, 3), np.float32), r"2-D .* got shape \(4, 5, 3\)"),
        (np.zeros(5, np.float32), "non-empty 2-D"),
        (np.array([[0.1, np.nan]], np.float32), "NaN or infinite"),
        (np.array([[0.1, np.inf]], np.float64), "NaN or infinite"),
        (np.zeros((2, 2), bool), "real numbers"),
        (np.zeros((2, 2), complex), "real numbers"),
        ([[0.1, 0.2]], "numpy array"),
        (np.ma.masked_array(np.zeros((2, 2)), [[1, 0], [0, 0]]), "masked"),
    ],
)
def test_colorize_refuses_what_has_no_colour_map(disparity, match):
    """An empty map used to raise IndexError; NaN and 3-D maps gave garbage colours."""
    with pytest.raises(InvalidInputError, match=match):
        colorize(disparity)
    with pytest.raises(InvalidInputError, match=match):
        encode(disparity, "png", output_bound=None)


@pytest.mark.parametrize(
    "value_range", [(0.0, float("nan")), (0.3, 0.1), (0.0, float("inf")), (0.1,), "ab"]
)
def test_colorize_refuses_a_bad_range(value_range):
    with pytest.raises(InvalidInputError, match="value_range"):
        colorize(np.zeros((2, 2), np.float32), value_range)


def test_colour_range_of_a_constant_map_is_allowed():
    """Equal ends are what percentile_range gives for a constant map."""
    flat = np.full((3, 4), 0.2, np.float32)
    assert percentile_range([flat]) == pytest.approx((0.2, 0.2))
    np.testing.assert_array_equal(
        colorize(flat, (0.2, 0.2)), np.broadcast_to(COLOUR_TABLE[0], (3, 4, 3))
    )
    with pytest.raises(InvalidInputError, match="at least one"):
        percentile_range([])


def test_encode_checks_its_arguments():
    d = np.linspace(0.0, 0.3, 12, dtype=np.float32).reshape(3, 4)
    with pytest.raises(InvalidInputError, match="2-D"):  # was IndexError in encode_pfm
        encode(np.zeros(5, np.float32), "pfm", output_bound=None)
    with pytest.raises(InvalidInputError, match="not an image format: 'mp4'"):
        encode(d, "mp4", output_bound=None)
    with pytest.raises(InvalidInputError, match="NaN or infinite"):
        encode(np.full((2, 2), np.nan, np.float32), "png16", output_bound=None)
    for bound in (0.0, -1.0, float("nan")):
        with pytest.raises(InvalidInputError, match="output_bound"):
            encode(d, "png16", output_bound=bound)
    with pytest.raises(InvalidInputError, match="as tall as the disparity"):
        encode(d, "png", output_bound=None, image=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InvalidInputError, match="HxWx3"):
        encode(d, "png", output_bound=None, image=np.zeros((3, 4), np.uint8))


def test_npy_and_pfm_keep_nan_and_infinity():
    """They store float32 as it is: a NaN hole is data there, not a colour to invent."""
    d = np.array([[0.1, np.nan], [np.inf, 0.2]], np.float32)
    back = np.load(io.BytesIO(encode(d, "npy", output_bound=None)))
    np.testing.assert_array_equal(back, d)
    pfm = encode(d, "pfm", output_bound=None)
    assert pfm.startswith(b"Pf\n2 2\n-1.0\n")
    np.testing.assert_array_equal(np.frombuffer(pfm[-16:], "<f4").reshape(2, 2)[::-1], d)


@pytest.mark.parametrize(
    "value_range, expected",
    [((-1e308, 1.5e308), 102), ((-1e39, 3e39), 64), ((-3e38, 1e38), 191), ((0.0, 1e300), 0)],
)
def test_colorize_range_wider_than_float32(value_range, expected):
    """A finite range whose width float32 cannot hold used to overflow to an all-black map. The
    small values sit where 0 does: 0.4, 0.25, 0.75 and 0 of the way up (indices away from a
    rounding boundary), and the largest float32 values where float64 puts them."""
    d = np.array([[0.0, 0.1, 0.3, 1.0]], np.float32)
    np.testing.assert_array_equal(colour_index(d, value_range), np.full((1, 4), expected))
    big = np.array([3.0e38, -3.0e38], np.float64)
    lo, hi = value_range
    index = np.clip(np.floor((big / 2 - lo / 2) / (hi / 2 - lo / 2) * 255 + 0.5), 0, 255)
    got = colour_index(big.astype(np.float32)[None], value_range)[0]
    np.testing.assert_array_equal(got, index)
