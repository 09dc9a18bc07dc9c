"""The control seam: what every shape controller returns and how controllers are found.

A *shape controller* maps the tracked rim ``x_t`` (n_x, 3), the deformation Jacobian
estimate ``Ĵ_t`` (3 n_x, 12) of eq4/eq41 and the next ``h`` waypoints of the planned path
``G`` (h, n_x, 3) to the arm command ``u_t`` (12,) of eq4.  This module sits below every
controller: :class:`~soibag.mpc.ShapeMPC` (eq42–eq45) and the Table 2 baselines
:class:`~soibag.servo.IBVSController` and :class:`~soibag.servo.SSVSController` all
implement :class:`ShapeController` (the MPC returns :class:`MPCSolution`, the servo laws
their own :class:`~soibag.servo.ServoSolution`), and none of them
imports another.

The pipeline looks controllers up by name in a registry that users can add to::

    from soibag.control import register_controller, make_controller

    register_controller("mine", MyController)          # MyController(n_x, **options)
    ctrl = make_controller("mine", 32, gain=0.3)

The built-in names (``"mpc"``, ``"ibvs"``, ``"ssvs"``) are registered as lazy
``"module:attribute"`` strings resolved with :mod:`importlib` on first use, so this module
imports none of the controllers (imports run one way, down the layers).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_array, check_finite_scalar, check_int

__all__ = [
    "CONTROLLER_MEMBERS",
    "DEFAULT_U_MAX",
    "ControllerSolution",
    "MPCSolution",
    "ShapeController",
    "as_command_bound",
    "available_controllers",
    "check_controller",
    "make_controller",
    "register_controller",
    "target_window",
    "unregister_controller",
]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

#: Default command bound of every built-in controller, per control period: 5 mm on each
#: position coordinate and 0.05 rad on each rotation-vector coordinate, for both arms
#: (``[p_L, φ_L, p_R, φ_R]``).
DEFAULT_U_MAX: tuple[float, ...] = (0.005,) * 3 + (0.05,) * 3 + (0.005,) * 3 + (0.05,) * 3


def as_command_bound(u_max: object, name: str = "u_max") -> FloatArray:
    """A command bound given as a scalar or 12 values, as a positive ``(12,)`` array.

    Parameters
    ----------
    u_max : float or array_like of 12 float
        ``|u_k| ≤ u_max[k]`` per command entry, metres (positions) and radians (rotation
        vectors) per control period; a scalar applies to all 12 entries.
    name : str, optional
        Argument name used in error messages.

    Returns
    -------
    ndarray, shape (12,)
        A new array.

    Raises
    ------
    ValueError
        Not 12 values, not finite, or not positive.
    """
    arr = np.asarray(u_max, dtype=np.float64) if not isinstance(u_max, np.ndarray) else u_max
    if arr.ndim == 0:
        out = np.full(12, check_finite_scalar(u_max, name))
    else:
        out = check_array(arr, name, shape=(12,)).copy()
    if np.any(out <= 0.0):
        raise ValueError(f"{name} must be positive, got {out.tolist()}")
    return out


@dataclass(frozen=True, eq=False, repr=False)
class MPCSolution:
    """One controller solve: the command to send now and what the controller expects.

    Attributes
    ----------
    u : ndarray, shape (12,)
        The command ``u_t`` to apply now (eq45): ``[Δp_L, Δφ_L, Δp_R, Δφ_R]``, metres and
        radians per control period.  Always finite and within the controller's bounds.
    u_seq : ndarray, shape (h, 12)
        The planned commands ``ū_t`` of eq42 over the horizon (row 0 is ``u``).  One-step
        servo laws fill rows 1… with zeros.
    predicted : ndarray, shape (h, n_x, 3)
        The predicted rims ``x_{t+i|t} = x_t + Ĵ Σ_{j≤i} u_{t+j-1|t}`` (eq43), metres.
    cost : float
        The controller's objective at ``u_seq`` (eq44 for the MPC, including its constant
        term; each controller documents its own), square metres for the shape terms.
    status : str
        ``"optimal"`` (the KKT conditions hold to tolerance), ``"closed_form"`` (a servo
        law, nothing iterative), ``"iteration_limit"`` or ``"time_limit"`` (a budget ran
        out; ``u`` is still feasible and no worse than the warm start), or a solver's own
        status string for the cvxpy reference backend.
    solve_time_s : float
        Wall-clock time of the solve, seconds (validation included).
    iterations : int
        Iterations of the solver (0 for a closed-form law).
    success : bool
        Whether ``status`` means the problem was solved to tolerance.
    """

    u: FloatArray
    u_seq: FloatArray
    predicted: FloatArray
    cost: float
    status: str
    solve_time_s: float
    iterations: int = 0
    success: bool = True

    __repr__ = summary_repr


class ControllerSolution(Protocol):
    """What every controller's ``solve`` returns (:class:`MPCSolution`, the servo laws'
    :class:`~soibag.servo.ServoSolution`, a user's own type with these attributes).

    Attributes
    ----------
    u : ndarray, shape (12,)
        The command to apply now, m and rad per control period.
    status : str
        The solver's status (``"optimal"``, ``"closed_form"``, ...).
    """

    @property
    def u(self) -> FloatArray:
        """The command to apply now, shape (12,)."""
        ...

    @property
    def status(self) -> str:
        """The solver's status."""
        ...


@runtime_checkable
class ShapeController(Protocol):
    """Anything that turns the rim, the Jacobian and the next waypoints into a command.

    The closed loop (:class:`soibag.loop.BaggingController`) uses exactly these members
    and refuses, when it is built, a controller that lacks one.

    Attributes
    ----------
    horizon : int
        The number of waypoints ``h`` ≥ 1 it wants in ``targets``.
    follows_path : bool
        True for a controller that follows the planned path ``G`` (our supervisor
        paces targets along it); False for a servo law driven to static goals (the
        servo supervisor hands it ``x†``, then ``x*``).
    """

    @property
    def horizon(self) -> int:
        """Targets per solve."""
        ...

    @property
    def follows_path(self) -> bool:
        """Whether the controller follows ``G`` (else static goals)."""
        ...

    def reset(self) -> None:
        """Forget any warm start (called after each (re-)plan)."""
        ...

    def solve(self, x: ArrayLike, J: ArrayLike, targets: ArrayLike) -> ControllerSolution:
        """Compute the command for this control period.

        Parameters
        ----------
        x : array_like, shape (n_x, 3)
            The current rim estimate ``x_t``, metres.
        J : array_like, shape (3 n_x, 12)
            The deformation Jacobian estimate ``Ĵ_t`` (eq41): rim displacement (flat,
            row-major) per unit pose increment.
        targets : array_like, shape (h, n_x, 3)
            The waypoints ``G_{t+1} … G_{t+h}``, metres (eq44's ``x̄*_t``).

        Returns
        -------
        ControllerSolution
        """
        ...


#: The members of :class:`ShapeController`, what the loop uses of a controller.
CONTROLLER_MEMBERS: tuple[str, ...] = ("solve", "reset", "horizon", "follows_path")


def check_controller(ctrl: object) -> None:
    """Refuse an object that does not implement :class:`ShapeController`.

    Parameters
    ----------
    ctrl : object
        A controller.

    Raises
    ------
    TypeError
        A member of :data:`CONTROLLER_MEMBERS` is missing (the message names each), not
        callable, or of the wrong type (``horizon`` an int ≥ 1, ``follows_path`` a bool).
    """
    missing = [m for m in CONTROLLER_MEMBERS if not hasattr(ctrl, m)]
    if missing:
        raise TypeError(
            f"controller {type(ctrl).__name__} does not implement the ShapeController "
            f"protocol: missing {', '.join(missing)}"
        )
    for m in ("solve", "reset"):
        if not callable(getattr(ctrl, m)):
            raise TypeError(f"controller {type(ctrl).__name__}: {m} must be callable")
    h = getattr(ctrl, "horizon")  # noqa: B009 - ctrl is any object here
    if isinstance(h, bool) or not isinstance(h, int) or h < 1:
        raise TypeError(f"controller {type(ctrl).__name__}: horizon must be an int >= 1, got {h!r}")
    if not isinstance(getattr(ctrl, "follows_path"), bool):  # noqa: B009
        raise TypeError(f"controller {type(ctrl).__name__}: follows_path must be a bool")


#: Built-in controllers, name -> "module:attribute" (resolved on use, never at import).
_BUILTIN: Mapping[str, str] = {
    "mpc": "soibag.mpc:ShapeMPC",
    "ibvs": "soibag.servo:IBVSController",
    "ssvs": "soibag.servo:SSVSController",
}

#: The registry: name -> factory or lazy "module:attribute" string.  The one piece of
#: module state here, on purpose: it is how users plug their controllers into the pipeline.
_REGISTRY: dict[str, Callable[..., Any] | str] = dict(_BUILTIN)


def register_controller(
    name: str, factory: Callable[..., Any] | str, *, overwrite: bool = False
) -> None:
    """Make a controller available to :func:`make_controller` (and the pipeline) by name.

    Parameters
    ----------
    name : str
        The name, a non-empty string (for example ``"my_mpc"``).
    factory : callable or str
        Called as ``factory(n_x, **options)`` and returning a :class:`ShapeController`
        (a class works), or a lazy ``"package.module:attribute"`` string naming one,
        imported only when the controller is first made.
    overwrite : bool, optional
        Replace an existing registration of ``name`` (built-ins included).  Without it,
        registering a taken name raises.

    Raises
    ------
    ValueError
        An empty name, a taken name without ``overwrite``, or a string factory that is not
        of the form ``"module:attribute"``.
    TypeError
        A factory that is neither callable nor a string.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    if isinstance(factory, str):
        module, sep, attr = factory.partition(":")
        if not sep or not module or not attr:
            raise ValueError(f"factory string must be 'module:attribute', got {factory!r}")
    elif not callable(factory):
        raise TypeError(f"factory must be callable or a 'module:attribute' string, got {factory!r}")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"controller {name!r} is already registered (pass overwrite=True)")
    _REGISTRY[name] = factory
    logger.debug("registered controller %r", name)


def unregister_controller(name: str) -> None:
    """Remove a registration (for example a test's, or a built-in to forbid it).

    Parameters
    ----------
    name : str
        A registered name.

    Raises
    ------
    ValueError
        The name is not registered (the message lists the known ones).
    """
    if name not in _REGISTRY:
        raise ValueError(
            f"unknown controller {name!r}; known: {', '.join(available_controllers())}"
        )
    del _REGISTRY[name]


def available_controllers() -> tuple[str, ...]:
    """The registered controller names, sorted.

    Returns
    -------
    tuple of str
    """
    return tuple(sorted(_REGISTRY))


def _resolve(name: str) -> Callable[..., Any]:
    entry = _REGISTRY[name]
    if isinstance(entry, str):
        module, _, attr = entry.partition(":")
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        if not callable(obj):
            raise TypeError(f"controller {name!r}: {entry!r} is not callable")
        return obj  # type: ignore[no-any-return]
    return entry


def make_controller(name: str, n_x: int, **options: Any) -> ShapeController:
    """Build a registered controller.

    Parameters
    ----------
    name : str
        A name from :func:`available_controllers` (``"mpc"``, ``"ibvs"``, ``"ssvs"`` or
        one added with :func:`register_controller`).
    n_x : int
        Number of rim keypoints.
    **options
        Passed to the factory (for ``"mpc"``: :class:`~soibag.mpc.MPCConfig` fields or
        ``config=``; for the servo laws their keyword arguments).

    Returns
    -------
    ShapeController

    Raises
    ------
    ValueError
        An unknown name (the message lists the known ones), or bad options.
    TypeError
        The factory did not return a :class:`ShapeController`.
    """
    if name not in _REGISTRY:
        raise ValueError(
            f"unknown controller {name!r}; known: {', '.join(available_controllers())}"
        )
    n_x = check_int(n_x, "n_x", minimum=3)
    controller = _resolve(name)(n_x, **options)
    try:
        check_controller(controller)
    except TypeError as exc:
        raise TypeError(f"controller {name!r} factory returned: {exc}") from None
    return controller  # type: ignore[no-any-return]


def target_window(waypoints: ArrayLike, index: int, horizon: int) -> FloatArray:
    """The targets ``x̄*_t = [G_{t+1}, …, G_{t+h}]`` of eq44, padded at the path's end.

    Parameters
    ----------
    waypoints : array_like, shape (K, n_x, 3)
        The planned path ``G``, metres.
    index : int
        The current waypoint index ``t`` (0 ≤ index < K).
    horizon : int
        ``h`` ≥ 1.

    Returns
    -------
    ndarray, shape (h, n_x, 3)
        Rows ``G[index+1] … G[index+h]``, each index clipped to ``K − 1`` (the goal is
        repeated once the path runs out).
    """
    path = check_array(waypoints, "waypoints", shape=(None, None, 3))
    if path.shape[0] < 1 or path.shape[1] < 1:
        raise ValueError(f"waypoints must hold at least one rim, got shape {path.shape}")
    k = path.shape[0]
    index = check_int(index, "index", minimum=0)
    if index >= k:
        raise ValueError(f"index must be below the number of waypoints {k}, got {index}")
    horizon = check_int(horizon, "horizon", minimum=1)
    rows = np.minimum(np.arange(index + 1, index + 1 + horizon), k - 1)
    out: FloatArray = path[rows].copy()
    return out
