"""GNN: a C-SWM-style graph neural network over the state variables (Kipf et al. 2020), a baseline
of Sec. 4.2 (following Ke et al. 2021). It assumes every variable may depend on every other.

Each state variable ``i`` is a node. A linear embedder maps its encoding (one-hot or the value) to
a node attribute ``e_i`` (``node_dim``, paper 256), and the action encoding is concatenated to
every node: ``x_i = [e_i, a]``. One round of message passing over the complete directed graph:

* edge network: ``m_ij = f_edge([x_i, x_j])`` for every ordered pair ``i != j`` (``edge_dim``,
  paper 256; hidden ``edge_hidden`` = [256, 256]);
* node network: ``z_j = f_node([x_j, sum_{i != j} m_ij])`` (``node_dim``; hidden ``node_hidden``
  = [256, 256]);
* projection: a linear map per variable from ``z_j`` to the raw outputs of its head
  (Categorical logits or Normal mean and scale, as in every model here).

The first layer of ``f_edge`` is split as ``W [x_i, x_j] = W_src x_i + W_dst x_j`` so that it
costs ``O(d)`` per sample instead of ``O(d^2)``; the hidden layers run on all ``d (d - 1)`` edges
at once, and the last (linear) layer after the sum over senders. The loss is the ``H``-step
negative log-likelihood of :mod:`cdl.models.predictor`.
"""

from __future__ import annotations

import dataclasses
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cdl.models import register
from cdl.models.base import ModelConfig
from cdl.models.layers import PerVariableMLP
from cdl.models.predictor import PredictorModel, check_std_range, check_widths, mlp
from cdl.spec import VariableSpec

__all__ = ["GNN", "GNNConfig"]


@dataclasses.dataclass
class GNNConfig(ModelConfig):
    """Hyperparameters of :class:`GNN` (defaults: the paper's, the same for every environment)."""

    node_dim: int = 256
    """Node attribute width (embedder output and node-network output)."""
    edge_dim: int = 256
    """Edge attribute (message) width."""
    node_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the node network."""
    edge_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the edge network."""
    std_range: tuple[float, float] = (0.001, 0.01)
    """Range of the Normal standard deviation of continuous variables."""
    std_relative: bool = False
    """Read ``std_range`` in units of each continuous variable's spread in the training data
    (of its change with ``residual``) instead of the data's own units (the paper's)."""
    residual: bool = False
    """Predict continuous variables as ``s_j + delta``."""

    def validate(self) -> None:
        for name in ("node_dim", "edge_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        check_widths("node_hidden", self.node_hidden)
        check_widths("edge_hidden", self.edge_hidden)
        check_std_range(self.std_range)


@register
class GNN(PredictorModel):
    """Dense message passing over per-variable nodes; see the module docstring."""

    name = "gnn"
    Config = GNNConfig
    config: GNNConfig
    _variable_order: Tensor

    def __init__(self, spec: VariableSpec, config: GNNConfig | None = None) -> None:
        super().__init__(spec, config if config is not None else GNNConfig())
        cfg = self.config
        d = len(spec)
        self._build_io(spec, cfg.std_range, cfg.residual, cfg.std_relative)
        self.embed_w = nn.ParameterList()
        self.embed_b = nn.ParameterList()
        for g in self.encoder.groups[:-1]:  # nn.Linear's default init, one draw per variable
            bound = 1.0 / g.width**0.5
            m = len(g.inputs)
            w = torch.empty(m, cfg.node_dim, g.width).uniform_(-bound, bound)
            self.embed_w.append(nn.Parameter(w))
            self.embed_b.append(
                nn.Parameter(torch.empty(m, cfg.node_dim, 1).uniform_(-bound, bound))
            )
        width = cfg.node_dim + spec.action.input_size
        edge_widths = [*cfg.edge_hidden, cfg.edge_dim]
        self.edge_src = nn.Linear(width, edge_widths[0])
        self.edge_dst = nn.Linear(width, edge_widths[0], bias=False)
        self.edge_rest = mlp(edge_widths)
        self.node_net = mlp([width + cfg.edge_dim, *cfg.node_hidden, cfg.node_dim])
        self.project = PerVariableMLP(d, cfg.node_dim, (), self.heads.out_dim)
        slot_of_input = [self.encoder.input_of_slot.index(i) for i in range(d)]
        self.register_buffer("_variable_order", torch.tensor(slot_of_input), persistent=False)

    def network(self, groups: list[Tensor], context: object) -> Tensor:
        parts = [
            torch.baddbmm(b, w, x)
            for x, w, b in zip(groups[:-1], self.embed_w, self.embed_b, strict=True)
        ]
        emb = torch.cat(parts, dim=0)[self._variable_order]  # [d, node_dim, N], variable order
        n, d = emb.shape[-1], emb.shape[0]
        action = groups[-1][0].T  # [N, n_a]
        x = torch.cat([emb.permute(2, 0, 1), action[:, None, :].expand(n, d, -1)], dim=-1)
        incoming = self._incoming(self.edge_src(x), self.edge_dst(x))  # [N, j, edge_dim]
        nodes = self.node_net(torch.cat([x, incoming], dim=-1))  # [N, d, node_dim]
        return self.project(nodes.permute(1, 2, 0))

    def _incoming(self, src: Tensor, dst: Tensor) -> Tensor:
        """``sum_{i != j} f_edge([x_i, x_j])`` from the first layer's halves ``[N, d, h]``.

        The edge network's last layer is linear, so it is applied once per receiver to the sum of
        its inputs over the senders (``W sum_i h_ij + (d - 1) b``) instead of once per edge; with
        no hidden layer the messages are linear and the sum costs ``O(d)``.
        """
        d = src.shape[1]
        layers = list(self.edge_rest)
        if not layers:
            return src.sum(dim=1, keepdim=True) - src + (d - 1) * dst
        h = torch.relu(src[:, :, None, :] + dst[:, None, :, :])  # [N, i, j, h]
        own = torch.relu(src + dst)  # the pairs i = j, [N, j, h], to subtract
        for layer in layers[:-1]:
            h, own = layer(h), layer(own)
        summed = h.sum(dim=1) - own  # [N, j, h']
        last = cast(nn.Linear, layers[-1])
        return F.linear(summed, last.weight, (d - 1) * last.bias)
