"""The one-line result summaries and the unit-scale warning."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest
from helpers import no_soibag_warning

from soibag._format import summary_repr, summary_value
from soibag._validate import warn_length_scale
from soibag.errors import SoibagWarning, UnitsWarning


@dataclass(frozen=True, repr=False)
class _Result:
    x: np.ndarray
    success: bool
    cost: float
    name: str
    path: list[int] = field(default_factory=list)
    hidden: int = field(default=0, repr=False)

    __repr__ = summary_repr


def test_summary_repr_is_one_short_line() -> None:
    r = _Result(np.zeros((300, 32, 3)), True, 1.23456789, "cbirrt", [1, 2, 3], 7)
    text = repr(r)
    assert text == (
        "_Result(x=array(300, 32, 3), success=True, cost=1.235, name='cbirrt', path=[3 items])"
    )
    assert "\n" not in text and "hidden" not in text


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (np.arange(4.0), "array(4)"),
        (np.float64(2.0), "2"),
        (np.array(0.5), "0.5"),
        (None, "None"),
        ({"a": 1}, "{1 items}"),
        ("x" * 100, "'" + "x" * 36 + "...'"),
    ],
)
def test_summary_value(value: object, expected: str) -> None:
    assert summary_value(value) == expected


def test_warn_length_scale() -> None:
    assert issubclass(UnitsWarning, SoibagWarning) and issubclass(UnitsWarning, UserWarning)
    with no_soibag_warning():
        warn_length_scale(0.68, "perimeter")
    with pytest.warns(UnitsWarning, match="millimetres") as rec:
        warn_length_scale(680.0, "perimeter")
    assert len(rec) == 1 and str(rec[0].message).startswith("perimeter = 680 m")
    assert "5 m" in str(rec[0].message)  # the plausible range's bound
    with pytest.warns(UnitsWarning, match="far smaller"):
        warn_length_scale(np.array([[0.0, 1e-5, np.nan]]), "x")
    with no_soibag_warning():
        warn_length_scale(np.array([np.nan]), "x")
        warn_length_scale(0.0, "x")


def test_units_warning_points_at_the_users_call() -> None:
    """However deep in the library it arises, the warning names the caller's line."""
    from soibag.ellipse_fit import bagging_soi
    from soibag.objects import catalogue

    v = catalogue()["coffee_box"].bottom_vertices()
    with pytest.warns(UnitsWarning) as rec:
        line = sys._getframe().f_lineno + 1
        soi = bagging_soi(v * 1000.0, 680.0, 32)
    assert soi.success  # it still runs: the warning is what tells the user
    texts = [str(w.message) for w in rec]
    assert any(t.startswith("perimeter = 680 m") and "millimetres" in t for t in texts)
    assert any(t.startswith("the extent of vertices = 100 m") for t in texts)
    assert {(w.filename, w.lineno) for w in rec} == {(__file__, line)}
    with no_soibag_warning():
        bagging_soi(v, 0.68, 32)


def test_units_warning_is_shown_by_default() -> None:
    """In a fresh interpreter with the default filters, the warning reaches stderr."""
    code = (
        "from soibag.objects import catalogue\n"
        "from soibag.ellipse_fit import bagging_soi\n"
        "bagging_soi(catalogue()['coffee_box'].bottom_vertices() * 1000, 680, 32)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "<string>:3: UnitsWarning: perimeter = 680 m is far larger than a bag" in out.stderr
