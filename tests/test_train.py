"""Data collection, the training loop, checkpoints / resume and ``cdl train``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cdl.cli import main as cli_main
from cdl.data import SegmentSampler, TransitionDataset, collect, make_env
from cdl.eval.metrics import score_metrics
from cdl.models import CDL, METHODS, DynamicsModel
from cdl.spec import ActionSpec, Variable, VariableSpec
from cdl.train import FAST_SETTINGS, TrainConfig, load_run, train, train_dynamics


# ---------------------------------------------------------------------------------- data
def test_collect_records_true_successors_grouped_by_episode(tmp_path: Path) -> None:
    env = make_env("chemical", num_envs=8, seed=3, num_objects=3, episode_length=6)
    data = collect(env, 500, seed=3, out_dir=tmp_path, chunk_size=64, env_name="chemical")
    assert len(data) == 500
    # Rows of one episode are consecutive and chained: next_obs[t] == obs[t + 1].
    same = data.episode[1:] == data.episode[:-1]
    np.testing.assert_array_equal(data.next_obs[:-1][same], data.obs[1:][same])
    starts = np.r_[0, np.flatnonzero(~same) + 1]
    assert len(np.unique(data.episode[starts])) == len(starts)
    lengths = np.diff(np.r_[starts, len(data)])
    assert lengths.max() == 6 and np.count_nonzero(lengths < 6) <= 8  # only the last per env
    # Colours are class indices, actions in range.
    assert set(np.unique(data.obs[:, 0])) <= {0.0, 1.0, 2.0, 3.0, 4.0}
    assert data.action.min() >= 0 and data.action.max() < 15
    # The chunks on disk hold the same data; no temporary files are left behind.
    loaded = TransitionDataset.load(tmp_path)
    for key in ("obs", "action", "next_obs", "episode"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(data, key))
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names[0] == ".lock"  # the collection's lock file (cdl._io.DirLock), left in place
    names = names[1:]
    assert names[-1] == "spec.json" and len(names) == 9 and not any("tmp" in n for n in names)
    spec = json.loads((tmp_path / "spec.json").read_text())
    assert spec["complete"] is True and [c["file"] for c in spec["chunks"]] == names[:-1]
    assert sum(c["rows"] for c in spec["chunks"]) == 500
    assert loaded.spec == env.variables and loaded.env == "chemical"


def test_random_policy_is_uniform() -> None:
    env = make_env("chemical", num_envs=16, seed=0, num_objects=2, num_colors=3)
    data = collect(env, 6000, seed=1)
    counts = np.bincount(data.action, minlength=6)
    expected = len(data) / 6
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 20.5  # chi-square, 5 degrees of freedom, p = 0.001


def test_split_by_episode_and_segments() -> None:
    env = make_env("chemical", num_envs=4, seed=0, num_objects=2, episode_length=5)
    data = collect(env, 2000, seed=0)
    train_data, heldout = data.split(0.1, seed=0)
    assert not set(train_data.episode) & set(heldout.episode)
    assert len(train_data) + len(heldout) == len(data)
    assert abs(heldout.num_episodes - 0.1 * data.num_episodes) <= 1
    sampler = SegmentSampler(train_data, horizon=3, seed=0)
    obs, actions = sampler.sample(256)
    assert obs.shape == (256, 4, 6) and actions.shape == (256, 3)
    # Each segment is a chain of true transitions of one episode.
    index = {row.tobytes(): i for i, row in enumerate(train_data.obs)}
    for b in range(0, 256, 17):
        row = index[obs[b, 0].numpy().tobytes()]
        for k in range(3):
            assert train_data.episode[row + k] == train_data.episode[row]
            np.testing.assert_array_equal(obs[b, k + 1].numpy(), train_data.next_obs[row + k])
            assert actions[b, k] == train_data.action[row + k]
    state = sampler.state
    first = sampler.sample(8)
    sampler.state = state
    torch.testing.assert_close(sampler.sample(8), first)
    with pytest.raises(ValueError, match="consecutive steps"):
        SegmentSampler(train_data, horizon=6)
    with pytest.raises(ValueError, match="heldout_fraction"):
        data.split(1.5)


# ---------------------------------------------------------------------------------- training
def test_collider4_graph_is_recovered_exactly(tmp_path: Path) -> None:
    """The CI training run: the paper's chemical collider with 4 objects (positions with std
    0.01, Normal std range [0.001, 0.01]), fixed seed, about a minute."""
    config = TrainConfig(
        num_objects=4,
        graph="collider",
        num_transitions=20_000,
        steps=1500,
        seed=0,
        out=str(tmp_path / "run"),
        progress=False,
        **FAST_SETTINGS,
    )
    model = train_dynamics(config)
    truth = make_env("chemical", 1, 0, num_objects=4, graph="collider").ground_truth_graph()
    np.testing.assert_array_equal(model.causal_graph(), truth)
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["metrics"]["f1"] == 1.0 and result["metrics"]["accuracy"] == 1.0
    # The paper's evaluation (best-F1 threshold) of the same scores, also in the run's metrics.
    expect = score_metrics(np.array(result["scores"]), truth, result["threshold"])
    for key in ("roc_auc", "best_threshold", "best_accuracy", "best_f1"):
        assert result["metrics"][key] == pytest.approx(expect[key])
    assert result["metrics"]["best_accuracy"] == 1.0 and result["metrics"]["roc_auc"] == 1.0
    assert result["partition"] == result["true_partition"]
    assert (tmp_path / "run" / "graph.png").stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "run" / "tb"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/f1", "train/best_accuracy", "train/best_f1", "train/roc_auc"} <= tags
    assert events.Scalars("train/best_accuracy")[-1].value == 1.0
    lr = events.Scalars("train/lr")  # the cosine schedule of FAST_SETTINGS, decaying
    assert lr[0].value > lr[-1].value >= 0
    hparams = EventAccumulator(str(tmp_path / "run" / "tb" / "hparams"))
    hparams.Reload()
    assert hparams.PluginTagToContent("hparams")  # the HPARAMS tab's session data
    assert hparams.Scalars("hparam/best_accuracy")[-1].value == 1.0


def small_config(out: Path, steps: int, **kwargs: object) -> TrainConfig:
    base = {
        "num_objects": 2,
        "num_transitions": 1000,
        "steps": steps,
        "batch_size": 16,
        "eval_every": 3,
        "eval_batch": 16,
        "log_every": 5,
        "out": str(out),
        "progress": False,
        "model": {"feature_dim": 8, "predictor_hidden": [8], "causal_every": 4},
    }
    base.update(kwargs)
    return TrainConfig(**base)  # type: ignore[arg-type]


class Interrupt(Exception):
    pass


def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path: Path) -> None:
    reference = train(small_config(tmp_path / "a", 40, checkpoint_every=10)).model

    def stop(step: int, model: DynamicsModel, info: dict[str, float]) -> None:
        if step == 27:
            raise Interrupt

    config = small_config(tmp_path / "b", 40, checkpoint_every=10)
    with pytest.raises(Interrupt):
        train(config, callback=stop)
    assert (tmp_path / "b" / "checkpoint").read_text() == "step-000000020"
    resumed = train(config, resume=True).model
    for (name, a), (_, b) in zip(
        reference.state_dict().items(), resumed.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    result_a = json.loads((tmp_path / "a" / "result.json").read_text())
    result_b = json.loads((tmp_path / "b" / "result.json").read_text())
    assert result_a["scores"] == result_b["scores"] and result_b["steps"] == 40
    # One checkpoint directory is kept; the run can be loaded from it.
    assert [p.name for p in (tmp_path / "b" / "checkpoints").iterdir()] == ["step-000000040"]
    loaded = load_run(tmp_path / "b")
    assert isinstance(loaded, CDL)
    np.testing.assert_array_equal(loaded.cmi(), resumed.cmi())


def test_resume_checks(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a training run"):
        train(small_config(tmp_path / "none", 5), resume=True)
    train(small_config(tmp_path / "run", 5))
    with pytest.raises(ValueError, match=r"differs from the stored run .* \['seed'\]"):
        train(small_config(tmp_path / "run", 10, seed=1), resume=True)
    # A dataset of another env is refused.
    with pytest.raises(ValueError, match="do not match the env"):
        train(small_config(tmp_path / "other", 5, num_objects=3, data=str(tmp_path / "run/data")))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("method", "nope"),
        ("env", "moon"),
        ("batch_size", 0),
        ("lr", 0.0),
        ("heldout_fraction", 1.0),
        ("horizon", 0),
        ("num_transitions", 1),
    ],
)
def test_invalid_config_values(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value}).validate()  # type: ignore[arg-type]


def test_invalid_model_fields() -> None:
    with pytest.raises(ValueError, match="unknown CDLConfig field"):
        TrainConfig(model={"feature_dims": 3}).validate()
    with pytest.raises(ValueError, match="feature_dim"):
        TrainConfig(model={"feature_dim": 0}).validate()


def test_cli_train_prints_graph_partition_and_f1(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    argv = [
        "train",
        "--num-objects", "2",
        "--num-transitions", "600",
        "--steps", "12",
        "--batch-size", "8",
        "--eval-every", "4",
        "--model-arg", "feature_dim=8",
        "--model-arg", "predictor_hidden=[8]",
        "--out", str(out),
        "--no-progress",
    ]  # fmt: skip
    assert cli_main(argv) == 0
    text = capsys.readouterr().out
    assert "learned causal graph" in text and "controllable:" in text and "F1" in text
    assert "abstraction: phi(s) = (" in text
    with pytest.raises(
        SystemExit, match="already holds a run of this config: continue it with --resume"
    ):
        cli_main(argv)
    assert cli_main(["train", "--resume", str(out), "--steps", "16", "--no-progress"]) == 0
    assert json.loads((out / "result.json").read_text())["steps"] == 16


def test_keep_freed_memory_serves_large_tensors_from_the_kept_heap() -> None:
    import ctypes
    import platform
    import sys

    from cdl import _alloc

    if not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"):
        assert _alloc.keep_freed_memory() is False
        return

    class MallInfo2(ctypes.Structure):
        _fields_ = [
            (name, ctypes.c_size_t)
            for name in (
                "arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost",
            )
        ]  # fmt: skip

    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = MallInfo2
    assert _alloc.keep_freed_memory() is True
    assert _alloc.keep_freed_memory() is True  # once per process, same answer
    size = 30 * 2**20  # a CMI feature block at the --fast sizes is ~31 MiB
    mapped = libc.mallinfo2().hblkhd
    block = torch.empty(size // 4)
    block.fill_(1.0)
    # Served from the heap, not from a fresh mapping ...
    assert libc.mallinfo2().hblkhd - mapped < size
    del block
    # ... and kept there once freed, for the next update to reuse.
    assert libc.mallinfo2().fordblks >= size


def test_a_run_on_given_data_builds_one_env(tmp_path: Path, monkeypatch) -> None:
    """Training on ``data=`` needs the env only for its variables, truth and parameters: one env,
    not ``collect_envs`` (64 robosuite scenes hold about 9 GB), with the same run identity."""
    from cdl.envs.registry import EnvFamily

    built: list[int] = []
    build = EnvFamily.build

    def recording(self: EnvFamily, num_envs: int, *args: object, **kwargs: object) -> object:
        built.append(num_envs)
        return build(self, num_envs, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(EnvFamily, "build", recording)
    train(small_config(tmp_path / "collected", 2, collect_envs=16))
    assert built and set(built) == {16}
    built.clear()
    data = str(tmp_path / "collected" / "data")
    train(small_config(tmp_path / "given", 2, collect_envs=16, data=data))
    assert built and set(built) == {1}
    dirs = (tmp_path / "collected", tmp_path / "given")
    runs = [json.loads((d / "run.json").read_text()) for d in dirs]
    assert runs[0]["env_params"] == runs[1]["env_params"]
    results = [json.loads((d / "result.json").read_text()) for d in dirs]
    assert results[0]["ground_truth"] == results[1]["ground_truth"] is not None


def test_fused_and_autograd_training_agree(tmp_path: Path) -> None:
    """The fused update trains the same model as autograd, up to accumulated rounding."""
    fused = train(small_config(tmp_path / "fused", 20)).model
    autograd = train(small_config(tmp_path / "autograd", 20, fused_update=False)).model
    assert isinstance(fused, CDL) and isinstance(autograd, CDL)
    assert fused.use_fused_step and fused.fused_step_available and not autograd.use_fused_step
    for (name, a), (_, b) in zip(
        fused.state_dict().items(), autograd.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5, msg=name)
    stored = json.loads((tmp_path / "autograd" / "train_config.json").read_text())
    assert stored["fused_update"] is False


def test_cli_autograd_flag(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    argv = [
        "train", "--num-objects", "2", "--num-transitions", "300", "--steps", "3",
        "--batch-size", "4", "--model-arg", "feature_dim=4", "--out", str(out),
        "--no-progress", "--autograd",
    ]  # fmt: skip
    assert cli_main(argv) == 0
    assert json.loads((out / "train_config.json").read_text())["fused_update"] is False


def test_weight_averaging_returns_the_mean_weights_and_resumes_exactly(tmp_path: Path) -> None:
    """``average_weights_from=0.5``: the returned model holds the mean of the weights after
    updates 21 - 40, its CMI is the estimate over every held-out transition, checkpoints keep
    the raw weights, and an interrupted run resumes to the same result."""
    snapshots: list[list[torch.Tensor]] = []

    def record(step: int, model: DynamicsModel, info: dict[str, float]) -> None:
        if step > 20:
            snapshots.append([p.detach().clone() for p in model.parameters()])

    result = train(small_config(tmp_path / "a", 40, average_weights_from=0.5), callback=record)
    final = result.model
    assert isinstance(final, CDL) and len(snapshots) == 20
    for k, p in enumerate(final.parameters()):
        mean = torch.stack([s[k].double() for s in snapshots]).mean(0).float()
        torch.testing.assert_close(p.detach(), mean, rtol=0, atol=1e-6)
    # The last weights are not the average (the run moved), and the checkpoint keeps them.
    raw = DynamicsModel.load(tmp_path / "a" / "checkpoints" / "step-000000040" / "model")
    last = list(raw.parameters())
    for p, s in zip(last, snapshots[-1], strict=True):
        torch.testing.assert_close(p.detach(), s, rtol=0, atol=0)
    assert any(not torch.equal(p, q) for p, q in zip(last, final.parameters(), strict=True))
    # The CMI is the averaged model's, over all held-out transitions.
    data = TransitionDataset.load(tmp_path / "a" / "data")
    _, heldout = data.split(0.1, seed=0)
    check = DynamicsModel.load(tmp_path / "a" / "checkpoints" / "step-000000040" / "final_model")
    assert isinstance(check, CDL)
    expect = check.estimate_cmi(
        torch.from_numpy(heldout.obs),
        torch.from_numpy(heldout.action),
        torch.from_numpy(heldout.next_obs),
        batch_size=7,
    )
    np.testing.assert_allclose(final.cmi(), expect, rtol=1e-5, atol=1e-7)
    summary = json.loads((tmp_path / "a" / "result.json").read_text())
    assert summary["weight_average"]["updates_averaged"] == 20
    assert summary["weight_average"]["after_update"] == 20
    assert summary["scores"] == final.graph_scores().tolist()
    np.testing.assert_array_equal(load_run(tmp_path / "a").cmi(), final.cmi())

    def stop(step: int, model: DynamicsModel, info: dict[str, float]) -> None:
        if step == 33:
            raise Interrupt

    config = small_config(tmp_path / "b", 40, average_weights_from=0.5, checkpoint_every=10)
    with pytest.raises(Interrupt):
        train(config, callback=stop)
    resumed = train(config, resume=True).model
    for (name, a), (_, b) in zip(
        final.state_dict().items(), resumed.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
    with pytest.raises(ValueError, match="average_weights_from"):
        small_config(tmp_path / "c", 5, average_weights_from=1.0).validate()


def test_cli_average_weights_flag_and_estimate_cmi_checks(tmp_path: Path) -> None:
    from cdl.cli import build_parser
    from cdl.train.cli import config_from_args

    argv = ["train", "--fast", "--average-weights-from", "0.5", "--out", str(tmp_path)]
    config, resume = config_from_args(build_parser().parse_args(argv))
    assert config.average_weights_from == 0.5 and not resume
    assert config.lr_schedule == "cosine"  # --fast still applies
    config, _ = config_from_args(build_parser().parse_args(["train", "--out", str(tmp_path)]))
    assert config.average_weights_from is None
    env = make_env("chemical", num_envs=2, seed=0, num_objects=2)
    model = CDL(env.variables, CDL.Config.for_env("chemical"))
    obs = torch.zeros(4, len(env.variables))
    action = torch.zeros(4, dtype=torch.int64)
    with pytest.raises(ValueError, match="batch_size"):
        model.estimate_cmi(obs, action, obs, batch_size=0)
    with pytest.raises(ValueError, match="at least one transition"):
        model.estimate_cmi(obs[:0], action[:0], obs[:0])
    with pytest.raises(ValueError, match="obs must have shape"):
        model.estimate_cmi(obs[:, :2], action, obs[:, :2])


def test_cli_resume_refuses_flags_that_the_stored_run_fixes(tmp_path: Path) -> None:
    from cdl.cli import build_parser
    from cdl.train.cli import config_from_args

    stored = TrainConfig(num_objects=3, lr=1e-3, out=str(tmp_path))
    (tmp_path / "train_config.json").write_text(json.dumps(stored.to_dict()))

    def parse(*flags: str) -> tuple[TrainConfig, bool]:
        return config_from_args(
            build_parser().parse_args(["train", "--resume", str(tmp_path), *flags])
        )

    config, resume = parse("--steps", "9", "--no-progress")
    assert resume and config.steps == 9 and not config.progress and config.lr == 1e-3
    for flags, named in (
        (["--lr", "0.5"], "--lr"),
        (["--batch-size", "7", "--method", "mlp"], "--batch-size, --method"),
        (["--fast"], "--fast"),
        (["--threads", "2"], "--threads"),
    ):
        with pytest.raises(SystemExit, match=f"which fixes {named}: only --steps"):
            parse(*flags)
    with pytest.raises(SystemExit, match="is not a training run"):
        config_from_args(build_parser().parse_args(["train", "--resume", str(tmp_path / "x")]))


def test_cli_flags_are_the_config_fields() -> None:
    """Every TrainConfig field has a flag whose help is the field's docstring."""
    import dataclasses

    from cdl._config_fields import field_docs, flag_of
    from cdl.cli import build_parser

    subcommands = build_parser()._subparsers._group_actions[0]  # type: ignore[union-attr]
    train_parser = subcommands.choices["train"]  # type: ignore[index]
    flags = {opt for action in train_parser._actions for opt in action.option_strings}
    docs = field_docs(TrainConfig)
    for field in dataclasses.fields(TrainConfig):
        assert flag_of(field) in flags, field.name
        assert docs.get(field.name), f"{field.name} has no docstring"


def test_progress_is_plain_lines_in_a_log_and_off_with_tqdm_disable(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    """Under pytest stderr is not a terminal: a run writes at most 11 plain lines (one per tenth
    of the updates), no carriage returns; ``TQDM_DISABLE=1`` writes none. result.json states
    its schema, the graph convention, when and from which code it was made, and the real number
    of transitions."""
    config = small_config(tmp_path / "p", 20, progress=True)
    summary = train(config).summary
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("train: ")]
    assert "\r" not in err and 2 <= len(lines) <= 11 and lines[-1].startswith("train: 20/20")
    monkeypatch.setenv("TQDM_DISABLE", "1")
    train(small_config(tmp_path / "q", 20, progress=True))
    assert "train: " not in capsys.readouterr().err
    assert summary["schema_version"] == 1 and "row = effect" in summary["graph_convention"]
    assert summary["created_utc"].endswith("+00:00") and "commit" in summary["versions"]
    assert summary["num_transitions"] == config.num_transitions
    from cdl.cli import main as cli

    with pytest.raises(SystemExit) as exit_info:
        cli(["--version"])
    assert exit_info.value.code == 0 and capsys.readouterr().out.startswith("cdl ")


# ---------------------------------------------------------------------------------- device
def test_device_cpu_trains_bit_for_bit_as_the_default(tmp_path: Path) -> None:
    """``device="cpu"`` is the default and changes nothing: the same weights, checkpoint
    contents (but the wall time) and result.json numbers as a run that does not name it (CDL
    on its fused path, and NPS with weight averaging, whose sums stay on the device)."""
    for name, extra in (
        ("cdl", {}),
        ("nps", {"method": "nps", "model": {}, "average_weights_from": 0.5}),
    ):
        default = train(small_config(tmp_path / f"{name}-default", 12, **extra))
        cpu = train(small_config(tmp_path / f"{name}-cpu", 12, device="cpu", **extra))
        for (key, a), (_, b) in zip(
            default.model.state_dict().items(), cpu.model.state_dict().items(), strict=True
        ):
            assert a.device.type == "cpu"
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=key)
        for key in ("metrics", "scores", "graph", "score_metrics"):
            assert default.summary.get(key) == cpu.summary.get(key), key
        step = tmp_path / f"{name}-default" / "checkpoints" / "step-000000012"
        other = tmp_path / f"{name}-cpu" / "checkpoints" / "step-000000012"
        weights = "model.safetensors"
        assert (step / weights).read_bytes() == (other / weights).read_bytes()
        a_state, b_state = (torch.load(p / "state.pt", weights_only=True) for p in (step, other))
        assert a_state.keys() == b_state.keys() and a_state["optimizer"]["state"]
        for key in ("optimizer", "torch_rng", "weight_average"):
            if key in a_state:
                torch.testing.assert_close(a_state[key], b_state[key], rtol=0, atol=0, msg=key)
        for key in ("step", "samplers", "identity"):
            assert a_state[key] == b_state[key], key


def test_device_is_checked_before_any_data_is_collected(tmp_path: Path, monkeypatch) -> None:
    """One-line errors naming ``device``: a malformed value, and a cuda device where torch sees
    none (``torch.cuda.is_available`` patched to say either)."""
    for bad in ("tpu", "gpu", "CPU", "cuda:", "cuda:x", "cuda0", "meta"):
        with pytest.raises(ValueError, match=r"^device must be 'cpu', 'cuda' or 'cuda:N'") as e:
            TrainConfig(device=bad).validate()
        assert "\n" not in str(e.value)
    with pytest.raises(TypeError, match=r"TrainConfig\.device must be a string"):
        TrainConfig(device=0)  # type: ignore[arg-type]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for device in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=f"^device '{device}' needs a CUDA GPU") as e:
            TrainConfig(device=device).validate()
        assert "\n" not in str(e.value)
    config = small_config(tmp_path / "run", 5, device="cuda")
    with pytest.raises(ValueError, match="device 'cuda' needs a CUDA GPU"):
        train(config)
    assert not (tmp_path / "run" / "data").exists()
    assert not (tmp_path / "run" / "train_config.json").exists()
    TrainConfig(device="cpu").validate()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    TrainConfig(device="cuda").validate()
    TrainConfig(device="cuda:0").validate()
    with pytest.raises(ValueError, match=r"^device 'cuda:1': torch sees 1 CUDA device"):
        TrainConfig(device="cuda:1").validate()


def test_cli_device_flag(tmp_path: Path, capsys, monkeypatch) -> None:
    """``cdl train --device tpu`` (and ``cuda`` without a GPU) ends with one line and exit
    status 2; ``--device`` may change when a run resumes."""
    from cdl.cli import build_parser
    from cdl.train.cli import config_from_args

    out = tmp_path / "run"
    assert cli_main(["train", "--device", "tpu", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cdl train: error: device must be") and "\n" not in err
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert cli_main(["train", "--device", "cuda", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "device 'cuda' needs a CUDA GPU" in err and "\n" not in err
    assert not (out / "data").exists()
    stored = TrainConfig(num_objects=3, device="cuda", out=str(tmp_path))
    (tmp_path / "train_config.json").write_text(json.dumps(stored.to_dict()))
    args = build_parser().parse_args(["train", "--resume", str(tmp_path), "--device", "cpu"])
    config, resume = config_from_args(args)
    assert resume and config.device == "cpu" and config.num_objects == 3


class _DeviceMix:
    """A torch dispatch mode that records every op whose tensor arguments (0-dim ones aside,
    which any device takes) lie on more than one device, but the copies between devices."""

    def __init__(self) -> None:
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils._pytree import tree_leaves

        copies = (torch.ops.aten._to_copy.default, torch.ops.aten.copy_.default)
        mixed: list[str] = []
        self.mixed = mixed

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
                kwargs = kwargs or {}
                devices = {
                    t.device.type
                    for t in tree_leaves((args, kwargs))
                    if isinstance(t, torch.Tensor) and t.dim() > 0
                }
                if len(devices) > 1 and func not in copies:
                    mixed.append(f"{func} on {sorted(devices)}")
                return func(*args, **kwargs)

        self.mode = Mode()


@pytest.fixture
def meta_reads(monkeypatch) -> _DeviceMix:
    """Meta tensors (torch's shape-only device) have no values: reading one (``float``,
    ``int``, ``item``, ``tolist``, ``.cpu()``: the scalars to log and the graph scores) gives a
    placeholder (NaN, 0, ones on the CPU), so that a model on the meta device runs everything
    a cuda model runs. Every Rust entry point raises, for no Rust call may see such a model."""
    from cdl import _core

    real = {k: getattr(torch.Tensor, k) for k in ("__float__", "__int__", "item", "tolist", "cpu")}

    def cpu(t: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        if t.is_meta:
            return torch.ones(t.shape, dtype=t.dtype)
        return real["cpu"](t, *args, **kwargs)

    def tolist(t: torch.Tensor) -> object:
        return cpu(t).tolist() if t.is_meta else real["tolist"](t)

    monkeypatch.setattr(torch.Tensor, "cpu", cpu)
    monkeypatch.setattr(torch.Tensor, "tolist", tolist)
    for key, value in (("__float__", float("nan")), ("__int__", 0), ("item", 0)):
        monkeypatch.setattr(
            torch.Tensor, key, lambda t, k=key, v=value: v if t.is_meta else real[k](t)
        )

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a Rust pass was called for a model off the CPU")

    for name in ("FactoredNetwork", "adam_step", "max_features_forward", "max_features_dropped"):
        monkeypatch.setattr(_core, name, refuse)
    return _DeviceMix()


def _meta_spec(action: str) -> VariableSpec:
    state = [
        Variable("c0", "categorical", 3),
        Variable("x0", "continuous"),
        Variable("c1", "categorical", 4),
        Variable("x1", "continuous"),
    ]
    return VariableSpec(state, ActionSpec(action, 5 if action == "discrete" else 2))


@pytest.mark.parametrize("action", ["discrete", "continuous"])
@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_model_runs_on_a_non_cpu_device(method: str, action: str, meta_reads) -> None:
    """The audit's check without a GPU: moved to the meta device, every method runs ``loss``,
    an update (autograd, then Adam), ``on_eval``, ``log_prob``, ``predict``, rollouts and its
    graph with no op that mixes devices and no Rust call (tensors created inside the models
    follow the inputs' or the parameters' device); its state stays on the device."""
    spec = _meta_spec(action)
    model = METHODS[method](spec, METHODS[method].Config()).to("meta")
    assert not getattr(model, "fused_step_available", False)
    gen = torch.Generator().manual_seed(0)
    b, d = 6, len(spec)
    obs = torch.rand(b, 3, d, generator=gen).to("meta")  # values do not matter on meta
    if spec.action.is_discrete:
        actions = torch.randint(spec.action.n, (b, 2), generator=gen).to("meta")
    else:
        actions = torch.rand(b, 2, spec.action.n, generator=gen).to("meta")
    one, act, nxt = obs[:, 0], actions[:, 0], obs[:, 1]
    # Fused Adam has no meta kernel (it runs on cpu and cuda): the plain one on the meta tensors.
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    with meta_reads.mode:
        loss, info = model.loss(obs, actions, 1)
        assert loss.device.type == "meta" and set(info)
        for step in (0, 1):  # with and without CDL's causal variant
            model.update(obs, actions, step, optimizer)
        model.on_eval(one, act, nxt, 3)
        assert model.log_prob(one, act, nxt).device.type == "meta"
        assert model.predict(one, act).device.type == "meta"
        assert model.rollout(one, actions).shape == (b, 2, d)
        model.causal_graph()
        if isinstance(model, CDL):
            model.estimate_cmi(one, act, nxt, batch_size=4)
            full, causal = model.dense_and_causal_log_prob(one, act, nxt)
            assert full.device.type == causal.device.type == "meta"
            abstract = model.abstract_model()
            assert abstract.rollout(one, actions).device.type == "meta"
    assert meta_reads.mixed == []
    assert all(t.device.type == "meta" for t in model.state_dict().values())
    assert all(
        t.device.type == "meta"
        for state in optimizer.state.values()
        for k, t in state.items()
        if k != "step"
    )


def test_training_on_a_non_cpu_device_moves_every_batch_and_saves_cpu_checkpoints(
    tmp_path: Path, monkeypatch, meta_reads
) -> None:
    """The loop on the meta device (its check and fused Adam, which has no meta kernel, patched
    out): every batch reaches the model on the device (no op mixes devices), the returned model
    is on the CPU, the checkpoint holds CPU tensors only, and it resumes on the CPU."""
    import cdl.train.config as config_module
    from cdl.train.checkpoint import read_state

    class PlainAdam(torch.optim.Adam):
        def __init__(self, params: object, **kwargs: object) -> None:
            kwargs.pop("fused", None)
            super().__init__(params, **kwargs)  # type: ignore[arg-type]

    checked: list[str] = []
    monkeypatch.setattr(config_module, "check_device", checked.append)
    monkeypatch.setattr(torch.optim, "Adam", PlainAdam)
    config = small_config(tmp_path / "run", 6, device="meta", checkpoint_every=3)
    with meta_reads.mode:
        result = train(config)
    assert checked == ["meta"] and meta_reads.mixed == []
    assert all(t.device.type == "cpu" for t in result.model.state_dict().values())
    state = read_state(tmp_path / "run" / "checkpoints" / "step-000000006" / "state.pt")
    stored = torch.load(
        tmp_path / "run" / "checkpoints" / "step-000000006" / "state.pt", weights_only=True
    )
    assert state["step"] == 6 and "cuda_rng" not in stored
    tensors = [t for s in stored["optimizer"]["state"].values() for t in s.values()]
    assert tensors and all(t.device.type == "cpu" for t in tensors)
    monkeypatch.undo()  # the real reads, Rust passes, check and Adam: resume on the CPU
    resumed = train(dataclasses.replace(config, device="cpu", steps=9), resume=True)
    assert resumed.summary["steps"] == 9 and resumed.summary["config"]["device"] == "cpu"
    assert all(bool(torch.isfinite(p).all()) for p in resumed.model.parameters())
