"""CDL: the causal dynamics model of Wang et al. (ICML 2022), Sec. 3.3 and App. C.2.

For each predicted variable ``s_j'`` every input (state variable ``s_i`` and the action ``a``) has
its own feature extractor ``f_j^i``, giving a ``d_f``-vector; a binary mask ``M_j`` sets unused
features to ``-inf``; ``h_j = max_i f_j^i`` (element-wise); a predictive network ``q_j`` maps
``h_j`` to a Categorical (categorical ``s_j``) or a Normal (continuous ``s_j``, std kept in
``std_range``, the paper's ``[0.001, 0.01]``). Three masks are trained together (Eq. 3):

* the full model ``p(s_j' | s, a)`` (nothing masked);
* ``p(s_j' | {a, s} \\ s_i)`` with one input ``i`` dropped, ``i`` uniform over the ``d + 1``
  inputs, drawn per output ``j`` and per sample;
* the causal model ``p(s_j' | PA_j)`` with the parents of the current graph, every
  ``causal_every`` updates.

The loss is the negative log-likelihood summed over variables and over an ``H``-step rollout:
each variant feeds its own predictions back (categorical ones as straight-through Gumbel-softmax
samples, continuous ones as the predicted mean) and is scored against the true states.

Conditional mutual information (Eq. 2) is estimated on held-out transitions:
``CMI_ij = E[log p(s_j' | s, a) - log p(s_j' | {a, s} \\ s_i)]``, once every few updates on a
small batch, smoothed by an exponential moving average (discount ``ema_discount``, started at the
threshold, so every edge starts on, as in the authors' release). The edge ``s_i -> s_j'`` exists
iff ``CMI_ij >= threshold`` (``epsilon``); the diagonal is present by Assumption A3. All ``d + 1``
"all but ``i``" variants come from one pass: the max over all inputs but ``i`` is the largest
feature unless input ``i`` holds it, in which case it is the second largest (top-2 over inputs).

Training updates and CMI estimates run as one fused Rust pass each where the network allows it
(linear extractors, a discrete action: the methods of ``cdl._core.FactoredNetwork``, built once
per model from its layout). They return what the tensor formulation here gives with autograd, up
to float rounding, from the same draws of torch's generator (:meth:`CDL.loss_backward`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from cdl.models import register
from cdl.models.base import DynamicsModel, ModelConfig
from cdl.models.layers import (
    InputEncoder,
    PerInputFeatures,
    PerVariableMLP,
    VariableHeads,
    gumbel_noise,
)
from cdl.spec import VariableSpec

if TYPE_CHECKING:
    from cdl import _core

F32 = npt.NDArray[np.float32]
FusedArrays = tuple[list[F32], F32]
"""The per-call network arrays of the fused passes: the parameters and ``norm``
(:meth:`CDL._fused_arrays`)."""
FusedBatch = tuple[F32, npt.NDArray[np.int32], npt.NDArray[np.bool_], F32, int]
"""The batch arguments of ``FactoredNetwork.step`` / ``update`` (:meth:`CDL._fused_inputs`)."""

__all__ = ["CDL", "AbstractDynamics", "CDLConfig"]


@dataclasses.dataclass
class CDLConfig(ModelConfig):
    """Hyperparameters of :class:`CDL` (defaults: the paper's chemical settings)."""

    feature_dim: int = 64
    """``d_f``, the width of every feature extractor's output."""
    extractor_hidden: tuple[int, ...] = ()
    """Hidden widths of the feature extractors (paper ``()``, linear; release ``(64, 64)``)."""
    predictor_hidden: tuple[int, ...] = (64, 32)
    """Hidden widths of each predictive network ``q_j``."""
    std_range: tuple[float, float] = (0.001, 0.01)
    """Range of the Normal standard deviation of continuous variables."""
    std_relative: bool = False
    """Read ``std_range`` in units of each continuous variable's spread in the training data
    (of its change with ``residual``) instead of the data's own units (the paper's)."""
    residual: bool = False
    """Predict continuous variables as ``s_j + delta`` instead of directly."""
    threshold: float = 0.02
    """CMI edge threshold epsilon."""
    ema_discount: float = 0.999
    """Discount of the CMI exponential moving average (per evaluation)."""
    causal_every: int = 10
    """Train the parents-only model every this many updates (update index % causal_every == 0)."""

    def validate(self) -> None:
        if self.feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {self.feature_dim}")
        for name in ("extractor_hidden", "predictor_hidden"):
            widths = getattr(self, name)
            if any(int(w) < 1 for w in widths):
                raise ValueError(f"{name} widths must be >= 1, got {widths}")
        lo, hi = self.std_range
        if not 0.0 < lo <= hi:
            raise ValueError(f"std_range must satisfy 0 < low <= high, got {self.std_range}")
        if self.threshold < 0:
            raise ValueError(f"threshold must be >= 0, got {self.threshold}")
        if not 0.0 <= self.ema_discount < 1.0:
            raise ValueError(f"ema_discount must be in [0, 1), got {self.ema_discount}")
        if self.causal_every < 1:
            raise ValueError(f"causal_every must be >= 1, got {self.causal_every}")


@register
class CDL(DynamicsModel):
    """The CDL causal dynamics model; see the module docstring for the equations."""

    threshold: float
    use_fused_step: bool
    """Whether updates and CMI estimates may take the fused Rust passes (default on; they are
    taken where :attr:`fused_step_available`)."""
    cmi_ema: Tensor
    cmi_last: Tensor
    num_evals: Tensor
    _diag: Tensor

    name = "cdl"
    Config = CDLConfig
    config: CDLConfig

    def __init__(self, spec: VariableSpec, config: CDLConfig | None = None) -> None:
        super().__init__(spec, config if config is not None else CDLConfig())
        cfg = self.config
        d = len(spec)
        self.encoder = InputEncoder(spec)
        self.features = PerInputFeatures(
            self.encoder, d, cfg.feature_dim, tuple(cfg.extractor_hidden)
        )
        std_lo, std_hi = cfg.std_range
        self.heads = VariableHeads(
            spec,
            std_range=(float(std_lo), float(std_hi)),
            residual=cfg.residual,
            std_relative=cfg.std_relative,
        )
        self.predictor = PerVariableMLP(
            d, cfg.feature_dim, tuple(cfg.predictor_hidden), self.heads.out_dim
        )
        self.threshold = float(cfg.threshold)
        self.use_fused_step = True
        """Let :meth:`loss_backward` use the fused Rust pass where it is available (set False
        to train with autograd, e.g. to compare the two)."""
        self.register_buffer("cmi_ema", torch.full((d, d + 1), float(cfg.threshold)))
        self.register_buffer("cmi_last", torch.zeros(d, d + 1))
        self.register_buffer("num_evals", torch.zeros((), dtype=torch.int64))
        self.register_buffer("_diag", torch.eye(d, d + 1, dtype=torch.bool), persistent=False)

    # ------------------------------------------------------------------ graph
    def cmi(self) -> npt.NDArray[np.float64]:
        """The smoothed CMI matrix ``(d, d + 1)`` (row = effect, column = cause)."""
        return self.cmi_ema.detach().cpu().numpy().astype(np.float64)

    def graph_scores(self) -> npt.NDArray[np.float64]:
        return self.cmi()

    def parents(self) -> Tensor:
        """Boolean ``(d, d + 1)`` parent mask of the current graph (diagonal on), as a tensor."""
        return (self.cmi_ema >= self.threshold) | self._diag

    # ------------------------------------------------------------------ forward pieces
    def _out(self, h: Tensor) -> Tensor:
        """Raw head outputs ``[J, out_dim, N]`` from pooled features ``[J, f, N]``."""
        return self.predictor(h)

    def _values(self, obs: Tensor) -> Tensor:
        return obs.T.contiguous()  # [d, N]

    def _causal_out(self, obs: Tensor, action: Tensor) -> Tensor:
        groups = self.encoder.encode(obs, action)
        return self._out(self.features.pool(groups, self.encoder.to_slots(self.parents())))

    def log_prob(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        self.check_batch(obs, action, next_obs)
        out = self._causal_out(obs, action)
        return self.heads.log_prob(out, self._values(next_obs), self._values(obs)).T

    @torch.no_grad()
    def dense_and_causal_log_prob(
        self, obs: Tensor, action: Tensor, next_obs: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``(log p(s_j' | s, a), log p(s_j' | PA_j))``, each ``[B, d]``: the full (dense)
        model and the causal model of the current graph on the same transitions, from one
        encoding of the batch (the two terms of PredDiff, Eq. 5; :mod:`cdl.policies.rewards`)."""
        self.check_batch(obs, action, next_obs)
        n = obs.shape[0]
        groups = self.encoder.encode(obs, action)
        causal = self.encoder.to_slots(self.parents())  # [S, J]
        per_sample = causal[:, :, None].expand(-1, -1, n)
        mask = torch.cat([torch.ones_like(per_sample), per_sample], dim=2)  # [S, J, 2N]
        out = self._out(self.features.pool(groups, mask, repeats=2))
        target = self._values(next_obs).repeat(1, 2)
        lp = self.heads.log_prob(out, target, self._values(obs).repeat(1, 2))  # [J, 2N]
        return lp[:, :n].T, lp[:, n:].T

    def predict(self, obs: Tensor, action: Tensor) -> Tensor:
        self.check_batch(obs, action)
        out = self._causal_out(obs, action)
        return self.heads.mode(out, self._values(obs)).T

    # ------------------------------------------------------------------ training
    def _check_segments(self, obs: Tensor, actions: Tensor) -> tuple[int, int]:
        """``(B, H)`` of a training batch, or a ValueError naming the bad argument."""
        if obs.ndim != 3 or obs.shape[2] != len(self.spec) or obs.shape[1] < 2:
            raise ValueError(
                f"obs must have shape [B, H + 1, {len(self.spec)}] with H >= 1, "
                f"got {tuple(obs.shape)}"
            )
        b, horizon = obs.shape[0], obs.shape[1] - 1
        if actions.shape[:2] != (b, horizon):
            raise ValueError(
                f"actions must start with shape [{b}, {horizon}], got {tuple(actions.shape)}"
            )
        return b, horizon

    def _training_masks(
        self, b: int, step: int, device: torch.device, samples_first: bool = False
    ) -> tuple[Tensor, int]:
        """The variants' masks ``[S, J, V * B]`` (slot order; full, one input dropped per
        output and sample, and at causal updates the parents) and ``V``; with
        ``samples_first`` the same masks laid out ``[V * B, J, S]`` (the fused pass's layout).
        Draws the dropped inputs from torch's generator."""
        d, slots = len(self.spec), self.encoder.num_slots
        use_causal = step % self.config.causal_every == 0
        drawn = torch.randint(slots, (d, b), device=device)
        if samples_first and device.type == "cpu":
            # The fused pass's layout, built in numpy (a few microseconds, not a dozen torch
            # dispatches): full, dropped, then the parents.
            num_variants = 3 if use_causal else 2
            dropped = self.encoder._slot_of_input.numpy()[drawn.numpy()]  # [J, B]
            masks = np.ones((num_variants * b, d, slots), dtype=bool)
            masks[np.arange(b, 2 * b), np.arange(d)[:, None], dropped] = False
            if use_causal:
                masks[2 * b :] = self.encoder.to_slots(self.parents()).T.numpy()
            return torch.from_numpy(masks), num_variants
        dropped = self.encoder._slot_of_input[drawn]
        slot_ids = torch.arange(slots, device=device)
        if samples_first:
            mask_drop = slot_ids != dropped.T[:, :, None]  # [B, J, S]
        else:
            mask_drop = slot_ids[:, None, None] != dropped[None]  # [S, J, B]
        variant_masks = [torch.ones_like(mask_drop), mask_drop]
        if use_causal:
            parents = self.encoder.to_slots(self.parents())  # [S, J]
            if samples_first:
                variant_masks.append(parents.T[None].expand(b, -1, -1))
            else:
                variant_masks.append(parents[:, :, None].expand(-1, -1, b))
        return torch.cat(variant_masks, dim=0 if samples_first else 2), len(variant_masks)

    @staticmethod
    def _nll_info(nll: Sequence[float], horizon: int) -> dict[str, float]:
        names = ("nll_full", "nll_drop", "nll_causal")
        return {name: float(v) / horizon for name, v in zip(names, nll, strict=False)}

    def loss(self, obs: Tensor, actions: Tensor, step: int) -> tuple[Tensor, dict[str, float]]:
        b, horizon = self._check_segments(obs, actions)
        masks, num_variants = self._training_masks(b, step, obs.device)  # [S, J, V * B]

        current = self._values(obs[:, 0]).repeat(1, num_variants)
        nll = torch.zeros(num_variants, device=obs.device)
        total = torch.zeros((), device=obs.device)
        for t in range(horizon):
            action = self.encoder.encode_action(actions[:, t], obs.dtype)
            if t == 0:  # all variants start from the same states: one feature pass
                groups = self.encoder.encode_state(obs[:, 0])
                pooled = self.features.pool([*groups, action], masks, repeats=num_variants)
            else:
                action = action.repeat(1, 1, num_variants)
                pooled = self.features.pool([*groups, action], masks)
            out = self._out(pooled)
            target = self._values(obs[:, t + 1]).repeat(1, num_variants)
            lp = self.heads.log_prob(out, target, current)  # [J, V * B]
            per_variant = -lp.sum(dim=0).reshape(num_variants, b).mean(dim=1)
            total = total + per_variant.sum()
            nll = nll + per_variant.detach()
            if t + 1 < horizon:
                groups = self.heads.feedback(out, self.encoder, current)
                if self.config.residual:
                    current = self.heads.mode(out, current)
        return total, self._nll_info(nll.tolist(), horizon)

    # ------------------------------------------------------------------ fused update
    @property
    def fused_step_available(self) -> bool:
        """Whether :meth:`loss_backward` can run as one fused Rust pass
        (``cdl._core.FactoredNetwork.step``): linear extractors, a discrete action, no residual
        or relative-std (``std_relative``) continuous heads, float32 parameters on the CPU (the
        chemical and physical environments)."""
        w = self.features.weight
        return (
            self.features.linear
            and self.spec.action.is_discrete
            and not (self.config.residual and self.heads.any_continuous)
            and not (self.config.std_relative and self.heads.any_continuous)
            and w.device.type == "cpu"
            and w.dtype == torch.float32
        )

    @property
    def _fused(self) -> bool:
        """Whether updates and CMI estimates take the fused Rust passes now."""
        return self.use_fused_step and self.fused_step_available

    def _fused_network(self) -> _core.FactoredNetwork:
        """The fused passes' network (``cdl._core.FactoredNetwork``): the static layout (slot
        columns, each variable's slot and classes, layer widths, the heads' ``log std`` range)
        and the instruction set, chosen once, at the first fused call."""
        network = self.__dict__.get("_core_network")
        if network is None:
            from cdl import _core

            network = _core.FactoredNetwork(
                self.features._slot_start.numpy(),
                self.encoder._slot_of_input[:-1].numpy(),
                np.array([v.num_classes for v in self.spec.state], dtype=np.int64),
                self.features.weight.shape[2],
                [(w.shape[1], w.shape[2]) for w in self.predictor.weights],
                (self.heads.log_std_min, self.heads.log_std_span),
            )
            self.__dict__["_core_network"] = network
        return network

    def __getstate__(self) -> dict[str, Any]:
        """The state to copy or pickle: the fused network object is rebuilt on demand."""
        state = super().__getstate__()
        state.pop("_core_network", None)
        state.pop("_fused_cache", None)
        return state

    def _fused_arrays(self, params: list[Tensor] | None = None) -> FusedArrays:
        """The per-call arrays of the fused passes: numpy views of the parameters (in
        :meth:`_fused_parameters` order) and the standardisation ``norm [d, 4]`` (input loc,
        input scale, target loc, target scale). Kept between calls while the tensors are the
        same objects over the same memory and the normalisation buffers are unchanged (their
        in-place version counters), since views follow in-place updates. ``params`` is
        :meth:`_fused_parameters` where the caller has it already."""
        encoder, heads = self.encoder, self.heads
        params = self._fused_parameters() if params is None else params
        buffers = (encoder.input_loc, encoder.input_scale, heads.target_loc, heads.target_scale)
        key = (
            tuple((id(t), t.data_ptr()) for t in params),
            tuple((id(t), t.data_ptr(), t._version) for t in buffers),
        )
        cached = self.__dict__.get("_fused_cache")
        if cached is not None and cached[0] == key:
            return cached[1]
        norm = torch.stack([t if t.ndim == 1 else t[:, 0] for t in buffers], dim=1)
        arrays: FusedArrays = ([p.detach().numpy() for p in params], norm.numpy())
        self.__dict__["_fused_cache"] = (key, arrays)
        return arrays

    def _gumbel_noise(self, horizon: int, n: int) -> Tensor:
        """``[H - 1, J, C, N]`` Gumbel noise of the fed-back samples, drawn from torch's
        generator in the order :meth:`loss` draws it (per step, per categorical group)."""
        d = len(self.spec)
        groups = [(k, g.width) for k, g in enumerate(self.encoder.groups[:-1]) if g.categorical]
        steps = max(horizon - 1, 0)
        noise = torch.zeros(steps, d, max([1] + [w for _, w in groups]), n)
        if len(groups) == 1:  # e.g. chemical colours: one draw gives the same stream
            index, width = groups[0]
            idx = self.encoder.state_index(index)
            noise[:, idx, :width] = gumbel_noise(steps, len(idx), width, n)
            return noise
        for t in range(horizon - 1):
            for index, width in groups:
                idx = self.encoder.state_index(index)
                noise[t, idx, :width] = gumbel_noise(len(idx), width, n)
        return noise

    def _fused_inputs(self, obs: Tensor, actions: Tensor, step: int) -> tuple[FusedBatch, int, int]:
        """The batch arguments of ``FactoredNetwork.step`` / ``update`` (segments,
        masks, Gumbel noise, number of variants), drawn from torch's generator as :meth:`loss`
        draws them, with the horizon."""
        b, horizon = self._check_segments(obs, actions)
        masks, num_variants = self._training_masks(b, step, obs.device, samples_first=True)
        gumbel = self._gumbel_noise(horizon, num_variants * b)
        batch: FusedBatch = (
            obs.detach().to(torch.float32).contiguous().numpy(),
            actions.detach().to(torch.int32).contiguous().numpy(),
            masks.numpy(),
            gumbel.numpy(),
            num_variants,
        )
        return batch, horizon, num_variants

    def _fused_parameters(self) -> list[Tensor]:
        """The parameters of the fused passes in their order there: extractor weight and bias,
        then each layer's weight and bias."""
        params: list[Tensor] = [self.features.weight, self.features.bias]
        for w, b in zip(self.predictor.weights, self.predictor.biases, strict=True):
            params += [w, b]
        return params

    def _fused_gradients(
        self, obs: Tensor, actions: Tensor, step: int
    ) -> tuple[dict[Tensor, npt.NDArray[np.float32]], float, dict[str, float]]:
        """The fused Rust pass of :meth:`loss_backward`: the gradient of every parameter (as
        arrays), the loss value and the scalars to log."""
        batch, horizon, _ = self._fused_inputs(obs, actions, step)
        params = self._fused_parameters()
        arrays, norm = self._fused_arrays(params)
        nll, flat = self._fused_network().step(arrays, norm, *batch)
        grads = dict(zip(params, flat, strict=True))
        per_variant = nll.sum(axis=0)
        return grads, float(per_variant.sum()), self._nll_info(per_variant.tolist(), horizon)

    def loss_backward(
        self, obs: Tensor, actions: Tensor, step: int
    ) -> tuple[float, dict[str, float]]:
        """:meth:`loss` and its gradient. Where :attr:`fused_step_available` (the chemical and
        physical environments) and :attr:`use_fused_step`, both come from one Rust pass that
        draws the same randomness from torch's generator and returns the same values as
        autograd up to float rounding (tested); otherwise autograd on :meth:`loss`."""
        if not self._fused:
            return super().loss_backward(obs, actions, step)
        grads, loss, info = self._fused_gradients(obs, actions, step)
        for param, grad in grads.items():
            g = torch.from_numpy(grad)
            if param.grad is None:
                param.grad = g
            else:
                param.grad.add_(g)
        return loss, info

    def update(
        self, obs: Tensor, actions: Tensor, step: int, optimizer: torch.optim.Optimizer
    ) -> tuple[float, dict[str, float]]:
        """One training update. On the fused path with a plain Adam over the network's
        parameters in one group (:func:`cdl.optim.fused_adam_step`), the Rust pass applies the
        Adam step itself (``FactoredNetwork.update``: no gradient reaches Python, and
        ``optimizer.state`` is updated as ``optimizer.step()`` would update it). On the fused
        path otherwise the gradients go from the Rust pass to :func:`cdl.optim.adam_step`
        (``.grad`` and ``optimizer.step()`` for other optimizers); else as
        :meth:`DynamicsModel.update`."""
        from cdl.optim import adam_step, fused_adam_step

        if not self._fused:
            return super().update(obs, actions, step, optimizer)
        params = self._fused_parameters()
        plan = fused_adam_step(optimizer, params)
        if plan is None:
            grads, loss, info = self._fused_gradients(obs, actions, step)
            optimizer.zero_grad(set_to_none=True)
            adam_step(optimizer, grads)
            return loss, info
        batch, horizon, _ = self._fused_inputs(obs, actions, step)
        optimizer.zero_grad(set_to_none=True)
        arrays, norm = self._fused_arrays(params)
        nll = self._fused_network().update(
            arrays,
            norm,
            *batch,
            plan.exp_avgs,
            plan.exp_avg_sqs,
            plan.step,
            plan.lr,
            plan.beta1,
            plan.beta2,
            plan.eps,
        )
        plan.commit()
        per_variant = nll.sum(axis=0)
        return float(per_variant.sum()), self._nll_info(per_variant.tolist(), horizon)

    # ------------------------------------------------------------------ CMI
    @torch.no_grad()
    def cmi_batch(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """CMI estimate ``(d, d + 1)`` on one batch of transitions (no smoothing). Where the
        fused update applies, one Rust pass (``FactoredNetwork.cmi``) computes it."""
        self.check_batch(obs, action, next_obs)
        if self._fused and obs.dtype == torch.float32 and obs.device.type == "cpu":
            states = torch.stack([obs, next_obs], dim=1).contiguous()
            arrays, norm = self._fused_arrays()
            cmi = self._fused_network().cmi(
                arrays, norm, states.numpy(), action.to(torch.int32).contiguous().numpy()
            )  # [J, S] in slot order
            cmi_t = torch.from_numpy(cmi).to(obs.dtype)[:, self.encoder._slot_of_input]
            return self._zero_static_cmi(cmi_t)
        slots, n = self.encoder.num_slots, obs.shape[0]
        pooled = self.features.pool_each_dropped(self.encoder.encode(obs, action))
        out = self._out(pooled)
        target = self._values(next_obs).repeat(1, slots + 1)
        current = self._values(obs).repeat(1, slots + 1)
        lp = self.heads.log_prob(out, target, current)  # [J, (S + 1) * N]
        full, rest = lp[:, :n], lp[:, n:].reshape(-1, slots, n)
        cmi_slots = (full[:, None, :] - rest).mean(dim=2)  # [J, S]
        return self._zero_static_cmi(cmi_slots[:, self.encoder._slot_of_input])

    def _zero_static_cmi(self, cmi: Tensor) -> Tensor:
        """``cmi`` with 0 off the diagonal in the rows of :attr:`static_targets`: a variable
        whose next value equals its current one in all the training data has
        ``H(s_j(t+1) | s_j(t)) = 0`` there, so no other input carries information about it. The
        estimate itself is not 0 there: the head's std sits at its floor, and tiny differences
        in the predicted mean become large log-likelihood gaps."""
        off = self.static_targets[:, None] & ~self._diag
        return cmi.masked_fill(off, 0.0)

    def on_eval(self, obs: Tensor, action: Tensor, next_obs: Tensor, step: int) -> dict[str, float]:
        """Update the CMI moving average with one held-out batch."""
        cmi = self.cmi_batch(obs, action, next_obs)
        gamma = self.config.ema_discount
        self.cmi_last.copy_(cmi)
        self.cmi_ema.mul_(gamma).add_(cmi, alpha=1.0 - gamma)
        self.num_evals += 1
        return {"cmi_mean": float(cmi.mean())}

    @torch.no_grad()
    def estimate_cmi(
        self, obs: Tensor, action: Tensor, next_obs: Tensor, batch_size: int = 4096
    ) -> npt.NDArray[np.float64]:
        """Set the CMI scores to the mean of :meth:`cmi_batch` over all the given transitions
        (e.g. every held-out one) instead of the moving average, and return them
        ``(d, d + 1)``. Training calls it after averaging the weights
        (``TrainConfig.average_weights_from``): the moving average was taken along the raw
        weights and does not describe the averaged ones."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.check_batch(obs, action, next_obs)
        n = obs.shape[0]
        if n == 0:
            raise ValueError("estimate_cmi needs at least one transition, got 0")
        total = torch.zeros(self.cmi_ema.shape, dtype=torch.float64, device=self.cmi_ema.device)
        for start in range(0, n, batch_size):
            stop = min(n, start + batch_size)
            cmi = self.cmi_batch(obs[start:stop], action[start:stop], next_obs[start:stop])
            total += cmi.to(torch.float64) * (stop - start)
        self.cmi_ema.copy_(total / n)
        self.cmi_last.copy_(self.cmi_ema)
        return self.cmi()

    # ------------------------------------------------------------------ abstraction
    def abstract_model(self) -> AbstractDynamics:
        """The causal model restricted to the abstraction ``phi(s) = (s^C, s^R)``."""
        from cdl import graph

        graph_now = self.causal_graph()
        assert graph_now is not None
        return AbstractDynamics(self, graph.abstraction(graph_now).kept)


class AbstractDynamics(torch.nn.Module):
    """Dynamics of the kept variables ``phi(s)`` predicted from ``phi(s)`` and the action.

    The kept set is closed under parents (parents of controllable and action-relevant variables
    are themselves controllable or action-relevant), so the causal model of a kept variable reads
    only kept inputs. With linear feature extractors (the paper's) the abstract model is a CDL of
    its own over the kept variables (:attr:`sub`): its weights are the full model's rows of the
    kept outputs and columns of the kept inputs, so it evaluates only ``k`` of the ``d``
    predictors, each over ``k + 1`` inputs, and a rollout costs in proportion to the
    abstraction's size. Its predictions equal the full model's on the kept variables (tested).
    With non-linear extractors the full model runs on states whose dropped variables are zero
    (the same predictions, at the full model's cost). ``obs`` and predictions are ``[B, k]``
    over ``kept`` (ascending state indices).
    """

    _kept: Tensor
    stepwise_rollout = True
    """:meth:`rollout` is :meth:`predict` step by step (the kept set is closed under parents,
    so a kept variable's prediction never reads the dropped ones)."""

    def __init__(self, model: CDL, kept: npt.ArrayLike) -> None:
        super().__init__()
        self.model = model
        self.kept = np.asarray(kept, dtype=np.int64)
        d = len(model.spec)
        self.spec = VariableSpec([model.spec.state[i] for i in self.kept], model.spec.action)
        graph_now = model.causal_graph()
        assert graph_now is not None
        cols = np.append(self.kept, d)
        self.graph = graph_now[np.ix_(self.kept, cols)]
        device = model.cmi_ema.device
        self.register_buffer("_kept", torch.as_tensor(self.kept, device=device), persistent=False)
        self.sub: CDL | None = _restricted(model, self.kept) if model.features.linear else None

    def _full(self, obs: Tensor) -> Tensor:
        if obs.ndim != 2 or obs.shape[1] != len(self.kept):
            raise ValueError(f"obs must have shape [B, {len(self.kept)}], got {tuple(obs.shape)}")
        full = obs.new_zeros(obs.shape[0], len(self.model.spec))
        full[:, self._kept] = obs
        return full

    def predict(self, obs: Tensor, action: Tensor) -> Tensor:
        if self.sub is not None:
            return self.sub.predict(obs, action)
        return self.model.predict(self._full(obs), action)[:, self._kept]

    def log_prob(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        if self.sub is not None:
            return self.sub.log_prob(obs, action, next_obs)
        full = self._full(obs)
        return self.model.log_prob(full, action, self._full(next_obs))[:, self._kept]

    def rollout(self, obs: Tensor, actions: Tensor) -> Tensor:
        if self.sub is not None:
            return self.sub.rollout(obs, actions)
        full = self.model.rollout(self._full(obs), actions)
        return full[:, :, self._kept]


def _restricted(model: CDL, kept: npt.NDArray[np.int64]) -> CDL:
    """The CDL over the ``kept`` variables whose every weight is the full model's weight of the
    same output and input (linear extractors): the kept outputs' rows, the kept inputs' columns
    and biases, the CMI of the kept edges, the normalisation of the kept variables."""
    spec = VariableSpec([model.spec.state[i] for i in kept], model.spec.action)
    device = model.cmi_ema.device
    sub = CDL(spec, model.config).to(device)
    sub.use_fused_step = model.use_fused_step
    d, k = len(model.spec), len(kept)
    inputs = [*kept.tolist(), d]  # sub input i' is full input inputs[i'] (the action last)
    full_slot = model.encoder._slot_of_input.tolist()
    sub_slot = sub.encoder._slot_of_input.tolist()
    full_start = model.features._slot_start.tolist()
    sub_start = sub.features._slot_start.tolist()
    rows = torch.as_tensor(kept, device=device)
    with torch.no_grad():
        weight, bias = model.features.weight[rows], model.features.bias[rows]
        for i_sub, i_full in enumerate(inputs):
            fs, ss = full_slot[i_full], sub_slot[i_sub]
            sub.features.weight[:, sub_start[ss] : sub_start[ss + 1]] = weight[
                :, full_start[fs] : full_start[fs + 1]
            ]
            sub.features.bias[:, ss] = bias[:, fs]
        out_dim = sub.heads.out_dim
        layers = list(zip(model.predictor.weights, model.predictor.biases, strict=True))
        targets = list(zip(sub.predictor.weights, sub.predictor.biases, strict=True))
        for n, ((w, b), (sw, sb)) in enumerate(zip(layers, targets, strict=True)):
            last = n == len(layers) - 1
            sw.copy_(w[rows][:, :out_dim] if last else w[rows])
            sb.copy_(b[rows][:, :out_dim] if last else b[rows])
        sub.encoder.set_normalization(
            model.encoder.input_loc[rows], model.encoder.input_scale[rows]
        )
        sub.heads.set_normalization(model.heads.target_loc[rows], model.heads.target_scale[rows])
        columns = torch.as_tensor(inputs, device=device)
        sub.static_targets.copy_(model.static_targets[rows])
        sub.cmi_ema.copy_(model.cmi_ema[rows][:, columns])
        sub.cmi_last.copy_(model.cmi_last[rows][:, columns])
        sub.num_evals.copy_(model.num_evals)
    assert sub.features.weight.shape[0] == k
    sub.eval()
    return sub
