"""``cdl bench env manipulation``: step rate beside plain robosuite Lift, collection scaling.

Imports robosuite (only this benchmark needs it).

1. Steps/s of one env, in interleaved rounds (best round of each, so that a burst of load from
   other processes hits all candidates alike):

   * plain robosuite ``Lift`` with the same robot, gripper and controller (UR5e, Rethink gripper,
     OSC_POSITION, 10 Hz, no renderer, no cameras): the baseline;
   * :class:`~cdl.envs.manipulation.scene.TableTopScene` (``step_atomic`` + ``state``) through
     robosuite's own ``step`` (``fast=False``) and through the lean sub-step path (default,
     bit-identical trajectories);
   * :class:`~cdl.envs.manipulation.ManipulationEnv` (``num_envs=1``, the gymnasium layer).

   All run the same uniformly random actions; resets are not timed.
2. Collection throughput of :func:`~cdl.envs.manipulation.collect` with 1 worker (in this
   process) and 2 worker processes: end to end (spawning, robosuite import, numba compilation
   and file writes included), steady state (once every worker has delivered its first
   episode), and per CPU second of the collecting processes (flat when nothing serialises the
   workers, however loaded the machine is).
3. A control for 2: the total steps/s of 1 and of 2 *independent* processes each stepping its
   own scene, i.e. how much parallelism the machine gives right now.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
from typing import Any

import numpy as np
import robosuite

from cdl.bench.timing import rate
from cdl.envs.manipulation.collect import collect
from cdl.envs.manipulation.env import ManipulationEnv
from cdl.envs.manipulation.scene import TableTopScene, osc_position_config


def make_lift(robot: str = "UR5e") -> object:
    """Plain robosuite Lift with the scene's robot, gripper and controller."""
    return robosuite.make(
        "Lift",
        robots=robot,
        gripper_types="RethinkGripper",
        controller_configs=osc_position_config(robot),
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        control_freq=10,
        horizon=10**9,
        ignore_done=True,
        hard_reset=False,
    )


def _rate(step: object, actions: np.ndarray) -> float:
    def run() -> None:
        for a in actions:
            step(a)  # type: ignore[operator]

    return rate(len(actions), run)[0]


def step_rates(steps: int, rounds: int = 3, seed: int = 0) -> dict[str, float]:
    """Best-of-``rounds`` steps/s of Lift, the scene and the env on the same random actions."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(steps, 4))
    lift = make_lift()
    lift.reset()  # type: ignore[attr-defined]
    scenes = {fast: TableTopScene(seed=seed, fast=fast) for fast in (False, True)}
    for scene in scenes.values():
        scene.reset()
    env = ManipulationEnv(1, horizon=10**9, seed=seed)
    batch = actions.astype(np.float32)[:, None, :]

    def stepper(scene: TableTopScene) -> object:
        def step(a: np.ndarray) -> None:
            scene.step_atomic(a)
            scene.state()

        return step

    candidates = {
        "robosuite Lift": lift.step,  # type: ignore[attr-defined]
        "scene, robosuite step": stepper(scenes[False]),
        "scene, fast": stepper(scenes[True]),
        "ManipulationEnv": env.step,
    }
    best = dict.fromkeys(candidates, 0.0)
    for _ in range(rounds):
        for name, step in candidates.items():
            data = batch if name == "ManipulationEnv" else actions
            best[name] = max(best[name], _rate(step, data))
    return best


def physical_limit(actions: int = 300, seed: int = 0) -> tuple[float, int, float]:
    """``(physics sub-steps/s, sub-steps per action, physics share of a step)`` of the scene.

    The scene steps ``actions`` random actions on its fast path. Every sub-step goes through
    ``mujoco.mj_step1`` / ``mj_step2``, and only those calls are timed. So the first number is
    MuJoCo's own rate on the states the scene visits. Divided by the sub-steps per action, it
    is the most actions/s any collector of this scene could reach on one core."""
    import time

    import mujoco

    from cdl.envs.manipulation import scene as scene_module

    spent = [0.0]

    class _Timed:
        """``mujoco`` with its two step halves timed."""

        def __getattr__(self, name: str) -> Any:
            return getattr(mujoco, name)

        @staticmethod
        def mj_step1(model: Any, data: Any) -> None:
            t = time.perf_counter()
            mujoco.mj_step1(model, data)
            spent[0] += time.perf_counter() - t

        @staticmethod
        def mj_step2(model: Any, data: Any) -> None:
            t = time.perf_counter()
            mujoco.mj_step2(model, data)
            spent[0] += time.perf_counter() - t

    scene = TableTopScene(seed=seed)
    scene.reset()
    moves = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(actions, 4))
    scene_module.mujoco = _Timed()
    try:
        begin = time.perf_counter()
        for a in moves:
            scene.step_atomic(a)
        total = time.perf_counter() - begin
    finally:
        scene_module.mujoco = mujoco
    substeps = int(scene._substeps)
    return actions * substeps / spent[0], substeps, spent[0] / total


def collection_rates(
    transitions: int, workers: tuple[int, ...] = (1, 2)
) -> dict[int, tuple[float, float, float]]:
    """``(end to end, steady state, per CPU second)`` transitions/s of :func:`collect` (a fresh
    directory each) per worker count."""
    rates = {}
    for w in workers:
        with tempfile.TemporaryDirectory() as tmp:
            r = collect(tmp, transitions, w, episodes_per_chunk=1, progress=False)
            per_cpu = r.collected_rows / r.cpu_seconds
            rates[w] = (r.transitions_per_second, r.steady_transitions_per_second, per_cpu)
    return rates


def _independent_steps(steps: int, results: object) -> None:
    scene = TableTopScene(seed=0)
    scene.reset()
    scene.step_atomic(np.zeros(4))
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(steps, 4))
    results.put(_rate(scene.step_atomic, actions))  # type: ignore[attr-defined]


def independent_rates(steps: int, processes: tuple[int, ...] = (1, 2)) -> dict[int, float]:
    """Total steps/s of ``k`` spawned processes stepping their own scenes at the same time."""
    ctx = mp.get_context("spawn")
    totals = {}
    for k in processes:
        results = ctx.Queue()
        procs = [ctx.Process(target=_independent_steps, args=(steps, results)) for _ in range(k)]
        for p in procs:
            p.start()
        totals[k] = sum(results.get() for _ in procs)
        for p in procs:
            p.join()
    return totals


def run(args: argparse.Namespace) -> None:
    steps = int(getattr(args, "steps", None) or 300)
    transitions = int(getattr(args, "transitions", None) or 2000)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    rates = step_rates(steps)
    base = rates["robosuite Lift"]
    print(f"\none env, {steps} random steps per round, best of 3 interleaved rounds")
    print(f"{'':>22} {'steps/s':>9} {'vs Lift':>8}")
    for name, steps_per_s in rates.items():
        print(f"{name:>22} {steps_per_s:>9.1f} {steps_per_s / base:>7.2f}x")
    overhead = 1.0 - rates["ManipulationEnv"] / base
    print(f"ManipulationEnv overhead vs plain Lift: {100 * overhead:+.1f}%")
    print(f"\ncollection, {transitions} transitions (UniformPolicy, horizon 250)")
    print(
        f"{'workers':>8} {'end to end/s':>13} {'ratio':>6} {'steady/s':>9} {'ratio':>6} "
        f"{'per CPU s':>10} {'ratio':>6}"
    )
    col = collection_rates(transitions)
    for w, (total, steady, per_cpu) in col.items():
        print(
            f"{w:>8} {total:>13.1f} {total / col[1][0]:>5.2f}x "
            f"{steady:>9.1f} {steady / col[1][1]:>5.2f}x "
            f"{per_cpu:>10.1f} {per_cpu / col[1][2]:>5.2f}x"
        )
    raw, substeps, share = physical_limit(steps)
    limit = raw / substeps
    print(
        f"physical limit: mujoco's mj_step1 + mj_step2 on the scene's states {raw:,.0f} "
        f"sub-steps/s / {substeps} per action = {limit:.1f} actions/s per core (physics: "
        f"{share:.0%} of a fast-path step)"
    )
    for w, (_, steady, _) in col.items():
        print(
            f"  {w} worker(s), steady state: {steady / (w * limit):.1%} of {w} x the limit "
            f"({w * limit:.1f}/s)"
        )
    ind = independent_rates(2 * steps)
    print(
        "control, independent processes stepping their own scene: "
        + ", ".join(f"{k}: {r:.1f} steps/s ({r / ind[1]:.2f}x)" for k, r in ind.items())
    )
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
