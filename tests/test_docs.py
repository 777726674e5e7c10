"""Docs that run: every Python block of README.md and docs/*.md is executed as written, the
blocks of one page in order in one namespace, in a fresh working directory."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
BLOCK = re.compile(r"^```python\n(.*?)^```", re.MULTILINE | re.DOTALL)


def python_blocks(page: Path) -> list[str]:
    return BLOCK.findall(page.read_text())


def run_page(page: Path, where: Path) -> dict[str, Any]:
    """Execute the Python blocks of ``page`` in ``where``; the namespace they leave. Environment
    families the page registers are unregistered afterwards (other tests register their own)."""
    from cdl.envs import families, unregister_family

    before = set(families())
    scope: dict[str, Any] = {"__name__": f"doc_{page.stem}"}
    here = os.getcwd()
    os.chdir(where)
    try:
        for i, code in enumerate(python_blocks(page)):
            exec(compile(code, f"{page.relative_to(ROOT)} (block {i + 1})", "exec"), scope)
    finally:
        os.chdir(here)
        for name in set(families()) - before:
            unregister_family(name)
    return scope


def test_every_page_is_found() -> None:
    names = {p.name for p in PAGES}
    assert {"README.md", "training.md", "own-data.md", "envs.md"} <= names
    assert all(python_blocks(ROOT / "docs" / n) for n in ("own-data.md", "training.md"))


@pytest.mark.parametrize(
    "page",
    [p for p in PAGES if python_blocks(p) and p.name != "own-data.md"],
    ids=lambda p: p.name,
)
def test_python_blocks_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPLBACKEND", "Agg")
    if page.name == "manipulation.md":
        pytest.importorskip("robosuite")
    run_page(page, tmp_path)


def test_own_data_tutorial_recovers_the_pendulum(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docs/own-data.md as written: the torque drives the velocity, the velocity the angle, the
    two distractors are action-irrelevant."""
    monkeypatch.setenv("MPLBACKEND", "Agg")
    scope = run_page(ROOT / "docs" / "own-data.md", tmp_path)
    s = scope["s"]
    assert s["variables"] == ["theta", "omega", "d1", "d2"]
    graph = s["graph"]
    assert graph[1][4] and graph[0][1] and graph[1][0]  # torque -> omega -> theta, theta -> omega
    assert not graph[0][4]  # the torque reaches theta only through omega
    assert s["partition"] == {
        "controllable": [0, 1],
        "action_relevant": [],
        "action_irrelevant": [2, 3],
    }
    assert (tmp_path / "runs" / "pendulum" / "result.json").exists()
