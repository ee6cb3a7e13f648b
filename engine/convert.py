"""PyTorch checkpoint to weights.bin conversion (the logic behind tools/convert.py).

torch is imported only inside the functions that need it, so that importing the package does not
import torch.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .weights import (
    Descriptor,
    describe_architecture,
    expected_shapes,
    inspect_tensors,
    parameter_count,
    write_weights,
)

__all__ = [
    "CheckpointError",
    "ConversionSummary",
    "convert_checkpoint",
    "load_checkpoint",
    "state_dict_to_tensors",
]

_WRAPPER_KEYS = ("state_dict", "model")
_PREFIX = "module."


class CheckpointError(ValueError):
    """A checkpoint that cannot be converted; the message says what is wrong with it."""


def _import_torch() -> Any:
    try:
        import torch
    except ImportError:
        raise ImportError(
            "converting a checkpoint needs PyTorch: pip install torch (or pydnet-engine[torch])"
        ) from None
    return torch


def _unwrap(obj: object) -> tuple[Mapping[str, object], str]:
    """The state_dict inside ``obj`` and a note saying where it was found."""
    if not isinstance(obj, Mapping):
        hint = ""
        if hasattr(obj, "state_dict") and callable(obj.state_dict):
            hint = "; save model.state_dict() instead of the model object"
        raise CheckpointError(
            f"the checkpoint is a {type(obj).__name__}, expected a state_dict (a mapping from "
            f"parameter name to tensor), possibly under 'state_dict' or 'model'{hint}"
        )
    where = "the checkpoint"
    for key in _WRAPPER_KEYS:
        inner = obj.get(key)
        if isinstance(inner, Mapping):
            obj, where = inner, f"checkpoint[{key!r}]"
            break
    bad_keys = [k for k in obj if not isinstance(k, str)]
    if bad_keys:
        raise CheckpointError(
            f"{where} has keys that are not strings: {', '.join(repr(k) for k in bad_keys[:10])}"
        )
    keys = list(obj)
    if keys and all(k.startswith(_PREFIX) for k in keys):
        obj = {k[len(_PREFIX) :]: v for k, v in obj.items()}
        where += " (with the 'module.' prefix removed)"
    return obj, where


def state_dict_to_tensors(obj: object, desc: Descriptor | None = None) -> dict[str, np.ndarray]:
    """The float32 arrays of a PyD-Net state_dict, in the canonical weights.bin order.

    ``obj`` is a state_dict of ``pydnet_engine.torch_reference.PyDNet`` (as ``torch.load``
    returns it), or a dict holding one under ``'state_dict'`` or ``'model'``; a ``'module.'``
    prefix on every key (DataParallel) is removed. Every value must be a floating-point tensor.
    The names and shapes must be exactly those of ``desc`` (default: PyD-Net, IROS 2018).

    Raises CheckpointError naming every missing, unexpected, non-tensor, mis-shaped or
    non-finite entry.
    """
    torch = _import_torch()
    desc = Descriptor() if desc is None else desc
    state, where = _unwrap(obj)
    own_problems: dict[str, str] = {}
    arrays: dict[str, object] = {}
    for name, value in state.items():
        if not isinstance(value, torch.Tensor):
            own_problems[name] = f"expected a tensor, got {type(value).__name__}"
        elif not value.is_floating_point():
            own_problems[name] = f"expected a floating-point tensor, got {value.dtype}"
        else:
            if value.layout != torch.strided:
                value = value.to_dense()
            # float64 holds every float dtype exactly; values too large for float32 show as inf.
            arrays[name] = value.detach().to(device="cpu", dtype=torch.float64).numpy()
    report = inspect_tensors(arrays, desc)
    report.missing = [n for n in report.missing if n not in own_problems]
    expected = expected_shapes(desc)
    report.unexpected += [n for n in own_problems if n not in expected]
    report.problems.update(own_problems)
    if report.ok:
        return report.arrays
    raise CheckpointError(
        f"{where} is not a PyD-Net state_dict this converter accepts "
        f"({describe_architecture(desc)}):\n  " + "\n  ".join(report.lines())
    )


def load_checkpoint(path: str | os.PathLike[str]) -> object:
    """``torch.load(path, map_location="cpu", weights_only=True)``, with its failures turned into
    CheckpointError (or OSError when the file cannot be read)."""
    import pickle

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file; pass the checkpoint file itself")
    torch = _import_torch()
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except OSError:
        raise
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: torch.load(weights_only=True) refused it ({_unpickler_reason(exc)}): it is "
            "not a PyTorch checkpoint, or it stores Python objects other than tensors, containers "
            "and numbers. Save a plain state_dict: torch.save(model.state_dict(), path)"
        ) from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, ... on a non-checkpoint
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint ({_first_sentence(exc)})"
        ) from None


def _first_sentence(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if not text:
        return type(exc).__name__
    end = text.find(". ")
    return text if end < 0 else text[: end + 1]


def _unpickler_reason(exc: BaseException) -> str:
    """The specific reason in torch's long weights_only message, e.g. 'Unsupported global: ...'."""
    match = re.search(r"WeightsUnpickler error:\s*(.+)", str(exc), flags=re.DOTALL)
    if match is None:
        return _first_sentence(exc)
    lines = [line.strip() for line in match.group(1).splitlines() if line.strip()]
    return _first_sentence(ValueError(lines[0])) if lines else _first_sentence(exc)


@dataclass(frozen=True)
class ConversionSummary:
    """What convert_checkpoint wrote."""

    output: Path
    descriptor: Descriptor
    tensor_count: int
    parameter_count: int
    file_size: int


def convert_checkpoint(
    checkpoint: str | os.PathLike[str], output: str | os.PathLike[str], desc: Descriptor
) -> ConversionSummary:
    """Converts a PyTorch checkpoint file to a weights.bin file (written atomically)."""
    tensors = state_dict_to_tensors(load_checkpoint(checkpoint), desc)
    write_weights(output, tensors, desc)
    return ConversionSummary(
        output=Path(output),
        descriptor=desc,
        tensor_count=len(tensors),
        parameter_count=parameter_count(desc),
        file_size=os.path.getsize(output),
    )
