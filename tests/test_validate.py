"""The shared validators, in particular their fast paths (plain float, int, float64 array).

The fast paths must accept and reject exactly what the general paths do: each case is
checked against the answer of the general path (a subclass or a converted value takes it).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from soibag._validate import (
    check_array,
    check_finite_scalar,
    check_int,
    check_positive,
    check_weights,
)


class _Real(float):
    """A float subclass: never on the fast path."""


@pytest.mark.parametrize("value", [0.5, -3.0, 0.0, 1e300])
def test_finite_scalar_fast_path_matches_the_general_one(value: float) -> None:
    out = check_finite_scalar(value, "v")
    assert type(out) is float and out == value
    assert check_finite_scalar(_Real(value), "v") == out
    assert check_finite_scalar(np.float64(value), "v") == out


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_finite_scalar_rejects_non_finite_floats(value: float) -> None:
    for v in (value, _Real(value), np.float64(value)):
        with pytest.raises(ValueError, match=r"\bv\b must be finite"):
            check_finite_scalar(v, "v")


def test_finite_scalar_and_positive_reject_bools_and_strings() -> None:
    for bad in (True, "1.0", None):
        with pytest.raises(TypeError, match=r"\bv\b"):
            check_finite_scalar(bad, "v")
    with pytest.raises(ValueError, match="positive"):
        check_positive(0.0, "v")
    with pytest.raises(ValueError, match="non-negative"):
        check_positive(-1e-300, "v", allow_zero=True)
    assert check_positive(0.0, "v", allow_zero=True) == 0.0


def test_int_fast_path_matches_the_general_one() -> None:
    assert check_int(7, "k") == 7 and type(check_int(7, "k")) is int
    assert check_int(np.int64(7), "k") == 7
    with pytest.raises(ValueError, match="at least 8, got 7"):
        check_int(7, "k", minimum=8)
    with pytest.raises(ValueError, match="at least 8, got 7"):
        check_int(np.int64(7), "k", minimum=8)
    for bad in (True, 7.0, "7"):
        with pytest.raises(TypeError, match=r"\bk\b must be an integer"):
            check_int(bad, "k")


def test_array_fast_path_returns_float64_arrays_as_they_are() -> None:
    a = np.arange(6.0).reshape(2, 3)
    assert check_array(a, "a", shape=(None, 3)) is a
    # other dtypes and array-likes are converted (the general path)
    ints = check_array(np.arange(6).reshape(2, 3), "a", shape=(2, 3))
    assert ints.dtype == np.float64
    np.testing.assert_array_equal(ints, a)
    np.testing.assert_array_equal(check_array(a.tolist(), "a", shape=(2, 3)), a)
    with pytest.raises(TypeError, match="real numbers"):
        check_array(a.astype(complex), "a", shape=(2, 3))


def test_array_fast_path_still_checks_shape_and_finiteness() -> None:
    a = np.arange(6.0).reshape(2, 3)
    with pytest.raises(ValueError, match=r"a must have shape \(N, 2\), got \(2, 3\)"):
        check_array(a, "a", shape=(None, 2))
    bad = a.copy()
    bad[1, 2] = math.nan
    with pytest.raises(ValueError, match="a contains NaN"):
        check_array(bad, "a", shape=(2, 3))
    bad[1, 2] = math.inf
    with pytest.raises(ValueError, match="a contains NaN"):
        check_array(bad, "a", shape=(2, 3))
    assert check_array(bad, "a", shape=(2, 3), finite=False) is bad


def test_check_weights() -> None:
    assert check_weights(None, 3) is None
    out = check_weights([1, 0, 2], 3)
    assert out is not None and out.dtype == np.float64
    np.testing.assert_array_equal(out, [1.0, 0.0, 2.0])
    np.testing.assert_array_equal(check_weights(np.zeros(2), 2), [0.0, 0.0])  # zero sum allowed
    with pytest.raises(ValueError, match="weights must be non-negative and not all zero"):
        check_weights(np.zeros(2), 2, nonzero=True)
    with pytest.raises(ValueError, match=r"^w must be non-negative$"):
        check_weights([1.0, -1e-9], 2, name="w")
    with pytest.raises(ValueError, match="weights"):
        check_weights([1.0, 2.0], 3)
    with pytest.raises(ValueError, match="weights"):
        check_weights([1.0, np.nan], 2)
