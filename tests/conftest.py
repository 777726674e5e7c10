"""Shared pytest fixtures."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
from collections.abc import Callable

import pytest

_FRESH = "CDL_TEST_IN_FRESH_PROCESS"


@pytest.fixture
def fresh_process(request: pytest.FixtureRequest) -> bool:
    """Run the requesting test again in a small, fresh interpreter.

    Returns True inside that interpreter, where the test runs its body; in the outer pytest
    process it runs the test there, fails if it failed, and returns False. For tests that
    ``fork()``: forking the whole suite's process (torch, robosuite, Ray loaded) can fail with
    ENOMEM under the kernel's overcommit heuristic, which says nothing about the code under test.
    """
    if os.environ.get(_FRESH) == "1":
        return True
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", request.node.nodeid],
        cwd=request.config.rootpath,
        env={**os.environ, _FRESH: "1"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return False


def run_in_fork(child: Callable[[], bytes], what: str) -> bytes:
    """``child()`` run in a forked child process; returns the bytes it produced. Fails the
    test (naming ``what``) if the child has sent nothing after 300 s: a hang, not a speed
    limit."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            with os.fdopen(write, "wb") as f:
                f.write(child())
        finally:
            os._exit(0)
    os.close(write)
    ready, _, _ = select.select([read], [], [], 300)
    if not ready:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        pytest.fail(f"the forked child hung {what}")
    with os.fdopen(read, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    return data
