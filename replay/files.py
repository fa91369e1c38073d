"""Writing files so that a reader never sees one half written.

`atomic_text_file(path)` and `atomic_binary_file(path)` open a temporary file
beside `path` (same folder, so the rename cannot cross file systems; the folder
made if missing), hand it to the caller, then flush, fsync and rename it over
`path`. If anything raises before the rename, the temporary file is removed
and whatever stood under `path` is untouched: a file under its final name is
always complete. Permissions are those a plain open() gives (0o666 less the
umask; mkstemp's 0o600 would hide results from other users).

`atomic_folder(path)` does the same for a folder of files (a models folder):
written under a temporary name, renamed over `path` when the block ends.

`OutputLock(path)` claims an output that a long-running process writes for its
whole life (the service's decision log and Rerun recording): an exclusive
flock on a hidden lock file beside it (`.NAME.lock`, holding the owner's pid),
released by `release()` or by the process's end, however it ends (a SIGKILL
included). A second process asking for the same path gets `OutputBusy`
naming the path and the owner, before it touches anything: two writers can
never rename each other's files.
"""

from __future__ import annotations

import fcntl
import os
import secrets
import shutil
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import IO, BinaryIO, TextIO, TypeVar

Handle = TypeVar("Handle", TextIO, BinaryIO)


def _temporary_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.part")


def atomic_text_file(path: Path | str) -> AbstractContextManager[TextIO]:
    """A text file (UTF-8, no newline translation) that becomes `path` when the
    block ends without an error (module docstring)."""
    return _atomic(Path(path), lambda tmp: open(tmp, "x", encoding="utf-8", newline=""))


def atomic_binary_file(path: Path | str) -> AbstractContextManager[BinaryIO]:
    """A binary file that becomes `path` when the block ends without an error."""
    return _atomic(Path(path), lambda tmp: open(tmp, "xb"))


@contextmanager
def _atomic(target: Path, open_new: Callable[[Path], Handle]) -> Iterator[Handle]:
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_name(target)
    try:
        with open_new(tmp) as handle:
            yield handle
            _sync(handle)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _sync(handle: IO) -> None:
    handle.flush()
    os.fsync(handle.fileno())


def atomic_write_text(path: Path | str, text: str | Iterable[str]) -> None:
    """Write `text` (a string, or chunks of one) to `path` atomically."""
    with atomic_text_file(path) as handle:
        if isinstance(text, str):
            handle.write(text)
        else:
            for chunk in text:
                handle.write(chunk)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_binary_file(path) as handle:
        handle.write(data)


@contextmanager
def atomic_folder(path: Path | str) -> Iterator[Path]:
    """A fresh temporary folder beside `path`, renamed over `path` (replacing a
    folder there) when the block ends without an error, removed otherwise."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_name(target)
    tmp.mkdir()
    try:
        yield tmp
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class OutputBusy(OSError):
    """Another running process holds the output (OutputLock)."""


class OutputLock:
    """An exclusive claim on `path` for this process (module docstring)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._lock_path = self.path.with_name(f".{self.path.name}.lock")
        while True:
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.pread(fd, 64, 0).decode(errors="replace").strip() or "pid unknown"
                os.close(fd)
                raise OutputBusy(
                    f"{self.path} is being written by another running process ({owner})"
                ) from None
            # the lock file may have been removed by its last owner between our
            # open and our lock: then this lock guards nothing, try again
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self._lock_path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}".encode(), 0)
        self._fd: int | None = fd

    def release(self) -> None:
        """Give the path up (idempotent); the lock file goes with it."""
        if self._fd is None:
            return
        self._lock_path.unlink(missing_ok=True)
        os.close(self._fd)  # closing drops the flock
        self._fd = None
