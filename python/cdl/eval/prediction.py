"""k-step prediction on in-distribution and out-of-distribution states (paper Sec. 4.3, App. D.2.2).

From ``num_starts`` (paper: 5K) held-out start states ``s_t`` a model rolls out its own
predictions under the TRUE action sequence ``a_t .. a_{t+K-1}`` (K = 5):
``s_hat_{t+k} = predict(s_hat_{t+k-1}, a_{t+k-1})`` with ``s_hat_t = s_t``, and is scored on the
true successors ``s_{t+k}``, k = 1..K, all from one held-out episode:

* ``accuracy`` (categorical variables; the paper's "mean accuracy" for chemical colors): the
  fraction of scored variables with ``s_hat^j_{t+k} == s^j_{t+k}``;
* ``log_likelihood`` (the paper's metric for manipulation): ``sum_j log p(s^j_{t+k} |
  s_hat_{t+k-1}, a_{t+k-1})`` over the scored variables, averaged over start states. For k = 1
  this is the ordinary one-step likelihood of the held-out transition.

Out-of-distribution states replace the *perturbed* variables of the start state by draws from
``N(0, sigma^2)`` and score only the other variables, which do not depend on them, so a model that
ignores the spurious inputs keeps its ID performance (App. D.2.2). The protocol per environment
(:func:`protocol_for`, from the environment's registry record):

* chemical: positions perturbed, colors scored by accuracy, sigma in {1, 10, 100, 1000};
  the 1-step figure uses sigma = 1000;
* physical: in-distribution only, every variable scored by accuracy;
* manipulation: markers (variables named ``mkr*``) perturbed with sigma = 1, the other variables
  scored by log-likelihood; a second setting (``"settings"`` of the result) moves ``rand`` out of
  its range and out of reach, on the start states where it stays out of reach (see
  :mod:`cdl.envs.manipulation.family`).

A protocol's further settings (:class:`~cdl.envs.registry.OODSetting`) are scored on the start
states each selects, ID and OOD on the same states: ``"settings": {name: {"num_starts",
"scored", "id", "ood"}}``.

The start states and the OOD noise come from one seeded generator and do not depend on the model,
so every method is scored on the same states, and evaluating twice gives the same numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
import torch

from cdl.envs.registry import OODSetting, PredictionProtocol
from cdl.models.base import DynamicsModel
from cdl.spec import VariableSpec

__all__ = [
    "PredictionProtocol",
    "Segments",
    "evaluate_prediction",
    "protocol_for",
    "sample_segments",
]

Metric = Literal["accuracy", "log_likelihood"]


def protocol_for(env_name: str, spec: VariableSpec) -> PredictionProtocol:
    """The paper's prediction protocol of the registered environment ``env_name``
    (:attr:`cdl.envs.EnvFamily.prediction_protocol`)."""
    from cdl.envs import get_family

    return get_family(env_name).prediction_protocol(spec)


@dataclass(frozen=True)
class Segments:
    """``n`` start states with the next ``K`` true actions and true successor states."""

    obs: npt.NDArray[np.float32]
    """``[n, d]`` start states."""
    actions: npt.NDArray[np.generic]
    """``[n, K]`` int64 or ``[n, K, n_a]`` float32 true actions."""
    targets: npt.NDArray[np.float32]
    """``[n, K, d]`` true states after each action."""
    index: npt.NDArray[np.int64] = field(repr=False)
    """Row of each start state in the arrays it was drawn from."""


def sample_segments(
    obs: npt.ArrayLike,
    action: npt.ArrayLike,
    next_obs: npt.ArrayLike,
    episode: npt.ArrayLike,
    *,
    num_starts: int = 5000,
    horizon: int = 5,
    seed: int = 0,
) -> Segments:
    """Draw start states with ``horizon`` following steps in the same episode (rows of one episode
    are consecutive and in time order). Without replacement; all valid starts if there are fewer
    than ``num_starts``. Raises ``ValueError`` if no episode is long enough."""
    o = np.asarray(obs, dtype=np.float32)
    a = np.asarray(action)
    nxt = np.asarray(next_obs, dtype=np.float32)
    ep = np.asarray(episode)
    n = o.shape[0]
    if o.ndim != 2 or nxt.shape != o.shape or a.shape[0] != n or ep.shape != (n,):
        raise ValueError(
            f"obs [n, d], action [n(, n_a)], next_obs [n, d] and episode [n] must agree; got "
            f"{o.shape}, {a.shape}, {nxt.shape}, {ep.shape}"
        )
    if horizon < 1 or num_starts < 1:
        raise ValueError(f"horizon and num_starts must be >= 1, got {horizon}, {num_starts}")
    # Row t is a valid start when rows t .. t + horizon - 1 belong to one episode.
    same = np.ones(max(0, n - horizon + 1), dtype=bool)
    for k in range(1, horizon):
        same &= ep[k : n - horizon + 1 + k] == ep[: n - horizon + 1]
    valid = np.flatnonzero(same)
    if valid.size == 0:
        raise ValueError(f"no episode has {horizon} consecutive steps among {n} transitions")
    rng = np.random.default_rng(seed)
    if valid.size > num_starts:
        valid = np.sort(rng.choice(valid, size=num_starts, replace=False))
    steps = valid[:, None] + np.arange(horizon)[None, :]
    return Segments(o[valid], a[steps], nxt[steps], valid.astype(np.int64))


def perturb(
    obs: npt.NDArray[np.float32],
    perturbed: Sequence[int],
    sigma: float,
    rng: np.random.Generator,
) -> npt.NDArray[np.float32]:
    """A copy of ``obs`` with the ``perturbed`` columns replaced by ``N(0, sigma^2)`` draws."""
    out = obs.copy()
    cols = list(perturbed)
    out[:, cols] = rng.normal(0.0, sigma, size=(obs.shape[0], len(cols))).astype(np.float32)
    return out


@torch.no_grad()
def kstep_scores(
    model: DynamicsModel,
    obs: npt.NDArray[np.float32],
    actions: npt.NDArray[np.generic],
    targets: npt.NDArray[np.float32],
    scored: Sequence[int],
    *,
    batch_size: int = 256,
) -> dict[str, list[float]]:
    """k = 1..K accuracy (over the scored categorical variables, if any) and log-likelihood (sum
    over the scored variables), averaged over start states."""
    spec = model.spec
    cat = [j for j in scored if spec[j].is_categorical]
    cols = list(scored)
    n, horizon = targets.shape[0], targets.shape[1]
    correct = np.zeros(horizon)
    loglik = np.zeros(horizon)
    was_training = model.training
    model.eval()
    try:
        for lo in range(0, n, batch_size):
            o = torch.from_numpy(obs[lo : lo + batch_size])
            a = torch.from_numpy(np.ascontiguousarray(actions[lo : lo + batch_size]))
            y = torch.from_numpy(targets[lo : lo + batch_size])
            pred = model.rollout(o, a)
            if cat:
                hit = pred[:, :, cat].round() == y[:, :, cat]
                correct += hit.double().mean(dim=2).sum(dim=0).numpy()
            prev = torch.cat([o[:, None], pred[:, :-1]], dim=1)
            for k in range(horizon):
                lp = model.log_prob(prev[:, k], a[:, k], y[:, k])[:, cols]
                loglik[k] += float(lp.double().sum())
    finally:
        model.train(was_training)
    out = {"log_likelihood": (loglik / n).tolist()}
    if cat:
        out["accuracy"] = (correct / n).tolist()
    return out


def evaluate_prediction(
    model: DynamicsModel,
    segments: Segments,
    protocol: PredictionProtocol,
    *,
    seed: int = 0,
) -> dict[str, object]:
    """ID and OOD k-step scores of ``model`` on ``segments`` under ``protocol``.

    Returns ``{"metric", "num_starts", "horizon", "protocol", "id": {metric: [K values]},
    "ood": {str(sigma): {metric: [K values]}}}``; the OOD noise for sigma number ``i`` comes
    from ``default_rng([seed, i])``.
    """
    out: dict[str, object] = {
        "metric": protocol.metric,
        "num_starts": int(segments.obs.shape[0]),
        "horizon": int(segments.targets.shape[1]),
        "protocol": protocol.to_dict(),
        "id": kstep_scores(
            model, segments.obs, segments.actions, segments.targets, protocol.scored
        ),
    }
    ood: dict[str, dict[str, list[float]]] = {}
    for i, sigma in enumerate(protocol.sigmas):
        start = perturb(segments.obs, protocol.perturbed, sigma, np.random.default_rng([seed, i]))
        ood[f"{sigma:g}"] = kstep_scores(
            model, start, segments.actions, segments.targets, protocol.scored
        )
    out["ood"] = ood
    if protocol.settings:
        out["settings"] = {
            setting.name: _setting_scores(model, segments, setting, seed, j)
            for j, setting in enumerate(protocol.settings)
        }
    return out


def _setting_scores(
    model: DynamicsModel, segments: Segments, setting: OODSetting, seed: int, index: int
) -> dict[str, object]:
    """ID and OOD k-step scores of one :class:`~cdl.envs.registry.OODSetting` on the start
    states it selects (the same states in both conditions)."""
    horizon = int(segments.targets.shape[1])
    keep = np.asarray(setting.select(segments.obs, horizon), dtype=bool)
    out: dict[str, object] = {"num_starts": int(keep.sum()), "scored": list(setting.scored)}
    if not keep.any():
        return out
    obs, actions, targets = segments.obs[keep], segments.actions[keep], segments.targets[keep]
    start = obs.copy()
    rng = np.random.default_rng([seed, 1_000 + index])
    start[:, list(setting.perturbed)] = setting.draw(obs, horizon, rng)
    out["id"] = kstep_scores(model, obs, actions, targets, setting.scored)
    out["ood"] = kstep_scores(model, start, actions, targets, setting.scored)
    return out
