"""``cdl bench env NAME``: environment step rates against the authors' release, one function per
environment (:data:`ENV_BENCHES`)."""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cdl.bench.reference import (
    MACHINE,
    RELEASE_CHEMICAL_STEPS_PER_S,
    RELEASE_PHYSICAL_STEPS_PER_S,
)
from cdl.bench.timing import best_times
from cdl.envs.chemical import ChemicalEnv
from cdl.envs.physical import OUTCOMES, PhysicalEnv, ground_truth

__all__ = ["ENV_BENCHES", "chemical", "manipulation", "physical", "run", "tabletop"]


def _print_context() -> None:
    """The Rust thread count and the machine's load before the timings."""
    threads = os.environ.get("RAYON_NUM_THREADS") or str(os.cpu_count())
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"rayon threads: {threads}; load average before: {load}")


def chemical(args: argparse.Namespace) -> None:
    """``cdl bench env chemical``: env steps/s with autoreset on full, chain and collider (N = 10,
    C = 5) for B = 1, 256, 4096 on the ``copy=False`` fast path (uniform random actions drawn
    outside the timing; best of 5 rounds of ``--steps`` batched steps), the ratio to the authors'
    release (and env steps per CPU-second of the process, which a busy machine distorts less);
    then the single-env overheads: ``copy=True`` and ``gymnasium.make``."""
    import gymnasium

    _print_context()
    print(
        f"{'graph':>9} {'B':>5} {'steps/round':>12} {'env-steps/s':>14} {'us/call':>9} "
        f"{'x release':>10} {'per CPU-s':>12}"
    )
    rng = np.random.default_rng(0)
    for graph, reference in RELEASE_CHEMICAL_STEPS_PER_S.items():
        for b in (1, 256, 4096):
            env = ChemicalEnv(num_envs=b, graph=graph, copy=False)
            rounds = args.steps or max(100, 200_000 // b)
            actions = list(rng.integers(0, env.variables.action.n, size=(64, b)))

            def steps(env: ChemicalEnv = env, actions: list[Any] = actions, rounds: int = rounds):
                for t in range(rounds):
                    env.step(actions[t % 64])

            seconds, cpu = best_times(steps)
            rate = rounds * b / seconds
            print(
                f"{graph:>9} {b:>5} {rounds:>12} {rate:>14,.0f} {1e6 * seconds / rounds:>9.2f} "
                f"{rate / reference:>9,.0f}x {rounds * b / cpu:>12,.0f}"
            )
    release = ", ".join(f"{g} {r:,.0f}" for g, r in RELEASE_CHEMICAL_STEPS_PER_S.items())
    print(f"(release: {release} steps/s, its Python env, measured on {MACHINE})")
    rounds = args.steps or 200_000
    actions = list(rng.integers(0, 50, size=(64, 1)))
    copied = ChemicalEnv(num_envs=1, graph="full")
    single = gymnasium.make("cdl/Chemical-v0", graph="full")
    single.reset(seed=0)
    ints = [int(a[0]) for a in actions]

    def run_copy() -> None:
        for t in range(rounds):
            copied.step(actions[t % 64])

    def run_single() -> None:
        for t in range(rounds):
            single.step(ints[t % 64])

    for name, fn in (("B = 1, copy=True", run_copy), ("gymnasium.make (full)", run_single)):
        seconds, _ = best_times(fn)
        print(f"{name:>24}: {1e6 * seconds / rounds:.2f} us/step ({rounds / seconds:,.0f} steps/s)")


def physical(args: argparse.Namespace) -> None:
    """``cdl bench env physical [exhaustive]``: env steps/s with autoreset for B = 1, 256, 4096
    (``copy=False`` fast path, actions of the scripted policy precomputed outside the timing;
    best of 5 rounds of ``--steps`` batched steps) per wall second and per CPU second (all
    threads; on a shared machine the latter shows what the cores deliver), with ratios to the
    release; move outcomes of 100K transitions of each policy; the time of the exact ground truth
    (pruned; ``exhaustive`` also times the full enumeration without pruning)."""
    _print_context()
    print(
        f"{'B':>6} {'steps/round':>12} {'env-steps/s':>14} {'x release':>10} "
        f"{'per CPU-s':>14} {'x release':>10}"
    )
    release = RELEASE_PHYSICAL_STEPS_PER_S
    for b in (1, 256, 4096):
        env = PhysicalEnv(num_envs=b, seed=0, copy=False)
        rounds = args.steps or max(200, 400_000 // b)
        actions = [env.scripted_actions().copy() for _ in range(64)]

        def steps(
            env: PhysicalEnv = env, actions: list[Any] = actions, rounds: int = rounds
        ) -> None:
            for t in range(rounds):
                env.step(actions[t % 64])

        wall, cpu = best_times(steps)
        rate, cpu_rate = rounds * b / wall, rounds * b / cpu
        print(
            f"{b:>6} {rounds:>12} {rate:>14,.0f} {rate / release:>9.0f}x "
            f"{cpu_rate:>14,.0f} {cpu_rate / release:>9.0f}x"
        )
    print(
        f"(release: {RELEASE_PHYSICAL_STEPS_PER_S:,.0f} steps/s, its Python env, "
        f"measured on {MACHINE})"
    )
    print(f"{'policy':>9} " + " ".join(f"{k:>15}" for k in (*OUTCOMES, "blocked (all)")))
    for policy in ("scripted", "uniform"):
        env = PhysicalEnv(num_envs=1000, seed=0, copy=False)
        for _ in range(100):
            env.step(env.policy_actions(policy))
        c = env.move_counts()
        print(
            f"{policy:>9} "
            + " ".join(f"{c.agent[k]:>15,}" for k in OUTCOMES)
            + f" {c.blocked:>15,}"
        )
    for prune in (True, False) if "exhaustive" in args.rest[1:] else (True,):
        start = time.perf_counter()
        truth = ground_truth(method="exact", prune=prune, cache=False)
        elapsed = time.perf_counter() - start
        print(
            f"ground truth 5x5 / 5 objects, exact, prune={prune}: {elapsed:.2f} s "
            f"({truth.transitions:,} tuples; {int(truth.graph.sum())} of {truth.graph.size} edges)"
        )


def manipulation(args: argparse.Namespace) -> None:
    """The robosuite scene beside plain robosuite Lift (:mod:`cdl.bench.manipulation`)."""
    from cdl.bench.manipulation import run as run_manipulation

    run_manipulation(args)


def tabletop(args: argparse.Namespace) -> None:
    """The rapier table-top beside plain robosuite Lift (:mod:`cdl.bench.tabletop`)."""
    from cdl.bench.tabletop import run as run_tabletop

    _print_context()
    run_tabletop(args)


ENV_BENCHES: dict[str, Callable[[argparse.Namespace], None]] = {
    "chemical": chemical,
    "physical": physical,
    "manipulation": manipulation,
    "tabletop": tabletop,
}
"""``cdl bench env NAME``: one benchmark per environment."""


def run(args: argparse.Namespace) -> None:
    if not args.rest or args.rest[0] not in ENV_BENCHES:
        raise SystemExit(f"usage: cdl bench env {{{','.join(sorted(ENV_BENCHES))}}}")
    ENV_BENCHES[args.rest[0]](args)
