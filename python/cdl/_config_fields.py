"""Settings dataclasses as command lines: field docs, unknown-field checks, generated flags.

:func:`add_fields` declares one ``argparse`` flag per field of a dataclass, with the field's
docstring (the string literal under it) as help and its default shown once, so a new setting is
one field. The flags default to ``argparse.SUPPRESS``: :func:`given_fields` returns only the
fields a command line set, which lets a caller layer them over other defaults (``--fast``, a
stored run). Types come from the annotations: ``int``, ``float``, ``str``, ``X | None``,
``Literal[...]`` (choices), ``bool`` (``--name`` / ``--no-name``, or one flag that sets the
opposite of the default when the field's metadata names it) and ``dict[str, Any]`` (a repeated
``KEY=VALUE`` flag, values parsed as JSON). Field metadata ``{"flag": "--name"}`` renames a flag.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import re
import textwrap
import types
import typing
from collections.abc import Iterable
from typing import Any

__all__ = ["add_fields", "check_fields", "field_docs", "given_fields", "key_values"]


def check_fields(cls: type, data: dict[str, Any]) -> None:
    """Raise ``ValueError`` when ``data`` has keys that are not fields of dataclass ``cls``."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(
            f"unknown {cls.__qualname__} field(s) {unknown}; known fields: {sorted(known)}"
        )


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of dataclass ``cls`` (and of its dataclass bases)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0]
        assert isinstance(body, ast.ClassDef)
        for node, after in zip(body.body, body.body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def _plain(doc: str) -> str:
    """A docstring as one line of plain help text (reST roles and literals unwrapped)."""
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", doc)
    text = text.replace("``", "")
    return " ".join(text.split()).replace("%", "%%")


def key_values(items: Iterable[str] | None, flag: str) -> dict[str, Any]:
    """``KEY=VALUE`` strings as a dict (values parsed as JSON where they parse, else strings;
    ``-`` in keys read as ``_``); ``SystemExit`` naming ``flag`` for a malformed item."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key.replace("-", "_")] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.replace("-", "_")] = raw
    return out


def _unwrap_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def flag_of(field: dataclasses.Field[Any]) -> str:
    """The command-line flag of ``field``."""
    return str(field.metadata.get("flag", "--" + field.name.replace("_", "-")))


def add_fields(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    skip: Iterable[str] = (),
) -> None:
    """Add one flag per field of dataclass ``cls`` (but ``skip``) to ``parser``."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    skipped = set(skip)
    for field in dataclasses.fields(cls):
        if field.name in skipped:
            continue
        flag = flag_of(field)
        tp = _unwrap_optional(hints[field.name])
        default: Any = field.default
        if field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        doc = _plain(docs.get(field.name, ""))
        kwargs: dict[str, Any] = {"dest": field.name, "default": argparse.SUPPRESS}
        if typing.get_origin(tp) is dict:
            parser.add_argument(
                flag,
                action="append",
                metavar="KEY=VALUE",
                help=f"{doc} (repeatable; values as JSON)",
                **kwargs,
            )
            continue
        if tp is bool:
            if "flag" in field.metadata:
                kwargs.update(action="store_const", const=not default)
                help_text = f"{doc} (sets {field.name} = {not default})"
            else:
                kwargs.update(action=argparse.BooleanOptionalAction)
                help_text = f"{doc} (default: {default})"
            parser.add_argument(flag, help=help_text, **kwargs)
            continue
        if typing.get_origin(tp) is typing.Literal:
            kwargs.update(choices=list(typing.get_args(tp)), type=str)
        elif tp in (int, float, str):
            kwargs.update(type=tp, metavar=field.name.upper())
        else:
            raise TypeError(f"{cls.__name__}.{field.name}: no flag for type {tp!r}")
        shown = "" if default is None else f" (default: {default})"
        parser.add_argument(flag, help=doc + shown, **kwargs)


def given_fields(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The fields of dataclass ``cls`` that the parsed ``args`` set (``KEY=VALUE`` lists of
    dict fields parsed into dicts)."""
    hints = typing.get_type_hints(cls)
    out: dict[str, Any] = {}
    for field in dataclasses.fields(cls):
        if not hasattr(args, field.name):
            continue
        value = getattr(args, field.name)
        if typing.get_origin(_unwrap_optional(hints[field.name])) is dict:
            value = key_values(value, flag_of(field))
        out[field.name] = value
    return out
