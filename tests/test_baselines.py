"""The baselines Reg, Modular, GNN and Monolithic: construction, training, masks, persistence."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cdl.eval.prediction import PredictionProtocol, evaluate_prediction, sample_segments
from cdl.models import METHODS, DynamicsModel
from cdl.models.gnn import GNN, GNNConfig
from cdl.models.mlp import Monolithic, MonolithicConfig
from cdl.models.modular import Modular, ModularConfig
from cdl.models.predictor import num_parameters
from cdl.models.reg import Reg, RegConfig
from cdl.spec import ActionSpec, Variable, VariableSpec

BASELINES = ("reg", "modular", "gnn", "mlp")


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _chemical_spec(num_objects: int = 10, num_colors: int = 5) -> VariableSpec:
    variables = []
    for i in range(num_objects):
        variables += [
            Variable(f"obj{i}.color", "categorical", num_colors),
            Variable(f"obj{i}.x", "continuous"),
            Variable(f"obj{i}.y", "continuous"),
        ]
    return VariableSpec(variables, ActionSpec("discrete", num_objects * num_colors))


# Toy dynamics: c0' = action, c1' = c0 (a shift register), x0', x1' ~ N(0, 1) i.i.d.
TOY_SPEC = VariableSpec(
    [
        Variable("c0", "categorical", 3),
        Variable("c1", "categorical", 3),
        Variable("x0", "continuous"),
        Variable("x1", "continuous"),
    ],
    ActionSpec("discrete", 3),
)
TOY_TRUTH = np.eye(4, 5, dtype=bool)
TOY_TRUTH[0, 4] = TOY_TRUTH[1, 0] = True


def _toy_episodes(num_episodes: int, length: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = np.zeros((num_episodes, length + 1, 4), np.float32)
    obs[:, 0, :2] = rng.integers(0, 3, (num_episodes, 2))
    obs[:, :, 2:] = rng.normal(0.0, 1.0, (num_episodes, length + 1, 2))
    actions = rng.integers(0, 3, (num_episodes, length))
    for t in range(length):
        obs[:, t + 1, 0] = actions[:, t]
        obs[:, t + 1, 1] = obs[:, t, 0]
    return obs, actions


def _train_toy(model: DynamicsModel, steps: int, lr: float = 3e-3, horizon: int = 2) -> None:
    obs, actions = _toy_episodes(200, 20, seed=0)
    rng = np.random.default_rng(1)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    for step in range(steps):
        e = rng.integers(0, obs.shape[0], 32)[:, None]
        t = rng.integers(0, actions.shape[1] - horizon + 1, 32)[:, None]
        o = torch.from_numpy(obs[e, t + np.arange(horizon + 1)])
        a = torch.from_numpy(actions[e, t + np.arange(horizon)])
        loss, info = model.loss(o, a, step)
        assert math.isfinite(float(loss.detach())) and "nll" in info
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()


def _toy_segments():
    obs, actions = _toy_episodes(40, 20, seed=5)
    n = obs.shape[0] * actions.shape[1]
    episode = np.repeat(np.arange(obs.shape[0]), actions.shape[1])
    return sample_segments(
        obs[:, :-1].reshape(n, 4),
        actions.reshape(n),
        obs[:, 1:].reshape(n, 4),
        episode,
        num_starts=500,
        horizon=3,
    )


TOY_PROTOCOL = PredictionProtocol((0, 1), "accuracy", perturbed=(2, 3), sigmas=(1000.0,))

SMALL_GNN = {"node_dim": 64, "edge_dim": 64, "node_hidden": (64,), "edge_hidden": (64,)}


def _toy_model(name: str, **overrides) -> DynamicsModel:
    cls = METHODS[name]
    base = cls.Config.for_env("chemical", "chain").to_dict()
    base["std_range"] = (0.1, 2.0)  # the toy positions have std 1
    if name == "gnn":
        base.update(SMALL_GNN)
    torch.manual_seed(0)
    return cls(TOY_SPEC, cls.Config.from_dict({**base, **overrides}))


# ---------------------------------------------------------------------------------------------


def test_methods_registered_with_paper_sizes(capsys) -> None:
    for name in ("cdl", *BASELINES):
        assert METHODS[name].name == name
    assert ModularConfig.for_env("chemical").feature_dim == 64
    assert ModularConfig.for_env("chemical").predictor_hidden == (64, 32)
    assert ModularConfig.for_env("physical").predictor_hidden == (128, 128)
    assert ModularConfig.for_env("manipulation").feature_dim == 128
    assert RegConfig.for_env("chemical").penalty == 0.002
    assert RegConfig.for_env("chemical").penalty_start == 100_000
    assert RegConfig.for_env("manipulation").penalty_start == 750_000
    assert RegConfig.for_env("physical").penalty == 0.0
    assert RegConfig.for_env("chemical").threshold == 0.5
    assert MonolithicConfig.for_env("chemical").hidden == (256, 256, 256)
    assert MonolithicConfig.for_env("manipulation").hidden == (512, 512, 512)
    gnn = GNNConfig.for_env("chemical")
    assert (gnn.node_dim, gnn.edge_dim, gnn.node_hidden, gnn.edge_hidden) == (
        256,
        256,
        (256, 256),
        (256, 256),
    )
    spec = _chemical_spec()
    counts = {}
    for name in ("cdl", *BASELINES):
        cls = METHODS[name]
        counts[name] = num_parameters(cls(spec, cls.Config.for_env("chemical", "collider")))
        print(f"{name:>8}: {counts[name]:>9,} parameters (chemical, 10 objects)")
    assert "gnn" in capsys.readouterr().out
    d = len(spec)
    # CDL, Reg and Modular share one architecture; Reg adds its d x (d + 1) edge logits.
    assert counts["modular"] == counts["cdl"]
    assert counts["reg"] == counts["modular"] + d * (d + 1)
    # Monolithic: 120 inputs (10 x 5 one-hot colors, 20 positions, 50 actions) -> 3 x 256 ->
    # 30 variables x 5 head outputs.
    assert counts["mlp"] == 120 * 256 + 256 + 2 * (256 * 256 + 256) + 256 * 150 + 150


@pytest.mark.parametrize("name", BASELINES)
def test_every_baseline_learns_the_toy_dynamics(name: str) -> None:
    model = _toy_model(name)
    seg = _toy_segments()
    before = evaluate_prediction(model, seg, TOY_PROTOCOL)
    _train_toy(model, steps=400)
    after = evaluate_prediction(model, seg, TOY_PROTOCOL)
    # Chance is 1/3 per color; the dynamics are deterministic, so a trained model is exact.
    assert before["id"]["accuracy"][0] < 0.7
    assert after["id"]["accuracy"] == pytest.approx([1.0, 1.0, 1.0], abs=0.02)
    assert after["id"]["log_likelihood"][0] > before["id"]["log_likelihood"][0]
    pred = model.rollout(torch.from_numpy(seg.obs[:7]), torch.from_numpy(seg.actions[:7]))
    assert pred.shape == (7, 3, 4)
    if name != "reg":
        # Dense models read the (spurious) positions: sigma = 1000 start states break them.
        assert after["ood"]["1000"]["accuracy"][0] < 0.9
        assert model.graph_scores() is None and model.causal_graph() is None


def test_reg_recovers_the_toy_graph_and_ignores_ood_positions() -> None:
    model = _toy_model("reg", penalty=0.1, penalty_start=0)
    _train_toy(model, steps=400)
    scores = model.graph_scores()
    assert scores.shape == (4, 5) and ((scores >= 0) & (scores <= 1)).all()
    np.testing.assert_array_equal(model.causal_graph(), TOY_TRUTH)
    result = evaluate_prediction(model, _toy_segments(), TOY_PROTOCOL)
    assert result["id"]["accuracy"] == pytest.approx([1.0, 1.0, 1.0], abs=0.02)
    assert result["ood"]["1000"]["accuracy"] == result["id"]["accuracy"]


def test_reg_mask_samples_are_bernoulli_with_the_edge_probabilities() -> None:
    model = Reg(TOY_SPEC, RegConfig())
    logits = torch.linspace(-2.0, 2.0, 20).reshape(4, 5)
    with torch.no_grad():
        model.edge_logits.copy_(logits)
    n = 20_000
    mask = model.training_context(n, torch.device("cpu"))
    assert isinstance(mask, torch.Tensor) and mask.shape == (5, 4, n)
    assert set(torch.unique(mask.detach()).tolist()) <= {0.0, 1.0}
    # Back to graph order: [S, J, n] -> [J, S] frequencies.
    freq = model.encoder.to_slots(torch.arange(20).reshape(4, 5)).flatten()
    observed = np.zeros(20)
    observed[freq.numpy()] = mask.detach().mean(dim=2).flatten().numpy()
    p = torch.sigmoid(logits).flatten().numpy()
    diag = np.eye(4, 5, dtype=bool).flatten()
    assert (observed[diag] == 1.0).all()  # Assumption A3: never masked
    bound = 5 * np.sqrt(p * (1 - p) / n)  # 5 sigma per entry
    assert (np.abs(observed - p)[~diag] < bound[~diag]).all()
    # The straight-through estimator passes a gradient to the logits.
    (mask * torch.randn_like(mask)).sum().backward()
    assert (
        model.edge_logits.grad is not None
        and model.edge_logits.grad[~torch.eye(4, 5).bool()].abs().sum() > 0
    )


def test_reg_penalty_starts_at_penalty_start() -> None:
    model = Reg(TOY_SPEC, RegConfig(penalty=0.5, penalty_start=10))
    assert model.penalty(9)[0] is None
    value, info = model.penalty(10)
    expected = 0.5 * 16 * RegConfig().init_prob  # 16 off-diagonal edges
    assert float(value.detach()) == pytest.approx(expected, rel=1e-6)
    assert info["edge_prob_sum"] == pytest.approx(16 * RegConfig().init_prob, rel=1e-6)
    assert Reg(TOY_SPEC, RegConfig(penalty=0.0, penalty_start=0)).penalty(5)[0] is None


def test_gnn_needs_messages_and_mlp_all_inputs() -> None:
    """Changing c0 must change GNN's and Monolithic's prediction of c1 (they see across nodes)."""
    for model in (
        GNN(TOY_SPEC, GNNConfig(**SMALL_GNN, std_range=(0.1, 2.0))),
        Monolithic(TOY_SPEC, MonolithicConfig(std_range=(0.1, 2.0))),
    ):
        obs = torch.zeros(3, 4)
        obs[:, 0] = torch.tensor([0.0, 1.0, 2.0])
        action = torch.zeros(3, dtype=torch.long)
        next_obs = torch.zeros(3, 4)
        lp = model.log_prob(obs, action, next_obs)
        assert lp.shape == (3, 4)
        assert len(set(lp[:, 1].tolist())) == 3


@pytest.mark.parametrize("edge_hidden", [(), (8,), (8, 6)])
def test_gnn_message_sum_matches_the_per_edge_formulation(edge_hidden: tuple[int, ...]) -> None:
    """The last edge layer applied after the sum over senders gives the per-edge messages' sum."""
    torch.manual_seed(0)
    model = GNN(
        TOY_SPEC, GNNConfig(node_dim=5, edge_dim=7, node_hidden=(9,), edge_hidden=edge_hidden)
    )
    x = torch.randn(11, 4, 5 + 3)  # [N, d, node_dim + action]
    src, dst = model.edge_src(x), model.edge_dst(x)
    pre = src[:, :, None, :] + dst[:, None, :, :]  # [N, i, j, h]
    messages = model.edge_rest(torch.relu(pre)) if len(model.edge_rest) else pre
    off_diagonal = ~torch.eye(4, dtype=torch.bool)[None, :, :, None]
    reference = (messages * off_diagonal).sum(dim=1)
    torch.testing.assert_close(model._incoming(src, dst), reference, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", BASELINES)
def test_save_load_round_trip(tmp_path, name: str) -> None:
    model = _toy_model(name)
    _train_toy(model, steps=5)
    model.save(tmp_path / "m")
    loaded = DynamicsModel.load(tmp_path / "m")
    assert type(loaded) is type(model) and loaded.config == model.config
    obs, actions = _toy_episodes(4, 3, seed=9)
    o, a = torch.from_numpy(obs[:, 0]), torch.from_numpy(actions[:, 0])
    torch.testing.assert_close(loaded.log_prob(o, a, o), model.log_prob(o, a, o))
    if name == "reg":
        np.testing.assert_array_equal(loaded.graph_scores(), model.graph_scores())
        assert loaded.threshold == 0.5


@pytest.mark.parametrize(
    ("cls", "fields", "match"),
    [
        (Modular, {"feature_dim": 0}, "feature_dim"),
        (Modular, {"predictor_hidden": (64, 0)}, "predictor_hidden"),
        (Reg, {"penalty": -1.0}, "penalty"),
        (Reg, {"threshold": 1.5}, "threshold"),
        (Reg, {"init_prob": 1.0}, "init_prob"),
        (Reg, {"temperature": 0.0}, "temperature"),
        (GNN, {"edge_dim": 0}, "edge_dim"),
        (GNN, {"std_range": (0.1, 0.01)}, "std_range"),
        (Monolithic, {"hidden": (0,)}, "hidden"),
    ],
)
def test_invalid_config_names_the_field(cls, fields, match) -> None:
    with pytest.raises(ValueError, match=match):
        cls(TOY_SPEC, cls.Config(**fields))


@pytest.mark.parametrize("name", BASELINES)
def test_bad_shapes_raise_value_error(name: str) -> None:
    model = _toy_model(name)
    with pytest.raises(ValueError, match=r"obs must have shape \[B, 4\]"):
        model.predict(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="discrete action"):
        model.log_prob(torch.zeros(2, 4), torch.zeros(3, dtype=torch.long), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="H >= 1"):
        model.loss(torch.zeros(2, 1, 4), torch.zeros(2, 0, dtype=torch.long), 0)
    with pytest.raises(ValueError, match="actions must start with shape"):
        model.loss(torch.zeros(2, 3, 4), torch.zeros(2, 1, dtype=torch.long), 0)
    with pytest.raises(TypeError, match="Config"):
        METHODS[name](TOY_SPEC, object())  # type: ignore[arg-type]


def test_continuous_actions_and_residual_heads() -> None:
    spec = VariableSpec(
        [Variable("eef_x", "continuous"), Variable("mkr1_x", "continuous")],
        ActionSpec("continuous", 4, -1.0, 1.0),
    )
    for name in BASELINES:
        cls = METHODS[name]
        cfg = cls.Config.for_env("manipulation")
        if name == "gnn":
            cfg = GNNConfig(**SMALL_GNN, residual=True)
        assert cfg.residual
        model = cls(spec, cfg)
        obs = torch.randn(5, 3, 2) * 0.1
        actions = torch.rand(5, 2, 4) * 2 - 1
        loss, _ = model.loss(obs, actions, 0)
        loss.backward()
        assert model.predict(obs[:, 0], actions[:, 0]).shape == (5, 2)
