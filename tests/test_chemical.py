"""Tests of the chemical environment (cdl.envs.ChemicalEnv, Rust engine cdl-chemical).

Statistical tests use fixed seeds, so they are deterministic; their thresholds are set so that a
correct implementation passes with overwhelming probability for any seed.
"""

from __future__ import annotations

import os

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import stats

import cdl.envs  # noqa: F401  (registers cdl/Chemical-v0)
from cdl.envs import ChemicalEnv
from conftest import run_in_fork

NAMED = ("chain", "collider", "full", "tree", "jungle", "bidiag", "fork")


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def cpt_probs(params: dict[str, np.ndarray], j: int, colors: np.ndarray) -> np.ndarray:
    """P(color_j | colors), computed independently in float64 from the exported parameters."""
    n, c = params["b2"].shape
    onehot = np.zeros(n * c)
    onehot[np.arange(n) * c + colors] = 1.0
    mask = np.repeat(params["dag"][j].astype(np.float64), c)
    w1, b1 = params["w1"][j].astype(np.float64), params["b1"][j].astype(np.float64)
    w2, b2 = params["w2"][j].astype(np.float64), params["b2"][j].astype(np.float64)
    hidden = np.maximum(w1 @ (mask * onehot) + b1, 0.0)
    return softmax(w2 @ hidden + b2)


def colors_of(obs: np.ndarray) -> np.ndarray:
    return obs[:, 0::3].astype(np.int64)


def state_with(colors: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Observations [B, 3N] with the given colors and random positions."""
    b, n = colors.shape
    obs = rng.normal(size=(b, 3 * n)).astype(np.float32)
    obs[:, 0::3] = colors
    return obs


# --- basics ---------------------------------------------------------------------------------


def test_variables_spaces_and_shapes() -> None:
    env = ChemicalEnv(num_envs=3, num_objects=4, num_colors=5, graph="chain")
    spec = env.variables
    assert spec.names[:4] == ("obj0.color", "obj0.x", "obj0.y", "obj1.color")
    assert [v.kind for v in spec][:3] == ["categorical", "continuous", "continuous"]
    assert spec[0].num_classes == 5 and len(spec) == 12
    assert spec.action.is_discrete and spec.action.n == 20
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (3, 12) and info == {}
    assert env.observation_space.contains(obs)
    obs, reward, terminated, _, _ = env.step(np.array([0, 7, 19]))
    assert obs.shape == (3, 12) and reward.shape == (3,) and terminated.dtype == np.bool_
    assert env.observation_space.contains(obs)
    # Action k * C + c sets object k to color c.
    assert colors_of(obs)[:, [0, 1, 3]].diagonal().tolist() == [0, 2, 4]
    assert env.goal.shape == (3, 4) and env.goal.dtype == np.int64
    assert ((env.goal >= 0) & (env.goal < 5)).all()
    assert env.dag().tolist() == np.eye(4, k=-1, dtype=bool).tolist()


def test_reward_is_fraction_of_matching_colors() -> None:
    env = ChemicalEnv(num_envs=64, num_objects=6, num_colors=3, graph="full", seed=2)
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, reward, *_ = env.step(rng.integers(0, 18, size=64))
        np.testing.assert_allclose(reward, (colors_of(obs) == env.goal).mean(axis=1))
    goal = rng.integers(0, 3, size=(64, 6))
    env.set_goal(goal)
    np.testing.assert_array_equal(env.goal, goal)


def test_truncation_and_next_step_autoreset() -> None:
    env = ChemicalEnv(num_envs=2, num_objects=3, num_colors=3, graph="chain", episode_length=3)
    env.reset(seed=1)
    for t in range(1, 4):
        obs, reward, terminated, truncated, _ = env.step(np.array([0, 4]))
        assert truncated.tolist() == [t == 3] * 2 and not terminated.any()
        # The flagged step still returns the true successor (the action's color is set).
        assert colors_of(obs)[:, :2].diagonal().tolist() == [0, 1]
    assert env.elapsed_steps.tolist() == [3, 3]
    obs, reward, terminated, truncated, _ = env.step(np.array([0, 4]))
    assert reward.tolist() == [0.0, 0.0] and not truncated.any() and not terminated.any()
    assert env.elapsed_steps.tolist() == [0, 0]
    env.step(np.array([0, 4]))
    assert env.elapsed_steps.tolist() == [1, 1]


def test_reset_mask_and_seeds() -> None:
    env = ChemicalEnv(num_envs=4, num_objects=5, num_colors=4, graph="jungle")
    first, _ = env.reset(seed=[7, 8, 9, 10])
    again, _ = env.reset(seed=7)
    np.testing.assert_array_equal(first, again)
    env.step(np.arange(4))
    before = env.observation()
    mask = np.array([True, False, True, False])
    after, _ = env.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(after[~mask], before[~mask])
    assert env.elapsed_steps.tolist() == [0, 1, 0, 1]


def test_set_state_round_trip_and_fresh_episode() -> None:
    env = ChemicalEnv(num_envs=5, num_objects=4, num_colors=3, graph="collider")
    rng = np.random.default_rng(1)
    env.step(np.zeros(5, np.int64))
    state = state_with(rng.integers(0, 3, size=(5, 4)), rng)
    env.set_state(state)
    np.testing.assert_array_equal(env.observation(), state)
    assert env.elapsed_steps.tolist() == [0] * 5
    obs, *_ = env.step(np.full(5, 1))  # object 0 -> color 1; only the collider node resamples
    np.testing.assert_array_equal(colors_of(obs)[:, 1:3], colors_of(state)[:, 1:3])
    assert (colors_of(obs)[:, 0] == 1).all()


def test_positions_use_position_std_and_ood_std() -> None:
    env = ChemicalEnv(num_envs=2000, num_objects=3, num_colors=2, graph="chain")
    obs, *_ = env.step(np.zeros(2000, np.int64))
    positions = np.concatenate([obs[:, 1::3], obs[:, 2::3]], axis=1)
    assert abs(positions.std() / 0.01 - 1) < 0.03
    env.ood_position_std = 1000.0
    obs, *_ = env.step(np.zeros(2000, np.int64))
    assert abs(np.concatenate([obs[:, 1::3], obs[:, 2::3]]).std() / 1000 - 1) < 0.03
    obs, _ = env.reset(options={"ood_position_std": 10.0})
    assert env.ood_position_std == 10.0
    assert abs(obs[:, 1::3].std() / 10 - 1) < 0.05
    env.ood_position_std = None
    obs, *_ = env.step(np.zeros(2000, np.int64))
    assert obs[:, 1::3].std() < 0.02
    ood = ChemicalEnv(num_envs=100, num_objects=2, ood_position_std=100.0)
    assert ood.observation()[:, 1::3].std() > 50


# --- mechanism ------------------------------------------------------------------------------


def test_next_colors_match_exact_cpt_probabilities() -> None:
    """Joint next-color frequencies vs the CPTs computed in numpy from export_params()."""
    n, c, b = 3, 4, 40000
    env = ChemicalEnv(num_envs=b, num_objects=n, num_colors=c, graph="full", seed=3)
    params = env.export_params()
    rng = np.random.default_rng(2)
    for colors, action in (([1, 3, 0], 0 * c + 2), ([0, 2, 1], 1 * c + 3)):
        env.set_state(state_with(np.tile(colors, (b, 1)), rng))
        obs, *_ = env.step(np.full(b, action))
        nxt = colors_of(obs)
        k, col = divmod(action, c)
        assert (nxt[:, k] == col).all()
        new = np.array(colors)
        new[k] = col
        if k == 0:
            # Objects 1 and 2 are resampled: p(c1, c2) = p1(c1 | c0') p2(c2 | c0', c1).
            p1 = cpt_probs(params, 1, new)
            joint = np.array(
                [p1[c1] * cpt_probs(params, 2, np.array([new[0], c1, 0])) for c1 in range(c)]
            ).ravel()
            observed = np.bincount(nxt[:, 1] * c + nxt[:, 2], minlength=c * c)
        else:
            assert (nxt[:, 0] == colors[0]).all()
            joint = cpt_probs(params, 2, new)
            observed = np.bincount(nxt[:, 2], minlength=c)
        keep = joint * b > 5  # chi-square needs expected counts >= 5; the rest must be rare
        expected = joint[keep] * b
        chi2 = stats.chisquare(observed[keep], expected * observed[keep].sum() / expected.sum())
        assert chi2.pvalue > 1e-4, (colors, action, observed, joint * b)
        assert observed[~keep].sum() <= max(20.0, 4 * joint[~keep].sum() * b)


def test_reset_roots_are_uniform_and_others_follow_their_cpt() -> None:
    n, c, b = 4, 5, 20000
    env = ChemicalEnv(num_envs=b, num_objects=n, num_colors=c, graph="collider", seed=4)
    obs, _ = env.reset(seed=0)
    colors = colors_of(obs)
    for j in range(3):
        assert stats.chisquare(np.bincount(colors[:, j], minlength=c)).pvalue > 1e-4
    params = env.export_params()
    # The collider node given its parents: pool the samples of one parent configuration.
    config = colors[0, :3]
    rows = (colors[:, :3] == config).all(axis=1)
    probs = cpt_probs(params, 3, np.append(config, 0))
    counts = np.bincount(colors[rows, 3], minlength=c)
    keep = probs * rows.sum() > 5
    expected = probs[keep] * counts[keep].sum() / probs[keep].sum()
    assert stats.chisquare(counts[keep], expected).pvalue > 1e-4


def test_action_sets_the_color_of_every_object() -> None:
    n, c = 5, 3
    env = ChemicalEnv(num_envs=n * c, num_objects=n, num_colors=c, graph="full")
    obs, *_ = env.step(np.arange(n * c))
    assert (colors_of(obs)[np.arange(n * c), np.arange(n * c) // c] == np.arange(n * c) % c).all()


def _rule_witness(dag: np.ndarray, i: int, j: int) -> int:
    """An intervened object k for which the ground-truth rule claims i -> j."""
    n = len(dag)
    desc = [set(np.flatnonzero(_reach(dag)[:, k])) for k in range(n)]
    for k in range(n):
        if j in desc[k] and i != k and i not in desc[k]:
            on_path = [m for m in desc[k] if m == j or j in desc[m]]
            if any(dag[m, i] for m in on_path):
                return k
    raise AssertionError(f"no witness for {i} -> {j}")


def _reach(dag: np.ndarray) -> np.ndarray:
    """reach[j, k]: j is a strict descendant of k."""
    reach = dag.astype(bool).copy()
    for _ in range(len(dag)):
        reach = reach | ((reach.astype(int) @ dag.astype(int)) > 0)
    return reach


@pytest.mark.parametrize("graph", [*NAMED, "random:1", "random:2", "random:3"])
def test_ground_truth_graph_monte_carlo(graph: str) -> None:
    """Each claimed non-edge: coupled envs (same random stream) that differ only in the cause
    give identical effects. Each claimed edge: the effect's distribution changes with the
    cause (chi-square contingency test)."""
    n, c = 5, 3
    name, _, seed = graph.partition(":")
    env = ChemicalEnv(num_envs=2, num_objects=n, num_colors=c, graph=name, seed=int(seed or 0))
    truth = env.ground_truth_graph()
    dag = env.dag()
    d = 3 * n
    assert truth.shape == (d, d + 1) and truth[np.arange(d), np.arange(d)].all()
    assert truth[0::3, d].all() and not truth[1::3, d].any() and not truth[2::3, d].any()
    rng = np.random.default_rng(10)

    # Non-edges, by coupling: env 2m and 2m + 1 share a seed and an action; their states differ
    # in one variable only.
    pairs = 3000
    coupled = ChemicalEnv(num_envs=2 * pairs, num_objects=n, num_colors=c, graph=dag)
    coupled.reset(seed=np.repeat(np.arange(pairs), 2).tolist())
    base = state_with(rng.integers(0, c, size=(pairs, n)), rng)
    cause = rng.integers(0, d, size=pairs)
    other = base.copy()
    is_color = cause % 3 == 0
    rows = np.arange(pairs)
    other[rows, cause] = np.where(
        is_color, (base[rows, cause] + rng.integers(1, c, size=pairs)) % c, rng.normal(size=pairs)
    )
    coupled.set_state(np.stack([base, other], axis=1).reshape(2 * pairs, d))
    actions = np.repeat(rng.integers(0, n * c, size=pairs), 2)
    obs, *_ = coupled.step(actions)
    first, second = obs[0::2], obs[1::2]
    for effect in range(d):
        for i in range(d):
            if i == effect or truth[effect, i]:
                continue
            sel = cause == i
            assert sel.sum() > 20
            np.testing.assert_array_equal(
                first[sel, effect], second[sel, effect], err_msg=f"non-edge {i} -> {effect}"
            )

    # Edges: for the rule's witness action, the effect's distribution depends on the cause.
    per_value, tries = 3000, 4
    probe = ChemicalEnv(num_envs=per_value * c, num_objects=n, num_colors=c, graph=dag, seed=5)
    for j in range(n):
        for i in range(n):
            if i == j or not truth[3 * j, 3 * i]:
                continue
            k = _rule_witness(dag, i, j)
            smallest = 1.0
            for _ in range(tries):
                colors = np.tile(rng.integers(0, c, size=n), (per_value * c, 1))
                colors[:, i] = np.repeat(np.arange(c), per_value)
                probe.set_state(state_with(colors, rng))
                obs, *_ = probe.step(np.full(per_value * c, k * c + rng.integers(0, c)))
                table = np.zeros((c, c))
                np.add.at(table, (colors[:, i], colors_of(obs)[:, j]), 1)
                table = table[:, table.sum(axis=0) > 0]
                if table.shape[1] > 1:
                    smallest = min(smallest, stats.chi2_contingency(table).pvalue)
            assert smallest < 1e-6, f"edge {i} -> {j} ({graph}) not visible: p = {smallest}"


def test_ground_truth_closed_forms() -> None:
    n = 10
    cross = {}
    for name in ("chain", "full", "collider"):
        g = ChemicalEnv(num_objects=n, graph=name).ground_truth_graph()
        cross[name] = g[0::3, 0:-1:3] & ~np.eye(n, dtype=bool)
    assert not cross["chain"].any()
    i, j = np.meshgrid(np.arange(n), np.arange(n))
    np.testing.assert_array_equal(cross["full"], i <= j - 2)
    collider = ChemicalEnv(num_objects=n, graph="collider")
    np.testing.assert_array_equal(cross["collider"], collider.dag())


# --- graphs ---------------------------------------------------------------------------------


def test_graph_specifications() -> None:
    n = 5
    chain = ChemicalEnv(num_objects=n, graph="chain").dag()
    np.testing.assert_array_equal(ChemicalEnv(num_objects=n, graph="0->1->2->3->4").dag(), chain)
    np.testing.assert_array_equal(ChemicalEnv(num_objects=n, graph="chain5").dag(), chain)
    np.testing.assert_array_equal(ChemicalEnv(num_objects=n, graph=chain).dag(), chain)
    np.testing.assert_array_equal(ChemicalEnv(num_objects=n, graph=chain.astype(int)).dag(), chain)
    collider = ChemicalEnv(num_objects=n, graph="{0-3}->4").dag()
    np.testing.assert_array_equal(collider, ChemicalEnv(num_objects=n, graph="collider").dag())
    full = ChemicalEnv(num_objects=n, graph="full").dag()
    np.testing.assert_array_equal(full, np.tril(np.ones((n, n), bool), -1))
    mixed = ChemicalEnv(num_objects=n, graph="0->1->3,0->2").dag()
    assert sorted(zip(*np.nonzero(mixed), strict=True)) == [(1, 0), (2, 0), (3, 1)]
    a = ChemicalEnv(num_objects=8, graph="random", seed=1).dag()
    np.testing.assert_array_equal(a, ChemicalEnv(num_objects=8, graph="random", seed=1).dag())
    assert not np.triu(a).any()


@pytest.mark.parametrize(
    ("graph", "message"),
    [
        ("0->->1", "expected an object index at position 3"),
        ("1->1", "self-loop on object 1"),
        ("0->1->2->0", "cycle"),
        ("0->9", "object 9 out of range for 5 objects"),
        ("{0-2->3", "in a set at position 4"),
        ("spiral", "unknown graph"),
        ("chain7", "for 7 objects"),
        (np.ones((5, 5), bool), "self-loop"),
        (np.eye(5, k=1, dtype=bool) | np.eye(5, k=-1, dtype=bool), "cycle"),
        (np.zeros((4, 4), bool), "shape (5, 5)"),
    ],
)
def test_bad_graphs_raise_value_error(graph: object, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        ChemicalEnv(num_objects=5, graph=graph)  # type: ignore[arg-type]


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"num_envs": 0}, ValueError, "num_envs must be >= 1"),
        ({"num_objects": 0}, ValueError, "num_objects must be >= 1"),
        ({"num_colors": 1}, ValueError, "num_colors must be >= 2"),
        ({"num_colors": 300}, ValueError, "num_colors must be in"),
        ({"position_std": -1.0}, ValueError, "position_std must be a finite number"),
        ({"position_std": float("nan")}, ValueError, "position_std must be a finite number"),
        ({"ood_position_std": float("inf")}, ValueError, "ood_position_std"),
        ({"episode_length": 0}, ValueError, "episode_length must be >= 1"),
        ({"seed": -1}, ValueError, "seed must be >= 0"),
        ({"num_threads": 0}, ValueError, "num_threads must be >= 1"),
        ({"num_envs": 2.5}, TypeError, "num_envs must be an int"),
        ({"num_objects": 300}, ValueError, "CPT weights"),
        ({"seed": 2**64}, ValueError, "seed must be <="),
        ({"episode_length": 2**33}, ValueError, "episode_length must be <="),
    ],
)
def test_bad_constructor_arguments(kwargs: dict, error: type, message: str) -> None:
    with pytest.raises(error, match=message):
        ChemicalEnv(**kwargs)


def test_bad_actions_and_states_name_the_env() -> None:
    env = ChemicalEnv(num_envs=3, num_objects=4, num_colors=5)
    before = env.observation()
    with pytest.raises(ValueError, match="action 20 of env 1 is out of range"):
        env.step(np.array([0, 20, 1]))
    with pytest.raises(ValueError, match="action -1 of env 2"):
        env.step([0, 1, -1])
    with pytest.raises(ValueError, match="action 18446744073709551615 of env 1 is out of range"):
        env.step(np.array([0, 2**64 - 1, 1], dtype=np.uint64))  # not wrapped to -1
    np.testing.assert_array_equal(env.observation(), before)  # nothing moved
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        env.step(np.array([0, 1]))
    with pytest.raises(TypeError, match="integer"):
        env.step(np.array([0.0, 1.0, 2.0]))
    state = env.observation()
    state[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"env 1.*obj1.x.*not finite"):
        env.set_state(state)
    state = env.observation()
    state[2, 3] = 5
    with pytest.raises(ValueError, match=r"env 2.*obj1.color.*\[0, 5\)"):
        env.set_state(state)
    state[2, 3] = 1.5
    with pytest.raises(ValueError, match="env 2"):
        env.set_state(state)
    with pytest.raises(ValueError, match="shape"):
        env.set_state(state[:2])
    with pytest.raises(ValueError, match="goal"):
        env.set_goal(np.full((3, 4), 5))
    with pytest.raises(ValueError, match="ood_position_std"):
        env.ood_position_std = -2.0
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"colour": 1})
    with pytest.raises(ValueError, match="seed of env 1 must be in"):
        env.reset(seed=[0, -1, 2])
    with pytest.raises(ValueError, match="one per env"):
        env.reset(seed=[0, 1])
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": [True, False]})


# --- determinism and parameters -------------------------------------------------------------


def _trajectory(env: ChemicalEnv, steps: int, seed: int, offset: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, env.variables.action.n, size=(steps, offset + env.num_envs))
    out = []
    for t in range(steps):
        obs, reward, _, truncated, _ = env.step(actions[t, offset:])
        out.append(np.concatenate([obs, reward[:, None], truncated[:, None]], axis=1))
    return np.stack(out)


def test_determinism_across_threads_and_batch_splits() -> None:
    kwargs = {"num_objects": 6, "num_colors": 4, "graph": "full", "seed": 9}
    one = ChemicalEnv(num_envs=300, num_threads=1, **kwargs)
    two = ChemicalEnv(num_envs=300, num_threads=2, **kwargs)
    t1, t2 = _trajectory(one, 120, 0), _trajectory(two, 120, 0)
    np.testing.assert_array_equal(t1, t2)
    # Envs 100..299 of the big batch == a batch of 200 whose env seeds start at seed + 100.
    part = ChemicalEnv(num_envs=200, num_threads=2, **kwargs)
    part.reset(seed=9 + 100)
    big = ChemicalEnv(num_envs=300, **kwargs)
    big.reset(seed=9)
    np.testing.assert_array_equal(_trajectory(big, 60, 1)[:, 100:], _trajectory(part, 60, 1, 100))
    # A different seed gives a different trajectory.
    other = ChemicalEnv(num_envs=300, num_threads=1, **{**kwargs, "seed": 10})
    assert not np.array_equal(_trajectory(other, 5, 0), t1[:5])


def test_export_and_from_params_round_trip(tmp_path) -> None:
    env = ChemicalEnv(num_envs=8, num_objects=5, num_colors=3, graph="random", seed=4)
    params = env.export_params()
    assert params["w1"].shape == (5, 20, 15) and params["b1"].shape == (5, 20)
    assert params["w2"].shape == (5, 3, 20) and params["b2"].shape == (5, 3)
    np.testing.assert_array_equal(params["dag"], env.dag())
    # The default init: orthonormal rows or columns (the fewer) times gain 3, biases in
    # [-0.2, 0.2].
    for w in (params["w1"][0], params["w2"][0]):
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        np.testing.assert_allclose(gram, 9 * np.eye(min(w.shape)), atol=1e-4)
    assert np.abs(params["b1"]).max() <= 0.2 and np.abs(params["b2"]).max() <= 0.2
    np.savez(tmp_path / "chem.npz", **params)
    loaded = ChemicalEnv.from_params(dict(np.load(tmp_path / "chem.npz")), num_envs=8, seed=4)
    np.testing.assert_array_equal(loaded.ground_truth_graph(), env.ground_truth_graph())
    env.reset(seed=4)
    loaded.reset(seed=4)
    np.testing.assert_array_equal(_trajectory(loaded, 60, 2), _trajectory(env, 60, 2))
    with pytest.raises(ValueError, match="missing"):
        ChemicalEnv.from_params({"w1": params["w1"]})
    with pytest.raises(ValueError, match="b1 must have shape"):
        ChemicalEnv.from_params({**params, "b1": params["b1"][:, :3]})
    bad = {**params, "w2": params["w2"].copy()}
    bad["w2"][1, 0, 0] = np.inf
    with pytest.raises(ValueError, match="w2 has a non-finite value"):
        ChemicalEnv.from_params(bad)


# --- gymnasium ------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:.*infinity.*:UserWarning")  # positions are unbounded
def test_gymnasium_make_passes_check_env() -> None:
    env = gymnasium.make("cdl/Chemical-v0", num_objects=4, num_colors=3, graph="chain")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12,) and env.action_space.n == 12
    obs, reward, terminated, truncated, _ = env.step(5)
    assert isinstance(reward, float) and terminated is False and truncated is False
    assert env.unwrapped.ground_truth_graph().shape == (12, 13)


def test_gymnasium_make_vec_gives_the_rust_vector_env() -> None:
    venv = gymnasium.make_vec(
        "cdl/Chemical-v0", num_envs=16, vectorization_mode="vector_entry_point", num_objects=3
    )
    assert isinstance(venv, ChemicalEnv) and venv.num_envs == 16
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (16, 9)
    assert venv.action_space.shape == (16,)
    obs, *_ = venv.step(venv.action_space.sample())
    assert venv.observation_space.contains(obs)


def test_copy_false_returns_the_env_buffers() -> None:
    env = ChemicalEnv(num_envs=2, num_objects=3, copy=False)
    a, *_ = env.step(np.zeros(2, np.int64))
    b, *_ = env.step(np.ones(2, np.int64))
    assert a is b
    fresh = ChemicalEnv(num_envs=2, num_objects=3)
    c, *_ = fresh.step(np.zeros(2, np.int64))
    d, *_ = fresh.step(np.zeros(2, np.int64))
    assert c is not d


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_batched_step_after_fork(fresh_process: bool) -> None:
    """rayon's global pool has no threads in a forked child: envs must not wait on it there (they
    step on the calling thread, with the same results)."""
    if not fresh_process:
        return
    kwargs = {"num_objects": 6, "num_colors": 4, "graph": "full", "seed": 2}
    env = ChemicalEnv(num_envs=300, **kwargs)
    _trajectory(env, 3, 0)  # the global pool is up
    env.reset(seed=5)

    def child() -> bytes:  # step the inherited env and a new one
        fresh = ChemicalEnv(num_envs=300, **kwargs)
        fresh.reset(seed=5)
        return np.stack([_trajectory(env, 20, 1), _trajectory(fresh, 20, 1)]).tobytes()

    data = run_in_fork(child, "stepping a batched env")
    expected = _trajectory(env, 20, 1)
    child = np.frombuffer(data, dtype=expected.dtype).reshape(2, *expected.shape)
    np.testing.assert_array_equal(child[0], expected)
    np.testing.assert_array_equal(child[1], expected)
