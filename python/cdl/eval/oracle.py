"""Upper bounds on the true CMI of an environment's mechanism: which edges are detectable at all.

CDL keeps the edge ``s_i -> s_j'`` iff its CMI estimate reaches the threshold epsilon. The CMI of
the *mechanism* under a data distribution is

    CMI_ij = E_(s,a) [ KL( p(s_j' | s, a) || sum_c p(s_i = c | s_-i, a) p(s_j' | s_(i<-c), a) ) ],

where ``s_(i<-c)`` is ``s`` with ``s_i`` set to ``c``. The mixture weights are the data's own
conditional of ``s_i``, which is not known in closed form. But for fixed ``(s_-i, a)`` that
mixture is the distribution ``m`` minimising ``E_(s_i) KL(p(s_j' | s, a) || m)`` (Gibbs'
inequality), so *any* other weights ``w(c | s_-i, a)`` give an upper bound. :func:`cmi_upper_bound`
uses the mechanism's exact conditionals on the ``(s, a)`` pairs of a dataset, with either weights

* ``"uniform"``: uniform over the values of ``s_i`` that keep the state valid; or
* ``"fitted"``: a multinomial logistic regression of ``s_i`` on the other categorical variables
  and the action (one-hot), cross-fitted (fit on one half of the pairs, evaluated on the other,
  and the other way round, so the weights never see the ``s_i`` they are evaluated on), mixed
  with 1% of the uniform weights to keep every value possible. The closer the weights are to
  the data's conditional, the tighter the bound; it stays an upper bound whatever they are.

Then:

* an edge whose bound is below epsilon cannot be recovered at that threshold by any consistent
  CMI estimator on this data distribution (a learner is not at fault for missing it);
* an edge whose bound is far above epsilon but whose learned score is below it points at the
  learner (too little training, too little capacity).

Supported mechanisms:

* :class:`cdl.envs.ChemicalEnv`: colors (``p(s_j' | s, a)`` is Monte Carlo over ``replicas``
  draws of the resampled ancestors of ``j``, Rao-Blackwellised through ``j``'s exact conditional
  probability table, with common random numbers across the values of ``s_i``). Positions are
  i.i.d. noise that no mechanism reads, so every entry in a position row or column except the
  diagonal is exactly 0.
* :class:`cdl.envs.PhysicalEnv` without distractors: the step is deterministic, so
  ``KL = -log(weight of the valid values c that give the same s_j')``, exact.

The action column mixes over all actions, with the same two choices of weights (the fitted ones
from the state). The Monte Carlo estimate of a KL is biased upwards (KL is jointly convex), so it
errs on the side of a larger bound: an edge it puts below epsilon is below it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["cmi_upper_bound"]


def cmi_upper_bound(
    env: Any,
    obs: npt.ArrayLike,
    actions: npt.ArrayLike,
    *,
    replicas: int = 32,
    seed: int = 0,
    chunk_size: int = 65_536,
    weights: str = "uniform",
    return_stderr: bool = False,
) -> npt.NDArray[np.float64] | tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Upper bound ``(d, d + 1)`` (row = effect, column = cause, last column = the action) on the
    true CMI of ``env``'s mechanism, averaged over the ``(obs, actions)`` pairs (e.g. a random
    sample of a training dataset's transitions). See the module docstring for the bound.

    Args:
        env: a :class:`~cdl.envs.ChemicalEnv` or a :class:`~cdl.envs.PhysicalEnv` (without
            distractors) whose mechanism produced the data; only its parameters are used.
        obs: float ``[M, d]`` states.
        actions: int ``[M]`` discrete actions.
        replicas: Monte Carlo draws per (state, action, value) for the chemical env's stochastic
            resampling (ignored for the deterministic physical env).
        seed: seeds the Monte Carlo draws.
        chunk_size: at most this many envs are stepped at once (memory).
        weights: the mixture weights over the values of a cause, ``"uniform"`` or ``"fitted"``
            (see the module docstring; fitted needs ``M >= 4``).
        return_stderr: also return the standard error of each entry over the ``M`` pairs (a
            bound of 0.008 +- 0.0005 is below epsilon 0.01 with confidence; one of 0.009 +-
            0.002 is not).

    Returns:
        The bound, or ``(bound, stderr)`` with ``return_stderr``.
    """
    from cdl.envs import ChemicalEnv, PhysicalEnv

    if not isinstance(env, (ChemicalEnv, PhysicalEnv)):
        raise TypeError(f"env must be a ChemicalEnv or a PhysicalEnv, got {type(env).__name__}")
    d = len(env.variables)
    states = np.asarray(obs)
    if not np.issubdtype(states.dtype, np.number):
        raise TypeError(f"obs must be numeric, got dtype {states.dtype}")
    if states.ndim != 2 or states.shape[1] != d or states.shape[0] == 0:
        raise ValueError(f"obs must have shape [M, {d}] with M >= 1, got {states.shape}")
    acts = np.asarray(actions)
    if not np.issubdtype(acts.dtype, np.integer):
        raise TypeError(f"actions must be integers, got dtype {acts.dtype}")
    if acts.shape != (states.shape[0],):
        raise ValueError(f"actions must have shape [{states.shape[0]}], got {acts.shape}")
    per_object = 5 if isinstance(env, PhysicalEnv) else env.num_colors
    num_actions = env.num_objects * per_object
    if acts.min() < 0 or acts.max() >= num_actions:
        raise ValueError(
            f"actions must lie in [0, {num_actions}), got [{acts.min()}, {acts.max()}]"
        )
    for name, value, low in (("replicas", replicas, 1), ("chunk_size", chunk_size, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if weights not in ("uniform", "fitted"):
        raise ValueError(f"weights must be 'uniform' or 'fitted', got {weights!r}")
    if weights == "fitted" and states.shape[0] < 4:
        raise ValueError(f"weights='fitted' needs at least 4 pairs, got {states.shape[0]}")
    states = np.ascontiguousarray(states, dtype=np.float32)
    acts = acts.astype(np.int64)
    mixing = _Weights(env, states, acts, num_actions, weights, seed)
    if isinstance(env, PhysicalEnv):
        if env.num_random_objects:
            raise ValueError(
                "cmi_upper_bound needs a deterministic PhysicalEnv (num_random_objects=0), got "
                f"num_random_objects={env.num_random_objects}"
            )
        per_sample = _physical_bound(env, states, acts, chunk_size, mixing)
    else:
        per_sample = _chemical_bound(env, states, acts, replicas, seed, chunk_size, mixing)
    m = states.shape[0]
    mean = per_sample.mean(0, dtype=np.float64)
    if not return_stderr:
        return mean
    stderr = (
        per_sample.std(0, ddof=1, dtype=np.float64) / np.sqrt(m)
        if m > 1
        else np.full_like(mean, np.inf)
    )
    return mean, stderr


class _Weights:
    """Mixture weights ``w(c | s_-i, a)`` per cause (a state variable or the action), ``[M, C]``
    over the cause's values, zero where ``valid`` is False and summing to 1 over each row."""

    def __init__(
        self,
        env: Any,
        states: npt.NDArray[np.float32],
        acts: npt.NDArray[np.int64],
        num_actions: int,
        kind: str,
        seed: int,
    ) -> None:
        self.kind = kind
        variables = list(env.variables)
        self.categorical = [i for i, v in enumerate(variables) if v.is_categorical]
        self.classes = [v.num_classes for v in variables]
        self.states, self.acts = states, acts
        self.num_actions = num_actions
        order = np.random.default_rng(seed).permutation(len(states))
        self.folds = (np.sort(order[0::2]), np.sort(order[1::2]))

    def _features(self, exclude: int | None) -> npt.NDArray[np.float32]:
        """One-hot of every categorical state variable but ``exclude``, and of the action
        (``exclude = None`` leaves the action out instead)."""
        blocks = [
            np.eye(self.classes[i], dtype=np.float32)[self.states[:, i].astype(np.int64)]
            for i in self.categorical
            if i != exclude
        ]
        if exclude is not None:
            blocks.append(np.eye(self.num_actions, dtype=np.float32)[self.acts])
        return np.concatenate(blocks, axis=1)

    def __call__(self, cause: int | None, valid: npt.NDArray[np.bool_]) -> npt.NDArray[np.float64]:
        """Weights for state variable ``cause`` (``None``: the action), given which values are
        valid per pair (``[M, C]``)."""
        uniform = valid / valid.sum(1, keepdims=True)
        if self.kind == "uniform":
            return uniform
        from sklearn.linear_model import LogisticRegression

        target = self.acts if cause is None else self.states[:, cause].astype(np.int64)
        x = self._features(cause)
        fitted = np.zeros(valid.shape)
        for fit, apply in (self.folds, self.folds[::-1]):
            labels = np.unique(target[fit])
            if len(labels) == 1:
                fitted[np.ix_(apply, labels)] = 1.0
                continue
            clf = LogisticRegression(max_iter=500).fit(x[fit], target[fit])
            fitted[np.ix_(apply, clf.classes_)] = clf.predict_proba(x[apply])
        fitted *= valid
        total = fitted.sum(1, keepdims=True)
        fitted = np.where(total > 0, fitted / np.where(total > 0, total, 1.0), uniform)
        return 0.99 * fitted + 0.01 * uniform


# --------------------------------------------------------------------------------- physical
def _physical_bound(
    env: Any,
    states: npt.NDArray[np.float32],
    acts: npt.NDArray[np.int64],
    chunk_size: int,
    mixing: _Weights,
) -> npt.NDArray[np.float32]:
    """Per-sample bound ``[M, d, d + 1]``."""
    from cdl.envs import PhysicalEnv

    m, d = states.shape
    n = d // 2
    sizes = np.array([env.width, env.height] * n)
    cells = states.reshape(m, n, 2).astype(np.int64)
    distinct = (cells[:, :, None, :] != cells[:, None, :, :]).any(-1) | np.eye(n, dtype=bool)
    if not distinct.all():
        raise ValueError("obs has two objects on one cell: not a valid physical state")
    sim = PhysicalEnv(
        num_envs=min(chunk_size, m),
        width=env.width,
        height=env.height,
        num_objects=n,
        weights=env.weights[:n],
    )

    def step(s: npt.NDArray[np.float32], a: npt.NDArray[np.int64]) -> npt.NDArray[np.float32]:
        return _step_chunks(sim, s, a)

    actual = step(states, acts)
    bound = np.zeros((m, d, d + 1), dtype=np.float32)
    for v in range(d):
        obj, axis = divmod(v, 2)
        values = int(sizes[v])
        valid = np.zeros((m, values), dtype=bool)
        agree = np.zeros((m, values, d), dtype=bool)
        for c in range(values):
            moved = cells[:, obj].copy()
            moved[:, axis] = c
            ok = ~((cells == moved[:, None, :]).all(-1) & (np.arange(n) != obj)).any(1)
            cf = states.copy()
            cf[:, v] = c
            cf[~ok] = states[~ok]  # stays valid; weighted 0 below
            agree[:, c] = step(cf, acts) == actual
            valid[:, c] = ok
        w = mixing(v, valid)
        bound[:, :, v] = _neg_log_agreement(w, agree)
    num_actions = 5 * n
    agree = np.stack(
        [step(states, np.full(m, a, dtype=np.int64)) == actual for a in range(num_actions)], 1
    )
    w = mixing(None, np.ones((m, num_actions), dtype=bool))
    bound[:, :, d] = _neg_log_agreement(w, agree)
    return bound


def _neg_log_agreement(
    w: npt.NDArray[np.float64], agree: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """``-log sum_c w_c [outcome_c == actual]`` per pair and effect (``w`` ``[M, C]``, ``agree``
    ``[M, C, d]``), written as ``1 - disagreeing mass`` so that it is exactly 0 when every value
    agrees."""
    return -np.log1p(-np.einsum("mc,mcd->md", w, ~agree))


def _step_chunks(
    sim: Any,
    states: npt.NDArray[np.float32],
    acts: npt.NDArray[np.int64],
    seeds: npt.NDArray[np.int64] | None = None,
) -> npt.NDArray[np.float32]:
    """``states`` stepped once with ``acts`` through ``sim`` (a padded batch per chunk); with
    ``seeds``, row ``r``'s env is reseeded with ``seeds[r]`` first (common random numbers)."""
    size = sim.num_envs
    out = np.empty_like(states)
    for start in range(0, len(states), size):
        rows = slice(start, start + size)
        k = len(states[rows])
        pad = np.zeros(size, dtype=np.int64)
        pad[:k] = np.arange(k)
        if seeds is not None:
            sim.reset(seed=[int(x) for x in seeds[rows][pad]])
        sim.set_state(states[rows][pad])
        out[rows] = sim.step(acts[rows][pad])[0][:k]
    return out


# --------------------------------------------------------------------------------- chemical
def _chemical_bound(
    env: Any,
    states: npt.NDArray[np.float32],
    acts: npt.NDArray[np.int64],
    replicas: int,
    seed: int,
    chunk_size: int,
    mixing: _Weights,
) -> npt.NDArray[np.float32]:
    """Per-sample bound ``[M, d, d + 1]``."""
    import torch

    from cdl.envs import ChemicalEnv

    params = env.export_params()
    n, c = env.num_objects, env.num_colors
    m, d = states.shape
    dag = params["dag"].astype(bool)  # [child, parent]
    w1 = torch.from_numpy(params["w1"] * np.repeat(dag, c, axis=1)[:, None, :])  # parents only
    b1, w2, b2 = (torch.from_numpy(params[k]) for k in ("b1", "w2", "b2"))
    colors = states[:, 0::3].astype(np.int64)
    if (colors != states[:, 0::3]).any() or colors.min() < 0 or colors.max() >= c:
        raise ValueError(f"obs colors must be integers in [0, {c})")
    per_chunk = max(1, chunk_size // replicas)
    sim = ChemicalEnv.from_params(params, num_envs=min(per_chunk, m) * replicas)
    base_seed = np.random.default_rng(seed).integers(0, 2**62, size=m)

    resampled = _descendants(dag)  # [k, j]: acting on k resamples j
    seeds = (base_seed[:, None] + np.arange(replicas)[None, :]).reshape(-1)

    def distributions(s: npt.NDArray[np.float32], a: npt.NDArray[np.int64]) -> torch.Tensor:
        """``p(color_j' | s, a)`` for every object ``j``: ``[M, N, C]``, float64. Replica ``r``
        of pair ``p`` always uses the same env seed (common random numbers)."""
        new_all = _step_chunks(sim, np.repeat(s, replicas, axis=0), np.repeat(a, replicas), seeds)[
            :, 0::3
        ].astype(np.int64)
        out = torch.empty(m, n, c, dtype=torch.float64)
        for start in range(0, m, per_chunk):
            rows = slice(start, start + per_chunk)
            k = len(s[rows])
            new = torch.from_numpy(new_all[start * replicas : (start + k) * replicas])
            point = torch.nn.functional.one_hot(new, c)
            hidden = torch.relu(
                torch.einsum("bi,jhi->bjh", point.reshape(len(new), n * c).float(), w1) + b1
            )
            probs = torch.softmax(torch.einsum("bjh,jch->bjc", hidden, w2) + b2, dim=-1).double()
            # an object that is not resampled keeps (or is set to) a known color
            keep = torch.from_numpy(np.repeat(resampled[a[rows] // c], replicas, axis=0))
            probs = torch.where(keep[:, :, None], probs, point.double())
            out[rows] = probs.reshape(k, replicas, n, c).mean(1)
        return out

    bound = np.zeros((m, d, d + 1), dtype=np.float32)
    rows_of = np.arange(n) * 3
    for i in range(n):
        per_value = []
        for value in range(c):
            cf = states.copy()
            cf[:, 3 * i] = value
            per_value.append(distributions(cf, acts))
        stacked = torch.stack(per_value, 1)  # [M, C(value), N, C]
        actual = stacked[torch.arange(m), torch.from_numpy(colors[:, i])]
        w = torch.from_numpy(mixing(3 * i, np.ones((m, c), dtype=bool)))
        bound[:, rows_of, 3 * i] = _kl(actual, _mixture(w, stacked, actual)).numpy()
    per_action = [distributions(states, np.full(m, a, dtype=np.int64)) for a in range(n * c)]
    stacked = torch.stack(per_action, 1)
    actual = stacked[torch.arange(m), torch.from_numpy(acts)]
    w = torch.from_numpy(mixing(None, np.ones((m, n * c), dtype=bool)))
    bound[:, rows_of, d] = _kl(actual, _mixture(w, stacked, actual)).numpy()
    # positions: redrawn i.i.d. every step and read by no mechanism; the diagonal of a position
    # is irrelevant (present by assumption), the rest is exactly 0
    return bound


def _mixture(w: Any, stacked: Any, actual: Any) -> Any:
    """``sum_v w_v stacked_v`` (``[M, V]``, ``[M, V, N, C]``) as ``actual + sum_v w_v (stacked_v -
    actual)``: exactly ``actual`` when no value changes anything (common random numbers), so a
    non-edge gets exactly 0."""
    import torch

    return actual + torch.einsum("mv,mvjc->mjc", w, stacked - actual[:, None])


def _kl(p: Any, q: Any) -> Any:
    """``KL(p || q)`` over the last axis (0 log 0 = 0)."""
    import torch

    ratio = torch.where(p > 0, p / q.clamp_min(1e-300), torch.ones_like(p))
    return (p * torch.log(ratio)).sum(-1)


def _descendants(dag: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """``out[k, j]``: ``j`` is a strict descendant of ``k`` (``dag[child, parent]``)."""
    n = len(dag)
    reach = dag.T.copy()  # reach[p, c]: c is a child of p
    for _ in range(n):
        reach = reach | (reach.astype(np.int64) @ dag.T.astype(np.int64) > 0)
    return reach & ~np.eye(n, dtype=bool)
