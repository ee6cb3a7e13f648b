"""pydnet_engine: PyD-Net monocular depth estimation on the CPU, with no deep-learning framework.

    import pydnet_engine
    disparity = pydnet_engine.infer(img, level=1)    # img: HxWx3 uint8 RGB

The work is done by the package's C library (csrc/); torch is needed only by
pydnet_engine.torch_reference and the tools.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import numpy as np

from .errors import (
    InvalidInputError,
    OutOfMemoryError,
    PyDNetError,
    UnsupportedError,
    UntrainedModelWarning,
    WeightsError,
    WeightsIOError,
)
from .model import Model, ModelInfo, load, load_bytes

__version__ = "0.1.0"

__all__ = [
    "InvalidInputError",
    "Model",
    "ModelInfo",
    "OutOfMemoryError",
    "PyDNetError",
    "UnsupportedError",
    "UntrainedModelWarning",
    "WeightsError",
    "WeightsIOError",
    "infer",
    "load",
    "load_bundled",
    "load_bytes",
]

_cache: dict[tuple[str, int, int], Model] = {}
_cache_lock = threading.Lock()


def load_bundled(threads: int | None = None) -> Model:
    """The model bundled with the package (untrained for now: loading it warns)."""
    from .bundled import bundled_weights

    return load_bytes(bundled_weights(), threads=threads, source="the bundled model")


def _cached_model(weights: Any, threads: int | None) -> Model:
    """The model for infer(): loaded once per (file, modification time, threads)."""
    if weights is None:
        weights = os.environ.get("PYDNET_WEIGHTS") or None
    if weights is None:
        key = ("<bundled>", 0, threads or 0)
        with _cache_lock:
            if key not in _cache:
                _cache[key] = load_bundled(threads)
            return _cache[key]
    if isinstance(weights, Model):
        return weights
    if not isinstance(weights, (str, os.PathLike)):
        raise InvalidInputError(
            f"weights must be a path, a Model or None, got {type(weights).__name__}"
        )
    path = os.path.abspath(os.fspath(weights))
    try:
        mtime = os.stat(path).st_mtime_ns
    except OSError as e:
        raise WeightsIOError(f"cannot read weights file {path!r}: {e.strerror}") from None
    key = (path, mtime, threads or 0)
    with _cache_lock:
        if key not in _cache:
            _cache[key] = load(path, threads=threads)
        return _cache[key]


def infer(
    img: np.ndarray,
    level: int = 1,
    *,
    weights: str | os.PathLike[str] | Model | None = None,
    size: tuple[int, int] | None = None,
    threads: int | None = None,
    channels: str = "rgb",
) -> np.ndarray:
    """The disparity (inverse depth, as a fraction of the image width) of one image.

    img: HxWx3 uint8 (0..255) or float (0..1), RGB, or BGR with channels="bgr" (OpenCV frames).
    level: 1 (half resolution, the best) .. 6; level k runs only the decoders k..6.
    weights: a weights.bin path or a loaded Model; None uses $PYDNET_WEIGHTS, then the bundled
        model. size: the network input size (h, w), multiples of 64; default the model's nominal
        size (256x512); the image is resized to it and the disparity back to the image's size.
    threads: None for all cores. Returns a float32 HxW array.
    """
    return _cached_model(weights, threads).infer(img, level, size=size, channels=channels)
