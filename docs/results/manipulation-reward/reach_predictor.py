"""How well a Reach reward predictor of Table 10's shape ranks one planning step's candidates.

    python docs/results/manipulation-reward/reach_predictor.py DATA SIZES UPDATES

DATA is a `cdl collect manipulation` dataset (uniform skills); SIZES and UPDATES are
comma-separated, e.g. `4000,56000 4000,32000,64000,128000`. For each size N, a
`cdl.tasks.RewardPredictor` ([128, 64], ReLU then Tanh, L1 loss, Adam 3e-4, batch 32) learns
Reach's reward 1 - tanh(10 L1(eef, goal)) of the first N next states with goals drawn as the task
draws them. After each number of updates it ranks 32 candidates per held-out state (the last
2,000 transitions, the end-effector moved by up to 5 cm per axis, as one action can): the
planning efficiency is (true reward of its pick - candidate mean) / (best - candidate mean),
1 for the true reward's ranking and 0 for a random pick, over the held-out states where the
candidates' rewards differ by more than 1e-4.
"""

import sys
import time
from pathlib import Path

import numpy as np
import torch

from cdl.envs.manipulation.family import TASKS
from cdl.envs.manipulation.layout import variables
from cdl.envs.manipulation.skills import POINT_HIGH, POINT_LOW
from cdl.envs.manipulation.tasks import torch_reward
from cdl.tasks import RewardPredictor

HELD_OUT, CANDIDATES, REACH = 2000, 32, 0.05


def main(data: str, sizes: list[int], updates: list[int]) -> None:
    torch.set_num_threads(1)
    files = sorted(Path(data).glob("chunk-*.npz"))
    states = np.concatenate([np.load(f)["next_obs"] for f in files]).astype(np.float32)
    actions = np.concatenate([np.load(f)["action"] for f in files]).astype(np.float32)
    rng = np.random.default_rng(0)
    obs, act = torch.from_numpy(states[-HELD_OUT:]), torch.from_numpy(actions[-HELD_OUT:])
    goal = torch.from_numpy(rng.uniform(POINT_LOW, POINT_HIGH, (HELD_OUT, 3)).astype(np.float32))
    gen = torch.Generator().manual_seed(1)
    cand = obs[:, None, :].repeat(1, CANDIDATES, 1)
    cand[:, :, :3] += (torch.rand(HELD_OUT, CANDIDATES, 3, generator=gen) - 0.5) * 2 * REACH
    flat = cand.reshape(HELD_OUT * CANDIDATES, -1)
    g = goal.repeat_interleave(CANDIDATES, 0)
    a = act.repeat_interleave(CANDIDATES, 0)
    true = torch_reward("reach", flat[:, :3], g).reshape(HELD_OUT, CANDIDATES)
    best, mean = true.max(1).values, true.mean(1)
    informative = best - mean > 1e-4
    reach = TASKS["reach"]
    for n in sizes:
        if n > len(states) - HELD_OUT:
            raise SystemExit(f"sizes: {n} > the {len(states) - HELD_OUT} training transitions")
        x, u = torch.from_numpy(states[:n]), torch.from_numpy(actions[:n])
        gx = torch.from_numpy(rng.uniform(POINT_LOW, POINT_HIGH, (n, 3)).astype(np.float32))
        y = torch_reward("reach", x[:, :3], gx)
        torch.manual_seed(0)
        model = RewardPredictor(
            variables(), (0, 0, 0), reach.reward_hidden, reach.reward_activations
        )
        opt = torch.optim.Adam(model.parameters(), lr=3e-4)
        done, start = 0, time.perf_counter()
        for target in updates:
            while done < target:
                rows = torch.randint(0, n, (32,))
                loss = model.loss(x[rows], u[rows], gx[rows], y[rows])
                opt.zero_grad()
                loss.backward()
                opt.step()
                done += 1
            with torch.no_grad():
                pred = model(flat, a, g).reshape(HELD_OUT, CANDIDATES)
            pick = true.gather(1, pred.argmax(1, keepdim=True))[:, 0]
            eff = ((pick - mean) / (best - mean))[informative].mean()
            print(
                f"N={n} updates={target}: planning efficiency {float(eff):.3f} "
                f"({float(informative.float().mean()):.2f} of held-out states informative), "
                f"{time.perf_counter() - start:.0f} s",
                flush=True,
            )


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__.split("\n\n")[1])
    main(
        sys.argv[1],
        [int(s) for s in sys.argv[2].split(",")],
        [int(s) for s in sys.argv[3].split(",")],
    )
