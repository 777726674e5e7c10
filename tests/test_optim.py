"""Adam on the Rust thread pool (``cdl.optim.adam_step``, ``DynamicsModel.update``) against
``torch.optim.Adam``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cdl import _core
from cdl.models import CDL
from cdl.optim import adam_step, rust_adam_supports
from test_fused_update import model_for, segments
from test_models import mixed_spec


def params_and_grads(seed: int) -> tuple[list[torch.nn.Parameter], list[list[torch.Tensor]]]:
    gen = torch.Generator().manual_seed(seed)
    shapes = [(3, 40, 7), (9,), (5, 1), (2, 3000)]
    params = [torch.nn.Parameter(torch.randn(s, generator=gen)) for s in shapes]
    grads = [[torch.randn(s, generator=gen) * 10 ** (i % 3 - 1) for s in shapes] for i in range(6)]
    return params, grads


def run(optimizer_kind: str, lr_schedule: bool) -> list[torch.Tensor]:
    params, grads = params_and_grads(0)
    opt = torch.optim.Adam(params, lr=1e-2, betas=(0.8, 0.99), eps=1e-6, fused=True)
    for t, gs in enumerate(grads):
        if lr_schedule:
            opt.param_groups[0]["lr"] = 1e-2 / (t + 1)
        for p, g in zip(params, gs, strict=True):
            p.grad = g.clone()
        if optimizer_kind == "torch":
            opt.step()
        else:
            adam_step(opt)
    return [p.detach().clone() for p in params] + [
        opt.state[p][key].clone() for p in params for key in ("exp_avg", "exp_avg_sq", "step")
    ]


@pytest.mark.parametrize("lr_schedule", [False, True])
def test_adam_step_matches_torch_adam(lr_schedule: bool) -> None:
    ours, theirs = run("rust", lr_schedule), run("torch", lr_schedule)
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_adam_step_state_is_torchs() -> None:
    """Half the steps in Rust, half in torch, through a state_dict round trip: the same as all
    in torch (the state lives where torch keeps it)."""
    params, grads = params_and_grads(1)
    opt = torch.optim.Adam(params, lr=3e-3, fused=True)
    for t, gs in enumerate(grads):
        for p, g in zip(params, gs, strict=True):
            p.grad = g.clone()
        if t < 3:
            adam_step(opt)
        else:
            if t == 3:
                state = opt.state_dict()
                opt = torch.optim.Adam(params, lr=3e-3, fused=True)
                opt.load_state_dict(state)
            opt.step()
    ref_params, _ = params_and_grads(1)
    ref = torch.optim.Adam(ref_params, lr=3e-3, fused=True)
    for gs in grads:
        for p, g in zip(ref_params, gs, strict=True):
            p.grad = g.clone()
        ref.step()
    for a, b in zip(params, ref_params, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_adam_step_skips_parameters_without_gradients() -> None:
    params, grads = params_and_grads(2)
    opt = torch.optim.Adam(params, lr=1e-2)
    params[0].grad = grads[0][0]
    before = params[1].detach().clone()
    adam_step(opt)
    assert torch.equal(params[1], before)
    assert not opt.state[params[1]]
    assert float(opt.state[params[0]]["step"]) == 1.0


@pytest.mark.parametrize(
    "make",
    [
        lambda ps: torch.optim.SGD(ps, lr=0.1),
        lambda ps: torch.optim.AdamW(ps, lr=0.1),
        lambda ps: torch.optim.Adam(ps, lr=0.1, weight_decay=0.01),
        lambda ps: torch.optim.Adam(ps, lr=0.1, amsgrad=True),
        lambda ps: torch.optim.Adam(ps, lr=0.1, maximize=True),
        lambda ps: torch.optim.Adam([p.detach().double().requires_grad_() for p in ps], lr=0.1),
    ],
)
def test_other_optimizers_fall_back_to_their_own_step(make) -> None:
    params, grads = params_and_grads(3)
    opt = make(params)
    assert not rust_adam_supports(opt)
    ref_params, _ = params_and_grads(3)
    ref = make(ref_params)
    for group, ref_group in zip(opt.param_groups, ref.param_groups, strict=True):
        for p, q, g in zip(group["params"], ref_group["params"], grads[0], strict=True):
            p.grad, q.grad = g.to(p.dtype).clone(), g.to(q.dtype).clone()
    adam_step(opt)
    ref.step()
    for group, ref_group in zip(opt.param_groups, ref.param_groups, strict=True):
        for p, q in zip(group["params"], ref_group["params"], strict=True):
            assert torch.equal(p, q)


def test_cdl_update_matches_loss_backward_and_torch_adam() -> None:
    """The fused update with the Rust Adam (no ``.grad`` tensors) against ``loss_backward`` and
    torch's Adam, over a few updates with the parents-only variant among them."""
    spec = mixed_spec()
    results = []
    for rust in (True, False):
        model = model_for(spec, seed=5)
        model.use_fused_step = True
        opt = torch.optim.Adam(model.parameters(), lr=1e-3, fused=True)
        assert rust_adam_supports(opt)
        torch.manual_seed(77)
        losses = []
        for step in range(4):
            obs, actions = segments(spec, 16, 2, seed=step)
            if rust:
                loss, _ = model.update(obs, actions, step, opt)
                assert all(p.grad is None for p in model.parameters())
            else:
                opt.zero_grad(set_to_none=True)
                loss, _ = model.loss_backward(obs, actions, step)
                opt.step()
            losses.append(loss)
        results.append((losses, [p.detach().clone() for p in model.parameters()]))
    (losses_a, params_a), (losses_b, params_b) = results
    np.testing.assert_allclose(losses_a, losses_b, rtol=1e-5)
    for a, b in zip(params_a, params_b, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_cdl_update_without_fused_step_uses_autograd() -> None:
    spec = mixed_spec()
    model = model_for(spec, seed=6)
    model.use_fused_step = False
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    obs, actions = segments(spec, 8, 2, seed=0)
    loss, info = model.update(obs, actions, 0, opt)
    assert np.isfinite(loss) and "nll_full" in info
    assert all(not torch.equal(a, p) for a, p in zip(before, model.parameters(), strict=True))
    assert isinstance(model, CDL)


def test_adam_step_rejects_bad_gradients() -> None:
    params, _ = params_and_grads(4)
    opt = torch.optim.Adam(params, lr=1e-2)
    with pytest.raises(ValueError, match="shape"):
        adam_step(opt, {params[0]: np.zeros((2, 2), np.float32)})
    with pytest.raises(ValueError, match="float32"):
        adam_step(opt, {params[0]: np.zeros(tuple(params[0].shape), np.float64)})


def test_core_adam_step_rejects_bad_arguments() -> None:
    p, g = np.zeros(4, np.float32), np.ones(4, np.float32)
    m, v = np.zeros(4, np.float32), np.zeros(4, np.float32)
    with pytest.raises(ValueError, match="same number"):
        _core.adam_step([p], [g, g], [m], [v], 1, 1e-3, 0.9, 0.999, 1e-8)
    with pytest.raises(ValueError, match="shape"):
        _core.adam_step([p], [np.ones(3, np.float32)], [m], [v], 1, 1e-3, 0.9, 0.999, 1e-8)
    with pytest.raises(ValueError, match="C-contiguous"):
        wide = np.zeros(8, np.float32)
        _core.adam_step([wide[::2]], [g], [m], [v], 1, 1e-3, 0.9, 0.999, 1e-8)
    for args, needle in [
        ((1, -1.0, 0.9, 0.999, 1e-8), "lr"),
        ((1, 1e-3, 1.0, 0.999, 1e-8), "beta1"),
        ((1, 1e-3, 0.9, 1.5, 1e-8), "beta2"),
        ((1, 1e-3, 0.9, 0.999, -1.0), "eps"),
        ((0, 1e-3, 0.9, 0.999, 1e-8), "step"),
    ]:
        with pytest.raises(ValueError, match=needle):
            _core.adam_step([p], [g], [m], [v], *args)
    with pytest.raises(TypeError):
        _core.adam_step([p.astype(np.float64)], [g], [m], [v], 1, 1e-3, 0.9, 0.999, 1e-8)
    assert np.all(p == 0)  # nothing was changed by the rejected calls


def test_fallback_takes_gradients_from_the_mapping() -> None:
    params, grads = params_and_grads(5)
    ref_params, _ = params_and_grads(5)
    opt, ref = torch.optim.SGD(params, lr=0.1), torch.optim.SGD(ref_params, lr=0.1)
    adam_step(opt, {p: g.numpy() for p, g in zip(params, grads[0], strict=True)})
    for q, g in zip(ref_params, grads[0], strict=True):
        q.grad = g.clone()
    ref.step()
    for p, q in zip(params, ref_params, strict=True):
        assert torch.equal(p, q)


def test_fused_update_equals_step_then_adam_bitwise() -> None:
    """``FactoredNetwork.update`` is its ``step`` followed by ``adam_step`` on the gradients,
    bit for bit (the same Rust Adam on the same gradients)."""
    from test_fused_update import _step_args

    spec = mixed_spec()
    results = []
    for fused in (True, False):
        model = model_for(spec, seed=3)
        obs, actions = segments(spec, 12, 2, seed=1)
        torch.manual_seed(5)
        network, args = _step_args(model, obs, actions)
        params = model._fused_parameters()
        moments = [
            (np.full(p.shape, 0.01, np.float32), np.full(p.shape, 0.02, np.float32)) for p in params
        ]
        m, v = [a for a, _ in moments], [b for _, b in moments]
        if fused:
            nll = network.update(*args, m, v, 3, 1e-2, 0.9, 0.99, 1e-8)
        else:
            nll, grads = network.step(*args)
            _core.adam_step(
                [p.detach().numpy() for p in params], grads, m, v, 3, 1e-2, 0.9, 0.99, 1e-8
            )
        results.append((nll, [p.detach().clone() for p in params], m, v))
    (nll_a, p_a, m_a, v_a), (nll_b, p_b, m_b, v_b) = results
    assert np.array_equal(nll_a, nll_b)
    for a, b in zip(p_a, p_b, strict=True):
        assert torch.equal(a, b)
    for a, b in zip(m_a + v_a, m_b + v_b, strict=True):
        assert np.array_equal(a, b)


def test_fused_update_rejects_bad_moments() -> None:
    from test_fused_update import _step_args

    spec = mixed_spec()
    model = model_for(spec, seed=3)
    obs, actions = segments(spec, 4, 2, seed=1)
    network, args = _step_args(model, obs, actions)
    params = model._fused_parameters()
    before = [p.detach().clone() for p in params]
    m = [np.zeros(p.shape, np.float32) for p in params]
    v = [np.zeros(p.shape, np.float32) for p in params]
    with pytest.raises(ValueError, match="one array per parameter"):
        network.update(*args, m[:-1], v[:-1], 1, 1e-3, 0.9, 0.999, 1e-8)
    bad = [*m[:2], np.zeros((1, 2, 3), np.float32), *m[3:]]
    with pytest.raises(ValueError, match=r"exp_avgs\[2\]"):
        network.update(*args, bad, v, 1, 1e-3, 0.9, 0.999, 1e-8)
    frozen = [a.copy() for a in args[0]]
    frozen[2].flags.writeable = False
    with pytest.raises(ValueError, match="params must be writeable arrays"):
        network.update(frozen, *args[1:], m, v, 1, 1e-3, 0.9, 0.999, 1e-8)
    with pytest.raises(ValueError, match="step"):
        network.update(*args, m, v, 0, 1e-3, 0.9, 0.999, 1e-8)
    for p, q in zip(params, before, strict=True):
        assert torch.equal(p.detach(), q)  # nothing changed by the rejected calls
    assert all(np.all(a == 0) for a in m + v)


def test_cdl_update_falls_back_when_the_parameters_span_groups() -> None:
    """Parameters in two groups (different learning rates) take the gradients-then-Adam path,
    which applies each group's own learning rate, like torch's Adam."""
    spec = mixed_spec()
    results = []
    for rust in (True, False):
        model = model_for(spec, seed=8)
        model.use_fused_step = True
        feats = [model.features.weight, model.features.bias]
        rest = [p for p in model.parameters() if all(p is not q for q in feats)]
        opt = torch.optim.Adam(
            [{"params": feats, "lr": 1e-2}, {"params": rest, "lr": 1e-3}], fused=True
        )
        torch.manual_seed(3)
        for step in range(3):
            obs, actions = segments(spec, 8, 2, seed=step)
            if rust:
                model.update(obs, actions, step, opt)
            else:
                opt.zero_grad(set_to_none=True)
                model.loss_backward(obs, actions, step)
                opt.step()
        results.append([p.detach().clone() for p in model.parameters()])
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_weight_average_is_the_mean_of_the_snapshots() -> None:
    from cdl.optim import WeightAverage

    gen = torch.Generator().manual_seed(0)
    shapes = [(3, 4), (5,)]
    snapshots = [[torch.randn(s, generator=gen) for s in shapes] for _ in range(7)]
    average = WeightAverage(snapshots[0])
    with pytest.raises(ValueError, match="no snapshot"):
        average.average()
    for snap in snapshots[:4]:
        average.add(snap)
    # A copy restored from the state continues as the original would.
    copy = WeightAverage(snapshots[0])
    copy.state = average.state
    for snap in snapshots[4:]:
        average.add(snap)
        copy.add(snap)
    assert average.count == copy.count == 7
    for k, (got, again) in enumerate(zip(average.average(), copy.average(), strict=True)):
        expect = torch.stack([s[k].double() for s in snapshots]).mean(0).float()
        torch.testing.assert_close(got, expect, rtol=0, atol=1e-7)
        torch.testing.assert_close(got, again, rtol=0, atol=0)
        assert got.dtype == torch.float32 and got.shape == shapes[k]
    with pytest.raises(ValueError, match="expected 2 parameters"):
        average.add(snapshots[0][:1])
