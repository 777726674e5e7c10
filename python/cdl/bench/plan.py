"""``cdl bench plan``: the CEM's sampling and update (Rust vs batched torch vs the release's
one-problem-at-a-time torch loop, in the same process) at the paper's sizes, and the
true-simulator planner's candidate-steps per second on chemical full10."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from cdl.bench.timing import best_time
from cdl.envs import ChemicalEnv, get_family
from cdl.plan import CEM, CEMConfig, SimulatorPlanner, TorchCEM
from cdl.spec import ActionSpec

__all__ = ["run"]

SIZES: dict[str, tuple[ActionSpec, CEMConfig]] = {
    "chemical": (
        ActionSpec("discrete", 50),
        CEMConfig(horizon=3, candidates=64, elites=32, iterations=5),
    ),
    "manipulation": (
        ActionSpec("continuous", 4),
        CEMConfig(horizon=1, candidates=128, elites=32, iterations=10),
    ),
}
"""The paper's CEM sizes (Table 10) of the two action kinds."""


class ReleaseStyleCEM:
    """The release's planner loop: one problem at a time in torch, a distribution object per
    step (``torch.distributions``), elites by sorting the summed rewards."""

    def __init__(self, action: ActionSpec, config: CEMConfig) -> None:
        self.action, self.config = action, config

    def plan_one(self, returns: torch.Tensor) -> torch.Tensor:
        c, a = self.config, self.action
        if a.is_discrete:
            probs = torch.full((c.horizon, a.n), 1.0 / a.n)
            for it in range(c.iterations):
                cand = torch.distributions.Categorical(probs=probs).sample((c.candidates,))
                elite = cand[torch.argsort(returns[it], descending=True)[: c.elites]]
                probs = torch.nn.functional.one_hot(elite, a.n).float().mean(dim=0)
            return probs[0].argmax()
        mean, std = torch.zeros(c.horizon, a.n), torch.ones(c.horizon, a.n)
        for it in range(c.iterations):
            cand = torch.distributions.Normal(mean, std).sample((c.candidates,))
            cand = cand.clamp(a.low, a.high)
            elite = cand[torch.argsort(returns[it], descending=True)[: c.elites]]
            mean, std = elite.mean(dim=0), elite.std(dim=0).clamp_min(1e-6)
        return mean[0]


def _cem_rows(b: int, action: ActionSpec, config: CEMConfig) -> list[tuple[str, float]]:
    rng = np.random.default_rng(0)
    returns = rng.standard_normal((config.iterations, b, config.candidates)).astype(np.float32)
    returns_t = torch.from_numpy(returns)
    cem = CEM(action, b, config, seed=0)
    ref = TorchCEM(action, b, config, seed=0)

    def rust() -> None:
        for it in range(config.iterations):
            cem.sample()
            cem.tell(returns[it])
        cem.act()

    def batched_torch() -> None:
        for it in range(config.iterations):
            ref.sample()
            ref.tell(returns_t[it])
        ref.act()

    rows = [("rust CEM", best_time(rust)), ("batched torch CEM", best_time(batched_torch))]
    if b <= 64:
        release = ReleaseStyleCEM(action, config)

        def one_at_a_time() -> None:
            for i in range(b):
                release.plan_one(returns_t[:, i])

        rows.append(("release-style loop", best_time(one_at_a_time, repeats=2)))
    return rows


def run(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    print("CEM sampling + update of one planning step (N rounds of sample / tell, then act),")
    print("returns given; torch on 1 thread; ratios against the rust CEM of the same row")
    print(f"{'sizes':>13} {'B':>5} {'planner':>20} {'ms/step':>9} {'x rust':>8}")
    for name, (action, config) in SIZES.items():
        for b in (1, 64, 1024):
            rows = _cem_rows(b, action, config)
            base = rows[0][1]
            for label, t in rows:
                print(f"{name:>13} {b:>5} {label:>20} {1e3 * t:>9.3f} {t / base:>7.1f}x")
    print("\ntrue-simulator planner, chemical full10 Match, B = 64 problems (Table 10 CEM)")
    env = ChemicalEnv(num_envs=64, num_objects=10, graph="full", seed=0)
    env.reset(seed=0)
    planner = SimulatorPlanner(env, get_family("chemical"), seed=0)
    steps = args.steps or 10
    planner.act()  # warm-up
    before = planner.simulated_steps

    def plan_steps() -> Any:
        for _ in range(steps):
            env.step(planner.act())

    seconds = best_time(plan_steps, repeats=1)
    simulated = (planner.simulated_steps - before) / 2  # warm-up call of best_time included
    print(
        f"{steps} planning steps: {1e3 * seconds / steps:.1f} ms each, "
        f"{simulated / seconds:,.0f} simulated candidate-steps/s"
    )
