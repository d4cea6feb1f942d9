"""An exclusive lock on a folder a command writes into (a run folder, a capture being made).

Two processes writing one run folder lose one run and leave a mix of both; the second one
gets a one-line error naming the holder instead. The lock is ``fcntl.flock`` on
``FOLDER/.lock``, so it is released by the kernel however the holder ends (kill -9 too): no
stale lock ever blocks a later run. The file holds the holder's pid and command, for the
message. A folder the lock had to create is removed again if nothing else was written in it.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from neuralsurf.errors import NeuralsurfError, where

LOCK_FILE = ".lock"


def _holder(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        return "another process"
    pid, _, command = text.partition(" ")
    return f"pid {pid}, neuralsurf {command}" if pid.isdigit() else "another process"


@contextmanager
def folder_lock(folder: Path, command: str, scratch: bool = False) -> Iterator[None]:
    """Hold ``folder``'s lock (creating the folder if needed) for the ``with`` block.
    ``scratch``: the folder exists only for the lock, and is removed whoever made it (the
    run before may have been killed before it could)."""
    folder = Path(folder)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NeuralsurfError(f"cannot create {where(folder)}: {exc.strerror or exc}") from None
    path = folder / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise NeuralsurfError(
                f"{where(folder)} is in use by {_holder(path)}: wait for it to end, or "
                "choose another folder"
            ) from None
        # The holder before us may have removed the file after we opened it: then our lock is
        # on a file nobody else will see, so try again on the current one.
        with suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {command}\n".encode())
        yield
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)
        if created or scratch:
            with suppress(OSError):
                folder.rmdir()  # only if empty: nothing was written
