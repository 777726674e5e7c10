"""``cdl reproduce``: the grid, skipping finished runs, and the report on a small fake grid."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cdl.eval.metrics import score_metrics
from cdl.reproduce import Budget, build_report, grid_jobs, reproduce
from cdl.train import TrainConfig


def _fake_run(root: Path, graph: str, method: str, seed: int, rng: np.random.Generator) -> None:
    """A result.json as ``evaluate`` writes it, with hand-chosen numbers."""
    d = 3
    truth = np.eye(d, d + 1, dtype=bool)
    truth[1, 0] = truth[0, d] = True
    run = root / "runs" / graph / method / f"seed{seed}"
    run.mkdir(parents=True)
    result = {
        "method": method,
        "seed": seed,
        "threshold": 0.5 if method == "reg" else None,
        "variables": ["a", "b", "c"],
        "ground_truth": truth.tolist(),
        "scores": None,
    }
    evaluation = {"method": method, "num_parameters": {"reg": 120, "mlp": 50}[method]}
    if method == "reg":
        scores = np.where(truth, 0.9, 0.1) + rng.uniform(-0.05, 0.05, truth.shape)
        scores[2, 0] = 0.7  # one false positive at threshold 0.5
        result["scores"] = scores.tolist()
        evaluation["graph"] = score_metrics(scores, truth, 0.5)
    ood_id = 0.9 + 0.01 * seed
    ood = ood_id if method == "reg" else 0.3
    evaluation["prediction"] = {
        "metric": "accuracy",
        "num_starts": 100,
        "horizon": 2,
        "protocol": {"figure_sigma": 1000.0},
        "id": {"accuracy": [ood_id, ood_id - 0.1], "log_likelihood": [-1.0, -2.0]},
        "ood": {
            "1": {"accuracy": [ood_id, ood_id - 0.1], "log_likelihood": [-1.0, -2.0]},
            "1000": {"accuracy": [ood, ood], "log_likelihood": [-5.0, -5.0]},
        },
    }
    result["evaluation"] = evaluation
    (run / "result.json").write_text(json.dumps(result))
    with open(run / "curves.jsonl", "w") as fh:
        for step in (10, 20):
            rec = {"step": step, "eval_log_prob": -3.0 + step / 10}
            if method == "reg":
                rec["f1"] = step / 20
            fh.write(json.dumps(rec) + "\n")


def test_report_on_a_fake_grid(tmp_path) -> None:
    rng = np.random.default_rng(0)
    for seed in (0, 1):
        for method in ("reg", "mlp"):
            _fake_run(tmp_path, "collider", method, seed, rng)
    # Left by an earlier, larger invocation in the same folder: a third seed and another method.
    # Neither is part of this grid, so neither may enter its means or its run count.
    _fake_run(tmp_path, "collider", "mlp", 2, rng)
    shutil.copytree(tmp_path / "runs/collider/mlp", tmp_path / "runs/collider/modular")
    budget = Budget(steps=20, num_transitions=100, seeds=2, num_starts=100, horizon=2)
    path = build_report(tmp_path, "chemical", budget, methods=("reg", "mlp"), graphs=("collider",))
    text = path.read_text()
    # Table 1: Reg's accuracy at the best-F1 threshold is 100% (the scores separate the truth),
    # 8 of 9 at 0.5 (one false positive among the 9 off-diagonal entries); the paper's 99.4.
    assert "| Chemical (collider) | 100.0 ± 0.0 (88.9 ± 0.0) | 99.4 ± 0.4 |" in text
    assert "| F1 | Reg | 1.000 ± 0.000 / 0.937 ± 0.046 |" in text
    # Fig. 6 table: ID and OOD means over the two seeds.
    assert "| Reg | 0.905 ± 0.005 | 0.905 ± 0.005 | n/a | n/a |" in text
    assert "| Monolithic | 0.905 ± 0.005 | 0.300 ± 0.000 | n/a | n/a |" in text
    assert "| Monolithic | OOD sigma=1000 | 0.300 | 0.300 |" in text
    assert "| Reg | 120 |" in text and "| Monolithic | 50 |" in text
    assert "Evaluated runs: 4 of 4." in text
    assert "| Modular |" not in text
    assert "the ground truth has every edge" not in text
    # The partition: the false positive a -> c makes c controllable, in both seeds.
    assert "| Chemical (collider) | Reg | C: 2 R: 0 I: 1 | 66.7 ± 0.0 % | c as C (2) |" in text
    assert "objects.png" not in text  # one variable per object: no object-level figure
    for name in (
        "graph-collider-reg.png",
        "prediction-collider.png",
        "kstep-collider.png",
        "curves-collider.png",
    ):
        assert (tmp_path / "figures" / name).stat().st_size > 1000
        assert f"figures/{name}" in text


def test_report_draws_the_graph_between_objects(tmp_path) -> None:
    """Variables named ``obj_x, obj_y, other`` form two objects: the report adds their graph."""
    _fake_run(tmp_path, "collider", "reg", 0, np.random.default_rng(0))
    path = tmp_path / "runs/collider/reg/seed0/result.json"
    result = json.loads(path.read_text())
    result["variables"] = ["obj_x", "obj_y", "other"]
    path.write_text(json.dumps(result))
    budget = Budget(steps=20, num_transitions=100, seeds=1, num_starts=100, horizon=2)
    text = build_report(tmp_path, "chemical", budget, methods=("reg",), graphs=("collider",))
    text = text.read_text()
    assert "| Reg | C: 2 R: 0 I: 1 | 66.7 ± 0.0 % | other as C (1) |" in text
    figure = tmp_path / "figures" / "graph-collider-reg-objects.png"
    assert figure.stat().st_size > 1000 and f"figures/{figure.name}" in text


def test_report_flags_a_dense_truth(tmp_path) -> None:
    """With every edge true, best-F1 accuracy is 100% for any scores; the report says so."""
    _fake_run(tmp_path, "collider", "reg", 0, np.random.default_rng(0))
    path = tmp_path / "runs/collider/reg/seed0/result.json"
    result = json.loads(path.read_text())
    truth = np.ones((3, 4), dtype=bool)
    scores = np.asarray(result["scores"])
    result["ground_truth"] = truth.tolist()
    result["evaluation"]["graph"] = score_metrics(scores, truth, 0.5)
    path.write_text(json.dumps(result))
    budget = Budget(steps=20, num_transitions=100, seeds=1, num_starts=100, horizon=2)
    text = build_report(tmp_path, "chemical", budget, methods=("reg",), graphs=("collider",))
    text = text.read_text()
    assert "| Chemical (collider) | 100.0 ± 0.0 (" in text
    assert "Chemical (collider): the ground truth has every edge" in text


def test_report_marks_missing_runs(tmp_path) -> None:
    _fake_run(tmp_path, "collider", "mlp", 0, np.random.default_rng(0))
    budget = Budget(steps=20, num_transitions=100, seeds=1)
    text = build_report(tmp_path, "chemical", budget, methods=("reg", "mlp")).read_text()
    assert "Evaluated runs: 1 of 6." in text and "Missing runs" in text
    assert "Table 1" not in text  # no graph method ran


def test_grid_jobs_follow_the_paper_grid(tmp_path) -> None:
    budget = Budget.for_env("chemical", "paper")
    assert (budget.steps, budget.num_transitions, budget.seeds) == (500_000, 100_000, 3)
    jobs = grid_jobs("chemical", tmp_path, budget)
    assert len(jobs) == 3 * 5 * 3
    assert {(j.graph, j.method, j.seed) for j in jobs} == {
        (g, m, s)
        for g in ("collider", "chain", "full")
        for m in ("cdl", "reg", "modular", "gnn", "mlp")
        for s in range(3)
    }
    reg = next(j for j in jobs if j.method == "reg")
    assert reg.train["model"]["penalty_start"] == 100_000
    # Every method of one (graph, seed) trains on the same dataset.
    by_cell = {}
    for j in jobs:
        by_cell.setdefault((j.graph, j.seed), set()).add(j.data_dir)
    assert all(len(dirs) == 1 for dirs in by_cell.values())
    quick = Budget.for_env("chemical", "quick", steps=1000)
    assert quick.steps == 1000 and quick.seeds == 1
    quick_reg = next(j for j in grid_jobs("chemical", tmp_path, quick) if j.method == "reg")
    assert quick_reg.train["model"]["penalty_start"] == 200  # 20% of training, as in the paper
    # --quick: every method gets the same short-run training settings; only CDL its CMI EMA.
    quick_jobs = {j.method: j for j in grid_jobs("chemical", tmp_path, quick) if j.seed == 0}
    for job in quick_jobs.values():
        assert job.train["batch_size"] == 128 and job.train["lr_schedule"] == "cosine"
        TrainConfig.from_dict(job.train).validate()
    assert quick_jobs["cdl"].train["model"] == {"ema_discount": 0.95}
    assert "ema_discount" not in quick_jobs["mlp"].train["model"]
    paper_jobs = grid_jobs("chemical", tmp_path, Budget.for_env("chemical", "paper"))
    assert all(TrainConfig.from_dict(j.train).batch_size == 32 for j in paper_jobs)
    assert {TrainConfig.from_dict(j.train).steps for j in paper_jobs} == {500_000}
    # The default (standard) budget: the whole grid, 3 seeds, the paper's data and start states,
    # the short-run settings and the small GNN.
    standard = Budget.for_env("chemical")
    assert (standard.name, standard.seeds, standard.num_transitions) == ("standard", 3, 100_000)
    assert standard.num_starts == 5000 and standard.gnn["node_dim"] == 32
    standard_jobs = grid_jobs("chemical", tmp_path, standard)
    assert len(standard_jobs) == 45
    assert all(TrainConfig.from_dict(j.train).batch_size == 128 for j in standard_jobs)
    assert len(grid_jobs("physical", tmp_path, Budget.for_env("physical"))) == 5 * 3
    with pytest.raises(ValueError, match="budget must be one of"):
        Budget.for_env("chemical", "huge")
    with pytest.raises(ValueError, match="unknown methods"):
        grid_jobs("chemical", tmp_path, budget, methods=("cdl", "nope"))


def test_tiny_grid_runs_skips_finished_and_reports(tmp_path, capsys) -> None:
    budget = Budget(steps=30, num_transitions=600, seeds=1, num_starts=50, horizon=2, num_objects=2)
    kwargs = {"methods": ("reg", "mlp"), "graphs": ("chain",), "serial": True}
    path = reproduce("chemical", tmp_path, budget, **kwargs)
    out = capsys.readouterr().out
    assert "2 runs in the grid, 0 already finished" in out
    text = path.read_text()
    assert "Evaluated runs: 2 of 2." in text and "Wall time of this invocation:" in text
    result = json.loads((tmp_path / "runs/chain/reg/seed0/result.json").read_text())
    assert result["steps"] == 30 and result["evaluation"]["prediction"]["horizon"] == 2
    assert "| budget | custom | paper |" in text
    seconds = [
        json.loads((tmp_path / f"runs/chain/{m}/seed0/result.json").read_text())["wall_time_s"]
        for m in ("reg", "mlp")
    ]
    assert f"Training time of the evaluated runs, summed: {sum(seconds) / 3600:.2f} h." in text
    lines = (tmp_path / "runs/chain/reg/seed0/curves.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == list(range(1, 31))
    # Both methods trained on the one dataset of (chain, seed 0).
    configs = [
        json.loads((tmp_path / f"runs/chain/{m}/seed0/train_config.json").read_text())
        for m in ("reg", "mlp")
    ]
    assert configs[0]["data"] == configs[1]["data"] == str(tmp_path / "data" / "chain-seed0")
    # A second invocation finds everything finished and only rebuilds the report.
    before = (tmp_path / "runs/chain/reg/seed0/result.json").stat().st_mtime_ns
    reproduce("chemical", tmp_path, budget, **kwargs)
    assert "2 runs in the grid, 2 already finished" in capsys.readouterr().out
    assert (tmp_path / "runs/chain/reg/seed0/result.json").stat().st_mtime_ns == before
    assert "Wall time of this invocation:" not in path.read_text()  # nothing ran
    with pytest.raises(ValueError, match="grid with other settings"):
        reproduce("chemical", tmp_path, Budget(steps=31, num_transitions=600, seeds=1), **kwargs)
    # More seeds grow the grid: the finished seed's runs stay, the new seed's are added.
    grown = dataclasses.replace(budget, seeds=2)
    path = reproduce("chemical", tmp_path, grown, **kwargs)
    assert "4 runs in the grid, 2 already finished" in capsys.readouterr().out
    assert (tmp_path / "runs/chain/reg/seed0/result.json").stat().st_mtime_ns == before
    assert "Evaluated runs: 4 of 4." in path.read_text()
    assert json.loads((tmp_path / "grid.json").read_text())["budget"]["seeds"] == 2


def test_tiny_grid_on_a_local_ray_instance(tmp_path, capsys) -> None:
    pytest.importorskip("ray")
    budget = Budget(steps=10, num_transitions=300, seeds=1, num_starts=20, horizon=2, num_objects=2)
    path = reproduce(
        "chemical", tmp_path, budget, methods=("mlp",), graphs=("collider",), num_cpus=1
    )
    assert "[1/1] collider/mlp/seed0 done" in capsys.readouterr().out
    assert "Evaluated runs: 1 of 1." in path.read_text()


def test_grid_jobs_run_with_one_rust_thread() -> None:
    """Each grid job gets one CPU from Ray, and one thread for the Rust engines."""
    ray = pytest.importorskip("ray")
    from cdl._jobs import RAY_JOB_OPTIONS

    def threads() -> str | None:
        import os

        return os.environ.get("RAYON_NUM_THREADS")

    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        assert ray.get(ray.remote(**RAY_JOB_OPTIONS)(threads).remote()) == "1"
    finally:
        ray.shutdown()


def test_a_failing_run_does_not_stop_the_others(tmp_path, monkeypatch, capsys) -> None:
    import cdl.reproduce as rep

    real = rep.run_job

    def flaky(job):
        if job.method == "reg":
            raise RuntimeError("boom")
        return real(job)

    monkeypatch.setattr(rep, "run_job", flaky)
    budget = Budget(steps=5, num_transitions=300, seeds=1, num_starts=20, horizon=2, num_objects=2)
    with pytest.raises(
        RuntimeError, match=r"(?s)1 run\(s\) failed.*collider/reg/seed0: RuntimeError: boom"
    ):
        reproduce(
            "chemical", tmp_path, budget, methods=("reg", "mlp"), graphs=("collider",), serial=True
        )
    assert "collider/reg/seed0 FAILED" in capsys.readouterr().out
    text = (tmp_path / "report.md").read_text()
    assert "Evaluated runs: 1 of 2." in text


def test_missing_ray_is_found_before_any_data_is_collected(tmp_path, monkeypatch) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a)
    )
    budget = Budget(steps=10, num_transitions=300, seeds=1, num_starts=20, horizon=2, num_objects=2)
    with pytest.raises(RuntimeError, match="install the ray extra"):
        reproduce("chemical", tmp_path, budget, methods=("mlp",), graphs=("collider",))
    assert not (tmp_path / "data").exists()
