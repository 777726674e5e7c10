"""The fused Rust training update of CDL (``_core.FactoredNetwork``) against torch autograd."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from cdl import _core
from cdl.data import SegmentSampler, collect, make_env
from cdl.envs import get_family
from cdl.models import CDL, CDLConfig
from cdl.models.layers import InputEncoder, VariableHeads
from cdl.spec import ActionSpec, VariableSpec
from test_models import mixed_spec  # categorical groups of 3 and 4 classes, continuous between


def segments(spec: VariableSpec, b: int, horizon: int, seed: int) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    cols = []
    for v in spec.state:
        if v.is_categorical:
            cols.append(torch.randint(v.num_classes, (b, horizon + 1), generator=gen).float())
        else:
            cols.append(3.0 + 0.5 * torch.randn(b, horizon + 1, generator=gen))
    obs = torch.stack(cols, dim=2)
    actions = torch.randint(spec.action.n, (b, horizon), generator=gen)
    return obs, actions


def model_for(spec: VariableSpec, seed: int = 0, **overrides: object) -> CDL:
    torch.manual_seed(seed)
    model = CDL(spec, CDLConfig(feature_dim=16, predictor_hidden=(12, 8), **overrides))
    obs, _ = segments(spec, 64, 1, seed + 100)
    flat = obs.reshape(-1, len(spec)).numpy()
    model.fit_normalization(flat, flat[::-1].copy())  # loc ~3, scale ~0.5: not the identity
    # A graph that is neither full nor empty, for the parents-only variant.
    gen = torch.Generator().manual_seed(seed + 7)
    model.cmi_ema.copy_(torch.rand(model.cmi_ema.shape, generator=gen) * 2 * model.threshold)
    return model


def grads_of(model: CDL, obs: torch.Tensor, actions: torch.Tensor, step: int, fused: bool):
    model.use_fused_step = fused
    model.zero_grad(set_to_none=True)
    torch.manual_seed(1234)
    loss, info = model.loss_backward(obs, actions, step)
    after = torch.rand(3)  # the generator's state after the update
    grads = {name: p.grad.clone() for name, p in model.named_parameters()}
    return loss, info, grads, after


@pytest.mark.parametrize("horizon", [1, 2, 3])
@pytest.mark.parametrize("step", [0, 1])  # 0: with the parents-only variant
def test_fused_update_matches_autograd(horizon: int, step: int) -> None:
    spec = mixed_spec()
    model = model_for(spec)
    assert model.fused_step_available
    obs, actions = segments(spec, 9, horizon, seed=horizon)
    loss_a, info_a, grads_a, rng_a = grads_of(model, obs, actions, step, fused=False)
    loss_f, info_f, grads_f, rng_f = grads_of(model, obs, actions, step, fused=True)
    assert torch.equal(rng_a, rng_f), "the fused update must draw the same randomness"
    assert loss_f == pytest.approx(loss_a, rel=1e-5)
    assert (
        info_f.keys()
        == info_a.keys()
        == ({"nll_full", "nll_drop", "nll_causal"} if step == 0 else {"nll_full", "nll_drop"})
    )
    for key in info_a:
        assert info_f[key] == pytest.approx(info_a[key], rel=1e-5)
    assert grads_f.keys() == grads_a.keys()
    for name, g in grads_a.items():
        scale = float(g.abs().max())
        assert scale > 0, f"{name} got no gradient"
        torch.testing.assert_close(grads_f[name], g, rtol=1e-4, atol=1e-5 * scale, msg=name)


@pytest.mark.parametrize("env_name", ["chemical", "physical"])
def test_fused_update_matches_autograd_on_the_envs(env_name: str) -> None:
    kwargs = {"num_objects": 4, "graph": "full"} if env_name == "chemical" else {"num_objects": 3}
    env = make_env(env_name, 4, 0, **kwargs)
    data = collect(env, 400, policy=get_family(env_name).default_policy, seed=0)
    spec = env.variables
    torch.manual_seed(0)
    model = CDL(spec, CDLConfig.for_env(env_name, "full"))
    model.fit_normalization(data.obs, data.next_obs)
    assert model.fused_step_available
    obs, actions = SegmentSampler(data, 3, seed=1).sample(16)
    loss_a, _, grads_a, _ = grads_of(model, obs, actions, 0, fused=False)
    loss_f, _, grads_f, _ = grads_of(model, obs, actions, 0, fused=True)
    assert loss_f == pytest.approx(loss_a, rel=1e-5)
    for name, g in grads_a.items():
        scale = float(g.abs().max())
        torch.testing.assert_close(grads_f[name], g, rtol=1e-4, atol=1e-5 * scale, msg=name)


def test_fused_update_accumulates_like_backward() -> None:
    spec = mixed_spec()
    model = model_for(spec)
    obs, actions = segments(spec, 5, 2, seed=0)
    torch.manual_seed(0)
    model.loss_backward(obs, actions, 1)
    once = {n: p.grad.clone() for n, p in model.named_parameters()}
    torch.manual_seed(0)
    model.loss_backward(obs, actions, 1)  # no zero_grad: added, as loss.backward() adds
    for n, p in model.named_parameters():
        torch.testing.assert_close(p.grad, 2 * once[n])


def test_fused_update_is_used_only_where_it_applies() -> None:
    spec = mixed_spec()
    assert model_for(spec).fused_step_available
    assert not CDL(spec, CDLConfig(extractor_hidden=(8,))).fused_step_available
    assert not CDL(spec, CDLConfig(residual=True)).fused_step_available
    continuous_action = VariableSpec(list(spec.state), ActionSpec("continuous", 2))
    assert not CDL(continuous_action).fused_step_available


@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc/self/status")
def test_batches_beyond_memory_raise_memory_error_and_the_process_goes_on() -> None:
    """The fused passes' buffers grow with the batch (about 40 times its arrays): a batch whose
    buffers cannot be allocated is a MemoryError naming the buffer, not an abort of the process,
    which then goes on with the same results. Run in a subprocess whose address space is
    limited (``RLIMIT_AS``) to 256 MiB above what it uses once the batches exist."""
    script = textwrap.dedent(
        """
        import resource, sys, numpy as np, torch
        sys.path.insert(0, sys.argv[1])
        from test_fused_update import mixed_spec, model_for, segments
        spec = mixed_spec()
        model = model_for(spec)
        def grads(obs, actions):
            model.zero_grad(set_to_none=True)
            torch.manual_seed(0)
            model.loss_backward(obs, actions, 1)
            return [p.grad.clone() for p in model.parameters()]
        small = segments(spec, 8, 3, seed=1)
        before = grads(*small)
        big_obs, big_actions = segments(spec, 100_000, 3, seed=2)
        cmi_obs, cmi_actions = segments(spec, 1_000_000, 1, seed=3)
        status = open("/proc/self/status").read()
        used = int(status.split("VmSize:")[1].split()[0]) << 10
        resource.setrlimit(resource.RLIMIT_AS, (used + (256 << 20), resource.RLIM_INFINITY))
        for name, call in [
            ("update", lambda: model.loss_backward(big_obs, big_actions, 1)),
            ("cmi", lambda: model.cmi_batch(cmi_obs[:, 0], cmi_actions[:, 0], cmi_obs[:, 1])),
        ]:
            try:
                call()
            except MemoryError as err:
                print(name, err)
            else:
                print(name, "ran")
        after = grads(*small)
        assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
        print("the process went on")
        """
    )
    here = os.path.dirname(__file__)
    run = subprocess.run(
        [sys.executable, "-c", script, here], capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, f"exit status {run.returncode}: {run.stderr[-2000:]}"
    lines = run.stdout.splitlines()
    assert lines[-1] == "the process went on", run.stdout
    for name in ("update", "cmi"):
        line = next(x for x in lines if x.startswith(name + " "))
        assert re.fullmatch(
            name + r" not enough memory for the fused pass's [a-z -]+: \d+ elements of \d "
            r"bytes \(the batch is too large; use a smaller one\)",
            line,
        ), line


def test_a_layout_beyond_memory_is_a_memory_error() -> None:
    """Building the network checks its layout with parameters of its shapes, allocated
    fallibly: sizes whose product overflows are a MemoryError naming the parameter."""
    with pytest.raises(
        MemoryError, match=r"network's params\[0\] of shape \[1, 9, 4611686018427387904\]"
    ):
        _core.FactoredNetwork(
            np.array([0, 3, 9]), np.array([0]), np.array([3]), 2**62, [(3, 2**62)], (-1.0, 1.0)
        )


def test_fused_update_does_not_depend_on_the_thread_count(tmp_path) -> None:
    script = textwrap.dedent(
        """
        import sys, numpy as np, torch
        sys.path.insert(0, sys.argv[2])
        from test_fused_update import mixed_spec, model_for, segments
        spec = mixed_spec()
        model = model_for(spec)
        obs, actions = segments(spec, 40, 3, seed=5)
        torch.manual_seed(0)
        loss, _ = model.loss_backward(obs, actions, 0)
        grads = {n: p.grad.numpy().copy() for n, p in model.named_parameters()}
        # Then three updates with the Adam step fused into the pass.
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        losses = [model.update(obs, actions, step, opt)[0] for step in range(3)]
        np.savez(sys.argv[1], loss=loss, losses=losses, **grads,
                 **{"param." + n: p.detach().numpy() for n, p in model.named_parameters()})
        """
    )
    results = []
    for threads in (1, 2):
        out = tmp_path / f"t{threads}.npz"
        env = {**os.environ, "RAYON_NUM_THREADS": str(threads)}
        here = os.path.dirname(__file__)
        subprocess.run([sys.executable, "-c", script, str(out), here], check=True, env=env)
        results.append(dict(np.load(out)))
    one, two = results
    assert one.keys() == two.keys()
    for key in one:
        assert np.array_equal(one[key], two[key]), key


def _network(model: CDL, **overrides: object) -> _core.FactoredNetwork:
    """``model``'s layout as a ``_core.FactoredNetwork``, built here from the model's parts."""
    args: dict[str, object] = {
        "slot_start": model.features._slot_start.numpy(),
        "state_slot": model.encoder._slot_of_input[:-1].numpy(),
        "classes": np.array([v.num_classes for v in model.spec.state], dtype=np.int64),
        "features": model.features.weight.shape[2],
        "layers": [(w.shape[1], w.shape[2]) for w in model.predictor.weights],
        "log_std": (model.heads.log_std_min, model.heads.log_std_span),
    }
    return _core.FactoredNetwork(**{**args, **overrides})  # type: ignore[arg-type]


def _step_args(
    model: CDL, obs: torch.Tensor, actions: torch.Tensor
) -> tuple[_core.FactoredNetwork, list]:
    """``model``'s network and valid arguments of its ``step`` for one non-causal update."""
    masks, variants = model._training_masks(obs.shape[0], 1, obs.device)
    enc, heads, feats = model.encoder, model.heads, model.features
    norm = torch.stack(
        [enc.input_loc, enc.input_scale, heads.target_loc[:, 0], heads.target_scale[:, 0]], 1
    )
    params = [feats.weight, feats.bias]
    for w, b in zip(model.predictor.weights, model.predictor.biases, strict=True):
        params += [w, b]
    return _network(model), [
        [p.detach().numpy() for p in params],
        norm.numpy(),
        obs.numpy(),
        actions.to(torch.int32).numpy(),
        masks.permute(2, 1, 0).contiguous().numpy(),
        model._gumbel_noise(obs.shape[1] - 1, variants * obs.shape[0]).numpy(),
        variants,
    ]


def test_fused_update_rejects_bad_inputs() -> None:
    spec = mixed_spec()
    model = model_for(spec)
    obs, actions = segments(spec, 4, 2, seed=0)
    network, args = _step_args(model, obs, actions)
    nll, grads = network.step(*args)
    assert nll.shape == (2, 2)
    assert [g.shape for g in grads] == [p.shape for p in args[0]]

    def call(index: int, value: object) -> None:
        bad = list(args)
        bad[index] = value
        network.step(*bad)

    wrong_class = obs.clone()
    wrong_class[1, 0, 3] = 4.0  # c2 has 4 classes
    with pytest.raises(ValueError, match="states value 4 at flat position"):
        call(2, wrong_class.numpy())
    fractional = obs.clone()
    fractional[0, 1, 0] = 0.5
    with pytest.raises(ValueError, match=r"states value 0\.5"):
        call(2, fractional.numpy())
    with pytest.raises(ValueError, match=r"actions value 6 .* out of range"):
        call(3, np.full(tuple(actions.shape), 6, dtype=np.int32))
    no_input = args[4].copy()
    no_input[3, 2] = False
    with pytest.raises(ValueError, match="mask allows no input for sample 3, output 2"):
        call(4, no_input)
    with pytest.raises(ValueError, match="gumbel must have"):
        call(5, args[5][:, :, :, :-1].copy())
    with pytest.raises(ValueError, match="norm must have shape"):
        call(1, args[1][:-1].copy())
    params = args[0]
    with pytest.raises(ValueError, match=r"params\[4\] must have shape \[5, 8, 12\]"):
        call(0, [*params[:4], params[2][:, :8].copy(), *params[5:]])
    with pytest.raises(ValueError, match="params must list 8 arrays"):
        call(0, params[:-1])
    with pytest.raises(ValueError, match="states must have shape"):
        call(2, obs[:, :1].numpy())
    with pytest.raises(ValueError, match="C-contiguous"):
        call(4, args[4].transpose(1, 0, 2))
    with pytest.raises(ValueError, match="obs must have shape"):
        model.loss_backward(obs[:, :1], actions[:, :0], 0)


def test_fused_network_rejects_bad_layouts() -> None:
    """The layout is checked once, when the network is built, with a message naming the part."""
    model = model_for(mixed_spec())
    with pytest.raises(ValueError, match="layer 1 reads 16 inputs, the previous gives 12"):
        _network(model, layers=[(12, 16), (8, 16), (5, 8)])
    with pytest.raises(ValueError, match="last layer must give at least 4 outputs"):
        _network(model, layers=[(12, 16), (8, 12), (3, 8)])
    with pytest.raises(ValueError, match="state_slot must list distinct slots"):
        _network(model, state_slot=np.zeros(5, dtype=np.int64))
    with pytest.raises(ValueError, match="variable 0 needs 2 input columns, its slot 0 has 3"):
        _network(model, classes=np.array([2, 0, 4, 0, 0], dtype=np.int64))
    with pytest.raises(ValueError, match="isa must be"):
        _network(model, isa="sse9")
    assert _network(model).isa in {"scalar", "avx2", "avx512"}


def test_every_instruction_set_gives_the_same_update() -> None:
    """The scalar, AVX2 and AVX-512 passes agree (bit for bit where only the vector loops
    differ; the AVX-512 matrix products round differently, so to float rounding)."""
    model = model_for(mixed_spec())
    obs, actions = segments(model.spec, 9, 3, seed=4)
    _, args = _step_args(model, obs, actions)
    results = [_network(model, isa=isa).step(*args) for isa in ("scalar", "avx2", "avx512")]
    (nll_s, grads_s), *others = results
    for nll, grads in others:
        np.testing.assert_allclose(nll, nll_s, rtol=1e-5)
        for g, want in zip(grads, grads_s, strict=True):
            np.testing.assert_allclose(g, want, rtol=1e-4, atol=1e-6 * float(np.abs(want).max()))


def test_feedback_standardises_continuous_predictions() -> None:
    """A fed-back prediction enters the next step exactly as the observed value would."""
    spec = mixed_spec()
    enc, heads = InputEncoder(spec), VariableHeads(spec)
    enc.set_normalization(torch.full((5,), 2.0), torch.full((5,), 0.25))
    heads.set_normalization(torch.full((5,), 1.0), torch.full((5,), 0.5))
    values = torch.tensor([[0.0, 2.5, 1.0, 3.0, 1.75], [2.0, 1.5, 2.0, 0.0, 2.0]])
    out = torch.full((5, heads.out_dim, 2), -30.0)
    for j, v in enumerate(spec.state):
        if v.is_categorical:
            out[j, values[:, j].long(), torch.arange(2)] = 30.0  # the class, surely sampled
        else:
            out[j, 0] = (values[:, j] - 1.0) / 0.5  # the mean equals the value
    fed = heads.feedback(out, enc)
    for got, want in zip(fed, enc.encode_state(values), strict=True):
        torch.testing.assert_close(got.detach(), want)


def test_fused_cmi_matches_the_tensor_path() -> None:
    spec = mixed_spec()
    model = model_for(spec)
    obs, actions = segments(spec, 40, 1, seed=9)
    batch = (obs[:, 0], actions[:, 0], obs[:, 1])
    model.use_fused_step = False
    want = model.cmi_batch(*batch)
    model.use_fused_step = True
    got = model.cmi_batch(*batch)
    assert got.shape == want.shape == (len(spec), len(spec) + 1)
    assert float(want.abs().max()) > 1e-3  # a test of something
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="states value 7"):
        bad = obs[:, 0].clone()
        bad[0, 0] = 7.0
        model.cmi_batch(bad, actions[:, 0], obs[:, 1])


@pytest.mark.parametrize("step", [0, 1])  # 0: with the parents-only variant
def test_training_masks_layouts_agree(step: int) -> None:
    """The fused pass's ``[V * B, J, S]`` masks are the tensor path's ``[S, J, V * B]`` ones,
    transposed, from the same draws."""
    model = model_for(mixed_spec())
    torch.manual_seed(3)
    slots_first, v1 = model._training_masks(6, step, torch.device("cpu"))
    torch.manual_seed(3)
    samples_first, v2 = model._training_masks(6, step, torch.device("cpu"), samples_first=True)
    assert v1 == v2 == (3 if step == 0 else 2)
    assert samples_first.is_contiguous()
    assert torch.equal(samples_first, slots_first.permute(2, 1, 0))
    assert not bool(slots_first.all())  # some input is dropped


def test_fused_network_follows_parameter_and_normalisation_changes() -> None:
    """The fused passes' cached views of the network see in-place parameter updates, new
    normalisation buffers and replaced parameter tensors (a stale cache would use old
    values)."""
    import copy

    spec = mixed_spec()
    model = model_for(spec)
    obs, actions = segments(spec, 24, 1, seed=3)
    batch = (obs[:, 0], actions[:, 0], obs[:, 1])
    model.cmi_batch(*batch)  # fills the cache

    def fresh() -> torch.Tensor:
        twin = copy.deepcopy(model)
        assert "_fused_cache" not in twin.__dict__ and "_core_network" not in twin.__dict__
        return twin.cmi_batch(*batch)

    d = len(spec)
    with torch.no_grad():
        model.features.weight.mul_(1.5)  # in place: the views follow
    torch.testing.assert_close(model.cmi_batch(*batch), fresh(), rtol=0, atol=0)
    model.encoder.set_normalization(torch.full((d,), 0.3), torch.full((d,), 2.0))
    model.heads.set_normalization(torch.full((d,), -0.2), torch.full((d,), 0.7))
    torch.testing.assert_close(model.cmi_batch(*batch), fresh(), rtol=0, atol=0)
    before = model.cmi_batch(*batch).clone()
    model.predictor.weights[0].data = model.predictor.weights[0].data * 0.5  # a new tensor
    after = model.cmi_batch(*batch)
    torch.testing.assert_close(after, fresh(), rtol=0, atol=0)
    assert not torch.equal(before, after)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_fused_update_after_fork(fresh_process: bool) -> None:
    """The fused passes' worker threads do not exist in a forked child: the child must run the
    passes without waiting for them, and get the parent's results."""
    from conftest import run_in_fork

    if not fresh_process:
        return
    spec = mixed_spec()
    model = model_for(spec)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    obs, actions = segments(spec, 40, 3, seed=2)
    for step in range(3):  # the team is up and its workers spinning
        model.update(obs, actions, step, opt)

    def gradients() -> np.ndarray:
        torch.manual_seed(4)
        model.zero_grad(set_to_none=True)
        loss, _ = model.loss_backward(obs, actions, 1)
        grads = [p.grad.numpy().ravel() for p in model.parameters() if p.grad is not None]
        cmi = model.cmi_batch(obs[:, 0], actions[:, 0], obs[:, 1]).numpy().ravel()
        return np.concatenate([[loss], *grads, cmi]).astype(np.float64)

    data = run_in_fork(lambda: gradients().tobytes(), "in a fused pass")
    child = np.frombuffer(data, dtype=np.float64)
    np.testing.assert_array_equal(child, gradients())
