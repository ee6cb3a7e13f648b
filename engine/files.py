"""Reading and writing files: the one checked reader of the package's inputs (weights.bin,
cached plans), the one atomic writer (weights.bin, .onnx, depth maps), the check that an output
is not one of its inputs, and the package's cache folder (released models, measured plans).

An output replaces a regular file, or appears at a new path; it never replaces what is not a
regular file (a device such as /dev/null, a FIFO, a socket, a folder). A symbolic link at the
output path is followed, as ``cp`` does: its target gets the new content and the link stays.
"""

from __future__ import annotations

import errno
import os
import secrets
import stat
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import BinaryIO

from .errors import OutputError

# What a path can hold besides a regular file, a folder or a link, in words.
_KINDS = (
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISSOCK, "a socket"),
)


class NotRegularFileError(OSError):
    """read_regular_file's path names a device, FIFO, socket or folder."""


class FileTooLargeError(OSError):
    """read_regular_file's file holds more than the limit."""


def open_regular_file(path: str | os.PathLike[str]) -> BinaryIO:
    """``path`` opened for reading, if it is a regular file (else NotRegularFileError, or the
    OSError of the open). Opened non-blocking, so that a FIFO is refused instead of waited on;
    the check is of what was opened, so that nothing can be swapped in between."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags | getattr(os, "O_BINARY", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise NotRegularFileError(errno.EINVAL, "not a regular file", os.fsdecode(path))
        return open(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular_file(path: str | os.PathLike[str], limit: int) -> bytes:
    """The bytes of the regular file at ``path`` (see open_regular_file), which holds at most
    ``limit`` of them: /dev/zero would be read forever. Raises NotRegularFileError,
    FileTooLargeError (also for a file that grew past ``limit`` while read) or the OSError of
    the open or read."""
    with open_regular_file(path) as f:
        if os.fstat(f.fileno()).st_size > limit:
            raise FileTooLargeError(errno.EFBIG, "file too large", os.fsdecode(path))
        data = f.read(limit + 1)  # bounded: the file may grow meanwhile
    if len(data) > limit:
        raise FileTooLargeError(errno.EFBIG, "file too large", os.fsdecode(path))
    return data


def output_target(path: str | os.PathLike[str]) -> tuple[Path, os.stat_result | None]:
    """The regular file that an output written to ``path`` goes to (``path``, or the target of
    the symbolic links there) and its status, None for a new file. Raises OSError, with the
    errno that says why, for a folder (EISDIR), anything else that is not a regular file, a
    link to nothing, a folder that does not exist (ENOENT), or a path that ends in a separator
    (ENOTDIR)."""
    text = os.fspath(path)
    if text.endswith(tuple(sep for sep in (os.sep, os.altsep) if sep)):
        # Path() and realpath() drop the separator: "weights.bin/" would replace weights.bin
        if os.path.isdir(text):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), text)
        raise NotADirectoryError(
            errno.ENOTDIR,
            "ends with a path separator, which names a folder: give a file name without it",
            text,
        )
    given = Path(path)
    target = Path(os.path.realpath(given))
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    if st is None:
        if os.path.islink(given):
            raise FileNotFoundError(
                errno.ENOENT,
                f"a symbolic link to {target}, which does not exist; not writing through it "
                "(as cp does not): create the target or remove the link",
                os.fspath(given),
            )
        if not target.parent.is_dir():
            raise FileNotFoundError(
                errno.ENOENT,
                f"the directory {given.parent} does not exist; create it first",
                os.fspath(given),
            )
        return target, None
    if stat.S_ISREG(st.st_mode):
        return target, st
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), os.fspath(given))
    kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a regular file")
    link = f"a symbolic link to {target}, which is " if os.path.islink(given) else ""
    raise OSError(
        errno.EEXIST,
        f"{link}{kind}, not a regular file; it is left as it is: write to a regular file or a "
        "new path",
        os.fspath(given),
    )


def create_temporary(target: Path, existing: os.stat_result | None) -> tuple[int, Path]:
    """A new file beside ``target`` (an open descriptor and its path), for an atomic write that
    renames it over ``target``. It has the permissions a plain open() of ``target`` would leave:
    an existing file's mode (and owner and group, where this process may set them), else 0o666
    less the umask."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = target.parent / f".{target.name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:  # another writer's temporary file: draw another name
            continue
    if existing is not None:
        try:
            if hasattr(os, "fchown"):
                try:
                    os.fchown(fd, existing.st_uid, existing.st_gid)
                except PermissionError:  # another user's file: ours, with its mode
                    pass
            os.chmod(tmp, stat.S_IMODE(existing.st_mode))  # after chown, which clears setuid
        except BaseException:
            os.close(fd)
            os.unlink(tmp)
            raise
    return fd, tmp


def write_atomically(path: str | os.PathLike[str], data: bytes) -> None:
    """Writes ``data`` to ``path`` through a temporary file in the same directory and a rename,
    so that a complete file or none at all appears there (an interrupted conversion leaves no
    half-written model behind, and a reader never sees a partial file). A new file gets the
    permissions a plain open() would give it (0o666 less the umask), a replaced file keeps its
    own. A symbolic link is written through; anything at ``path`` that is not a regular file is
    refused with an OSError, untouched (see output_target)."""
    target, existing = output_target(path)
    fd, tmp = create_temporary(target, existing)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def file_identity(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """The (device, inode) of the file at ``path``, links followed, or None if there is none.
    Equal identities are one file under two names (a link, a hard link, a bind mount)."""
    try:
        st = os.stat(path)
    except (OSError, ValueError):  # ValueError: a NUL in the path, which names no file
        return None
    return st.st_dev, st.st_ino


def overwritten_source(
    output: str | os.PathLike[str], sources: Iterable[str | os.PathLike[str]]
) -> str | None:
    """The first of ``sources`` that writing ``output`` would replace, else None: the same path
    once symbolic links are resolved, or the same file by another name (a hard link, a bind
    mount, a case-insensitive spelling), as os.path.samefile tells. For a writer to refuse before
    it writes."""
    real = _real_path(output)
    identity = file_identity(output)
    for source in sources:
        if (real is not None and _real_path(source) == real) or (
            identity is not None and file_identity(source) == identity
        ):
            return os.fsdecode(source)
    return None


def _real_path(path: str | os.PathLike[str]) -> str | None:
    """os.path.realpath of path as a str, or None for a path with a NUL (which names no file)."""
    try:
        return os.path.realpath(os.fsdecode(path))
    except ValueError:
        return None


def refuse_overwriting(
    output: str | os.PathLike[str], sources: Iterable[str | os.PathLike[str]]
) -> None:
    """OutputError if writing ``output`` would replace one of ``sources`` (see
    overwritten_source): what a converter or exporter calls before it writes."""
    source = overwritten_source(output, sources)
    if source is None:
        return
    raise OutputError(
        f"the output {os.fspath(output)} is the input {source} (the same file): writing it "
        "would destroy the input; nothing was written: give another output file"
    )


CACHE_VARIABLE = "PYDNET_CACHE"


def cache_dir() -> Path:
    """$PYDNET_CACHE, else ``pydnet-engine`` in the platform's cache folder."""
    own = os.environ.get(CACHE_VARIABLE)
    if own:
        return Path(own).expanduser().absolute()
    home = Path.home()
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA") or home / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = home / "Library" / "Caches"
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(xdg) if xdg and os.path.isabs(xdg) else home / ".cache"  # relative: ignored
    return base / "pydnet-engine"
