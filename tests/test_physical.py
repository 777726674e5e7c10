"""Tests of the physical (weighted block-pushing) environment and its ground truth."""

from __future__ import annotations

import itertools
import os

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cdl.envs
from cdl.envs import PhysicalEnv
from cdl.envs.physical import OUTCOMES, ground_truth, physical_variables
from conftest import run_in_fork

STAY, MINUS_X, PLUS_Y, PLUS_X, MINUS_Y = range(5)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Keep the on-disk ground-truth cache of these tests out of the user's cache."""
    monkeypatch.setenv("CDL_CACHE_DIR", str(tmp_path / "cache"))


DELTA = {STAY: (0, 0), MINUS_X: (-1, 0), PLUS_Y: (0, 1), PLUS_X: (1, 0), MINUS_Y: (0, -1)}


# --- an independent reference implementation of the rules ------------------------------------


def ref_move(cells, weights, k, direction, width, height):
    """Move object ``k`` of ``cells`` (list of (x, y)) atomically; returns the outcome name."""
    if direction == STAY:
        return "stay"
    dx, dy = DELTA[direction]
    x, y = cells[k][0] + dx, cells[k][1] + dy
    if not (0 <= x < width and 0 <= y < height):
        return "wall"
    if (x, y) not in cells:
        cells[k] = (x, y)
        return "moved"
    other = cells.index((x, y))
    if weights[other] > weights[k]:
        return "blocked_heavier"
    bx, by = x + dx, y + dy
    if not (0 <= bx < width and 0 <= by < height):
        return "blocked_edge"
    if (bx, by) in cells:
        return "blocked_double"
    cells[other] = (bx, by)
    cells[k] = (x, y)
    return "pushed"


def ref_step(cells, weights, action, random_dirs, num_objects, width, height):
    cells = list(cells)
    for r, d in enumerate(random_dirs):
        ref_move(cells, weights, num_objects + r, d, width, height)
    outcome = ref_move(cells, weights, action // 5, action % 5, width, height)
    return cells, outcome


def ref_graph(width, height, n, r):
    """The ground-truth definition, by brute force over all pairs of states."""
    m, d = n + r, 2 * (n + r)
    weights = list(range(m))
    grid = [(x, y) for y in range(height) for x in range(width)]
    states = [s for s in itertools.permutations(grid, m)]
    index = {s: i for i, s in enumerate(states)}
    g = np.zeros((d, d + 1), dtype=bool)
    for s in states:
        flat = [v for c in s for v in c]
        for e in itertools.product(range(5), repeat=r):
            succ = [
                [v for c in ref_step(s, weights, a, e, n, width, height)[0] for v in c]
                for a in range(5 * n)
            ]
            for a in range(1, 5 * n):
                g[:, d] |= np.array(succ[a]) != np.array(succ[0])
            for i in range(d):
                for v in range(width if i % 2 == 0 else height):
                    alt = list(flat)
                    alt[i] = v
                    t = tuple(zip(alt[::2], alt[1::2], strict=True))
                    if v == flat[i] or t not in index:
                        continue
                    for a in range(5 * n):
                        t_succ = ref_step(t, weights, a, e, n, width, height)[0]
                        t_flat = [c for xy in t_succ for c in xy]
                        g[:, i] |= np.array(t_flat) != np.array(succ[a])
    return g


def board(*cells, width=5, height=5, **kwargs):
    """A one-env PhysicalEnv with objects at ``cells`` (object k has weight rank k)."""
    env = PhysicalEnv(num_envs=1, width=width, height=height, num_objects=len(cells), **kwargs)
    env.set_state(np.array([[v for c in cells for v in c]], dtype=np.float32))
    return env


def step_one(env, obj, direction):
    obs, *_ = env.step(np.array([5 * obj + direction]))
    counts = env.move_counts().agent
    return [tuple(int(v) for v in obs[0, 2 * k : 2 * k + 2]) for k in range(obs.shape[1] // 2)], {
        k: c for k, c in counts.items() if c
    }


# --- rules on hand-made boards ----------------------------------------------------------------


def test_heavier_pushes_lighter():
    env = board((2, 2), (1, 2))
    cells, counts = step_one(env, 1, PLUS_X)
    assert cells == [(3, 2), (2, 2)]
    assert counts == {"pushed": 1}


def test_lighter_is_blocked_by_heavier():
    env = board((1, 2), (2, 2))
    cells, counts = step_one(env, 0, PLUS_X)
    assert cells == [(1, 2), (2, 2)]
    assert counts == {"blocked_heavier": 1}


def test_no_double_push():
    env = board((3, 1), (2, 1), (1, 1))
    cells, counts = step_one(env, 2, PLUS_X)
    assert cells == [(3, 1), (2, 1), (1, 1)]
    assert counts == {"blocked_double": 1}


def test_no_push_off_the_grid():
    env = board((4, 0), (3, 0))
    cells, counts = step_one(env, 1, PLUS_X)
    assert cells == [(4, 0), (3, 0)]
    assert counts == {"blocked_edge": 1}


@pytest.mark.parametrize(
    ("cell", "direction"),
    [((0, 2), MINUS_X), ((4, 2), PLUS_X), ((2, 0), MINUS_Y), ((2, 4), PLUS_Y)],
)
def test_walls(cell, direction):
    env = board(cell, (2, 2) if cell != (2, 2) else (0, 0))
    cells, counts = step_one(env, 0, direction)
    assert cells[0] == cell
    assert counts == {"wall": 1}


def test_custom_weights_reverse_who_pushes():
    env = board((1, 1), (2, 1), weights=[10.0, 2.5])
    assert env.weights == (1, 0)
    cells, counts = step_one(env, 0, PLUS_X)
    assert cells == [(2, 1), (3, 1)]
    assert counts == {"pushed": 1}


def test_random_object_is_heavy_and_moves_before_the_agent():
    env = PhysicalEnv(num_envs=400, num_objects=2, num_random_objects=1, seed=3)
    assert env.weights == (0, 1, 2)
    env.set_state(np.tile(np.array([[0, 4, 2, 2, 3, 2]], dtype=np.float32), (400, 1)))
    obs, *_ = env.step(np.full(400, 5 + PLUS_Y))
    rand = [tuple(o) for o in obs[:, 4:6].tolist()]
    assert set(rand) == {(3.0, 2.0), (2.0, 2.0), (3.0, 3.0), (4.0, 2.0), (3.0, 1.0)}
    pushed = np.array([r == (2.0, 2.0) for r in rand])
    # -x: the random object pushed object 1 to (1, 2) first; object 1 then moved +y from there.
    assert (obs[pushed, 2:4] == [1, 3]).all() and (obs[~pushed, 2:4] == [2, 3]).all()
    assert env.move_counts().random["pushed"] == pushed.sum()
    # The agent cannot push a distractor: object 0 moving into it is blocked.
    env = PhysicalEnv(num_envs=400, num_objects=1, num_random_objects=1, seed=5)
    env.set_state(np.tile(np.array([[0, 0, 0, 1]], dtype=np.float32), (400, 1)))
    obs, *_ = env.step(np.full(400, PLUS_Y))
    stayed = (obs[:, 2:] == [0, 1]).all(axis=1)
    assert 0 < stayed.sum() < 400
    assert (obs[stayed, :2] == [0, 0]).all() and (obs[~stayed, :2] == [0, 1]).all()
    assert env.move_counts().agent["blocked_heavier"] == stayed.sum()


def test_rules_match_the_reference_on_random_states():
    rng = np.random.default_rng(0)
    b, n, w, h = 3000, 5, 4, 3
    env = PhysicalEnv(num_envs=b, width=w, height=h, num_objects=n, seed=1)
    grid = [(x, y) for y in range(h) for x in range(w)]
    states = [[grid[i] for i in rng.choice(len(grid), size=n, replace=False)] for _ in range(b)]
    obs = np.array([[v for c in s for v in c] for s in states], dtype=np.float32)
    actions = rng.integers(0, 5 * n, size=b)
    env.set_state(obs)
    env.clear_move_counts()
    next_obs, reward, *_ = env.step(actions)
    distance = np.abs(next_obs - env.goal).sum(axis=1) / n
    np.testing.assert_array_equal(reward, (w + h - 2) - distance)
    outcomes = dict.fromkeys(OUTCOMES, 0)
    for s, a, got in zip(states, actions, next_obs, strict=True):
        cells, outcome = ref_step(s, list(range(n)), int(a), [], n, w, h)
        outcomes[outcome] += 1
        assert got.tolist() == [float(v) for c in cells for v in c]
    assert env.move_counts().agent == outcomes
    assert all(outcomes.values()), outcomes


def test_random_directions_are_uniform():
    env = PhysicalEnv(num_envs=4000, num_objects=1, num_random_objects=1, seed=0)
    state = np.tile(np.array([[0, 0, 2, 2]], dtype=np.float32), (4000, 1))
    env.set_state(state)
    obs, *_ = env.step(np.zeros(4000, dtype=np.int64))
    moves = obs[:, 2:] - 2
    codes = [
        {(0, 0): 0, (-1, 0): 1, (0, 1): 2, (1, 0): 3, (0, -1): 4}[(int(dx), int(dy))]
        for dx, dy in moves
    ]
    counts = np.bincount(codes, minlength=5)
    chi2 = ((counts - 800) ** 2 / 800).sum()
    assert chi2 < 18.47, counts  # P(chi2_4 > 18.47) = 0.001


# --- episodes, reward, goal -------------------------------------------------------------------


def test_reward_success_and_goal():
    env = board((0, 1), (2, 4))
    env.set_goal(np.array([[0, 0, 4, 4]]))
    assert env.goal.tolist() == [[0, 0, 4, 4]]
    _, reward, _, _, info = env.step(np.array([MINUS_Y]))
    assert reward.tolist() == [8.0 - 1.0]  # (5 + 5 - 2) - mean(0, 2)
    assert not info["success"][0]
    env.step(np.array([5 + PLUS_X]))
    _, reward, terminated, _, info = env.step(np.array([5 + PLUS_X]))
    assert reward.tolist() == [8.0]
    assert info["success"].tolist() == [True] and env.success.tolist() == [True]
    assert not terminated[0], "success does not end the episode"


def test_goal_is_thirty_random_moves_away():
    env = PhysicalEnv(num_envs=2000, seed=4)
    obs, _ = env.reset(seed=4)
    l1 = np.abs(obs - env.goal).sum(axis=1)
    assert l1.max() <= 60 and (l1 > 0).mean() > 0.9
    env0 = PhysicalEnv(num_envs=10, seed=4, goal_steps=0)
    np.testing.assert_array_equal(env0.observation(), env0.goal)
    assert env0.success.all()


def test_next_step_autoreset():
    env = PhysicalEnv(num_envs=3, episode_length=4, seed=0)
    env.reset(seed=0)
    for t in range(1, 5):
        obs, reward, terminated, truncated, _ = env.step(np.zeros(3, dtype=np.int64))
        assert truncated.tolist() == [t == 4] * 3 and not terminated.any()
    assert env.elapsed_steps.tolist() == [4, 4, 4]
    obs2, reward, terminated, truncated, _ = env.step(np.array([1, 2, 3]))
    assert reward.tolist() == [0.0] * 3 and not truncated.any()
    assert env.elapsed_steps.tolist() == [0, 0, 0]
    assert not np.array_equal(obs, obs2)
    assert env.move_counts().total == 12


def test_set_state_starts_a_fresh_episode():
    env = PhysicalEnv(num_envs=2, episode_length=3, seed=0)
    for _ in range(3):
        env.step(np.zeros(2, dtype=np.int64))
    state = np.array([[0, 0, 1, 0, 2, 0, 3, 0, 4, 0]] * 2, dtype=np.float32)
    env.set_state(state)
    obs, _, _, truncated, _ = env.step(np.zeros(2, dtype=np.int64))
    np.testing.assert_array_equal(obs, state)
    assert not truncated.any() and env.elapsed_steps.tolist() == [1, 1]


# --- determinism ------------------------------------------------------------------------------


def scripted_run(env, steps=150):
    out = []
    for _ in range(steps):
        a = env.scripted_actions().copy()
        obs, reward, *_ = env.step(a)
        out.append((a, obs.copy(), reward.copy()))
    return out


def test_same_results_for_any_thread_count_and_batch_split():
    def run(b, threads, seed=7):
        env = PhysicalEnv(num_envs=b, num_random_objects=1, seed=seed, num_threads=threads)
        return scripted_run(env)

    one, two = run(600, 1), run(600, 2)
    for (a1, o1, r1), (a2, o2, r2) in zip(one, two, strict=True):
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
    # Env i is seeded with seed + i: a sub-batch (or a single env) repeats it exactly.
    small, single = run(7, None), run(1, None, seed=7 + 5)
    for (a1, o1, _), (a7, o7, _), (_, o_s, _) in zip(one, small, single, strict=True):
        np.testing.assert_array_equal(o1[:7], o7)
        np.testing.assert_array_equal(a1[:7], a7)
        np.testing.assert_array_equal(o7[5:6], o_s)


def test_reset_seed_repeats_and_policy_does_not_perturb_dynamics():
    env = PhysicalEnv(num_envs=5, num_random_objects=2, seed=0)
    env.reset(seed=11)
    first = [env.step(np.zeros(5, dtype=np.int64))[0].copy() for _ in range(30)]
    env.reset(seed=11)
    second = []
    for _ in range(30):
        env.uniform_actions()
        env.scripted_actions()
        second.append(env.step(np.zeros(5, dtype=np.int64))[0].copy())
    np.testing.assert_array_equal(np.stack(first), np.stack(second))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_batched_step_and_ground_truth_after_fork(fresh_process: bool):
    """rayon's pools have no threads in a forked child: the env and the enumeration must not wait
    on them there (they run on the calling thread, with the same results)."""
    if not fresh_process:
        return
    env = PhysicalEnv(num_envs=600, num_random_objects=1, seed=2)
    private = PhysicalEnv(num_envs=600, num_random_objects=1, seed=2, num_threads=2)
    scripted_run(env, 3)  # the global pool is up
    scripted_run(private, 3)
    env.reset(seed=5)
    private.reset(seed=5)

    def child() -> bytes:  # step both inherited envs, enumerate a small board
        runs = [np.stack([o for _, o, _ in scripted_run(e, 20)]) for e in (env, private)]
        graph = ground_truth(3, 3, 2, 1, method="exact", cache=False).graph
        return np.stack(runs).tobytes() + graph.tobytes()

    data = run_in_fork(child, "stepping a batched env")
    expected = np.stack([o for _, o, _ in scripted_run(env, 20)])
    runs_bytes = 2 * expected.nbytes
    child = np.frombuffer(data[:runs_bytes], dtype=expected.dtype).reshape(2, *expected.shape)
    np.testing.assert_array_equal(child[0], expected)
    np.testing.assert_array_equal(child[1], expected)
    graph = np.frombuffer(data[runs_bytes:], dtype=bool).reshape(6, 7)
    truth = ground_truth(3, 3, 2, 1, method="exact", cache=False)
    np.testing.assert_array_equal(graph, truth.graph)


# --- policies ---------------------------------------------------------------------------------


def policy_counts(policy):
    env = PhysicalEnv(num_envs=1000, seed=0, copy=False)
    for _ in range(100):
        env.step(env.policy_actions(policy))
    return env.move_counts()


def test_scripted_policy_covers_interactions():
    scripted, uniform = policy_counts("scripted"), policy_counts("uniform")
    assert scripted.total == uniform.total == 100_000
    assert min(scripted.agent.values()) > 500, scripted.agent
    assert scripted.pushes > 2 * uniform.pushes
    interactions = ("pushed", "blocked_heavier", "blocked_double", "blocked_edge")
    assert sum(scripted.agent[k] for k in interactions) > 3 * sum(
        uniform.agent[k] for k in interactions
    )


def test_uniform_policy_is_uniform():
    env = PhysicalEnv(num_envs=5000, num_objects=2, seed=1)
    counts = np.bincount(env.uniform_actions(), minlength=10)
    assert (((counts - 500) ** 2) / 500).sum() < 27.88  # P(chi2_9 > 27.88) = 0.001


def test_fast_path_buffers():
    env = PhysicalEnv(num_envs=8, copy=False)
    out = np.empty(8, dtype=np.int64)
    assert env.scripted_actions(out) is out
    obs1, *_ = env.step(out)
    obs2, *_ = env.step(out)
    assert obs1 is obs2
    with pytest.raises(ValueError, match="out must be"):
        env.scripted_actions(np.empty(8, dtype=np.int32))
    with pytest.raises(ValueError, match="policy must be"):
        env.policy_actions("greedy")


# --- ground truth -----------------------------------------------------------------------------


def test_default_ground_truth_is_dense_and_exact():
    env = PhysicalEnv()
    g = env.ground_truth_graph()
    assert g.shape == (10, 11) and g.all()
    truth = env.ground_truth()
    assert truth.exact and truth.transitions == 25 * 24 * 23 * 22 * 21 * 25


@pytest.mark.parametrize(("w", "h", "n", "r"), [(3, 2, 2, 0), (3, 3, 2, 0), (2, 3, 2, 1)])
def test_ground_truth_matches_brute_force(w, h, n, r):
    expected = ref_graph(w, h, n, r)
    for prune in (True, False):
        truth = ground_truth(w, h, n, r, method="exact", prune=prune, cache=False)
        assert truth.exact
        np.testing.assert_array_equal(truth.graph, expected)


def test_single_object_and_random_object_structure():
    g = ground_truth(4, 3, 1, 0, cache=False).graph
    np.testing.assert_array_equal(g, [[True, False, True], [False, True, True]])
    g = ground_truth(3, 3, 2, 1, cache=False).graph
    assert g[:4, 6].all() and not g[4:, 6].any(), "distractors do not depend on the action"
    assert g[4:, :6].all(), "distractors are blocked and pushed by everything"


def test_sampled_ground_truth_is_flagged_and_a_subgraph():
    exact = ground_truth(4, 4, 3, 1, method="exact", cache=False)
    few = ground_truth(4, 4, 3, 1, method="sample", samples=2000, seed=3, cache=False)
    assert not few.exact and few.transitions == 2000
    assert not (few.graph & ~exact.graph).any()
    env = PhysicalEnv(width=6, height=6, num_objects=6)
    with pytest.warns(UserWarning, match="sampling estimate"):
        g = env.ground_truth_graph()
    assert g.shape == (12, 13) and g.all()


def _fnv1a(text: str) -> str:
    h = 0xCBF29CE484222325
    for b in text.encode():
        h = ((h ^ b) * 0x100000001B3) % 2**64
    return f"{h:016x}"


def test_ground_truth_disk_cache(tmp_path):
    cache = tmp_path / "cache"  # CDL_CACHE_DIR, see _private_cache
    truth = ground_truth(4, 2, 2, 0, weights=[3.0, 1.0])
    files = list(cache.iterdir())
    assert len(files) == 1 and files[0].name == "physical-truth-v2-4x2-n2-r0-w1.0.txt"
    lines = files[0].read_text().splitlines()
    assert lines[2] == "exact 1" and len(lines) == 4 + 4 + 1
    assert lines[-1] == f"checksum {_fnv1a(chr(10).join(lines[:-1]) + chr(10))}"
    # A new process reads the file: emulate with a board not yet in memory. A file with its
    # checksum is trusted (the hand-made one says "not exact", and so does the result) ...
    body = "cdl physical ground truth v2\nboard 3x2-n1-r0-w0\nexact 0\ntransitions 5\n111\n111\n"
    (cache / "physical-truth-v2-3x2-n1-r0-w0.txt").write_text(body + f"checksum {_fnv1a(body)}\n")
    cached = ground_truth(3, 2, 1, 0)
    assert cached.graph.all() and not cached.exact and cached.transitions == 5
    # ... an edited one (one digit changed after writing) is recomputed, as is garbage.
    body = body.replace("3x2", "2x3").replace("111\n111\n", "101\n011\n")
    edited = body + f"checksum {_fnv1a(body)}\n"
    (cache / "physical-truth-v2-2x3-n1-r0-w0.txt").write_text(edited.replace("101", "111"))
    fresh = ground_truth(2, 3, 1, 0)
    assert fresh.exact and fresh.graph.tolist() == [[True, False, True], [False, True, True]]
    (cache / "physical-truth-v2-3x3-n1-r0-w0.txt").write_text("garbage")
    assert ground_truth(3, 3, 1, 0).exact
    assert truth.exact


# --- API, gymnasium, errors -------------------------------------------------------------------


def test_variables_and_spaces():
    env = PhysicalEnv(num_envs=2, width=6, height=4, num_objects=3, num_random_objects=1)
    spec = env.variables
    assert spec == physical_variables(6, 4, 3, 1)
    assert spec.names[:2] == ("obj0.x", "obj0.y") and spec.names[-1] == "rand0.y"
    assert [v.num_classes for v in spec] == [6, 4] * 4 and spec.action.n == 15
    assert env.single_observation_space.high.tolist() == [5, 3] * 4
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (2, 8) and info["success"].shape == (2,)


def test_gymnasium_registration():
    env = gymnasium.make("cdl/Physical-v0", num_objects=3)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs.shape == (6,) and info == {"success": False}
    assert set(env.step(0)[4]) == {"success"}
    vec = gymnasium.make_vec("cdl/Physical-v0", num_envs=4, vectorization_mode="vector_entry_point")
    assert isinstance(vec, cdl.envs.PhysicalEnv) and vec.num_envs == 4


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"width": 1}, ValueError, "width"),
        ({"height": 256}, ValueError, "height"),
        ({"num_objects": 0}, ValueError, "num_objects"),
        ({"num_objects": 25}, ValueError, "empty cell"),
        ({"num_objects": 30, "width": 10, "height": 10, "num_random_objects": 3}, ValueError, "32"),
        ({"weights": [1, 1, 2, 3, 4]}, ValueError, "distinct"),
        ({"weights": [1, 2]}, ValueError, "weights"),
        ({"weights": ["a"] * 5}, TypeError, "weights"),
        ({"num_threads": 0}, ValueError, "num_threads"),
        ({"num_envs": 0}, ValueError, "num_envs"),
        ({"seed": 1.5}, TypeError, "seed"),
    ],
)
def test_constructor_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        PhysicalEnv(**kwargs)


def test_step_and_state_errors_change_nothing():
    env = PhysicalEnv(num_envs=3, seed=0)
    before = env.observation()
    with pytest.raises(ValueError, match=r"actions\[2\] = 25"):
        env.step(np.array([0, 1, 25]))
    with pytest.raises(ValueError, match=r"actions\[0\] = -1"):
        env.step(np.array([-1, 1, 2]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([0, 1]))
    with pytest.raises(TypeError, match="integer"):
        env.step(np.array([0.5, 1, 2]))
    bad = before.copy()
    bad[1, 2:4] = bad[1, 0:2]
    with pytest.raises(ValueError, match=r"obs\[1\]: objects 0 and 1 share"):
        env.set_state(bad)
    bad = before.copy()
    bad[2, 3] = 5
    with pytest.raises(ValueError, match="env 2"):
        env.set_state(bad)
    with pytest.raises(ValueError, match="goal"):
        env.set_goal(np.array([[0, 0, 1, 1, 2, 2, 3, 3, 4, 9]] * 3))
    with pytest.raises(ValueError, match=r"goal\[0\]: objects 0 and 1 share"):
        env.set_goal(np.array([[0, 0, 0, 0, 1, 1, 2, 2, 3, 3]] * 3))
    with pytest.raises(TypeError, match="goal"):
        env.set_goal(np.zeros((3, 10)))
    np.testing.assert_array_equal(env.observation(), before)
    with pytest.raises(ValueError, match="method"):
        ground_truth(method="magic")
    with pytest.raises(ValueError, match="samples"):
        ground_truth(samples=10)


def test_collector_with_the_scripted_policy():
    from cdl.data.collect import collect, make_env

    env = make_env("physical", num_envs=16, seed=0, episode_length=20)
    data = collect(env, 2000, policy="scripted", seed=0)
    assert data.obs.shape == (2000, 10) and data.action.shape == (2000,)
    # Every row is a true transition under the rules (autoreset steps are not recorded).
    for obs, action, next_obs in zip(data.obs, data.action, data.next_obs, strict=True):
        cells = list(zip(obs[::2].astype(int), obs[1::2].astype(int), strict=True))
        succ, _ = ref_step(cells, list(range(5)), int(action), [], 5, 5, 5)
        assert next_obs.tolist() == [float(v) for c in succ for v in c]
