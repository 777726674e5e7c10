"""Defects found by trying the package as a new user would: config files for the commands,
unseeded resets, the distribution name, lazy subpackages."""

from __future__ import annotations

import json
import re
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import tomllib

from cdl.cli import build_parser
from cdl.cli import main as cli_main
from cdl.envs import ChemicalEnv, PhysicalEnv
from cdl.train.cli import config_from_args

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- --config FILE
def _train_config(argv: list[str]) -> object:
    from cdl._config_file import apply_config_file

    parser = build_parser()
    apply_config_file(parser, argv)
    return config_from_args(parser.parse_args(argv))[0]


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_config_file_sets_train_fields_and_flags_override(tmp_path: Path, suffix: str) -> None:
    settings = {
        "num-objects": 3,
        "steps": 40,
        "batch_size": 16,
        "fast": True,
        "model": {"feature_dim": 8},
    }
    path = tmp_path / f"c{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(settings))
    else:
        path.write_text(
            "num-objects = 3\nsteps = 40\nbatch_size = 16\nfast = true\n[model]\nfeature_dim = 8\n"
        )
    config = _train_config(
        [
            "train",
            "--config",
            str(path),
            "--steps",
            "7",
            "--model-arg",
            "causal_every=3",
            "--out",
            str(tmp_path / "r"),
        ]
    )
    assert config.num_objects == 3 and config.batch_size == 16  # type: ignore[attr-defined]
    assert config.steps == 7  # type: ignore[attr-defined]  # the flag wins
    assert config.lr == 3e-3  # type: ignore[attr-defined]  # --fast from the file
    assert config.model == {  # type: ignore[attr-defined]
        "ema_discount": 0.95,
        "feature_dim": 8,
        "causal_every": 3,
    }


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("stepz = 3\n", "unknown setting 'stepz'"),
        ("steps = 'many'\n", "'steps'"),
        ("lr-schedule = 'wavy'\n", "must be one of"),
        ("model = 3\n", "must be a table"),
        ("steps = \n", "does not parse"),
    ],
)
def test_bad_config_files_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert cli_main(["train", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and str(path) in err[0]


def test_config_file_errors_for_each_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = str(tmp_path / "none.toml")
    for command in (
        ["train"],
        ["task", "--model", "x"],
        ["collect", "manipulation"],
        ["reproduce", "chemical"],
    ):
        assert cli_main([*command, "--config", missing]) == 2, command
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "no such file" in err[0], (command, err)
    positional = tmp_path / "p.json"
    positional.write_text(json.dumps({"env": "manipulation", "out": str(tmp_path / "d")}))
    assert cli_main(["collect", "manipulation", "--config", str(positional)]) == 2
    assert "positional" in capsys.readouterr().err


# ---------------------------------------------------------------------- unseeded resets
def test_unseeded_resets_draw_fresh_entropy() -> None:
    a = gymnasium.make("cdl/Chemical-v0").reset()[0]
    b = gymnasium.make("cdl/Chemical-v0").reset()[0]
    assert not np.array_equal(a, b)
    vec = gymnasium.make_vec("cdl/Chemical-v0", num_envs=4, vectorization_mode="sync")
    obs, _ = vec.reset()
    assert len({row.tobytes() for row in obs}) == 4
    # Seeded resets stay reproducible, and the mechanism is the constructor's.
    one, two = ChemicalEnv(num_envs=3, seed=5), ChemicalEnv(num_envs=3, seed=5)
    np.testing.assert_array_equal(one.reset(seed=9)[0], two.reset(seed=9)[0])
    np.testing.assert_array_equal(one.export_params()["w1"], two.export_params()["w1"])
    p1, p2 = PhysicalEnv(num_envs=2, seed=1), PhysicalEnv(num_envs=2, seed=1)
    p1.reset()
    p2.reset()
    assert not np.array_equal(p1.reset()[0], p2.reset()[0]) or not np.array_equal(
        p1.step(p1.scripted_actions())[0], p2.step(p2.scripted_actions())[0]
    )


# ---------------------------------------------------------------------- names
def test_install_lines_use_the_distribution_name() -> None:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["name"] == "causal-dynamics-learning"
    assert meta["project"]["scripts"] == {"cdl": "cdl.cli:main"}
    texts = [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "python").rglob("*.py")]
    for path in texts:
        for line in path.read_text().splitlines():
            if "unrelated" in line:  # the README's warning about the name
                continue
            assert not re.search(r"pip install\s+['\"]?cdl\b", line), f"{path}: {line}"


def test_subpackages_are_reachable_after_import_cdl() -> None:
    import cdl

    assert "cdl" in cdl.models.METHODS
    assert callable(cdl.data.from_arrays)


# ---------------------------------------------------------------------- rgb_array render
def test_rgb_array_frames_draw_the_state() -> None:
    from cdl.envs._render import PALETTE

    env = ChemicalEnv(num_envs=2, num_objects=4, num_colors=5, seed=0, render_mode="rgb_array")
    obs, _ = env.reset(seed=3)
    frames = env.render()
    assert frames is not None and len(frames) == 2
    frame = frames[1]
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    tile, gap = 32, 4
    for j, colour in enumerate(obs[1, 0::3].astype(int)):
        centre = frame[gap + tile // 2, gap + j * (tile + gap) + tile // 2]
        np.testing.assert_array_equal(centre, PALETTE[colour])
    single = gymnasium.make("cdl/Physical-v0", render_mode="rgb_array")
    state, _ = single.reset(seed=0)
    picture = single.render()
    assert picture.shape == (5 * 24 + 1, 5 * 24 + 1, 3)
    x, y = int(state[0]), int(state[1])
    assert tuple(picture[y * 24 + 12, x * 24 + 12]) != (245, 245, 245)  # object 0 is drawn
    assert ChemicalEnv(num_envs=1).render() is None  # no render mode: nothing drawn
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        ChemicalEnv(num_envs=1, render_mode="human")
    with pytest.raises(ValueError, match="index"):
        env.frame(2)


# ---------------------------------------------------------------------- copies
def _future(env: object, steps: int, seed: int) -> np.ndarray:
    """Observations, rewards and flags of ``steps`` steps (scripted physical actions, seeded
    random chemical ones)."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(steps):
        if isinstance(env, PhysicalEnv):
            actions = env.scripted_actions()
        else:
            actions = rng.integers(0, env.single_action_space.n, env.num_envs)  # type: ignore[attr-defined]
        out = env.step(actions)  # type: ignore[attr-defined]
        rows.append(np.concatenate([np.ravel(actions), *(np.ravel(x) for x in out[:4])]))
    return np.array(rows)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ChemicalEnv(num_envs=5, num_objects=4, graph="collider", seed=3, episode_length=4),
        lambda: PhysicalEnv(num_envs=5, num_random_objects=1, seed=3, episode_length=6),
    ],
    ids=["chemical", "physical"],
)
def test_copies_continue_exactly(make: object) -> None:
    import copy
    import pickle

    env = make()  # type: ignore[operator]
    env.reset(seed=11)
    _future(env, 9, 0)  # mid-episode for some envs, an autoreset pending for others
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    expected = _future(env, 20, 1)
    for other in copies:
        np.testing.assert_array_equal(_future(other, 20, 1), expected)
        assert repr(other) == repr(env)  # the same mechanism and settings
    # A copy is independent of its original: stepping one leaves the other where it was.
    twin = copy.deepcopy(env)
    before = twin._core.observe().copy()
    _future(env, 3, 2)
    np.testing.assert_array_equal(twin._core.observe(), before)


def test_restoring_a_bad_snapshot_is_refused() -> None:
    env = ChemicalEnv(num_envs=2, num_objects=3, seed=0)
    colors, goals, positions, elapsed, needs_reset, rngs = env._chem.snapshot()
    colors = colors.copy()
    colors[1, 2] = 9
    with pytest.raises(ValueError, match="snapshot colors: 9 is not a class index"):
        env._chem.restore(colors, goals, positions, elapsed, needs_reset, rngs)
    even = rngs.copy()
    even[0, 1] &= ~np.uint64(1)
    with pytest.raises(ValueError, match="not a state"):
        env._chem.restore(*env._chem.snapshot()[:5], even)
    phys = PhysicalEnv(num_envs=2, seed=0)
    state = list(phys._phys.snapshot())
    state[0] = state[0].copy()
    state[0][0, 1] = state[0][0, 0]  # two objects on one cell
    with pytest.raises(ValueError, match="two objects on cell"):
        phys._phys.restore(*state)


def test_bench_train_on_manipulation_prints_every_row(capsys: pytest.CaptureFixture[str]) -> None:
    """``cdl bench train --env manipulation``: the table-top data carries the robosuite scene's
    spec, the fused pass is reported unavailable, and there is a row for each method and the
    chemical reference pair (rates are not checked: tests never time anything)."""
    assert cli_main(["bench", "train", "--env", "manipulation", "--steps", "2"]) == 0
    out = capsys.readouterr().out
    assert "are the robosuite scene's: yes" in out
    assert "fused Rust pass: not available for CDL here (CDL.fused_step_available is False" in out
    assert "a continuous 4-d action, residual continuous heads" in out
    for method in ("CDL", "Reg", "Modular", "Monolithic"):
        assert f"manipulation: {method}, autograd " in out
    assert "manipulation: CDL, fused" not in out
    for path in ("autograd", "fused"):
        assert f"chemical collider10: CDL, {path} " in out
    assert "the fused pass runs" in out
