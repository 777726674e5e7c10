"""Downstream task learning (``cdl.tasks``): a small learned-model agent on chemical Match beats
random actions (statistically, on the same episodes) and stays below the true-simulator ceiling;
the reward predictor, the config checks and ``cdl task``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cdl.spec import ActionSpec, Variable, VariableSpec
from cdl.tasks import RewardPredictor, TaskConfig, learn_task
from cdl.train import FAST_SETTINGS, TrainConfig, train


@pytest.fixture(scope="module")
def collider3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("task") / "run"
    config = TrainConfig(
        **FAST_SETTINGS, num_objects=3, steps=800, num_transitions=8000,
        env_kwargs={"episode_length": 8}, out=str(out), progress=False,
    )  # fmt: skip
    train(config)
    return out


def test_a_learned_agent_beats_random_actions_on_match(collider3: Path, tmp_path: Path) -> None:
    # A small budget: more and larger reward-predictor updates, at a higher learning rate,
    # than Table 10's, so that 960 transitions teach it.
    config = TaskConfig(
        model=str(collider3), env_steps=120, num_envs=8, reward_updates=16, batch_size=64,
        lr=1e-3, eval_episodes=32, curve_every=30, out=str(tmp_path / "task"), progress=False,
    )  # fmt: skip
    summary = learn_task(config).summary
    assert summary["kept"] == [0, 3, 6]  # the colors: positions are action-irrelevant
    ev = summary["evaluation"]["id"]
    agent, rand, ceiling = (np.asarray(ev[k]["episodes"]) for k in ("agent", "random", "ceiling"))
    # Paired over the same 32 start states and goals: the mean difference exceeds its 99.9%
    # confidence bound (normal approximation).
    for better, worse in ((agent, rand), (ceiling, agent)):
        diff = better - worse
        assert diff.mean() > 3.29 * diff.std(ddof=1) / np.sqrt(len(diff)), (better, worse)
    assert {"id", "ood"} <= set(summary["evaluation"])
    assert len(summary["curve"]) == 4 and summary["curve"][-1]["env_steps"] == 960
    saved = json.loads((tmp_path / "task" / "result.json").read_text())
    assert (
        saved["evaluation"]["ood"]["agent"]["mean"] == summary["evaluation"]["ood"]["agent"]["mean"]
    )
    assert any((tmp_path / "task" / "tb").iterdir())  # TensorBoard logs of the curve
    for name in ("curve.png", "rewards.png", "agent.safetensors", "agent.json"):
        assert (tmp_path / "task" / name).stat().st_size > 100


def test_task_errors_and_the_cli(collider3: Path, tmp_path: Path, capsys) -> None:
    from cdl.cli import main

    with pytest.raises(ValueError, match="model must name"):
        TaskConfig().validate()
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
        TaskConfig(model="x", num_envs=0).validate()
    with pytest.raises(ValueError, match=r"task must be one of \['match'\]"):
        learn_task(TaskConfig(model=str(collider3), task="lift", progress=False))
    argv = ["task", "--model", str(collider3), "--env-steps", "3", "--num-envs", "2"]
    argv += ["--eval-episodes", "2", "--no-progress"]
    assert main(argv) == 0
    assert "ID episode reward: agent" in capsys.readouterr().out
    with pytest.raises(SystemExit, match=r"cdl task: .* is not a training run"):
        main(["task", "--model", str(tmp_path / "nothing"), "--no-progress"])


def test_reward_predictor_encodes_and_learns_a_known_reward() -> None:
    """R(s, a, g) = 1[a == g]: learned to an L1 loss below 0.05 from 2,000 samples."""
    spec = VariableSpec([Variable("c", "categorical", 3), Variable("x", "continuous")],
                        ActionSpec("discrete", 3))  # fmt: skip
    model = RewardPredictor(spec, (3,), (32, 32))
    gen = torch.Generator().manual_seed(0)
    obs = torch.stack([torch.randint(0, 3, (2000,), generator=gen).float(),
                       torch.randn(2000, generator=gen)], dim=1)  # fmt: skip
    action = torch.randint(0, 3, (2000,), generator=gen)
    goal = torch.randint(0, 3, (2000, 1), generator=gen)
    reward = (action == goal[:, 0]).float()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(300):
        rows = torch.randint(0, 2000, (64,), generator=gen)
        loss = model.loss(obs[rows], action[rows], goal[rows], reward[rows])
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(model.loss(obs, action, goal, reward).detach()) < 0.05
    with pytest.raises(ValueError, match=r"goal must have shape \[4, 1\]"):
        model(obs[:4], action[:4], goal[:4, :0])
