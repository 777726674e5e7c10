"""``cdl bench policies``: the cost of a learned collection policy against uniform collection.

The joint loop (:mod:`cdl.policies.joint`) runs on chemical full10 with each policy in turn, in
the same process, on the same env mechanism and settings: 16 envs, one CDL update per step of
the 16 envs (the authors' release: ``inference_gradient_steps = 1`` with 16 envs; 50 updates per
iteration of 50-step episodes) at the paper's batch of 32, ``--transitions`` transitions
(default 4,000: 5 iterations). It prints each phase's wall time (env steps, the policy's action
sampling, CDL updates, the intrinsic reward, the PPO update), the policy's overhead (the policy,
reward and PPO phases over the run's wall time), and the wall time over uniform collection's
(whose reward, computed there for logging only, is left out of its time).
"""

from __future__ import annotations

import argparse

__all__ = ["run"]

PHASES = ("env", "policy", "cdl", "reward", "ppo")


def run(args: argparse.Namespace) -> None:
    """Print the table of the module docstring."""
    import torch

    from cdl.policies.joint import CollectConfig, collect_jointly
    from cdl.train import TrainConfig

    torch.set_num_threads(1)
    transitions = args.transitions or 4_000
    train = TrainConfig(env="chemical", graph="full", num_objects=10, seed=0, horizon=1)
    times = {}
    for policy in ("uniform", "preddiff", "curiosity"):
        config = CollectConfig(
            train=train,
            policy=policy,
            transitions=transitions,
            num_envs=16,
            updates_per_iteration=50,
            progress=False,
        )
        times[policy] = collect_jointly(config).summary["timing_s"]
    base = sum(times["uniform"][k] for k in PHASES if k != "reward")
    print(f"chemical full10, {transitions:,} transitions, 16 envs, 50 CDL updates per iteration")
    print(
        f"{'policy':>10} " + " ".join(f"{k:>8}" for k in PHASES) + "    total  overhead  vs uniform"
    )
    for policy, t in times.items():
        total = sum(t[k] for k in PHASES) if policy != "uniform" else base
        overhead = (t["policy"] + t["reward"] + t["ppo"]) / total if policy != "uniform" else 0.0
        cells = " ".join(f"{t[k]:8.2f}" for k in PHASES)
        print(f"{policy:>10} {cells} {total:8.2f} {overhead:9.1%} {total / base:10.2f}x")
