"""Downstream task learning (``cdl.tasks``): a small learned-model agent on chemical Match beats
random actions (statistically, on the same episodes) and stays below the true-simulator ceiling;
the reward predictor, the config checks and ``cdl task``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from cdl.spec import ActionSpec, Variable, VariableSpec
from cdl.tasks import RewardPredictor, TaskConfig, learn_task
from cdl.tasks.run_dir import read_config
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
    reference = np.asarray(ev["true_reward"]["episodes"])  # the model, the true reward
    for better, worse in ((agent, rand), (ceiling, agent), (reference, rand)):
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


def test_a_refused_abstraction_leaves_no_run_behind(tmp_path: Path) -> None:
    """A dense model has no graph to abstract with: the refusal names the fix and writes
    nothing, so the corrected command runs in the same directory without --overwrite."""
    from cdl.cli import main

    run = tmp_path / "mlp"
    train(TrainConfig(
        **{**FAST_SETTINGS, "model": {}}, method="mlp", num_objects=3, steps=5,
        num_transitions=500,
        env_kwargs={"episode_length": 4}, out=str(run), progress=False,
    ))  # fmt: skip
    out = tmp_path / "task"
    argv = ["task", "--model", str(run), "--env-steps", "4", "--num-envs", "2"]
    argv += ["--eval-episodes", "2", "--out", str(out), "--no-progress"]
    with pytest.raises(SystemExit, match=r"needs a causal graph.*use abstraction='full'"):
        main(argv)
    assert not (out / "task_config.json").exists()
    assert main([*argv, "--abstraction", "full"]) == 0
    assert (out / "result.json").exists()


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


def test_reward_predictor_activations_follow_table_10() -> None:
    """Reach's predictor is [128, 64] with ReLU then Tanh (Table 10), the others ReLU only; its
    Tanh layer bounds what feeds the output, so the output is bounded by the output layer's
    weights however large the input."""
    from cdl.envs.manipulation.family import TASKS

    spec = VariableSpec([Variable("x", "continuous")], ActionSpec("continuous", 2))
    reach = TASKS["reach"]
    model = RewardPredictor(spec, (0, 0, 0), reach.reward_hidden, reach.reward_activations)
    kinds = [type(m).__name__ for m in model.net]
    assert kinds == ["Linear", "ReLU", "Linear", "Tanh", "Linear"]
    lift = TASKS["lift"]
    plain = RewardPredictor(spec, (0, 0, 0), lift.reward_hidden, lift.reward_activations)
    assert [type(m).__name__ for m in plain.net][1::2] == ["ReLU"] * 3
    out = model.net[-1]
    bound = float(out.weight.detach().abs().sum() + out.bias.detach().abs().sum())
    huge = torch.full((5, 1), 1e6)
    assert model(huge, torch.ones(5, 2), torch.full((5, 3), -1e6)).abs().max() <= bound + 1e-4
    with pytest.raises(ValueError, match=r"activations must name one of \['relu', 'tanh'\]"):
        RewardPredictor(spec, (0,), (8, 8), ("relu", "sigmoid"))
    with pytest.raises(ValueError, match=r"per hidden layer \(2\)"):
        RewardPredictor(spec, (0,), (8, 8), ("relu",))


# ------------------------------------------------------------------ checkpoints and exact resume
class Stop(Exception):
    pass


def stop_at(step: int):
    def callback(s: int, agent, info: dict[str, float]) -> None:
        if s == step:
            raise Stop

    return callback


def small_task(model: Path, out: Path, **kwargs) -> TaskConfig:
    """20 batched steps of 2 envs: episode rounds of 8 steps (checkpoints at 8 and 16) and a
    final checkpoint at 20, mid-round."""
    fields = dict(
        model=str(model), num_envs=2, env_steps=20, eval_episodes=2, curve_every=5,
        checkpoint_every=1, out=str(out), progress=False,
    )  # fmt: skip
    return TaskConfig(**{**fields, **kwargs})


def comparable(run: Path) -> dict:
    """result.json but what differs between two runs of one config: wall time, directory."""
    data = json.loads((run / "result.json").read_text())
    data.pop("learn_time_s")
    data["config"].pop("out")
    return data


@pytest.fixture(scope="module")
def reference(collider3: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("task-reference") / "run"
    learn_task(small_task(collider3, out))
    return out


def test_an_interrupted_task_run_resumes_exactly(
    collider3: Path, reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cdl.tasks.agent as agent_module
    from cdl.cli import main

    expected = comparable(reference)
    weights = (reference / "agent.safetensors").read_bytes()
    assert [p["env_steps"] for p in expected["curve"]] == [10, 20, 30, 40]
    assert expected["run"] == json.loads((reference / "run.json").read_text())
    assert (reference / "checkpoint").read_text() == "step-000000020"
    # Stopped mid-round after the checkpoint of step 8, resumed with the API and with the CLI.
    for name in ("api", "cli"):
        out = tmp_path / name
        with pytest.raises(Stop):
            learn_task(small_task(collider3, out), callback=stop_at(13))
        assert (out / "checkpoint").read_text() == "step-000000008"
        assert not (out / "result.json").exists()
        if name == "api":
            learn_task(small_task(collider3, out), resume=True)
        else:
            assert main(["task", "--resume", str(out), "--no-progress"]) == 0
        assert comparable(out) == expected
        assert (out / "agent.safetensors").read_bytes() == weights
        assert any((out / "tb").iterdir())
    # Stopped before the first checkpoint: resumed from step 0, the same run.
    out = tmp_path / "early"
    with pytest.raises(Stop):
        learn_task(small_task(collider3, out), callback=stop_at(3))
    assert not (out / "checkpoint").exists()
    learn_task(small_task(collider3, out), resume=True)
    assert comparable(out) == expected
    # Failed in the evaluation: the final checkpoint (step 20, mid-round) holds the learned
    # agent, and the resumed run only evaluates it.
    out = tmp_path / "evaluation"

    def fail(*args, **kwargs):
        raise RuntimeError("evaluation failed")

    monkeypatch.setattr(agent_module, "_run_episodes", fail)
    with pytest.raises(RuntimeError, match="evaluation failed"):
        learn_task(small_task(collider3, out))
    monkeypatch.undo()
    assert (out / "checkpoint").read_text() == "step-000000020"
    assert not (out / "result.json").exists()
    learn_task(small_task(collider3, out), resume=True, callback=stop_at(1))  # no steps left
    assert comparable(out) == expected


def test_random_steps_act_uniformly_before_the_agent_plans(
    collider3: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``random_steps`` R of ``env_steps`` T: the agent plans in exactly the last T - R learning
    steps, and a run stopped inside the random steps resumes exactly (the actions are
    ``ActionSpec.sample`` draws from the checkpointed stream; their uniformity is tested in
    test_spec.py)."""
    from cdl.tasks.agent import TaskAgent

    planned: list[int] = []
    act = TaskAgent.act

    def counting(self, obs, goal, *, explore=True):
        if explore:
            planned.append(len(obs))
        return act(self, obs, goal, explore=explore)

    monkeypatch.setattr(TaskAgent, "act", counting)
    reference = learn_task(small_task(collider3, tmp_path / "ref", random_steps=10)).summary
    assert len(planned) == 20 - 10
    monkeypatch.undo()
    assert reference["config"]["random_steps"] == 10
    out = tmp_path / "stopped"
    with pytest.raises(Stop):
        learn_task(small_task(collider3, out, random_steps=10), callback=stop_at(9))
    assert (out / "checkpoint").read_text() == "step-000000008"
    learn_task(small_task(collider3, out, random_steps=10), resume=True)
    assert comparable(out) == comparable(tmp_path / "ref")
    with pytest.raises(ValueError, match=r"random_steps must be an integer in \[0, env_steps"):
        TaskConfig(model="x", env_steps=5, random_steps=6).validate()


def test_a_task_run_directory_holds_one_run(collider3: Path, tmp_path: Path) -> None:
    import shutil

    from cdl._io import DirectoryLocked, DirLock
    from cdl.cli import main

    def one_line(exc: pytest.ExceptionInfo, name: str) -> None:
        assert name in str(exc.value) and "\n" not in str(exc.value), str(exc.value)

    out, other = tmp_path / "run", tmp_path / "other"
    for run, seed in ((out, 0), (other, 1)):
        with pytest.raises(Stop):
            learn_task(small_task(collider3, run, seed=seed), callback=stop_at(9))
    # Another config in the directory, a training run's directory, stray run files.
    with pytest.raises(ValueError, match=r"another config \(seed: 0 there, 1 here\)") as exc:
        learn_task(small_task(collider3, out, seed=1))
    one_line(exc, str(out))
    with pytest.raises(ValueError, match="is a training run directory") as exc:
        learn_task(small_task(collider3, collider3))
    one_line(exc, "train_config.json")
    stray = tmp_path / "stray"
    (stray / "checkpoints").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"belongs to a run without task_config\.json") as exc:
        learn_task(small_task(collider3, stray))
    one_line(exc, "checkpoints")
    # A checkpoint of another run (complete, its manifest intact) is refused by its identity.
    mixed = tmp_path / "mixed"
    shutil.copytree(out, mixed)
    shutil.rmtree(mixed / "checkpoints")
    shutil.copytree(other / "checkpoints", mixed / "checkpoints")
    with pytest.raises(ValueError, match="belongs to another run") as exc:
        learn_task(small_task(collider3, mixed), resume=True)
    one_line(exc, "state.pt")
    # A changed file of the checkpoint, and a run whose model changed since it started.
    changed = tmp_path / "changed"
    shutil.copytree(out, changed)
    weights = changed / "checkpoints" / "step-000000008" / "predictor.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8] + b"\x00" * 8)
    with pytest.raises(ValueError, match="SHA-256 does not match") as exc:
        learn_task(small_task(collider3, changed), resume=True)
    one_line(exc, "predictor.safetensors")
    record = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({**record, "model_weights": "0" * 20}))
    with pytest.raises(ValueError, match="model_weights differ") as exc:
        learn_task(small_task(collider3, out), resume=True)
    one_line(exc, "run.json")
    (out / "run.json").write_text(json.dumps(record))
    # One writer per directory.
    with DirLock(out), pytest.raises(DirectoryLocked, match=f"PID {os.getpid()}"):
        learn_task(small_task(collider3, out), resume=True)
    # The CLI: --resume refuses what the stored run fixes; a run of this config is not redone
    # silently; --resume and --overwrite exclude each other.
    with pytest.raises(SystemExit, match=r"fixes --num-envs, --seed: only --model, --progress"):
        main(["task", "--resume", str(out), "--seed", "3", "--num-envs", "4"])
    argv = ["task", "--model", str(collider3), "--out", str(out), "--num-envs", "2"]
    argv += ["--env-steps", "20", "--eval-episodes", "2", "--curve-every", "5"]
    argv += ["--checkpoint-every", "1"]
    with pytest.raises(SystemExit, match="already holds a task run of this config"):
        main(argv)
    with pytest.raises(SystemExit, match="give one of them"):
        main(["task", "--resume", str(out), "--overwrite"])
    with pytest.raises(SystemExit, match=r"--resume .*nothing: .* is not a task run"):
        main(["task", "--resume", str(tmp_path / "nothing")])


@pytest.mark.parametrize("reward_input", ["next", "current"])
def test_the_predictor_learns_from_the_state_it_reads(
    collider3: Path, tmp_path: Path, reward_input: str
) -> None:
    # Match's reward counts the colors of the state a step leads to: stored with that state
    # (reward_input="next") each row's reward is its own count of matches; stored with the
    # state the step starts from, the acted-on object's new color is missing from some rows.
    out = tmp_path / reward_input
    config = TaskConfig(
        model=str(collider3), env_steps=16, num_envs=4, eval_episodes=1, out=str(out),
        progress=False, reward_input=reward_input,  # type: ignore[arg-type]
    )  # fmt: skip
    learn_task(config)
    (checkpoint,) = (out / "checkpoints").iterdir()
    state = torch.load(checkpoint / "state.pt", weights_only=True)
    store = state["store"]
    counts = (store["obs"].long() == store["goal"].long()).sum(dim=1).float()
    exact = torch.isclose(counts, store["reward"])
    assert len(exact) == 4 * 16  # two episode rounds of 8 steps, each reset at its start
    assert bool(exact.all()) == (reward_input == "next")
    agent = json.loads((out / "agent.json").read_text())
    assert agent["reward_input"] == reward_input
    # A run directory written before the field existed read the current state.
    from cdl.tasks.run_dir import read_config

    stored = json.loads((out / "task_config.json").read_text())
    del stored["reward_input"]
    (out / "task_config.json").write_text(json.dumps(stored))
    assert read_config(out).reward_input == "current"


def test_each_true_reward_is_the_env_reward_of_the_state_a_step_leads_to() -> None:
    from cdl.envs import families

    checked = 0
    for family in families().values():
        for task in family.tasks.values():
            if task.true_reward is None:
                continue
            env = family.make(4, 0, **task.env_kwargs)
            reads, reward = task.true_reward(env)
            scale = task.reward_scale(env)
            env.reset(seed=3)
            rng = np.random.default_rng(0)
            for _ in range(30):
                goal = env.goal.copy()
                a = env.variables.action
                if a.is_discrete:
                    act = rng.integers(0, a.n, 4)
                else:
                    act = rng.uniform(a.low, a.high, (4, a.n)).astype(np.float32)
                obs, r, *_ = env.step(act)
                x = torch.as_tensor(np.asarray(obs)[:, list(reads)])
                got = reward(x, torch.as_tensor(goal)).numpy()
                np.testing.assert_allclose(got, r * scale, atol=1e-5)
            checked += 1
    # chemical Match, physical goal reaching, the four manipulation tasks on both scenes
    assert checked >= 10


def test_a_task_without_ood_start_states_is_evaluated_in_distribution_only(
    tmp_path: Path,
) -> None:
    run = tmp_path / "phys"
    config = TrainConfig(
        **FAST_SETTINGS, env="physical", steps=20, num_transitions=2000,
        env_kwargs={"episode_length": 5}, out=str(run), progress=False,
    )  # fmt: skip
    train(config)
    # No task named: the family's first (physical: goal reaching), stored by name.
    out = tmp_path / "task"
    task = TaskConfig(
        model=str(run), env_steps=5, num_envs=2, eval_episodes=2, abstraction="full",
        progress=False, out=str(out),
    )  # fmt: skip
    summary = learn_task(task).summary
    assert summary["task"] == "goal" and read_config(out).task == "goal"
    assert set(summary["evaluation"]) == {"id"}
    assert {"agent", "true_reward", "ceiling", "random"} == set(summary["evaluation"]["id"])
