"""CDL model, shared layers and the fused feature kernel (no training beyond a few updates)."""

from __future__ import annotations

import copy
import dataclasses
import os

import numpy as np
import pytest
import torch

from cdl.data import make_env
from cdl.models import CDL, METHODS, CDLConfig, DynamicsModel
from cdl.models.layers import InputEncoder, PerInputFeatures, VariableHeads, masked_max
from cdl.spec import ActionSpec, Variable, VariableSpec
from conftest import run_in_fork


def mixed_spec(action: str = "discrete") -> VariableSpec:
    state = [
        Variable("c0", "categorical", 3),
        Variable("x0", "continuous"),
        Variable("c1", "categorical", 3),
        Variable("c2", "categorical", 4),
        Variable("x1", "continuous"),
    ]
    return VariableSpec(state, ActionSpec(action, 6 if action == "discrete" else 2))


def random_batch(spec: VariableSpec, n: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    cols = []
    for v in spec.state:
        if v.is_categorical:
            cols.append(torch.randint(v.num_classes, (n,), generator=gen).float())
        else:
            cols.append(0.01 * torch.randn(n, generator=gen))
    obs = torch.stack(cols, dim=1)
    if spec.action.is_discrete:
        action = torch.randint(spec.action.n, (n,), generator=gen)
    else:
        action = torch.rand(n, spec.action.n, generator=gen) * 2 - 1
    return obs, action


@pytest.mark.parametrize("action", ["discrete", "continuous"])
@pytest.mark.parametrize("mask_kind", ["none", "shared", "per_sample"])
def test_fused_pool_matches_tensor_formulation(action: str, mask_kind: str) -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    spec = mixed_spec(action)
    enc = InputEncoder(spec)
    feats = PerInputFeatures(enc, len(spec), 8)
    obs, act = random_batch(spec, 17, gen)
    groups = enc.encode(obs, act)
    for g in groups[:-1]:
        g.requires_grad_(True)
    s, j, n = enc.num_slots, len(spec), obs.shape[0]
    mask = {
        "none": None,
        "shared": torch.rand(s, j, generator=gen) > 0.4,
        "per_sample": torch.rand(s, j, n, generator=gen) > 0.4,
    }[mask_kind]
    if mask is not None:
        mask[0] = True  # every output keeps an input
    fused = feats.pool(groups, mask)
    reference = masked_max(feats(groups), mask)
    torch.testing.assert_close(fused, reference, rtol=0, atol=1e-6)
    weight = torch.randn(fused.shape, generator=gen)
    inputs = [*feats.parameters(), *groups[:-1]]
    g_fused = torch.autograd.grad((fused * weight).sum(), inputs)
    g_ref = torch.autograd.grad((reference * weight).sum(), inputs)
    for a, b in zip(g_fused, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_fused_kernels_run_after_fork(fresh_process: bool) -> None:
    """rayon's global pool has no threads in a forked child (a data-loader worker, a
    multiprocessing fork): the fused forward, top-2, dropped-input and backward kernels must run
    there on the calling thread, with the same results, instead of waiting forever. (The
    kernels are called directly: torch's own autograd engine does not survive a fork.)"""
    if not fresh_process:
        return
    from cdl import _core

    rng = np.random.default_rng(0)
    j, k, f, n = 6, 12, 16, 512
    x = rng.standard_normal((n, k)).astype(np.float32)
    w = rng.standard_normal((j, k, f)).astype(np.float32)
    b = rng.standard_normal((j, k // 2, f)).astype(np.float32)
    starts = np.arange(0, k + 1, 2, dtype=np.int64)
    mask = rng.random((n, j, k // 2)) > 0.3
    mask[:, :, :2] = True
    grad = rng.standard_normal((j, n, f)).astype(np.float32)

    def kernels() -> bytes:
        out, arg = _core.max_features_forward(x, w, b, starts, mask)
        top2 = _core.max_features_top2(x, w, b, starts, mask)
        dropped = _core.max_features_dropped(x, w, b, starts)
        grads = _core.max_features_backward(x, w, starts, arg, grad, np.ones(k // 2, bool))
        return b"".join(a.tobytes() for a in (out, arg, *top2, dropped, *grads))

    expected = kernels()  # the global pool is up
    assert run_in_fork(kernels, "in a fused kernel") == expected


@pytest.mark.parametrize("action", ["discrete", "continuous"])
@pytest.mark.parametrize("mask_kind", ["shared", "per_sample"])
def test_fused_zeroed_pool_matches_tensor_formulation(action: str, mask_kind: str) -> None:
    """Reg's pooling ``max_i m_i f^i``: values and the gradients of x, weights, biases and the
    (straight-through) mask, the zero-tie split among masked inputs included."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(2)
    spec = mixed_spec(action)
    enc = InputEncoder(spec)
    feats = PerInputFeatures(enc, len(spec), 8)
    with torch.no_grad():
        feats.bias.normal_(generator=gen)
    obs, act = random_batch(spec, 23, gen)
    groups = enc.encode(obs, act)
    for g in groups[:-1]:
        g.requires_grad_(True)
    s, j, n = enc.num_slots, len(spec), obs.shape[0]
    shape = (s, j) if mask_kind == "shared" else (s, j, n)
    soft = torch.rand(shape, generator=gen).requires_grad_(True)
    mask = (soft > 0.5).float() + (soft - soft.detach())
    fused = feats.pool_zeroed(groups, mask)
    full = mask[:, :, None].expand(s, j, n) if mask_kind == "shared" else mask
    reference = (feats(groups) * full[:, :, None, :]).amax(dim=0)
    torch.testing.assert_close(fused, reference, rtol=0, atol=1e-6)
    assert bool((reference == 0).any()), "the case needs outputs whose max is a masked input"
    weight = torch.randn(fused.shape, generator=gen)
    inputs = [*feats.parameters(), *groups[:-1], soft]
    g_fused = torch.autograd.grad((fused * weight).sum(), inputs)
    g_ref = torch.autograd.grad((reference * weight).sum(), inputs)
    for a, b in zip(g_fused, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_fused_pool_rejects_an_output_without_inputs() -> None:
    spec = mixed_spec()
    enc = InputEncoder(spec)
    feats = PerInputFeatures(enc, len(spec), 4)
    obs, act = random_batch(spec, 3, torch.Generator().manual_seed(0))
    mask = torch.ones(enc.num_slots, len(spec), dtype=torch.bool)
    mask[:, 2] = False
    with pytest.raises(ValueError, match="output 2"):
        feats.pool(enc.encode(obs, act), mask)


def test_heads_normalise_and_clip_std() -> None:
    spec = mixed_spec()
    heads = VariableHeads(spec, std_range=(0.001, 0.01))
    out = 5 * torch.randn(len(spec), heads.out_dim, 7)
    # Categorical: the probabilities over all classes sum to one; padded classes get none.
    for j, v in enumerate(spec.state):
        if not v.is_categorical:
            continue
        total = torch.zeros(7)
        for c in range(v.num_classes):
            target = torch.zeros(len(spec), 7)
            target[j] = c
            total += heads.log_prob(out, target)[j].exp()
        torch.testing.assert_close(total, torch.ones(7))
    # Continuous: the density at the mean is 1 / (sqrt(2 pi) std) with std in the range.
    mean = heads.mode(out)
    lp = heads.log_prob(out, mean)
    for j, v in enumerate(spec.state):
        if v.is_categorical:
            continue
        std = torch.exp(-lp[j] - 0.5 * np.log(2 * np.pi))
        assert torch.all(std >= 0.001 * (1 - 1e-4)) and torch.all(std <= 0.01 * (1 + 1e-4))


@pytest.mark.parametrize("extractor_hidden", [(), (8,)])
def test_cmi_batch_equals_explicit_masking(extractor_hidden: tuple[int, ...]) -> None:
    """Fused kernel (linear extractors) and top-2 (MLP extractors) vs one pass per mask."""
    torch.manual_seed(0)
    spec = mixed_spec()
    d = len(spec)
    config = CDLConfig(feature_dim=16, predictor_hidden=(16,), extractor_hidden=extractor_hidden)
    model = CDL(spec, config)
    assert model.features.linear == (extractor_hidden == ())
    obs, act = random_batch(spec, 20, torch.Generator().manual_seed(2))
    nxt, _ = random_batch(spec, 20, torch.Generator().manual_seed(3))
    with torch.no_grad():
        cmi = model.cmi_batch(obs, act, nxt)
        # The reference in float64: the Normal heads' std of 0.001 turns float32 rounding of
        # a mean into ~1e-4 nats, which two float32 paths need not share.
        ref = copy.deepcopy(model).double()
        feats = ref.features(ref.encoder.encode(obs.double(), act))
        target, current = nxt.T.contiguous().double(), obs.T.contiguous().double()
        lp_full = ref.heads.log_prob(ref.predictor(masked_max(feats)), target, current)
        expected = torch.zeros(d, d + 1, dtype=torch.float64)
        for i in range(d + 1):  # graph column i = slot slot_of_input[i]
            mask = torch.ones(d + 1, d, dtype=torch.bool)
            mask[ref.encoder._slot_of_input[i]] = False
            out = ref.predictor(masked_max(feats, mask))
            expected[:, i] = (lp_full - ref.heads.log_prob(out, target, current)).mean(dim=1)
    assert float(expected.abs().max()) > 0.05  # a test of something
    torch.testing.assert_close(cmi.double(), expected, rtol=1e-3, atol=5e-4)
    before = model.cmi()
    model.on_eval(obs, act, nxt, step=10)
    np.testing.assert_allclose(model.cmi(), 0.999 * before + 0.001 * cmi.numpy(), rtol=1e-5)


def test_causal_model_ignores_non_parents() -> None:
    torch.manual_seed(0)
    spec = mixed_spec()
    d = len(spec)
    model = CDL(spec, CDLConfig(feature_dim=8, predictor_hidden=(8,), threshold=0.5))
    graph = np.eye(d, d + 1, dtype=bool)
    graph[2, 0] = True  # c0 -> c1'
    graph[:, d] = True  # the action affects everything
    model.cmi_ema.copy_(torch.from_numpy(graph.astype(np.float32)))
    np.testing.assert_array_equal(model.causal_graph(), graph)
    gen = torch.Generator().manual_seed(4)
    obs, act = random_batch(spec, 9, gen)
    nxt, _ = random_batch(spec, 9, gen)
    base = model.log_prob(obs, act, nxt)
    changed = obs.clone()
    changed[:, 3] = (changed[:, 3] + 1) % 4  # c2 is a parent of c2' only
    after = model.log_prob(changed, act, nxt)
    others = [j for j in range(d) if j != 3]
    torch.testing.assert_close(after[:, others], base[:, others])
    assert not torch.allclose(after[:, 3], base[:, 3])
    changed = obs.clone()
    changed[:, 0] = (changed[:, 0] + 1) % 3  # c0 is a parent of c0' and c1'
    after = model.log_prob(changed, act, nxt)
    assert not torch.allclose(after[:, 2], base[:, 2])
    torch.testing.assert_close(after[:, [1, 3, 4]], base[:, [1, 3, 4]])


def test_loss_is_deterministic_and_trains() -> None:
    spec = mixed_spec()

    def run() -> list[float]:
        torch.manual_seed(0)
        model = CDL(spec, CDLConfig(feature_dim=16, predictor_hidden=(16,)))
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        gen = torch.Generator().manual_seed(5)
        obs = torch.stack([random_batch(spec, 32, gen)[0] for _ in range(3)], dim=1)
        actions = torch.randint(6, (32, 2), generator=gen)
        losses = []
        for step in range(30):
            loss, info = model.loss(obs, actions, step)
            assert set(info) >= {"nll_full", "nll_drop"}
            assert ("nll_causal" in info) == (step % 10 == 0)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        return losses

    first, second = run(), run()
    assert first == second
    assert np.mean(first[-5:]) < np.mean(first[:5])


def test_predict_rollout_and_abstraction() -> None:
    torch.manual_seed(0)
    spec = mixed_spec()
    d = len(spec)
    model = CDL(spec, CDLConfig(feature_dim=8, predictor_hidden=(8,), threshold=0.5))
    graph = np.eye(d, d + 1, dtype=bool)
    graph[0, d] = True  # a -> c0
    graph[2, 0] = True  # c0 -> c1
    graph[2, 3] = True  # c2 -> c1: c2 action-relevant; x0, x1 irrelevant
    model.cmi_ema.copy_(torch.from_numpy(graph.astype(np.float32)))
    gen = torch.Generator().manual_seed(6)
    obs, _ = random_batch(spec, 5, gen)
    actions = torch.randint(6, (5, 4), generator=gen)
    with torch.no_grad():
        states = model.rollout(obs, actions)
        assert states.shape == (5, 4, d)
        step = obs
        for t in range(4):
            step = model.predict(step, actions[:, t])
            torch.testing.assert_close(states[:, t], step)
        abstract = model.abstract_model()
        np.testing.assert_array_equal(abstract.kept, [0, 2, 3])
        # The abstract model is a CDL of its own over the 3 kept variables (4 input slots).
        assert abstract.sub is not None and len(abstract.sub.spec) == 3
        assert abstract.sub.features.weight.shape[0] == 3
        assert sum(p.numel() for p in abstract.sub.parameters()) < sum(
            p.numel() for p in model.parameters()
        )
        kept = torch.from_numpy(abstract.kept)
        torch.testing.assert_close(
            abstract.rollout(obs[:, kept], actions), states[:, :, kept], rtol=0, atol=0
        )
        nxt, _ = random_batch(spec, 5, gen)
        torch.testing.assert_close(
            abstract.log_prob(obs[:, kept], actions[:, 0], nxt[:, kept]),
            model.log_prob(obs, actions[:, 0], nxt)[:, kept],
        )
    assert abstract.graph.shape == (3, 4)


def test_save_load_round_trip(tmp_path) -> None:
    torch.manual_seed(0)
    spec = mixed_spec("continuous")
    model = CDL(spec, CDLConfig(feature_dim=8, predictor_hidden=(8, 4), threshold=0.03))
    obs, act = random_batch(spec, 8, torch.Generator().manual_seed(1))
    model.on_eval(obs, act, random_batch(spec, 8, torch.Generator().manual_seed(2))[0], step=10)
    model.save(tmp_path / "m")
    loaded = DynamicsModel.load(tmp_path / "m.safetensors")
    assert isinstance(loaded, CDL) and loaded.config == model.config
    np.testing.assert_array_equal(loaded.cmi(), model.cmi())
    obs, act = random_batch(spec, 4, torch.Generator().manual_seed(3))
    torch.testing.assert_close(loaded.predict(obs, act), model.predict(obs, act))
    with pytest.raises(ValueError, match="does not exist"):
        CDL.load(tmp_path / "missing")
    other = CDL(mixed_spec(), CDLConfig(feature_dim=8, predictor_hidden=(8, 4)))
    other.save(tmp_path / "other")
    (tmp_path / "m.safetensors").replace(tmp_path / "other.safetensors")
    with pytest.raises(ValueError, match="does not fit"):
        CDL.load(tmp_path / "other")


def test_config_validation_and_bad_inputs() -> None:
    spec = mixed_spec()
    for field, value in [
        ("feature_dim", 0),
        ("predictor_hidden", (8, 0)),
        ("std_range", (0.01, 0.001)),
        ("ema_discount", 1.0),
        ("causal_every", 0),
        ("threshold", -1.0),
    ]:
        with pytest.raises(ValueError, match=field):
            CDL(spec, CDLConfig(**{field: value}))
    with pytest.raises(ValueError, match="unknown CDLConfig field"):
        CDLConfig.from_dict({"feature_dims": 3})
    with pytest.raises(TypeError, match="VariableSpec"):
        CDL("spec", CDLConfig())  # type: ignore[arg-type]
    model = CDL(spec, CDLConfig(feature_dim=4, predictor_hidden=()))
    obs, act = random_batch(spec, 3, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"obs must have shape \[B, 5\]"):
        model.predict(obs[:, :4], act)
    with pytest.raises(ValueError, match="discrete action"):
        model.predict(obs, act[:2])
    with pytest.raises(ValueError, match="H >= 1"):
        model.loss(obs[:, None], act[:, None], 0)
    assert METHODS["cdl"] is CDL


def test_paper_defaults_per_env() -> None:
    assert CDLConfig.for_env("chemical", "chain").threshold == 0.05
    assert CDLConfig.for_env("chemical", "full").threshold == 0.01
    physical = CDLConfig.for_env("physical")
    assert (physical.feature_dim, physical.predictor_hidden) == (128, (128, 128))
    manipulation = CDLConfig.for_env("manipulation")
    assert (manipulation.feature_dim, manipulation.threshold) == (128, 0.002)


def test_straight_through_gumbel_samples_the_softmax() -> None:
    from cdl.models.layers import straight_through_gumbel

    torch.manual_seed(0)
    logits = torch.tensor([0.5, -1.0, 2.0, 0.0]).repeat(20_000, 1).requires_grad_(True)
    sample = straight_through_gumbel(logits, dim=1)
    assert set(torch.unique(sample.detach()).tolist()) == {0.0, 1.0}
    torch.testing.assert_close(sample.detach().sum(dim=1), torch.ones(20_000))
    counts = sample.detach().sum(dim=0).numpy()
    expected = 20_000 * torch.softmax(logits[0].detach(), dim=0).numpy()
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 16.3  # chi-square, 3 degrees of freedom, p = 0.001
    (sample * torch.arange(4.0)).sum().backward()
    assert logits.grad is not None and torch.all(logits.grad.abs().sum(dim=1) > 0)


def test_mlp_extractors_train_through_the_tensor_path() -> None:
    torch.manual_seed(0)
    spec = mixed_spec()
    model = CDL(spec, CDLConfig(feature_dim=8, predictor_hidden=(8,), extractor_hidden=(8,)))
    gen = torch.Generator().manual_seed(8)
    obs = torch.stack([random_batch(spec, 16, gen)[0] for _ in range(3)], dim=1)
    actions = torch.randint(6, (16, 2), generator=gen)
    loss, info = model.loss(obs, actions, step=0)
    assert "nll_causal" in info and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in model.features.hidden_w)


def test_every_input_holds_the_max_in_its_share_of_dimensions_at_init() -> None:
    # The max over inputs only passes gradient to the arg-max input, so an input that never
    # holds the max never learns. At init (after standardisation) each of the S inputs must hold
    # it in about 1/S of the (output, feature, sample) cells, whatever its encoding: 5-class
    # colours, 50-way one-hot actions, and positions with std 0.01 alike. (Fan-in-scaled
    # one-hot weights and uniform biases gave the action 0%, each colour 0.3% and each
    # position 5%.)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(3)
    spec = make_env("chemical", 1, 0, num_objects=10).variables
    model = CDL(spec)
    obs, act = random_batch(spec, 512, gen)
    model.fit_normalization(obs.numpy(), obs.numpy())
    feats = model.features(model.encoder.encode(obs, act))  # [S, J, F, N]
    share = torch.bincount(feats.argmax(dim=0).flatten(), minlength=feats.shape[0]).float()
    share = share / share.sum()
    slots = model.encoder.num_slots
    assert share.min() > 0.5 / slots, share
    assert share.max() < 2.0 / slots, share


def test_normalisation_makes_the_likelihood_scale_equivariant() -> None:
    # Same weights, data x' = a * x + b on the continuous variables (std range scaled by a):
    # every continuous log-likelihood shifts by exactly -log(a), categorical ones not at all.
    gen = torch.Generator().manual_seed(5)
    spec = mixed_spec()
    obs, act = random_batch(spec, 64, gen)
    nxt, _ = random_batch(spec, 64, gen)
    cont = torch.tensor([not v.is_categorical for v in spec.state])
    a, b = 250.0, -3.0
    obs2, nxt2 = (torch.where(cont, a * t + b, t) for t in (obs, nxt))
    lps = []
    for (o, n), lo, hi in (((obs, nxt), 0.001, 0.01), ((obs2, nxt2), 0.001 * a, 0.01 * a)):
        torch.manual_seed(0)
        model = CDL(spec, CDLConfig(std_range=(lo, hi)))
        model.fit_normalization(o.numpy(), n.numpy())
        lps.append(model.log_prob(o, act, n))
    shift = torch.where(cont, -np.log(a), 0.0).expand_as(lps[0])
    torch.testing.assert_close(lps[1], lps[0] + shift, rtol=1e-4, atol=2e-3)
    loc = model.encoder.input_loc[cont]
    torch.testing.assert_close(loc, obs2[:, cont].mean(dim=0), rtol=1e-4, atol=1e-4)


def test_fit_normalization_validates_shapes_and_is_saved(tmp_path) -> None:
    spec = mixed_spec()
    model = CDL(spec)
    with pytest.raises(ValueError, match="obs and next_obs"):
        model.fit_normalization(np.zeros((4, 3)), np.zeros((4, 3)))
    gen = torch.Generator().manual_seed(2)
    obs, _ = random_batch(spec, 32, gen)
    model.fit_normalization(obs.numpy() * 7 + 1, obs.numpy())
    model.save(tmp_path / "m")
    loaded = DynamicsModel.load(tmp_path / "m")
    torch.testing.assert_close(loaded.encoder.input_scale, model.encoder.input_scale)
    torch.testing.assert_close(loaded.heads.target_loc, model.heads.target_loc)
    # A constant continuous input gets scale 1 (no division by zero), a constant target 0.
    const = obs.numpy().copy()
    const[:, 1] = 4.0
    model.fit_normalization(const, const)
    assert float(model.encoder.input_scale[1]) == 1.0
    assert float(model.encoder.input_loc[1]) == pytest.approx(4.0)
    x1 = list(model.heads.outputs).index(1)
    assert float(model.heads.target_scale[x1, 0]) == 0.0


@pytest.mark.parametrize("method", ["cdl", "reg", "modular", "gnn", "mlp", "nps"])
@pytest.mark.parametrize(
    ("residual", "std_relative"), [(True, False), (False, False), (True, True)]
)
def test_a_constant_target_is_predicted_exactly_untrained(
    method: str, residual: bool, std_relative: bool
) -> None:
    """A continuous variable that never changes in the data (residual heads: ``x1(t+1) ==
    x1(t)`` with ``x1`` varying across transitions, like a fixed cube's position; plain heads:
    one value everywhere) is predicted exactly by an untrained model of every kind, whatever
    its weights output: its target unit is 0. Before, the unit was 1, so the prediction was
    off by the network's raw output in the variable's own units."""
    torch.manual_seed(0)
    spec = mixed_spec("continuous")
    gen = torch.Generator().manual_seed(5)
    obs, act = random_batch(spec, 256, gen)
    nxt, _ = random_batch(spec, 256, gen)
    if residual:
        obs[:, 4] = torch.rand(256, generator=gen) - 0.5
        nxt[:, 4] = obs[:, 4]
    else:
        obs[:, 4] = nxt[:, 4] = 0.25
    cls = METHODS[method]
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    config = {"residual": residual}
    if std_relative:
        if "std_relative" not in fields:
            pytest.skip(f"{method} has no std_relative heads")
        config["std_relative"] = True
    model = cls(spec, cls.Config(**config))
    model.fit_normalization(obs.numpy(), nxt.numpy())
    with torch.no_grad():
        pred = model.predict(obs, act)
        lp = model.log_prob(obs, act, nxt)
    torch.testing.assert_close(pred[:, 4], nxt[:, 4])
    assert torch.isfinite(lp).all()


@pytest.mark.parametrize("action", ["discrete", "continuous"])
def test_a_variable_that_never_changes_has_no_cause_but_itself(action: str, tmp_path) -> None:
    """``fit_normalization`` marks the variables with ``s_j(t+1) == s_j(t)`` in every transition;
    CDL's CMI (fused and tensor paths) and Reg's and NPS's scores are 0 off the diagonal in
    their rows, and the mark survives save / load."""
    torch.manual_seed(0)
    spec = mixed_spec(action)
    d = len(spec)
    gen = torch.Generator().manual_seed(4)
    obs, act = random_batch(spec, 64, gen)
    nxt, _ = random_batch(spec, 64, gen)
    nxt[:, 1] = obs[:, 1]  # x0 never changes (it still varies across transitions)
    nxt[:, 3] = obs[:, 3]  # c2 never changes
    nxt[:-1, 4] = obs[:-1, 4]  # x1 changes in one transition only: not static
    static = [1, 3]
    for extractor_hidden in [(), (8,)]:
        model = CDL(
            spec,
            CDLConfig(feature_dim=16, predictor_hidden=(16,), extractor_hidden=extractor_hidden),
        )
        model.fit_normalization(obs.numpy(), nxt.numpy())
        assert model.static_targets.tolist() == [j in static for j in range(d)]
        cmi = model.cmi_batch(obs, act, nxt)
        model.static_targets.fill_(False)
        raw = model.cmi_batch(obs, act, nxt)
        assert float(raw[static][:, [0, 2, 4, 5]].abs().max()) > 0  # a test of something
        expected = raw.clone()
        for j in static:
            expected[j, [i for i in range(d + 1) if i != j]] = 0.0
        torch.testing.assert_close(cmi, expected, rtol=0, atol=0)
    for method in ["reg", "nps"]:
        klass = METHODS[method]
        other = klass(spec, klass.Config())
        raw = other.graph_scores().copy()
        other.fit_normalization(obs.numpy(), nxt.numpy())
        scores = other.graph_scores()
        expected = raw.copy()
        for j in static:
            expected[j, [i for i in range(d + 1) if i != j]] = 0.0
        np.testing.assert_array_equal(scores, expected)
        other.save(tmp_path / method)
        assert DynamicsModel.load(tmp_path / method).static_targets.tolist() == (
            other.static_targets.tolist()
        )
    # Data that grow: a variable that moves in a later transition is no longer static.
    later = nxt.clone()
    later[0, 1] += 1.0
    model.mark_static_targets(torch.cat([obs, obs]).numpy(), torch.cat([nxt, later]).numpy())
    assert model.static_targets.tolist() == [j == 3 for j in range(d)]
    with pytest.raises(ValueError, match="obs and next_obs"):
        model.mark_static_targets(np.zeros((2, 3)), np.zeros((2, 3)))
    # Weights written before the mark existed load with nothing marked static.
    state = {k: v for k, v in model.state_dict().items() if k != "static_targets"}
    fresh = CDL(spec, model.config)
    fresh.load_state_dict(state)
    assert not fresh.static_targets.any()
