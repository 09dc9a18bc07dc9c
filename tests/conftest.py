"""Shared test setup."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def _compiled_engines_ready() -> None:
    """Compile (or load from numba's cache) the compiled engines once, up front.

    The first use of a numba engine in a process compiles its kernels; inside a test with
    a deadline (hypothesis) or a timed loop that would count against the test.
    """
    from soibag.accel import numba_available
    from soibag.pipeline import prepare_engines

    if numba_available():
        prepare_engines("numba")
