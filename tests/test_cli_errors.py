"""No traceback for a user's mistake: every subcommand, given each kind of bad input (a missing
file or directory, a malformed or out-of-range number, an unknown name, a malformed KEY=VALUE,
a bad config file), ends with exit status 2 (1 for a failure while running) and a short message
on stderr."""

from __future__ import annotations

from pathlib import Path

import pytest

from cdl.cli import main as cli_main


def _cases(tmp: Path) -> list[tuple[list[str], str]]:
    missing = str(tmp / "missing")
    bad_json = tmp / "bad.json"
    bad_json.write_text("{nope")
    empty_dir = tmp / "empty"
    empty_dir.mkdir(exist_ok=True)
    bad_npy = tmp / "g.npy"
    bad_npy.write_text("not an array")
    return [
        # graph
        (["graph", "--file", f"{missing}.npy"], "missing.npy"),
        (["graph", "--file", str(bad_npy)], "g.npy"),
        (["graph", "--threshold", "x"], "--threshold"),
        # train
        (["train", "--env-arg", "foo=1", "--out", str(tmp / "t1")], "foo"),
        (["train", "--env-arg", "novalue", "--out", str(tmp / "t2")], "KEY=VALUE"),
        (["train", "--lr", "-1", "--out", str(tmp / "t3")], "lr"),
        (["train", "--steps", "many"], "--steps"),
        (["train", "--method", "nope", "--out", str(tmp / "t4")], "method"),
        (["train", "--env", "nope", "--out", str(tmp / "t5")], "env"),
        (["train", "--data", missing, "--variables", missing, "--out", str(tmp / "t6")], "missing"),
        (["train", "--resume", missing], "missing"),
        (["train", "--config", str(bad_json)], "bad.json"),
        # eval
        (["eval", missing], "missing"),
        (["eval", str(empty_dir)], "empty"),
        (["eval", str(empty_dir), "--horizon", "x"], "--horizon"),
        # reproduce
        (
            [
                "reproduce",
                "chemical",
                "--quick",
                "--serial",
                "--methods",
                "foo",
                "--out",
                str(tmp / "r1"),
            ],
            "foo",
        ),
        (["reproduce", "nope", "--quick", "--serial", "--out", str(tmp / "r2")], "nope"),
        (["reproduce", "chemical", "--steps", "-3", "--serial", "--out", str(tmp / "r3")], "steps"),
        # collect
        (
            ["collect", "manipulation", "--transitions", "-5", "--out", str(tmp / "c1")],
            "transitions",
        ),
        (
            ["collect", "manipulation", "--transitions", "x", "--out", str(tmp / "c2")],
            "--transitions",
        ),
        (["collect", "chemical", "--transitions", "0", "--out", str(tmp / "c3")], "transitions"),
        (
            ["collect", "chemical", "--transitions", "9", "--tau", "-1", "--out", str(tmp / "c4")],
            "tau",
        ),
        (
            ["collect", "chemical", "--policy", "nope", "--transitions", "9", "--out", missing],
            "nope",
        ),
        (
            ["collect", "chemical", "--num-envs", "0", "--transitions", "9", "--out", missing],
            "num_envs",
        ),
        (["reproduce", "policies", "--seeds", "0", "--serial", "--out", str(tmp / "r4")], "seeds"),
        (["reproduce", "tasks", "--eval-episodes", "0", "--serial", "--out", missing], "episodes"),
        (["reproduce", "tasks", "--families", "nope", "--serial", "--out", missing], "nope"),
        (
            ["reproduce", "tasks", "--graphs", "ring", "--serial", "--out", str(tmp / "r5")],
            "ring",
        ),
        (["reproduce", "chemical", "--families", "chemical", "--serial"], "--families"),
        # task
        (["task", "--model", missing, "--out", str(tmp / "k1")], "missing"),
        (["task", "--model", str(empty_dir), "--out", str(tmp / "k2")], "empty"),
        # data, stability, bench
        (["data", "inspect", missing], "missing"),
        (["data", "inspect", str(bad_json)], "bad.json"),
        (["stability", missing, missing], "missing"),
        (["bench", "nope"], "nope"),
        (["bench", "train", "--env", "foo"], "--env"),
        (["bench", "graph", "--env", "manipulation"], "--env"),
        (["bench", "train", "--steps", "0"], "--steps"),
    ]


def test_every_command_rejects_bad_input_without_a_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    failures = []
    for argv, named in _cases(tmp_path):
        said: str | None = None
        try:
            code = cli_main(argv)
            err = capsys.readouterr().err
        except SystemExit as exc:  # argparse's usage errors, and SystemExit(message)
            err = capsys.readouterr().err
            said = exc.code if isinstance(exc.code, str) else None
            code = exc.code if isinstance(exc.code, int) else 1
        # SystemExit(message) is printed by the interpreter as one line; argparse prints its
        # usage block first and the message as one line after it.
        lines = err.strip().splitlines()
        message = [said] if said is not None else [x for x in lines if "error" in x or "fail" in x]
        problems = []
        if code not in (1, 2):
            problems.append(f"exit {code}")
        if "Traceback" in err:
            problems.append("a traceback")
        if len(message) != 1 or named not in message[0] or "\n" in message[0]:
            problems.append(f"no one-line message naming {named!r}")
        if problems:
            failures.append(f"{' '.join(argv)}: {', '.join(problems)}: {err.strip()[:300]}")
    assert not failures, "\n".join(failures)
