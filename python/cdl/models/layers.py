"""Vectorised building blocks for factored dynamics models (CDL, Reg, Modular).

A factored model predicts each of ``J`` output variables ``s_j'`` from per-input features: one
feature extractor ``f_j^i`` per (output ``j``, input ``i``) pair, for the ``d`` state variables and
the action (``S = d + 1`` input *slots*). All ``J x S`` extractors and all ``J`` predictive
networks ``q_j`` are stored as stacked weight tensors and applied with batched matrix products, so
a forward pass has no Python loop over variables, inputs or masks.

Layout: tensors here are *batch-last*. Encoded inputs of a group of ``m`` inputs of width ``k``
are ``[m, k, N]``, features are ``[S, J, d_f, N]``, per-variable network activations are
``[J, width, N]``. With the batch innermost, the max over inputs (a reduction over the outermost
axis) and the per-variable layers (``torch.baddbmm`` over ``J``) need no transposes, and ``N`` can
hold several masked variants of a batch side by side.

Inputs are grouped by encoding: categorical variables with the same number of classes (one-hot),
continuous variables (width 1), and the action (one-hot for discrete, the vector for continuous).
Slot ``s`` of the feature tensor is input ``input_of_slot[s]`` (``d`` = the action); a
``(J, d + 1)`` mask in graph column order is turned into slot order with
:meth:`InputEncoder.to_slots`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cdl.spec import VariableSpec

__all__ = [
    "InputEncoder",
    "PerInputFeatures",
    "PerVariableMLP",
    "VariableHeads",
    "gumbel_noise",
    "masked_max",
    "straight_through_gumbel",
]


@dataclass(frozen=True)
class _Group:
    inputs: tuple[int, ...]  # input indices (d = the action)
    width: int
    categorical: bool  # one-hot encoded (categorical state or discrete action)


class InputEncoder(nn.Module):
    """Encodes ``(obs [N, d], action)`` into per-group tensors ``[m, k, N]`` (batch last)."""

    _slot_of_input: Tensor
    _input_of_slot: Tensor
    input_loc: Tensor
    input_scale: Tensor

    def __init__(self, spec: VariableSpec) -> None:
        super().__init__()
        self.spec = spec
        d = len(spec)
        keyed: dict[tuple[bool, int], list[int]] = {}
        for i, v in enumerate(spec.state):
            keyed.setdefault((v.is_categorical, v.input_size), []).append(i)
        groups = [_Group(tuple(ix), k, cat) for (cat, k), ix in keyed.items()]
        groups.append(_Group((d,), spec.action.input_size, spec.action.is_discrete))
        self.groups: tuple[_Group, ...] = tuple(groups)
        order = [i for g in self.groups for i in g.inputs]
        self.input_of_slot: tuple[int, ...] = tuple(order)
        slot_of_input = [0] * (d + 1)
        for s, i in enumerate(order):
            slot_of_input[i] = s
        self.register_buffer("_slot_of_input", torch.tensor(slot_of_input), persistent=False)
        self.register_buffer("_input_of_slot", torch.tensor(order), persistent=False)
        for n, g in enumerate(self.groups[:-1]):
            self.register_buffer(f"_idx{n}", torch.tensor(g.inputs), persistent=False)
        # Standardisation of continuous state inputs, ``(x - loc) / scale`` (identity for
        # categorical variables); set from training data by :meth:`set_normalization`.
        self.register_buffer("input_loc", torch.zeros(d))
        self.register_buffer("input_scale", torch.ones(d))

    def set_normalization(self, loc: Tensor, scale: Tensor) -> None:
        """Standardise continuous inputs as ``(x - loc) / scale`` (``[d]`` each, per variable;
        entries of categorical variables are ignored)."""
        self.input_loc.copy_(loc)
        self.input_scale.copy_(scale)

    @property
    def num_slots(self) -> int:
        return len(self.spec) + 1

    def state_index(self, group: int) -> Tensor:
        """State-variable indices (int64) of state group ``group``."""
        return getattr(self, f"_idx{group}")

    def to_slots(self, mask: Tensor) -> Tensor:
        """A ``[..., d + 1]`` mask in graph column order -> ``[S, ...]`` in slot order.

        Returns ``mask[..., input_of_slot]`` with the slot axis moved first, e.g. a
        ``(J, d + 1)`` parent mask becomes the ``[S, J]`` mask of :func:`masked_max`.
        """
        return mask[..., self._input_of_slot].movedim(-1, 0)

    def encode_state(self, obs: Tensor) -> list[Tensor]:
        """State groups of ``obs [N, d]`` as ``[m, k, N]`` tensors (categorical one-hot)."""
        out = []
        for n, g in enumerate(self.groups[:-1]):
            idx = self.state_index(n)
            x = obs[:, idx].T  # [m, N]
            if g.categorical:
                out.append(F.one_hot(x.long(), g.width).to(obs.dtype).permute(0, 2, 1))
            else:
                loc, scale = self.input_loc[idx, None], self.input_scale[idx, None]
                out.append(((x - loc) / scale).unsqueeze(1))
        return out

    def encode_action(self, action: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """The action group ``[1, n, N]``: one-hot of a discrete ``[N]`` action, or ``[N, n]``."""
        if self.spec.action.is_discrete:
            return F.one_hot(action.long(), self.spec.action.n).to(dtype).T.unsqueeze(0)
        return action.to(dtype).T.unsqueeze(0)

    def encode(self, obs: Tensor, action: Tensor) -> list[Tensor]:
        return [*self.encode_state(obs), self.encode_action(action, obs.dtype)]


def _bound(fan_in: int) -> float:
    """Half-width of the uniform initialisation of a layer with ``fan_in`` inputs."""
    return 1.0 / math.sqrt(max(1, fan_in))


def _uniform(shape: Sequence[int], fan_in: int) -> nn.Parameter:
    bound = _bound(fan_in)
    return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))


class PerInputFeatures(nn.Module):
    """All feature extractors ``f_j^i`` (``J`` outputs x ``S`` inputs) as stacked weights.

    ``hidden`` lists the extractors' hidden widths (the paper: ``[]``, a linear map; the authors'
    release: ``[64, 64]``); ReLU between layers, none after the last. ``forward(groups)`` takes
    :class:`InputEncoder` groups and returns features ``[S, J, feature_dim, N]`` in slot order.
    """

    _slot_start: Tensor

    def __init__(
        self,
        encoder: InputEncoder,
        num_outputs: int,
        feature_dim: int,
        hidden: Sequence[int] = (),
    ) -> None:
        super().__init__()
        self.num_outputs = num_outputs
        self.feature_dim = feature_dim
        widths = [*hidden, feature_dim]
        first = widths[0]
        # First layer in the fused kernel's layout: weight [J, K, first] over the K encoded
        # input columns (slot order), bias [J, S, first]; the kernel reads them as they are.
        # A one-hot input selects one weight column: its fan-in is 1, whatever the number of
        # classes. Zero biases, so that every input's features start equally spread and each
        # input holds the max in about 1 / S of the dimensions.
        columns = [g.width for g in encoder.groups for _ in g.inputs]
        self.weight = nn.Parameter(torch.empty(num_outputs, sum(columns), first))
        self.bias = nn.Parameter(torch.zeros(num_outputs, encoder.num_slots, first))
        self._group_slots: list[tuple[int, int, int, int]] = []  # slot0, m, column0, width
        slot0 = column0 = 0
        with torch.no_grad():
            for g in encoder.groups:
                m = len(g.inputs)
                bound = _bound(1 if g.categorical else g.width)
                self.weight[:, column0 : column0 + m * g.width].uniform_(-bound, bound)
                self._group_slots.append((slot0, m, column0, g.width))
                slot0, column0 = slot0 + m, column0 + m * g.width
        widths_t = torch.tensor([0, *itertools.accumulate(columns)], dtype=torch.int64)
        self.register_buffer("_slot_start", widths_t, persistent=False)
        s = encoder.num_slots
        self.hidden_w = nn.ParameterList()
        self.hidden_b = nn.ParameterList()
        for w_in, w_out in itertools.pairwise(widths):
            self.hidden_w.append(_uniform((s * num_outputs, w_out, w_in), w_in))
            self.hidden_b.append(_uniform((s * num_outputs, w_out, 1), w_in))

    @property
    def linear(self) -> bool:
        """True for linear extractors (the paper's ``[]``), which the fused kernel computes."""
        return len(self.hidden_w) == 0

    def _fused(self, x: Tensor) -> bool:
        """Whether the fused Rust kernel pools these inputs (``x``, one of the groups): linear
        extractors, inputs and weights float32 CPU tensors. The one test behind :meth:`pool`,
        :meth:`pool_zeroed` and :meth:`pool_each_dropped`; otherwise (a cuda model, say) they
        take the tensor formulation, so the kernel never sees a tensor off the CPU."""
        return (
            self.linear
            and x.device.type == "cpu"
            and x.dtype == torch.float32
            and self.weight.device.type == "cpu"
        )

    def pool(
        self, groups: Sequence[Tensor], mask: Tensor | None = None, repeats: int = 1
    ) -> Tensor:
        """``masked_max(self(groups), mask)`` -> ``[J, feature_dim, N]``, without materialising
        the ``[S, J, f, N]`` features when the extractors are linear and on the CPU.

        ``mask`` (True = use the input, slot order) is ``None``, ``[S, J]`` or ``[S, J, N]``.
        With ``repeats > 1`` the batch of ``groups`` is used ``repeats`` times side by side
        (``N = repeats x`` its size, e.g. several masks of one batch); extractors with hidden
        layers then compute the features once. The fused kernel computes each feature from the
        non-zero inputs on the fly and keeps only the running max; it returns the same values
        as the tensor formulation.
        """
        x0 = groups[0]
        if not self._fused(x0):
            return masked_max(self(groups).repeat(1, 1, 1, repeats), mask)
        if repeats > 1:
            groups = [g.repeat(1, 1, repeats) for g in groups]
            x0 = groups[0]
        n = x0.shape[-1]
        s = sum(g.shape[0] for g in groups)
        j = self.num_outputs
        x, w, b, slot_start = self._kernel_inputs(groups)
        if mask is None:
            mask_n = torch.ones(n, j, s, dtype=torch.bool)
        elif mask.ndim == 2:
            mask_n = mask.T.unsqueeze(0).expand(n, j, s).contiguous()
        else:
            mask_n = mask.permute(2, 1, 0).contiguous()
        input_grad = torch.tensor(
            [g.requires_grad for g in groups for _ in range(g.shape[0])], dtype=torch.bool
        )
        out = _FusedMaxFeatures.apply(x, w, b, mask_n, slot_start, input_grad)
        return out.transpose(1, 2)  # [J, F, N]

    def pool_zeroed(self, groups: Sequence[Tensor], mask: Tensor) -> Tensor:
        """``max_i mask_i * f^i`` -> ``[J, feature_dim, N]``: a masked input contributes exactly 0
        (Reg's pooling), with the gradient of that product for the mask too.

        ``mask`` (slot order, values 0 or 1 forward; e.g. a straight-through sample) is ``[S, J]``
        or ``[S, J, N]``. The tensor formulation is ``(features * mask).amax(0)``, whose gradient
        splits a tie evenly: where 0 (a masked input) is the max, each of the ``n`` masked inputs
        of that output gets ``grad * f^i / n``. On the CPU with linear extractors the fused kernel
        computes the same values and gradients without materialising the features: the max runs
        over the kept inputs plus a zero-width slot that stands for every masked one, and the
        masked inputs' share of the gradient is one batched product with the weights.
        """
        x0 = groups[0]
        n = x0.shape[-1]
        if mask.ndim == 2:
            mask = mask[:, :, None].expand(*mask.shape, n)
        if not self._fused(x0):
            return (self(groups) * mask[:, :, None, :]).amax(dim=0)
        x, w, b, slot_start = self._kernel_inputs(groups)
        input_grad = torch.tensor(
            [g.requires_grad for g in groups for _ in range(g.shape[0])], dtype=torch.bool
        )
        out = _FusedZeroedMax.apply(x, w, b, mask, slot_start, input_grad)
        return out.transpose(1, 2)  # [J, F, N]

    def pool_each_dropped(self, groups: Sequence[Tensor]) -> Tensor:
        """Pooled features with nothing dropped and with each input dropped in turn.

        Returns ``[J, feature_dim, (S + 1) * N]``: block 0 (the first ``N`` columns) uses every
        input, block ``1 + s`` every input but slot ``s``. The max over all inputs but ``s`` is
        the largest feature unless slot ``s`` holds it, then the second largest, so one top-2
        pass gives all ``S + 1`` variants. No gradient flows (this serves CMI estimation).
        """
        with torch.no_grad():
            if self._fused(groups[0]):
                from cdl import _core

                x, w, b, slot_start = self._kernel_inputs(groups)
                blocks = torch.from_numpy(
                    _core.max_features_dropped(
                        x.numpy(), w.detach().numpy(), b.detach().numpy(), slot_start.numpy()
                    )
                )  # [J, S + 1, N, F], viewed as [J, F, (S + 1) * N]
                j, variants, n, f = blocks.shape
                return blocks.view(j, variants * n, f).transpose(1, 2)
            values, index = self(groups).topk(2, dim=0)  # [2, J, F, N]
            top, second, arg = values[0:1], values[1:2], index[0:1]
            slots = sum(g.shape[0] for g in groups)
            slot_ids = torch.arange(slots, device=top.device).view(slots, 1, 1, 1)
            dropped = torch.where(arg == slot_ids, second, top)  # [S, J, F, N]
            rest = dropped.permute(1, 2, 0, 3).reshape(*top.shape[1:3], -1)
            return torch.cat([top[0], rest], dim=2)

    def _kernel_inputs(self, groups: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Inputs ``x [N, K]``, weights ``w [J, K, F]``, ``b [J, S, F]`` and slot columns of
        the fused kernel (the parameters themselves: they are stored in its layout)."""
        n = groups[0].shape[-1]
        x = torch.cat([g.reshape(-1, n) for g in groups], dim=0).T.contiguous()
        return x, self.weight, self.bias, self._slot_start

    def forward(self, groups: Sequence[Tensor]) -> Tensor:
        j = self.num_outputs
        first = self.weight.shape[2]
        parts = []
        for x, (slot0, m, column0, width) in zip(groups, self._group_slots, strict=True):
            w = self.weight[:, column0 : column0 + m * width].reshape(j, m, width, first)
            w = w.permute(1, 0, 3, 2).reshape(m, j * first, width)
            b = self.bias[:, slot0 : slot0 + m].permute(1, 0, 2).reshape(m, j * first, 1)
            parts.append(torch.baddbmm(b, w, x))
        h = torch.cat(parts, dim=0)  # [S, J * first, N]
        n = h.shape[-1]
        s = h.shape[0]
        if len(self.hidden_w):
            h = h.reshape(s * self.num_outputs, -1, n)
            for w, b in zip(self.hidden_w, self.hidden_b, strict=True):
                h = torch.baddbmm(b, w, torch.relu(h))
        return h.reshape(s, self.num_outputs, self.feature_dim, n)


def _kernel_forward(
    x: Tensor, w: Tensor, b: Tensor, slot_start: Tensor, mask_n: Tensor
) -> tuple[Tensor, Tensor, Tensor, np.ndarray]:
    """The fused forward kernel on detached inputs: ``(x, w, pooled [J, N, F], arg-max)``."""
    from cdl import _core

    xd, wd = x.detach().contiguous(), w.detach().contiguous()
    out, arg = _core.max_features_forward(
        xd.numpy(), wd.numpy(), b.detach().contiguous().numpy(), slot_start.numpy(), mask_n.numpy()
    )
    return xd, wd, torch.from_numpy(out), arg


def _kernel_backward(
    ctx: torch.autograd.function.FunctionCtx,
    x: Tensor,
    w: Tensor,
    slot_start: Tensor,
    arg: np.ndarray,
    grad: Tensor,
    flags: np.ndarray,
) -> tuple[Tensor | None, Tensor, Tensor]:
    """``(grad_x or None, grad_w, grad_b)`` of the fused kernel routed by ``arg``; ``flags``
    selects the slots whose input gradient is computed."""
    from cdl import _core

    needs_x = ctx.needs_input_grad[0]  # type: ignore[attr-defined]
    gw, gb, gx = _core.max_features_backward(
        x.numpy(), w.numpy(), slot_start.numpy(), arg, grad.contiguous().numpy(), flags & needs_x
    )
    return (torch.from_numpy(gx) if needs_x else None), torch.from_numpy(gw), torch.from_numpy(gb)


class _FusedMaxFeatures(torch.autograd.Function):
    """Linear per-input features + masked max in one Rust pass (``cdl._core``), batch first.

    ``x [N, K]``, ``w [J, K, F]``, ``b [J, S, F]``, ``mask [N, J, S]`` -> ``[J, N, F]``. The
    backward pass routes each gradient to the arg-max slot, as the max does.
    """

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx,
        x: Tensor,
        w: Tensor,
        b: Tensor,
        mask: Tensor,
        slot_start: Tensor,
        input_grad: Tensor,
    ) -> Tensor:
        xd, wd, out, arg = _kernel_forward(x, w, b, slot_start, mask)
        ctx.save_for_backward(xd, wd, slot_start)
        ctx.arg = arg  # type: ignore[attr-defined]
        ctx.input_grad = input_grad  # type: ignore[attr-defined]
        return out

    @staticmethod
    def backward(
        ctx: torch.autograd.function.FunctionCtx, grad: Tensor
    ) -> tuple[Tensor | None, ...]:
        x, w, slot_start = ctx.saved_tensors  # type: ignore[attr-defined]
        flags = ctx.input_grad.numpy()  # type: ignore[attr-defined]
        gx, gw, gb = _kernel_backward(ctx, x, w, slot_start, ctx.arg, grad, flags)  # type: ignore[attr-defined]
        return gx, gw, gb, None, None, None


class _FusedZeroedMax(torch.autograd.Function):
    """``max_i mask_i * (W_i x_i + b_i)`` in the fused kernel, batch first, gradients for
    ``x``, ``w``, ``b`` and the mask (see :meth:`PerInputFeatures.pool_zeroed`).

    ``x [N, K]``, ``w [J, K, F]``, ``b [J, S, F]``, ``mask [S, J, N]`` -> ``[J, N, F]``. Slot
    ``S`` is an extra zero-width slot (its feature is its zero bias) that is on wherever some
    input of the output is masked: the max then includes the masked inputs' common value 0.
    """

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx,
        x: Tensor,
        w: Tensor,
        b: Tensor,
        mask: Tensor,
        slot_start: Tensor,
        input_grad: Tensor,
    ) -> Tensor:
        keep = mask.detach() > 0.5  # [S, J, N]
        dropped = ~keep
        zero_slot = dropped.any(dim=0)  # [J, N]
        mask_n = torch.cat([keep, zero_slot[None]], dim=0).permute(2, 1, 0).contiguous()
        b_ext = torch.cat([b.detach(), b.new_zeros(b.shape[0], 1, b.shape[2])], dim=1)
        slots_ext = torch.cat([slot_start, slot_start[-1:]])
        xd, wd, out_t, arg = _kernel_forward(x, w, b_ext, slots_ext, mask_n)
        ctx.save_for_backward(xd, wd, b.detach(), slot_start, slots_ext, dropped, out_t)
        ctx.arg = arg  # type: ignore[attr-defined]
        ctx.input_grad = input_grad  # type: ignore[attr-defined]
        return out_t

    @staticmethod
    def backward(
        ctx: torch.autograd.function.FunctionCtx, grad: Tensor
    ) -> tuple[Tensor | None, ...]:
        x, w, b, slot_start, slots_ext, dropped, out = ctx.saved_tensors  # type: ignore[attr-defined]
        arg = ctx.arg  # type: ignore[attr-defined]
        grad = grad.contiguous()
        flags = np.append(ctx.input_grad.numpy(), False)  # type: ignore[attr-defined]
        gx, gw, gb_ext = _kernel_backward(ctx, x, w, slots_ext, arg, grad, flags)
        s = b.shape[1]
        grad_mask = None
        if ctx.needs_input_grad[3]:  # type: ignore[attr-defined]
            arg_t = torch.from_numpy(arg).long()  # [J, N, F]
            # A kept arg-max input: d(m_i f_i) / d m_i = f_i, the pooled value itself.
            on = grad.new_zeros(*grad.shape[:2], s + 1)
            on.scatter_add_(2, arg_t, grad * out)
            # The zero slot holds the max: each masked input gets grad * f_i / (number masked),
            # sum_f grad_f (W_i x_i + b_i)_f = x_i . (W_i grad) + b_i . grad.
            gz = grad * (arg_t == s)
            per_column = torch.bmm(gz, w.transpose(1, 2)) * x[None]  # [J, N, K]
            column_slot = torch.repeat_interleave(torch.arange(s), slot_start[1:] - slot_start[:-1])
            zero = torch.bmm(gz, b.transpose(1, 2))  # [J, N, S]
            zero.index_add_(2, column_slot, per_column)
            masked = dropped.permute(1, 2, 0).to(grad.dtype)  # [J, N, S]
            share = masked / masked.sum(dim=2, keepdim=True).clamp_min(1.0)
            grad_mask = (on[:, :, :s] + zero * share).permute(2, 0, 1)  # [S, J, N]
        return gx, gw, gb_ext[:, :s], grad_mask, None, None


def masked_max(features: Tensor, mask: Tensor | None = None) -> Tensor:
    """Element-wise max over inputs of ``features [S, J, f, N]``; masked inputs count as ``-inf``.

    ``mask`` (True = use the input) is ``[S, J]`` for one mask per output, or ``[S, J, N]`` for a
    mask per sample. Returns ``[J, f, N]``.
    """
    if mask is None:
        return features.amax(dim=0)
    m = mask.unsqueeze(2) if mask.ndim == 3 else mask[:, :, None, None]
    return features.masked_fill(~m, float("-inf")).amax(dim=0)


class PerVariableMLP(nn.Module):
    """``J`` independent MLPs ``[J, in, N] -> [J, out, N]`` (ReLU between layers) in one tensor op
    per layer."""

    def __init__(self, num_outputs: int, in_dim: int, hidden: Sequence[int], out_dim: int) -> None:
        super().__init__()
        widths = [in_dim, *hidden, out_dim]
        self.weights = nn.ParameterList(
            _uniform((num_outputs, w_out, w_in), w_in) for w_in, w_out in itertools.pairwise(widths)
        )
        self.biases = nn.ParameterList(
            _uniform((num_outputs, w_out, 1), w_in) for w_in, w_out in itertools.pairwise(widths)
        )

    def forward(self, x: Tensor) -> Tensor:
        last = len(self.weights) - 1
        for n, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            # bmm + in-place bias and ReLU: the same values as baddbmm(b, w, x) without
            # broadcasting b into a fresh output first (a third of the time at CMI's widths).
            x = torch.bmm(w, x).add_(b)
            if n < last:
                x = torch.relu_(x)
        return x


def gumbel_noise(
    *shape: int, device: torch.device | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Standard Gumbel noise ``-log(-log(U))``, ``U`` uniform on [0, 1) from torch's generator
    (filled in order, so one call of shape ``[T, *rest]`` gives the same values as ``T`` calls
    of shape ``rest``). Five times faster than ``-log(Exponential(1))`` on the CPU; ``U = 0``
    gives ``-inf``, a class that is never drawn."""
    return torch.rand(*shape, device=device, dtype=dtype).log_().neg_().log_().neg_()


def straight_through_gumbel(logits: Tensor, dim: int = -1) -> Tensor:
    """A one-hot sample of ``softmax(logits)`` (Gumbel-max) whose gradient is the gradient of
    the Gumbel-softmax relaxation (temperature 1). Unlike ``hard - soft.detach() + soft`` the
    forward values are exactly 0 and 1, so the fused kernel's one-hot fast path applies."""
    gumbels = gumbel_noise(*logits.shape, device=logits.device, dtype=logits.dtype)
    soft = torch.softmax(logits + gumbels, dim=dim)
    hard = F.one_hot(soft.argmax(dim=dim), logits.shape[dim]).movedim(-1, dim).to(soft.dtype)
    return hard + (soft - soft.detach())


class VariableHeads(nn.Module):
    """Output distributions of the predicted variables from raw outputs ``[J, out_dim, N]``.

    A categorical variable with ``k`` classes reads the first ``k`` rows as logits; a continuous
    one reads rows 0 and 1 as the Normal's mean and raw scale. The standard deviation is kept in
    ``[std_min, std_max]`` smoothly: ``std = std_min * (std_max / std_min) ** sigmoid(raw)``, so
    it can never leave the range and always gets a gradient. With ``std_relative`` the range is
    in units of each variable's target scale (:meth:`set_normalization`: the spread of the
    variable, or of its change with ``residual``, in the training data) instead of the data's
    own units, so one range suits variables of any scale. ``residual`` adds the current value
    to the predicted mean of continuous variables (``mean = s_j + out``).
    """

    _is_cat: Tensor
    _logit_mask: Tensor
    _outputs: Tensor
    target_loc: Tensor
    target_scale: Tensor

    def __init__(
        self,
        spec: VariableSpec,
        outputs: Sequence[int] | None = None,
        std_range: tuple[float, float] = (0.001, 0.01),
        residual: bool = False,
        std_relative: bool = False,
    ) -> None:
        super().__init__()
        lo, hi = std_range
        if not 0.0 < lo <= hi:
            raise ValueError(f"std_range must satisfy 0 < low <= high, got {std_range}")
        self.spec = spec
        self.outputs = tuple(range(len(spec))) if outputs is None else tuple(outputs)
        variables = [spec.state[j] for j in self.outputs]
        self.out_dim = max(v.num_classes if v.is_categorical else 2 for v in variables)
        self.log_std_min = math.log(lo)
        self.log_std_span = math.log(hi) - math.log(lo)
        self.residual = residual
        self.std_relative = bool(std_relative)
        classes = torch.tensor([v.num_classes for v in variables])
        is_cat = torch.tensor([v.is_categorical for v in variables])
        pad = torch.arange(self.out_dim)[None, :] >= classes[:, None]
        logit_mask = torch.where(pad & is_cat[:, None], float("-inf"), 0.0)
        self.register_buffer("_is_cat", is_cat[:, None], persistent=False)
        self.register_buffer("_logit_mask", logit_mask[:, :, None], persistent=False)
        self.register_buffer("_outputs", torch.tensor(self.outputs), persistent=False)
        # The Normal mean is ``base + loc + scale * out`` (``base`` = the current value with
        # ``residual``, else 0): ``loc`` / ``scale`` are the mean and std of the target (of the
        # change, with ``residual``) in the training data, set by :meth:`set_normalization`, so
        # the network works in units of the data's spread, whatever the variable's scale.
        self.register_buffer("target_loc", torch.zeros(len(self.outputs), 1))
        self.register_buffer("target_scale", torch.ones(len(self.outputs), 1))
        self.any_categorical = bool(is_cat.any())
        self.any_continuous = bool((~is_cat).any())

    def set_normalization(self, loc: Tensor, scale: Tensor) -> None:
        """Set the Normal means' offset and unit (``[J]`` each, one per output; entries of
        categorical outputs are ignored)."""
        self.target_loc.copy_(loc.reshape(-1, 1))
        self.target_scale.copy_(scale.reshape(-1, 1))

    def _normal(self, out: Tensor, current: Tensor | None) -> tuple[Tensor, Tensor]:
        mean = self.target_loc + self.target_scale * out[:, 0]
        if self.residual and current is not None:
            mean = mean + current
        log_std = self.log_std_min + self.log_std_span * torch.sigmoid(out[:, 1])
        if self.std_relative:
            # A constant target (unit 0) keeps the absolute range.
            unit = torch.where(self.target_scale > 0, self.target_scale, 1.0)
            log_std = log_std + torch.log(unit)
        return mean, log_std

    def logits(self, out: Tensor) -> Tensor:
        """Class log-probabilities ``[J, out_dim, N]`` (padded classes -inf)."""
        return torch.log_softmax(out + self._logit_mask, dim=1)

    def log_prob(self, out: Tensor, target: Tensor, current: Tensor | None = None) -> Tensor:
        """``[J, N]`` log-likelihood of ``target [J, N]`` (values of the predicted variables);
        ``current [J, N]`` is their value at ``t`` (used by ``residual``)."""
        lp = torch.zeros_like(target)
        if self.any_categorical:
            classes = torch.where(self._is_cat, target, 0.0).long().unsqueeze(1)
            lp_cat = self.logits(out).gather(1, classes).squeeze(1)
            lp = torch.where(self._is_cat, lp_cat, lp)
        if self.any_continuous:
            mean, log_std = self._normal(out, current)
            z = (target - mean) * torch.exp(-log_std)
            lp_cont = -0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)
            lp = torch.where(self._is_cat, lp, lp_cont)
        return lp

    def mode(self, out: Tensor, current: Tensor | None = None) -> Tensor:
        """``[J, N]`` most likely values: argmax class (as float) or the Normal mean."""
        value = torch.zeros(out.shape[0], out.shape[2], dtype=out.dtype, device=out.device)
        if self.any_categorical:
            # max(...).indices is argmax (first maximum on ties) at a fraction of the cost over
            # the middle dimension: 1.2 against 11.9 ms for [10, 5, 3000] on one thread.
            classes = self.logits(out).max(dim=1).indices
            value = torch.where(self._is_cat, classes.to(out.dtype), value)
        if self.any_continuous:
            mean, _ = self._normal(out, current)
            value = torch.where(self._is_cat, value, mean)
        return value

    def feedback(
        self, out: Tensor, encoder: InputEncoder, current: Tensor | None = None
    ) -> list[Tensor]:
        """Differentiable next-step state groups for multi-step training (all ``d`` outputs).

        Categorical predictions are fed back as straight-through Gumbel-softmax samples (a
        one-hot sample forward, the softmax gradient backward); continuous ones as the mean,
        standardised as :meth:`InputEncoder.encode_state` standardises observed values.
        """
        if self.outputs != tuple(range(len(self.spec))):
            raise ValueError("feedback needs a head over all state variables")
        groups = []
        mean = self._normal(out, current)[0] if self.any_continuous else None
        for n, g in enumerate(encoder.groups[:-1]):
            idx = encoder.state_index(n)
            if g.categorical:
                logits = out[idx, : g.width]
                groups.append(straight_through_gumbel(logits, dim=1))
            else:
                assert mean is not None
                loc, scale = encoder.input_loc[idx, None], encoder.input_scale[idx, None]
                groups.append(((mean[idx] - loc) / scale).unsqueeze(1))
        return groups
