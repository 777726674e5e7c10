"""kill -9 campaign against ``cdl.train``, ``cdl eval`` and ``cdl task``: kill a small run at
random moments, resume (or rerun) each, and compare the outcome with an uninterrupted run's.

    python scripts/kill_campaign.py [--kills 20] [--seed 0] [--window run|training|eval|task]
                                    [--out DIR]

Each kill starts the run in a fresh subprocess and sends SIGKILL after a random delay.

* ``--window run`` (training runs): the delay is drawn uniformly over the uninterrupted run's
  duration, so kills land in start-up, collection, training, checkpointing and the final writes.
* ``--window training``: once the killed run has written its first checkpoint, after a delay
  drawn uniformly over the time the uninterrupted run took from its first checkpoint to
  ``result.json``, so that kills land in training between checkpoints, in checkpoint writes and
  in the final writes, whatever the machine's load does to start-up.

The killed training run is resumed in this process (``train(config, resume=True)``; a run
killed before its config was written is started again with the same command). The outcome is
``exact`` when every weight tensor equals the reference bit for bit.

* ``--window eval``: ``cdl eval DIR`` of a finished run (3-object chemical), killed after a
  delay drawn uniformly over the time the uninterrupted evaluation held the run directory's
  lock (until it exited), counted from the moment the killed one holds it: kills land in
  loading, the evaluation, the write of ``result.json`` and the exit. The folder must then be
  as before (``.lock`` and stray ``.*.tmp`` files aside) or hold the complete result, equal to
  the uninterrupted evaluation's byte for byte; ``cdl eval DIR`` is run again, and the outcome
  is ``exact`` when its ``result.json`` equals the uninterrupted one byte for byte.
* ``--window task``: ``cdl task --model RUN --out DIR`` (2 envs, 20 steps, a checkpoint at
  every end of an episode round), killed after a delay drawn uniformly over the time the
  uninterrupted run took from writing ``task_config.json`` to writing ``result.json``, counted
  from the moment the killed run writes its config: kills land in set-up, learning, checkpoint
  writes, the evaluation and the final writes. It is continued with ``cdl task --resume DIR``
  (the same command where it was killed before its config was written), and the outcome is
  ``exact`` when its ``result.json`` (without the wall time and the directory) and
  ``agent.safetensors`` equal the uninterrupted run's byte for byte.

A resume that refuses with a one-line error is ``error: ...``; any other outcome is
``DIFFERENT`` (a failure). Prints a Markdown table (docs/reliability.md records them) and exits
1 unless every kill ends ``exact``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

CONFIG: dict[str, Any] = {
    "num_objects": 2,
    "num_transitions": 20_000,
    "collect_envs": 8,
    "steps": 300,
    "batch_size": 8,
    "eval_every": 3,
    "eval_batch": 8,
    "log_every": 5,
    "checkpoint_every": 25,
    "progress": False,
    "model": {"feature_dim": 8, "predictor_hidden": [8], "causal_every": 4},
}

CODE = (
    "import json, sys; from cdl.train import TrainConfig, train; "
    "train(TrainConfig(**json.loads(sys.argv[1])))"
)


def spawn(out: Path) -> subprocess.Popen[bytes]:
    config = json.dumps({**CONFIG, "out": str(out)})
    return subprocess.Popen([sys.executable, "-c", CODE, config])


def stage(out: Path) -> str:
    """Where the run folder was when it was killed."""
    if not (out / "train_config.json").exists():
        return "start-up (no config yet)"
    if (out / "result.json").exists():
        return "finished"
    if (out / "checkpoint").exists():
        return f"training ({(out / 'checkpoint').read_text().strip()})"
    if (out / "data").exists():
        return "training (before the first checkpoint)"
    if (out / "data.partial").exists():
        return "collecting"
    return "set-up (config written)"


MODEL_CONFIG: dict[str, Any] = {
    "num_objects": 3,
    "num_transitions": 4000,
    "steps": 300,
    "batch_size": 128,
    "lr": 3e-3,
    "lr_schedule": "cosine",
    "eval_every": 5,
    "eval_batch": 128,
    "env_kwargs": {"episode_length": 8},
    "progress": False,
    "model": {"ema_discount": 0.95},
}
"""The finished training run that ``--window eval`` evaluates and ``--window task`` plans with:
3-object chemical collider, episodes of 8 steps, ``--fast`` settings."""

EVAL_ARGS = ["--num-starts", "200", "--horizon", "3"]
TASK_ARGS = ["--num-envs", "2", "--env-steps", "20", "--eval-episodes", "2", "--curve-every", "5"]
TASK_ARGS += ["--checkpoint-every", "1", "--no-progress"]
"""Rounds of 8 steps: checkpoints at steps 8, 16 and the final one at 20 (mid-round)."""

CLI = [sys.executable, "-c", "import sys; from cdl.cli import main; sys.exit(main())"]


def cdl(*args: str) -> subprocess.Popen[bytes]:
    """``cdl ARGS`` in a subprocess (its stderr kept for the outcome)."""
    return subprocess.Popen([*CLI, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def finish(proc: subprocess.Popen[bytes]) -> str | None:
    """None when ``proc`` exits 0; else its error: the one line a ``cdl`` error prints, or
    ``DIFFERENT: ...`` for anything else (a traceback, a signal)."""
    _, err = proc.communicate()
    if proc.returncode == 0:
        return None
    lines = err.decode(errors="replace").strip().splitlines()
    if proc.returncode in (1, 2) and len(lines) == 1:
        return f"error: {lines[0]}"
    return f"DIFFERENT: exit status {proc.returncode}: {' / '.join(lines[-3:])}"


def holds_lock(directory: Path, proc: subprocess.Popen[bytes]) -> bool:
    """Whether ``proc`` holds the lock of ``directory`` (``.lock`` names its PID; reading it
    does not disturb the lock)."""
    try:
        return (directory / ".lock").read_text().strip() == str(proc.pid)
    except OSError:
        return False


def wait_for_lock(directory: Path, proc: subprocess.Popen[bytes]) -> None:
    """Polls until ``proc`` holds the lock of ``directory`` or exits."""
    while not holds_lock(directory, proc) and proc.poll() is None:
        time.sleep(0.002)


def wait_for_file(path: Path, proc: subprocess.Popen[bytes]) -> None:
    """Polls until ``path`` exists or ``proc`` exits."""
    while not path.exists() and proc.poll() is None:
        time.sleep(0.002)


def kill_after(proc: subprocess.Popen[bytes], delay: float) -> bool:
    """SIGKILL ``proc`` after ``delay`` seconds; False when it had exited by then."""
    time.sleep(delay)
    running = proc.poll() is None
    if running:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return running


def files(directory: Path) -> dict[str, str]:
    """SHA-256 of every file under ``directory`` but the lock and stray temporary files."""
    return {
        str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file() and p.name != ".lock" and not p.name.endswith(".tmp")
    }


def strays(directory: Path) -> int:
    return sum(1 for p in directory.rglob(".*.tmp"))


def model_run(work: Path) -> Path:
    """The finished training run of ``MODEL_CONFIG`` (trained once per campaign)."""
    from cdl.train import TrainConfig, train

    out = work / "model"
    if not (out / "result.json").exists():
        train(TrainConfig(**{**MODEL_CONFIG, "out": str(out)}))
    return out


def eval_campaign(args: argparse.Namespace, work: Path) -> tuple[list[tuple], str]:
    model = model_run(work)
    before = files(model)
    ref = work / "eval-reference"
    shutil.copytree(model, ref)
    proc = cdl("eval", str(ref), *EVAL_ARGS)
    wait_for_lock(ref, proc)
    locked = time.perf_counter()
    if finish(proc) is not None:
        raise SystemExit("the uninterrupted evaluation failed")
    high = time.perf_counter() - locked
    expected = (ref / "result.json").read_bytes()
    rng = random.Random(args.seed)
    rows = []
    for i in range(args.kills):
        out = work / f"eval-kill-{i:02d}"
        shutil.copytree(model, out)
        delay = rng.uniform(0.0, high)
        proc = cdl("eval", str(out), *EVAL_ARGS)
        wait_for_lock(out, proc)
        running = kill_after(proc, delay)
        now = files(out)
        if now == before:
            folder = "as before"
        elif (out / "result.json").read_bytes() == expected and {
            k: v for k, v in now.items() if k != "result.json"
        } == {k: v for k, v in before.items() if k != "result.json"}:
            folder = "complete result"
        else:
            folder = "CHANGED"
        if not running:
            folder += " (exited before the kill)"
        if strays(out):
            folder += f", {strays(out)} stray .tmp file"
        error = finish(cdl("eval", str(out), *EVAL_ARGS))
        if folder.startswith("CHANGED"):
            outcome = "DIFFERENT (the killed run left a changed folder)"
        elif error is not None:
            outcome = error
        else:
            same = (out / "result.json").read_bytes() == expected
            outcome = "exact" if same else "DIFFERENT"
        rows.append((i, delay, folder, outcome))
        shutil.rmtree(out, ignore_errors=True)
    note = (
        f"uninterrupted cdl eval: held the lock {high:.2f} s until it exited; kill moments "
        f"drawn uniformly in [0, {high:.2f}] s after the killed one took the lock"
    )
    return rows, note


def task_stage(out: Path) -> str:
    """Where the task run folder was when it was killed."""
    if not (out / "task_config.json").exists():
        return "start-up (no config yet)"
    if (out / "result.json").exists():
        return "finished"
    if (out / "checkpoint").exists():
        name = (out / "checkpoint").read_text().strip()
        if name == "step-000000020":
            return "evaluation (final checkpoint written)"
        return f"learning ({name})"
    if (out / "run.json").exists():
        return "learning (before the first checkpoint)"
    return "set-up (config written)"


def comparable(run: Path) -> tuple[dict[str, Any], bytes]:
    """A task run's result.json but its wall time and directory, and the agent's weights."""
    data = json.loads((run / "result.json").read_text())
    data.pop("learn_time_s")
    data["config"].pop("out")
    return data, (run / "agent.safetensors").read_bytes()


def task_campaign(args: argparse.Namespace, work: Path) -> tuple[list[tuple], str]:
    model = model_run(work)
    ref = work / "task-reference"
    proc = cdl("task", "--model", str(model), "--out", str(ref), *TASK_ARGS)
    wait_for_file(ref / "task_config.json", proc)
    begin = time.perf_counter()
    wait_for_file(ref / "result.json", proc)
    high = time.perf_counter() - begin
    if finish(proc) is not None:
        raise SystemExit("the uninterrupted task run failed")
    expected = comparable(ref)
    rng = random.Random(args.seed)
    rows = []
    for i in range(args.kills):
        out = work / f"task-kill-{i:02d}"
        delay = rng.uniform(0.0, high)
        command = ["task", "--model", str(model), "--out", str(out), *TASK_ARGS]
        proc = cdl(*command)
        wait_for_file(out / "task_config.json", proc)
        running = kill_after(proc, delay)
        where = task_stage(out) if running else "finished before the kill"
        if (out / "task_config.json").exists():
            error = finish(cdl("task", "--resume", str(out), "--no-progress"))
        else:  # killed before the config was written: the same command starts it
            error = finish(cdl(*command))
        if error is not None:
            outcome = error
        else:
            outcome = "exact" if comparable(out) == expected else "DIFFERENT"
        rows.append((i, delay, where, outcome))
        shutil.rmtree(out, ignore_errors=True)
    note = (
        f"uninterrupted cdl task: {high:.2f} s from writing task_config.json to result.json; "
        f"kill moments drawn uniformly in [0, {high:.2f}] s after the killed run wrote its config"
    )
    return rows, note


def training_campaign(args: argparse.Namespace, work: Path) -> tuple[list[tuple], str]:
    import torch

    from cdl.train import TrainConfig, load_run, train

    begin = time.perf_counter()
    ref = spawn(work / "reference")
    marks: dict[str, float] = {}
    while ref.poll() is None:  # when the training phase starts and ends
        for name, path in (("checkpoint", "checkpoint"), ("result", "result.json")):
            if name not in marks and (work / "reference" / path).exists():
                marks[name] = time.perf_counter() - begin
        time.sleep(0.005)
    if ref.wait() != 0:
        raise SystemExit("the uninterrupted reference run failed")
    duration = time.perf_counter() - begin
    low, high = 0.0, duration
    if args.window == "training":
        high = marks.get("result", duration) - marks.get("checkpoint", 0.0)
    reference = load_run(work / "reference").state_dict()
    rng = random.Random(args.seed)
    rows = []
    for i in range(args.kills):
        out = work / f"kill-{i:02d}"
        delay = rng.uniform(low, high)
        proc = spawn(out)
        if args.window == "training":  # the delay counts from this run's first checkpoint
            while not (out / "checkpoint").exists() and proc.poll() is None:
                time.sleep(0.005)
        time.sleep(delay)
        running = proc.poll() is None
        if running:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        where = stage(out) if running else "finished before the kill"
        try:
            if (out / "train_config.json").exists():
                config = dataclasses.replace(TrainConfig.from_run(out), out=str(out))
                model = train(config, resume=True).model
            else:  # killed before the config was written: the same command starts it
                model = train(TrainConfig(**{**CONFIG, "out": str(out)})).model
            same = all(
                torch.equal(a, b)
                for a, b in zip(reference.values(), model.state_dict().values(), strict=True)
            )
            outcome = "exact" if same else "DIFFERENT"
        except (ValueError, TypeError) as exc:
            outcome = f"error: {exc}"
        rows.append((i, delay, where, outcome))
        shutil.rmtree(out, ignore_errors=True)
    since = "after the killed run's first checkpoint" if args.window == "training" else ""
    note = (
        f"reference run: {duration:.1f} s uninterrupted, {CONFIG['steps']} updates; kill "
        f"moments drawn uniformly in [{low:.2f}, {high:.2f}] s {since}"
    )
    return rows, note


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--window",
        choices=["run", "training", "eval", "task"],
        default="run",
        help="training runs: draw the kill moments over the whole run or over its training "
        "phase only; eval: kill cdl eval of a finished run; task: kill cdl task runs",
    )
    p.add_argument("--out", help="work directory (default: a temporary one, removed after)")
    args = p.parse_args()

    work = Path(args.out or tempfile.mkdtemp(prefix="cdl-kill-"))
    work.mkdir(parents=True, exist_ok=True)
    campaign = {"eval": eval_campaign, "task": task_campaign}.get(args.window, training_campaign)
    rows, note = campaign(args, work)
    failures = sum(outcome != "exact" for *_, outcome in rows)
    print(note + "\n")
    middle, last = {
        "eval": ("folder after the kill", "outcome of rerunning cdl eval"),
        "task": ("stage when killed", "outcome of cdl task --resume"),
    }.get(args.window, ("stage when killed", "outcome of --resume"))
    print(f"| kill | after (s) | {middle} | {last} |")
    print("| ---: | ---: | --- | --- |")
    for i, delay, where, outcome in rows:
        print(f"| {i + 1} | {delay:.2f} | {where} | {outcome} |")
    print(f"\n{args.kills - failures} of {args.kills} kills ended in an exact continuation")
    if not args.out:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
