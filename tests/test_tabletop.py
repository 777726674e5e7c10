"""The rapier table-top env: gymnasium API, determinism, set_state, copies, tasks, the skills
policy, the ground-truth check and errors (the mechanism's rules are tested in Rust:
crates/cdl-tabletop/tests/mechanism.rs)."""

from __future__ import annotations

import copy
import json
import pickle
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import cdl
from cdl.envs import TableTopEnv, get_family
from cdl.envs.manipulation import tasks
from cdl.envs.manipulation.env import ground_truth_graph as robosuite_graph
from cdl.envs.tabletop import check_ground_truth, ground_truth_graph


def _actions(t: int, b: int) -> np.ndarray:
    return np.random.default_rng(t).uniform(-1, 1, size=(b, 4)).astype(np.float32)


def _rollout(env: TableTopEnv, steps: int = 60) -> np.ndarray:
    out = []
    for t in range(steps):
        obs, *_ = env.step(_actions(t, env.num_envs))
        out.append(obs)
    return np.stack(out)


def test_layout_and_graph_are_the_robosuite_scenes() -> None:
    env = TableTopEnv(2, seed=0)
    assert env.variables.names == cdl.envs.manipulation.variables().names
    assert env.single_action_space.shape == (4,)
    np.testing.assert_array_equal(env.ground_truth_graph(), robosuite_graph())
    np.testing.assert_array_equal(ground_truth_graph(), robosuite_graph())


def test_reset_distribution_matches_the_ranges() -> None:
    env = TableTopEnv(400, seed=3)
    obs, _ = env.reset(seed=3)
    cubes = obs[:, 5:14].reshape(-1, 3, 3)
    assert np.all(np.abs(cubes[..., 0]) <= 0.3) and np.all(np.abs(cubes[..., 1]) <= 0.4)
    gaps = np.linalg.norm(cubes[:, :, None, :2] - cubes[:, None, :, :2], axis=-1)
    assert gaps[:, [0, 0, 1], [1, 2, 2]].min() >= 0.1 - 1e-6
    # Uniform x of the cubes: a chi-square test over 6 bins (fixed seed, alpha = 0.001).
    counts, _ = np.histogram(cubes[..., 0].ravel(), bins=6, range=(-0.3, 0.3))
    chi2 = ((counts - counts.mean()) ** 2 / counts.mean()).sum()
    assert chi2 < 20.5  # chi-square(5) quantile 0.999
    np.testing.assert_allclose(obs[:, 3], 0.020833, atol=1e-6)


def test_same_seed_same_trajectories_whatever_the_threads() -> None:
    a = _rollout(TableTopEnv(70, seed=11, num_threads=1))
    b = _rollout(TableTopEnv(70, seed=11, num_threads=2))
    np.testing.assert_array_equal(a, b)
    c = _rollout(TableTopEnv(70, seed=12, num_threads=2))
    assert not np.array_equal(a, c)


def test_set_state_round_trip_and_exact_copies() -> None:
    env = TableTopEnv(3, seed=1)
    _rollout(env, 20)
    state = env.reset(seed=5)[0] + np.float32(0.01)
    env.set_state(state)
    np.testing.assert_array_equal(env._table.rust.observe(), state)
    for clone in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        np.testing.assert_array_equal(_rollout(clone, 30), _rollout(copy.deepcopy(env), 30))
    twin = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(_rollout(env, 30), _rollout(twin, 30))


def test_far_out_of_distribution_states_are_accepted() -> None:
    env = TableTopEnv(1, seed=0)
    state = env.reset(seed=0)[0]
    state[0, 14:23] = 5.0  # markers far off the table
    env.set_state(state)
    obs, *_ = env.step(np.zeros((1, 4), np.float32))
    assert np.isfinite(obs).all()


def test_gymnasium_make_and_check_env() -> None:
    env = gymnasium.make("cdl/TableTop-v0", seed=0)
    check_env(env.unwrapped, skip_render_check=True)
    vec = gymnasium.make_vec("cdl/TableTop-v0", num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(vec.unwrapped, TableTopEnv) and vec.unwrapped.num_envs == 3


def test_rgb_array_frames() -> None:
    env = TableTopEnv(2, seed=0, render_mode="rgb_array")
    frames = env.render()
    assert frames is not None and len(frames) == 2
    assert frames[0].dtype == np.uint8 and frames[0].ndim == 3 and frames[0].shape[2] == 3


@pytest.mark.parametrize("task", tasks.TASKS)
def test_task_rewards_are_the_manipulation_rewards(task: str) -> None:
    env = TableTopEnv(8, seed=2, task=task, horizon=5)
    env.reset(seed=2)
    for t in range(12):
        goal = env.goal
        obs, reward, *_ = env.step(_actions(t, 8))
        stepped = env.elapsed_steps() != 0
        expected = tasks.reward(task, obs, goal)
        np.testing.assert_allclose(reward[stepped], expected[stepped])


def test_skills_policy_grasps_and_collects_with_cdl_collect() -> None:
    env = TableTopEnv(16, seed=4)
    env.reset(seed=4)
    held = 0
    for _ in range(250):
        obs, *_ = env.step(env.policy_actions("skills"))
        held += int(tasks.mov_grasped(obs).sum())
    assert held > 0, "the uniform skill policy grasps mov at some point"
    data = cdl.data.collect(TableTopEnv(8, seed=0), 2_000, policy="skills", seed=0)
    again = cdl.data.collect(TableTopEnv(8, seed=0), 2_000, policy="skills", seed=0)
    np.testing.assert_array_equal(data.obs, again.obs)
    assert len(data) == 2_000


def test_ground_truth_check_confirms_the_structure() -> None:
    check = check_ground_truth(samples=1_000, seed=0)
    assert check.outside == []
    assert check.confirmed.sum() > 0.9 * check.structural.sum()
    # Markers are seen only on their own rows; the action drives the interacting group.
    assert check.seen[14:, :14].sum() == 0 and check.seen[:5, 23].min() > 100
    one = check_ground_truth(samples=300, seed=1, num_threads=1)
    np.testing.assert_array_equal(one.seen, check_ground_truth(300, 1, num_threads=2).seen)


def test_registry_family() -> None:
    family = get_family("tabletop")
    env = family.make(2, 0)
    assert isinstance(env, TableTopEnv)
    assert family.model_defaults("cdl", None)["threshold"] == 0.002


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"horizon": 0}, "horizon"),
        ({"task": "fly"}, "task"),
        ({"seed": -1}, "seed"),
        ({"min_separation": 0.9}, "min_separation"),
        ({"num_threads": 0}, "num_threads"),
    ],
)
def test_bad_arguments_are_one_line_errors(kwargs: dict[str, object], message: str) -> None:
    args = {"num_envs": 1, **kwargs}
    with pytest.raises(ValueError, match=message):
        TableTopEnv(**args)  # type: ignore[arg-type]


def test_bad_actions_and_states_name_the_problem() -> None:
    env = TableTopEnv(2, seed=0)
    bad = np.zeros((2, 4), np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="env 1"):
        env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3), np.float32))
    state = env.reset(seed=0)[0]
    state[0, 6] = np.inf
    with pytest.raises(ValueError, match="mov_y"):
        env.set_state(state)
    with pytest.raises(ValueError, match="policy"):
        env.policy_actions("greedy")
    with pytest.raises(ValueError, match="samples"):
        check_ground_truth(samples=0)


def test_ood_reset_draws_the_markers_far_and_keeps_the_rest() -> None:
    env = TableTopEnv(300, seed=0)
    base, _ = env.reset(seed=9)
    ood, _ = env.reset(seed=9, options={"ood_marker_std": 1.0})
    np.testing.assert_array_equal(ood[:, :14], base[:, :14])
    xy = ood[:, 14:23].reshape(-1, 3, 3)[..., :2].ravel()
    # N(0, 1) draws: the sample variance within a 99.9% chi-square interval (fixed seed).
    n = xy.size
    assert 0.89 < xy.var() < 1.12, f"variance {xy.var():.3f} of {n} draws"
    with pytest.raises(ValueError, match="ood_marker_std"):
        env.reset(options={"ood_marker_std": -1.0})
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"ood_marker_std": 1.0, "reset_mask": np.ones(300, dtype=bool)})
    # The markers stay where they were put: a coordinate outside its range walks unclipped
    # (an ID marker stays clipped to its range).
    start = ood[:, 14:23].reshape(-1, 3, 3)[..., :2]
    for t in range(20):
        obs, *_ = env.step(_actions(t, 300))
    end = obs[:, 14:23].reshape(-1, 3, 3)[..., :2]
    outside = np.abs(start) > np.array([0.35, 0.5]) + 0.2
    assert outside.sum() > 100
    assert (np.abs(end[outside]) > np.array([0.35, 0.5])[np.nonzero(outside)[2]]).all()
    np.testing.assert_allclose(end[outside], start[outside], atol=0.2)
    inside, _ = env.reset(seed=9)
    for t in range(20):
        inside, *_ = env.step(_actions(t, 300))
    xy = inside[:, 14:23].reshape(-1, 3, 3)[..., :2]
    assert (np.abs(xy) <= np.array([0.35, 0.5]) + 1e-6).all()


@pytest.mark.parametrize("task", tasks.TASKS)
def test_scripted_policy_solves_each_task_in_most_episodes(task: str) -> None:
    """The scripted reference of the task evaluation (built from the collection skills):
    over 64 episodes the final step's reward shows the task done (Reach and Push within 2 cm
    in L1, Lift holding mov, Stack with mov resting on unm) in at least 80% of episodes, the
    lower end of the 99.9% Clopper-Pearson interval."""
    from scipy import stats

    env = TableTopEnv(64, seed=0, task=task)
    obs, _ = env.reset(seed=5)
    policy = tasks.ScriptedTaskPolicy(task, 64)
    for _ in range(env.episode_length - 1):
        obs, reward, *_ = env.step(policy.act(obs, env.goal))
    done = {
        "reach": reward > 1 - np.tanh(0.2),
        "push": reward > 1 - np.tanh(0.2),
        "lift": tasks.mov_grasped(obs) & (reward > 0.7),
        "stack": reward == 2.0,
    }[task]
    low = stats.binomtest(int(done.sum()), 64).proportion_ci(0.999, "exact").low
    assert low > 0.8, (task, int(done.sum()))
    with pytest.raises(ValueError, match="state and goal"):
        policy.act(obs[:2], env.goal[:2])
    with pytest.raises(ValueError, match="task"):
        tasks.ScriptedTaskPolicy("pour", 2)
    with pytest.raises(ValueError, match="num_envs"):
        tasks.ScriptedTaskPolicy(task, 0)


def test_tasks_are_registered_with_continuous_goals() -> None:
    from cdl.tasks.reward import RewardPredictor

    family = get_family("tabletop")
    assert set(family.tasks) == set(tasks.TASKS)
    lift = family.tasks["lift"]
    env = family.make(4, 0, **lift.env_kwargs)
    assert env.task == "lift" and lift.goal_classes(env) == (0, 0, 0)
    predictor = RewardPredictor(env.variables, lift.goal_classes(env), lift.reward_hidden)
    obs = torch.as_tensor(env.reset(seed=0)[0])
    goal = torch.as_tensor(env.goal, dtype=torch.float32)
    action = torch.zeros(4, 4)
    assert predictor(obs, action, goal).shape == (4,)
    # A continuous goal entry enters as its value: moving the goal changes the prediction.
    assert not torch.equal(predictor(obs, action, goal), predictor(obs, action, goal + 0.1))


def test_reproduce_grid_on_the_tabletop(tmp_path: Path) -> None:
    from cdl.reproduce import Budget, reproduce

    budget = Budget(steps=10, num_transitions=1_500, seeds=1, num_starts=50, horizon=2)
    path = reproduce("tabletop", tmp_path, budget, methods=("cdl", "mlp"), serial=True)
    text = path.read_text()
    assert "Evaluated runs: 2 of 2." in text and "Table-top (rapier)" in text
    result = json.loads((tmp_path / "runs/tabletop/cdl/seed0/result.json").read_text())
    assert result["env"] == "tabletop" and result["steps"] == 10
    # Scored against the structural graph, with OOD states from the manipulation protocol.
    np.testing.assert_array_equal(np.array(result["ground_truth"]), ground_truth_graph())
    assert "ood" in json.dumps(result["evaluation"]["prediction"]).lower()
    # The second OOD setting (rand out of reach) has its own start states and line.
    rand = result["evaluation"]["prediction"]["settings"]["rand"]
    assert 0 <= rand["num_starts"] <= 50 and "Further OOD setting `rand`" in text


def test_cdl_task_reach_runs_end_to_end_and_the_ceiling_beats_random(tmp_path: Path) -> None:
    """`cdl task` on the table-top: a tiny CDL run (10-step episodes, so task episodes are 10
    steps too), Reach with the Gaussian CEM of Table 10. The true-simulator planner (rapier
    copies) and the scripted policy beat random actions over the same 16 start states and goals
    by more than their 99.9% confidence bound; the learned agent's rewards and figures are
    written."""
    from cdl.tasks import TaskConfig, learn_task
    from cdl.train import FAST_SETTINGS, TrainConfig, train

    run = tmp_path / "run"
    settings = {**FAST_SETTINGS, "model": {"feature_dim": 16, "predictor_hidden": (16,)}}
    train(TrainConfig(
        env="tabletop", **settings, steps=30, num_transitions=2_000, collect_envs=16,
        env_kwargs={"horizon": 10}, out=str(run), progress=False,
    ))  # fmt: skip
    config = TaskConfig(
        model=str(run), task="reach", num_envs=8, env_steps=20, eval_episodes=16,
        curve_every=10, out=str(tmp_path / "task"), progress=False,
    )  # fmt: skip
    summary = learn_task(config).summary
    assert summary["env"] == "tabletop" and summary["task"] == "reach"
    assert [p["env_steps"] for p in summary["curve"]] == [80, 160]
    for cond in ("id", "ood"):
        ev = summary["evaluation"][cond]
        ceiling, rand = (np.asarray(ev[k]["episodes"]) for k in ("ceiling", "random"))
        assert len(ceiling) == len(rand) == 16
        # Reach pays at most 1 per step: a 10-step episode at most 10.
        assert ((ceiling >= 0) & (ceiling <= 10)).all() and ((rand >= 0) & (rand <= 10)).all()
        for reference in ("ceiling", "scripted"):
            ref = np.asarray(ev[reference]["episodes"])
            assert len(ref) == 16 and ((ref >= 0) & (ref <= 10)).all()
            diff = ref - rand
            assert diff.mean() > 3.29 * diff.std(ddof=1) / np.sqrt(len(diff)), (cond, ref, rand)
    for name in ("curve.png", "rewards.png", "agent.safetensors", "result.json"):
        assert (tmp_path / "task" / name).stat().st_size > 100
    env = TableTopEnv(2, seed=0, task="reach")
    env.set_goal([[0.1, 0.2, 0.05], [0.0, 0.0, 0.1]])
    np.testing.assert_array_equal(env.goal, [[0.1, 0.2, 0.05], [0.0, 0.0, 0.1]])
    with pytest.raises(ValueError, match=r"goal must have shape \(2, 3\)"):
        env.set_goal(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="goal must be finite"):
        env.set_goal([[np.nan, 0, 0], [0, 0, 0]])
