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


def _loop_norm2_sum(a: np.ndarray) -> float:
    return _SUM(a) + 1.0  # calls another Kernel by its global name


_NORM2_PLUS_ONE = Kernel(_loop_norm2_sum)


@pytest.mark.skipif(not numba_available(), reason="numba (the fast extra) is not installed")
def test_kernel_calls_kernel_by_global_name() -> None:
    x = np.arange(4.0)
    # compiled against the helper's compiled form; the reference is the closed form
    assert _NORM2_PLUS_ONE(x) == pytest.approx(float(x @ x) + 1.0, rel=0, abs=0)
    assert _SUM.py_func is _loop_sum  # the helper's own function is untouched
    assert _NORM2_PLUS_ONE.py_func(x) == pytest.approx(15.0, rel=0, abs=0)
