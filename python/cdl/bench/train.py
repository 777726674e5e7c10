"""``cdl bench train [--env chemical|manipulation|tabletop]``: training updates per second.

On chemical collider (the default): CDL fused and autograd, against the authors' release
(:mod:`cdl.bench.reference`) and the autograd row of the same run. On manipulation (and on
tabletop, the rapier scene with the same variables): CDL, Reg, Modular and the Monolithic model
at the manipulation family's sizes on the autograd path (:func:`bench_manipulation_updates`),
with chemical's fused-vs-autograd ratio measured in the same run as a reference."""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any, Literal

import torch

from cdl.bench.reference import MACHINE, RELEASE_UPDATES_PER_S
from cdl.bench.timing import rate
from cdl.data import SegmentSampler, collect, make_env
from cdl.models import DynamicsModel
from cdl.models.cdl import CDL

__all__ = ["ENVS", "bench_manipulation_updates", "bench_updates", "run"]

ENVS = ("chemical", "manipulation", "tabletop")
_MANIPULATION_SIZED = ENVS[1:]
"""The targets timed at the manipulation family's sizes (:func:`bench_manipulation_updates`)."""
"""``cdl bench train --env`` values."""


_BenchMode = Literal["update", "torch_adam", "pass_only"]


def _updates_per_second(
    model: DynamicsModel,
    opt: torch.optim.Optimizer,
    train_s: SegmentSampler,
    held_s: SegmentSampler,
    batch: int,
    count: int,
    eval_every: int = 10,
    eval_batch: int = 32,
    mode: _BenchMode = "update",
) -> tuple[float, float]:
    """Updates per wall-clock second and per CPU-second (all threads of the process). ``mode``
    ``"update"`` is :meth:`model.update`; ``"torch_adam"`` takes torch's own ``opt.step()``
    instead of its step; ``"pass_only"`` runs the fused pass alone, its gradients returned and
    no step taken (what the Adam step adds to an update, not a training update)."""

    def update(step: int) -> None:
        obs, actions = train_s.sample(batch)
        if mode == "torch_adam":
            opt.zero_grad(set_to_none=True)
            model.loss_backward(obs, actions, step)
            opt.step()
        elif mode == "pass_only":
            assert isinstance(model, CDL)
            model._fused_gradients(obs, actions, step)
        else:
            model.update(obs, actions, step, opt)
        if step % eval_every == 0:
            model.on_eval(*held_s.sample_transitions(eval_batch), step)

    for step in range(5):
        update(step)

    def run() -> None:
        for step in range(count):
            update(step)

    return rate(count, run)


def bench_updates(updates: int = 200, num_objects: int = 10) -> list[dict[str, Any]]:
    """Training updates per second of CDL on chemical collider (``cdl bench train``).

    Each timed update is one segment batch, one Adam step and, every 10th update, the CMI
    evaluation on 32 held-out transitions, as in training (every 5th on 128 for ``--fast``).
    Returns one row per setting. The first row runs the paper's setting with glibc's default
    allocator settings, before :func:`cdl._alloc.keep_freed_memory` is applied for the rest
    (as training applies it), where this process has not applied it already.
    """
    from cdl import _alloc

    torch.set_num_threads(1)
    env = make_env("chemical", 16, 0, num_objects=num_objects, graph="collider")
    data = collect(env, 5000, seed=0)
    train_data, heldout = data.split(0.1)
    paper = "paper: linear extractors, d_f 64, q [64, 32]"
    autograd = "paper sizes, torch autograd (no fused step)"
    torch_adam = "paper sizes, fused step, torch's Adam (1 thread)"
    pass_only = "paper sizes, fused pass only (no Adam step)"
    # (name, model overrides, batch, H, CMI every, CMI batch)
    settings: list[tuple[str, dict[str, Any], int, int, int, int]] = [
        (autograd, {}, 32, 3, 10, 32),
        (paper, {}, 32, 3, 10, 32),
        (torch_adam, {}, 32, 3, 10, 32),
        (pass_only, {}, 32, 3, 10, 32),
        ("paper sizes, release batch 64, H 2", {}, 64, 2, 10, 32),
        ("paper sizes, --fast (CMI on 128 every 5)", {}, 128, 3, 5, 128),
        ("release: [64, 64] extractors", {"extractor_hidden": (64, 64)}, 64, 2, 10, 32),
    ]
    untuned = "paper sizes, autograd, glibc's default malloc"
    if not _alloc.keep_freed_memory_called():
        settings.insert(0, (untuned, {}, 32, 3, 10, 32))
    rows = []
    for name, overrides, batch, horizon, eval_every, eval_batch in settings:
        if name != untuned:
            _alloc.keep_freed_memory()
        torch.manual_seed(0)
        config = dataclasses.replace(CDL.Config.for_env("chemical", "collider"), **overrides)
        model = CDL(env.variables, config)
        model.use_fused_step = name not in (untuned, autograd)
        opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)
        train_s = SegmentSampler(train_data, horizon, seed=1)
        held_s = SegmentSampler(heldout, 1, seed=2)

        slow = overrides or not model.use_fused_step
        count = updates if not slow else max(20, updates // 5)
        modes: dict[str, _BenchMode] = {torch_adam: "torch_adam", pass_only: "pass_only"}
        mode = modes.get(name, "update")
        per_s, per_cpu_s = _updates_per_second(
            model, opt, train_s, held_s, batch, count, eval_every, eval_batch, mode
        )
        rows.append(
            {
                "setting": name,
                "autograd_baseline": name == autograd,
                "batch": batch,
                "horizon": horizon,
                "updates_per_s": per_s,
                "samples_per_s": per_s * batch,
                "vs_release": per_s / RELEASE_UPDATES_PER_S,
                "updates_per_cpu_s": per_cpu_s,
            }
        )
    return rows


MANIPULATION_METHODS = ("cdl", "reg", "modular", "mlp")
"""The methods :func:`bench_manipulation_updates` times (GNN is left out: at its manipulation
sizes, 256-wide nodes and edges over 24 nodes, one update costs about ten of CDL's)."""


def _fused_blockers(model: CDL) -> list[str]:
    """What keeps ``model`` off the fused Rust pass (the conditions of
    :attr:`CDL.fused_step_available`); empty where it is available."""
    blockers = []
    if not model.features.linear:
        blockers.append("non-linear extractors")
    if not model.spec.action.is_discrete:
        blockers.append(f"a continuous {model.spec.action.n}-d action")
    if model.config.residual and model.heads.any_continuous:
        blockers.append("residual continuous heads")
    if model.config.std_relative and model.heads.any_continuous:
        blockers.append("relative-std continuous heads")
    if not blockers and not model.fused_step_available:
        blockers.append("parameters not float32 on the CPU")
    return blockers


def bench_manipulation_updates(
    updates: int = 200, env_name: str = "manipulation", transitions: int = 5000
) -> dict[str, Any]:
    """Training updates per second at the manipulation family's sizes (``cdl bench train --env
    manipulation``; ``env_name`` ``"tabletop"`` labels the same measurement with that family's
    defaults, which are manipulation's).

    The data are ``transitions`` transitions of the rapier table-top
    (:class:`cdl.envs.TableTopEnv`, the paper's Uniform skill policy), whose variables and
    action are the robosuite scene's (checked: ``spec_matches``), so no robosuite is needed and
    collection takes a second. Each of CDL, Reg, Modular and the Monolithic model
    (:data:`MANIPULATION_METHODS`, :meth:`ModelConfig.for_env` of ``env_name``) is fitted to the
    data's normalisation and timed over ``updates`` updates of batch 32, H = 3, with the CMI
    evaluation (CDL) on 32 held-out transitions every 10th, one torch thread. CDL takes the
    fused Rust pass where :attr:`CDL.fused_step_available` (then it has a fused row beside the
    autograd row); otherwise ``fused_blockers`` says why not. Two reference rows time CDL on
    chemical collider10 at the paper's sizes, autograd and fused, in the same process.

    Returns ``{"rows", "spec_matches", "fused_blockers", "transitions"}``; each row has
    ``setting``, ``group`` (``"target"`` or ``"reference"``: chemical), ``baseline`` (the row of its
    group the ratios are against), ``method``, ``path`` (``"autograd"`` or ``"fused"``),
    ``params``, ``batch``, ``horizon``, ``updates_per_s``, ``samples_per_s`` and
    ``updates_per_cpu_s``.
    """
    from cdl import _alloc
    from cdl.envs import get_family
    from cdl.envs.manipulation.layout import variables as scene_variables
    from cdl.models import METHODS
    from cdl.models.predictor import num_parameters
    from cdl.reproduce import METHOD_LABELS

    if env_name not in _MANIPULATION_SIZED:
        raise ValueError(
            f"env_name must be one of {', '.join(_MANIPULATION_SIZED)}, got {env_name!r}"
        )
    torch.set_num_threads(1)
    _alloc.keep_freed_memory()
    env = make_env("tabletop", 16, 0)
    spec = env.variables
    data = collect(env, transitions, policy=get_family("tabletop").default_policy, seed=0)
    train_data, heldout = data.split(0.1)
    batch, horizon = 32, 3

    def timed(model: DynamicsModel, dataset: Any, count: int) -> tuple[float, float]:
        opt = torch.optim.Adam(model.parameters(), lr=3e-4, fused=True)
        train_s = SegmentSampler(dataset[0], horizon, seed=1)
        held_s = SegmentSampler(dataset[1], 1, seed=2)
        return _updates_per_second(model, opt, train_s, held_s, batch, count)

    rows: list[dict[str, Any]] = []

    def add(setting: str, group: str, baseline: str, model: DynamicsModel, path: str) -> None:
        per_s, per_cpu_s = timed(model, split, updates)
        rows.append(
            {
                "setting": setting,
                "group": group,
                "baseline": baseline,
                "method": model.name,
                "path": path,
                "params": num_parameters(model),
                "batch": batch,
                "horizon": horizon,
                "updates_per_s": per_s,
                "samples_per_s": per_s * batch,
                "updates_per_cpu_s": per_cpu_s,
            }
        )

    split = (train_data, heldout)
    blockers: list[str] = []
    cdl_autograd = f"{env_name}: CDL, autograd"
    for name in MANIPULATION_METHODS:
        cls = METHODS[name]
        paths = ["autograd"]
        if name == "cdl":
            probe = CDL(spec, CDL.Config.for_env(env_name))
            blockers = _fused_blockers(probe)
            if probe.fused_step_available:
                paths.append("fused")
        for path in paths:
            torch.manual_seed(0)
            model = cls(spec, cls.Config.for_env(env_name))
            model.fit_normalization(train_data.obs, train_data.next_obs)
            if isinstance(model, CDL):
                model.use_fused_step = path == "fused"
            setting = f"{env_name}: {METHOD_LABELS[name]}, {path}"
            add(setting, "target", cdl_autograd, model, path)

    chem_env = make_env("chemical", 16, 0, num_objects=10, graph="collider")
    chem_train, chem_held = collect(chem_env, 5000, seed=0).split(0.1)
    split = (chem_train, chem_held)
    chem_autograd = "chemical collider10: CDL, autograd"
    for path in ("autograd", "fused"):
        torch.manual_seed(0)
        model = CDL(chem_env.variables, CDL.Config.for_env("chemical", "collider"))
        model.use_fused_step = path == "fused"
        add(f"chemical collider10: CDL, {path}", "reference", chem_autograd, model, path)
    return {
        "rows": rows,
        "spec_matches": spec == scene_variables(),
        "fused_blockers": blockers,
        "transitions": transitions,
    }


def _run_manipulation(args: argparse.Namespace, env_name: str) -> None:
    """Print :func:`bench_manipulation_updates` with its ratios."""
    load = os.getloadavg()[0]
    updates = args.steps or 200
    print(
        f"Training updates/s at the {env_name} family's sizes (batch 32, H 3, one torch thread, "
        f"{updates} updates per row; load {load:.2f})"
    )
    result = bench_manipulation_updates(updates, env_name)
    print(
        f"data: {result['transitions']:,} transitions of the rapier table-top "
        "(cdl.envs.TableTopEnv, Uniform skill policy); its 23 variables and 4-d continuous "
        "action are the robosuite scene's: "
        f"{'yes' if result['spec_matches'] else 'NO (the rows below are not the scene)'}"
    )
    if result["fused_blockers"]:
        print(
            "fused Rust pass: not available for CDL here (CDL.fused_step_available is False: "
            f"{', '.join(result['fused_blockers'])}); every {env_name} row is torch autograd"
        )
    rows = result["rows"]
    rates = {row["setting"]: row["updates_per_s"] for row in rows}
    width = max(len("setting"), *(len(row["setting"]) for row in rows))
    print(
        f"{'setting':<{width}} {'params':>9} {'upd/s':>8} {'samples/s':>10} {'vs base':>8} "
        f"{'upd/CPU-s':>10}"
    )
    for row in rows:
        print(
            f"{row['setting']:<{width}} {row['params']:>9,} {row['updates_per_s']:>8.1f} "
            f"{row['samples_per_s']:>10.0f} {row['updates_per_s'] / rates[row['baseline']]:>7.2f}x "
            f"{row['updates_per_cpu_s']:>10.1f}"
        )
    print(
        f"vs base: {env_name} rows against its CDL autograd row, chemical rows against the "
        "chemical autograd row (both of this process)"
    )
    chem = {row["path"]: row["updates_per_s"] for row in rows if row["group"] == "reference"}
    print(
        f"reference: on chemical (discrete action, no residual heads) the fused pass runs "
        f"{chem['fused'] / chem['autograd']:.2f}x the autograd path in this run"
    )


def run(args: argparse.Namespace) -> None:
    """``cdl bench train [--env ENV]``: print :func:`bench_updates` (chemical, the default) or
    :func:`bench_manipulation_updates` with their ratios."""
    env_name = getattr(args, "env", None) or "chemical"
    if env_name not in ENVS:
        raise SystemExit(f"--env must be one of {', '.join(ENVS)}, got {env_name!r}")
    if getattr(args, "rest", None):
        raise SystemExit(
            f"cdl bench train takes no positional arguments (the env is --env NAME), got "
            f"{' '.join(args.rest)!r}"
        )
    if args.steps is not None and args.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {args.steps}")
    if env_name in _MANIPULATION_SIZED:
        _run_manipulation(args, env_name)
        return
    load = os.getloadavg()[0]
    print(f"CDL training updates/s on chemical collider10 (--steps updates; load {load:.2f})")
    rows = bench_updates(args.steps or 200)
    width = max(len("setting"), *(len(row["setting"]) for row in rows))
    autograd = next(r["updates_per_s"] for r in rows if r["autograd_baseline"])
    print(
        f"{'setting':<{width}} {'batch':>5} {'H':>2} {'upd/s':>8} {'samples/s':>10} {'vs 3.1':>8} "
        f"{'vs autograd':>11} {'upd/CPU-s':>10}"
    )
    for row in rows:
        same_sizes = row["batch"] == 32 and row["horizon"] == 3
        ratio = f"{row['updates_per_s'] / autograd:>10.2f}x" if same_sizes else f"{'-':>11}"
        print(
            f"{row['setting']:<{width}} {row['batch']:>5} {row['horizon']:>2} "
            f"{row['updates_per_s']:>8.1f} {row['samples_per_s']:>10.0f} "
            f"{row['vs_release']:>7.1f}x {ratio} {row['updates_per_cpu_s']:>10.1f}"
        )
    print(
        f"release baseline: {RELEASE_UPDATES_PER_S} updates/s (batch 64, [64, 64] extractors; "
        f"measured on {MACHINE})"
    )
    print("vs autograd: against the paper-size autograd row of this process (same batch and H)")
    print("fused pass only: gradients returned, no Adam step (not a training update: its gap to")
    print("the paper row is what the Adam step costs)")
