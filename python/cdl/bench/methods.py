"""``cdl bench methods``: update and prediction cost of every method at the paper's sizes on
chemical (10 objects), and the reproduction-grid time those costs imply on this machine."""

from __future__ import annotations

import argparse
import os
from typing import Any

import numpy as np
import torch

from cdl.bench.timing import best_time
from cdl.data import make_env
from cdl.envs import get_family
from cdl.models import METHODS
from cdl.models.predictor import num_parameters
from cdl.reproduce import METHOD_LABELS, METHODS_ORDER

__all__ = ["run"]


def run(args: argparse.Namespace) -> None:
    """``cdl bench methods``: update and prediction cost of every method at the paper's sizes on
    chemical (10 objects), and the grid time those costs imply on this machine."""
    torch.set_num_threads(1)
    spec = make_env("chemical", 1, 0, num_objects=10).variables
    d = len(spec)
    rng = np.random.default_rng(0)
    obs = torch.from_numpy(rng.normal(0, 0.01, (32, 4, d)).astype(np.float32))
    obs[:, :, 0::3] = torch.from_numpy(rng.integers(0, 5, (32, 4, 10)).astype(np.float32))
    actions = torch.from_numpy(rng.integers(0, spec.action.n, (32, 3)))
    family = get_family("chemical")
    steps = args.steps or family.paper_steps or 0
    print(
        f"chemical, 10 objects, batch 32, H = 3, one thread; grid = 3 graphs x 3 seeds, "
        f"{steps:,} updates, 5K x 5 x 5 prediction steps per run"
    )
    print(
        f"{'method':>10} {'params':>9} {'ms/update':>10} {'ms/1K pred':>11} {'grid h (1 core)':>16}"
    )
    total = 0.0
    for name in METHODS_ORDER:
        cls = METHODS[name]
        model = cls(spec, cls.Config.for_env("chemical", "collider"))
        opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)  # as cdl.train

        def update(model: Any = model, opt: Any = opt) -> None:
            model.update(obs, actions, 1, opt)

        model.train()
        t_update = best_time(update, repeats=3)
        model.eval()
        batch = obs[:, 0].repeat(4, 1)[:100]
        act = actions[:, 0].repeat(4)[:100]

        def predict(model: Any = model, x: Any = batch, a: Any = act) -> None:
            with torch.no_grad():
                model.predict(x, a)

        t_pred = best_time(predict, repeats=3) * 10  # per 1000 predictions
        run_s = steps * t_update + 5000 * 5 * 5 * t_pred / 1000
        total += 9 * run_s
        print(
            f"{METHOD_LABELS[name]:>10} {num_parameters(model):>9,} {1e3 * t_update:>10.1f} "
            f"{1e3 * t_pred:>11.1f} {9 * run_s / 3600:>16.1f}"
        )
    cores = os.cpu_count() or 1
    print(
        f"full chemical grid: {total / 3600:.0f} core-hours, ~{total / 3600 / cores:.0f} h on "
        f"{cores} cores (load average now {os.getloadavg()[0]:.1f})"
    )
