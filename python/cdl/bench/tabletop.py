"""``cdl bench env tabletop``: the rapier table-top's step rates beside plain robosuite Lift.

In one process, on the same machine:

* plain robosuite ``Lift`` (UR5e, Rethink gripper, OSC_POSITION; the robosuite scene's robot)
  under uniform random actions: the reference the issue's 1000x target is measured against
  (skipped without the ``manipulation`` extra);
* ``TableTopEnv`` batched (``B`` = 1, 256, 4096, ``copy=False``) under uniform random actions,
  and with the Uniform skill policy (``policy_actions("skills")``, Python, one script per env;
  its time included) at ``B`` = 256;
* one env's step through the Python call (``B = 1``), and ``gymnasium.make``'s single env;
* the interventional ground-truth check: seconds for its default 20,000 base states.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from typing import Any

import numpy as np

from cdl.bench.timing import best_times
from cdl.envs.tabletop import TableTopEnv, check_ground_truth

__all__ = ["run"]


def _lift_rate(steps: int) -> float | None:
    if importlib.util.find_spec("robosuite") is None:
        return None
    from cdl.bench.manipulation import make_lift

    lift: Any = make_lift()
    lift.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, 7))
    dim = lift.action_dim

    def run() -> None:
        for a in actions:
            lift.step(a[:dim])

    seconds, _ = best_times(run, repeats=2)
    return steps / seconds


def _batched_rate(b: int, rounds: int) -> tuple[float, float]:
    env = TableTopEnv(b, seed=0, copy=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, size=(b, 4)).astype(np.float32) for _ in range(32)]

    def run() -> None:
        for t in range(rounds):
            env.step(actions[t % 32])

    seconds, _ = best_times(run)
    return rounds * b / seconds, 1e6 * seconds / rounds


def _skills_rate(b: int, rounds: int) -> float:
    env = TableTopEnv(b, seed=0, copy=False)
    env.reset(seed=0)

    def run() -> None:
        for _ in range(rounds):
            env.step(env.policy_actions("skills"))

    seconds, _ = best_times(run, repeats=2)
    return rounds * b / seconds


def run(args: argparse.Namespace) -> None:
    import gymnasium

    lift_steps = args.steps or 300
    lift = _lift_rate(lift_steps)
    print(f"{'':>34} {'env-steps/s':>12} {'us/call':>9} {'x robosuite Lift':>17}")

    def row(name: str, rate: float, per_call: float | None = None) -> None:
        ratio = f"{rate / lift:,.0f}x" if lift else "-"
        call = f"{per_call:9.2f}" if per_call is not None else f"{'':>9}"
        print(f"{name:>34} {rate:>12,.0f} {call} {ratio:>17}")

    if lift is not None:
        row("robosuite Lift (random actions)", lift, 1e6 / lift)
    for b in (1, 256, 4096):
        rate, per_call = _batched_rate(b, max(50, 200_000 // b))
        row(f"TableTopEnv B = {b} (random)", rate, per_call)
    row("TableTopEnv B = 256 (skills)", _skills_rate(256, 200))
    single = gymnasium.make("cdl/TableTop-v0", seed=0)
    single.reset(seed=0)
    acts = np.random.default_rng(1).uniform(-1, 1, size=(64, 4)).astype(np.float32)

    def run_single() -> None:
        for t in range(20_000):
            single.step(acts[t % 64])

    seconds, _ = best_times(run_single)
    row("gymnasium.make single env", 20_000 / seconds, 1e6 * seconds / 20_000)
    start = time.perf_counter()
    check = check_ground_truth()
    print(
        f"ground-truth check: {check.samples:,} base states x 24 perturbations in "
        f"{time.perf_counter() - start:.1f} s; {int(check.confirmed.sum())} of "
        f"{int(check.structural.sum())} structural edges seen, {len(check.outside)} outside"
    )
