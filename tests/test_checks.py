"""cdrloa.util.checks: one meaning of number, integer and positive for every caller."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdrloa.util import checks
from cdrloa.world.scenario import ScenarioError


@pytest.mark.parametrize("value", [True, False, np.bool_(True), "0.5", "1", None, [1.0], b"1"])
def test_bools_strings_and_containers_are_never_numbers(value):
    for check in (checks.number, checks.positive, checks.non_negative):
        with pytest.raises(ValueError, match=r"^x = .* must be a number$"):
            check("x", value)


@pytest.mark.parametrize("value", [1, 2.5, np.float32(0.5), np.int64(3), np.float64(1e300)])
def test_numbers_of_every_kind_come_back_as_float(value):
    result = checks.number("x", value)
    assert type(result) is float and result == float(value)


def test_finiteness_and_infinity():
    for bad in (math.nan, math.inf, -math.inf, 10**400):
        with pytest.raises(ValueError, match="must be finite"):
            checks.number("x", bad)
    assert checks.positive("limit", math.inf, allow_inf=True) == math.inf
    with pytest.raises(ValueError, match="limit = nan must be finite or \\+inf"):
        checks.positive("limit", math.nan, allow_inf=True)
    with pytest.raises(ValueError, match="limit = -inf must be finite or \\+inf"):
        checks.positive("limit", -math.inf, allow_inf=True)
    assert math.isnan(checks.number("x", math.nan, finite=False))


def test_signs():
    with pytest.raises(ValueError, match=r"^margin = -0.1 must be >= 0$"):
        checks.non_negative("margin", -0.1)
    assert checks.non_negative("margin", 0) == 0.0
    with pytest.raises(ValueError, match=r"^step = 0.0 must be positive$"):
        checks.positive("step", 0.0)


@pytest.mark.parametrize("value", [True, 2.0, 2.5, "2", math.inf, None])
def test_integers_are_ints_only(value):
    with pytest.raises(ValueError, match=r"must be an integer"):
        checks.integer("n", value)


def test_integer_bounds_and_counts():
    assert checks.integer("n", np.int64(0), minimum=0) == 0
    assert type(checks.count("n", np.int32(3))) is int
    with pytest.raises(ValueError, match=r"^history = -1 must be an integer >= 0$"):
        checks.integer("history", -1, minimum=0)
    with pytest.raises(ValueError, match=r"^width = 0 must be an integer >= 1$"):
        checks.count("width", 0)


def test_the_callers_exception_class_and_a_short_repr():
    with pytest.raises(ScenarioError, match="margin"):
        checks.non_negative("margin", -1.0, error=ScenarioError)
    with pytest.raises(ValueError) as info:
        checks.number("name", "x" * 1000)
    assert len(str(info.value)) < 120
