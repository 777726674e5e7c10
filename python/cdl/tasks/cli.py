"""``cdl task``: flags (one per :class:`~cdl.tasks.TaskConfig` field, generated), ``--resume``
and ``--overwrite``, the config they give, and the printed report of a finished run."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from cdl._config_fields import add_fields, flag_of, given_fields
from cdl.tasks.agent import TaskConfig, learn_task
from cdl.tasks.run_dir import CONFIG, RESUMABLE, config_difference, read_config
from cdl.train import TrainConfig

__all__ = ["add_arguments", "config_from_args", "main"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Declare ``cdl task``'s flags on ``p``."""
    run = p.add_argument_group("run")
    run.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the task run in DIR exactly: from its newest checkpoint (taken at the "
        "ends of episode rounds), or from step 0 when it stopped before the first one",
    )
    run.add_argument(
        "--overwrite",
        action="store_true",
        help="start the task run in --out again even if it holds one (of this or another "
        "config): its run files are removed first",
    )
    add_fields(p.add_argument_group("settings (TaskConfig fields)"), TaskConfig)


def config_from_args(args: argparse.Namespace) -> tuple[TaskConfig, bool]:
    """The :class:`~cdl.tasks.TaskConfig` of parsed ``cdl task`` arguments, and whether to
    resume."""
    given = given_fields(args, TaskConfig)
    overwrite = bool(getattr(args, "overwrite", False))
    if args.resume and overwrite:
        raise SystemExit(
            "cdl task: --resume continues a run and --overwrite starts it again: give one of them"
        )
    if args.resume:
        try:
            config = read_config(Path(args.resume))
        except ValueError as exc:
            raise SystemExit(f"--resume {args.resume}: {exc}") from exc
        fixed = sorted(set(given) - set(RESUMABLE))
        if fixed:
            flags = {f.name: flag_of(f) for f in dataclasses.fields(TaskConfig)}
            allowed = ", ".join(flags[k] for k in RESUMABLE if k != "out")
            raise SystemExit(
                f"--resume {args.resume} continues the stored task run, which fixes "
                f"{', '.join(flags[k] for k in fixed)}: only {allowed} may change"
            )
        given.pop("out", None)
        return dataclasses.replace(config, out=str(args.resume), **given), True
    config = TaskConfig(**given)
    if config.out is not None and (Path(config.out) / CONFIG).exists() and not overwrite:
        out = Path(config.out)
        if config.task is None:  # compare with the task this model's family defaults to
            try:
                config = config.with_task_of(TrainConfig.from_run(Path(config.model)).family())
            except ValueError as exc:
                raise SystemExit(f"cdl task: --model: {exc}") from exc
        try:
            diff = config_difference(read_config(out), config)
        except ValueError as exc:
            raise SystemExit(f"cdl task: {exc}; start again with --overwrite") from exc
        if diff:
            raise SystemExit(
                f"cdl task: {out} holds a task run of another config ({'; '.join(diff)}): "
                "choose another --out, or replace it with --overwrite"
            )
        raise SystemExit(
            f"cdl task: {out} already holds a task run of this config: continue it with "
            f"--resume {out}, start it again with --overwrite, or choose another --out"
        )
    return config, False


def main(args: argparse.Namespace) -> int:
    """``cdl task``: learn the task, then print the ID and OOD episode rewards."""
    config, resume = config_from_args(args)
    try:
        result = learn_task(config, resume=resume, overwrite=bool(getattr(args, "overwrite", 0)))
    except ValueError as exc:
        raise SystemExit(f"cdl task: {exc}") from exc
    s = result.summary
    print(f"\n{s['method']} on {s['env']}, task {s['task']} ({s['task_description']})")
    print(f"abstraction: {len(s['kept'])} of {len(s['variables'])} variables")
    for cond, row in s["evaluation"].items():
        text = ", ".join(f"{who} {v['mean']:.2f}" for who, v in row.items())
        print(f"{cond.upper()} episode reward: {text}")
    if config.out:
        print(
            f"results: {config.out}/result.json, curve.png, rewards.png, the agent, TensorBoard "
            f"logs in {config.out}/tb; checkpoints in {config.out}/checkpoints"
        )
    return 0
