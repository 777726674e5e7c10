"""NPS: Neural Production Systems (Goyal et al. 2021), the local-dependency baseline of App. B.

Slots are the state variables. Every step, each slot ``j`` selects, from its own value only, one
of ``num_rules`` shared rules and one *contextual parent* among the ``d + 1`` inputs (the ``d``
state variables and the action), and the selected rule maps the slot's own feature and the
parent's feature to the distribution of ``s_j'``. Each variable therefore depends on itself and
on exactly one other input per step, and *which* input depends on the values of the state:
NPS's dependencies are **local** (state dependent), where CDL's causal graph is global (the same
for every state).

The layers (sizes from the authors' release, ``nps_params`` of its chemical config:
``num_rule`` 4, ``rule_embed_dim`` 32, ``rule_selector_dim`` 32, ``cond_selector_dim`` 32,
``feature_fc_dims`` [64, 64], ``rule_fc_dims`` [64, 64]; the structure of the release's
``InferenceNPS``):

* features: each state variable ``i`` has its own MLP ``e_i`` (widths ``feature_fc_dims``, ReLU
  between layers, none after the last) from its encoding (one-hot or standardised value) to a
  feature ``e_i(s_i)``; the action has one MLP of the same widths, ``e_a(a)``;
* rule selection: an attention ``q^R_j(e_j) . k^R_r(rho_r) / sqrt(rule_selector_dim)`` between
  a per-slot query of the slot's own feature and a per-rule key of a learned rule embedding
  ``rho_r`` (``rule_embed_dim``);
* parent selection: an attention ``q^C_j(e_j) . k^C_i(e_i) / sqrt(cond_selector_dim)`` between
  the slot's own feature and every input's feature (per-slot query maps, per-input key maps),
  over the ``d`` state variables and the action (the slot itself included);
* rules: ``num_rules`` MLPs over ``[e_j, e_parent]`` with hidden widths ``rule_fc_dims``
  (ReLU after each, shared by all slots), then an output layer per (rule, variable) to the raw
  outputs of the variable's head (Categorical logits, or a Normal's mean and scale, the heads of
  every model here).

Selection, as in the release: during training a straight-through Gumbel-softmax sample (a one-hot
draw of ``softmax(logits)`` forward, the temperature-1 Gumbel-softmax gradient backward;
:func:`cdl.models.layers.straight_through_gumbel`), drawn afresh every step of the ``H``-step
rollout; at inference the argmax. All rules are evaluated and the selected one's output is kept
(the release does the same), so the selection gets a gradient. The loss is the ``H``-step
negative log-likelihood of :mod:`cdl.models.predictor`, as for every baseline.

Where this differs from the release: the attention maps start from the ``nn.Linear`` default
initialisation (uniform in ``+-1 / sqrt(fan_in)``); the release draws them uniformly in
``+-sqrt(attention_dim)``, which makes the initial attention logits hundreds of units wide, so
that the selections start as a near-deterministic function of the random initialisation and the
softmax gradients through them vanish.

The graph (:meth:`NPS.graph_scores`) is the frequency with which each input is selected as a
slot's contextual parent, a ``(d, d + 1)`` matrix in :mod:`cdl.graph`'s convention (row = effect,
column = cause, last column = the action) with the diagonal at 1 (each slot always reads its own
value; Assumption A3). It is measured by argmax selection on the held-out batches of
:meth:`NPS.on_eval` and smoothed by an exponential moving average (``ema_discount``), like CDL's
CMI; :meth:`NPS.parent_frequency` measures it on any transitions. Thresholded at ``threshold`` it
is the set of inputs a slot reads in at least that fraction of states: a summary of local
dependencies, not a causal graph (a variable with several causes can only read one per step).
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cdl.models import register
from cdl.models.base import ModelConfig
from cdl.models.layers import PerVariableMLP, straight_through_gumbel
from cdl.models.predictor import PredictorModel, check_std_range, check_widths, mlp
from cdl.spec import VariableSpec

__all__ = ["NPS", "NPSConfig"]


@dataclasses.dataclass
class NPSConfig(ModelConfig):
    """Hyperparameters of :class:`NPS` (defaults: the release's chemical ``nps_params``)."""

    num_rules: int = 4
    """Number of shared rules (``num_rule``)."""
    rule_embed_dim: int = 32
    """Width of each rule's learned embedding, the keys of the rule selection."""
    rule_selector_dim: int = 32
    """Width of the rule-selection attention."""
    cond_selector_dim: int = 32
    """Width of the parent-selection (contextual slot) attention."""
    feature_fc_dims: tuple[int, ...] = (64, 64)
    """Layer widths of each input's feature MLP (the last is the feature width)."""
    rule_fc_dims: tuple[int, ...] = (64, 64)
    """Hidden widths of the rule MLPs (shared by the slots; the output layer is per variable)."""
    std_range: tuple[float, float] = (0.001, 0.01)
    """Range of the Normal standard deviation of continuous variables."""
    residual: bool = False
    """Predict continuous variables as ``s_j + delta``."""
    threshold: float = 0.1
    """Edge threshold on the parent-selection frequencies (:meth:`NPS.causal_graph`)."""
    ema_discount: float = 0.99
    """Discount of the selection frequencies' moving average (per :meth:`NPS.on_eval`)."""

    def validate(self) -> None:
        for name in ("num_rules", "rule_embed_dim", "rule_selector_dim", "cond_selector_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        check_widths("feature_fc_dims", self.feature_fc_dims, allow_empty=False)
        check_widths("rule_fc_dims", self.rule_fc_dims)
        check_std_range(self.std_range)
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")
        if not 0.0 <= self.ema_discount < 1.0:
            raise ValueError(f"ema_discount must be in [0, 1), got {self.ema_discount}")


def _uniform(*shape: int, fan_in: int) -> nn.Parameter:
    bound = 1.0 / math.sqrt(max(1, fan_in))
    return nn.Parameter(torch.empty(*shape).uniform_(-bound, bound))


class _Attention(nn.Module):
    """``q_i(x_i) . k_r(y_r) / sqrt(dim)`` with a linear map per query and per key."""

    def __init__(self, num_query: int, query_dim: int, num_key: int, key_dim: int, dim: int):
        super().__init__()
        self.scale = 1.0 / math.sqrt(dim)
        self.query_w = _uniform(num_query, query_dim, dim, fan_in=query_dim)
        self.query_b = _uniform(num_query, dim, fan_in=query_dim)
        self.key_w = _uniform(num_key, key_dim, dim, fan_in=key_dim)
        self.key_b = _uniform(num_key, dim, fan_in=key_dim)

    def forward(self, queries: Tensor, keys: Tensor) -> Tensor:
        """``queries [N, Q, query_dim]``, ``keys [N, K, key_dim]`` or ``[K, key_dim]`` ->
        logits ``[N, Q, K]``."""
        q = torch.einsum("nqf,qfa->nqa", queries, self.query_w) + self.query_b
        if keys.ndim == 2:
            k = torch.einsum("kf,kfa->ka", keys, self.key_w) + self.key_b
            return torch.einsum("nqa,ka->nqk", q, k) * self.scale
        k = torch.einsum("nkf,kfa->nka", keys, self.key_w) + self.key_b
        return torch.einsum("nqa,nka->nqk", q, k) * self.scale


@register
class NPS(PredictorModel):
    """Shared rules applied per slot with one state-dependent parent; see the module docstring."""

    name = "nps"
    Config = NPSConfig
    config: NPSConfig
    _variable_order: Tensor
    parent_freq: Tensor
    num_evals: Tensor

    def __init__(self, spec: VariableSpec, config: NPSConfig | None = None) -> None:
        super().__init__(spec, config if config is not None else NPSConfig())
        cfg = self.config
        d = len(spec)
        self._build_io(spec, cfg.std_range, cfg.residual)
        dims = list(cfg.feature_fc_dims)
        feature = dims[-1]
        # Each state variable's first feature layer, stacked per encoder group (one-hot or value).
        self.embed_w = nn.ParameterList()
        self.embed_b = nn.ParameterList()
        for g in self.encoder.groups[:-1]:
            m = len(g.inputs)
            self.embed_w.append(_uniform(m, dims[0], g.width, fan_in=g.width))
            self.embed_b.append(_uniform(m, dims[0], 1, fan_in=g.width))
        self.state_rest = (
            PerVariableMLP(d, dims[0], tuple(dims[1:-1]), dims[-1]) if len(dims) > 1 else None
        )
        self.action_mlp = mlp([spec.action.input_size, *dims])
        slot_of_input = [self.encoder.input_of_slot.index(i) for i in range(d)]
        self.register_buffer("_variable_order", torch.tensor(slot_of_input), persistent=False)

        r = cfg.num_rules
        self.rule_embed = nn.Parameter(torch.randn(r, cfg.rule_embed_dim))
        self.rule_selector = _Attention(d, feature, r, cfg.rule_embed_dim, cfg.rule_selector_dim)
        self.cond_selector = _Attention(d, feature, d + 1, feature, cfg.cond_selector_dim)
        widths = [2 * feature, *cfg.rule_fc_dims]
        self.rule_w = nn.ParameterList(
            _uniform(r, w_in, w_out, fan_in=w_in) for w_in, w_out in itertools.pairwise(widths)
        )
        self.rule_b = nn.ParameterList(
            _uniform(r, 1, w_out, fan_in=w_in) for w_in, w_out in itertools.pairwise(widths)
        )
        out = self.heads.out_dim
        self.out_w = _uniform(r, d, widths[-1], out, fan_in=widths[-1])
        self.out_b = _uniform(r, d, 1, out, fan_in=widths[-1])
        # Parent-selection frequencies (graph column order), their moving average over on_eval.
        self.register_buffer("parent_freq", torch.zeros(d, d + 1, dtype=torch.float64))
        self.register_buffer("num_evals", torch.zeros((), dtype=torch.int64))
        self.threshold = float(cfg.threshold)

    # ------------------------------------------------------------------ network
    def features(self, groups: list[Tensor]) -> Tensor:
        """Input features ``[N, d + 1, f]``: the state variables in order, then the action."""
        parts = [
            torch.baddbmm(b, w, x)
            for x, w, b in zip(groups[:-1], self.embed_w, self.embed_b, strict=True)
        ]
        state = torch.cat(parts, dim=0)[self._variable_order]  # [d, f0, N]
        if self.state_rest is not None:
            state = self.state_rest(torch.relu(state))
        action = self.action_mlp(groups[-1][0].T)  # [N, f]
        return torch.cat([state.permute(2, 0, 1), action[:, None, :]], dim=1)

    def selection_logits(self, feats: Tensor) -> tuple[Tensor, Tensor]:
        """Rule logits ``[N, d, num_rules]`` and parent logits ``[N, d, d + 1]`` of
        :meth:`features` ``[N, d + 1, f]``."""
        own = feats[:, :-1]
        return self.rule_selector(own, self.rule_embed), self.cond_selector(own, feats)

    def _select(self, logits: Tensor, sample: bool) -> Tensor:
        if sample:
            return straight_through_gumbel(logits, dim=-1)
        return F.one_hot(logits.argmax(dim=-1), logits.shape[-1]).to(logits.dtype)

    def network(self, groups: list[Tensor], context: object) -> Tensor:
        sample = context is not None  # training: Gumbel draws; inference: argmax
        feats = self.features(groups)  # [N, d + 1, f]
        n, d = feats.shape[0], feats.shape[1] - 1
        rule_logits, cond_logits = self.selection_logits(feats)
        rule = self._select(rule_logits, sample)  # [N, d, R]
        parent = self._select(cond_logits, sample)  # [N, d, d + 1]
        context_feat = torch.bmm(parent, feats)  # [N, d, f]
        x = torch.cat([feats[:, :-1], context_feat], dim=-1).reshape(n * d, -1)
        r = self.config.num_rules
        if self.rule_w:
            # The rules' first layers as one [N d, 2f] x [2f, R h] product (no copy per rule).
            w0, b0 = self.rule_w[0], self.rule_b[0]
            first = torch.addmm(
                b0.permute(1, 0, 2).reshape(1, -1), x, w0.permute(1, 0, 2).reshape(x.shape[1], -1)
            )
            h = torch.relu(first.reshape(n * d, r, -1).transpose(0, 1))  # [R, N d, h]
            for w, b in zip(self.rule_w[1:], self.rule_b[1:], strict=True):
                h = torch.relu(torch.baddbmm(b, h, w))  # ReLU after every layer
        else:
            h = x.expand(r, -1, -1)
        h = h.reshape(r, n, d, -1).transpose(1, 2)  # [R, d, N, h]
        y = torch.matmul(h, self.out_w) + self.out_b  # [R, d, N, out]
        chosen = (rule.permute(2, 1, 0)[..., None] * y).sum(dim=0)  # [d, N, out]
        return chosen.transpose(1, 2)

    def training_context(self, batch_size: int, device: torch.device) -> object:
        """A marker that the network is training: selections are Gumbel samples, drawn every
        step of the rollout (the randomness itself comes from torch's generator then)."""
        return True

    # ------------------------------------------------------------------ local dependencies
    @torch.no_grad()
    def selections(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """The inference-time choices on ``obs [B, d]``, ``action``: the rule ``[B, d]`` (int64 in
        ``0 .. num_rules - 1``) and the contextual parent ``[B, d]`` (int64 graph column:
        ``0 .. d - 1`` a state variable, ``d`` the action) of every slot."""
        self.check_batch(obs, action)
        feats = self.features(self.encoder.encode(obs, action))
        rule_logits, cond_logits = self.selection_logits(feats)
        return rule_logits.argmax(dim=-1), cond_logits.argmax(dim=-1)

    def parent_frequency(self, obs: Tensor, action: Tensor) -> npt.NDArray[np.float64]:
        """``(d, d + 1)``: entry ``(j, i)`` is the fraction of the transitions ``(obs, action)``
        in which slot ``j`` selects input ``i`` as its contextual parent (rows sum to 1)."""
        return self._parent_frequency(obs, action).cpu().numpy()

    def _parent_frequency(self, obs: Tensor, action: Tensor) -> Tensor:
        """:meth:`parent_frequency` as a float64 tensor on the inputs' device."""
        _, parents = self.selections(obs, action)
        d = len(self.spec)
        counts = F.one_hot(parents, d + 1).sum(dim=0).to(torch.float64)
        return counts / max(1, parents.shape[0])

    def on_eval(self, obs: Tensor, action: Tensor, next_obs: Tensor, step: int) -> dict[str, float]:
        """Update the moving average of the parent-selection frequencies on a held-out batch."""
        freq = self._parent_frequency(obs, action).to(self.parent_freq)
        if int(self.num_evals) == 0:
            self.parent_freq.copy_(freq)
        else:
            gamma = self.config.ema_discount
            self.parent_freq.mul_(gamma).add_(freq, alpha=1.0 - gamma)
        self.num_evals += 1
        rules, _ = self.selections(obs, action)
        used = F.one_hot(rules.reshape(-1), self.config.num_rules).any(dim=0)
        return {"rules_used": float(used.sum())}

    def graph_scores(self) -> npt.NDArray[np.float64]:
        """``(d, d + 1)`` parent-selection frequencies (moving average over :meth:`on_eval`),
        diagonal 1: zeros off the diagonal before the first evaluation."""
        scores = self.parent_freq.detach().cpu().numpy().astype(np.float64)
        d = scores.shape[0]
        scores[np.arange(d), np.arange(d)] = 1.0
        return self.zero_static_rows(scores)
