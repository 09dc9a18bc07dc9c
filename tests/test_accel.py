"""soibag.accel: engine names, the numba lookup and the lazily compiled Kernel."""

from __future__ import annotations

import numpy as np
import pytest

from soibag import accel
from soibag.accel import ENGINES, Kernel, numba_available, resolve_engine


def _loop_sum(a: np.ndarray) -> float:
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i]
    return s


_SUM = Kernel(_loop_sum)


def _loop_sum_twice(a: np.ndarray) -> float:
    return float(_SUM(a) + _SUM(a))  # another kernel, called by its module-level name


_TWICE = Kernel(_loop_sum_twice)


def test_engine_names() -> None:
    assert ENGINES == ("auto", "numpy", "numba")
    assert resolve_engine("numpy") == "numpy"
    expected = "numba" if numba_available() else "numpy"
    assert resolve_engine("auto") == expected


@pytest.mark.parametrize("bad", ["", "NUMBA", "cuda", None, 3])
def test_unknown_engine_raises(bad: object) -> None:
    with pytest.raises(ValueError, match="solver must be one of"):
        resolve_engine(bad, "solver")  # type: ignore[arg-type]


def test_missing_numba(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(accel, "numba_available", lambda: False)
    assert resolve_engine("auto") == "numpy"
    with pytest.raises(ModuleNotFoundError, match=r"soibag\[fast\]"):
        resolve_engine("numba")
    k = Kernel(_loop_sum)
    with pytest.raises(ModuleNotFoundError, match="numba"):
        k(np.ones(3))
    assert "not compiled" in repr(k)


def test_kernel_rejects_non_callable() -> None:
    with pytest.raises(TypeError, match="callable"):
        Kernel(3)  # type: ignore[arg-type]


def test_py_func_runs_uncompiled() -> None:
    x = np.arange(5.0)
    assert _SUM.py_func(x) == pytest.approx(float(x @ x), rel=0, abs=0)
    assert _SUM.__name__ == "_loop_sum"


@pytest.mark.skipif(not numba_available(), reason="numba (the fast extra) is not installed")
def test_compiled_kernel_matches_python() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=257)
    assert _SUM(x) == pytest.approx(_SUM.py_func(x), rel=1e-14)
    assert "compiled" in repr(_SUM) and "not" not in repr(_SUM)
    assert _SUM.compiled is _SUM.compiled  # compiled once


@pytest.mark.skipif(not numba_available(), reason="numba (the fast extra) is not installed")
def test_kernel_calls_another_kernel_compiled() -> None:
    x = np.random.default_rng(1).normal(size=31)
    assert _TWICE(x) == pytest.approx(2.0 * _SUM.py_func(x), rel=1e-14)
    assert _TWICE.py_func(x) == pytest.approx(_TWICE(x), rel=1e-15)
    assert "compiled" in repr(_SUM) and "not" not in repr(_SUM)  # compiled on the way
    assert _TWICE.py_func.__globals__["_SUM"] is _SUM  # the module itself is left alone
