"""Adam steps on the Rust thread pool.

:func:`adam_step` applies one step of a :class:`torch.optim.Adam` with ``cdl._core.adam_step``
(both cores, the same update as torch's: no weight decay, AMSGrad or maximisation) and keeps the
state where torch keeps it (``optimizer.state[p]`` with ``step``, ``exp_avg`` and
``exp_avg_sq``). Checkpoints (``optimizer.state_dict()``) and resuming are therefore unchanged,
and a run may switch between this path and ``optimizer.step()`` at any update. Where the
optimizer or its parameters do not fit (another optimizer, weight decay, AMSGrad, a parameter
that is not a contiguous float32 CPU tensor), it calls ``optimizer.step()``.

On the paper's chemical network (482K parameters, 2 cores) it takes about half the time of
torch's fused CPU Adam on one thread (see ``BENCHMARKS.md``).

:class:`WeightAverage` keeps the uniform (Polyak-Ruppert) average of parameters over the
updates of a run's tail (``TrainConfig.average_weights_from``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

__all__ = [
    "FusedAdamStep",
    "WeightAverage",
    "adam_step",
    "fused_adam_step",
    "rust_adam_supports",
]


def _group_ok(group: Mapping[str, object]) -> bool:
    lr = group.get("lr")
    return (
        not group.get("amsgrad", False)
        and not group.get("maximize", False)
        and not group.get("differentiable", False)
        and not group.get("capturable", False)
        and group.get("weight_decay", 0) == 0
        and isinstance(lr, float | int)
    )


def _param_ok(p: torch.Tensor) -> bool:
    return p.is_cpu and p.dtype == torch.float32 and p.is_contiguous()


def rust_adam_supports(optimizer: torch.optim.Optimizer) -> bool:
    """Whether :func:`adam_step` runs ``optimizer``'s step in Rust (rather than calling
    ``optimizer.step()``): a plain :class:`torch.optim.Adam` over contiguous float32 CPU
    parameters."""
    return type(optimizer) is torch.optim.Adam and all(
        _group_ok(group) and all(_param_ok(p) for p in group["params"])
        for group in optimizer.param_groups
    )


def _state(optimizer: torch.optim.Optimizer, p: torch.Tensor) -> dict[str, torch.Tensor]:
    """``optimizer.state[p]``, created as torch creates it on a first step."""
    state = optimizer.state[p]
    if not state:
        state["step"] = torch.zeros((), dtype=torch.float32)
        state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    return state


def adam_step(
    optimizer: torch.optim.Optimizer,
    grads: Mapping[torch.Tensor, npt.NDArray[np.float32]] | None = None,
) -> None:
    """One step of ``optimizer`` (see the module docs).

    ``grads`` maps parameters to their gradients as float32 arrays of the parameter's shape
    (the fused CDL update hands them over this way without setting ``.grad``); by default each
    parameter's ``.grad`` is used. Parameters without a gradient are skipped, as torch skips
    them. Raises ValueError for a gradient of the wrong shape or dtype.
    """
    if not rust_adam_supports(optimizer):
        if grads is not None:
            for p, given in grads.items():
                grad = torch.from_numpy(np.ascontiguousarray(given, dtype=np.float32))
                p.grad = grad.to(p.device)
        optimizer.step()
        return
    from cdl import _core

    for group in optimizer.param_groups:
        chosen: list[tuple[torch.Tensor, np.ndarray]] = []
        for p in group["params"]:
            if grads is None:
                if p.grad is not None:
                    chosen.append((p, p.grad.detach().contiguous().numpy()))
                continue
            g = grads.get(p)
            if g is None:
                continue
            if not isinstance(g, np.ndarray) or g.dtype != np.float32:
                raise ValueError(f"grads must be float32 numpy arrays, got {type(g)}")
            if g.shape != p.shape:
                raise ValueError(
                    f"grads: a gradient of shape {g.shape} for a parameter of shape "
                    f"{tuple(p.shape)}"
                )
            chosen.append((p, g))
        if not chosen:
            continue
        states = [_state(optimizer, p) for p, _ in chosen]
        counters = [state["step"] for state in states]
        torch._foreach_add_(counters, 1.0)
        # Buffers by step count: a group's parameters normally share theirs, torch allows not.
        by_step: dict[int, list[tuple[np.ndarray, ...]]] = {}
        for (p, g), state, step in zip(chosen, states, torch.stack(counters).tolist(), strict=True):
            by_step.setdefault(int(step), []).append(
                (
                    p.detach().numpy(),
                    np.ascontiguousarray(g),
                    state["exp_avg"].numpy(),
                    state["exp_avg_sq"].numpy(),
                )
            )
        beta1, beta2 = group["betas"]
        for step, buffers in by_step.items():
            params, gs, exp_avgs, exp_avg_sqs = (list(x) for x in zip(*buffers, strict=True))
            _core.adam_step(
                params,
                gs,
                exp_avgs,
                exp_avg_sqs,
                step,
                float(group["lr"]),
                float(beta1),
                float(beta2),
                float(group["eps"]),
            )


@dataclass
class FusedAdamStep:
    """What a fused update (``cdl._core.FactoredNetwork.update``) needs to apply one Adam step
    itself: the moving averages of the parameters (float32 views of ``optimizer.state``, in the
    parameters' order), the step number this update takes and the group's hyper-parameters.
    Call :meth:`commit` once the step has been applied, to advance ``optimizer.state``'s step
    counters as ``optimizer.step()`` would."""

    exp_avgs: list[npt.NDArray[np.float32]]
    exp_avg_sqs: list[npt.NDArray[np.float32]]
    step: int
    lr: float
    beta1: float
    beta2: float
    eps: float
    counters: list[torch.Tensor]

    def commit(self) -> None:
        """Advance the step counters of the parameters by one."""
        torch._foreach_add_(self.counters, 1.0)


def fused_adam_step(
    optimizer: torch.optim.Optimizer, params: list[torch.Tensor]
) -> FusedAdamStep | None:
    """The Adam step of ``params`` for a fused update, or None where :func:`adam_step` would
    not run it in Rust or ``params`` are not one parameter group with one step count (then
    the caller hands gradients to :func:`adam_step`). The state is created as torch creates it
    on a first step; nothing else changes until :meth:`FusedAdamStep.commit`."""
    if not rust_adam_supports(optimizer):
        return None
    ids = {id(p) for p in params}
    groups = [g for g in optimizer.param_groups if any(id(p) in ids for p in g["params"])]
    if len(groups) != 1 or not ids <= {id(p) for p in groups[0]["params"]}:
        return None
    group = groups[0]
    states = [_state(optimizer, p) for p in params]
    counters = [state["step"] for state in states]
    steps = {float(c) for c in counters}
    if len(steps) != 1:
        return None
    beta1, beta2 = group["betas"]
    return FusedAdamStep(
        exp_avgs=[state["exp_avg"].numpy() for state in states],
        exp_avg_sqs=[state["exp_avg_sq"].numpy() for state in states],
        step=int(steps.pop()) + 1,
        lr=float(group["lr"]),
        beta1=float(beta1),
        beta2=float(beta2),
        eps=float(group["eps"]),
        counters=counters,
    )


class WeightAverage:
    """The uniform running average of a list of parameters (Polyak-Ruppert averaging).

    Sums are kept in float64, on the parameters' devices, so the average of many float32
    snapshots is exact to float32 rounding whatever their number. :attr:`state` (sums, as CPU
    tensors, and count) goes into checkpoints and is restored by assigning it (onto the sums'
    devices), so that a resumed run averages exactly what an uninterrupted one would.
    """

    def __init__(self, params: Sequence[torch.Tensor]) -> None:
        self._sums = [torch.zeros(p.shape, dtype=torch.float64, device=p.device) for p in params]
        self.count = 0
        """Number of snapshots added."""

    @torch.no_grad()
    def add(self, params: Sequence[torch.Tensor]) -> None:
        """Add one snapshot of ``params`` (same shapes and order as at construction)."""
        if len(params) != len(self._sums):
            raise ValueError(f"expected {len(self._sums)} parameters, got {len(params)}")
        for total, p in zip(self._sums, params, strict=True):
            total.add_(p.detach())
        self.count += 1

    def average(self) -> list[torch.Tensor]:
        """The mean of the snapshots, in the parameters' shapes, as float32."""
        if self.count == 0:
            raise ValueError("no snapshot has been added to the average")
        return [(total / self.count).to(torch.float32) for total in self._sums]

    @property
    def state(self) -> dict[str, object]:
        return {"sums": [t.to("cpu", copy=True) for t in self._sums], "count": self.count}

    @state.setter
    def state(self, value: Mapping[str, object]) -> None:
        sums = value["sums"]
        assert isinstance(sums, list) and len(sums) == len(self._sums)
        for total, saved in zip(self._sums, sums, strict=True):
            total.copy_(saved)
        count = value["count"]
        assert isinstance(count, int)
        self.count = count
