"""``cdl bench plan``: the CEM's sampling and update (Rust vs batched torch vs the release's
one-problem-at-a-time torch loop, in the same process) at the paper's sizes, a whole planning
step with a CDL model in the abstract and in the full state, and the true-simulator planner's
candidate-steps per second on chemical full10."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from cdl.bench.timing import best_time
from cdl.envs import ChemicalEnv, PhysicalEnv, get_family
from cdl.models import CDL
from cdl.plan import CEM, CEMConfig, SimulatorPlanner, TorchCEM, plan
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


def _model_rows() -> None:
    """A planning step of B = 64 collider10 problems with a paper-size CDL whose graph is the
    ground truth (phi: the 10 colors of 30 variables), full model against abstract model on the
    same candidates; the reward counts the colors on their goals."""
    family = get_family("chemical")
    env = ChemicalEnv(num_envs=64, num_objects=10, graph="collider", seed=0)
    env.reset(seed=0)
    torch.manual_seed(0)
    model = CDL(env.variables, CDL.Config.for_env("chemical", "collider"))
    model.cmi_ema.copy_(torch.from_numpy(env.ground_truth_graph().astype(np.float32)))
    model.eval()
    abstract = model.abstract_model()
    kept = torch.from_numpy(abstract.kept)
    obs = torch.from_numpy(env.observation())
    goal = torch.from_numpy(env.goal)
    colors = torch.arange(0, 30, 3)

    def full_reward(o: torch.Tensor, a: Any, n: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return (n[:, colors] == g).sum(dim=1).float()

    def abstract_reward(o: torch.Tensor, a: Any, n: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return (n == g).sum(dim=1).float()

    config = CEMConfig(**dict(family.planner))
    action = env.variables.action

    def step(m: Any, reward: Any, o: torch.Tensor, unique: bool) -> Any:
        return plan(m, reward, o, goal, CEM(action, 64, config, seed=0), unique=unique)

    rows = [
        ("full model (30 variables)", lambda: step(model, full_reward, obs, False)),
        (
            f"abstract model ({len(kept)} variables)",
            lambda: step(abstract, abstract_reward, obs[:, kept], False),
        ),
        (
            "abstract, each prefix once",
            lambda: step(abstract, abstract_reward, obs[:, kept], True),
        ),
    ]
    print("\nplanning step with a CDL model, collider10, B = 64, Table 10 CEM (torch 1 thread)")
    _time_rows(rows)
    print(f"(target: abstract >= 0.8 x d / |phi| = {0.8 * 30 / len(kept):.1f}x the full model)")

    # Physical goal reaching: L = 1 over 25 discrete actions (5 objects x 5 moves), so the
    # J = 128 candidates of a problem hold at most 25 distinct ones.
    physical = get_family("physical")
    penv = PhysicalEnv(num_envs=64, seed=0)
    penv.reset(seed=0)
    pmodel = CDL(penv.variables, CDL.Config.for_env("physical"))
    pmodel.cmi_ema.copy_(torch.from_numpy(penv.ground_truth_graph().astype(np.float32)))
    pmodel.eval()
    true_reward = physical.tasks["goal"].true_reward
    assert true_reward is not None
    reads, goal_reward = true_reward(penv)
    pobs = torch.from_numpy(penv.observation())
    pgoal = torch.from_numpy(penv.goal)
    pconfig = CEMConfig(**dict(physical.planner))
    paction = penv.variables.action

    def preward(o: torch.Tensor, a: Any, n: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return goal_reward(n[:, list(reads)], g)

    def pstep(unique: bool) -> Any:
        return plan(pmodel, preward, pobs, pgoal, CEM(paction, 64, pconfig, seed=0), unique=unique)

    print(
        f"\nplanning step with a CDL model, physical ({paction.n} actions), B = 64, Table 10 "
        "CEM (L = 1, J = 128, N = 10)"
    )
    every = ("every candidate row", lambda: pstep(False))
    _time_rows([every, ("each distinct one once", lambda: pstep(True))])


def _time_rows(rows: list[tuple[str, Any]]) -> None:
    """Print each row's time per planning step, with its speed-up over the first row."""
    base = None
    for label, fn in rows:
        t = best_time(fn, repeats=3)
        base = base or t
        print(f"{label:>30} {1e3 * t:>9.1f} ms/step {base / t:>6.2f}x  {1 / t:>6.1f} steps/s")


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
    _model_rows()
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
