"""The authors' released models, downloaded once, verified and cached: load_pretrained(name).

    model = pydnet_engine.load_pretrained("pydnet")     # or "pydnet2", "pydnet++"
    python -m pydnet_engine download pydnet              # the same, from the command line

Each model's files are pinned: the URLs name a commit of the authors' repositories, a checkpoint's
index and a TFLite file by size and SHA-256. A checkpoint's data shard is verified through its
index (the shard's size, and every tensor's CRC-32C that the index records), since no hash of the
shard itself is published. Files are downloaded with urllib (timeouts on every network operation,
HTTP Range to resume an interrupted transfer), staged in ``incoming/``, verified, and only then
moved into the cache, each with one rename; the converted ``weights.bin`` is cached beside them.

The cache folder is ``$PYDNET_CACHE``, else ``pydnet-engine`` in the platform's cache folder
($XDG_CACHE_HOME or ~/.cache on Linux, ~/Library/Caches on macOS, %LOCALAPPDATA% on Windows),
one sub-folder per model. On every load the index and TFLite files are checked by size and SHA-256
(a few milliseconds) and the shard by a marker tying it to its size, modification time and the
index's SHA-256, written when its CRCs last verified (a full CRC pass over the 8 MB shard costs
about 0.4 s, five times the load itself); the C loader checks weights.bin's own checksum.

``$PYDNET_DOWNLOAD_BASE_URL`` replaces https://raw.githubusercontent.com in the URLs: a hook for
the tests, which serve the files from 127.0.0.1. The pins still apply.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import re
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from .constants import VERSION
from .errors import (
    CheckpointError,
    DownloadError,
    InvalidInputError,
    PyDNetError,
    TFCheckpointError,
    WeightsError,
)
from .files import CACHE_VARIABLE, cache_dir, write_atomically
from .importers.tensorflow import convert_tf_checkpoint
from .importers.tf_bundle import TFCheckpoint, crc32c, resolve_prefix
from .model import Model, _check_threads, load

__all__ = [
    "BASE_URL_VARIABLE",
    "CACHE_VARIABLE",
    "MODELS",
    "PretrainedModel",
    "RemoteFile",
    "cache_dir",
    "download",
    "fetch",
    "load_pretrained",
    "main",
    "model_dir",
]

BASE_URL_VARIABLE = "PYDNET_DOWNLOAD_BASE_URL"
_GITHUB_RAW = "https://raw.githubusercontent.com"
WEIGHTS_NAME = "weights.bin"
_STATE_NAME = "state.json"
_INCOMING = "incoming"

_TIMEOUT = 30.0  # seconds, for the connection and for each read
_ATTEMPTS = 3  # transfers of one file in one call (an interrupted one is resumed)
_CHUNK = 1 << 16
_LOCK_WAIT = 900.0  # seconds to wait for another process that is downloading the same model


@dataclass(frozen=True)
class RemoteFile:
    """One file of a released model, pinned by size and (except a checkpoint shard) SHA-256."""

    name: str  # its name in the cache, as in the repository
    path: str  # owner/repository/commit/path, under the raw-file host
    size: int
    sha256: str | None = None  # None: a checkpoint shard, verified through its index

    @property
    def url(self) -> str:
        base = os.environ.get(BASE_URL_VARIABLE) or _GITHUB_RAW
        return f"{base.rstrip('/')}/{self.path}"


@dataclass(frozen=True)
class PretrainedModel:
    """A released model: its files, what it is, what its output means, its terms of use."""

    name: str
    title: str
    format: str  # "tensorflow" (a checkpoint: the index, then its shard) or "tflite"
    files: tuple[RemoteFile, ...]
    output: str  # "disparity" (a fraction of the image width) or "relative_depth"
    summary: str
    licence: str

    @property
    def download_size(self) -> int:
        return sum(f.size for f in self.files)

    @property
    def stem(self) -> str:
        """A checkpoint's prefix name: its index's name without ``.index``."""
        return self.files[0].name.removesuffix(".index")


_PYDNET = "mattpoggi/pydnet/d1c9d1c0f214fa958a64dabb933a9d906bd90491"
_MOBILE = "FilippoAleotti/mobilePydnet/0fc3030630cd76ef8f0a64da43818340ee3dfb65"
_PYDNET_TERMS = (
    "github.com/mattpoggi/pydnet releases its code under the MIT License (Copyright (c) 2018 "
    "Matteo Poggi, in its source files) and states no other terms for its checkpoints. If you "
    "use the model, cite the authors: "
)
_SHARD = ".data-00000-of-00001"


def _checkpoint(folder: str, stem: str, index: tuple[int, str], shard_size: int) -> tuple:
    """The index (size, SHA-256) and single shard of a checkpoint of github.com/mattpoggi/pydnet;
    the shard's size is the one its index describes."""
    where = f"{_PYDNET}/checkpoint/{folder}/{stem}"
    return (
        RemoteFile(f"{stem}.index", f"{where}.index", *index),
        RemoteFile(f"{stem}{_SHARD}", f"{where}{_SHARD}", shard_size),
    )


MODELS: dict[str, PretrainedModel] = {
    "pydnet": PretrainedModel(
        name="pydnet",
        title="PyD-Net (IROS 2018)",
        format="tensorflow",
        files=_checkpoint(
            "IROS18",
            "pydnet",
            (3461, "2abe9b6ea4099e998f6c3f22c851914143354c8b10378be75672cad486bd5248"),
            7886496,
        ),
        output="disparity",
        summary="The authors' model of the IROS 2018 paper: 6 levels, 1.97 M parameters, "
        "self-supervised on stereo driving sequences and evaluated on KITTI. Output: disparity "
        "(inverse depth) as a fraction of the image width; disparity_to_depth gives metres "
        "from the camera's baseline and focal length.",
        licence=_PYDNET_TERMS + "M. Poggi, F. Aleotti, F. Tosi, S. Mattoccia, 'Towards "
        "real-time unsupervised monocular depth estimation on CPU', IROS 2018.",
    ),
    "pydnet2": PretrainedModel(
        name="pydnet2",
        title="PyDNet2 (T-ITS 2022)",
        format="tensorflow",
        files=_checkpoint(
            "ITS",
            "pydnet2",
            (6235, "eefc41c29117b8c81ab271d4dcb0bb478a0ea10c9aff572b7f515ba2e42e8c62"),
            8600172,
        ),
        output="disparity",
        summary="The authors' PyDNet2 of the IEEE T-ITS paper: 4 levels, 0.72 M parameters, a "
        "relu head, for driving scenes. Output: disparity (inverse depth) as a fraction of the "
        "image width, as for pydnet.",
        licence=_PYDNET_TERMS + "M. Poggi, F. Tosi, F. Aleotti, S. Mattoccia, 'Real-time "
        "self-supervised monocular depth estimation without GPU', IEEE T-ITS 2022.",
    ),
    "pydnet++": PretrainedModel(
        name="pydnet++",
        title="mobile PyDNet++ (the authors' phone apps)",
        format="tflite",
        files=(
            RemoteFile(
                "optimized_pydnet++.tflite",
                f"{_MOBILE}/Android/app/src/main/assets/optimized_pydnet++.tflite",
                2020168,
                "ba97991edb4a516096557aedf56e61bf4aa4c30e34d6a38f061ef449ecf16bc7",
            ),
        ),
        output="relative_depth",
        summary="PyDNet++ of the authors' Android app (the first version of mobilePydnet, whose "
        "README says it was trained on the Matterport dataset); input 448x640. Output: relative "
        "depth, larger is farther, with no unit (about 0 to 300 on photographs); it cannot be "
        "turned into metres (docs/released-models.md gives the evidence for its direction).",
        licence="github.com/FilippoAleotti/mobilePydnet (README): the code is licensed under "
        "the Apache License 2.0; 'weights of the network can be used for research purposes "
        "only'. The README of the apps' first version adds that the trained model 'can not be "
        "used for scopes not covered by the MatterPort's license'. If you use the model, cite "
        "the authors: F. Aleotti, G. Zaccaroni, L. Bartolomei, M. Poggi, F. Tosi, S. Mattoccia, "
        "'Real-time single image depth perception in the wild with handheld devices', Sensors "
        "21(1):15, 2021 (arXiv:2006.05724).",
    ),
}


class _Mismatch(Exception):
    """A file that is not the released one (size, hash or a tensor's checksum)."""


class _Interrupted(Exception):
    """A transfer that stopped before the end; what arrived is kept to resume from."""


def _model(name: object) -> PretrainedModel:
    if not isinstance(name, str):
        raise InvalidInputError(f"a model name must be a string, got {type(name).__name__}")
    spec = MODELS.get(name.lower())
    if spec is None:
        raise InvalidInputError(
            f"unknown model {name!r}: the released models are {', '.join(MODELS)} "
            "(python -m pydnet_engine download --list describes them)"
        )
    return spec


# ------------------------------------------------------------------------------------------------
# Cache folder, state and lock


def model_dir(name: str) -> Path:
    """The folder of one model's files in the cache."""
    return cache_dir() / _model(name).name


def _read_state(directory: Path) -> dict:
    """The model folder's state (shard markers, weights.bin's stamp, licence shown); a missing or
    unreadable file is an empty state, which only costs a new verification."""
    try:
        state = json.loads((directory / _STATE_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(state, dict):
        return {}
    if not isinstance(state.get("verified", {}), dict):
        del state["verified"]
    return state


def _write_state(directory: Path, state: dict) -> None:
    if state != _read_state(directory):  # a read-only cache that is up to date stays untouched
        write_atomically(directory / _STATE_NAME, json.dumps(state, indent=1).encode())


def _stamp(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    """Creates ``directory`` (removing what it created if the block fails before writing into
    it) and holds an exclusive lock on it, so that two processes never write one model's files
    at once. The lock is flock() on the folder itself (POSIX); Windows has no equivalent
    and goes without."""
    created = []
    for folder in reversed([directory, *directory.parents]):
        if not folder.is_dir():
            try:
                folder.mkdir()
            except FileExistsError:
                if not folder.is_dir():
                    raise _cache_error(directory, f"{folder} is not a folder") from None
            except OSError as exc:
                raise _cache_error(directory, exc.strerror or str(exc)) from None
            created.append(folder)
    try:
        with _flock(directory):
            yield
    except BaseException:
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty
        raise


@contextlib.contextmanager
def _flock(directory: Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # Windows
        yield
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        deadline = time.monotonic() + _LOCK_WAIT
        waiting = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise DownloadError(
                        f"{directory}: another process has held the lock on this model for "
                        f"{_LOCK_WAIT:.0f} s; wait for it to finish, then try again"
                    ) from None
                if not waiting:
                    _say(f"waiting for another process that is downloading into {directory}")
                    waiting = True
                time.sleep(0.2)
        yield
    finally:
        os.close(fd)  # releases the lock


def _cache_error(directory: Path, reason: str) -> DownloadError:
    return DownloadError(
        f"cannot write to the model cache {directory}: {reason}; set ${CACHE_VARIABLE} to a "
        "writable folder"
    )


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# Verification


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def _check_pinned(file: RemoteFile, path: Path) -> None:
    size = path.stat().st_size
    if size != file.size:
        raise _Mismatch(f"{size} bytes, expected {file.size}")
    digest = _sha256(path)
    if digest != file.sha256:
        raise _Mismatch(f"SHA-256 {digest}, expected {file.sha256}")


def _check_shard(spec: PretrainedModel, file: RemoteFile, folder: Path) -> None:
    """The shard ``folder/file.name`` against the (verified) index beside it: its size, and the
    CRC-32C of every tensor the index places in it."""
    prefix = folder / spec.stem
    try:
        ckpt = TFCheckpoint(prefix, check_shards=False)
    except TFCheckpointError as exc:
        raise _Mismatch(f"its index cannot be read: {exc}") from None
    numbers = [i for i in range(ckpt.num_shards) if ckpt.shard_path(i).name == file.name]
    if not numbers:
        raise _Mismatch(f"its index ({ckpt.num_shards} shard(s)) has no shard {file.name}")
    entries = sorted(
        (e for e in ckpt.entries.values() if e.shard == numbers[0] and e.size),
        key=lambda e: e.offset,
    )
    indexed = max((e.offset + e.size for e in entries), default=0)
    if indexed != file.size:
        raise _Mismatch(f"its index describes {indexed} bytes, the pinned size is {file.size}")
    path = folder / file.name
    size = path.stat().st_size
    if size != file.size:
        raise _Mismatch(f"{size} bytes, but its index describes {file.size}")
    data = memoryview(path.read_bytes())
    for e in entries:
        if crc32c(data[e.offset : e.offset + e.size]) != e.crc32c:
            raise _Mismatch(
                f"checksum mismatch in tensor {e.name} (bytes {e.offset} to "
                f"{e.offset + e.size}): the file is corrupt"
            )


def _check(spec: PretrainedModel, file: RemoteFile, folder: Path) -> None:
    """Raises _Mismatch unless ``folder/file.name`` is the released file."""
    if file.sha256 is None:
        _check_shard(spec, file, folder)
    else:
        _check_pinned(file, folder / file.name)


def _shard_marker(spec: PretrainedModel, directory: Path, file: RemoteFile) -> dict | None:
    """What a shard's marker records: its stamp and the SHA-256 of the index it verified with."""
    stamp = _stamp(directory / file.name)
    index = spec.files[0]
    return None if stamp is None else {"stamp": stamp, "index_sha256": index.sha256}


def _cached_files_valid(spec: PretrainedModel, directory: Path, state: dict, deep: bool) -> bool:
    """Whether the cache holds the model's released files. Pinned files are hashed; a shard is
    trusted by its marker, else (``deep``) its CRCs are verified and the marker is set."""
    markers = state.setdefault("verified", {}) if deep else state.get("verified", {})
    for file in spec.files:
        marker = _shard_marker(spec, directory, file) if file.sha256 is None else None
        try:
            if file.sha256 is not None:
                _check_pinned(file, directory / file.name)
            elif marker is None or markers.get(file.name) != marker:
                if not deep:
                    return False
                _check_shard(spec, file, directory)
                markers[file.name] = marker
        except (_Mismatch, OSError):
            return False
    return True


# ------------------------------------------------------------------------------------------------
# Transfers


class _Progress:
    """A progress bar on stderr: tqdm's when it is installed, else a line rewritten in place;
    nothing when stderr is not a terminal."""

    def __init__(self, label: str, total: int, done: int) -> None:
        self.label, self.total, self.done = label, total, done
        self.tty = sys.stderr.isatty()
        self.bar = None
        self.shown = 0.0
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self.bar = tqdm(
            total=total, initial=done, unit="B", unit_scale=True,
            desc=label, file=sys.stderr, disable=None, leave=True,
        )  # fmt: skip

    def update(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
        elif self.tty and (time.monotonic() - self.shown > 0.2 or self.done == self.total):
            self.shown = time.monotonic()
            sys.stderr.write(
                f"\r{self.label}: {100 * self.done / self.total:3.0f}% of {self.total / 1e6:.1f} MB"
            )
            sys.stderr.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.tty:
            sys.stderr.write("\n")


def _by_hand(spec: PretrainedModel) -> str:
    """How to install the model from files downloaded some other way."""
    urls = " and ".join(f.url for f in spec.files)
    if spec.format == "tensorflow":
        return (
            f"download {urls} into one folder (a browser will do) and run: "
            f"python -m pydnet_engine download {spec.name} --from FOLDER"
        )
    return f"download {urls} and run: python -m pydnet_engine download {spec.name} --from FILE"


def _content_range(value: str | None) -> tuple[int, int | None] | None:
    match = re.fullmatch(r"bytes (\d+)-\d+/(\d+|\*)", (value or "").strip())
    if match is None:
        return None
    return int(match[1]), None if match[2] == "*" else int(match[2])


def _transfer(spec: PretrainedModel, file: RemoteFile, part: Path) -> bool:
    """Fetches the rest of ``file`` into ``part``: from where it ends (HTTP Range), or from the
    start when the server ignores the range. Returns whether it appended to earlier bytes."""
    import http.client  # here, not at the top: the network modules take 15-30 ms to import
    import urllib.error
    import urllib.request

    url = file.url
    have = part.stat().st_size if part.exists() else 0
    headers = {"User-Agent": f"pydnet-engine/{VERSION}", "Accept-Encoding": "identity"}
    if have:
        headers["Range"] = f"bytes={have}-"
    try:
        response = urllib.request.urlopen(
            urllib.request.Request(url, headers=headers), timeout=_TIMEOUT
        )
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # the partial file is not a prefix of this file
            part.unlink()
            raise _Interrupted("the server refused to resume the partial file") from None
        raise DownloadError(f"{url}: HTTP {exc.code} {exc.reason}; {_by_hand(spec)}") from None
    except (OSError, http.client.HTTPException) as exc:
        reason = getattr(exc, "reason", None) or exc
        kept = "what arrived is kept: run the same command again to resume, or " if have else ""
        raise DownloadError(
            f"cannot download {url}: {reason} (no network?); {kept}{_by_hand(spec)}"
        ) from None
    with response:
        appending = False
        if response.status == 206 and have:
            where = _content_range(response.headers.get("Content-Range"))
            if where is None or where[0] != have or where[1] not in (None, file.size):
                part.unlink()
                raise _Interrupted(f"an unexpected Content-Range {where}")
            appending = True
        elif response.status == 200:
            if have:
                _say(f"{file.name}: the server does not resume transfers; starting again")
            length = response.headers.get("Content-Length")
            if length is not None and length.strip() != str(file.size):
                raise _Mismatch(f"the server sends {length.strip()} bytes, expected {file.size}")
            have = 0
        else:
            raise DownloadError(f"{url}: unexpected HTTP status {response.status}")
        progress = _Progress(file.name, file.size, have)
        try:
            with open(part, "ab" if appending else "wb") as f:
                while have < file.size:
                    try:
                        chunk = response.read(min(_CHUNK, file.size - have))
                    except (OSError, http.client.HTTPException) as exc:
                        raise _Interrupted(str(exc) or type(exc).__name__) from None
                    if not chunk:
                        raise _Interrupted(f"the connection closed after {have} bytes")
                    f.write(chunk)
                    have += len(chunk)
                    progress.update(len(chunk))
                f.flush()
                os.fsync(f.fileno())
        finally:
            progress.close()
    return appending


def _download(spec: PretrainedModel, file: RemoteFile, part: Path) -> bool:
    """Brings ``part`` to the size of ``file``, resuming after interruptions. Returns whether
    its bytes came from more than one transfer (or from an earlier call)."""
    have = part.stat().st_size if part.exists() else 0
    if have > file.size:
        part.unlink()
        have = 0
    if have == file.size:
        return True  # left complete by an earlier call
    if have:
        _say(f"resuming {file.url} after {have} of {file.size} bytes")
    else:
        _say(f"downloading {file.url} ({file.size:,} bytes)")
    problem = None
    for _ in range(_ATTEMPTS):
        try:
            return _transfer(spec, file, part)
        except _Interrupted as exc:
            problem = exc
            _say(f"{file.name}: transfer interrupted ({exc}); resuming")
    raise DownloadError(
        f"{file.url}: the transfer was interrupted {_ATTEMPTS} times (last: {problem}); what "
        f"arrived is kept in {part.parent}: run the same command again to resume, or "
        + _by_hand(spec)
    )


def _copy(source: Path, file: RemoteFile, part: Path) -> None:
    try:
        size = source.stat().st_size
        src = source.open("rb")
    except OSError as exc:
        raise DownloadError(f"cannot read {source}: {exc.strerror or exc}") from None
    if size != file.size:
        src.close()
        raise _Mismatch(f"{size} bytes, expected {file.size}")
    with src, open(part, "wb") as dst:
        shutil.copyfileobj(src, dst, _CHUNK)
        dst.flush()
        os.fsync(dst.fileno())


def _sources(spec: PretrainedModel, source: str | os.PathLike[str]) -> list[Path]:
    """The files given with --from, in the order of ``spec.files``: for a checkpoint, its prefix,
    index, shard or folder (the shard is found beside the index); for a TFLite model, the file
    or a folder holding it under its released name."""
    given = Path(source)
    if not given.exists() and not Path(f"{given}.index").is_file():  # a prefix is no file
        raise DownloadError(f"{given}: no such file or folder")
    if spec.format == "tflite":
        path = given / spec.files[0].name if given.is_dir() else given
        if not path.is_file():
            raise DownloadError(f"{given}: no {spec.files[0].name} in this folder")
        return [path]
    try:
        prefix = resolve_prefix(given)
    except TFCheckpointError as exc:
        raise DownloadError(str(exc)) from None
    paths = [Path(f"{prefix}{f.name.removeprefix(spec.stem)}") for f in spec.files]
    for path in paths:
        if not path.is_file():
            raise DownloadError(
                f"{path}: missing; a checkpoint is its .index file and its {_SHARD[1:]} file "
                f"side by side ({', '.join(f.name for f in spec.files)})"
            )
    return paths


def _stage(spec: PretrainedModel, incoming: Path, source: str | os.PathLike[str] | None) -> None:
    """Downloads (or copies from ``source``) every file of the model into ``incoming`` and
    verifies each one, the index before its shard. A download assembled from several transfers
    that fails is fetched once more from the start; a file that fails is an error, and removes
    ``incoming`` (an interrupted transfer stays there, to be resumed)."""
    paths = _sources(spec, source) if source is not None else None
    for i, file in enumerate(spec.files):
        part = incoming / file.name
        if paths is not None:
            part.unlink(missing_ok=True)
            try:
                _copy(paths[i], file, part)
                _check(spec, file, incoming)
            except _Mismatch as exc:
                part.unlink(missing_ok=True)
                raise DownloadError(
                    f"{paths[i]}: not the released {file.name} of {spec.name} ({exc}); it "
                    f"comes from {file.url}"
                ) from None
            continue
        pieced = False
        for again in (False, True):
            try:
                pieced = _download(spec, file, part)
                _check(spec, file, incoming)
                break
            except _Mismatch as exc:
                part.unlink(missing_ok=True)
                if again or not pieced:
                    shutil.rmtree(incoming, ignore_errors=True)  # the files verified before too
                    raise DownloadError(
                        f"{file.url}: not the released file ({exc}); {_by_hand(spec)}"
                    ) from None
                _say(f"{file.name}: the resumed download does not verify ({exc}); starting again")


def _fetch_locked(
    spec: PretrainedModel,
    directory: Path,
    state: dict,
    source: str | os.PathLike[str] | None,
    force: bool,
    licence: _Licence,
) -> bool:
    """Under the lock: makes the cache hold the released files. Returns whether it installed
    new ones."""
    if source is None and not force and _cached_files_valid(spec, directory, state, deep=True):
        return False
    incoming = directory / _INCOMING
    if force or source is not None:
        shutil.rmtree(incoming, ignore_errors=True)  # no partial files from before
    incoming.mkdir(exist_ok=True)
    if licence.always or not state.get("licence_shown"):
        licence.show()
    try:
        _stage(spec, incoming, source)
    except BaseException:
        if source is not None:
            shutil.rmtree(incoming, ignore_errors=True)
        with contextlib.suppress(OSError):
            incoming.rmdir()  # unless it keeps an interrupted transfer, to resume
        raise
    for file in spec.files:
        os.replace(incoming / file.name, directory / file.name)
    shutil.rmtree(incoming, ignore_errors=True)
    state["licence_shown"] = True
    state["verified"] = {
        f.name: _shard_marker(spec, directory, f) for f in spec.files if f.sha256 is None
    }
    return True


# ------------------------------------------------------------------------------------------------
# Conversion and loading


def _build(spec: PretrainedModel, directory: Path) -> None:
    """Converts the verified files into weights.bin (written atomically by the converters)."""
    out = directory / WEIGHTS_NAME
    try:
        if spec.format == "tensorflow":
            convert_tf_checkpoint(directory / spec.stem, out)
        else:
            # Imported here: only pydnet++ needs the TFLite importer.
            from .importers.tflite import convert_tflite

            convert_tflite(directory / spec.files[0].name, out)
    except PyDNetError:
        raise
    except (CheckpointError, TFCheckpointError, ValueError) as exc:
        raise WeightsError(f"{spec.name}: the verified files do not convert: {exc}") from None


def _weights_current(spec: PretrainedModel, directory: Path, state: dict) -> bool:
    stamp = _weights_stamp(spec, directory)
    return stamp is not None and state.get("weights") == stamp


def _weights_stamp(spec: PretrainedModel, directory: Path) -> dict | None:
    """What weights.bin was built from: the engine's version and the stamps of the sources and
    of weights.bin itself. Any change rebuilds it."""

    stamps = {f.name: _stamp(directory / f.name) for f in spec.files}
    stamps[WEIGHTS_NAME] = _stamp(directory / WEIGHTS_NAME)
    if None in stamps.values():
        return None
    return {"engine": VERSION, "files": stamps}


class _Licence:
    """Prints a model's terms on stderr, at most once: before its first download, or (``always``)
    whenever it is asked for, before a transfer or once it is ready."""

    def __init__(self, spec: PretrainedModel, always: bool) -> None:
        self.spec, self.always, self.shown = spec, always, False

    def show(self) -> None:
        if not self.shown:
            self.shown = True
            _say(f"{self.spec.title}, terms of use: {self.spec.licence}")


def _prepare(
    name: str,
    source: str | os.PathLike[str] | None = None,
    *,
    force: bool = False,
    convert: bool = True,
    rebuild: bool = False,
    show_licence: bool = False,
) -> Path:
    spec = _model(name)
    if source is not None and not isinstance(source, (str, os.PathLike)):
        raise InvalidInputError(f"source must be a path, got {type(source).__name__}")
    directory = model_dir(spec.name)
    licence = _Licence(spec, always=show_licence)
    if source is None and not (force or rebuild):  # the usual case: no lock, no write
        state = _read_state(directory)
        if _cached_files_valid(spec, directory, state, deep=False) and (
            not convert or _weights_current(spec, directory, state)
        ):
            if show_licence:
                licence.show()
            return directory / WEIGHTS_NAME
    try:
        with _locked(directory):
            state = _read_state(directory)
            fresh = _fetch_locked(spec, directory, state, source, force, licence)
            _write_state(directory, state)
            if convert and (fresh or rebuild or not _weights_current(spec, directory, state)):
                _build(spec, directory)
                state["weights"] = _weights_stamp(spec, directory)
                _write_state(directory, state)
    except PyDNetError:
        raise
    except OSError as exc:
        raise _cache_error(directory, exc.strerror or str(exc)) from None
    if show_licence:
        licence.show()
    return directory / WEIGHTS_NAME


def fetch(
    name: str, source: str | os.PathLike[str] | None = None, *, force: bool = False
) -> list[Path]:
    """The verified files of the released model ``name`` in the cache, downloaded if needed (or
    installed from ``source``, files fetched by hand; ``force`` fetches them again)."""
    _prepare(name, source, force=force, convert=False)
    return [model_dir(name) / f.name for f in _model(name).files]


def download(
    name: str, source: str | os.PathLike[str] | None = None, *, force: bool = False
) -> Path:
    """The cached weights.bin of the released model ``name``: its files fetched as fetch() does,
    then converted (again whenever they change)."""
    return _prepare(name, source, force=force)


def load_pretrained(name: str, threads: int | None = None) -> Model:
    """A released model of the authors, ready to infer: ``"pydnet"`` (IROS 2018), ``"pydnet2"``
    (T-ITS) or ``"pydnet++"`` (the phone apps'; research use only). Downloaded and verified on
    the first call (printing its terms of use), then loaded from the cache ($PYDNET_CACHE or the
    platform's cache folder) with no network. ``python -m pydnet_engine download --list`` says
    what each model is and what its output means. threads: None for all cores."""
    _check_threads(threads)  # before a download, not after
    path = _prepare(name)
    try:
        return load(path, threads)
    except WeightsError:  # weights.bin damaged in place: rebuilt once from the verified files
        return load(_prepare(name, rebuild=True), threads)


# ------------------------------------------------------------------------------------------------
# python -m pydnet_engine download


def _listing() -> str:
    lines = []
    for spec in MODELS.values():
        directory = model_dir(spec.name)
        cached = _cached_files_valid(spec, directory, _read_state(directory), deep=False)
        where = f"cached in {directory}" if cached else "not downloaded"
        lines += [
            f"{spec.name}: {spec.title}, output {spec.output}, "
            f"{spec.download_size / 1e6:.1f} MB, {where}",
            f"    {spec.summary}",
            f"    Terms: {spec.licence}",
        ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pydnet_engine download NAME [--from FILE] [--force]`` and ``download
    --list``. Exit status 0, 2 on an error (one line on stderr), 130 when interrupted."""
    parser = argparse.ArgumentParser(
        prog="python -m pydnet_engine download",
        description="Download, verify and convert one of the authors' released models into the "
        f"cache (${CACHE_VARIABLE}, default {cache_dir()}), printing its terms of use.",
    )
    parser.add_argument("name", nargs="?", metavar="NAME", help=", ".join(MODELS))
    parser.add_argument("--list", action="store_true", help="describe the models and stop")
    parser.add_argument(
        "--from", dest="source", metavar="FILE",
        help="install files fetched by hand instead of downloading: the .tflite file, or a "
        "checkpoint's .index (its .data file beside it), prefix or folder",
    )  # fmt: skip
    parser.add_argument("--force", action="store_true", help="fetch and convert again")
    args = parser.parse_args(argv)
    if args.list:
        if args.name or args.source or args.force:
            parser.error("--list takes no other argument")
        print(_listing())
        return 0
    if args.name is None:
        parser.error(f"give a model NAME ({', '.join(MODELS)}) or --list")
    try:
        path = _prepare(args.name, args.source, force=args.force, show_licence=True)
    except PyDNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: run the same command again to resume", file=sys.stderr)
        return 130
    spec = _model(args.name)
    print(
        f"{spec.name}: ready, {path} ({path.stat().st_size} bytes). Use it with "
        f"pydnet_engine.load_pretrained({spec.name!r}) or python -m pydnet_engine IMAGE "
        f"--model {spec.name} -o depth.png"
    )
    return 0
