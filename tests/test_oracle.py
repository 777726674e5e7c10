"""cmi_upper_bound: exact values on hand-built cases, exact enumeration, consistency with the
ground-truth graphs, bad arguments."""

from __future__ import annotations

import numpy as np
import pytest

from cdl.data import collect
from cdl.envs import ChemicalEnv, PhysicalEnv
from cdl.eval.oracle import cmi_upper_bound


def _cpt(params: dict[str, np.ndarray], j: int, colors: np.ndarray) -> np.ndarray:
    """Object ``j``'s table given all colors ``[M, N]`` (masked to its parents), float64."""
    n, c = params["dag"].shape[0], params["b2"].shape[1]
    x = np.zeros((len(colors), n * c))
    x[np.arange(len(colors))[:, None], np.arange(n) * c + colors] = 1.0
    x *= np.repeat(params["dag"][j], c)
    h = np.maximum(x @ params["w1"][j].T.astype(np.float64) + params["b1"][j], 0.0)
    logits = h @ params["w2"][j].T.astype(np.float64) + params["b2"][j]
    e = np.exp(logits - logits.max(1, keepdims=True))
    return e / e.sum(1, keepdims=True)


def _kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return (p * np.log(p / q)).sum(-1)


def _samples(env: ChemicalEnv | PhysicalEnv, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` transitions of ``env`` (random actions; the scripted policy for physical)."""
    policy = "scripted" if isinstance(env, PhysicalEnv) else "random"
    data = collect(env, n, policy=policy, seed=seed)
    return data.obs, data.action


def test_collider_bound_is_the_closed_form() -> None:
    """Roots -> collider: nothing between them is random, so the bound is exact even with one
    replica and equals the uniform-mixture KL computed from the tables directly."""
    env = ChemicalEnv(num_envs=16, num_objects=5, num_colors=4, graph="collider", seed=3)
    obs, act = _samples(env, 400, seed=1)
    bound = cmi_upper_bound(env, obs, act, replicas=1)
    params = env.export_params()
    n, c, j = 5, 4, 4
    colors = obs[:, 0::3].astype(np.int64)
    k, value = act // c, act % c
    new = colors.copy()
    new[np.arange(len(act)), k] = value
    full = _cpt(params, j, new)
    for i in range(j):
        mix = np.mean([_cpt(params, j, np.where(np.arange(n) == i, v, new)) for v in range(c)], 0)
        kl = np.where((k == i) | (k == j), 0.0, _kl(full, mix))
        np.testing.assert_allclose(bound[3 * j, 3 * i], kl.mean(), rtol=1e-4, atol=1e-7)
    # a root's color only ever changes by an intervention: no cause but the action
    assert np.all(bound[0:12:3, 0:12:3][~np.eye(4, dtype=bool)] == 0.0)


def test_collider_bounds_lie_above_the_exact_cmi_and_fitted_weights_are_tighter() -> None:
    """The collider's true CMI is known in closed form: the roots are i.i.d. uniform and the
    collider's current color was drawn from its table given them, unless the last action set it
    (probability (1/N) (L - 1) / L over the steps of an episode of length L), so
    p(s) = U(roots) [(1 - pi) CPT(s_j | roots) + pi / C]. Both bounds must lie above the exact
    value (up to sampling error), and the fitted weights, which see the collider's color, must
    give a tighter bound than the uniform ones."""
    n, c, j, length = 5, 4, 4, 50
    env = ChemicalEnv(num_envs=16, num_objects=n, num_colors=c, graph="collider", seed=3)
    obs, act = _samples(env, 3000, seed=4)
    params = env.export_params()
    colors = obs[:, 0::3].astype(np.int64)
    k, value = act // c, act % c
    new = colors.copy()
    new[np.arange(len(act)), k] = value
    full = _cpt(params, j, new)
    pi = (1 / n) * (length - 1) / length
    uniform, se_u = cmi_upper_bound(env, obs, act, replicas=1, return_stderr=True)
    fitted, se_f = cmi_upper_bound(env, obs, act, replicas=1, weights="fitted", return_stderr=True)
    exact = []
    for i in range(j):
        options = [np.where(np.arange(n) == i, v, colors) for v in range(c)]
        now = np.stack([_cpt(params, j, o)[np.arange(len(o)), colors[:, j]] for o in options], 1)
        w = (1 - pi) * now + pi / c
        w /= w.sum(1, keepdims=True)
        nxt = np.stack([_cpt(params, j, np.where(np.arange(n) == i, v, new)) for v in range(c)], 1)
        kl = _kl(full, (w[:, :, None] * nxt).sum(1))
        exact.append(np.where((k == i) | (k == j), 0.0, kl).mean())
    cols = 3 * np.arange(j)
    exact = np.array(exact)
    assert np.all(exact > 0.0)
    assert np.all(exact <= uniform[3 * j, cols] + 3 * se_u[3 * j, cols])
    assert np.all(exact <= fitted[3 * j, cols] + 3 * se_f[3 * j, cols])
    assert fitted[3 * j, cols].sum() < uniform[3 * j, cols].sum()
    # the gap the fitted weights close is most of the gap to the truth
    assert (fitted[3 * j, cols] - exact).sum() < 0.5 * (uniform[3 * j, cols] - exact).sum()


def test_chemical_bound_through_a_random_intermediate_matches_enumeration() -> None:
    """0 -> 2 <- 1, 2 -> 3 <- 1: acting on object 1 resamples 2 (which reads 0) and then 3 (which
    reads 2), so s0 -> s3' passes through a random intermediate. The Monte Carlo bound (R = 128)
    must agree with the exact sum over object 2's color within its sampling error."""
    dag = np.zeros((4, 4), dtype=bool)
    dag[2, 0] = dag[2, 1] = dag[3, 2] = dag[3, 1] = True
    env = ChemicalEnv(num_envs=16, num_objects=4, num_colors=3, graph=dag, seed=5)
    params = env.export_params()
    obs, act = _samples(env, 300, seed=2)
    c = 3
    colors = obs[:, 0::3].astype(np.int64)
    k, value = act // c, act % c

    def p3(first: np.ndarray) -> np.ndarray:
        """Exact p(color_3' | s with obj0 = first, a) for the samples acting on object 1."""
        s = colors.copy()
        s[:, 0] = first
        s[np.arange(len(s)), k] = value
        out = np.zeros((len(s), c))
        p2 = _cpt(params, 2, s)
        for c2 in range(c):
            s2 = s.copy()
            s2[:, 2] = c2
            out += p2[:, c2 : c2 + 1] * _cpt(params, 3, s2)
        return out

    exact = np.where(
        k == 1, _kl(p3(colors[:, 0]), np.mean([p3(np.full(len(k), v)) for v in range(c)], 0)), 0.0
    )
    estimates = [cmi_upper_bound(env, obs, act, replicas=128, seed=s)[9, 0] for s in range(4)]
    spread = np.std(estimates, ddof=1) / np.sqrt(len(estimates))
    assert exact.mean() > 1e-3  # the case is not degenerate
    # Monte Carlo error of the mean of 4 runs, plus the O(1/R) upward bias of a plug-in KL
    assert abs(np.mean(estimates) - exact.mean()) < 4 * spread + 0.05 * exact.mean()


@pytest.mark.parametrize("graph", ["chain", "full", "collider"])
def test_chemical_bound_is_zero_off_the_ground_truth(graph: str) -> None:
    env = ChemicalEnv(num_envs=16, num_objects=5, num_colors=3, graph=graph, seed=1)
    obs, act = _samples(env, 200, seed=0)
    bound = cmi_upper_bound(env, obs, act, replicas=8)
    truth = env.ground_truth_graph()
    assert bound.shape == truth.shape
    assert np.all(bound >= 0.0)
    assert np.all(bound[~truth] == 0.0), "a positive bound on a non-edge"
    colors = np.arange(0, 15, 3)
    # every true color edge and every action edge shows up on this much data
    cause_colors = truth[np.ix_(colors, colors)] & ~np.eye(5, dtype=bool)
    assert np.all(bound[np.ix_(colors, colors)][cause_colors] > 0.0)
    assert np.all(bound[colors, -1] > 0.0)


def test_physical_bound_hand_computed() -> None:
    """3 x 2 board, light obj0 at (0, 0), heavy obj1 at (1, 0), obj1 moves -x: it pushes obj0 off
    the board, so nothing moves. Had obj0 been at x = 2 (x = 1 is taken) or at y = 1, obj1 would
    have moved: each cause explains obj1.x' at odds 1/2 (bound log 2). Of the 10 actions, 9
    leave obj1.x at 1 (only obj1 +x changes it): bound -log 0.9."""
    env = PhysicalEnv(width=3, height=2, num_objects=2)
    obs = np.array([[0, 0, 1, 0]], dtype=np.float32)
    act = np.array([1 * 5 + 1])  # obj1, direction -x
    bound = cmi_upper_bound(env, obs, act)
    assert bound[2, 0] == pytest.approx(np.log(2))  # obj0.x -> obj1.x
    assert bound[2, 1] == pytest.approx(np.log(2))  # obj0.y -> obj1.x
    assert bound[2, 4] == pytest.approx(-np.log(0.9))  # action -> obj1.x
    assert bound[3, 0] == 0.0  # obj1.y stays 0 whatever obj0 does
    # obj1.x -> obj0.x: from x = 2 (the only other free value) obj1 just moves; obj0 stays at 0
    # either way
    assert bound[0, 2] == 0.0


def test_physical_bound_is_positive_only_on_edges_and_has_stderr() -> None:
    env = PhysicalEnv(num_envs=16, seed=0)
    obs, act = _samples(env, 2000, seed=0)
    bound, stderr = cmi_upper_bound(env, obs, act, return_stderr=True)
    truth = env.ground_truth_graph()
    assert np.all(bound[~truth] == 0.0)
    assert np.all(bound >= 0.0) and np.all(stderr >= 0.0)
    # cross-object edges are rare events: positive, with an error well below the value
    off = ~np.eye(10, 11, dtype=bool)
    assert np.all(bound[off] > 0.0)
    assert np.median(stderr[off] / bound[off]) < 0.5
    # the scripted policy makes positions predictable from the others: fitted weights are tighter
    fitted = cmi_upper_bound(env, obs, act, weights="fitted")
    assert np.all(fitted[~truth] == 0.0) and np.all(np.isfinite(fitted))
    assert fitted[off].mean() < 0.8 * bound[off].mean()


def test_bad_arguments() -> None:
    env = ChemicalEnv(num_envs=4, num_objects=3, num_colors=3, graph="chain")
    obs, act = _samples(env, 20, seed=0)
    with pytest.raises(TypeError, match="env"):
        cmi_upper_bound(object(), obs, act)
    with pytest.raises(ValueError, match="obs must have shape"):
        cmi_upper_bound(env, obs[:, :5], act)
    with pytest.raises(TypeError, match="actions"):
        cmi_upper_bound(env, obs, act.astype(np.float64))
    with pytest.raises(ValueError, match="actions must have shape"):
        cmi_upper_bound(env, obs, act[:5])
    with pytest.raises(ValueError, match="actions must lie"):
        cmi_upper_bound(env, obs, np.full(len(act), 9))
    with pytest.raises(ValueError, match="replicas"):
        cmi_upper_bound(env, obs, act, replicas=0)
    with pytest.raises(ValueError, match="weights"):
        cmi_upper_bound(env, obs, act, weights="learned")
    with pytest.raises(ValueError, match="at least 4"):
        cmi_upper_bound(env, obs[:3], act[:3], weights="fitted")
    bad = obs.copy()
    bad[0, 0] = 1.5
    with pytest.raises(ValueError, match="colors"):
        cmi_upper_bound(env, bad, act)
    with pytest.raises(ValueError, match="num_random_objects"):
        cmi_upper_bound(PhysicalEnv(num_random_objects=1), np.zeros((1, 12)), np.zeros(1, np.int64))
    phys = PhysicalEnv(width=3, height=2, num_objects=2)
    with pytest.raises(ValueError, match="two objects on one cell"):
        cmi_upper_bound(phys, np.array([[0, 0, 0, 0]], np.float32), np.zeros(1, np.int64))
