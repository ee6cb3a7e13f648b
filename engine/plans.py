"""The plan of this machine: which algorithm runs each layer fastest on this CPU, measured once
by the C library (pydnet_measure_plan, a few seconds) and cached.

A plan is a string of ``name=algorithm`` and ``chain=rows<n>`` entries (see pydnet_options.plan
in pydnet.h). The cache holds one small text file per weights, CPU, ISA, thread count, network
size, library version and set of algorithms (a build with a new algorithm measures again: a plan
names every layer, so an older one would keep it from every layer): ``plans/<key>.txt`` in the
model cache folder (``$PYDNET_CACHE``, see pydnet_engine.files.cache_dir). A cached plan that
the library refuses (a damaged file) is measured again; a cache that cannot be written costs a
new measurement on the next load, nothing else.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path
from typing import Any

from ._pydnet import ffi, lib
from .constants import CONVS
from .errors import error_for_status
from .files import cache_dir, read_regular_file, write_atomically

__all__ = ["MEASURE", "cpu_identity", "measure_plan", "plan_cache_path"]

MEASURE = "measure"  # the plan argument that asks for a measured (or cached) plan


def cpu_identity() -> str:
    """What tells this CPU model apart: its name and feature flags as the kernel reports them,
    and the machine type. Two machines with equal identities get the same plan."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, sep, value = line.partition(":")
                key = key.strip()
                if (
                    sep
                    and key in ("model name", "flags", "CPU implementer", "CPU part", "Features")
                    and key not in fields
                ):
                    fields[key] = " ".join(value.split())
    except OSError:
        pass
    parts = [platform.machine()] + [f"{k}={v}" for k, v in sorted(fields.items())]
    if len(parts) == 1:
        parts.append(platform.processor())
    return "; ".join(parts)


def _threads(threads: int) -> int:
    """The thread count the library gives threads=0: the CPUs this process may run on."""
    if threads:
        return threads
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def plan_cache_path(data: bytes, threads: int, isa: str, size: tuple[int, int]) -> Path:
    """The cache file of the plan of weights `data` on this CPU."""
    version = ffi.string(lib.pydnet_version()).decode()
    key = hashlib.sha256()
    for part in (
        hashlib.sha256(data).hexdigest(),
        cpu_identity(),
        isa,
        str(_threads(threads)),
        f"{size[0]}x{size[1]}",
        version,
        ",".join(CONVS),
    ):
        key.update(part.encode() + b"\0")
    return cache_dir() / "plans" / f"{key.hexdigest()[:32]}.txt"


def measure_plan(data: Any, options: Any, size: tuple[int, int], rounds: int = 5) -> str:
    """pydnet_measure_plan on weights `data` (bytes or a cffi buffer) with `options`."""
    plan = ffi.new("char[]", lib.PYDNET_PLAN_SIZE)
    error = ffi.new("pydnet_error *")
    with ffi.from_buffer(data) as buffer:
        status = lib.pydnet_measure_plan(
            buffer,
            ffi.sizeof(buffer),
            options,
            size[0],
            size[1],
            rounds,
            plan,
            lib.PYDNET_PLAN_SIZE,
            error,
        )
    if status != lib.PYDNET_OK:
        raise error_for_status(
            ffi.string(lib.pydnet_status_string(status)).decode(),
            ffi.string(error.message).decode(errors="replace"),
        )
    return ffi.string(plan).decode()


def read_cached(path: Path) -> str | None:
    """The plan in cache file `path`, or None if there is none that could be one (missing,
    unreadable, not a regular file, or damaged): the plan is then measured again and the file
    replaced."""
    limit = int(lib.PYDNET_PLAN_SIZE)
    try:
        # a FIFO in the cache is passed over, not waited on; anything longer than a plan, or
        # with a NUL (what a crash can leave), is no plan of ours: _options would refuse it as
        # if the caller had given it
        raw = read_regular_file(path, limit)
    except OSError:
        return None
    if b"\0" in raw:
        return None
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        return None
    return text if 0 < len(text) < limit else None


def write_cached(path: Path, plan: str) -> None:
    """Stores a plan in the cache; a cache that cannot be written is skipped (the next load
    measures again)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomically(path, plan.encode("ascii") + b"\n")
    except OSError:
        pass
