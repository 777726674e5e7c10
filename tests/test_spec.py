"""cdl.spec: variable metadata validation and round trips."""

from __future__ import annotations

import json

import numpy as np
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


def test_action_sample_is_uniform_within_the_bounds() -> None:
    from scipy import stats

    rng = np.random.default_rng(0)
    discrete = ActionSpec("discrete", 7).sample(rng, 7000)
    assert discrete.shape == (7000,) and discrete.dtype == np.int64
    assert stats.chisquare(np.bincount(discrete, minlength=7)).pvalue > 1e-3
    continuous = ActionSpec("continuous", 3, low=-0.5, high=2.0).sample(rng, 5000)
    assert continuous.shape == (5000, 3) and continuous.dtype == np.float32
    assert continuous.min() >= -0.5 and continuous.max() <= 2.0
    for column in continuous.T:  # Kolmogorov-Smirnov against U(-0.5, 2.0)
        assert stats.kstest(column, stats.uniform(-0.5, 2.5).cdf).pvalue > 1e-3
    # The same stream gives the same draws.
    again = ActionSpec("discrete", 7).sample(np.random.default_rng(0), 7000)
    np.testing.assert_array_equal(discrete, again)
