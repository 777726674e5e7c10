"""A user's own data: descriptions of variables, datasets from arrays and files, training with no
environment (``env="data"``), scale-relative standard deviations, graph stability."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from cdl.cli import main as cli_main
from cdl.data import from_arrays, from_episodes, infer_variables, read_transitions
from cdl.eval.stability import edge_confidence, graph_stability, heldout_log_likelihood
from cdl.models import METHODS
from cdl.spec import VariableSpec, load_variables
from cdl.train import TrainConfig, train
from cdl.train.run_dir import run_id

DESCRIPTION: dict[str, Any] = {
    "state": ["x", "y", {"name": "m", "num_classes": 3}],
    "action": {"kind": "continuous", "n": 1, "low": -1.0, "high": 1.0},
}


def linear_system(episodes: int = 60, steps: int = 50, seed: int = 0) -> dict[str, np.ndarray]:
    """``x' = 0.9 x + 0.5 a``, ``y' = 0.8 y + 0.3 x`` (noise 0.05), ``m`` a categorical random
    walk on 3 classes that nothing drives: the graph a -> x -> y, m alone."""
    rng = np.random.default_rng(seed)
    rows = []
    for ep in range(episodes):
        x, y, m = rng.normal(), rng.normal(), int(rng.integers(3))
        for _ in range(steps):
            a = rng.uniform(-1, 1)
            rows.append((ep, x, y, m, a))
            x, y = 0.9 * x + 0.5 * a + rng.normal(0, 0.05), 0.8 * y + 0.3 * x + rng.normal(0, 0.05)
            m = (m + int(rng.integers(-1, 2))) % 3
    table = np.array(rows)
    return {"episode": table[:, 0], "obs": table[:, 1:4], "action": table[:, 4]}


# ---------------------------------------------------------------------- descriptions
def test_description_round_trip_and_shorthand() -> None:
    spec = VariableSpec.from_description(DESCRIPTION)
    assert spec.names == ("x", "y", "m")
    assert [v.kind for v in spec] == ["continuous", "continuous", "categorical"]
    assert spec[2].num_classes == 3
    assert VariableSpec.from_description(spec.to_dict()) == spec
    assert "categorical, 3 classes" in spec.summary()


@pytest.mark.parametrize(
    ("description", "message"),
    [
        ({"state": [], "action": {"kind": "discrete", "n": 2}}, "variables.state"),
        ({"state": ["a", "a"], "action": {"kind": "discrete", "n": 2}}, "duplicate"),
        ({"state": ["a"], "action": {"kind": "discrete"}}, "variables.action.n"),
        ({"state": ["a"], "action": {"kind": "jumpy", "n": 2}}, "variables.action"),
        (
            {"state": [{"name": "a", "num_classes": 1}], "action": {"kind": "discrete", "n": 2}},
            r"variables.state\[0\]",
        ),
        (
            {"state": ["a"], "action": {"kind": "continuous", "n": 1, "low": 1, "high": 0}},
            "low must be < high",
        ),
        ({"state": ["a"], "actions": {}}, "unknown key"),
        ([1, 2], "JSON object"),
    ],
)
def test_bad_descriptions_name_the_entry(description: Any, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        VariableSpec.from_description(description)


def test_load_variables_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        load_variables(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not readable as JSON"):
        load_variables(bad)


# ---------------------------------------------------------------------- arrays
def test_trajectory_layout_pairs_consecutive_rows_of_an_episode() -> None:
    obs = np.arange(12, dtype=float).reshape(6, 2)
    episode = np.array([0, 0, 0, 1, 1, 1])
    data = from_arrays(
        obs, np.zeros(6), episode_ids=episode, variables=infer_variables(obs, np.zeros(6) + 0.5)
    )
    assert len(data) == 4  # the last row of each episode has no successor
    np.testing.assert_array_equal(data.obs, obs[[0, 1, 3, 4]])
    np.testing.assert_array_equal(data.next_obs, obs[[1, 2, 4, 5]])
    np.testing.assert_array_equal(data.episode, [0, 0, 1, 1])
    dones = np.array([0, 0, 1, 0, 0, 1])
    by_dones = from_arrays(obs, np.zeros(6), dones=dones, variables=data.spec)
    np.testing.assert_array_equal(by_dones.next_obs, data.next_obs)


def test_transition_layout_finds_episode_breaks_from_the_data() -> None:
    obs = np.array([[0.0], [1.0], [5.0], [6.0]])
    next_obs = np.array([[1.0], [2.0], [6.0], [7.0]])  # row 1 -> row 2 is not a step
    data = from_arrays(obs, np.array([0, 1, 0, 1]), next_obs)
    np.testing.assert_array_equal(data.episode, [0, 0, 1, 1])
    assert data.spec.action.is_discrete and data.spec.action.n == 2
    with pytest.raises(ValueError, match=r"next_obs\[1\] is not obs\[2\]"):
        from_arrays(obs, np.array([0, 1, 0, 1]), next_obs, episode_ids=np.zeros(4, int))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"obs": np.full((4, 3), np.nan)}, r"obs holds NaN"),
        ({"obs": np.zeros((4, 2))}, "obs has 2 columns"),
        ({"obs": np.array([[0, 0, 3.0]] * 4)}, r"obs\[0, 2\] = 3: categorical"),
        ({"actions": np.array([0.0, 0.0, 2.0, 0.0])}, r"actions\[2, 0\] = 2 is outside"),
        ({"actions": np.zeros((4, 2))}, "actions must have shape"),
        ({"episode_ids": np.array([0, 1, 0, 1])}, "consecutive"),
    ],
)
def test_bad_arrays_name_the_argument_and_row(change: dict[str, Any], message: str) -> None:
    args: dict[str, Any] = {
        "obs": np.zeros((4, 3)),
        "actions": np.zeros(4),
        "episode_ids": np.zeros(4, int),
        "variables": DESCRIPTION,
    }
    args.update(change)
    with pytest.raises(ValueError, match=message):
        from_arrays(args.pop("obs"), args.pop("actions"), **args)


def test_infer_variables_guesses_kinds() -> None:
    rng = np.random.default_rng(0)
    obs = np.stack([rng.normal(size=100), rng.integers(0, 4, 100), rng.integers(0, 100, 100)], 1)
    spec = infer_variables(obs, rng.integers(0, 3, 100), names=["a", "b", "c"])
    assert [v.kind for v in spec] == ["continuous", "categorical", "continuous"]
    assert spec[1].num_classes == 4
    assert spec.action.is_discrete and spec.action.n == 3
    cont = infer_variables(obs, rng.uniform(-2, 2, (100, 2)))
    assert cont.action.kind == "continuous" and cont.action.n == 2
    assert -2 <= cont.action.low < cont.action.high <= 2


def test_from_episodes_reads_minari_style_episodes() -> None:
    episodes = [
        SimpleNamespace(observations=np.arange(8.0).reshape(4, 2), actions=np.array([0, 1, 1])),
        {"observations": np.arange(6.0).reshape(3, 2) + 100, "actions": np.array([1, 0])},
    ]
    data = from_episodes(episodes)
    assert len(data) == 5 and data.num_episodes == 2
    np.testing.assert_array_equal(data.next_obs[2], [6.0, 7.0])
    np.testing.assert_array_equal(data.action, [0, 1, 1, 1, 0])
    with pytest.raises(ValueError, match="episode 0"):
        from_episodes([{"observations": np.zeros((3, 2)), "actions": np.zeros(3)}])


@pytest.mark.filterwarnings("ignore::UserWarning:minari")  # unset optional metadata
def test_from_episodes_reads_a_real_minari_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A Minari dataset built locally from the linear system's episodes (arrow storage, no
    download) reads back as the same transitions and trains to the system's graph."""
    minari = pytest.importorskip("minari")
    from gymnasium import spaces
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    system = linear_system()
    buffers = []
    for k in range(int(system["episode"].max()) + 1):
        rows = system["episode"] == k
        obs, act = system["obs"][rows], system["action"][rows]
        # Minari stores T + 1 observations for T actions: the last row's successor is unknown,
        # so its action is dropped (as the trajectories layout of from_arrays does).
        buffers.append(
            EpisodeBuffer(
                id=k,
                observations=obs.astype(np.float32),
                actions=act[:-1, None].astype(np.float32),
                rewards=np.zeros(len(obs) - 1),
                terminations=np.zeros(len(obs) - 1, dtype=bool),
                truncations=np.r_[np.zeros(len(obs) - 2, dtype=bool), True],
                infos={},
            )
        )
    minari.create_dataset_from_buffers(
        "cdl/linear-v0",
        buffers,
        observation_space=spaces.Box(-np.inf, np.inf, (3,), np.float32),
        action_space=spaces.Box(-1.0, 1.0, (1,), np.float32),
        data_format="arrow",
        algorithm_name="uniform random pushes",
        description="x' = 0.9 x + 0.5 a, y' = 0.8 y + 0.3 x, m a random walk",
    )
    dataset = minari.load_dataset("cdl/linear-v0")
    assert dataset.total_episodes == 60
    data = from_episodes(dataset.iterate_episodes(), DESCRIPTION)
    reference = from_arrays(
        system["obs"], system["action"], episode_ids=system["episode"], variables=DESCRIPTION
    )
    assert data.spec == reference.spec and len(data) == len(reference) == 60 * 49
    np.testing.assert_allclose(data.obs, reference.obs, rtol=1e-6)
    np.testing.assert_allclose(data.next_obs, reference.next_obs, rtol=1e-6)
    np.testing.assert_allclose(data.action, reference.action, rtol=1e-6)
    np.testing.assert_array_equal(data.episode, reference.episode)
    # Training reads it like any dataset directory (the graph it recovers from these very
    # transitions is checked by test_train_on_own_data_reports_without_ground_truth).
    data.save(tmp_path / "from_minari")
    config = TrainConfig(
        env="data",
        data=str(tmp_path / "from_minari"),
        steps=40,
        batch_size=32,
        eval_every=20,
        eval_batch=32,
        progress=False,
        out=str(tmp_path / "run"),
        model={"feature_dim": 8, "predictor_hidden": [8], "causal_every": 4},
    )
    result = train(config)
    assert result.summary["variables"] == ["x", "y", "m"]
    assert result.summary["num_transitions"] == 60 * 49
    assert np.array(result.summary["graph"]).shape == (3, 4)
    assert result.model.spec == reference.spec


# ---------------------------------------------------------------------- files
def _write_csv(path: Path, system: dict[str, np.ndarray]) -> None:
    table = np.column_stack([system["episode"], system["obs"], system["action"]])
    np.savetxt(path, table, delimiter=",", header="episode,x,y,m,push", comments="")


def test_files_of_each_format_give_the_same_dataset(tmp_path: Path) -> None:
    system = linear_system(episodes=4, steps=10)
    spec = {**DESCRIPTION, "action": {**DESCRIPTION["action"], "columns": ["push"]}}
    reference = from_arrays(
        system["obs"], system["action"], episode_ids=system["episode"], variables=DESCRIPTION
    )
    _write_csv(tmp_path / "t.csv", system)
    np.savez(
        tmp_path / "t.npz", obs=system["obs"], action=system["action"], episode=system["episode"]
    )
    reference.save(tmp_path / "dir")
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    columns = {"episode": system["episode"], "push": system["action"]}
    columns.update({n: system["obs"][:, i] for i, n in enumerate(["x", "y", "m"])})
    pq.write_table(pa.table(columns), tmp_path / "t.parquet")
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    for path in ("t.csv", "t.npz", "dir", "t.parquet"):
        data = read_transitions(tmp_path / path, tmp_path / "spec.json")
        assert data.spec == reference.spec, path
        np.testing.assert_allclose(data.obs, reference.obs, err_msg=path)
        np.testing.assert_allclose(data.next_obs, reference.next_obs, err_msg=path)
        np.testing.assert_allclose(data.action, reference.action, err_msg=path)
        np.testing.assert_array_equal(data.episode, reference.episode, err_msg=path)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no such file"):
        read_transitions(tmp_path / "none.csv")
    (tmp_path / "a.txt").write_text("1,2\n")
    with pytest.raises(ValueError, match="unknown format"):
        read_transitions(tmp_path / "a.txt")
    (tmp_path / "b.csv").write_text("x,y\n1,2\n3,4\n")
    with pytest.raises(ValueError, match="no action column"):
        read_transitions(tmp_path / "b.csv")
    (tmp_path / "c.csv").write_text("x,action\n1,zz\n")
    with pytest.raises(ValueError, match=r"c\.csv: not a numeric CSV"):
        read_transitions(tmp_path / "c.csv")


# ---------------------------------------------------------------------- scale-relative std
@pytest.mark.parametrize("method", ["cdl", "mlp", "gnn", "modular"])
def test_relative_std_makes_the_likelihood_scale_free(method: str) -> None:
    """With ``std_relative`` the same weights on data scaled by ``c`` give log-likelihoods
    lower by exactly ``log c`` per continuous variable (the density of a rescaled variable);
    with the paper's absolute range they do not."""
    system = linear_system(episodes=3, steps=20)
    data = from_arrays(
        system["obs"], system["action"], episode_ids=system["episode"], variables=DESCRIPTION
    )
    cls = METHODS[method]
    scale = np.array([1000.0, 1000.0, 1.0])  # m is categorical: not rescaled

    def log_probs(relative: bool, factor: np.ndarray) -> torch.Tensor:
        torch.manual_seed(0)
        model = cls(data.spec, cls.Config(std_relative=relative, std_range=(0.01, 1.0)))
        obs, nxt = data.obs * factor, data.next_obs * factor
        model.fit_normalization(obs, nxt)
        with torch.no_grad():
            return model.log_prob(
                torch.from_numpy(obs.astype(np.float32)),
                torch.from_numpy(data.action),
                torch.from_numpy(nxt.astype(np.float32)),
            ).double()

    base, scaled = log_probs(True, np.ones(3)), log_probs(True, scale)
    torch.testing.assert_close(scaled[:, :2], base[:, :2] - math.log(1000.0), atol=2e-3, rtol=0)
    torch.testing.assert_close(scaled[:, 2], base[:, 2])
    absolute = log_probs(False, np.ones(3)) - log_probs(False, scale)
    assert (absolute[:, :2] - math.log(1000.0)).abs().mean() > 1.0


# ---------------------------------------------------------------------- training on own data
def test_run_id_of_configs_stored_before_the_variables_field() -> None:
    # The digest of the default config as it was before ``variables`` existed: stored runs keep
    # their identity (and so can be resumed).
    assert run_id(TrainConfig()) == "c822a515976525f14792"


def test_train_on_own_data_reports_without_ground_truth(tmp_path: Path) -> None:
    system = linear_system()
    _write_csv(tmp_path / "sys.csv", system)
    spec = {**DESCRIPTION, "action": {**DESCRIPTION["action"], "columns": ["push"]}}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    config = TrainConfig(
        env="data",
        data=str(tmp_path / "sys.csv"),
        variables=str(tmp_path / "spec.json"),
        steps=600,
        batch_size=64,
        lr=3e-3,
        lr_schedule="cosine",
        eval_every=5,
        eval_batch=128,
        progress=False,
        out=str(tmp_path / "run"),
        model={"ema_discount": 0.9},
    )
    result = train(config)
    s = json.loads((tmp_path / "run" / "result.json").read_text())
    assert s["env"] == "data sys.csv" and s["ground_truth"] is None and s["metrics"] == {}
    assert s["model_config"]["std_relative"] is True
    assert set(s["heldout_log_likelihood"]) == {"x", "y", "m", "total"}
    graph = np.array(s["graph"], dtype=bool)
    truth = np.zeros((3, 4), dtype=bool)
    truth[[0, 1, 2, 1, 0], [0, 1, 2, 0, 3]] = True  # diagonal, x -> y, a -> x
    np.testing.assert_array_equal(graph, truth)
    conf = np.array(s["edge_confidence"])
    assert conf[truth].min() == 1.0 and conf[~truth].max() == 0.0
    assert s["partition"]["controllable"] == [0, 1]
    assert heldout_log_likelihood(result.model, result_heldout(config))["x"] > 0.0


def result_heldout(config: TrainConfig) -> Any:
    data = read_transitions(str(config.data), str(config.variables))
    return data.split(config.heldout_fraction, seed=config.seed)[1]


def test_variables_need_env_data() -> None:
    with pytest.raises(ValueError, match="env='data'"):
        TrainConfig(variables="spec.json", data="x.csv").validate()
    with pytest.raises(ValueError, match="data=PATH"):
        TrainConfig(env="data").validate()


def test_cli_inspect_then_train_flags(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_csv(tmp_path / "sys.csv", linear_system(episodes=3, steps=5))
    spec = tmp_path / "spec.json"
    code = cli_main(
        [
            "data",
            "inspect",
            str(tmp_path / "sys.csv"),
            "--action-columns",
            "push",
            "--write-variables",
            str(spec),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0 and "12 transitions in 3 episodes" in out and "categorical, 3 classes" in out
    written = json.loads(spec.read_text())
    assert written["action"]["columns"] == ["push"]
    assert cli_main(["data", "inspect", str(tmp_path / "sys.csv"), "--variables", str(spec)]) == 0
    assert cli_main(["data", "inspect", str(tmp_path / "nope.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0]
    from cdl.cli import build_parser
    from cdl.train.cli import config_from_args

    args = build_parser().parse_args(
        ["train", "--data", "d.csv", "--variables", str(spec), "--out", str(tmp_path / "r")]
    )
    config, _ = config_from_args(args)
    assert config.env == "data" and config.variables == str(spec)


# ---------------------------------------------------------------------- stability
def test_graph_stability_counts_agreement() -> None:
    a = np.zeros((2, 3), dtype=bool)
    a[0, 0] = a[1, 1] = True
    b, c = a.copy(), a.copy()
    b[0, 2] = True
    c[0, 2] = c[1, 0] = True
    report = graph_stability([a, b, c])
    assert report.runs == 3
    np.testing.assert_allclose(report.edge_frequency[0, 2], 2 / 3)
    # Off-diagonal entries: (0,1) (0,2) (1,0) (1,2): all agree on 2 of 4.
    assert report.agreement == 0.5
    assert report.mean_pairwise_shd == pytest.approx((1 + 2 + 1) / 3)
    assert graph_stability([a, a]).agreement == 1.0
    with pytest.raises(ValueError, match="two or more"):
        graph_stability([a])


def test_edge_confidence_is_none_without_cmi() -> None:
    system = linear_system(episodes=2, steps=10)
    data = from_arrays(
        system["obs"], system["action"], episode_ids=system["episode"], variables=DESCRIPTION
    )
    model = METHODS["mlp"](data.spec, METHODS["mlp"].Config())
    assert edge_confidence(model, data) is None


# ---------------------------------------------------------------------- packed datasets
def test_packed_dataset_is_the_same_data_without_next_obs(tmp_path: Path) -> None:
    from cdl.data import collect, make_env
    from cdl.data.mapped import MappedSegmentSampler, is_mapped, pack

    env = make_env("chemical", 8, 0, num_objects=3, graph="chain")
    # Chunks of 700 rows cut episodes of 50 steps in the middle.
    data = collect(env, 3000, seed=1, out_dir=tmp_path / "src", chunk_size=700)
    packed = pack(tmp_path / "src", tmp_path / "packed")
    assert is_mapped(tmp_path / "packed") and not is_mapped(tmp_path / "src")
    rows = np.arange(len(data))
    np.testing.assert_array_equal(packed.obs(rows), data.obs)
    np.testing.assert_array_equal(packed.next_obs(rows), data.next_obs)
    np.testing.assert_array_equal(np.asarray(packed.action), data.action)
    assert packed.states.shape == (len(data) + data.num_episodes, 9)  # one extra state each
    np.testing.assert_array_equal(np.asarray(pack(data, tmp_path / "p2").states), packed.states)
    train_part, held = packed.split(0.1, seed=0)
    _, ref_held = data.split(0.1, seed=0)
    np.testing.assert_array_equal(held.obs, ref_held.obs)
    # Segments come from single training episodes, as SegmentSampler's do.
    sampler = MappedSegmentSampler(train_part, horizon=3, seed=5)
    obs, actions = sampler.sample(256)
    assert obs.shape == (256, 4, 9) and actions.shape == (256, 3)
    held_ids = set(np.unique(held.episode).tolist())
    start_rows = sampler.starts
    assert not held_ids & set(np.asarray(packed.episode)[start_rows].tolist())
    for row in start_rows[:50]:
        np.testing.assert_array_equal(
            packed.states[packed.obs_index[row] + 3], data.next_obs[row + 2]
        )
    with pytest.raises(ValueError, match="not empty"):
        pack(tmp_path / "src", tmp_path / "packed")


def test_training_on_a_packed_dataset_equals_training_in_memory(tmp_path: Path) -> None:
    from cdl.data import collect, make_env
    from cdl.data.mapped import pack

    env = make_env("chemical", 8, 0, num_objects=2, graph="chain")
    collect(env, 2000, seed=0, out_dir=tmp_path / "src", chunk_size=512)
    pack(tmp_path / "src", tmp_path / "packed")
    base = {
        "num_objects": 2,
        "graph": "chain",
        "steps": 30,
        "batch_size": 16,
        "eval_every": 3,
        "eval_batch": 16,
        "progress": False,
        "model": {"feature_dim": 8, "predictor_hidden": [8], "causal_every": 4},
    }
    runs = [train(TrainConfig(**base, data=str(tmp_path / d))) for d in ("src", "packed")]
    for a, b in zip(
        runs[0].model.state_dict().values(), runs[1].model.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert runs[0].summary["scores"] == runs[1].summary["scores"]
