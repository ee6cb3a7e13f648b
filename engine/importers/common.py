"""What the importers share: the summary of a conversion, its writer, message helpers."""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files import refuse_overwriting
from ..weights import (
    Descriptor,
    describe_architecture,
    expected_shapes,
    parameter_count,
    write_weights,
)


@dataclass(frozen=True)
class ConversionSummary:
    """What a conversion wrote."""

    output: Path
    descriptor: Descriptor
    tensor_count: int
    parameter_count: int
    file_size: int
    notes: tuple[str, ...] = ()  # what was recognised or skipped, one line each

    @classmethod
    def written(
        cls, output: str | os.PathLike[str], desc: Descriptor, notes: Sequence[str] = ()
    ) -> ConversionSummary:
        """The summary of a weights.bin file just written at ``output``."""
        return cls(
            output=Path(output),
            descriptor=desc,
            tensor_count=len(expected_shapes(desc)),
            parameter_count=parameter_count(desc),
            file_size=os.path.getsize(output),
            notes=tuple(notes),
        )


def write_converted(
    output: str | os.PathLike[str],
    desc: Descriptor,
    tensors: Mapping[str, np.ndarray],
    notes: Sequence[str],
    sources: Iterable[str | os.PathLike[str]] = (),
) -> ConversionSummary:
    """Writes a converted model to ``output`` atomically; its summary. An OSError means the
    output, never the model: OutputError, before anything is written, when ``output`` is one of
    ``sources`` (the files the model was read from), which the write would replace."""
    refuse_overwriting(output, sources)
    write_weights(output, tensors, desc)
    return ConversionSummary.written(output, desc, notes)


def one_line(exc: BaseException, limit: int = 400) -> str:
    """The message of ``exc`` on one line, at most ``limit`` characters (its type's name if it
    has none), for the reason part of an importer's message."""
    return " ".join(str(exc).split())[:limit] or type(exc).__name__


def refusal(where: str, what: str, desc: Descriptor, problems: Sequence[str]) -> str:
    """The message of a model whose tensors do not fit ``desc``, one problem a line."""
    return (
        f"{where} is not a PyD-Net {what} this converter accepts "
        f"({describe_architecture(desc)}):\n  " + "\n  ".join(problems)
    )
