"""Atomic file writes: the one helper every writer of the package uses.

A file is written under a unique temporary name in its own directory (so concurrent writers
never share a temporary file), flushed, and ``os.replace``-d into place: a reader sees the old
file or the whole new one, never a part, and a crash leaves at most a stray ``.*.tmp`` file.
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

__all__ = ["atomic_json", "atomic_savez", "atomic_write"]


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
