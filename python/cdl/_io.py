"""Atomic file writes: the one helper every writer of the package uses.

A file is written under a unique temporary name in its own directory (so concurrent writers
never share a temporary file), flushed, and ``os.replace``-d into place: a reader sees the old
file or the whole new one, never a part, and a crash leaves at most a stray ``.*.tmp`` file.

:class:`DirLock` makes a process the one writer of a directory (a run or a dataset being
collected) for as long as it holds the lock. :func:`check_allocation` refuses a size whose
memory the process cannot have, before it is allocated (the envs' ``num_envs``,
:func:`cdl.graph.influence`'s output).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "DirLock",
    "DirectoryLocked",
    "atomic_json",
    "atomic_savez",
    "atomic_write",
    "check_allocation",
    "memory_limit",
]


def atomic_write(
    path: str | os.PathLike[str], data: str | bytes | Callable[[IO[bytes]], None]
) -> Path:
    """Write ``data`` (text as UTF-8, bytes, or a function that writes to a binary file) to
    ``path`` atomically; returns the path."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            if isinstance(data, str):
                fh.write(data.encode())
            elif isinstance(data, bytes):
                fh.write(data)
            else:
                data(fh)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def atomic_json(path: str | os.PathLike[str], data: Any) -> Path:
    """:func:`atomic_write` of ``data`` as indented JSON."""
    return atomic_write(path, json.dumps(data, indent=2) + "\n")


def atomic_savez(path: str | os.PathLike[str], **arrays: npt.NDArray[Any]) -> Path:
    """:func:`atomic_write` of ``arrays`` as an uncompressed ``.npz`` file."""
    return atomic_write(path, lambda fh: np.savez(fh, **arrays))


class DirectoryLocked(RuntimeError):
    """Another process holds the lock of a directory (:class:`DirLock`)."""


class DirLock:
    """An OS-level exclusive lock of a directory, held by one process for as long as it writes
    there: ``fcntl.flock`` on ``DIR/.lock``, which holds the holder's PID.

    The kernel drops the lock when the holder exits, however it exits (``kill -9`` included),
    so a stale ``.lock`` file never blocks a later run; the file itself is left in place (an
    unlinked lock file would let two processes lock different files). Acquiring a lock held by
    another process raises :class:`DirectoryLocked` naming the holder's PID. Where ``fcntl`` is
    missing (Windows) the lock is a no-op.
    """

    NAME = ".lock"

    def __init__(self, directory: str | os.PathLike[str], what: str = "directory") -> None:
        self.directory = Path(directory)
        self.what = what
        self._fd: int | None = None

    @property
    def path(self) -> Path:
        return self.directory / self.NAME

    def acquire(self) -> DirLock:
        if self._fd is not None:
            return self
        self.directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows
            self._fd = fd
            return self
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise DirectoryLocked(
                f"{self.directory} is in use: another process (PID {holder}) is writing this "
                f"{self.what} (lock {self.path}); wait for it to finish or stop it"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def memory_limit() -> int:
    """Bytes this process may allocate at most: the smaller of the machine's physical memory
    and the address-space / data-segment limits (``ulimit -v`` / ``-d``), where known."""
    limits: list[int] = []
    try:
        limits.append(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not POSIX
        pass
    try:
        import resource

        for which in (resource.RLIMIT_AS, getattr(resource, "RLIMIT_DATA", resource.RLIMIT_AS)):
            soft = resource.getrlimit(which)[0]
            if soft != resource.RLIM_INFINITY and soft > 0:
                limits.append(int(soft))
    except ImportError:  # pragma: no cover - Windows
        pass
    return min(limits) if limits else 2**63 - 1


def _size(n: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:,.0f} {unit}" if unit == "bytes" else f"{n:,.1f} {unit}"
        n /= 1024
    raise AssertionError  # pragma: no cover


def check_allocation(
    name: str, value: int, needed: int, what: str, max_value: int | None = None
) -> None:
    """Refuse a size before anything is allocated: ``ValueError`` naming ``name`` when
    ``value`` exceeds ``max_value`` (where given) or the ``needed`` bytes (for ``what``) exceed
    :func:`memory_limit`; the message gives the size that would be needed."""
    if max_value is not None and value > max_value:
        raise ValueError(
            f"{name} must be <= {max_value:,}, got {value:,} (it would need about "
            f"{_size(needed)} for {what})"
        )
    limit = memory_limit()
    if needed > limit:
        raise ValueError(
            f"{name}={value:,} needs about {_size(needed)} for {what}, more than the "
            f"{_size(limit)} this process may use (physical memory, ulimit)"
        )
