"""Optional compiled kernels: the ``fast`` extra (numba).

soibag's core needs numpy and scipy only.  A few hot kernels — called thousands of times
per plan or once per 8 ms control period, on arrays of a few hundred entries, where the
~1 µs per numpy call rather than the arithmetic sets the time — also exist as plain
loops compiled by `numba <https://numba.pydata.org>`_ when it is installed
(``pip install "soibag[fast]"``).  A function that has such a kernel takes
``engine="auto" | "numpy" | "numba"``:

* ``"numpy"`` — the vectorised implementation, always available;
* ``"numba"`` — the compiled kernel; :class:`ModuleNotFoundError` (naming the extra) when
  numba is not installed;
* ``"auto"`` (the default) — ``"numba"`` when numba can be imported, else ``"numpy"``.

Both engines run the same algorithm (same iterations, same decisions); their results
agree to rounding, which each module's tests check.  Nothing here is imported at
``import soibag`` time: numba is imported, and a kernel compiled, the first time a
``"numba"`` engine is used (compiled kernels are cached on disk by numba, next to the
source, when that directory is writable).

This module is the one home of that machinery: :data:`ENGINES`, :func:`numba_available`,
:func:`resolve_engine` and :class:`Kernel`.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import logging
import threading
import types
from collections.abc import Callable
from typing import Any

__all__ = ["ENGINES", "Kernel", "numba_available", "resolve_engine"]

_LOG = logging.getLogger(__name__)

#: The names an ``engine`` argument accepts.
ENGINES: tuple[str, ...] = ("auto", "numpy", "numba")


@functools.cache
def numba_available() -> bool:
    """Whether numba can be imported (looked up once per process).

    Returns
    -------
    bool
        True when ``import numba`` succeeds.  A numba that is installed but fails to
        import (for example built for another numpy) counts as absent, with a WARNING
        log naming the error.
    """
    if importlib.util.find_spec("numba") is None:
        return False
    try:
        importlib.import_module("numba")
    except Exception as exc:  # an installed but broken numba must not break soibag
        _LOG.warning("numba is installed but failed to import (%s); using numpy", exc)
        return False
    return True


def resolve_engine(engine: str, name: str = "engine") -> str:
    """The engine that runs: ``"numpy"`` or ``"numba"``.

    Parameters
    ----------
    engine : {"auto", "numpy", "numba"}
        The requested engine (see the module notes).
    name : str, optional
        The argument's name, for error messages.

    Returns
    -------
    str
        ``"numba"`` for ``"numba"``, and for ``"auto"`` when :func:`numba_available`;
        ``"numpy"`` otherwise.

    Raises
    ------
    ValueError
        ``engine`` is not one of :data:`ENGINES`.
    ModuleNotFoundError
        ``engine="numba"`` and numba cannot be imported.
    """
    if not isinstance(engine, str) or engine not in ENGINES:
        raise ValueError(f"{name} must be one of {ENGINES}, got {engine!r}")
    if engine == "numpy":
        return "numpy"
    if numba_available():
        return "numba"
    if engine == "numba":
        raise ModuleNotFoundError(
            f"{name}='numba' needs numba: pip install 'soibag[fast]' (or use {name}='auto')",
            name="numba",
        )
    return "numpy"


class Kernel:
    """A plain-Python loop function, compiled by numba on its first call.

    Parameters
    ----------
    func : callable
        The kernel, written in the subset of Python and numpy that ``numba.njit``
        compiles (loops over float64 arrays, scalars, tuples).  It stays callable
        uncompiled as :attr:`py_func` (for tests on small inputs: slow, same results).
    cache : bool, optional
        Let numba cache the machine code on disk (default True).

    Notes
    -----
    Calling a :class:`Kernel` compiles ``func`` with ``numba.njit(cache=cache,
    nogil=True)`` once (thread-safe) and then calls the compiled function.  A kernel may
    call other kernels through module-level names: the :class:`Kernel` objects among
    ``func``'s globals are compiled too and called compiled (each as a function of its
    own, which keeps numba's compile time linear in the code; numba cannot take a
    compiled function as an argument without a large cost per call).  It raises
    :class:`ModuleNotFoundError` when numba is absent: callers choose the engine with
    :func:`resolve_engine` first.  Kernels are meant to be module-level constants; the
    compiled function is the only state they hold.
    """

    def __init__(self, func: Callable[..., Any], *, cache: bool = True) -> None:
        if not callable(func):
            raise TypeError(f"func must be callable, got {type(func).__name__}")
        self.py_func = func
        self._cache = bool(cache)
        self._compiled: Callable[..., Any] | None = None
        self._lock = threading.Lock()
        functools.update_wrapper(self, func)

    @property
    def compiled(self) -> Callable[..., Any]:
        """The numba dispatcher of :attr:`py_func` (compiled on first access)."""
        fn = self._compiled
        if fn is None:
            with self._lock:
                fn = self._compiled
                if fn is None:
                    if not numba_available():
                        raise ModuleNotFoundError(
                            "compiled kernels need numba: pip install 'soibag[fast]'",
                            name="numba",
                        )
                    numba = importlib.import_module("numba")
                    fn = numba.njit(cache=self._cache, nogil=True)(self._resolved())
                    self._compiled = fn
        return fn

    def _resolved(self) -> Callable[..., Any]:
        """:attr:`py_func` with the kernels it names as globals replaced by their compiled form."""
        func = self.py_func
        if not isinstance(func, types.FunctionType):
            return func
        glob = func.__globals__
        deps = {
            name: dep.compiled
            for name in func.__code__.co_names
            if isinstance(dep := glob.get(name), Kernel)
        }
        if not deps:
            return func
        out = types.FunctionType(
            func.__code__, {**glob, **deps}, func.__name__, func.__defaults__, func.__closure__
        )
        out.__qualname__ = func.__qualname__
        out.__module__ = func.__module__
        out.__doc__ = func.__doc__
        out.__kwdefaults__ = func.__kwdefaults__
        return out

    def __call__(self, *args: Any) -> Any:
        fn = self._compiled
        if fn is None:
            fn = self.compiled
        return fn(*args)

    def __repr__(self) -> str:
        state = "compiled" if self._compiled is not None else "not compiled"
        return f"Kernel({self.py_func.__qualname__}, {state})"
