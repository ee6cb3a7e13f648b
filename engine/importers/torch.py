"""PyTorch import: a state_dict of pydnet_engine.torch_reference.PyDNet to weights.bin.

torch is imported only inside the functions that need it, so that importing the package does not
import torch.
"""

from __future__ import annotations

import math
import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CheckpointError, InvalidInputError, import_optional
from ..weights import (
    MAX_FILE_SIZE,
    Descriptor,
    _fmt_shape,
    describe_architecture,
    expected_shapes,
    inspect_tensors,
)
from .common import ConversionSummary, one_line, refusal, write_converted

__all__ = [
    "convert_checkpoint",
    "descriptor_for_state_dict",
    "load_checkpoint",
    "state_dict_to_tensors",
]

_WRAPPER_KEYS = ("state_dict", "model")
_PREFIX = "module."


def _import_torch() -> Any:
    return import_optional("torch", "converting a PyTorch checkpoint", "torch", "torch")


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
    expected = expected_shapes(desc)
    size = sum(math.prod(shape) for shape in expected.values()) * 4
    if size > MAX_FILE_SIZE:
        raise CheckpointError(
            f"{where}: {describe_architecture(desc)} has {size / 2**30:.1f} GiB of float32 "
            "weights, more than a weights file holds (1 GiB); is this a PyD-Net?"
        )
    own_problems: dict[str, str] = {}
    unexpected: list[str] = []
    arrays: dict[str, object] = {}
    for name, value in state.items():
        if name not in expected:
            unexpected.append(str(name))  # never read: its size is no concern of ours
            continue
        problem = _tensor_problem(torch, value, expected[name])
        if problem is not None:
            own_problems[name] = problem
            continue
        if value.layout == torch.sparse_coo:
            # rebuilt with the invariants checked: to_dense() of an index out of range (which
            # torch.load does not check) writes out of bounds
            try:
                value = torch.sparse_coo_tensor(
                    value._indices(), value._values(), value.shape, check_invariants=True
                )
            except RuntimeError as exc:
                own_problems[name] = f"a sparse tensor with invalid indices ({one_line(exc, 200)})"
                continue
            value = value.to_dense()
        # float64 holds every float dtype exactly; values too large for float32 show as inf.
        arrays[name] = value.detach().to(device="cpu", dtype=torch.float64).numpy()
    report = inspect_tensors(arrays, desc)
    report.missing = [n for n in report.missing if n not in own_problems]
    report.unexpected += unexpected
    report.problems.update(own_problems)
    if report.ok:
        return report.arrays
    raise CheckpointError(refusal(where, "state_dict", desc, report.lines()))


def _tensor_problem(torch: Any, value: object, shape: tuple[int, ...]) -> str | None:
    """What keeps ``value`` from being the tensor of that shape, read without materialising it
    (an expanded tensor of a few bytes can stand for gigabytes), or None."""
    if not isinstance(value, torch.Tensor):
        return f"expected a tensor, got {type(value).__name__}"
    if value.is_nested:
        return "a nested tensor; save plain tensors (model.state_dict())"
    if value.is_meta:
        return "a meta tensor, which holds no values; save the state_dict of a loaded model"
    if not value.is_floating_point():
        return f"expected a floating-point tensor, got {value.dtype}"
    if tuple(value.shape) != shape:
        return f"got {_fmt_shape(tuple(value.shape))} expected {_fmt_shape(shape)}"
    if value.layout not in (torch.strided, torch.sparse_coo):
        return f"a {value.layout} tensor; save dense tensors (tensor.to_dense())"
    return None


def load_checkpoint(path: str | os.PathLike[str]) -> object:
    """``torch.load(path, map_location="cpu", weights_only=True)``, with its failures (a file
    that cannot be read included) turned into CheckpointError."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file; pass the checkpoint file itself")
    torch = _import_torch()
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: torch.load(weights_only=True) refused it ({_unpickler_reason(exc)}): it is "
            "not a PyTorch checkpoint, or it stores Python objects other than tensors, containers "
            "and numbers. Save a plain state_dict: torch.save(model.state_dict(), path)"
        ) from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, ... on a non-checkpoint
        reason = _first_sentence(exc)
        if str(exc).strip() and len(reason) < 12:  # a bare pickle key or code: say what it is
            reason = f"{type(exc).__name__}: {reason}"
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint ({reason}); is it a "
            "complete file written by torch.save?"
        ) from None


def _first_sentence(exc: BaseException) -> str:
    text = one_line(exc, 10_000)
    end = text.find(". ")
    return text if end < 0 else text[: end + 1]


def _unpickler_reason(exc: BaseException) -> str:
    """The specific reason in torch's long weights_only message, e.g. 'Unsupported global: ...'."""
    match = re.search(r"WeightsUnpickler error:\s*(.+)", str(exc), flags=re.DOTALL)
    if match is None:
        return _first_sentence(exc)
    lines = [line.strip() for line in match.group(1).splitlines() if line.strip()]
    return _first_sentence(ValueError(lines[0])) if lines else _first_sentence(exc)


def descriptor_for_state_dict(
    obj: object,
    *,
    padding: str = "torch",
    resize: str | None = None,
    head: str = "sigmoid",
    output_scale: float | None = None,
    input_size: tuple[int, int] = (256, 512),
    untrained: bool = False,
) -> Descriptor:
    """The Descriptor of a PyD-Net state_dict: the number of levels and the channels read from
    its shapes (``pyramid.conv{i}a.weight`` for i = 1.. and the deepest level's decoder and
    upsampler), the conventions from the arguments. ``resize`` defaults to the padding's
    framework (half_pixel for torch, tf_legacy for tf_same), ``output_scale`` to the head's (0.3
    for sigmoid, 1 for relu and conv; a conv head's levels are those with its weights). When the
    shapes say too little, PyD-Net's channels are used and state_dict_to_tensors reports what
    does not fit."""
    torch = _import_torch()
    state, _ = _unwrap(obj)
    shapes = {  # a nested tensor has no shape; state_dict_to_tensors names it
        k: tuple(v.shape)
        for k, v in state.items()
        if isinstance(v, torch.Tensor) and not v.is_nested
    }
    default = Descriptor()
    levels = 0
    while len(shapes.get(f"pyramid.conv{levels + 1}a.weight", ())) == 4:
        levels += 1
    arch: dict[str, Any] = {}
    if levels:
        arch["num_levels"] = levels
        arch["encoder_channels"] = tuple(
            shapes[f"pyramid.conv{i}a.weight"][0] for i in range(1, levels + 1)
        )
        decoder = [shapes.get(f"L{levels}.estimator.disp{j}.weight", ()) for j in range(3, 7)]
        if all(len(d) == 4 for d in decoder):
            arch["decoder_channels"] = tuple(d[0] for d in decoder)
        up = shapes.get(f"L{levels}.upsampler.weight", ())
        if len(up) == 4:
            arch["upsampler_channels"] = up[1]
        if head == "conv":  # the levels with a head convolution: 1..n
            n = 0
            while n < levels and f"L{n + 1}.estimator.head.weight" in shapes:
                n += 1
            arch["output_levels"] = max(n, 1)
    fields = {
        "padding": padding,
        "resize": resize or ("half_pixel" if padding == "torch" else "tf_legacy"),
        "head": head,
        "output_scale": (0.3 if head == "sigmoid" else 1.0)
        if output_scale is None
        else output_scale,
        "input_height": input_size[0],
        "input_width": input_size[1],
        "untrained": untrained,
    }
    try:
        return Descriptor(**{**arch, **fields})
    except InvalidInputError:
        if not arch:
            raise
        # An architecture the format refuses (e.g. too many levels): check against PyD-Net's,
        # so that the error lists the tensors that do not fit.
        return Descriptor(**{**vars(default), **fields})


def convert_checkpoint(
    checkpoint: str | os.PathLike[str],
    output: str | os.PathLike[str],
    desc: Descriptor | None = None,
    **conventions: Any,
) -> ConversionSummary:
    """Converts a PyTorch checkpoint file to a weights.bin file (written atomically). Without
    ``desc`` the architecture is read from the checkpoint (descriptor_for_state_dict, which
    takes ``conventions``: padding, resize, head, output_scale, input_size, untrained)."""
    obj = load_checkpoint(checkpoint)
    if desc is None:
        desc = descriptor_for_state_dict(obj, **conventions)
    elif conventions:
        raise InvalidInputError("pass either desc or conventions, not both")
    tensors = state_dict_to_tensors(obj, desc)
    notes = [f"PyTorch checkpoint {checkpoint}"]
    return write_converted(output, desc, tensors, notes, [checkpoint])
