"""The robosuite manipulation environment: scene, ground truth, skills, tasks, collection.

Headless (no renderer; MUJOCO_GL=egl). Episodes are short and one scene is shared per module so
that the file stays well under three minutes on a loaded two-core machine.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("robosuite")

from scipy import stats

from cdl import graph
from cdl.data.dataset import TransitionDataset
from cdl.envs.manipulation import (
    Atomic,
    Grasp,
    Lift,
    ManipulationEnv,
    Open,
    Push,
    Reach,
    TableTopScene,
    UniformPolicy,
    collect,
    ground_truth_graph,
    tasks,
    variables,
)
from cdl.envs.manipulation.env import object_slices
from cdl.envs.manipulation.scene import (
    CUBE_HALF_SIZE,
    MARKER_HIGH,
    MARKER_LOW,
    OBJECT_HIGH,
    OBJECT_LOW,
)
from cdl.envs.manipulation.skills import SKILLS

pytestmark = pytest.mark.manipulation

SL = object_slices()


@pytest.fixture(scope="module")
def scene() -> TableTopScene:
    return TableTopScene(seed=0)


def run(scene: TableTopScene, skill: object) -> int:
    """Execute a skill to its end; return the number of atomic actions."""
    n = 0
    while (a := skill.act(scene.state())) is not None:  # type: ignore[attr-defined]
        scene.step_atomic(a.astype(np.float64))
        n += 1
    return n


def fresh(scene: TableTopScene, seed: int) -> np.ndarray:
    scene.seed_scene(seed)
    scene.reset()
    return scene.state()


# --- metadata and ground truth ------------------------------------------------------------


def test_variables_are_23_continuous_and_a_4d_action() -> None:
    spec = variables()
    assert len(spec) == 23
    assert all(v.kind == "continuous" for v in spec)
    assert spec.names[:8] == (
        "eef_x", "eef_y", "eef_z", "gripper_l", "gripper_r", "mov_x", "mov_y", "mov_z",
    )  # fmt: skip
    assert spec.names[-3:] == ("mkr3_x", "mkr3_y", "mkr3_z")
    assert (spec.action.kind, spec.action.n, spec.action.low, spec.action.high) == (
        "continuous", 4, -1.0, 1.0,
    )  # fmt: skip


def test_ground_truth_partition_is_the_object_level_truth() -> None:
    g = ground_truth_graph()
    assert g.shape == (23, 24) and g.dtype == np.bool_
    assert g[np.arange(23), np.arange(23)].all()
    names = variables().names
    part = graph.partition(g)
    by_label = {
        label: {names[i].split("_")[0] for i in idx} for label, idx in part.to_dict().items()
    }
    assert by_label == {
        "controllable": {"eef", "gripper", "mov"},
        "action_relevant": {"unm", "rand"},
        "action_irrelevant": {"mkr1", "mkr2", "mkr3"},
    }
    assert part.controllable.tolist() == list(range(8))
    assert part.action_relevant.tolist() == list(range(8, 14))
    # Non-controllable objects depend on nothing but themselves; only C rows see the action.
    off = g[:, :23] & ~np.eye(23, dtype=bool)
    assert not off[8:].any()
    assert np.flatnonzero(g[:, 23]).tolist() == list(range(8))
    # Markers cause nothing besides themselves.
    assert not off[:, 14:].any()


# --- reset, step, set_state -----------------------------------------------------------------


def test_resets_follow_the_reference_ranges_without_overlap(scene: TableTopScene) -> None:
    states = np.array([fresh(scene, s) for s in range(150)])
    cubes = states[:, 5:14].reshape(-1, 3, 3)
    assert ((cubes[..., :2] >= OBJECT_LOW) & (cubes[..., :2] <= OBJECT_HIGH)).all()
    np.testing.assert_allclose(cubes[..., 2], CUBE_HALF_SIZE, atol=2e-3)
    gaps = np.linalg.norm(cubes[:, :, None, :2] - cubes[:, None, :, :2], axis=-1)
    assert gaps[:, [0, 0, 1], [1, 2, 2]].min() >= scene.min_separation
    markers = states[:, 14:].reshape(-1, 3, 3)
    assert ((markers[..., :2] >= MARKER_LOW) & (markers[..., :2] <= MARKER_HIGH)).all()
    # Uniform placement: each cube coordinate spreads over its range (KS against uniform).
    for k, (lo, hi) in enumerate(zip(OBJECT_LOW, OBJECT_HIGH, strict=True)):
        assert stats.kstest(cubes[:, 0, k], stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    assert np.linalg.norm(states[:, :3] - states[:1, :3], axis=1).max() < 0.1


def test_reset_seed_is_reproducible_and_batched_autoreset_is_next_step() -> None:
    env = ManipulationEnv(2, horizon=3, seed=5)
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    assert a.dtype == np.float32 and a.shape == (2, 23)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], a[1])
    actions = np.tile(np.array([0.5, 0.0, -0.5, 1.0], np.float32), (2, 1))
    flags = []
    prev = a
    for _ in range(3):
        obs, reward, term, trunc, _ = env.step(actions)
        flags.append(trunc.copy())
        assert np.abs(obs[:, 14:] - prev[:, 14:]).max() < 0.1  # a true successor, not a reset
        prev = obs
    assert [f.tolist() for f in flags] == [[False, False], [False, False], [True, True]]
    assert not term.any() and (reward == 0).all()
    obs, reward, term, trunc, _ = env.step(actions)
    assert not trunc.any() and (reward == 0).all()
    again, _ = ManipulationEnv(2, horizon=3, seed=5).reset(seed=11)
    np.testing.assert_array_equal(a, again)
    env.close()


def test_bad_inputs_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="num_envs"):
        ManipulationEnv(0)
    with pytest.raises(ValueError, match="task"):
        ManipulationEnv(1, task="pour")
    with pytest.raises(ValueError, match="horizon"):
        ManipulationEnv(1, horizon=0)
    env = ManipulationEnv(2, horizon=5, seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3), np.float32))
    bad = np.zeros((2, 4), np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="env 1"):
        env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        env.set_state(np.zeros((1, 23)))
    with pytest.raises(ValueError, match="exactly one"):
        Reach()
    with pytest.raises(ValueError, match="obj"):
        Push(3, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="state"):
        tasks.reward("reach", np.zeros((2, 22)), np.zeros((2, 3)))
    env.close()


def test_set_state_places_every_variable_including_ood_markers() -> None:
    env = ManipulationEnv(1, horizon=10, seed=3)
    obs, _ = env.reset(seed=3)
    target = obs.copy()
    target[0, 0:3] = [0.1, -0.1, 0.12]
    target[0, 5:7] += 0.03
    rng = np.random.default_rng(0)
    target[0, 14:] = rng.normal(0.0, 1.0, 9)  # the paper's OOD markers, sigma = 1
    env.set_state(target)
    got = env.scenes[0].state()
    np.testing.assert_allclose(got[0:3], target[0, 0:3], atol=2e-3)
    np.testing.assert_allclose(got[3:], target[0, 3:], atol=1e-5)
    nxt, *_ = env.step(np.zeros((1, 4), np.float32))
    np.testing.assert_allclose(nxt[0, 8:11], target[0, 8:11], atol=1e-6)  # unm stays
    np.testing.assert_allclose(nxt[0, 5:8], target[0, 5:8], atol=5e-3)  # mov rests
    env.close()


# --- empirical causal structure -------------------------------------------------------------


def _walk_displacements(scene: TableTopScene, seed: int, policy: str) -> np.ndarray:
    """[T, 23] per-step state changes under a still or a wild action sequence."""
    rng = np.random.default_rng(seed + 1000)
    states = [fresh(scene, seed)]
    for _ in range(40):
        if policy == "still":
            a = np.zeros(4)
        else:
            a = rng.choice([-1.0, 1.0], size=4)
        scene.step_atomic(a)
        states.append(scene.state())
    return np.diff(np.array(states), axis=0)


def test_markers_and_rand_do_not_respond_to_actions(scene: TableTopScene) -> None:
    still = np.concatenate([_walk_displacements(scene, s, "still") for s in (1, 2)])
    wild = np.concatenate([_walk_displacements(scene, s, "wild") for s in (3, 4)])
    assert np.abs(wild[:, 0:3]).max() > 0.02  # the arm did move a lot
    assert np.abs(still[:, 0:3]).max() < 0.02
    for cols, variance in ((SL["rand"], 4e-6), (slice(14, 23), 1e-4)):
        for data in (still, wild):
            d = data[:, cols].reshape(len(data), -1, 3)[..., :2].ravel()
            d = d[d != 0]  # drop the few steps clipped at a range border
            # chi-square test of the step variance of the random walk
            chi = (d**2).sum() / variance
            assert stats.chi2(len(d)).cdf(chi) > 1e-3 and stats.chi2(len(d)).sf(chi) > 1e-3
        a = still[:, cols].reshape(len(still), -1, 3)[..., :2].ravel()
        b = wild[:, cols].reshape(len(wild), -1, 3)[..., :2].ravel()
        assert stats.ks_2samp(a, b).pvalue > 0.01
        assert stats.mannwhitneyu(np.abs(a), np.abs(b)).pvalue > 0.01
    # Same seed, different actions: the random walks are the same draws.
    np.testing.assert_array_equal(
        _walk_displacements(scene, 7, "still")[:, 11:],
        _walk_displacements(scene, 7, "wild")[:, 11:],
    )


def test_unm_never_moves_and_push_moves_mov(scene: TableTopScene) -> None:
    moved = 0
    for seed in range(3):
        s0 = fresh(scene, seed)
        run(scene, Push(1, np.array([-0.08, 0.0, 0.0]), np.array([0.08, 0.0, 0.0])))
        s1 = scene.state()
        np.testing.assert_array_equal(s1[SL["unm"]], s0[SL["unm"]])
        assert np.linalg.norm(s1[SL["eef"]][:2] - s0[SL["unm"]][:2]) < 0.1  # it pushed into unm
        run(scene, Push(0, np.array([-0.08, 0.0, 0.0]), np.array([0.06, 0.0, 0.0])))
        s2 = scene.state()
        np.testing.assert_array_equal(s2[SL["unm"]], s0[SL["unm"]])
        moved += np.linalg.norm(s2[5:7] - s1[5:7]) > 0.03
    assert moved >= 2


def test_grasp_then_lift_raises_mov_in_most_trials(scene: TableTopScene) -> None:
    trials, lifted = 8, 0
    for seed in range(trials):
        s0 = fresh(scene, 100 + seed)
        n_grasp = run(scene, Grasp(obj=0))
        assert n_grasp <= 50
        mov = scene.state()[5:8]
        n_lift = run(scene, Lift(np.array([mov[0], mov[1], 0.18])))
        assert n_lift <= 50
        s1 = scene.state()
        lifted += s1[7] - s0[7] > 0.05
        assert tasks.mov_grasped(s1[None])[0] == (s1[7] - s0[7] > 0.05)
    assert lifted >= 0.8 * trials


def test_fast_substeps_are_bit_identical_to_robosuite_step() -> None:
    slow, fast = TableTopScene(fast=False), TableTopScene(fast=True)
    for s in (slow, fast):
        fresh(s, 42)
    rng = np.random.default_rng(1)
    script = [Grasp(obj=0), Lift(np.array([0.0, 0.0, 0.15])), Atomic(rng.uniform(-1, 1, 4))]
    steps = 0
    for skill in script:
        while (a := skill.act(slow.state())) is not None:
            slow.step_atomic(a.astype(np.float64))
            fast.step_atomic(a.astype(np.float64))
            steps += 1
            np.testing.assert_array_equal(slow.sim.data.qpos, fast.sim.data.qpos)
            np.testing.assert_array_equal(slow.sim.data.qvel, fast.sim.data.qvel)
    assert steps > 20 and slow.state()[7] > 0.1  # contacts happened: mov was lifted
    slow.close()
    fast.close()


def test_reach_open_and_atomic_skills(scene: TableTopScene) -> None:
    reached = 0
    rng = np.random.default_rng(0)
    for seed in range(4):
        fresh(scene, 200 + seed)
        point = rng.uniform([-0.25, -0.35, 0.05], [0.25, 0.35, 0.2])
        assert run(scene, Reach(target=point)) <= 50
        reached += np.linalg.norm(scene.state()[0:3] - point) < 0.02
    assert reached >= 3
    run(scene, Atomic(np.array([0.0, 0.0, 0.0, 1.0])))
    closed = scene.state()
    assert run(scene, Open()) == 4
    opened = scene.state()
    assert opened[3] - opened[4] > closed[3] - closed[4] + 0.01
    assert run(scene, Atomic(np.zeros(4))) == 1


def test_uniform_policy_is_uniform_over_skills_and_objects() -> None:
    policy = UniformPolicy(np.random.default_rng(0))
    draws = [policy.sample_skill() for _ in range(1200)]
    counts = np.array([sum(d.name == s for d in draws) for s in SKILLS])
    assert stats.chisquare(counts).pvalue > 1e-3
    pushes = [d for d in draws if isinstance(d, Push)]
    assert stats.chisquare(np.bincount([p.obj for p in pushes], minlength=3)).pvalue > 1e-3
    assert all(d.max_steps <= 50 for d in draws)
    assert all(d.max_steps == 4 for d in draws if isinstance(d, Open))


# --- tasks ----------------------------------------------------------------------------------


def _state(eef=(0, 0, 0.2), opening=0.02, mov=(0.1, 0.1, 0.02), unm=(-0.1, 0.1, 0.02)):
    s = np.zeros(23)
    s[0:3], s[3], s[4], s[5:8], s[8:11] = eef, opening / 2, -opening / 2, mov, unm
    return s[None]


def test_task_rewards_follow_appendix_d4() -> None:
    g = np.array([[0.0, 0.0, 0.2]])
    assert tasks.reward("reach", _state(), g)[0] == pytest.approx(1.0)
    far = tasks.reward("reach", _state(eef=(0.1, 0, 0.2)), g)[0]
    assert far == pytest.approx(1 - np.tanh(1.0))
    approach = tasks.reward("lift", _state(), g)[0]
    assert approach == pytest.approx(0.1 * (1 - 0.38 / 1.2))
    assert tasks.reward("lift", _state(opening=0.0), g)[0] == 0.0  # closed and not holding
    held = _state(eef=(0.1, 0.1, 0.1), opening=0.0, mov=(0.1, 0.1, 0.1))
    assert tasks.reward("lift", held, g)[0] == pytest.approx(0.3 + 0.5 * (1 - 0.3 / 1.2))
    top = np.array([[-0.1, 0.1, 0.06]])
    assert tasks.reward("stack", held, top)[0] == pytest.approx(0.35 + 1 - 0.24 / 1.2)
    stacked = _state(mov=(-0.1, 0.1, 0.06))
    assert tasks.reward("stack", stacked, top)[0] == 2.0
    np.testing.assert_allclose(tasks.sample_goal("stack", stacked, np.random.default_rng()), top)
    rng = np.random.default_rng(0)
    lift_goals = tasks.sample_goal("lift", np.repeat(held, 500, axis=0), rng)
    assert (lift_goals[:, 2] >= 0.1).all() and (lift_goals[:, 2] <= 0.2).all()
    with pytest.raises(ValueError, match="task"):
        tasks.reward("pour", held, g)


def test_env_with_task_returns_rewards_of_its_goal() -> None:
    env = ManipulationEnv(2, horizon=4, task="reach", seed=1)
    env.reset(seed=2)
    obs, reward, *_ = env.step(np.zeros((2, 4), np.float32))
    np.testing.assert_allclose(reward, tasks.reward("reach", obs, env.goal))
    assert (reward > 0).all()
    env.close()


def test_ood_reset_puts_the_markers_out_of_range_and_they_stay_there() -> None:
    """``reset(options={"ood_marker_std": 1})``: the same episode as a plain reset with the
    seed, except the markers' ``x, y``; a coordinate outside its range walks unclipped."""
    env = ManipulationEnv(2, horizon=20, task="lift", seed=4)
    base, _ = env.reset(seed=7)
    goal = env.goal
    ood, _ = env.reset(seed=7, options={"ood_marker_std": 1.0})
    np.testing.assert_array_equal(ood[:, :14], base[:, :14])
    np.testing.assert_array_equal(env.goal, goal)
    start = ood[:, 14:23].reshape(2, 3, 3)
    np.testing.assert_array_equal(start[..., 2], base[:, 14:23].reshape(2, 3, 3)[..., 2])
    assert not np.array_equal(start[..., :2], base[:, 14:23].reshape(2, 3, 3)[..., :2])
    for _ in range(5):
        obs, *_ = env.step(np.zeros((2, 4), np.float32))
    end = obs[:, 14:23].reshape(2, 3, 3)[..., :2]
    outside = (start[..., :2] < MARKER_LOW) | (start[..., :2] > MARKER_HIGH)
    assert outside.any()
    # Five steps of N(0, 1e-4) per axis: within 0.1 of the start, never clipped back.
    np.testing.assert_allclose(end[outside], start[..., :2][outside], atol=0.1)
    assert ((end < MARKER_LOW) | (end > MARKER_HIGH))[outside].all()
    with pytest.raises(ValueError, match="ood_marker_std must be a positive number"):
        env.reset(options={"ood_marker_std": 0.0})
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"ood_marker_std": 1.0, "reset_mask": np.ones(2, dtype=bool)})
    env.close()


@pytest.mark.parametrize(("task", "steps"), [("reach", 40), ("lift", 80), ("stack", 120)])
def test_scripted_policy_does_each_task_on_the_robosuite_scene(task: str, steps: int) -> None:
    """The scripted reference of the task evaluation on the robosuite scene (2 episodes per
    task; the table-top test counts successes over 64): Reach ends within 3 cm (L1) of the
    goal, Lift holds mov near the goal, Stack leaves mov resting on unm."""
    env = ManipulationEnv(2, horizon=steps + 1, task=task, seed=11)
    obs, _ = env.reset(seed=3)
    policy = tasks.ScriptedTaskPolicy(task, 2)
    for _ in range(steps):
        obs, reward, *_ = env.step(policy.act(obs, env.goal))
    if task == "reach":
        assert (reward > 1 - np.tanh(0.3)).all(), reward
    elif task == "lift":
        assert tasks.mov_grasped(obs).all() and (reward > 0.7).all(), reward
    else:
        assert (reward == 2.0).all() and tasks.mov_on_unm(obs).all(), reward
    env.close()


def test_scene_snapshot_restores_in_place_and_refuses_what_it_cannot_copy(
    scene: TableTopScene,
) -> None:
    fresh(scene, 5)
    push = np.array([0.6, -0.3, -0.2, 1.0])
    for _ in range(3):
        scene.step_atomic(push)
    snap = scene.snapshot()

    def steps() -> np.ndarray:
        out = []
        for _ in range(4):
            scene.step_atomic(push)
            out.append(scene.state())
        return np.stack(out)

    first = steps()
    scene.restore(snap)
    np.testing.assert_array_equal(steps(), first)
    with pytest.raises(ValueError, match="integration state has shape"):
        scene.restore({**snap, "integration": snap["integration"][:-1]})
    with pytest.raises(ValueError, match="MjData fields differ"):
        scene.restore({**snap, "derived": {}})
    arm = scene.robots[0].part_controllers["right"]
    arm.interpolator_pos = object()
    try:
        with pytest.raises(TypeError, match="'right' has an interpolator_pos"):
            scene.snapshot()
    finally:
        arm.interpolator_pos = None


def _copy_rollout(env: ManipulationEnv, steps: int) -> list[np.ndarray]:
    """Step ``env`` up for two steps (into the top of the end-effector box, where the
    command is clipped against the end-effector's position), then with the Uniform policy
    (one seeded policy per env, restarted at every episode end); return every output of every
    step, the goals and the elapsed steps."""
    policies = [UniformPolicy(np.random.default_rng(100 + i)) for i in range(env.num_envs)]
    up = np.array([0.0, 0.0, 1.0, 1.0], np.float32)
    obs = env._obs.copy()
    out = []
    for k in range(steps):
        actions = np.stack(
            [
                up if k < 2 else p.act(o.astype(np.float64))
                for p, o in zip(policies, obs, strict=True)
            ]
        )
        obs, reward, terminated, truncated, info = env.step(actions.astype(np.float32))
        assert info == {}
        for policy, done in zip(policies, truncated | terminated, strict=True):
            if done:
                policy.reset()
        out += [obs, reward, terminated, truncated, env.goal, env._scene_core.t.copy()]
    return out


def test_copies_and_pickles_step_exactly_like_the_original() -> None:
    """A deep copy and an unpickled copy, taken while the gripper lifts ``mov`` near the top of
    the end-effector box (contacts, a moved OSC goal, a clipped next command in play),
    continue bit for bit like the original through an autoreset (new placements, goals and
    random walks from the copied streams), and stepping a copy leaves the original alone."""
    import copy
    import pickle

    env = ManipulationEnv(2, horizon=50, task="lift", seed=1)
    env.reset(seed=2)
    grasps = [Grasp(obj=0), Grasp(obj=0)]
    up = np.array([0.0, 0.0, 1.0, 1.0], np.float32)
    obs = env._obs.copy()
    for _ in range(40):  # grasp mov in both envs, then lift it to z > 0.16
        actions = [g.act(o.astype(np.float64)) for g, o in zip(grasps, obs, strict=True)]
        obs, *_ = env.step(np.stack([up if a is None else a for a in actions]))
        if all(a is None for a in actions) and obs[:, 2].min() > 0.16:
            break
    assert obs[:, 2].min() > 0.16 and (obs[:, 7] > CUBE_HALF_SIZE + 0.01).any()  # mov held
    clone = copy.deepcopy(env)
    twin = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(clone.goal, env.goal)
    copied = _copy_rollout(clone, 60)
    unpickled = _copy_rollout(twin, 60)
    original = _copy_rollout(env, 60)
    assert sum(int(t.sum()) for t in original[3::6]) == 2  # each env truncates and resets once
    for a, b, c in zip(original, copied, unpickled, strict=True):
        np.testing.assert_array_equal(b, a)
        np.testing.assert_array_equal(c, a)
    for e in (env, clone, twin):
        e.close()


# --- collection -----------------------------------------------------------------------------


def _read(out: os.PathLike[str]) -> dict[str, np.ndarray]:
    files = sorted(p for p in os.listdir(out) if p.startswith("chunk-"))
    parts = [dict(np.load(os.path.join(out, f))) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_collect_refuses_a_second_writer(tmp_path) -> None:
    from cdl._io import DirectoryLocked, DirLock

    out = tmp_path / "data"
    with DirLock(out, "dataset"), pytest.raises(DirectoryLocked, match=r"in use.*PID"):
        collect(out, 10, workers=1, horizon=5, progress=False)
    assert not (out / "spec.json").exists()  # refused before anything was written


def test_collect_writes_the_dataset_format_and_resumes(tmp_path) -> None:
    out = tmp_path / "data"
    result = collect(out, 50, workers=1, episodes_per_chunk=1, horizon=20, progress=False)
    assert (result.transitions, result.chunks, result.collected_chunks) == (50, 3, 3)
    spec = json.loads((out / "spec.json").read_text())
    assert spec["env"] == "manipulation" and spec["env_kwargs"]["horizon"] == 20
    assert spec["complete"] is True
    assert spec["chunks"] == [
        {"file": f"chunk-00000{k}.npz", "rows": rows} for k, rows in enumerate((20, 20, 10))
    ]
    assert spec["variables"] == variables().to_dict()
    data = _read(out)
    assert data["obs"].dtype == np.float32 and data["obs"].shape == (50, 23)
    assert data["action"].dtype == np.float32 and data["action"].shape == (50, 4)
    assert data["next_obs"].shape == (50, 23) and data["episode"].dtype == np.int64
    assert data["episode"].tolist() == [0] * 20 + [1] * 20 + [2] * 10
    same = data["episode"][1:] == data["episode"][:-1]
    np.testing.assert_array_equal(data["next_obs"][:-1][same], data["obs"][1:][same])
    assert (np.abs(data["action"]) <= 1).all()
    np.testing.assert_array_equal(data["next_obs"][:, 8:11], data["obs"][:, 8:11])  # unm
    loaded = TransitionDataset.load(out)  # the training pipeline's reader
    assert loaded.spec == variables() and len(loaded) == 50 and loaded.env == "manipulation"
    np.testing.assert_array_equal(loaded.next_obs, data["next_obs"])
    first = (out / "chunk-000001.npz").read_bytes()
    (out / "chunk-000001.npz").unlink()
    with pytest.raises(ValueError, match=r"misses chunk\(s\) \['chunk-000001.npz'\]"):
        TransitionDataset.load(out)  # the manifest names what is missing
    again = collect(out, 50, workers=1, episodes_per_chunk=1, horizon=20, progress=False)
    assert again.collected_chunks == 1
    np.testing.assert_array_equal(
        dict(np.load(out / "chunk-000001.npz"))["obs"], data["obs"][20:40]
    )
    assert len(first) > 0
    # A larger collection of the same seed extends the dataset: its first transitions are the
    # smaller one's (the short last chunk is collected again, whole).
    grown = collect(out, 70, workers=1, episodes_per_chunk=1, horizon=20, progress=False)
    assert (grown.chunks, grown.collected_chunks, grown.collected_rows) == (4, 2, 30)
    longer = _read(out)
    for key in data:
        np.testing.assert_array_equal(longer[key][:50], data[key])
    assert longer["episode"].tolist()[40:] == [2] * 20 + [3] * 10
    with pytest.raises(ValueError, match="other settings"):
        collect(out, 50, workers=1, episodes_per_chunk=1, horizon=20, seed=1, progress=False)
    with pytest.raises(ValueError, match="workers"):
        collect(out, 50, workers=0)


def test_parallel_collection_does_not_depend_on_the_worker_count(tmp_path) -> None:
    kwargs = {"episodes_per_chunk": 1, "horizon": 8, "seed": 4, "progress": False}
    collect(tmp_path / "one", 16, workers=1, **kwargs)
    collect(tmp_path / "two", 16, workers=2, **kwargs)
    one, two = _read(tmp_path / "one"), _read(tmp_path / "two")
    for key in one:
        np.testing.assert_array_equal(one[key], two[key])


def test_cli_collect_and_gymnasium_registration(tmp_path, capsys) -> None:
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    from cdl import cli

    out = tmp_path / "cli"
    argv = ["collect", "manipulation", "--transitions", "12", "--workers", "1"]
    argv += ["--out", str(out), "--horizon", "6", "--no-progress"]
    assert cli.main(argv) == 0
    assert "12 transitions" in capsys.readouterr().out
    assert _read(out)["obs"].shape == (12, 23)
    import cdl.envs

    env = gymnasium.make("cdl/Manipulation-v0", horizon=5)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.variables == variables()
    assert cdl.envs.ManipulationEnv is ManipulationEnv
    env.close()


def test_cdl_trains_on_a_collected_manipulation_dataset(tmp_path) -> None:
    from cdl.train import TrainConfig, train_dynamics

    collect(tmp_path / "data", 120, workers=1, episodes_per_chunk=2, horizon=20, progress=False)
    config = TrainConfig(
        env="manipulation",
        data=str(tmp_path / "data"),
        steps=5,
        batch_size=8,
        eval_every=2,
        eval_batch=8,
        out=str(tmp_path / "run"),
        progress=False,
        model={"feature_dim": 8, "predictor_hidden": [8]},
    )
    model = train_dynamics(config)
    assert model.spec == variables()
    assert model.causal_graph().shape == (23, 24)
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["ground_truth"] == ground_truth_graph().tolist()
    assert set(result["metrics"]) >= {"accuracy", "precision", "recall", "f1"}
    with pytest.raises(ValueError, match="cdl collect manipulation"):
        TrainConfig(env="manipulation").validate()


def test_cdl_finds_the_action_edges_and_no_marker_edge_on_a_reduced_scene(tmp_path) -> None:
    """A short CDL run on 600 robosuite transitions must get the scene's structure right.

    The reduced scene keeps the robot (``eef_x/y/z``, ``gripper_l/r``) and the markers' ``x, y``
    (``mkr1..3``), 11 variables with the 4-d action, through the own-data path (``env="data"``):
    half the variables, so 300 updates of a small network take seconds. The markers' ``z``
    never changes in the data (nor do ``unm_*``, ``rand_z`` and, in these short episodes,
    ``mov_*``: they would be ``model.static_targets``), so their rows would carry no edge by
    that rule alone; the markers' ``x, y`` move every step and their rows have to be learned.
    Episodes of 10 steps (60 of them) vary the markers between episodes: with 25-step episodes
    a marker identifies its episode, and the short run learned spurious marker -> robot edges
    from that. The heads are the manipulation family's (residual, std in [0.001, 0.01] of the
    table-frame units), not own data's relative std.

    The threshold is 0.15, not the paper's 0.002 (meant for full-length runs): after 300
    updates the CMI of a non-edge is noisy. Offline (collection seeds 11-13, training seeds 0-1) the
    action -> eef CMIs were 0.29 to 1.35 and the largest CMI of a marker to a robot variable
    or of a robot variable to a marker 0.08; with the action column shuffled the action's
    CMIs fell to 0.008 or less, below the threshold, so this test fails for a learner that
    does not use the action.
    """
    from cdl.train import TrainConfig, train_dynamics

    keep = ["eef_x", "eef_y", "eef_z", "gripper_l", "gripper_r"]
    keep += [f"mkr{k}_{c}" for k in (1, 2, 3) for c in "xy"]
    collect(tmp_path / "data", 600, workers=1, seed=11, horizon=10, progress=False)
    data = TransitionDataset.load(tmp_path / "data")
    static = np.all(data.obs == data.next_obs, axis=0)
    names = variables().names
    static_names = {names[i] for i in np.flatnonzero(static)}
    assert {"mkr1_z", "mkr2_z", "mkr3_z", "unm_x", "unm_y", "unm_z"} <= static_names
    assert not static_names & set(keep)
    cols = [names.index(n) for n in keep]
    np.savez(
        tmp_path / "reduced.npz",
        obs=data.obs[:, cols],
        action=data.action,
        next_obs=data.next_obs[:, cols],
        episode=data.episode,
    )
    description = {"state": keep, "action": {"kind": "continuous", "n": 4, "low": -1, "high": 1}}
    (tmp_path / "reduced.json").write_text(json.dumps(description))
    config = TrainConfig(
        env="data",
        data=str(tmp_path / "reduced.npz"),
        variables=str(tmp_path / "reduced.json"),
        heldout_fraction=0.2,
        steps=300,
        batch_size=64,
        lr=3e-3,
        eval_every=2,
        eval_batch=64,
        seed=0,
        progress=False,
        model={
            "feature_dim": 32,
            "predictor_hidden": [32],
            "ema_discount": 0.9,
            "std_relative": False,
            "std_range": [0.001, 0.01],
            "threshold": 0.15,
        },
    )
    model = train_dynamics(config)
    assert not model.static_targets.any()
    cmi, g = model.cmi(), model.causal_graph()
    action, robot, markers = len(keep), range(5), range(5, 11)
    shown = np.array2string(cmi, precision=3, suppress_small=True, max_line_width=200)
    assert g[:3, action].all(), f"action -> eef not found; CMI:\n{shown}"
    assert not g[np.ix_(robot, markers)].any(), f"a marker is a parent of the robot:\n{shown}"
    assert not g[np.ix_(markers, robot)].any(), f"the robot is a parent of a marker:\n{shown}"


def test_physical_limit_times_only_mujocos_step_and_restores_the_module() -> None:
    """``cdl bench env manipulation``'s physical limit: MuJoCo's sub-step rate on the scene's own
    states, the scene's 50 sub-steps per action, physics a fraction of a step; the scene module
    gets its ``mujoco`` back."""
    import mujoco

    from cdl.bench.manipulation import physical_limit
    from cdl.envs.manipulation import scene as scene_module

    rate, substeps, share = physical_limit(actions=10)
    assert substeps == 50 and rate > 0 and 0 < share < 1
    assert scene_module.mujoco is mujoco


def test_reproduce_grid_on_the_robosuite_scene(tmp_path) -> None:
    """`cdl reproduce manipulation` collects with robosuite workers, trains, scores against the
    scene's structural graph and sets the paper's manipulation numbers beside ours."""
    from cdl.reproduce import Budget, reproduce

    quick = Budget.for_env("manipulation", "quick")
    assert (quick.steps, quick.num_transitions) == (400, 20_000)
    paper = Budget.for_env("manipulation", "paper")
    assert (paper.steps, paper.num_transitions) == (1_800_000, 1_800_000)
    assert Budget.for_env("manipulation", "standard").num_transitions == 100_000
    budget = Budget(steps=10, num_transitions=300, seeds=1, num_starts=40, horizon=2)
    path = reproduce("manipulation", tmp_path, budget, methods=("cdl", "reg"), serial=True)
    text = path.read_text()
    assert "Evaluated runs: 2 of 2." in text
    # The paper's CDL row (no spread given) and Reg's accuracy.
    assert "90.2" in text and "84.4" in text and "0.754" in text
    result = json.loads((tmp_path / "runs/manipulation/cdl/seed0/result.json").read_text())
    assert result["env"] == "manipulation" and result["num_transitions"] == 300
    np.testing.assert_array_equal(np.array(result["ground_truth"]), ground_truth_graph())
    data = TransitionDataset.load(tmp_path / "data/manipulation-seed0")
    assert len(data) == 300
