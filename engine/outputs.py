"""Writing disparities in the formats people use, atomically.

Formats (``FORMATS``):
- ``png``: a colour map of the disparity, near (large disparity) bright, as a palette PNG; or
  beside the input (``side_by_side``), as an RGB PNG.
- ``png16``: 16-bit grayscale PNG, value = round(65535 * disparity / top), clamped to 0..65535
  (the C CLI's PGM rule), where top is the model's bound (a sigmoid head's output_scale, the
  same for every image of a model) or, for unbounded heads, the map's own largest value (or the
  fixed range's upper end); the PNG's text chunk ``disparity_scale`` holds top / 65535, so
  ``disparity = value * disparity_scale``.
- ``npy``: the float32 disparity as numpy saves it.
- ``pfm``: the float32 disparity as PFM ("Pf", little-endian, rows bottom to top).
- ``mp4``: for videos, H.264 of the colour map (or of input and colour map side by side).

A file appears complete or not at all: each is written to a temporary file beside it and renamed
over the final name (a killed run leaves at most a hidden ``.NAME.*.tmp``, which the next batch
run removes). Failures raise OutputError with a one-line message.
"""

from __future__ import annotations

import errno
import io
import os
import re
import subprocess
import tempfile
from collections.abc import Iterable
from typing import Any

import numpy as np

from .errors import InvalidInputError, OutputError, shown
from .files import create_temporary, output_target, write_atomically
from .media import require
from .model import RelativeDepth

FORMATS = ("png", "png16", "npy", "pfm", "mp4")
IMAGE_FORMATS = FORMATS[:-1]  # what encode writes: one file per map
EXTENSIONS = {"png": ".png", "png16": ".png", "npy": ".npy", "pfm": ".pfm", "mp4": ".mp4"}
SCALE_KEY = "disparity_scale"

# A colour range taken from the first frames of a sequence: enough to be stable, few enough to
# keep in memory before the first frame can be written.
RANGE_FRAMES = 10


# What to do about the errors an output location gives, by errno.
_ADVICE = {
    errno.ENOSPC: "free some space or write elsewhere with -o",
    errno.EDQUOT: "free some space or write elsewhere with -o",
    errno.EROFS: "write to a writable location with -o",
    errno.EACCES: "write to a location you may write to with -o",
    errno.EPERM: "write to a location you may write to with -o",
    errno.EISDIR: "a folder has that name; remove it or choose another -o",
    errno.ENOTDIR: "part of the path is a file, not a folder; choose another -o",
}
# Errors of the location itself, not of one output: a batch stops at the first.
FATAL_ERRNOS = frozenset((errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM))


def output_error(path: str | os.PathLike[str], error: OSError) -> OutputError:
    """A one-line OutputError for an OSError met while writing path (errno kept)."""
    if error.strerror:
        advice = _ADVICE.get(error.errno or 0)
        reason = error.strerror + (f"; {advice}" if advice else "")
    else:
        reason = " ".join(str(error).split())
    out = OutputError(f"cannot write {shown(os.fspath(path))}: {reason}")
    out.errno = error.errno
    return out


# ---------------------------------------------------------------------------- colour map

# Anchor colours of the map (sRGB), our own choice: dark indigo through magenta and orange to
# pale yellow. They are joined by straight lines in OKLab (Ottosson 2020, "A perceptual color
# space for image processing") and sampled at equal OKLab distances, so equal steps of disparity
# are equal steps of perceived colour, and lightness rises from one end to the other.
_ANCHORS = np.array(
    [
        [0.05, 0.03, 0.25],
        [0.40, 0.05, 0.55],
        [0.80, 0.20, 0.45],
        [0.98, 0.55, 0.20],
        [0.98, 0.95, 0.40],
    ]
)
# OKLab: linear sRGB -> LMS, then cube roots -> Lab (Ottosson's matrices).
_LMS = np.array(
    [
        [0.4122214708, 0.5363325363, 0.0514459929],
        [0.2119034982, 0.6806995451, 0.1073969566],
        [0.0883024619, 0.2817188376, 0.6299787005],
    ]
)
_LAB = np.array(
    [
        [0.2104542553, 0.7936177850, -0.0040720468],
        [1.9779984951, -2.4285922050, 0.4505937099],
        [0.0259040371, 0.7827717662, -0.8086757660],
    ]
)


def _colour_table() -> np.ndarray:
    """The 256x3 uint8 colour map."""
    linear = np.where(_ANCHORS > 0.04045, ((_ANCHORS + 0.055) / 1.055) ** 2.4, _ANCHORS / 12.92)
    lab = np.cbrt(linear @ _LMS.T) @ _LAB.T
    steps = np.linalg.norm(np.diff(lab, axis=0), axis=1)
    where = np.concatenate([[0.0], np.cumsum(steps)]) / steps.sum()
    t = np.linspace(0.0, 1.0, 256)
    path = np.stack([np.interp(t, where, lab[:, c]) for c in range(3)], axis=-1)
    linear = np.clip((path @ np.linalg.inv(_LAB).T) ** 3 @ np.linalg.inv(_LMS).T, 0.0, 1.0)
    srgb = np.where(linear > 0.0031308, 1.055 * linear ** (1 / 2.4) - 0.055, 12.92 * linear)
    return np.round(srgb * 255.0).astype(np.uint8)


COLOUR_TABLE = _colour_table()


def _check_disparity(disparity: Any, finite: bool = True) -> np.ndarray:
    """disparity itself, once it is a non-empty HxW numpy array of real numbers (all finite
    unless ``finite`` is False); else an InvalidInputError saying what is expected."""
    if not isinstance(disparity, np.ndarray):
        raise InvalidInputError(
            f"the disparity must be a numpy array (HxW), got {type(disparity).__name__}; "
            "use np.asarray first"
        )
    if isinstance(disparity, np.ma.MaskedArray):
        raise InvalidInputError(
            "the disparity is a masked array: its masked values would be drawn as they are; "
            "pass disparity.filled(value) to choose what they hold"
        )
    if disparity.ndim != 2 or disparity.shape[0] == 0 or disparity.shape[1] == 0:
        raise InvalidInputError(
            f"the disparity must be a non-empty 2-D (height, width) array, got shape "
            f"{disparity.shape}"
        )
    if disparity.dtype.kind not in "fiu":
        raise InvalidInputError(
            f"the disparity must hold real numbers (float or integer), got dtype {disparity.dtype}"
        )
    if finite and disparity.dtype.kind == "f" and not np.isfinite(disparity).all():
        # a NaN would otherwise become an arbitrary colour (its cast to uint8 is undefined)
        raise InvalidInputError(
            "the disparity has NaN or infinite values, which have no colour or 16-bit value; "
            "replace them first (np.nan_to_num) or write npy or pfm"
        )
    return disparity


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _check_range(value_range: Any) -> tuple[float, float] | None:
    """value_range as a (lo, hi) pair of floats, or None; an InvalidInputError unless it is a
    pair of finite numbers with lo <= hi (equal ends come from a constant map)."""
    if value_range is None:
        return None
    try:
        lo, hi = (float(v) for v in value_range)
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"value_range must be a (min, max) pair of numbers or None, got {value_range!r}"
        ) from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise InvalidInputError(f"value_range must be finite with min <= max, got {value_range!r}")
    return lo, hi


def _percentiles(disparities: Iterable[np.ndarray]) -> tuple[float, float]:
    values = np.concatenate([np.asarray(d, np.float32).ravel() for d in disparities])
    lo, hi = np.percentile(values, [1.0, 99.0])
    return float(lo), float(hi)


def percentile_range(disparities: Iterable[np.ndarray]) -> tuple[float, float]:
    """The colour range of some disparity maps together (at least one, each as colorize takes
    it): their 1st and 99th percentiles."""
    maps = [_check_disparity(d) for d in disparities]
    if not maps:
        raise InvalidInputError("percentile_range needs at least one disparity map")
    return _percentiles(maps)


def colour_index(
    disparity: np.ndarray, value_range: tuple[float, float] | None = None
) -> np.ndarray:
    """HxW disparity -> HxW uint8 index into COLOUR_TABLE: value_range (lo, hi) maps to 0 and
    255 (values outside are clamped); None stretches this map's own 1st-99th percentiles. Near
    is bright: a relative depth (larger is farther) is mapped the other way round. The map must
    be a non-empty HxW array of finite real numbers."""
    _check_disparity(disparity)
    value_range = _check_range(value_range)
    lo, hi = _percentiles([disparity]) if value_range is None else value_range
    if max(abs(lo), abs(hi), hi - lo) <= _FLOAT32_MAX:
        with np.errstate(over="ignore"):  # an infinite t, far outside the range, clips right
            t = (np.asarray(disparity, np.float32) - np.float32(lo)) * np.float32(
                255.0 / max(hi - lo, 1e-12)
            )
    else:  # a range wider than float32 holds (-1e308:1e308): float64, by halves, not to overflow
        t = (np.asarray(disparity, np.float64) / 2 - lo / 2) * (255.0 / (hi / 2 - lo / 2))
    index = np.clip(t + 0.5, 0.0, 255.0).astype(np.uint8)
    return 255 - index if isinstance(disparity, RelativeDepth) else index


def colorize(disparity: np.ndarray, value_range: tuple[float, float] | None = None) -> np.ndarray:
    """HxW disparity -> HxWx3 uint8 through the colour map (see colour_index)."""
    return np.take(COLOUR_TABLE, colour_index(disparity, value_range), axis=0)


def as_uint8(image: np.ndarray) -> np.ndarray:
    """An RGB frame for display: uint8 as is, float 0..1 scaled to 0..255."""
    if image.dtype == np.uint8:
        return image
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def side_by_side(image: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """The input and its colour depth, left and right (same height)."""
    return np.concatenate([as_uint8(image), colour], axis=1)


# ---------------------------------------------------------------------------- file formats


def encode_png(image: np.ndarray) -> bytes:
    """A PNG of an HxWx3 RGB image, or of an HxW colour index as a palette PNG (COLOUR_TABLE
    its palette: a third of the data to compress, and viewers show the same colours)."""
    from PIL import Image

    if image.ndim == 2:
        im = Image.fromarray(image, "P")
        im.putpalette(COLOUR_TABLE.tobytes())
    else:
        im = Image.fromarray(image)
    buffer = io.BytesIO()
    # zlib level 1: higher levels barely shrink depth maps and take several times longer
    im.save(buffer, "PNG", compress_level=1)
    return buffer.getvalue()


def png16_values(disparity: np.ndarray, top: float) -> np.ndarray:
    """round(65535 * disparity / top), clamped to 0..65535, as uint16 (top: see png16_top)."""
    v = np.floor(65535.0 * np.asarray(disparity, np.float64) / float(top) + 0.5)
    return np.clip(v, 0.0, 65535.0).astype(np.uint16)


def png16_top(
    disparity: np.ndarray, bound: float | None, value_range: tuple[float, float] | None = None
) -> float:
    """The value a 16-bit PNG's 65535 stands for: the model's bound when it has one, else the
    fixed range's upper end, else the map's own largest value (never clamped)."""
    if bound is not None:
        return float(bound)
    if value_range is not None and value_range[1] > 0:
        return float(value_range[1])
    top = float(np.max(disparity)) if np.size(disparity) else 0.0
    return top if top > 0 else 1.0


def encode_png16(disparity: np.ndarray, top: float) -> bytes:
    from PIL import Image, PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text(SCALE_KEY, repr(float(top) / 65535.0))
    buffer = io.BytesIO()
    image = Image.fromarray(png16_values(disparity, top))
    image.save(buffer, "PNG", pnginfo=info, compress_level=1)
    return buffer.getvalue()


def encode_npy(disparity: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(disparity, np.float32))
    return buffer.getvalue()


def encode_pfm(disparity: np.ndarray) -> bytes:
    d = np.asarray(disparity, np.float32)
    header = f"Pf\n{d.shape[1]} {d.shape[0]}\n-1.0\n".encode()
    return header + np.ascontiguousarray(d[::-1], dtype="<f4").tobytes()


def encode(
    disparity: np.ndarray,
    fmt: str,
    *,
    output_bound: float | None,
    value_range: tuple[float, float] | None = None,
    image: np.ndarray | None = None,
) -> bytes:
    """The file content of one disparity map in an image format (all but mp4). output_bound is
    ModelInfo.output_bound (see png16_top); ``image``, when given, goes beside the colour map
    (png only). The map must be a non-empty HxW array of real numbers, finite for png and png16
    (npy and pfm store NaN and infinity as they are)."""
    if not isinstance(fmt, str) or fmt not in IMAGE_FORMATS:
        raise InvalidInputError(
            f"not an image format: {fmt!r}; encode writes {', '.join(IMAGE_FORMATS)} "
            "(videos go through VideoWriter)"
        )
    _check_disparity(disparity, finite=fmt in ("png", "png16"))
    value_range = _check_range(value_range)
    if fmt == "png16" and output_bound is not None:
        try:
            bound = float(output_bound)
        except (TypeError, ValueError):
            bound = float("nan")
        if not (np.isfinite(bound) and bound > 0):  # 65535 must stand for a positive value
            raise InvalidInputError(
                f"output_bound must be a positive finite number or None, got {output_bound!r}"
            )
    if image is not None and fmt == "png":
        _check_beside(image, disparity)
    if fmt == "png":
        if image is None:
            return encode_png(colour_index(disparity, value_range))
        return encode_png(side_by_side(image, colorize(disparity, value_range)))
    if fmt == "png16":
        return encode_png16(disparity, png16_top(disparity, output_bound, value_range))
    if fmt == "npy":
        return encode_npy(disparity)
    return encode_pfm(disparity)


def _check_beside(image: Any, disparity: np.ndarray) -> None:
    """An InvalidInputError unless image can go beside the disparity's colour map: HxWx3, uint8
    or float in [0, 1], as tall as the map."""
    if (
        not isinstance(image, np.ndarray)
        or image.ndim != 3
        or image.shape[2] != 3
        or not (image.dtype == np.uint8 or image.dtype.kind == "f")
    ):
        got = (
            f"shape {image.shape}, dtype {image.dtype}"
            if isinstance(image, np.ndarray)
            else type(image).__name__
        )
        raise InvalidInputError(
            "the image beside the colour map must be an HxWx3 uint8 or float (0..1) numpy array, "
            f"got {got}"
        )
    if image.shape[0] != disparity.shape[0]:
        raise InvalidInputError(
            f"the image beside the colour map must be as tall as the disparity: "
            f"{image.shape[0]} rows against {disparity.shape[0]}"
        )
    if image.dtype.kind == "f" and not np.isfinite(image).all():
        raise InvalidInputError("the image beside the colour map has NaN or infinite values")


def write_file(path: str | os.PathLike[str], data: bytes) -> None:
    """data at path, atomically; OutputError (one line, errno kept) on failure."""
    try:
        write_atomically(path, data)
    except OSError as e:
        raise output_error(path, e) from None


def make_folder(path: str | os.PathLike[str]) -> None:
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise output_error(path, e) from None


def stale_temporaries(folder: str, names: re.Pattern[str]) -> list[str]:
    """The temporary files that an interrupted atomic write of one of ``names`` (a pattern of
    final file names) left in folder: ``.NAME.XXXXXXXX.tmp``, as files.create_temporary names
    them."""
    try:
        entries = os.listdir(folder)
    except OSError:
        return []
    found = []
    for entry in entries:
        m = re.fullmatch(r"\.(.+)\.[a-z0-9_]{8}\.tmp", entry)
        if m and names.fullmatch(m.group(1)):
            found.append(os.path.join(folder, entry))
    return found


# ---------------------------------------------------------------------------- video


class VideoWriter:
    """An MP4 (H.264) written by ffmpeg (the binary imageio-ffmpeg ships) to a temporary file
    beside ``path``, and renamed over it by ``close()`` once ffmpeg has succeeded; ``abort()``
    (or an exception inside ``with``) removes it.

    Frames are HxWx3 uint8 RGB, all of one size; odd sizes are padded by one edge pixel (H.264
    in yuv420p needs even sides)."""

    def __init__(self, path: str | os.PathLike[str], fps: float) -> None:
        self._exe = require("imageio_ffmpeg", "writing videos").get_ffmpeg_exe()
        self.path = os.fspath(path)
        try:
            # ffmpeg writes into this file (created with the final file's permissions)
            self._target, existing = output_target(self.path)
            fd, tmp = create_temporary(self._target, existing)
            os.close(fd)
            self._tmp = os.fspath(tmp)
        except OSError as e:
            raise output_error(self.path, e) from None
        self._fps = fps if fps > 0 else 25.0
        self._process: subprocess.Popen[bytes] | None = None
        self._log: Any = None
        self._size: tuple[int, int] | None = None

    def _start(self, h: int, w: int) -> None:
        self._size = (h, w)
        command = [
            self._exe, "-y", "-loglevel", "error",
            "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w + w % 2}x{h + h % 2}",
            "-r", f"{self._fps:g}", "-i", "-",
            # one encoder thread and a fast preset: the network has the cores
            "-an", "-c:v", "libx264", "-preset", "veryfast", "-crf", "18", "-threads", "1",
            "-pix_fmt", "yuv420p", "-f", "mp4", self._tmp,
        ]  # fmt: skip
        self._log = tempfile.TemporaryFile()
        # its own session: Ctrl-C reaches us, and we stop ffmpeg (and remove its file)
        self._process = subprocess.Popen(
            command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self._log,
            start_new_session=True,
        )  # fmt: skip

    def add(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        if self._process is None:
            self._start(h, w)
        if (h, w) != self._size:
            self.abort()
            raise OutputError(
                f"cannot write {self.path}: a {h}x{w} frame in a video of "
                f"{self._size[0]}x{self._size[1]}"
            )
        if h % 2 or w % 2:
            frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        try:
            self._process.stdin.write(np.ascontiguousarray(frame, np.uint8).tobytes())
        except OSError:  # ffmpeg has stopped: its log says why
            raise self._failure() from None

    def _failure(self) -> OutputError:
        """The error of a failed ffmpeg, from the last line of its log; removes the file."""
        self._stop()
        self._log.seek(0)
        lines = [line.strip() for line in self._log.read().decode(errors="replace").splitlines()]
        lines = [line for line in lines if line]
        self.abort()
        reason = lines[-1] if lines else "the video encoder (ffmpeg) failed"
        return OutputError(f"cannot write {shown(self.path)}: {reason}")

    def _stop(self) -> int:
        process = self._process
        if process is None:
            return 0
        try:
            process.stdin.close()
        except OSError:
            pass  # it is already gone
        return process.wait()

    def close(self) -> None:
        """Finishes the video and puts it at its name (a video of no frames is not written)."""
        if self._process is None:
            self.abort()
            return
        if self._stop() != 0:
            raise self._failure()
        try:
            os.replace(self._tmp, self._target)
        except OSError as e:
            self.abort()
            raise output_error(self.path, e) from None
        self._process = None
        self._log.close()

    def abort(self) -> None:
        process, self._process = self._process, None
        if process is not None and process.poll() is None:
            process.kill()
            process.wait()
        if self._log is not None:
            self._log.close()
        try:
            os.unlink(self._tmp)
        except FileNotFoundError:
            pass

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, kind: object, *rest: object) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()
