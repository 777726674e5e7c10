"""``cdl bench train``: CDL training updates per second on chemical collider, fused and autograd,
against the authors' release (:mod:`cdl.bench.reference`) and the autograd row of the same run."""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any, Literal

import torch

from cdl.bench.reference import MACHINE, RELEASE_UPDATES_PER_S
from cdl.bench.timing import rate
from cdl.data import SegmentSampler, collect, make_env
from cdl.models import DynamicsModel
from cdl.models.cdl import CDL

__all__ = ["bench_updates", "run"]


_BenchMode = Literal["update", "torch_adam", "pass_only"]


def _updates_per_second(
    model: DynamicsModel,
    opt: torch.optim.Optimizer,
    train_s: SegmentSampler,
    held_s: SegmentSampler,
    batch: int,
    count: int,
    eval_every: int = 10,
    eval_batch: int = 32,
    mode: _BenchMode = "update",
) -> tuple[float, float]:
    """Updates per wall-clock second and per CPU-second (all threads of the process). ``mode``
    ``"update"`` is :meth:`model.update`; ``"torch_adam"`` takes torch's own ``opt.step()``
    instead of its step; ``"pass_only"`` runs the fused pass alone, its gradients returned and
    no step taken (what the Adam step adds to an update, not a training update)."""

    def update(step: int) -> None:
        obs, actions = train_s.sample(batch)
        if mode == "torch_adam":
            opt.zero_grad(set_to_none=True)
            model.loss_backward(obs, actions, step)
            opt.step()
        elif mode == "pass_only":
            assert isinstance(model, CDL)
            model._fused_gradients(obs, actions, step)
        else:
            model.update(obs, actions, step, opt)
        if step % eval_every == 0:
            model.on_eval(*held_s.sample_transitions(eval_batch), step)

    for step in range(5):
        update(step)

    def run() -> None:
        for step in range(count):
            update(step)

    return rate(count, run)


def bench_updates(updates: int = 200, num_objects: int = 10) -> list[dict[str, Any]]:
    """Training updates per second of CDL on chemical collider (``cdl bench train``).

    Each timed update is one segment batch, one Adam step and, every 10th update, the CMI
    evaluation on 32 held-out transitions, as in training (every 5th on 128 for ``--fast``).
    Returns one row per setting. The first row runs the paper's setting with glibc's default
    allocator settings, before :func:`cdl._alloc.keep_freed_memory` is applied for the rest
    (as training applies it), where this process has not applied it already.
    """
    from cdl import _alloc

    torch.set_num_threads(1)
    env = make_env("chemical", 16, 0, num_objects=num_objects, graph="collider")
    data = collect(env, 5000, seed=0)
    train_data, heldout = data.split(0.1)
    paper = "paper: linear extractors, d_f 64, q [64, 32]"
    autograd = "paper sizes, torch autograd (no fused step)"
    torch_adam = "paper sizes, fused step, torch's Adam (1 thread)"
    pass_only = "paper sizes, fused pass only (no Adam step)"
    # (name, model overrides, batch, H, CMI every, CMI batch)
    settings: list[tuple[str, dict[str, Any], int, int, int, int]] = [
        (autograd, {}, 32, 3, 10, 32),
        (paper, {}, 32, 3, 10, 32),
        (torch_adam, {}, 32, 3, 10, 32),
        (pass_only, {}, 32, 3, 10, 32),
        ("paper sizes, release batch 64, H 2", {}, 64, 2, 10, 32),
        ("paper sizes, --fast (CMI on 128 every 5)", {}, 128, 3, 5, 128),
        ("release: [64, 64] extractors", {"extractor_hidden": (64, 64)}, 64, 2, 10, 32),
    ]
    untuned = "paper sizes, autograd, glibc's default malloc"
    if not _alloc.keep_freed_memory_called():
        settings.insert(0, (untuned, {}, 32, 3, 10, 32))
    rows = []
    for name, overrides, batch, horizon, eval_every, eval_batch in settings:
        if name != untuned:
            _alloc.keep_freed_memory()
        torch.manual_seed(0)
        config = dataclasses.replace(CDL.Config.for_env("chemical", "collider"), **overrides)
        model = CDL(env.variables, config)
        model.use_fused_step = name not in (untuned, autograd)
        opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)
        train_s = SegmentSampler(train_data, horizon, seed=1)
        held_s = SegmentSampler(heldout, 1, seed=2)

        slow = overrides or not model.use_fused_step
        count = updates if not slow else max(20, updates // 5)
        modes: dict[str, _BenchMode] = {torch_adam: "torch_adam", pass_only: "pass_only"}
        mode = modes.get(name, "update")
        per_s, per_cpu_s = _updates_per_second(
            model, opt, train_s, held_s, batch, count, eval_every, eval_batch, mode
        )
        rows.append(
            {
                "setting": name,
                "autograd_baseline": name == autograd,
                "batch": batch,
                "horizon": horizon,
                "updates_per_s": per_s,
                "samples_per_s": per_s * batch,
                "vs_release": per_s / RELEASE_UPDATES_PER_S,
                "updates_per_cpu_s": per_cpu_s,
            }
        )
    return rows


def run(args: argparse.Namespace) -> None:
    """Print :func:`bench_updates` with its ratios."""
    load = os.getloadavg()[0]
    print(f"CDL training updates/s on chemical collider10 (--steps updates; load {load:.2f})")
    rows = bench_updates(args.steps or 200)
    width = max(len("setting"), *(len(row["setting"]) for row in rows))
    autograd = next(r["updates_per_s"] for r in rows if r["autograd_baseline"])
    print(
        f"{'setting':<{width}} {'batch':>5} {'H':>2} {'upd/s':>8} {'samples/s':>10} {'vs 3.1':>8} "
        f"{'vs autograd':>11} {'upd/CPU-s':>10}"
    )
    for row in rows:
        same_sizes = row["batch"] == 32 and row["horizon"] == 3
        ratio = f"{row['updates_per_s'] / autograd:>10.2f}x" if same_sizes else f"{'-':>11}"
        print(
            f"{row['setting']:<{width}} {row['batch']:>5} {row['horizon']:>2} "
            f"{row['updates_per_s']:>8.1f} {row['samples_per_s']:>10.0f} "
            f"{row['vs_release']:>7.1f}x {ratio} {row['updates_per_cpu_s']:>10.1f}"
        )
    print(
        f"release baseline: {RELEASE_UPDATES_PER_S} updates/s (batch 64, [64, 64] extractors; "
        f"measured on {MACHINE})"
    )
    print("vs autograd: against the paper-size autograd row of this process (same batch and H)")
    print("fused pass only: gradients returned, no Adam step (not a training update: its gap to")
    print("the paper row is what the Adam step costs)")
