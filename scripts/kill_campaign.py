"""kill -9 campaign against ``cdl.train``: kill a small run at random moments, resume each, and
compare the final weights with an uninterrupted run's.

    python scripts/kill_campaign.py [--kills 20] [--seed 0] [--window run|training] [--out DIR]

Each kill starts the run in a fresh subprocess, sends SIGKILL after a random delay drawn
uniformly over the uninterrupted run's duration (``--window run``: kills land in start-up,
collection, training, checkpointing and the final writes), or (``--window training``) once the
killed run has written its first checkpoint, after a delay drawn uniformly over the time the
uninterrupted run took from its first checkpoint to ``result.json``, so that kills land in
training between checkpoints, in checkpoint writes and in the final writes, whatever the
machine's load does to start-up. It notes the stage the run folder
was in, then
resumes it in this process (``train(config, resume=True)``). The outcome is ``exact`` when every
weight tensor equals the reference bit for bit, ``error: ...`` when the resume refuses with an
error, and ``DIFFERENT`` otherwise (a failure). Prints a Markdown table (docs/reliability.md
records one) and exits 1 unless every kill ends ``exact``.
"""

from __future__ import annotations

import argparse
import dataclasses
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--window",
        choices=["run", "training"],
        default="run",
        help="draw the kill moments over the whole run or over its training phase only",
    )
    p.add_argument("--out", help="work directory (default: a temporary one, removed after)")
    args = p.parse_args()

    import torch

    from cdl.train import TrainConfig, load_run, train

    work = Path(args.out or tempfile.mkdtemp(prefix="cdl-kill-"))
    work.mkdir(parents=True, exist_ok=True)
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
    failures = 0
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
        failures += outcome != "exact"
        rows.append((i, delay, where, outcome))
        shutil.rmtree(out, ignore_errors=True)
    print(f"reference run: {duration:.1f} s uninterrupted, {CONFIG['steps']} updates")
    since = "after the killed run's first checkpoint" if args.window == "training" else ""
    print(f"kill moments drawn uniformly in [{low:.2f}, {high:.2f}] s {since}\n")
    print("| kill | after (s) | stage when killed | outcome of --resume |")
    # With --window training, "after" counts from the killed run's first checkpoint.
    print("| ---: | ---: | --- | --- |")
    for i, delay, where, outcome in rows:
        print(f"| {i + 1} | {delay:.2f} | {where} | {outcome} |")
    print(f"\n{args.kills - failures} of {args.kills} kills resumed to the reference weights")
    if not args.out:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
