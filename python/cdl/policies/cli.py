"""``cdl collect ENV --policy preddiff|curiosity|uniform``: the joint loop of
:mod:`cdl.policies.joint` into ``--out`` (chemical and physical with every policy; manipulation
with preddiff and curiosity, the skill agent: its uniform collection has its own parallel
collector, :mod:`cdl.envs.manipulation.collect`)."""

from __future__ import annotations

import argparse
from typing import Any

from cdl.policies import POLICIES

__all__ = ["JOINT_ENVS", "add_arguments", "run"]

JOINT_ENVS = ("chemical", "physical")
"""Envs whose ``cdl collect`` runs the joint loop (the rest use their own collectors)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The joint loop's flags of ``cdl collect``."""
    p.add_argument(
        "--policy",
        choices=POLICIES,
        default="uniform",
        help="collection policy: preddiff (Eq. 5) or curiosity, learned with PPO jointly with "
        "CDL, or uniform (default)",
    )
    p.add_argument("--graph", default="full", help="chemical object graph (default full)")
    p.add_argument("--num-objects", type=int, default=10, help="chemical objects (default 10)")
    p.add_argument(
        "--num-envs", type=int, default=16, help="envs, one episode each per iteration (16)"
    )
    p.add_argument(
        "--updates-per-iteration",
        type=int,
        default=100,
        help="CDL updates after each iteration's episodes (default 100)",
    )
    p.add_argument("--tau", type=float, default=1.0, help="PredDiff's tanh scale (default 1)")
    p.add_argument(
        "--normalize-reward",
        action="store_true",
        help="PredDiff: divide the log ratio by twice its running std (the authors' release)",
    )


def run(args: argparse.Namespace) -> int:
    """Run (or resume) the joint loop and print where the dataset is."""
    from cdl.envs import get_family
    from cdl.policies.compare import JOINT_TRAIN
    from cdl.policies.joint import CollectConfig, collect_jointly
    from cdl.train import TrainConfig

    env_fields: dict[str, Any] = {"env": args.env, "seed": args.seed}
    fields = get_family(args.env).config_fields
    env_fields.update({k: getattr(args, k) for k in ("graph", "num_objects") if k in fields})
    if args.env not in JOINT_ENVS:  # the manipulation scene: its episode length
        env_fields["env_kwargs"] = {"horizon": args.horizon}
    train = TrainConfig(**env_fields, horizon=1, model={"ema_discount": 0.95}, **JOINT_TRAIN)
    config = CollectConfig(
        train=train,
        policy=args.policy,
        transitions=args.transitions,
        num_envs=args.num_envs,
        updates_per_iteration=args.updates_per_iteration,
        tau=args.tau,
        normalize=args.normalize_reward,
        progress=not args.no_progress,
    )
    result = collect_jointly(config, args.out)
    metrics = result.summary["metrics"]
    print(
        f"{result.summary['transitions']} transitions ({args.policy}) at {args.out}/data; "
        f"jointly trained graph F1 {metrics.get('f1', float('nan')):.3f}"
    )
    return 0
