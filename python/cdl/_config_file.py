"""``--config FILE`` of the ``train``, ``task``, ``collect`` and ``reproduce`` commands.

A config file holds a command's settings as one table / mapping, keyed by the flag names without
the leading dashes (``steps``, ``batch-size`` or ``batch_size``, ``model`` as a table of model
fields): TOML (``.toml``), JSON (``.json``) or YAML (``.yaml`` / ``.yml``, needs PyYAML). Flags
given on the command line override the file. An unknown key, a positional argument or a file that
does not parse is a one-line error naming the file and the key.
"""

from __future__ import annotations

import argparse
import importlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["add_config_argument", "apply_config_file", "read_config_file"]


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """Declare ``--config FILE`` on a subcommand's parser."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="read settings from a TOML, JSON or YAML file (keys: the flag names; flags given "
        "here override the file)",
    )


def read_config_file(path: str) -> dict[str, Any]:
    """The mapping in a TOML / JSON / YAML file; ``ValueError`` naming the file otherwise."""
    where = Path(path)
    try:
        text = where.read_text()
    except FileNotFoundError:
        raise ValueError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--config {path}: not readable ({exc})") from exc
    suffix = where.suffix.lower()
    try:
        if suffix == ".toml":
            try:
                tomllib = importlib.import_module("tomllib")
            except ImportError:  # Python 3.10
                raise ValueError(
                    f"--config {path}: TOML needs Python >= 3.11; use a JSON file"
                ) from None
            data: Any = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix in (".yaml", ".yml"):
            try:
                import yaml  # type: ignore[import-untyped]
            except ImportError:
                raise ValueError(
                    f"--config {path}: YAML needs PyYAML (pip install pyyaml); or use TOML / JSON"
                ) from None
            data = yaml.safe_load(text)
        else:
            raise ValueError(f"--config {path}: unknown format {suffix!r} (.toml, .json, .yaml)")
    except ValueError as exc:
        if str(exc).startswith("--config"):
            raise
        raise ValueError(f"--config {path}: does not parse ({exc})") from exc
    except Exception as exc:  # yaml.YAMLError
        raise ValueError(f"--config {path}: does not parse ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(
            f"--config {path}: must hold a table of settings, got {type(data).__name__}"
        )
    return data


def _subparser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[command]
    raise ValueError(f"no subcommand {command!r}")


def _config_path(argv: Sequence[str]) -> tuple[str, str] | None:
    """``(command, FILE)`` of a command line with ``--config FILE``, else ``None``."""
    command = next((a for a in argv if not a.startswith("-")), None)
    if command is None:
        return None
    rest = list(argv[list(argv).index(command) + 1 :])
    for i, arg in enumerate(rest):
        if arg == "--config" and i + 1 < len(rest):
            return command, rest[i + 1]
        if arg.startswith("--config="):
            return command, arg.partition("=")[2]
    return None


def apply_config_file(parser: argparse.ArgumentParser, argv: Sequence[str]) -> None:
    """Where ``argv`` has ``--config FILE``: make the file's settings the subcommand's defaults
    (so that flags on the command line win, and flags the file gives are no longer required).
    Call before ``parser.parse_args(argv)``."""
    found = _config_path(argv)
    if found is None:
        return
    command, path = found
    try:
        sub = _subparser(parser, command)
    except (KeyError, ValueError):
        return  # an unknown command: parse_args reports it
    if not any(a.dest == "config" for a in sub._actions):
        return  # parse_args reports --config as unknown for this command
    settings = read_config_file(path)
    actions = {a.dest: a for a in sub._actions if a.dest not in ("help", "config")}
    by_flag = {
        s.lstrip("-"): a for a in actions.values() for s in a.option_strings if s.startswith("--")
    }
    defaults: dict[str, Any] = {}
    for key, value in settings.items():
        action = by_flag.get(str(key)) or by_flag.get(str(key).replace("_", "-"))
        if action is None and key in actions:
            action = actions[key]
        if action is None:
            known = sorted(by_flag)
            raise ValueError(
                f"--config {path}: unknown setting {key!r} (known: {', '.join(known)})"
            )
        if not action.option_strings:
            raise ValueError(
                f"--config {path}: {key!r} is a positional argument: give it on the command line"
            )
        if isinstance(value, dict):
            if action.metavar != "KEY=VALUE":
                raise ValueError(f"--config {path}: {key!r} takes a value, not a table")
            value = [f"{k}={json.dumps(v)}" for k, v in value.items()]
        elif action.metavar == "KEY=VALUE":
            raise ValueError(f"--config {path}: {key!r} must be a table of KEY = value")
        if (
            action.type is not None
            and isinstance(value, (str, int, float))
            and not isinstance(value, bool)
        ):
            try:
                value = action.type(value)  # type: ignore[operator,arg-type]
            except (TypeError, ValueError) as exc:
                raise ValueError(f"--config {path}: {key!r}: {exc}") from exc
        if (
            action.choices is not None
            and not isinstance(value, list)
            and value not in action.choices
        ):
            raise ValueError(
                f"--config {path}: {key!r} must be one of {list(action.choices)}, got {value!r}"
            )
        defaults[action.dest] = value
    sub.set_defaults(**defaults)
    for action in sub._actions:
        if action.dest in defaults:
            action.required = False
