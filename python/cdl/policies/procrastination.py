"""What a collection policy spends its steps on: the "procrastination" measure (Sec. 5.2.3).

The paper calls a curiosity agent procrastinating when it repeats the transitions with the
largest stochasticity (they keep the prediction error high) instead of exposing dependencies it
has not learned. On chemical the most stochastic transitions are interventions on objects with
many descendants (each descendant's colour is resampled within the step), so
:func:`choice_shares` reports, for a dataset with a factorised discrete action ``a = k * C + c``:

* ``object_share``: the share of steps intervening on each object ``k``;
* ``top_share``: the largest of them (``1 / N`` for a uniform policy);
* ``entropy``: the object choices' entropy over ``log N`` (1 uniform, 0 one object only);
* ``descendant_share``: the mean number of descendants of the intervened object over the
  largest number any object has (``procrastination`` on chemical: how much a policy favours
  the noisiest interventions), where the env publishes its DAG (``env.dag``, row = child).

On the manipulation layout (23 variables: eef, gripper, then mov, unm, rand, three markers;
Sec. 5.2.3 says the curiosity agent keeps moving ``mov``) it reports ``moves_mov``, the share of
steps that move the movable cube by more than 1 mm, and ``near_unm`` / ``near_rand``, the shares
of steps with the end-effector within ``NEAR`` (6 cm) of the unmovable / the randomly moving
cube, where contacts expose their edges.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cdl.data.dataset import TransitionDataset

__all__ = ["NEAR", "choice_shares"]

NEAR = 0.06
"""Distance (m) from a cube's centre within which the end-effector counts as touching it."""


def _descendants(dag: np.ndarray) -> np.ndarray:
    """Number of descendants of each object of a DAG (``dag[child, parent]``)."""
    n = dag.shape[0]
    reach = dag.T.astype(bool)  # reach[i, j]: i -> j
    for k in range(n):  # Floyd-Warshall closure
        reach |= reach[:, [k]] & reach[[k], :]
    return reach.sum(axis=1)


def choice_shares(data: TransitionDataset, env: Any) -> dict[str, Any]:
    """The module docstring's shares for ``data`` collected in ``env``; ``{}`` where the
    action is not discrete."""
    if len(data) == 0:
        return {}
    if not data.spec.action.is_discrete:
        return _manipulation_shares(data) if len(data.spec) == 23 else {}
    n = int(data.spec.action.n)
    objects = int(getattr(env, "num_objects", n))
    colors = n // objects if n % objects == 0 else 1
    obj = np.asarray(data.action) // colors
    share = np.bincount(obj, minlength=objects) / len(obj)
    nz = share[share > 0]
    out: dict[str, Any] = {
        "object_share": [round(float(s), 4) for s in share],
        "top_share": float(share.max()),
        "entropy": float(-(nz * np.log(nz)).sum() / np.log(objects)) if objects > 1 else 1.0,
    }
    dag = getattr(env, "dag", None)
    dag = dag() if callable(dag) else dag
    if dag is not None:
        desc = _descendants(np.asarray(dag))
        if desc.max() > 0:
            out["descendant_share"] = float(desc[obj].mean() / desc.max())
    return out


def _manipulation_shares(data: TransitionDataset) -> dict[str, Any]:
    obs, nxt = data.obs, data.next_obs
    eef = obs[:, 0:3]
    moved = np.linalg.norm(nxt[:, 5:8] - obs[:, 5:8], axis=1) > 1e-3
    return {
        "moves_mov": float(moved.mean()),
        "near_unm": float((np.linalg.norm(eef - obs[:, 8:11], axis=1) < NEAR).mean()),
        "near_rand": float((np.linalg.norm(eef - obs[:, 11:14], axis=1) < NEAR).mean()),
    }
