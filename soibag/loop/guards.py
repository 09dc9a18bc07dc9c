"""What keeps every command safe: saturation, the grasp distance, the grippers' clearance.

* :func:`default_limits` — the loop's default :class:`~soibag.hardware.safety.SafetyLimits`.
* :func:`keep_grasp_distance` — the relative motion that would pull the grasps apart too
  far, taken out (instead of ``saturate``'s scaling of both arms).
* :func:`keep_tools_clear` — the motion that would bring a tool point or a held point
  within a clearance of the object or an obstacle, taken out.
* :class:`CommandGuard` — the three, in order, with the held points carried to the pose.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_positive, check_vector
from soibag.frames import rotvec_matrices
from soibag.hardware.safety import SafetyLimits, saturate
from soibag.loop.fields import config_field, validate_fields

__all__ = [
    "DEFAULT_GRASP_SPREAD",
    "DEFAULT_ROTATION_STEP",
    "DEFAULT_TRANSLATION_STEP",
    "CommandGuard",
    "GuardConfig",
    "default_limits",
    "keep_grasp_distance",
    "keep_tools_clear",
]

FloatArray = NDArray[np.float64]
Surface = Callable[[FloatArray], tuple[FloatArray, FloatArray]]

logger = logging.getLogger(__name__)

#: Default largest translation of each arm per control period, m.
DEFAULT_TRANSLATION_STEP = 0.01
#: Default largest rotation of each arm per control period, rad.
DEFAULT_ROTATION_STEP = 0.05
#: Default largest grasp distance as a fraction of the rim length ``ω``: a rim is torn
#: apart at ``ω/2``, less the spread of real bags' lengths.
DEFAULT_GRASP_SPREAD = 0.45


@dataclass(frozen=True, repr=False)
class GuardConfig:
    """What keeps every command safe: saturation, grasp distance, tool clearance.

    Parameters
    ----------
    limits : SafetyLimits or None, optional
        Saturation of every command (:func:`~soibag.hardware.safety.saturate`); ``None``:
        :func:`~soibag.loop.guards.default_limits` of the task's perimeter.
    tool_clearance : float, optional
        Least distance each arm's tool point (and held points) keeps from the object and
        the scene's obstacles, m (:func:`~soibag.loop.guards.keep_tools_clear`).
    held_points : array_like of shape (2, k, 3), or None, optional
        The rim points each gripper holds (left, then right), in its tool frame at zero
        rotation, m; kept ``tool_clearance`` clear like the tool points.  ``None``: the
        tool points only.
    grasp_margin : float, optional
        A command that would pull the grasps past the limits' ``max_grasp_distance`` is
        cut to this much short of it, m.
    idle_steps : int, optional
        The run ends once every command entry has stayed below ``idle_command`` for this
        many steps, control periods.
    idle_command : float, optional
        The command entry size below which the arms count as idle, m and rad.
    plan_tools : bool, optional
        Plan the rim with the grippers in it (with ``held_points``): each gripper, from
        the keypoint it holds to its tool point, kept ``tool_clearance + plan_margin``
        clear of the scene's obstacle boxes (:func:`~soibag.loop.task.gripper_tools`),
        so the path the plan asks for is one the guard lets the grippers take.
    plan_margin : float, optional
        What the plan keeps beyond ``tool_clearance``, m: room for the controller's
        tracking error, so the guard need not cut the path the plan asks for.
    """

    limits: SafetyLimits | None = None
    tool_clearance: float = config_field(0.01, "m", "nonneg")
    held_points: ArrayLike | None = None
    grasp_margin: float = config_field(1e-4, "m", "positive")
    idle_steps: int = config_field(15, "control periods", "count")
    idle_command: float = config_field(1e-6, "m and rad", "positive")
    plan_tools: bool = config_field(True, "flag", "flag")
    plan_margin: float = config_field(0.01, "m", "nonneg")

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        if self.limits is not None and not isinstance(self.limits, SafetyLimits):
            raise TypeError(
                f"guards.limits must be a SafetyLimits or None, got {type(self.limits).__name__}"
            )
        if self.held_points is not None:
            h = np.asarray(self.held_points, dtype=np.float64)
            if h.ndim != 3 or h.shape[0] != 2 or h.shape[1] < 1 or h.shape[2] != 3:
                raise ValueError(f"guards.held_points (m) must have shape (2, k, 3), got {h.shape}")
            if not np.all(np.isfinite(h)):
                raise ValueError("guards.held_points (m) must be finite")
            held = tuple(tuple(tuple(map(float, q)) for q in g) for g in h)
            object.__setattr__(self, "held_points", held)
        validate_fields(self, "guards")


def default_limits(perimeter: float) -> SafetyLimits:
    """The loop's default saturation for a rim of length ``perimeter``.

    Parameters
    ----------
    perimeter : float
        The rim's length ``ω``, m.

    Returns
    -------
    SafetyLimits
        :data:`DEFAULT_TRANSLATION_STEP` and :data:`DEFAULT_ROTATION_STEP` per step for
        each arm, the grasps at most :data:`DEFAULT_GRASP_SPREAD` ``· ω`` apart.
    """
    return SafetyLimits(
        max_translation_step=DEFAULT_TRANSLATION_STEP,
        max_rotation_step=DEFAULT_ROTATION_STEP,
        max_grasp_distance=DEFAULT_GRASP_SPREAD * check_positive(perimeter, "perimeter (m)"),
    )


def keep_grasp_distance(
    u: FloatArray, poses: FloatArray, max_distance: float, margin: float
) -> FloatArray:
    """Take out of ``u`` the part that would pull the grasps past ``max_distance`` apart.

    ``saturate`` scales *both* translations down until the distance limit holds, which at
    the limit stops the arms altogether (a raise included).  Here only the relative motion
    along the grasp axis is reduced, split equally between the arms, just enough that the
    new distance is ``max_distance − margin``; the rest of the motion is kept.

    Parameters
    ----------
    u : ndarray, shape (12,)
        Command (eq4), m and rad.
    poses : ndarray, shape (12,)
        Current pose ``r``; the grasps are ``r[0:3]`` and ``r[6:9]``, m.
    max_distance : float
        Largest distance between the grasps, m.
    margin : float
        How far short of it a cut command ends, m.

    Returns
    -------
    ndarray, shape (12,)
        ``u`` itself when it keeps the distance, else a cut copy.
    """
    d = poses[6:9] - poses[0:3]
    nd = float(np.linalg.norm(d))
    rel = u[6:9] - u[0:3]
    if nd <= 0.0 or float(np.linalg.norm(d + rel)) <= max_distance:
        return u
    n = d / nd
    along = float(rel @ n)
    perp = rel - along * n
    room = max_distance - margin
    allowed = math.sqrt(max(room * room - float(perp @ perp), 0.0)) - nd
    if along <= allowed:
        return u
    out = u.copy()
    shift = (along - allowed) * n
    out[6:9] -= 0.5 * shift
    out[0:3] += 0.5 * shift
    return out


def keep_tools_clear(
    u: ArrayLike,
    poses: ArrayLike,
    surface: Surface,
    clearance: float,
    *,
    held: ArrayLike | None = None,
) -> FloatArray:
    """Take out of ``u`` the motion that would bring a gripper within ``clearance``.

    Each arm's guarded points are its tool point and, with ``held``, the points of the
    rim it holds, carried rigidly with the gripper: a command moves a point ``q`` of arm
    ``g`` to ``p_g + Δp_g + R(φ_g + Δφ_g) R(φ_g)ᵀ (q − p_g)`` (the pose update of eq4,
    rotation vectors added).  For each point that would end closer than
    ``f = min(clearance, d0)`` to the nearest obstacle (``d0`` its distance now), the
    inward part of its displacement along the outward normal ``n0`` at its current point
    is cut to ``d0 − f`` by changing the arm's translation along ``n0`` (its slide along
    the surface and its rotation are kept).  For a convex obstacle the supporting plane
    at the nearest point bounds the distance from below, so the point ends at least ``f``
    away; should a point still come closer (a non-convex obstacle, two points of one arm
    pulling different ways), that arm stands still — its translation, and with ``held``
    its rotation too — which keeps every ``d0``.

    Parameters
    ----------
    u : array_like, shape (12,)
        Command ``[Δp_L, Δφ_L, Δp_R, Δφ_R]`` (eq4), m and rad.
    poses : array_like, shape (12,)
        Current pose ``r``; the tool points are ``r[0:3]`` and ``r[6:9]``, m.
    surface : callable
        ``surface(points (m, 3)) -> (distance (m,), outward unit normal (m, 3))`` to the
        nearest obstacle, m (for example :meth:`soibag.scene.Scene.signed_distance_and_normal`).
    clearance : float
        Least distance to keep, m (>= 0).
    held : array_like, shape (2, k, 3) or (2, 3), optional
        The rim points each gripper holds (left, then right), in the world now, m.
        ``None`` guards the tool points only.

    Returns
    -------
    ndarray, shape (12,)
        The command with the offending inward motion removed (a new array).

    Raises
    ------
    ValueError
        ``u`` or ``poses`` not 12 finite numbers, ``held`` not finite of shape (2, k, 3)
        or (2, 3), a negative ``clearance``, or a ``surface`` that returns the wrong
        shapes or NaN.
    """
    du = check_vector(u, "u", 12).copy()
    r = check_vector(poses, "poses", 12)
    clearance = check_positive(clearance, "clearance", allow_zero=True)
    tools = np.stack([r[0:3], r[6:9]])
    if held is None:
        pts0, arm = tools, np.array([0, 1])
    else:
        h = np.asarray(held, dtype=np.float64)
        if h.ndim == 2:
            h = h[:, None, :]
        if h.ndim != 3 or h.shape[0] != 2 or h.shape[2] != 3 or not np.all(np.isfinite(h)):
            raise ValueError(f"held must be finite with shape (2, 3) or (2, k, 3), got {h.shape}")
        k = h.shape[1]
        pts0 = np.concatenate([tools, h.reshape(-1, 3)])
        arm = np.concatenate([[0, 1], np.repeat([0, 1], k)])
    lever = pts0 - tools[arm]  # (zero for the tool points)
    m = pts0.shape[0]

    def query(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        d, n = surface(pts)
        d_arr, n_arr = np.asarray(d, dtype=np.float64), np.asarray(n, dtype=np.float64)
        if d_arr.shape != (m,) or n_arr.shape != (m, 3):
            raise ValueError(
                f"surface must return shapes ({m},), ({m}, 3), got {d_arr.shape}, {n_arr.shape}"
            )
        if not (np.all(np.isfinite(d_arr)) and np.all(np.isfinite(n_arr))):
            raise ValueError("surface returned a non-finite distance or normal")
        return d_arr, n_arr

    # a held point turns with its gripper exactly as the pose does (r_t = r_{t-1} + u_t,
    # rotation vectors added); the turn is never cut, so its share of the motion is fixed
    turned = np.zeros_like(pts0)
    if held is not None:
        phi = np.stack([r[3:6], r[9:12]])
        r_old = rotvec_matrices(phi)
        r_new = rotvec_matrices(phi + np.stack([du[3:6], du[9:12]]))
        body = np.einsum("kji,kj->ki", r_old[arm], lever)  # R_oldᵀ (q − p)
        turned = np.einsum("kij,kj->ki", r_new[arm], body) - lever

    def moved(cmd: FloatArray) -> FloatArray:
        step = np.stack([cmd[0:3], cmd[6:9]])
        out: FloatArray = pts0 + step[arm] + turned
        return out

    d_new, _ = query(moved(du))
    if bool(np.all(d_new >= clearance)):
        return du
    d0, n0 = query(pts0)
    floor = np.minimum(clearance, d0)
    disp = moved(du) - pts0
    for k in np.nonzero(d_new < floor)[0]:
        # the inward normal component may use only the room d0 − floor
        inward = float(disp[k] @ n0[k])
        cut = min(0.0, inward + float(d0[k] - floor[k]))
        g = int(arm[k])
        du[6 * g : 6 * g + 3] -= cut * n0[k]
        disp = moved(du) - pts0
    d_cut, _ = query(moved(du))
    # stand still instead (the rotation too when it carries a held point)
    span = 3 if held is None else 6
    for g in np.unique(arm[d_cut < floor - 1e-12]):
        du[6 * int(g) : 6 * int(g) + span] = 0.0
    return du


class CommandGuard:
    """Every command's last stage: grasp distance, saturation, the grippers' clearance.

    Parameters
    ----------
    limits : SafetyLimits
        Saturation (:func:`~soibag.hardware.safety.saturate`).
    surface : callable
        ``surface(points (m, 3)) -> (distance (m,), normal (m, 3))`` to the nearest
        obstacle (the object and the scene's boxes), m.
    clearance : float
        Least distance the guarded points keep from it, m.
    held_offsets : array_like of shape (2, k, 3), or None
        The held points in each gripper's tool frame at zero rotation, m.
    grasp_margin : float
        :func:`keep_grasp_distance`'s margin, m.
    """

    def __init__(
        self,
        limits: SafetyLimits,
        surface: Surface,
        clearance: float,
        held_offsets: ArrayLike | None,
        grasp_margin: float,
    ) -> None:
        self.limits = limits
        self.surface = surface
        self.clearance = check_positive(clearance, "clearance", allow_zero=True)
        self.grasp_margin = check_positive(grasp_margin, "grasp_margin")
        self.held_offsets = (
            None if held_offsets is None else np.asarray(held_offsets, dtype=np.float64)
        )
        k = 0 if self.held_offsets is None else self.held_offsets.shape[1]
        self._arm = np.concatenate([[0, 1], np.repeat([0, 1], k)]).astype(np.intp)

    def held_points(self, poses: FloatArray) -> FloatArray | None:
        """The held points in the world at pose ``r``, shape (2, k, 3), m (None: none)."""
        if self.held_offsets is None:
            return None
        rot = rotvec_matrices(np.stack([poses[3:6], poses[9:12]]))
        out: FloatArray = np.stack([poses[0:3], poses[6:9]])[:, None, :] + np.einsum(
            "gij,gkj->gki", rot, self.held_offsets
        )
        return out

    def guarded(self, poses: FloatArray) -> FloatArray:
        """The points kept clear at pose ``r``: the tool points, then the held ones, (m, 3)."""
        tools = np.stack([poses[0:3], poses[6:9]])
        held = self.held_points(poses)
        return tools if held is None else np.concatenate([tools, held.reshape(-1, 3)])

    def apply(self, u: FloatArray, poses: FloatArray) -> FloatArray:
        """The command ``u`` at pose ``poses`` made safe, shape (12,).

        Parameters
        ----------
        u : ndarray, shape (12,)
            The controller's command, m and rad.
        poses : ndarray, shape (12,)
            The arms' pose now, m and rad.

        Returns
        -------
        ndarray, shape (12,)
            Within every limit, and driving no guarded point within the clearance.
        """
        lim = self.limits
        u = saturate(keep_grasp_distance(u, poses, lim.max_grasp_distance, self.grasp_margin),
                     lim, poses)  # fmt: skip
        pts0 = self.guarded(poses)
        held = None if self.held_offsets is None else pts0[2:].reshape(2, -1, 3)
        v = keep_tools_clear(u, poses, self.surface, self.clearance, held=held)
        if np.array_equal(v, u):
            return u
        v = saturate(v, lim, poses)  # (the cut may leave the workspace or grasp range)
        # saturate's clip may have bent the cut back in: that arm stands still instead
        floor = np.minimum(self.clearance, self.surface(pts0)[0])
        bad = self.surface(self.guarded(poses + v))[0] < floor - 1e-12
        for g in np.unique(self._arm[bad]):
            v[6 * int(g) : 6 * int(g) + 6] = 0.0
        logger.debug("command cut to keep the grippers %.0f mm clear", self.clearance * 1e3)
        return v
