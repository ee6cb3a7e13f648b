"""TensorFlow 1 import: the authors' PyD-Net checkpoints (github.com/mattpoggi/pydnet) to
weights.bin, read with importers.tf_bundle (no TensorFlow).

The variables are those of the authors' graphs, in one of two layouts, each variable with
``weights`` and ``biases``; the number of levels and the channels are read from their shapes:

- PyD-Net and PyDNet2 (mattpoggi/pydnet): ``model/pyramid/conv{i}{a,b}``,
  ``model/L{k}/estimator/disp-{3..6}`` and ``model/L{k}/upsampler``;
- mobile PyDNet++ (FilippoAleotti/mobilePydnet, scripts/pydnet_pp.py): ``PSD/encoder/conv{i}{a,b}``,
  ``PSD/decoder/L{k}/estimator/disp-{3..6}``, ``PSD/decoder/L{k}/upsampler`` and the conv head
  ``PSD/decoder/L{k}/estimator`` itself, at the levels that have an output.
"""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CheckpointError, InvalidInputError
from ..weights import (
    Descriptor,
    capped_lines,
    expected_shapes,
    inspect_tensors,
    name_list,
    shown_name,
)
from .common import ConversionSummary, refusal, write_converted
from .tf_bundle import TFCheckpoint, resolve_prefix

__all__ = ["convert_tf_checkpoint", "plan_tf_checkpoint", "tf_checkpoint_to_tensors"]

# The last name segment of optimizer slot variables (Adam's m and v, momentum, ...), and the
# top-level scalars TensorFlow optimizers and training loops keep (beta powers, step counters).
_SLOT = re.compile(
    r"(Adam|Adam_\d+|Momentum|RMSProp|RMSProp_\d+|Adagrad|Ftrl|Ftrl_\d+|"
    r"ExponentialMovingAverage)"
)
# The encoder's and the decoders' sub-scopes of each layout: PyD-Net's and mobile PyDNet++'s.
_LAYOUTS = {"pyramid/": "", "encoder/": "decoder/"}
_TF_CONV = re.compile(r"conv([1-9]\d*)([ab])/(weights|biases)")
_TF_DECODER = re.compile(r"L([1-9]\d*)/estimator/disp-([3-6])/(weights|biases)")
_TF_HEAD = re.compile(r"L([1-9]\d*)/estimator/(weights|biases)")
_TF_UPSAMPLER = re.compile(r"L([1-9]\d*)/upsampler/(weights|biases)")
_SUFFIX = {"weights": "weight", "biases": "bias"}
# How the conversion notes describe each head.
_HEADS = {
    "sigmoid": "{scale:g} * sigmoid head",
    "relu": "relu head",
    "conv": "conv head (3x3 conv + leaky ReLU) at levels 1-{n}",
}


def _tf_name(scope: str, encoder: str, tf: str) -> str | None:
    """The weights.bin name of the authors' variable ``tf`` in ``scope`` with the layout whose
    encoder sub-scope is ``encoder``, or None."""
    if not tf.startswith(scope):
        return None
    rest = tf[len(scope) :]
    if rest.startswith(encoder):
        if m := _TF_CONV.fullmatch(rest[len(encoder) :]):
            return f"pyramid.conv{int(m[1])}{m[2]}.{_SUFFIX[m[3]]}"
        return None
    decoder = _LAYOUTS[encoder]
    if not rest.startswith(decoder):
        return None
    rest = rest[len(decoder) :]
    if m := _TF_DECODER.fullmatch(rest):
        return f"L{int(m[1])}.estimator.disp{m[2]}.{_SUFFIX[m[3]]}"
    if m := _TF_HEAD.fullmatch(rest):
        return f"L{int(m[1])}.estimator.head.{_SUFFIX[m[2]]}"
    if m := _TF_UPSAMPLER.fullmatch(rest):
        return f"L{int(m[1])}.upsampler.{_SUFFIX[m[2]]}"
    return None


def _is_training_state(name: str, shape: tuple[int, ...]) -> bool:
    """Optimizer slots (``.../weights/Adam``) and training scalars (``beta1_power``,
    ``global_step``, the authors' step counter ``Variable``): in checkpoints, not in models."""
    last = name.rsplit("/", 1)[-1]
    if "/" in name and _SLOT.fullmatch(last):
        return True
    return "/" not in name and shape == ()


def tf_checkpoint_to_tensors(
    path: str | os.PathLike[str],
    *,
    head: str | None = None,
    input_size: tuple[int, int] = (256, 512),
    untrained: bool = False,
) -> tuple[Descriptor, dict[str, np.ndarray], list[str]]:
    """The descriptor, weights.bin tensors and notes of a TensorFlow 1 PyD-Net checkpoint.

    The variables are those of the authors' graphs (either layout of the module's docstring),
    each with ``weights`` and ``biases`` (any outer scope in place of ``model/`` or ``PSD/`` is
    accepted). conv2d kernels
    ``[kh, kw, in, out]`` and conv2d_transpose kernels ``[kh, kw, out, in]`` become ``[out, in,
    kh, kw]`` and ``[in, out, kh, kw]`` by the permutation (3, 2, 0, 1). The number of levels
    and the channels are read from the shapes; the conventions are TensorFlow's (tf_same
    padding, tf_legacy resize). The head is the variant's: the 6-level IROS18 PyD-Net uses
    0.3 * sigmoid, the 4-level PyDNet2 (T-ITS) relu with no scale, a checkpoint with head
    variables (mobile PyDNet++) the conv head at those levels; ``head`` overrides it.
    Optimizer slots and training scalars are skipped; any other variable is an error.
    """
    ckpt = TFCheckpoint(path)
    desc, tf_names, notes = plan_tf_checkpoint(
        ckpt, head=head, input_size=input_size, untrained=untrained
    )
    arrays: dict[str, np.ndarray] = {}
    for ours, tf in tf_names.items():
        value = ckpt.read(tf)
        arrays[ours] = value.transpose(3, 2, 0, 1) if value.ndim == 4 else value
    report = inspect_tensors(arrays, desc)
    if not report.ok:
        raise CheckpointError(f"{ckpt.prefix}: " + "; ".join(report.lines()))
    return desc, report.arrays, notes


def plan_tf_checkpoint(
    ckpt: Any,
    *,
    head: str | None = None,
    input_size: tuple[int, int] = (256, 512),
    untrained: bool = False,
) -> tuple[Descriptor, dict[str, str], list[str]]:
    """What ``tf_checkpoint_to_tensors`` does before reading any data: from the index of ``ckpt``
    (a ``tf_bundle.TFCheckpoint``, possibly opened with ``check_shards=False``) the
    descriptor, the TF variable of each weights.bin tensor (canonical order) and the notes.
    Raises CheckpointError naming every missing, unexpected or mis-shaped variable."""
    where = str(ckpt.prefix)
    scopes = sorted(
        {
            (n[: -len(f"{encoder}conv1a/weights")], encoder)
            for n in ckpt.entries
            for encoder in _LAYOUTS
            if n.endswith(f"{encoder}conv1a/weights")
        }
    )
    if len(scopes) != 1:
        found = "none" if not scopes else ", ".join(repr(s + e) for s, e in scopes)
        raise CheckpointError(
            f"{where}: not a PyD-Net checkpoint: expected exactly one variable scope with "
            "'pyramid/conv1a/weights' or 'encoder/conv1a/weights' (the authors' graphs use "
            f"'model/' and 'PSD/'), found {found}"
        )
    scope, layout = scopes[0]
    tf_names: dict[str, str] = {}  # weights.bin name -> TF name
    skipped: list[str] = []
    unexpected: list[str] = []
    for name, entry in ckpt.entries.items():
        ours = _tf_name(scope, layout, name)
        if ours is not None:
            tf_names[ours] = name
        elif _is_training_state(name, entry.shape):
            skipped.append(name)
        else:
            unexpected.append(name)

    def shape_of(ours: str) -> tuple[int, ...] | None:
        tf = tf_names.get(ours)
        return None if tf is None else ckpt.entries[tf].shape

    levels = 0
    while shape_of(f"pyramid.conv{levels + 1}a.weight") is not None:
        levels += 1
    encoder = []
    for i in range(1, levels + 1):
        shape = shape_of(f"pyramid.conv{i}a.weight")
        if shape is None or len(shape) != 4:
            raise CheckpointError(f"{where}: {scope}pyramid/conv{i}a/weights has shape {shape}")
        encoder.append(shape[3])
    decoder = []
    for j in range(3, 7):
        shape = shape_of(f"L{levels}.estimator.disp{j}.weight")
        decoder.append(shape[3] if shape is not None and len(shape) == 4 else 1)
    up_shape = shape_of(f"L{levels}.upsampler.weight")
    upsampler = up_shape[2] if up_shape is not None and len(up_shape) == 4 else 8
    if not 1 <= levels <= 8:
        raise CheckpointError(f"{where}: {levels} pyramid levels; PyD-Net models have 1 to 8")
    # A conv head has variables at the levels with an output, 1..n.
    heads = sorted({int(n[1 : n.index(".")]) for n in tf_names if ".head." in n})
    output_levels = None
    if head is None:
        head = "conv" if heads else "relu" if levels == 4 else "sigmoid"
    if head == "conv":
        output_levels = max(heads, default=levels)
        variant = "mobile PyDNet++" if layout == "encoder/" else None
    else:
        variant = (
            "PyDNet2 (T-ITS)" if levels == 4 else "PyD-Net (IROS 2018)" if levels == 6 else None
        )
    try:
        desc = Descriptor(
            num_levels=levels,
            encoder_channels=tuple(encoder),
            decoder_channels=tuple(decoder),  # type: ignore[arg-type]
            upsampler_channels=upsampler,
            padding="tf_same",
            resize="tf_legacy",
            leaky_alpha=0.2,
            output_scale=0.3 if head == "sigmoid" else 1.0,
            input_height=input_size[0],
            input_width=input_size[1],
            untrained=untrained,
            head=head,
            output_levels=output_levels,
        )
    except InvalidInputError as exc:
        raise CheckpointError(f"{where}: the architecture it implies is not valid: {exc}") from None

    expected = expected_shapes(desc)
    missing = [f"{scope}{_tf_variable(layout, n)}" for n in expected if n not in tf_names]
    unexpected += [tf for ours, tf in tf_names.items() if ours not in expected]
    problems = []
    for ours, shape in expected.items():
        tf = tf_names.get(ours)
        if tf is None:
            continue
        entry = ckpt.entries[tf]
        permuted = entry.shape[::-1][:2] + entry.shape[:2] if len(entry.shape) == 4 else entry.shape
        if entry.sliced:
            problems.append(
                f"{shown_name(tf)}: a partitioned variable (stored as slices), which this reader "
                "does not take; save the checkpoint without variable partitioning"
            )
        elif not entry.readable or entry.dtype not in ("float32", "float64", "float16"):
            problems.append(f"{shown_name(tf)}: a {entry.dtype} tensor, expected float32")
        elif permuted != shape:
            tf_shape = shape[2:] + shape[1::-1] if len(shape) == 4 else shape
            problems.append(f"{shown_name(tf)}: shape {entry.shape}, expected {tf_shape}")
    if missing or unexpected or problems:
        lines = []
        if missing:
            lines.append(f"missing variables ({len(missing)}): {name_list(missing)}")
        if unexpected:
            lines.append(
                f"unexpected variables ({len(unexpected)}): {name_list(sorted(unexpected))}"
            )
        lines += problems
        raise CheckpointError(refusal(where, "checkpoint", desc, capped_lines(lines)))
    notes = [
        f"TensorFlow checkpoint {where} ({len(ckpt.entries)} variables, "
        f"{ckpt.num_shards} shard(s)), scope {scope!r}",
        f"variant: {variant or f'a {levels}-level PyD-Net'}: {levels} levels, "
        f"{_HEADS[head].format(n=desc.levels_with_output, scale=desc.output_scale)}, "
        "TensorFlow 'SAME' padding, TF1 bilinear resize",
    ]
    if skipped:
        notes.append(
            f"skipped {len(skipped)} optimizer/training variable(s): "
            + ", ".join(skipped[:4])
            + (", ..." if len(skipped) > 4 else "")
        )
    return desc, {ours: tf_names[ours] for ours in expected}, notes


def _tf_variable(encoder: str, ours: str) -> str:
    """The authors' variable name (without scope) for a weights.bin tensor name, in the layout
    whose encoder sub-scope is ``encoder``."""
    base, kind = ours.rsplit(".", 1)
    kind = {"weight": "weights", "bias": "biases"}[kind]
    if base.startswith("pyramid."):
        return f"{encoder}{base[len('pyramid.') :]}/{kind}"
    level, module, *rest = base.split(".")
    decoder = _LAYOUTS[encoder]
    if module == "upsampler":
        return f"{decoder}{level}/upsampler/{kind}"
    if rest == ["head"]:
        return f"{decoder}{level}/estimator/{kind}"
    return f"{decoder}{level}/estimator/disp-{rest[0][len('disp') :]}/{kind}"


def convert_tf_checkpoint(
    checkpoint: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    head: str | None = None,
    input_size: tuple[int, int] = (256, 512),
    untrained: bool = False,
) -> ConversionSummary:
    """Converts a TensorFlow 1 PyD-Net checkpoint (prefix, .index or directory) to weights.bin."""
    desc, tensors, notes = tf_checkpoint_to_tensors(
        checkpoint, head=head, input_size=input_size, untrained=untrained
    )
    prefix = resolve_prefix(checkpoint)
    files = [Path(f"{prefix}.index"), *prefix.parent.glob(glob.escape(prefix.name) + ".data-*")]
    # and the state files that may have named the prefix: a folder's, and the prefix's own
    files += [Path(checkpoint) / "checkpoint", prefix.parent / "checkpoint"]
    return write_converted(output, desc, tensors, notes, files)
