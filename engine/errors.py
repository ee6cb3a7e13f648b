"""The exception family of pydnet_engine: every failure a user can meet is a PyDNetError.

Each class also derives from the built-in exception it refines (ValueError, OSError,
ImportError, ...), so code written against those keeps working.
"""

from __future__ import annotations

import importlib
from types import ModuleType


def shown(text: object) -> str:
    """A name or path for a message: as it is if every character is printable, else its repr. A
    file name can hold a newline or a terminal escape, which printed raw would forge or garble
    the lines around it (a batch run names the outputs after its inputs)."""
    text = str(text)
    return text if text.isprintable() else repr(text)


class PyDNetError(Exception):
    """Base class of every error this package raises.

    `status` is the C library's status name (for example "PYDNET_ERROR_CHECKSUM") when the error
    came from the library or mirrors one of its checks, else None.
    """

    def __init__(self, message: str, status: str | None = None) -> None:
        super().__init__(message)
        self.status = status


class InvalidInputError(PyDNetError, ValueError, TypeError):
    """A bad argument: image shape, dtype or values, level, size, thread count, descriptor."""


class WeightsError(PyDNetError, ValueError):
    """A weights file the library refuses: not ours, truncated, corrupt or inconsistent."""


class WeightsFormatError(WeightsError):
    """A weights.bin image that the Python reader (pydnet_engine.weights) refuses; `status` is
    the status the C loader returns for the same problem."""


class WeightsIOError(PyDNetError, OSError):
    """A weights file that cannot be opened or read."""


class OutputError(PyDNetError, OSError):
    """An output that cannot be written: missing or read-only folder, full disk, a directory in
    the way, or an input it would replace. Nothing is left at the output's name."""


class DownloadError(PyDNetError, OSError):
    """A released model that cannot be downloaded, verified or installed in the cache."""


class UnsupportedError(PyDNetError):
    """A valid request this build does not support."""


class OutOfMemoryError(PyDNetError, MemoryError):
    """The library could not allocate memory."""


class MissingDependencyError(PyDNetError, ImportError):
    """An optional dependency (torch, onnx, scikit-image) that the requested work needs."""


class ConversionError(PyDNetError, ValueError):
    """A model that cannot be converted to weights.bin; the message says what does not fit."""


class CheckpointError(ConversionError):
    """A PyTorch or TensorFlow checkpoint that cannot be converted."""


class TFCheckpointError(CheckpointError):
    """A TensorFlow checkpoint (tensor bundle) that cannot be read; the message names the file."""


class OnnxImportError(ConversionError):
    """An ONNX file that is not a PyD-Net-family graph this importer can map to weights.bin; the
    message names the node that does not fit and what was expected there."""


class TFLiteImportError(ConversionError):
    """A .tflite file that cannot be read, or whose graph is not a PyD-Net this importer maps to
    weights.bin; the message names the operator or tensor (and where in the file) at fault."""


class UntrainedModelWarning(UserWarning):
    """The model in use is a random initialisation: its depth maps are meaningless."""


_BY_STATUS: dict[str, type[PyDNetError]] = {
    "PYDNET_ERROR_INVALID_ARGUMENT": InvalidInputError,
    "PYDNET_ERROR_UNSUPPORTED": UnsupportedError,
    "PYDNET_ERROR_OUT_OF_MEMORY": OutOfMemoryError,
    "PYDNET_ERROR_IO": WeightsIOError,
}


def error_for_status(status: str, message: str) -> PyDNetError:
    """The exception for a C status name; every file-format status maps to WeightsError."""
    return _BY_STATUS.get(status, WeightsError)(message, status)


def import_optional(module: str, purpose: str, package: str, extra: str) -> ModuleType:
    """``import module``, or a MissingDependencyError saying that ``purpose`` needs it and how to
    install it: the PyPI ``package``, or this package's optional ``extra`` that brings it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependencyError(
            f"{purpose} needs the {package} package: pip install {package} "
            f"(or 'pydnet-engine[{extra}]')"
        ) from None
