"""cdl.spec: variable metadata validation and round trips."""

from __future__ import annotations

import json

import pytest

from cdl.spec import ActionSpec, Variable, VariableSpec


def make_spec() -> VariableSpec:
    return VariableSpec(
        [Variable("obj0.color", "categorical", 5), Variable("obj0.x", "continuous")],
        ActionSpec("discrete", 10),
    )


def test_round_trip_through_json() -> None:
    spec = make_spec()
    again = VariableSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec
    assert again.names == ("obj0.color", "obj0.x")
    assert again.graph_column_names == ("obj0.color", "obj0.x", "action")


def test_input_sizes() -> None:
    spec = make_spec()
    assert [v.input_size for v in spec] == [5, 1]
    assert spec.action.input_size == 10
    assert len(spec) == 2 and spec[0].is_categorical and not spec[1].is_categorical


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: Variable("c", "categorical", 1), "num_classes >= 2"),
        (lambda: Variable("x", "continuous", 3), "num_classes == 0"),
        (lambda: Variable("x", "real"), "kind"),  # type: ignore[arg-type]
        (lambda: ActionSpec("discrete", 0), "n must be >= 1"),
        (lambda: ActionSpec("mixed", 2), "action kind"),  # type: ignore[arg-type]
        (lambda: VariableSpec([], ActionSpec("discrete", 2)), "at least one"),
    ],
)
def test_invalid_specs_raise(build: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()  # type: ignore[operator]
