"""Shared fixtures: models made from a fixed seed, written as weights.bin files, and photographs."""

from __future__ import annotations

import functools
import threading

import numpy as np
import pytest

from pydnet_engine.weights import Descriptor, encode_weights, random_state

# The two conventions a checkpoint comes with: trained in PyTorch, or converted from TensorFlow.
CONVENTIONS = [("torch", "half_pixel"), ("tf_same", "tf_legacy")]

# PyDNet2 (T-ITS) as the authors' checkpoint has it: 4 levels, TensorFlow conventions, relu head.
PYDNET2 = Descriptor(
    num_levels=4,
    encoder_channels=(16, 32, 64, 96),
    padding="tf_same",
    resize="tf_legacy",
    output_scale=1.0,
    head="relu",
)

# A 2-level tf_same network at 32 x 64, small enough for hundreds of conversions.
SMALL = Descriptor(
    num_levels=2,
    encoder_channels=(4, 8),
    decoder_channels=(8, 4, 4, 2),
    upsampler_channels=2,
    padding="tf_same",
    resize="tf_legacy",
    input_height=32,
    input_width=64,
)


@functools.cache
def model_bytes(padding: str = "torch", resize: str = "half_pixel", seed: int = 7) -> bytes:
    desc = Descriptor(padding=padding, resize=resize)
    return encode_weights(random_state(desc, seed=seed), desc)


@pytest.fixture(scope="session")
def weights_file(tmp_path_factory: pytest.TempPathFactory):
    """weights_file(padding, resize) -> path of a weights.bin for that convention."""
    root = tmp_path_factory.mktemp("weights")

    def make(padding: str = "torch", resize: str = "half_pixel") -> str:
        path = root / f"{padding}-{resize}.bin"
        if not path.exists():
            path.write_bytes(model_bytes(padding, resize))
        return str(path)

    return make


@pytest.fixture(scope="session")
def tf_root(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Where tf_models.authors_checkpoint saves the checkpoints TensorFlow writes, once per
    session for every test that reads them (none changes them)."""
    return str(tmp_path_factory.mktemp("tf"))


@functools.cache
def photograph(name: str) -> np.ndarray:
    """A real photograph from scikit-image, HxWx3 uint8 RGB."""
    data = pytest.importorskip("skimage.data")
    if name == "motorcycle_left":
        image = data.stereo_motorcycle()[0]
    else:
        image = getattr(data, name)()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    return image


def random_input(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB image in [0, 1] (float32): low-frequency noise, so that deep layers see
    spatial structure rather than averaged-out white noise."""
    rng = np.random.default_rng(seed)
    coarse = rng.random((height // 16 + 2, width // 16 + 2, 3))
    ys = np.linspace(0, coarse.shape[0] - 1.001, height)
    xs = np.linspace(0, coarse.shape[1] - 1.001, width)
    y0, x0 = ys.astype(int), xs.astype(int)
    fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    c = coarse
    smooth = (
        c[y0][:, x0] * (1 - fy) * (1 - fx)
        + c[y0 + 1][:, x0] * fy * (1 - fx)
        + c[y0][:, x0 + 1] * (1 - fy) * fx
        + c[y0 + 1][:, x0 + 1] * fy * fx
    )
    noise = rng.random((height, width, 3)) * 0.2
    return np.clip(smooth * 0.8 + noise, 0.0, 1.0).astype(np.float32)


@pytest.fixture(scope="session")
def tflite_forms(tmp_path_factory: pytest.TempPathFactory):
    """(TF weights, {form: path}): mobile PyDNet++ built in TensorFlow with random trained-like
    weights and written by its TFLite converter in each form of tflite_models.FORMS, once per
    session."""
    pytest.importorskip("tensorflow")
    import tflite_models

    weights = tflite_models.random_weights(seed=0)
    return weights, tflite_models.write_forms(tmp_path_factory.mktemp("tflite"), weights)


def returns_soon(call, seconds: float = 30.0):
    """call(), run in a thread so that a call that blocks fails the test instead of hanging it."""
    result = []
    thread = threading.Thread(target=lambda: result.append(call()), daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still blocked after {seconds} s"
    return result[0]
