"""``cdl train``: flags (one per :class:`~cdl.train.TrainConfig` field, generated), the config
they give, and the printed report of a finished run."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from cdl._config_fields import add_fields, flag_of, given_fields
from cdl.train.config import RESUMABLE, TrainConfig, fast_settings

__all__ = ["add_arguments", "config_from_args", "main"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Declare ``cdl train``'s flags on ``p``."""
    run = p.add_argument_group("run")
    run.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the run in DIR: from its checkpoint, or from step 0 on its dataset when "
        "it stopped before the first checkpoint",
    )
    run.add_argument(
        "--overwrite",
        action="store_true",
        help="start the run in --out again even if it holds a run (of this or another config): "
        "its run files are removed first",
    )
    run.add_argument(
        "--fast",
        action="store_true",
        help="short-run settings: batch 128, lr 3e-3 with cosine decay, eval every 5 updates on "
        "128 held-out transitions, and for CDL a CMI EMA of 0.95 (explicit flags override them)",
    )
    run.add_argument("--threshold", type=float, help="CDL's CMI edge threshold (a model field)")
    run.add_argument(
        "--ema-discount", type=float, help="CDL's CMI moving-average discount (a model field)"
    )
    add_fields(p.add_argument_group("settings (TrainConfig fields)"), TrainConfig)


def config_from_args(args: argparse.Namespace) -> tuple[TrainConfig, bool]:
    """The :class:`TrainConfig` of parsed ``cdl train`` arguments, and whether to resume."""
    given = given_fields(args, TrainConfig)
    if args.resume and getattr(args, "overwrite", False):
        raise SystemExit(
            "cdl train: --resume continues a run and --overwrite starts it again: give one of them"
        )
    if args.resume:
        try:
            config = TrainConfig.from_run(args.resume)
        except ValueError as exc:
            raise SystemExit(f"--resume {args.resume}: {exc}") from exc
        fixed = sorted(set(given) - set(RESUMABLE))
        extra = [f for f in ("fast", "threshold", "ema_discount") if getattr(args, f)]
        if fixed or extra:
            flags = {f.name: flag_of(f) for f in dataclasses.fields(TrainConfig)}
            names = [flags[k] for k in fixed] + ["--" + f.replace("_", "-") for f in extra]
            allowed = ", ".join(flags[k] for k in RESUMABLE if k != "out")
            raise SystemExit(
                f"--resume {args.resume} continues the stored run, which fixes "
                f"{', '.join(names)}: only {allowed} may change"
            )
        given.pop("out", None)
        config = dataclasses.replace(config, out=str(args.resume), **given)
        return config, True
    if "variables" in given and "env" not in given:
        given["env"] = "data"  # --variables describes a user's own data
    method = given.get("method", TrainConfig.method)
    fields: dict[str, Any] = fast_settings(method) if args.fast else {"model": {}}
    model = dict(fields.pop("model"))
    model.update(given.pop("model", {}))
    for key in ("threshold", "ema_discount"):
        if getattr(args, key) is not None:
            model[key] = getattr(args, key)
    config = TrainConfig(**{**fields, **given, "model": model})
    if config.out is None:
        label = config.label().replace(" ", "-")
        config.out = str(Path("runs") / f"{label}-{config.method}-seed{config.seed}")
    out = Path(config.out)
    if (out / "train_config.json").exists() and not getattr(args, "overwrite", False):
        from cdl.train.run_dir import config_difference

        try:
            diff = config_difference(TrainConfig.from_run(out), config)
        except ValueError as exc:
            raise SystemExit(f"cdl train: {exc}; start again with --overwrite") from exc
        if diff:
            raise SystemExit(
                f"cdl train: {out} holds a run of another config ({'; '.join(diff)}): choose "
                "another --out, or replace it with --overwrite"
            )
        raise SystemExit(
            f"cdl train: {out} already holds a run of this config: continue it with --resume "
            f"{out}, start it again with --overwrite, or choose another --out"
        )
    return config, False


def main(args: argparse.Namespace) -> int:
    """``cdl train``: train, then print the learned graph, its partition and its metrics."""
    import numpy as np

    from cdl import graph as cgraph
    from cdl.train.loop import train

    config, resume = config_from_args(args)
    result = train(config, resume=resume, overwrite=bool(getattr(args, "overwrite", False)))
    s = result.summary
    names = s["variables"]
    print(
        f"\n{s['env']}, {s['method']}, seed {s['seed']}: {s['steps']} updates in "
        f"{s['wall_time_s']:.0f} s"
    )
    if s["graph"] is not None:
        g = np.array(s["graph"], dtype=bool)
        print(f"learned causal graph (CMI >= {s['threshold']}; rows = effect, columns = cause):")
        print(cgraph.format_graph(g, names))
        print(cgraph.partition(g).describe(names))
        kept = s["abstraction"]
        print(f"      abstraction: phi(s) = ({', '.join(names[i] for i in kept)})")
    m = s["metrics"]
    if m:
        exact = "exact" if m["accuracy"] == 1.0 else "not exact"
        print(
            f"vs ground truth: accuracy {m['accuracy']:.4f}, precision {m['precision']:.3f}, "
            f"recall {m['recall']:.3f}, F1 {m['f1']:.3f} ({exact}; diagonal excluded)"
        )
        if "best_accuracy" in m:
            print(
                f"  at the best-F1 threshold {m['best_threshold']:.4g} (the paper's evaluation, "
                f"App. D.2.1): accuracy {m['best_accuracy']:.4f}, F1 {m['best_f1']:.3f}; "
                f"ROC AUC {m['roc_auc']:.3f}"
            )
    if s.get("heldout_log_likelihood"):
        ll = s["heldout_log_likelihood"]
        print(
            "held-out log-likelihood (nats per transition): "
            + ", ".join(f"{k} {v:.3f}" for k, v in ll.items())
        )
    if s.get("edge_confidence") is not None and s["graph"] is not None:
        conf = np.array(s["edge_confidence"])
        g = np.array(s["graph"], dtype=bool)
        cols = [*names, "action"]
        unsure = [
            f"{cols[i]} -> {names[j]} ({conf[j, i]:.2f})"
            for j in range(len(names))
            for i in range(len(cols))
            if i != j and 0.05 < conf[j, i] < 0.95
        ]
        print(
            f"edge confidence (bootstrap of held-out blocks): {int(g.sum() - len(names))} "
            f"edges besides the diagonal; undecided by the held-out data: "
            f"{', '.join(unsure) if unsure else 'none'}"
        )
    if config.out:
        print(
            f"results: {config.out}/result.json, {config.out}/graph.png, TensorBoard logs in "
            f"{config.out}/tb"
        )
    return 0
