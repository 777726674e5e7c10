"""``cdl reproduce tasks`` (cdl.tasks.grid): the task grid over a dynamics grid, its report,
skipping finished runs, the summary statistics and the flags' errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cdl.tasks.grid import TaskBudget, _hypotheses, reproduce_tasks, steps_to_fraction


def test_steps_to_ninety_percent_of_the_final_reward() -> None:
    curve = [
        {"env_steps": 100, "reward_loss": 1.0},  # no finished episode yet
        {"env_steps": 200, "episode_reward": 10.0},
        {"env_steps": 300, "episode_reward": 85.0},
        {"env_steps": 400, "episode_reward": 95.0},
        {"env_steps": 500, "episode_reward": 100.0},
    ]
    assert steps_to_fraction(curve) == 400.0
    assert steps_to_fraction(curve, 0.8) == 300.0
    assert steps_to_fraction(curve[:1]) is None
    falling = [{"env_steps": 10, "episode_reward": 5.0}, {"env_steps": 20, "episode_reward": 4.0}]
    assert steps_to_fraction(falling) == 10.0


def test_the_hypothesis_checks_read_the_numbers() -> None:
    good = {
        "cdl": {"share": 0.93, "ratio": 0.97, "ood": 30.0, "steps90": 400.0, "id": 31.0},
        "mlp": {"share": 0.9, "ratio": 0.5, "ood": 15.0, "steps90": 800.0, "id": 30.0},
        "reg": {"share": 0.5, "ratio": 0.9, "ood": 40.0, "steps90": 100.0, "id": 20.0},
    }
    text = "\n".join(_hypotheses(good, has_ood=True))
    assert "**no**" not in text  # Reg is not dense: its higher OOD reward does not count
    assert "best dense mlp 15.00" in text
    bad = {**good, "cdl": {**good["cdl"], "share": 0.85, "steps90": 900.0, "ood": 10.0}}
    lines = _hypotheses(bad, has_ood=True)
    assert sum("**no**" in line for line in lines) == 3
    assert not any("OOD" in line for line in _hypotheses(good, has_ood=False))


@pytest.mark.parametrize(
    ("field", "value"),
    [("rounds", 0), ("num_envs", 0), ("eval_episodes", -1), ("lr", float("nan"))],
)
def test_a_bad_task_budget_names_its_field(field: str, value: float) -> None:
    budget = TaskBudget("x", rounds=1, num_envs=2, reward_updates=1)
    setattr(budget, field, value)
    with pytest.raises(ValueError, match=field):
        budget.validate()


def test_the_task_flags_belong_to_the_task_grid_only() -> None:
    cmd = [sys.executable, "-m", "cdl.cli", "reproduce", "chemical", "--task-rounds", "2"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "--task-rounds applies to `cdl reproduce tasks` only" in done.stderr
    assert "Traceback" not in done.stderr
    cmd = [sys.executable, "-m", "cdl.cli", "reproduce", "tasks", "--task-rounds", "0", "--serial"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--task-rounds must be >= 1, got 0" in done.stderr
    assert "Traceback" not in done.stderr


def test_the_task_grid_learns_reports_and_skips_finished_runs(tmp_path: Path) -> None:
    budget = TaskBudget("test", rounds=1, num_envs=2, reward_updates=2, eval_episodes=2)
    kwargs = {
        "families": ("chemical",),
        "methods": ("cdl", "mlp"),
        "graphs": ("collider",),
        "steps": 100,
        "seeds": 1,
        "num_transitions": 2_000,
        "num_starts": 50,
        "num_objects": 3,
        "env_kwargs": {"episode_length": 10},
        "serial": True,
    }
    report = reproduce_tasks(tmp_path, "quick", budget, **kwargs)  # type: ignore[arg-type]
    tasks = tmp_path / "chemical" / "tasks" / "collider"
    results = {
        m: json.loads((tasks / m / "seed0" / "result.json").read_text()) for m in kwargs["methods"]
    }  # type: ignore[attr-defined]
    # CDL plans in its learned abstraction, the dense model in the full state of 9 variables.
    assert results["cdl"]["config"]["abstraction"] == "learned"
    assert results["mlp"]["config"]["abstraction"] == "full"
    assert len(results["mlp"]["kept"]) == 9
    for r in results.values():
        assert r["config"]["env_steps"] == 10  # one round of the env's 10-step episodes
        assert len(r["evaluation"]["id"]["agent"]["episodes"]) == 2
        assert {"agent", "true_reward", "ceiling", "random"} <= set(r["evaluation"]["ood"])
    # The dynamics grid's own report sits beside the task report.
    fam = tmp_path / "chemical"
    assert (fam / "report.md").exists() and (fam / "tasks.md").exists()
    text = report.read_text()
    for needle in (
        "| CDL | 1 |", "| Monolithic | 1 |", "true-simulator planner", "Hypotheses",
        "its model with the true reward",
    ):  # fmt: skip
        assert needle in text
    ev = results["cdl"]["evaluation"]["id"]
    share = ev["random"]["mean"] / ev["ceiling"]["mean"]
    assert (
        f"| random actions | | | {ev['random']['mean']:.2f} ± 0.00 | {share:.2f} ± 0.00 |" in text
    )
    pngs = ("tasks-curves-collider.png", "tasks-rewards-collider.png")
    for png in (*pngs, "tasks-true-reward-collider.png"):
        assert (fam / "figures" / png).stat().st_size > 1000
    before = {m: (tasks / m / "seed0" / "result.json").read_bytes() for m in ("cdl", "mlp")}
    # A second call finds every run finished and leaves the results as they are.
    reproduce_tasks(tmp_path, "quick", budget, **kwargs)  # type: ignore[arg-type]
    after = {m: (tasks / m / "seed0" / "result.json").read_bytes() for m in ("cdl", "mlp")}
    assert before == after
    # Another task budget in the same directory is refused, naming the record.
    other = TaskBudget("test", rounds=2, num_envs=2, reward_updates=2, eval_episodes=2)
    with pytest.raises(ValueError, match=r"tasks\.json records a task grid with other settings"):
        reproduce_tasks(tmp_path, "quick", other, **kwargs)  # type: ignore[arg-type]
    # Only the number of seeds may change between invocations (the grid grows by seeds).
    from cdl.reproduce import settings_differ

    record = json.loads((fam / "tasks.json").read_text())
    more = json.loads(json.dumps(record))
    more["dynamics_budget"]["seeds"] = 3
    assert not settings_differ(record, more)
    more["task_budget"]["rounds"] = 2
    assert settings_differ(record, more)


def test_references_count_once_per_seed_and_rising_curves_are_flagged() -> None:
    from cdl.tasks.grid import _one_per_seed, _still_rising

    runs = [{"config": {"seed": s}, "method": m} for m in ("cdl", "mlp") for s in (1, 0)]
    assert [(r["config"]["seed"], r["method"]) for r in _one_per_seed(runs)] == [
        (0, "cdl"),
        (1, "cdl"),
    ]
    flat = [{"env_steps": 1, "episode_reward": 100.0}, {"env_steps": 2, "episode_reward": 104.0}]
    rising = [{"env_steps": 1, "episode_reward": 100.0}, {"env_steps": 2, "episode_reward": 106.0}]
    assert not _still_rising([flat])
    assert _still_rising([flat, rising])
    assert not _still_rising([[{"env_steps": 1, "episode_reward": 5.0}]])
