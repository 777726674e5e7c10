"""Run-directory integrity: safe loading, one identity per run folder, one writer, resource
bounds, validated numbers, and a fault-injection table (truncate / corrupt / delete each file of
a run folder at each stage, kill -9 during collection and training, two writers).

Every fault must end in a clear error naming the file, or in an exact continuation (the final
weights bit-identical to an uninterrupted run's); never in a mislabelled result or mixed data.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cdl._io import DirectoryLocked, DirLock
from cdl.cli import main as cli_main
from cdl.models import DynamicsModel
from cdl.train import TrainConfig, load_run, train

SMALL: dict[str, Any] = {
    "num_objects": 2,
    "num_transitions": 600,
    "collect_envs": 8,
    "steps": 20,
    "batch_size": 8,
    "eval_every": 3,
    "eval_batch": 8,
    "log_every": 5,
    "checkpoint_every": 10,
    "progress": False,
    "model": {"feature_dim": 8, "predictor_hidden": [8], "causal_every": 4},
}


def small(out: Path, **kwargs: Any) -> TrainConfig:
    return TrainConfig(**{**SMALL, "out": str(out), **kwargs})


def stored(run: Path) -> TrainConfig:
    """The config stored in ``run`` (a copied folder), with ``out`` pointing at it."""
    return dataclasses.replace(TrainConfig.from_run(run), out=str(run))


class Stop(Exception):
    pass


def stop_at(step: int) -> Any:
    def callback(s: int, model: DynamicsModel, info: dict[str, float]) -> None:
        if s == step:
            raise Stop

    return callback


def weights(model: DynamicsModel) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def assert_same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


@pytest.fixture(scope="module")
def stages(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A finished reference run and the same run stopped after collection (no checkpoint yet)
    and after its first checkpoint (step 10)."""
    root = tmp_path_factory.mktemp("stages")
    reference = weights(train(small(root / "finished")).model)
    with pytest.raises(Stop):
        train(small(root / "collected"), callback=stop_at(1))
    with pytest.raises(Stop):
        train(small(root / "checkpointed"), callback=stop_at(13))
    assert not (root / "collected" / "checkpoint").exists()
    assert (root / "checkpointed" / "checkpoint").read_text() == "step-000000010"
    return {"root": root, "reference": reference}


# ---------------------------------------------------------------------------------- fault table
RUN_FILES = [
    "train_config.json",
    "run.json",
    "env_params.npz",
    "data/spec.json",
    "data/chunk-000000.npz",
]
CHECKPOINT_FILES = ["model.safetensors", "model.json", "state.pt", "manifest.json"]

CONTINUES = {("run.json", "delete"), ("env_params.npz", "delete"), ("checkpoint", "delete")}
"""Faults after which ``--resume`` rebuilds the file (the config determines it) and continues."""


def cases() -> list[tuple[str, str, str]]:
    out = []
    for stage in ("collected", "checkpointed", "finished"):
        files = list(RUN_FILES)
        if stage != "collected":
            step = "step-000000010" if stage == "checkpointed" else "step-000000020"
            files += ["checkpoint"] + [f"checkpoints/{step}/{f}" for f in CHECKPOINT_FILES]
        if stage == "finished":
            files.append("result.json")
        out.append((stage, "-", "none"))
        out += [(stage, f, fault) for f in files for fault in ("truncate", "corrupt", "delete")]
    return out


def expected(stage: str, file: str, fault: str) -> str:
    if fault == "none" or (file, fault) in CONTINUES or file == "result.json":
        return "exact continuation"
    return "clear error"


def inject(path: Path, fault: str) -> None:
    if fault == "delete":
        path.unlink()
        return
    data = path.read_bytes()
    if fault == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif fault == "corrupt":
        middle = len(data) // 2
        path.write_bytes(data[:middle] + b"\xff\x00\xfe" * 3 + data[middle + 9 :])


def outcome(run: Path, file: str, reference: dict[str, torch.Tensor]) -> str:
    """Resume the run; "clear error" when it fails with an error naming the file, "exact
    continuation" when it ends with the reference weights. Anything else fails the test."""
    try:
        model = train(stored(run), resume=True).model
    except (ValueError, TypeError) as exc:
        assert Path(file).name in str(exc), str(exc)
        assert "\n" not in str(exc)
        return "clear error"
    assert_same_weights(weights(model), reference)
    result = json.loads((run / "result.json").read_text())
    assert result["run"] == json.loads((run / "run.json").read_text())
    return "exact continuation"


@pytest.mark.parametrize(("stage", "file", "fault"), cases())
def test_fault_table(stages: dict[str, Any], tmp_path: Path, stage: str, file: str, fault: str):
    run = tmp_path / "run"
    shutil.copytree(stages["root"] / stage, run)
    if fault != "none":
        inject(run / file, fault)
    assert outcome(run, file, stages["reference"]) == expected(stage, file, fault)


# ---------------------------------------------------------------------------------- safe loading
class Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


def _rewrite_manifest(checkpoint: Path) -> None:
    """Make a planted file pass the manifest, so that the check under test is the one hit."""
    import hashlib

    files = sorted(p for p in checkpoint.iterdir() if p.name != "manifest.json")
    manifest = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
    (checkpoint / "manifest.json").write_text(json.dumps(manifest))


def test_planted_pickle_payload_is_refused_not_run(stages: dict[str, Any], tmp_path: Path):
    run = tmp_path / "run"
    shutil.copytree(stages["root"] / "checkpointed", run)
    checkpoint = run / "checkpoints" / "step-000000010"
    marker = tmp_path / "payload-ran"
    state = torch.load(checkpoint / "state.pt", weights_only=True)
    state["samplers"]["train"] = Payload(marker)
    torch.save(state, checkpoint / "state.pt")
    _rewrite_manifest(checkpoint)
    with pytest.raises(ValueError, match=r"state\.pt: refused.*weights_only=True"):
        train(stored(run), resume=True)
    assert not marker.exists()
    # Without the rewritten manifest the changed file is refused even earlier.
    torch.save({**state, "step": 11}, checkpoint / "state.pt")
    with pytest.raises(ValueError, match=r"state\.pt: its SHA-256 does not match"):
        train(stored(run), resume=True)
    assert not marker.exists()


def test_checkpoint_pointer_must_stay_inside_the_run(stages: dict[str, Any], tmp_path: Path):
    other = tmp_path / "other"
    shutil.copytree(stages["root"] / "finished", other)
    run = tmp_path / "run"
    shutil.copytree(stages["root"] / "checkpointed", run)
    (run / "checkpoint").write_text("../../other/checkpoints/step-000000020")
    with pytest.raises(ValueError, match="must name a checkpoint as step-NNNNNNNNN"):
        train(stored(run), resume=True)
    with pytest.raises(ValueError, match="must name a checkpoint"):
        load_run(run)
    # A checkpoint name that is a link out of the run folder.
    (run / "checkpoints" / "step-000000099").symlink_to(other / "checkpoints" / "step-000000020")
    (run / "checkpoint").write_text("step-000000099")
    with pytest.raises(ValueError, match="points outside"):
        train(stored(run), resume=True)


def test_non_finite_weights_are_refused_on_every_load_path(stages: dict[str, Any], tmp_path):
    from safetensors.torch import load_file, save_file

    run = tmp_path / "run"
    shutil.copytree(stages["root"] / "finished", run)
    checkpoint = run / "checkpoints" / "step-000000020"
    tensors = load_file(str(checkpoint / "model.safetensors"))
    name = next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 1)
    tensors[name].view(-1)[0] = float("nan")
    save_file(tensors, str(checkpoint / "model.safetensors"))
    meta = json.loads((checkpoint / "model.json").read_text())
    meta.pop("weights_sha256")  # as a file written by hand would lack it
    (checkpoint / "model.json").write_text(json.dumps(meta))
    _rewrite_manifest(checkpoint)
    message = rf"model\.safetensors: tensor '{name}' holds 1 NaN or infinite"
    with pytest.raises(ValueError, match=message):
        DynamicsModel.load(checkpoint / "model")
    with pytest.raises(ValueError, match=message):
        load_run(run)
    with pytest.raises(ValueError, match=message):
        train(stored(run), resume=True)
    assert cli_main(["eval", str(run), "--num-starts", "10"]) == 2


def test_cli_errors_are_one_line_with_the_file(stages: dict[str, Any], tmp_path: Path, capsys):
    run = tmp_path / "run"
    shutil.copytree(stages["root"] / "finished", run)
    (run / "result.json").write_text("{not json")
    assert cli_main(["eval", str(run), "--num-starts", "10"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "result.json: not readable" in err
    (run / "train_config.json").write_text('{"lr": "0.1"}')
    # SystemExit with a message: the interpreter prints it as one line and exits 1.
    with pytest.raises(SystemExit, match=r"train_config\.json: not a valid training config .*lr"):
        cli_main(["train", "--resume", str(run), "--no-progress"])
    argv = ["train", "--checkpoint-minutes", "nan", "--out", str(tmp_path / "x")]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checkpoint_minutes must be a finite number" in err


# ---------------------------------------------------------------------------------- identity
def test_a_run_folder_has_one_identity(stages: dict[str, Any], tmp_path: Path, capsys):
    from cdl.data import make_env

    out = tmp_path / "run"
    with pytest.raises(Stop):  # a chain run stopped once its data are collected
        train(small(out, graph="chain", num_objects=3), callback=stop_at(1))
    collider = small(out, graph="collider", num_objects=3)
    with pytest.raises(ValueError, match=r"another config \(graph: 'chain' there, 'collider'"):
        train(collider)
    argv = ["train", "--graph", "collider", "--num-objects", "3", "--out", str(out)]
    with pytest.raises(SystemExit, match=r"graph: 'chain' there.*--overwrite"):
        cli_main(argv)
    summary = train(collider, overwrite=True).summary
    truth = make_env("chemical", 1, 0, num_objects=3, graph="collider").ground_truth_graph()
    assert summary["ground_truth"] == truth.tolist() and summary["env"] == "chemical collider3"
    spec = json.loads((out / "data" / "spec.json").read_text())
    assert spec["run"] == summary["run"] == json.loads((out / "run.json").read_text())
    # The same config again starts the run again (on its dataset) and ends the same way.
    assert train(collider).summary["scores"] == summary["scores"]
    with pytest.raises(ValueError, match=r"num_transitions: 600 there, 700 here"):
        train(small(out, graph="collider", num_objects=3, num_transitions=700))
    # A folder with run files but no config is not reused either.
    stray = tmp_path / "stray"
    (stray / "data").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"holds files of a run without train_config\.json"):
        train(small(stray))


def test_same_config_restarts_and_resume_before_first_checkpoint(stages, tmp_path: Path):
    out = tmp_path / "run"
    with pytest.raises(Stop):
        train(small(out), callback=stop_at(13))
    assert_same_weights(weights(train(small(out)).model), stages["reference"])  # restarted
    # Collection interrupted: --resume collects again, then trains from step 0.
    shutil.rmtree(out / "data")
    (out / "checkpoint").unlink()
    assert_same_weights(weights(train(small(out), resume=True).model), stages["reference"])


def test_failure_after_training_keeps_the_trained_model(stages, tmp_path, monkeypatch):
    import cdl.train.loop as loop

    def fail(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("evaluation failed")

    out = tmp_path / "run"
    monkeypatch.setattr(loop, "_summary", fail)
    with pytest.raises(RuntimeError, match="evaluation failed"):
        train(small(out))
    monkeypatch.undo()
    assert (out / "checkpoint").read_text() == "step-000000020"
    assert not (out / "result.json").exists()
    assert_same_weights(weights(load_run(out)), stages["reference"])
    assert_same_weights(weights(train(small(out), resume=True).model), stages["reference"])
    assert json.loads((out / "result.json").read_text())["steps"] == 20


# ---------------------------------------------------------------------------------- one writer
HOLD = "import sys, time; from cdl._io import DirLock; DirLock(sys.argv[1]).acquire(); " \
    "print('held', flush=True); time.sleep(60)"  # fmt: skip


def test_a_second_writer_gets_the_holders_pid(tmp_path: Path, capsys):
    from cdl.data import collect, make_env

    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(DirectoryLocked, match=rf"another process \(PID {holder.pid}\)"):
            train(small(out))
        assert sorted(p.name for p in out.iterdir()) == [".lock"]  # nothing was written
        assert cli_main(["train", "--out", str(out), "--no-progress"]) == 1
        assert f"PID {holder.pid}" in capsys.readouterr().err
        env = make_env("chemical", 4, 0, num_objects=2)
        with pytest.raises(DirectoryLocked, match=f"PID {holder.pid}"):
            collect(env, 100, out_dir=out)
    finally:
        holder.kill()
        holder.wait()
    with DirLock(out):  # the kernel dropped the dead holder's lock
        pass


# ---------------------------------------------------------------------------------- kill -9
KILL_CONFIG = {**SMALL, "num_transitions": 20_000, "steps": 200, "checkpoint_every": 40}


def _spawn(out: Path) -> subprocess.Popen[bytes]:
    code = (
        "import json, sys; from cdl.train import TrainConfig, train; "
        "train(TrainConfig(**json.loads(sys.argv[1])))"
    )
    config = json.dumps({**KILL_CONFIG, "out": str(out)})
    return subprocess.Popen([sys.executable, "-c", code, config])


def _kill_when(proc: subprocess.Popen[bytes], path: Path, timeout: float = 120) -> bool:
    """kill -9 ``proc`` once ``path`` exists; whether it was still running then."""
    end = time.monotonic() + timeout
    while not path.exists() and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.005)
    running = proc.poll() is None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return running


def test_kill_9_during_collection_and_training_resumes_exactly(tmp_path: Path):
    reference = weights(train(TrainConfig(**{**KILL_CONFIG, "out": str(tmp_path / "ref")})).model)
    for name, marker in (("collect", "data.partial/spec.json"), ("train", "checkpoint")):
        out = tmp_path / name
        assert _kill_when(_spawn(out), out / marker), f"the run ended before the kill ({name})"
        assert not (out / "result.json").exists()
        if name == "collect":
            assert not (out / "data").exists()  # a partial dataset is never where it is loaded
        resumed = train(stored(out), resume=True).model
        assert_same_weights(weights(resumed), reference)


# ---------------------------------------------------------------------------------- validation
def test_numbers_are_validated_at_the_boundary() -> None:
    with pytest.raises(TypeError, match=r"TrainConfig\.lr must be a number, got str '0\.1'"):
        TrainConfig(lr="0.1")  # type: ignore[arg-type]
    for field, value in (
        ("checkpoint_minutes", float("nan")),
        ("lr", float("inf")),
        ("max_minutes", float("nan")),
        ("heldout_fraction", float("nan")),
    ):
        with pytest.raises(ValueError, match=f"{field} must be a finite number"):
            TrainConfig(**{field: value})
    with pytest.raises(ValueError, match="seed must be in"):
        TrainConfig(seed=2**64 - 1).validate()
    with pytest.raises(ValueError, match="num_threads must be <= 1024"):
        TrainConfig(num_threads=100_000).validate()
    with pytest.raises(ValueError, match=r"model field: CDLConfig\.threshold must be a finite"):
        TrainConfig(model={"threshold": float("inf")}).validate()
    with pytest.raises(TypeError, match=r"CDLConfig\.ema_discount must be a number, got str"):
        TrainConfig(model={"ema_discount": "abc"}).validate()


def test_fast_applies_to_every_method(tmp_path: Path) -> None:
    from cdl.cli import build_parser
    from cdl.models import METHODS
    from cdl.train.cli import config_from_args
    from cdl.train.config import FAST_SETTINGS

    for method in METHODS:
        argv = ["train", "--fast", "--method", method, "--out", str(tmp_path / method)]
        config, _ = config_from_args(build_parser().parse_args(argv))
        config.validate()
        assert config.lr == FAST_SETTINGS["lr"] and config.lr_schedule == "cosine"
        has_ema = "ema_discount" in {f.name for f in dataclasses.fields(METHODS[method].Config)}
        assert ("ema_discount" in config.model) == has_ema
    assert (
        cli_main(
            [
                "train",
                "--fast",
                "--method",
                "reg",
                "--num-objects",
                "2",
                "--num-transitions",
                "300",
                "--steps",
                "3",
                "--out",
                str(tmp_path / "reg-run"),
                "--no-progress",
            ]
        )
        == 0
    )


def test_sizes_are_bounded_before_allocation() -> None:
    from cdl import graph
    from cdl.envs.chemical.env import ChemicalEnv
    from cdl.envs.physical.env import PhysicalEnv

    with pytest.raises(ValueError, match=r"num_envs must be <= 16,777,216.*TiB"):
        PhysicalEnv(num_envs=2**40)
    with pytest.raises(ValueError, match=r"num_envs must be <= 16,777,216.*TiB"):
        ChemicalEnv(num_envs=2**32 - 1)
    with pytest.raises(ValueError, match=r"steps must be <= .*TiB"):
        graph.influence(graph.paper_example()[0], steps=2**40)
    with pytest.raises(ValueError, match="num_threads must be <= 1024"):
        ChemicalEnv(num_threads=100_000)
    with pytest.raises(ValueError, match="goal_interventions must be <= 10000"):
        ChemicalEnv(goal_interventions=10**8)
    with pytest.raises(ValueError, match="goal_steps must be <= 10000"):
        PhysicalEnv(goal_steps=10**8)
    with pytest.raises(ValueError, match="position_std must be a finite number in"):
        ChemicalEnv(position_std=3e38)
    with pytest.raises(ValueError, match="seed must be <="):
        ChemicalEnv(num_envs=2, seed=2**64 - 1)
    with pytest.raises(TypeError, match="real numeric"):
        graph.partition(np.zeros((2, 3), dtype=complex), threshold=0.5)
    env = ChemicalEnv(num_objects=3)
    params = {**env.export_params(), "b2": np.zeros((3, 7), np.float32)}
    with pytest.raises(ValueError, match=r"b2 must have shape \[3, 5\]"):
        ChemicalEnv.from_params(params)
