"""Graph metrics against hand-computed cases and scikit-learn; prediction evaluation; figures."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import accuracy_score, f1_score, precision_score, recall_score, roc_auc_score

from cdl.eval.metrics import graph_metrics, off_diagonal_mask, score_metrics

# ---------------------------------------------------------------------------------------------
# Graph metrics


def _truth_3() -> np.ndarray:
    """d = 3: s0 -> s1, s1 -> s2, action -> s0 and s1 (plus the diagonal)."""
    t = np.zeros((3, 4), dtype=bool)
    t[np.arange(3), np.arange(3)] = True
    t[1, 0] = t[2, 1] = True
    t[0, 3] = t[1, 3] = True
    return t


def test_off_diagonal_mask_counts() -> None:
    m = off_diagonal_mask(4)
    assert m.shape == (4, 5)
    assert m.sum() == 4 * 4
    assert not m[np.arange(4), np.arange(4)].any()
    assert m[:, 4].all()


def test_graph_metrics_hand_computed() -> None:
    truth = _truth_3()
    pred = truth.copy()
    pred[2, 1] = False  # one false negative
    pred[0, 2] = True  # one false positive
    pred[2, 2] = False  # the diagonal is ignored
    m = graph_metrics(pred, truth)
    # 9 off-diagonal entries: 4 true edges (tp 3, fn 1), 5 non-edges (fp 1, tn 4).
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (3, 1, 1, 4)
    assert m["accuracy"] == pytest.approx(7 / 9)
    assert m["precision"] == pytest.approx(3 / 4)
    assert m["recall"] == pytest.approx(3 / 4)
    assert m["f1"] == pytest.approx(3 / 4)
    full = graph_metrics(pred, truth, include_diagonal=True)
    assert (full["tp"], full["fn"]) == (5, 2)
    assert full["accuracy"] == pytest.approx(9 / 12)


def test_graph_metrics_perfect_and_empty() -> None:
    truth = _truth_3()
    assert graph_metrics(truth, truth)["f1"] == 1.0
    assert graph_metrics(truth, truth)["accuracy"] == 1.0
    empty = np.zeros_like(truth)
    m = graph_metrics(empty, truth)
    assert m["precision"] == 1.0 and m["recall"] == 0.0 and m["f1"] == 0.0
    diag_only = np.eye(3, 4, dtype=bool)
    m = graph_metrics(diag_only, diag_only)
    assert m["recall"] == 1.0 and m["accuracy"] == 1.0


def test_graph_metrics_match_sklearn() -> None:
    rng = np.random.default_rng(0)
    for d in (2, 5, 9):
        for _ in range(5):
            truth = rng.random((d, d + 1)) < 0.3
            pred = rng.random((d, d + 1)) < 0.4
            mask = off_diagonal_mask(d)
            m = graph_metrics(pred, truth)
            yt, yp = truth[mask], pred[mask]
            assert m["accuracy"] == pytest.approx(accuracy_score(yt, yp))
            assert m["precision"] == pytest.approx(precision_score(yt, yp, zero_division=1.0))
            assert m["recall"] == pytest.approx(recall_score(yt, yp, zero_division=1.0))
            assert m["f1"] == pytest.approx(f1_score(yt, yp, zero_division=0.0))


def test_score_metrics_roc_auc_and_best_threshold() -> None:
    rng = np.random.default_rng(1)
    d = 6
    truth = rng.random((d, d + 1)) < 0.3
    truth[0, 1] = True
    truth[0, 2] = False
    scores = rng.random((d, d + 1))
    mask = off_diagonal_mask(d)
    m = score_metrics(scores, truth, 0.5)
    assert m["roc_auc"] == pytest.approx(roc_auc_score(truth[mask], scores[mask]))
    at_half = graph_metrics(scores >= 0.5, truth)
    for key in ("accuracy", "precision", "recall", "f1"):
        assert m[key] == pytest.approx(at_half[key])
    # Brute force over every threshold the scores allow.
    best = max(graph_metrics(scores >= t, truth)["f1"] for t in np.unique(scores[mask]))
    assert m["best_f1"] == pytest.approx(best)
    assert m["best_f1"] >= m["f1"]
    again = graph_metrics(scores >= m["best_threshold"], truth)
    assert again["f1"] == pytest.approx(m["best_f1"])
    assert again["accuracy"] == pytest.approx(m["best_accuracy"])


def test_score_metrics_separable_scores_are_perfect() -> None:
    truth = _truth_3()
    scores = np.where(truth, 0.3, 0.01)
    scores[0, 1] = 0.02  # a non-edge just above the other non-edges
    m = score_metrics(scores, truth, threshold=0.5)
    assert m["roc_auc"] == 1.0
    assert m["best_f1"] == 1.0 and m["best_accuracy"] == 1.0
    assert m["best_threshold"] == pytest.approx(0.3)
    assert m["recall"] == 0.0  # nothing reaches 0.5


def test_score_metrics_one_class_auc_is_nan() -> None:
    truth = np.eye(3, 4, dtype=bool)
    m = score_metrics(np.random.default_rng(0).random((3, 4)), truth, 0.5)
    assert np.isnan(m["roc_auc"])


@pytest.mark.parametrize(
    ("pred", "truth", "error", "match"),
    [
        (np.zeros((3, 4), bool), np.zeros((3, 3), bool), ValueError, "truth must have shape"),
        (np.zeros((2, 3), bool), np.zeros((3, 4), bool), ValueError, "pred has shape"),
        (np.zeros((3, 4)), np.zeros((3, 4), bool), TypeError, "pred must be a boolean"),
        (np.zeros((3, 4), bool), np.zeros((3, 4)), TypeError, "truth must be a boolean"),
    ],
)
def test_graph_metrics_bad_input(pred, truth, error, match) -> None:
    with pytest.raises(error, match=match):
        graph_metrics(pred, truth)


def test_score_metrics_nan_rejected() -> None:
    s = np.zeros((3, 4))
    s[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        score_metrics(s, _truth_3(), 0.5)


# ---------------------------------------------------------------------------------------------
# Figures


def _red_boxes(ax) -> list[tuple[float, float]]:
    from matplotlib.patches import Rectangle

    return sorted(
        (p.get_x() + 0.5, p.get_y() + 0.5)
        for p in ax.patches
        if isinstance(p, Rectangle) and p.get_edgecolor()[:3] == (1.0, 0.0, 0.0)
    )


def test_graph_heatmap_boxes_wrong_edges_and_caps_colour(tmp_path) -> None:
    from cdl.plots import graph_heatmap, wrong_edges

    truth = _truth_3()
    seed0 = np.where(truth, 0.5, 0.001)
    seed0[2, 2] = 0.0  # diagonal: never boxed
    seed1 = seed0.copy()
    seed1[2, 1] = 0.01  # false negative at row 2, column 1
    seed1[0, 2] = 0.2  # false positive at row 0, column 2
    names = ["a", "b", "c"]
    path = tmp_path / "graph.png"
    fig = graph_heatmap([seed0, seed1], truth, threshold=0.1, names=names, path=path)
    assert path.stat().st_size > 1000
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title().split(" (")[0] for ax in axes] == ["ground truth", "seed 0", "seed 1"]
    assert _red_boxes(axes[0]) == [] and _red_boxes(axes[1]) == []
    # (x, y) = (column, row) of each boxed cell.
    assert _red_boxes(axes[2]) == [(1.0, 2.0), (2.0, 0.0)]
    assert "threshold 0.1, 2 wrong" in axes[2].get_title()
    assert wrong_edges(seed1, truth, 0.1).sum() == 2
    image = axes[1].images[0]
    assert image.get_array().max() == pytest.approx(0.1)  # capped at the threshold
    assert image.get_clim() == (0.0, 0.1)
    assert [t.get_text() for t in axes[1].get_xticklabels()] == [*names, "action"]
    assert [t.get_text() for t in axes[1].get_yticklabels()] == names


def test_graph_heatmap_bad_input() -> None:
    from cdl.plots import graph_heatmap

    with pytest.raises(ValueError, match="shape"):
        graph_heatmap(np.zeros((3, 3)), threshold=0.1)
    with pytest.raises(ValueError, match="names has 2 entries"):
        graph_heatmap(np.zeros((3, 4)), threshold=0.1, names=["a", "b"])
    with pytest.raises(ValueError, match="2 thresholds for 1"):
        graph_heatmap(np.zeros((3, 4)), threshold=[0.1, 0.2])
    with pytest.raises(ValueError, match="truth has shape"):
        graph_heatmap(np.zeros((3, 4)), np.zeros((2, 3), bool), threshold=0.1)


def test_prediction_bars_print_means(tmp_path) -> None:
    from cdl.plots import prediction_bars

    results = {"cdl": {"ID": [0.9, 0.95], "OOD": [0.9, 0.93]}, "mlp": {"ID": [0.9], "OOD": [0.2]}}
    fig = prediction_bars(results, path=tmp_path / "bars.png")
    ax = fig.axes[0]
    texts = sorted(t.get_text() for t in ax.texts)
    assert texts == sorted(["0.925", "0.915", "0.9", "0.2"])
    assert len(ax.patches) == 4
    assert (tmp_path / "bars.png").exists()


def test_score_vs_bound_sorts_edges(tmp_path) -> None:
    from cdl.plots import score_vs_bound

    truth = np.zeros((3, 4), dtype=bool)
    truth[np.arange(3), np.arange(3)] = True
    truth[1, 0] = truth[2, 0] = truth[2, 1] = truth[0, 3] = True
    scores = np.zeros((3, 4))
    bound = np.zeros((3, 4))
    scores[1, 0], bound[1, 0] = 0.05, 0.06  # found
    scores[2, 0], bound[2, 0] = 0.001, 0.03  # missed, not ruled out
    scores[2, 1], bound[2, 1] = 0.002, 0.005  # undetectable
    scores[0, 3], bound[0, 3] = 0.3, 0.25  # found (the action)
    scores[0, 1] = 0.5  # a false edge: not a true edge, not drawn
    fig = score_vs_bound(scores, bound, truth, 0.01, path=tmp_path / "b.png")
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert labels == [
        "found (2)",
        "missed, bound >= threshold (1)",
        "undetectable (bound < threshold) (1)",
    ]
    assert (tmp_path / "b.png").exists()
    with pytest.raises(ValueError, match="shape"):
        score_vs_bound(scores[:, :3], bound, truth, 0.01)
    with pytest.raises(ValueError, match="threshold"):
        score_vs_bound(scores, bound, truth, 0.0)


def test_kstep_and_learning_curves(tmp_path) -> None:
    from cdl.plots import kstep_curves, learning_curves

    curves = {
        "ID": {"cdl": np.full((3, 5), 0.9), "gnn": np.linspace(0.9, 0.8, 5)},
        "sigma=1000": {"cdl": np.full((3, 5), 0.9), "gnn": np.full(5, 0.3)},
    }
    fig = kstep_curves(curves, path=tmp_path / "k.png")
    assert [ax.get_title() for ax in fig.axes] == ["ID", "sigma=1000"]
    assert len(fig.axes[0].lines) == 2
    np.testing.assert_allclose(fig.axes[1].lines[1].get_ydata(), 0.3)
    histories = {
        "cdl": [{"step": [0, 10, 20], "f1": [0.1, 0.5, 1.0], "eval_log_prob": [-3, -2, -1]}],
        "mlp": [{"step": [0, 10, 20], "eval_log_prob": [-3, -2.5, -2]}],
    }
    fig = learning_curves(histories, path=tmp_path / "lc.png")
    assert len(fig.axes[0].lines) == 1  # mlp has no graph F1
    assert len(fig.axes[1].lines) == 2
    assert (tmp_path / "lc.png").exists()


# ---------------------------------------------------------------------------------------------
# k-step prediction, ID and OOD


def _toy_spec():
    from cdl.spec import ActionSpec, Variable, VariableSpec

    return VariableSpec(
        [Variable("c0", "categorical", 3), Variable("x0", "continuous")],
        ActionSpec("discrete", 3),
    )


def _toy_model(position_sensitive: bool):
    """A hand-made model of the toy dynamics ``c' = action``, ``x' ~ N(0, 1)``: it predicts the
    color exactly, unless ``position_sensitive`` and ``|x| > 5`` (a spurious dependence)."""
    import torch

    from cdl.models.base import DynamicsModel, ModelConfig

    class Toy(DynamicsModel):
        name = "toy"
        Config = ModelConfig

        def loss(self, obs, actions, step):
            raise NotImplementedError

        def predict(self, obs, action):
            color = action.to(obs.dtype)
            if position_sensitive:
                color = torch.where(obs[:, 1].abs() > 5, (color + 1) % 3, color)
            return torch.stack([color, torch.zeros_like(color)], dim=1)

        def log_prob(self, obs, action, next_obs):
            hit = self.predict(obs, action)[:, 0] == next_obs[:, 0]
            lp_c = torch.where(hit, np.log(0.9), np.log(0.05))
            lp_x = -0.5 * next_obs[:, 1] ** 2 - 0.5 * np.log(2 * np.pi)
            return torch.stack([lp_c, lp_x], dim=1)

    return Toy(_toy_spec(), ModelConfig())


def _toy_data(num_episodes: int = 20, length: int = 10, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = num_episodes * length
    action = rng.integers(0, 3, size=n)
    obs = np.zeros((n, 2), np.float32)
    next_obs = np.zeros((n, 2), np.float32)
    next_obs[:, 0] = action
    next_obs[:, 1] = rng.normal(size=n)
    episode = np.repeat(np.arange(num_episodes), length)
    for t in range(1, n):
        if episode[t] == episode[t - 1]:
            obs[t] = next_obs[t - 1]
    return obs, action, next_obs, episode


def test_sample_segments_stay_in_one_episode() -> None:
    from cdl.eval.prediction import sample_segments

    obs, action, next_obs, episode = _toy_data(num_episodes=4, length=7)
    seg = sample_segments(obs, action, next_obs, episode, num_starts=1000, horizon=5)
    # 3 valid starts per episode of 7 steps; fewer than asked, so all of them.
    assert seg.obs.shape == (12, 2) and seg.actions.shape == (12, 5)
    assert seg.targets.shape == (12, 5, 2)
    assert (episode[seg.index] == episode[seg.index + 4]).all()
    np.testing.assert_array_equal(seg.targets[:, 0], next_obs[seg.index])
    np.testing.assert_array_equal(seg.actions[:, 4], action[seg.index + 4])
    few = sample_segments(obs, action, next_obs, episode, num_starts=5, horizon=5, seed=3)
    again = sample_segments(obs, action, next_obs, episode, num_starts=5, horizon=5, seed=3)
    assert few.obs.shape[0] == 5 and len(set(few.index.tolist())) == 5
    np.testing.assert_array_equal(few.index, again.index)
    with pytest.raises(ValueError, match="no episode has 8 consecutive steps"):
        sample_segments(obs, action, next_obs, episode, horizon=8)
    with pytest.raises(ValueError, match="must agree"):
        sample_segments(obs, action[:-1], next_obs, episode)


def test_ood_hurts_only_the_spuriously_dependent_model() -> None:
    from cdl.eval.prediction import PredictionProtocol, evaluate_prediction, sample_segments

    seg = sample_segments(*_toy_data(num_episodes=100), num_starts=500, horizon=3)
    protocol = PredictionProtocol(
        scored=(0,), metric="accuracy", perturbed=(1,), sigmas=(1.0, 1000.0)
    )
    causal = evaluate_prediction(_toy_model(False), seg, protocol)
    spurious = evaluate_prediction(_toy_model(True), seg, protocol)
    assert causal["num_starts"] == 500 and causal["horizon"] == 3
    assert causal["id"]["accuracy"] == [1.0, 1.0, 1.0]
    assert causal["ood"]["1000"]["accuracy"] == [1.0, 1.0, 1.0]
    assert spurious["id"]["accuracy"] == [1.0, 1.0, 1.0]
    # sigma = 1000: P(|x| <= 5) = 0.004, so the first step is wrong but for ~2 of 500 starts
    # (< 15 has probability 1 - 1e-9); the model's own predicted position (0) is in
    # distribution again, so steps 2 and 3 recover.
    assert spurious["ood"]["1000"]["accuracy"][0] < 0.03
    assert spurious["ood"]["1000"]["accuracy"][1:] == [1.0, 1.0]
    # sigma = 1: P(|x| > 5) ~ 6e-7, nothing changes.
    assert spurious["ood"]["1"]["accuracy"][0] == 1.0
    # Log-likelihood of the scored color only: log 0.9 when right, log 0.05 when wrong.
    assert causal["id"]["log_likelihood"][0] == pytest.approx(np.log(0.9))
    assert spurious["ood"]["1000"]["log_likelihood"][0] < np.log(0.06)
    assert evaluate_prediction(_toy_model(True), seg, protocol) == spurious


def test_a_further_ood_setting_scores_its_own_start_states() -> None:
    """An OODSetting is scored on the starts it selects, ID and OOD on the same ones: the
    causal model is unaffected, the spurious one fails where the draw is far."""
    from cdl.envs.registry import OODSetting
    from cdl.eval.prediction import (
        PredictionProtocol,
        evaluate_prediction,
        kstep_scores,
        sample_segments,
    )

    seg = sample_segments(*_toy_data(num_episodes=100), num_starts=500, horizon=3)
    seen: list[int] = []

    def select(obs: np.ndarray, horizon: int) -> np.ndarray:
        seen.append(horizon)
        return obs[:, 0] == 0  # starts of color 0 only

    setting = OODSetting(
        name="far", description="x from +-1000", perturbed=(1,), scored=(0,), select=select,
        draw=lambda obs, horizon, rng: np.full((len(obs), 1), 1000.0, dtype=np.float32),
    )  # fmt: skip
    protocol = PredictionProtocol((0,), "accuracy", (1,), (1.0,), 1.0, (setting,))
    keep = seg.obs[:, 0] == 0
    assert 0 < keep.sum() < 500
    causal = evaluate_prediction(_toy_model(False), seg, protocol)["settings"]["far"]
    spurious = evaluate_prediction(_toy_model(True), seg, protocol)["settings"]["far"]
    assert seen == [3, 3] and causal["num_starts"] == int(keep.sum())
    assert causal["scored"] == [0]
    assert causal["id"] == causal["ood"] and causal["ood"]["accuracy"] == [1.0, 1.0, 1.0]
    expected = kstep_scores(
        _toy_model(True), seg.obs[keep], seg.actions[keep], seg.targets[keep], (0,)
    )
    assert spurious["id"] == expected
    assert spurious["ood"]["accuracy"][0] == 0.0 and spurious["ood"]["accuracy"][1:] == [1.0, 1.0]
    assert "settings" in protocol.to_dict()
    none = OODSetting(
        name="none", description="", perturbed=(1,), scored=(0,),
        select=lambda obs, horizon: np.zeros(len(obs), dtype=bool),
        draw=lambda obs, horizon, rng: np.zeros((len(obs), 1), dtype=np.float32),
    )  # fmt: skip
    empty = PredictionProtocol((0,), "accuracy", (1,), (1.0,), 1.0, (none,))
    assert evaluate_prediction(_toy_model(True), seg, empty)["settings"]["none"] == {
        "num_starts": 0,
        "scored": [0],
    }


def test_manipulation_rand_setting_keeps_rand_out_of_reach() -> None:
    """The manipulation protocol's second setting: the starts it keeps and every draw put
    ``rand`` outside its range (the draws) and at least ``out_of_reach(horizon)`` from the
    end-effector and ``mov`` (both), and ``rand``'s x, y are not scored."""
    from cdl.envs.manipulation.family import out_of_reach
    from cdl.envs.manipulation.layout import OBJECT_HIGH, variables
    from cdl.eval.prediction import protocol_for

    (setting,) = protocol_for("manipulation", variables()).settings
    assert setting.perturbed == (11, 12) and not {11, 12} & set(setting.scored)
    assert len(setting.scored) == 21
    rng = np.random.default_rng(0)
    obs = np.zeros((4000, 23), dtype=np.float32)
    obs[:, [0, 1, 5, 6, 11, 12]] = rng.uniform(-0.4, 0.4, size=(4000, 6))
    keep = setting.select(obs, 5)
    radius = out_of_reach(5)
    assert radius == pytest.approx(0.15 + np.sqrt(2) * 0.05 * 5)
    far = lambda p, q: np.linalg.norm(p - q, axis=1) >= radius  # noqa: E731
    rand = obs[:, 11:13]
    np.testing.assert_array_equal(keep, far(rand, obs[:, 0:2]) & far(rand, obs[:, 5:7]))
    assert 0 < keep.sum() < 4000
    draw = setting.draw(obs, 5, np.random.default_rng(1))
    assert draw.shape == (4000, 2) and (np.abs(draw) > OBJECT_HIGH).any(axis=1).all()
    for at in (0, 5):
        assert far(draw, obs[:, at : at + 2]).all()
    np.testing.assert_array_equal(draw, setting.draw(obs, 5, np.random.default_rng(1)))


def test_protocols_follow_the_paper() -> None:
    from cdl.eval.prediction import protocol_for
    from cdl.spec import ActionSpec, Variable, VariableSpec

    chem = VariableSpec(
        [Variable("o0.color", "categorical", 5), Variable("o0.x", "continuous")] * 2,
        ActionSpec("discrete", 10),
    )
    p = protocol_for("chemical", chem)
    assert p.scored == (0, 2) and p.perturbed == (1, 3) and p.metric == "accuracy"
    assert p.sigmas == (1.0, 10.0, 100.0, 1000.0) and p.figure_sigma == 1000.0
    phys = protocol_for("physical", chem)
    assert phys.scored == (0, 1, 2, 3) and phys.sigmas == ()
    manip = VariableSpec(
        [Variable("eef_x", "continuous"), Variable("mkr1_x", "continuous")],
        ActionSpec("continuous", 4),
    )
    m = protocol_for("manipulation", manip)
    assert m.scored == (0,) and m.perturbed == (1,) and m.metric == "log_likelihood"
    assert m.sigmas == (1.0,)
    with pytest.raises(ValueError, match="env must be one of"):
        protocol_for("atari", chem)


# ---------------------------------------------------------------------------------------------
# Evaluation of a run directory


def test_evaluate_run_is_deterministic_and_stored(tmp_path) -> None:
    import json

    from cdl.eval.runs import CurveLogger, evaluate, read_curves
    from cdl.train import TrainConfig, train

    run = tmp_path / "run"
    config = TrainConfig(
        env="chemical",
        graph="chain",
        num_objects=2,
        method="reg",
        steps=20,
        num_transitions=400,
        num_threads=1,
        progress=False,
        out=str(run),
    )
    train(config, callback=CurveLogger(run, every=5))
    first = evaluate(run, num_starts=30, horizon=3)
    second = evaluate(run, num_starts=30, horizon=3)
    assert first == second
    stored = json.loads((run / "result.json").read_text())["evaluation"]
    assert stored == json.loads(json.dumps(first))
    assert first["method"] == "reg" and first["num_parameters"] > 0
    graph = first["graph"]
    assert 0.0 <= graph["best_accuracy"] <= 1.0 and graph["best_f1"] >= graph["f1"]
    pred = first["prediction"]
    assert pred["horizon"] == 3 and pred["num_starts"] <= 30
    assert set(pred["ood"]) == {"1", "10", "100", "1000"}
    assert all(0.0 <= a <= 1.0 for a in pred["id"]["accuracy"])
    curves = read_curves(run)
    np.testing.assert_array_equal(curves["step"], [5, 10, 15, 20])
    assert np.isfinite(curves["eval_log_prob"]).all()
    # A resumed run logs some steps again: the last record of a step wins.
    with open(run / "curves.jsonl", "a") as fh:
        fh.write(json.dumps({"step": 20, "eval_log_prob": 1.5}) + "\n")
    assert read_curves(run)["eval_log_prob"][-1] == 1.5
    assert read_curves(tmp_path) == {}


def test_evaluate_rejects_a_directory_without_a_run(tmp_path) -> None:
    from cdl.eval.runs import evaluate

    with pytest.raises(ValueError, match=r"no result\.json"):
        evaluate(tmp_path)


def test_cli_eval_prints_a_summary(tmp_path, capsys) -> None:
    from cdl.cli import main
    from cdl.train import TrainConfig, train

    run = tmp_path / "mlp"
    train(
        TrainConfig(
            env="chemical",
            graph="collider",
            num_objects=2,
            method="mlp",
            steps=5,
            num_transitions=300,
            num_threads=1,
            progress=False,
            out=str(run),
        )
    )
    assert main(["eval", str(run), "--num-starts", "20", "--horizon", "2"]) == 0
    out = capsys.readouterr().out
    assert "mlp" in out and "params" in out and "1-step accuracy: ID" in out
    assert "OOD sigma=1000" in out


def test_cmi_bound_section_of_a_run(tmp_path, capsys) -> None:
    """`cdl eval --cmi-bound`: the bound is 0 off the ground truth; with a threshold above every
    bound, every true cross edge is undetectable and max_accuracy says how many that costs."""
    import json

    from cdl.cli import main
    from cdl.eval.metrics import off_diagonal_mask
    from cdl.eval.runs import cmi_bound_section
    from cdl.train import TrainConfig, train

    run = tmp_path / "cdl"
    config = dict(env="chemical", graph="collider", num_objects=3, steps=10, num_transitions=600)
    train(TrainConfig(**config, num_threads=1, progress=False, out=str(run)))
    section = cmi_bound_section(run, samples=300, replicas=4, weights="uniform")
    assert section["weights"] == "uniform"
    truth = np.asarray(json.loads((run / "result.json").read_text())["ground_truth"])
    bound, stderr = np.asarray(section["bound"]), np.asarray(section["stderr"])
    assert bound.shape == truth.shape == stderr.shape and section["samples"] == 300
    assert np.all(bound[~truth] == 0.0) and np.all(bound[truth & off_diagonal_mask(9)] >= 0.0)
    assert section["threshold"] == 0.02
    scores = np.asarray(json.loads((run / "result.json").read_text())["scores"])
    missed = {(e["effect"], e["cause"]) for e in section["missed"]}
    names = [f"obj{k}.{p}" for k in range(3) for p in ("color", "x", "y")] + ["action"]
    want = {
        (names[j], names[i]) for j, i in np.argwhere(truth & off_diagonal_mask(9) & (scores < 0.02))
    }
    assert missed == want
    assert (run / "cmi_bound.png").stat().st_size > 0

    high = tmp_path / "high"
    model = {"threshold": 50.0}
    train(TrainConfig(**config, model=model, num_threads=1, progress=False, out=str(high)))
    section = cmi_bound_section(high, samples=300, replicas=4)
    cross = truth & off_diagonal_mask(9)
    assert len(section["undetectable"]) == cross.sum()
    assert section["max_accuracy"] == pytest.approx(1.0 - cross.sum() / off_diagonal_mask(9).sum())
    assert (
        main(["eval", str(high), "--num-starts", "20", "--horizon", "1", "--cmi-bound", "100"]) == 0
    )
    out = capsys.readouterr().out
    assert (
        "CMI upper bound (100 transitions, fitted weights)" in out
        and "undetectable: obj0.color" in out
    )
    with pytest.raises(ValueError, match="samples"):
        cmi_bound_section(run, samples=1)
