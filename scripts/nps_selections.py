"""Where NPS's color slots look on ID and OOD chemical states, in a ``cdl reproduce`` grid.

    python scripts/nps_selections.py GRID_DIR [--graph collider] [--states 5000] [--sigma 1000]

For every evaluated seed of ``GRID_DIR/runs/<graph>/nps/seed<k>``, draws ``--states`` states of
that seed's dataset (``GRID_DIR/data/<graph>-seed<k>``; numpy seed 0), and prints, for the color
variables, the share of (state, color) pairs whose chosen contextual parent (the argmax of
:meth:`cdl.models.NPS.selections`) is a position, the action, another color or the color itself,
on the states as they are (ID) and with every position replaced by an ``N(0, sigma^2)`` draw
(OOD, as the prediction protocol does), and the share of color values that do not change in those
transitions (the 1-step accuracy of predicting every color unchanged). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from cdl.data import TransitionDataset
from cdl.models import NPS
from cdl.train import load_run

KINDS = ("position", "action", "other color", "itself")


def shares(model: NPS, obs: torch.Tensor, action: torch.Tensor) -> dict[str, float]:
    """Share of the color slots' parent choices per kind of input."""
    d = obs.shape[1]
    colors = torch.tensor([i for i in range(d) if model.spec[i].is_categorical])
    positions = torch.tensor([i for i in range(d) if not model.spec[i].is_categorical])
    _, parents = model.selections(obs, action)
    chosen = parents[:, colors]
    own = chosen == colors
    position = torch.isin(chosen, positions)
    act = chosen == d
    other = ~(own | position | act)
    return {
        k: float(v.float().mean()) for k, v in zip(KINDS, (position, act, other, own), strict=True)
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("grid", type=Path)
    parser.add_argument("--graph", default="collider")
    parser.add_argument("--states", type=int, default=5000)
    parser.add_argument("--sigma", type=float, default=1000.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| seed | states | " + " | ".join(KINDS) + " | colors unchanged |")
    print("|---|---|" + "---|" * (len(KINDS) + 1))
    for run in sorted((args.grid / "runs" / args.graph / "nps").glob("seed*")):
        if not (run / "result.json").exists():
            continue
        model = load_run(run)
        assert isinstance(model, NPS)
        data = TransitionDataset.load(args.grid / "data" / f"{args.graph}-{run.name}")
        rng = np.random.default_rng(0)
        idx = rng.choice(len(data), min(args.states, len(data)), replace=False)
        obs, action = torch.from_numpy(data.obs[idx]), torch.from_numpy(data.action[idx])
        positions = [i for i in range(obs.shape[1]) if not model.spec[i].is_categorical]
        colors = [i for i in range(obs.shape[1]) if model.spec[i].is_categorical]
        unchanged = float((data.next_obs[idx][:, colors] == data.obs[idx][:, colors]).mean())
        ood = obs.clone()
        draws = rng.normal(0.0, args.sigma, (len(obs), len(positions))).astype(np.float32)
        ood[:, positions] = torch.from_numpy(draws)
        for label, states in (("ID", obs), (f"OOD sigma={args.sigma:g}", ood)):
            cells = shares(model, states, action)
            row = " | ".join(f"{cells[k]:.3f}" for k in KINDS)
            print(f"| {run.name.removeprefix('seed')} | {label} | {row} | {unchanged:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
