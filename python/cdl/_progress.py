"""Progress of long jobs: a tqdm bar on a terminal, a few plain lines in a log.

:func:`progress` returns a bar with tqdm's interface (``update``, ``set_postfix``, ``close``).
On a terminal it is tqdm's bar. When stderr is not a terminal (a log file, CI) it writes one
plain line at every tenth of the total instead of carriage-return updates. ``TQDM_DISABLE=1``
in the environment, or ``enabled=False``, silences it.
"""

from __future__ import annotations

import os
import sys
from typing import Any

__all__ = ["progress"]


class _Lines:
    """A tqdm-like bar that prints ``desc: n/total (postfix)`` at every tenth of ``total``."""

    def __init__(self, total: int, initial: int, desc: str) -> None:
        self.total, self.n, self.desc = max(1, total), initial, desc
        self.every = max(1, self.total // 10)
        self.postfix = ""

    def set_postfix(self, values: dict[str, Any], refresh: bool = True) -> None:
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())

    def update(self, n: int = 1) -> None:
        before = self.n
        self.n += n
        if self.n // self.every != before // self.every or self.n == self.total:
            extra = f" ({self.postfix})" if self.postfix else ""
            print(f"{self.desc}: {self.n}/{self.total}{extra}", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Nothing to release."""


class _Off(_Lines):
    def update(self, n: int = 1) -> None:
        self.n += n


def progress(total: int, *, initial: int = 0, enabled: bool = True, **tqdm_args: Any) -> Any:
    """A progress bar over ``total`` units (see the module docstring); ``tqdm_args`` (``unit``,
    ``desc``, ...) go to tqdm on a terminal."""
    desc = str(tqdm_args.get("desc") or tqdm_args.get("unit", "progress")).strip()
    off = os.environ.get("TQDM_DISABLE", "").strip().lower() not in ("", "0", "false")
    if not enabled or off:
        return _Off(total, initial, desc)
    if not sys.stderr.isatty():
        return _Lines(total, initial, desc)
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, **tqdm_args)
