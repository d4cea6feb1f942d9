"""Atomic file writes: a reader sees the old file or the complete new one, never a torn one.

Data goes to a temporary file in the target's folder, is flushed and fsynced, then renamed
over the target with ``os.replace``; on any failure the temporary file is removed. A failed
write (disk full, permission denied, read-only file system) becomes a
:class:`NeuralsurfError` that names the target file and the problem.
"""

from __future__ import annotations

import errno
import glob
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from neuralsurf.errors import NeuralsurfError, where


def problem(exc: OSError) -> str:
    """What went wrong in words a user acts on, e.g. ``disk full (no space left on device)``."""
    match exc.errno:
        case errno.ENOSPC | errno.EDQUOT:
            return "disk full (no space left on device)"
        case errno.EACCES | errno.EPERM:
            return "permission denied"
        case errno.EROFS:
            return "read-only file system"
        case errno.ENOTDIR | errno.EEXIST:
            return "a parent of it is a file, not a folder"
        case _:
            return exc.strerror or str(exc)


def _os_error(exc: BaseException | None) -> OSError | None:
    """The OSError behind ``exc``: serialisers such as ``torch.save`` re-raise a failed write
    as their own exception type, with the OSError as its context."""
    while exc is not None:
        if isinstance(exc, NeuralsurfError):
            return None
        if isinstance(exc, OSError):
            return exc
        exc = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
    return None


# Read once, at import: reading means setting it for a moment, which would race with threads
# that create files (TensorBoard's writer) if done at every write.
UMASK = os.umask(0)
os.umask(UMASK)


def alive(pid: int) -> bool:
    """Whether a process with this pid exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(path: Path) -> None:
    """Remove temporary files of earlier writes of ``path`` whose process is gone (killed
    mid-write): the next write of a file cleans up after the last one, whatever ended it."""
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*-*.tmp{glob.escape(path.suffix)}"):
        pid = tmp.name[len(path.name) + 2 :].split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not alive(int(pid)):
            tmp.unlink(missing_ok=True)


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """A temporary file name beside ``path`` (same suffix) for writers that only take a name,
    such as ffmpeg: renamed to ``path`` when the block completes, removed when it raises."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(path)
        fd, name = tempfile.mkstemp(
            dir=path.parent, prefix=f".{path.name}.{os.getpid()}-", suffix=f".tmp{path.suffix}"
        )
    except OSError as exc:
        raise NeuralsurfError(f"cannot write {where(path)}: {problem(exc)}") from None
    # mkstemp makes the file private (0600); the result should have the permissions any new
    # file gets (0666 less the umask), like the file it replaces would have had.
    os.fchmod(fd, 0o666 & ~UMASK)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
    except Exception as exc:
        cause = _os_error(exc)
        if cause is None:
            raise
        raise NeuralsurfError(f"cannot write {where(path)}: {problem(cause)}") from None
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path | str, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(file_object)`` on a temporary file, then move it to ``path``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def atomic_write(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_write_bytes(path, lambda f: f.write(data))


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, text.encode())


def atomic_write_json(path: Path | str, value, indent: int = 2) -> None:
    """Write ``value`` as indented JSON, ending in a newline, to ``path`` atomically."""
    atomic_write_text(path, json.dumps(value, indent=indent) + "\n")


def check_writable(folder: Path | str) -> None:
    """Fail now, not after hours of work, when new files cannot be created in ``folder`` (or,
    when it does not exist yet, in the nearest existing folder above it, where it would be
    made). Creates and removes one empty file; creates no folder."""
    folder = Path(folder)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise NeuralsurfError(f"cannot write to {where(folder)}: {where(existing)} is a file")
    try:
        fd, name = tempfile.mkstemp(dir=existing, prefix=".neuralsurf-write-check.")
    except OSError as exc:
        detail = "" if existing == folder else f" (its parent {where(existing)})"
        raise NeuralsurfError(f"cannot write to {where(folder)}{detail}: {problem(exc)}") from None
    os.close(fd)
    os.unlink(name)
