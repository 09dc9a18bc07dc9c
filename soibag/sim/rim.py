"""A quasi-static physical model of the bag's opening rim held by two grasps.

:class:`BagRimSim` is the plant behind the :class:`~soibag.hardware.protocols.DualArm`
protocol that the pipeline drives when no robot is attached.  The rim is a closed
discrete elastic rod of ``n_nodes`` nodes and perimeter ``ω``:

* **stretching** — each edge is a stiff spring of axial stiffness ``EA``, so the rim is
  nearly inextensible (it keeps its length within a fraction of a percent in normal use,
  and stretches measurably only when the grasps ask for more rim than exists);
* **bending** — the discrete elastic rod energy written with the curvature binormal
  ``κb_i = 2 e_{i-1} × e_i / (|e_{i-1}||e_i| + e_{i-1}·e_i)`` (Bergou et al., 2008), with
  a rest curvature; the cross-section is isotropic and the model carries no twist, so
  the rest curvature enters through the binormal's magnitude;
* **gravity** — on the rim's own mass and on a lumped share of the fabric's mass;
* **grasps** — each arm clamps a few consecutive rim nodes, which, together with a handle
  node off the rim (the arm's tool point), follow that arm's 6-DoF pose rigidly, so
  rotating a gripper swings and twists the rim near it;
* **contact** — a penalty on the signed distance to the object (its
  ``signed_distance_and_normal``) and to the scene's boxes, with a contact margin (the
  rim's tube radius) and lagged, smoothed Coulomb friction.

Each :meth:`BagRimSim.step` moves the grasps by the pose increment ``u`` (eq4:
``r_t = r_{t-1} + u_t``) and solves the new static equilibrium by a Newton method on the
total energy, warm-started from the last equilibrium (each free arc first follows a
blend of its two grasps' rigid motions):

* the stiff edges are treated in mixed form — their tensions are tracked as separate
  unknowns, warm-started from the last equilibrium and updated from the linearised edge
  lengths — so a predicted state's spurious stretch does not spoil the Newton step; a
  typical control increment converges in about three iterations;
* the Hessian is exact (the bending part by forward differences of the analytic
  gradient) where it is positive definite; elsewhere every term's block is projected to
  positive semi-definite (bending blocks by eigenvalue clipping, compressed springs lose
  their transverse stiffness), with a small diagonal shift if needed;
* the free nodes form two open chains between the grasps, so the Hessian is banded and
  is factorised by a banded Cholesky decomposition;
* each direction therefore descends the energy; a per-iteration displacement cap (no
  tunnelling through a surface) and an Armijo back-tracking line search make every
  accepted iterate lower the energy, which is bounded below, so the iterates converge
  to a stationary point.

The iteration stops when the largest residual force on a free node is below the
tolerance, or reports failure when the iteration or time budget runs out
(:attr:`BagRimSim.last_step`).

Fault injection.  A grasp can be made to slip: :meth:`BagRimSim.slip` at once, or a
:class:`GraspSlip` scheduled with the constructor's ``faults`` at a given step.  The
clamped nodes of that grasp then sit at their offsets plus the slip in the gripper's
frame (they keep following the gripper rigidly there), while
:meth:`BagRimSim.held_offsets` keeps returning the nominal offsets — what the gripper
believes it holds — and :meth:`BagRimSim.clamped_positions` the ground truth.

Cost.  With 64 nodes every array is small, so the time goes into the number of array
operations rather than arithmetic.  Each gradient evaluation therefore also evaluates
the six forward-difference probes of the bending Hessian in the same batch, and the
contact normals' probes of the nodes near contact in the same surface query; the
banded Hessian is assembled from 3×3 node-pair blocks through an index map built once
per simulator; the Newton system is factorised and solved by one LAPACK call; the
grippers' rotation matrices are built once per pose; and the lowest eigenpair that an
indefinite Hessian needs is found per free arc (the arcs are uncoupled).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from soibag._format import summary_repr
from soibag._validate import (
    as_rng,
    check_array,
    check_finite_scalar,
    check_int,
    check_positive,
    check_vector,
    warn_length_scale,
)
from soibag.errors import RobotError, SafetyViolation
from soibag.geometry import box_signed_distance_and_normal, dot_rows, ring_length

if TYPE_CHECKING:
    from soibag.hardware.safety import SafetyLimits
    from soibag.objects import BaggableObject
    from soibag.scene import Scene

__all__ = ["BagRimSim", "GraspSlip", "RimPhysics", "StepReport"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_EPS_KAPPA = 1e-4  # smoothing of |κb| near a straight rim (dimensionless)
_FRICTION_EPS = 1e-4  # m: slip below which friction acts as a stiff spring
_NC_STEP = 1e-3  # m: largest node move along a negative-curvature direction
_NORMAL_FD = 1e-7  # m: forward-difference step of the surface normal (its curvature)
_PROBE_BAND = 1e-3  # m: nodes this far past the contact margin get their normals probed


@dataclass(frozen=True)
class RimPhysics:
    """Physical parameters of a simulated bag rim.

    Parameters
    ----------
    perimeter : float
        Rest length of the rim ``ω``, m.
    n_nodes : int
        Number of rim nodes.
    stiffness : float
        Bending stiffness ``B`` of the rim, N·m² (0: a chain).
    axial_stiffness : float
        Axial stiffness ``EA`` of the rim, N.
    rest_curvature : float
        Natural curvature of the unloaded rim, 1/m (``2π/ω``: naturally round; 0: straight).
    mass : float
        Mass of the rim itself, kg.
    fabric_mass : float
        Mass of the bag's fabric, kg.
    fabric_share : float
        Fraction of the fabric's weight carried by the rim, in ``[0, 1]``.
    friction : float
        Coulomb friction coefficient between the rim and the object/boxes.
    contact_stiffness : float
        Penalty stiffness of contact, N/m.
    contact_margin : float
        Contact distance (the rim's tube radius), m: nodes are pushed out of the band
        ``d < contact_margin`` around a surface.
    gravity : float
        Gravitational acceleration along ``-z``, m/s².
    handle_length : float
        Distance from each grasp's tool point (the handle node) down to the rim, m.
    clamp_nodes : int
        Number of consecutive rim nodes each grasp clamps.
    """

    perimeter: float = 0.68
    n_nodes: int = 64
    stiffness: float = 6e-4
    axial_stiffness: float = 400.0
    rest_curvature: float = 2.0 * math.pi / 0.68
    mass: float = 0.01
    fabric_mass: float = 0.04
    fabric_share: float = 0.5
    friction: float = 0.3
    contact_stiffness: float = 2e4
    contact_margin: float = 0.004
    gravity: float = 9.81
    handle_length: float = 0.03
    clamp_nodes: int = 3

    @property
    def edge_length(self) -> float:
        """Rest length of one edge, m."""
        return self.perimeter / self.n_nodes

    @property
    def node_weight(self) -> float:
        """Weight carried by each node, N (rim plus the fabric's lumped share)."""
        return (self.mass + self.fabric_share * self.fabric_mass) * self.gravity / self.n_nodes


@dataclass(frozen=True)
class GraspSlip:
    """A grasp slip to inject into a :class:`BagRimSim` run (a fault of the gripper).

    At the ``at_step``-th accepted call of :meth:`BagRimSim.step` (counted from 1 by
    :attr:`BagRimSim.step_count`), together with that step's motion, the rim nodes that
    grasp ``grasp`` clamps jump by ``offset`` relative to the gripper; from then on they
    follow the gripper rigidly at their new offsets.  A step refused by a safety check
    leaves the slip pending for the next accepted one.

    Parameters
    ----------
    grasp : int
        Which grasp slips: 0 the left, 1 the right (the rows of
        :attr:`BagRimSim.clamped`).
    at_step : int
        The step (≥ 1) after which the slip is in the state: ``sim.step_count ==
        at_step`` is the first state that shows it.
    offset : array_like, shape (3,)
        The jump of the clamped nodes in the gripper's frame at zero rotation (the frame
        of :meth:`BagRimSim.held_offsets`), m; e.g. ``(0, 0, -0.01)``: the rim slides
        1 cm down out of an unrotated gripper.

    Raises
    ------
    ValueError, TypeError
        A grasp other than 0 or 1, a step below 1, an offset that is not 3 finite
        numbers (each message names the field).
    """

    grasp: int
    at_step: int
    offset: ArrayLike

    def __post_init__(self) -> None:
        grasp = check_int(self.grasp, "GraspSlip.grasp", minimum=0)
        if grasp > 1:
            raise ValueError(f"GraspSlip.grasp must be 0 (left) or 1 (right), got {grasp}")
        object.__setattr__(self, "grasp", grasp)
        object.__setattr__(self, "at_step", check_int(self.at_step, "GraspSlip.at_step", minimum=1))
        off = check_vector(self.offset, "GraspSlip.offset", 3)
        warn_length_scale(off, "GraspSlip.offset", low=0.0)
        object.__setattr__(self, "offset", tuple(float(v) for v in off))

    @property
    def vector(self) -> FloatArray:
        """The slip ``offset`` as an array, shape (3,), m."""
        return np.array(self.offset, dtype=np.float64)

    def describe(self) -> str:
        """The slip in words, for logs: ``"grasp 0 by (0.0, 0.0, -10.0) mm"``."""
        mm = ", ".join(f"{1e3 * v:.1f}" for v in self.vector)
        return f"grasp {self.grasp} by ({mm}) mm"


@dataclass(frozen=True, repr=False)
class StepReport:
    """Diagnostics of one equilibrium solve.

    Parameters
    ----------
    success : bool
        The residual force fell below the tolerance within the budgets.
    iterations : int
        Newton iterations used.
    residual : float
        Largest residual force on a free node at the returned state, N.
    energy : float
        Total energy at the returned state, J.
    time_s : float
        Wall-clock time of the solve, s.
    strain : float
        Relative change of the rim's total length, ``(L − ω)/ω``.
    max_edge_strain : float
        Largest relative stretch of one edge.
    taut : bool
        The grasps ask for (almost) more rim than exists.
    n_contacts : int
        Nodes within the contact margin of the object or a box.
    hessian_updates : int
        Hessian evaluations and banded Cholesky factorisations during the solve.
    message : str
        Why the iteration stopped.
    """

    success: bool
    iterations: int
    residual: float
    energy: float
    time_s: float
    strain: float
    max_edge_strain: float
    taut: bool
    n_contacts: int
    hessian_updates: int
    message: str

    __repr__ = summary_repr


class BagRimSim:
    """Simulated bag rim held by two arms: a :class:`~soibag.hardware.protocols.DualArm`.

    Parameters
    ----------
    perimeter : float, optional
        Rest length of the rim ``ω``, m (the paper's bag: 0.68 m).
    n_nodes : int, optional
        Number of rim nodes (at least ``2·clamp_nodes + 4``).
    obj : BaggableObject, optional
        The object to bag: the rim collides with it.  The bag then starts held open
        ``drop`` below the object's lowest point, centred under it.
    scene : Scene, optional
        Obstacles (its ``obstacles``: boxes with ``center``, ``size``, ``rotation``); its
        ``obj`` is used when ``obj`` is not given.
    rng : numpy.random.Generator or int or None, optional
        When given, the bag is drawn from a population around the nominal parameters:
        perimeter ±2 %, bending and axial stiffness ×/÷ 2, weight ±30 %, friction
        uniform in [0.1, 0.6] (each from this generator, so a seed fixes the bag).
        ``None`` keeps the nominal parameters.
    limits : SafetyLimits, optional
        When given, :meth:`step` refuses (``SafetyViolation``) any command that
        :func:`~soibag.hardware.safety.saturate` would change.
    separation : float, optional
        Initial distance between the two handles, m (default: the rim's diameter
        ``ω/π``, the rim held open as a circle before it sags).
    center : array_like, shape (3,), optional
        Initial centre of the held-open rim, m (default ``(0, 0, 0.30)``, or under the
        object).
    drop : float, optional
        With an object: how far below its lowest point the rim starts, m.
    tol : float, optional
        Residual force tolerance of the equilibrium solve, N.
    max_iterations : int, optional
        Newton iterations allowed per step.
    time_budget : float, optional
        Wall-clock budget of one step's solve, s.
    faults : sequence of GraspSlip, optional
        Faults to inject during the run, each at its step (:class:`GraspSlip`); for
        example ``faults=(GraspSlip(grasp=0, at_step=40, offset=(0, 0, -0.01)),)``.
    **physical
        Any field of :class:`RimPhysics` except ``perimeter`` and ``n_nodes``:
        ``stiffness``, ``axial_stiffness``, ``rest_curvature``, ``mass``, ``fabric_mass``,
        ``fabric_share``, ``friction``, ``contact_stiffness``, ``contact_margin``,
        ``gravity``, ``handle_length``, ``clamp_nodes``.

    Attributes
    ----------
    physics : RimPhysics
        The (possibly randomised) parameters of this bag.
    obj : BaggableObject or None
        The object the rim collides with.
    clamped : ndarray of int, shape (2, clamp_nodes)
        Indices of the rim nodes clamped by the left (row 0) and right (row 1) grasp.
    last_step : StepReport or None
        Diagnostics of the most recent equilibrium solve (the initial one after
        construction).
    step_count : int
        Accepted calls of :meth:`step` so far (a refused command does not count).
    faults : tuple of GraspSlip
        The scheduled faults (applied or pending).

    Notes
    -----
    Gripper geometry, for rendering: grasp ``g`` (0 left, 1 right) is a rigid body whose
    frame is :meth:`grasp_transforms` ``[g]``; its origin is the handle node (the arm's
    tool point, :meth:`grasp_positions`), and it holds the rim nodes ``rim()[clamped[g]]``,
    which hang ``handle_length`` below the handle when the gripper is unrotated.

    The pose vector follows the pipeline's convention (eq4): ``r = [p_L, φ_L, p_R, φ_R]``
    with rotation vectors ``φ``, and ``step(u)`` sets ``r ← r + u``.  The simulation is
    quasi-static: nothing moves between steps, so :meth:`stop` has nothing to halt.

    Grasp slip (fault injection): after :meth:`slip` or a scheduled :class:`GraspSlip`,
    grasp ``g``'s clamped nodes sit at ``p_g + R(φ_g)(o + s_g)``, ``o`` the nominal offset
    and ``s_g`` the slip so far (:meth:`grasp_slip`); they follow the gripper rigidly there,
    and the rest of the rim settles to the new equilibrium (the same nodes stay clamped,
    so the arcs' rest lengths are unchanged).  :meth:`held_offsets` keeps returning ``o``:
    a real gripper does not know it slipped; :meth:`clamped_positions` and :meth:`rim` are
    the ground truth.

    Determinism: the same ``rng`` seed, parameters and commands give bit-for-bit the
    same rim, as long as no solve stops on its wall-clock ``time_budget`` (that one
    depends on the machine; :attr:`last_step` says when it happened).

    Typical cost (64 nodes): a control increment of a few mm converges in about three
    Newton iterations; a step that brings the rim into contact, or pulls it taut past the
    point where the symmetric shape buckles, takes 10–25 (the ``sim`` benchmark times
    them).
    """

    def __init__(
        self,
        perimeter: float = 0.68,
        n_nodes: int = 64,
        *,
        obj: BaggableObject | None = None,
        scene: Scene | None = None,
        rng: np.random.Generator | int | None = None,
        limits: SafetyLimits | None = None,
        separation: float | None = None,
        center: ArrayLike | None = None,
        drop: float = 0.10,
        tol: float = 1e-6,
        max_iterations: int = 100,
        time_budget: float = 0.5,
        faults: Sequence[GraspSlip] = (),
        **physical: Any,
    ) -> None:
        perimeter = check_positive(perimeter, "perimeter")
        warn_length_scale(perimeter, "perimeter")  # 680 (mm) would build a 216 m rim
        n_nodes = check_int(n_nodes, "n_nodes", minimum=1)
        allowed = set(RimPhysics.__dataclass_fields__) - {"perimeter", "n_nodes"}
        unknown = sorted(set(physical) - allowed)
        if unknown:
            raise TypeError(
                f"unknown physical parameter(s) {', '.join(unknown)}; known: {sorted(allowed)}"
            )
        if "rest_curvature" not in physical:
            physical["rest_curvature"] = 2.0 * math.pi / perimeter
        phys = RimPhysics(perimeter=perimeter, n_nodes=n_nodes, **physical)
        phys = _checked_physics(phys)
        if rng is not None:
            phys = _randomised(phys, as_rng(rng), "rest_curvature" in physical)
        self.physics: RimPhysics = phys
        self.tol = check_positive(tol, "tol")
        self.max_iterations = check_int(max_iterations, "max_iterations", minimum=1)
        self.time_budget = check_positive(time_budget, "time_budget")
        self.limits = limits
        if isinstance(faults, GraspSlip) or not isinstance(faults, Sequence):
            raise TypeError(f"faults must be a sequence of GraspSlip, got {type(faults).__name__}")
        for i, fault in enumerate(faults):
            if not isinstance(fault, GraspSlip):
                raise TypeError(f"faults[{i}] must be a GraspSlip, got {type(fault).__name__}")
        self.faults: tuple[GraspSlip, ...] = tuple(faults)
        self._pending: list[GraspSlip] = sorted(self.faults, key=lambda f: f.at_step)
        self.step_count: int = 0

        if scene is not None and obj is None:
            obj = getattr(scene, "obj", None)
        self.obj: BaggableObject | None = obj
        self.scene = scene
        self._boxes: list[tuple[FloatArray, FloatArray, FloatArray]] = []
        for i, box in enumerate(getattr(scene, "obstacles", ()) if scene is not None else ()):
            c = check_vector(box.center, f"scene.obstacles[{i}].center", 3)
            s = check_vector(box.size, f"scene.obstacles[{i}].size", 3)
            rot = check_array(box.rotation, f"scene.obstacles[{i}].rotation", shape=(3, 3))
            if np.any(s <= 0.0):
                raise ValueError(f"scene.obstacles[{i}].size must be positive, got {s}")
            self._boxes.append((c, s, rot))

        n, k = phys.n_nodes, phys.clamp_nodes
        offs = np.arange(k) - k // 2
        self.clamped: IntArray = np.stack([offs % n, (n // 2 + offs) % n]).astype(np.intp)
        self._setup_topology()
        self._rotation_cache: dict[bytes, FloatArray] = {}
        self._reach_box: tuple[object, FloatArray, FloatArray] | None = None

        # Initial configuration: a horizontal circle held at two opposite nodes.
        radius = phys.perimeter / (2.0 * n * math.sin(math.pi / n))  # regular polygon
        if center is not None:
            c0 = check_vector(center, "center", 3)
            warn_length_scale(c0, "center", low=0.0)
        elif obj is not None:
            lo = np.asarray(obj.bounds, dtype=np.float64)[0]
            cen = np.asarray(obj.centroid, dtype=np.float64)
            c0 = np.array([cen[0], cen[1], lo[2] - check_positive(drop, "drop")])
        else:
            c0 = np.array([0.0, 0.0, 0.30])
        theta = math.pi - 2.0 * math.pi * np.arange(n) / n  # node 0 at -x (left grasp)
        ring = c0 + radius * np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], axis=1)
        sep = 2.0 * radius if separation is None else check_positive(separation, "separation")
        if separation is not None:
            warn_length_scale(sep, "separation")
        self._x: FloatArray = ring
        handles = np.empty((2, 3))
        for g in range(2):
            centre_node = self.clamped[g, k // 2]
            handles[g] = ring[centre_node] + np.array([0.0, 0.0, phys.handle_length])
        # grasp body-frame offsets of the clamped nodes (unrotated grippers)
        self._offsets: FloatArray = np.stack([ring[self.clamped[g]] - handles[g] for g in range(2)])
        # what the grippers believe they hold (``_offsets`` moves when a grasp slips)
        self._nominal_offsets: FloatArray = self._offsets.copy()
        self._pose: FloatArray = np.zeros(12)
        self._pose[0:3] = handles[0]
        self._pose[6:9] = handles[1]
        self._x[self.clamped.ravel()] = self._clamp_positions(self._pose).reshape(-1, 3)
        self._contact_lambda: FloatArray = np.zeros(n)
        self._contact_normal: FloatArray = np.zeros((n, 3))
        self._tension: FloatArray | None = None
        self._x_equilibrium: FloatArray = self._x.copy()
        self._surface_cache: tuple[FloatArray, FloatArray] | None = None
        self.last_step: StepReport | None = None
        self._check_grasps_clear(self._pose)
        # settle under gravity (larger budgets: the start may be far from equilibrium)
        if abs(sep - 2.0 * radius) > 0.0:
            u = np.zeros(12)
            half = 0.5 * (sep - 2.0 * radius)
            u[0] = -half
            u[6] = half
            self._pose = self._pose + u
            self._x[self.clamped.ravel()] = self._clamp_positions(self._pose).reshape(-1, 3)
            self._check_tear(self._pose)
            free = self._free_nodes
            # spread the move linearly along x between the grasps
            w = np.clip(-np.cos(theta), -1.0, 1.0)  # +1 at left, -1 at right
            self._x[free, 0] += -half * w[free]
        report = self._solve(max_iterations=max(2000, self.max_iterations), time_budget=10.0)
        self.last_step = report
        if not report.success:
            logger.warning("initial rim equilibrium not converged: %s", report.message)

    # ------------------------------------------------------------------ protocol
    def poses(self) -> FloatArray:
        """Current pose vector ``r = [p_L, φ_L, p_R, φ_R]``, shape (12,), m and rad."""
        return self._pose.copy()

    def step(self, u: ArrayLike) -> None:
        """Move both grasps by the increment ``u`` and settle the rim (eq4).

        Parameters
        ----------
        u : array_like, shape (12,)
            Pose increment ``[Δp_L, Δφ_L, Δp_R, Δφ_R]``, m and rad (rotation vectors
            are added: ``φ ← φ + Δφ``).

        Raises
        ------
        ValueError
            ``u`` has the wrong shape or holds NaN/inf.
        SafetyViolation
            The command would drive a grasp into the object or a box, pull the grasps
            far enough apart to tear the rim, or (with ``limits``) break a safety limit.
            The state is unchanged (a slip due at this step stays pending).
        RobotError
            The solver produced a non-finite state (the previous state is kept).

        Notes
        -----
        A solve that does not converge within the budgets still moves to the best
        iterate; it is reported in :attr:`last_step` (``success=False``) and logged.

        A scheduled :class:`GraspSlip` whose ``at_step`` is this step's number
        (``step_count + 1``) or earlier is applied with this step's motion, and the safety
        checks see the slipped grasp.
        """
        du = check_vector(u, "u", 12)
        if self.limits is not None:
            from soibag.hardware.safety import saturate

            safe = saturate(du, self.limits, self._pose)
            if not np.allclose(safe, du, rtol=0.0, atol=1e-12):
                raise SafetyViolation(
                    "command u breaks the safety limits (saturate would change it by "
                    f"{float(np.max(np.abs(safe - du))):.3g}); refused"
                )
        new_pose = self._pose + du
        due = [f for f in self._pending if f.at_step <= self.step_count + 1]
        slip = np.zeros((2, 3))
        for fault in due:
            slip[fault.grasp] += fault.vector
        old_offsets = self._offsets
        self._offsets = old_offsets + slip[:, None, :]
        try:
            # refuse commands that would break the physics before touching the state
            # (sampled along the way, so a grasp is not driven through a thin object)
            self._check_grasps_clear(*(self._pose + frac * du for frac in (0.25, 0.5, 0.75, 1.0)))
            clamp_new = self._clamp_positions(new_pose)
            self._check_tear(new_pose, clamp_new)
        except SafetyViolation:
            self._offsets = old_offsets
            raise
        self._settle(new_pose, clamp_new, slip, old_offsets)
        self.step_count += 1
        for fault in due:
            self._pending.remove(fault)
            logger.info("step %d: %s slipped (fault injected)", self.step_count, fault.describe())

    def slip(self, grasp: int, offset: ArrayLike) -> None:
        """Make grasp ``grasp`` slip now: its clamped nodes jump by ``offset`` (a fault).

        The rim settles to the new equilibrium at the current pose (no step is counted).
        :meth:`held_offsets` does not change (the gripper does not know), while
        :meth:`clamped_positions`, :meth:`rim` and :meth:`grasp_slip` show the slip.

        Parameters
        ----------
        grasp : int
            0 the left grasp, 1 the right.
        offset : array_like, shape (3,)
            The jump in the gripper's frame at zero rotation, m (world ``R(φ_g)·offset``).

        Raises
        ------
        ValueError
            A grasp other than 0 or 1, an offset that is not 3 finite numbers, or one that
            would put the held rim inside the object or a box, or stretch the rim past
            tearing (the state is unchanged).
        RobotError
            The solver produced a non-finite state (the previous state is kept).
        """
        g = GraspSlip(grasp=grasp, at_step=1, offset=offset)  # validates both
        slip = np.zeros((2, 3))
        slip[g.grasp] = g.vector
        old_offsets = self._offsets
        self._offsets = old_offsets + slip[:, None, :]
        try:
            self._check_grasps_clear(self._pose)
            clamp_new = self._clamp_positions(self._pose)
            self._check_tear(self._pose, clamp_new)
        except SafetyViolation as exc:
            self._offsets = old_offsets
            raise ValueError(f"offset: cannot slip {g.describe()}: {exc}") from None
        self._settle(self._pose.copy(), clamp_new, slip, old_offsets)
        logger.info("%s slipped (fault injected)", g.describe())

    def _settle(
        self, new_pose: FloatArray, clamp_new: FloatArray, slip: FloatArray, old_offsets: FloatArray
    ) -> None:
        """Move to ``new_pose`` (its clamped nodes ``clamp_new``) and solve the equilibrium.

        ``slip`` (2, 3), m: the jump of each grasp's nodes in its frame, already in
        ``_offsets`` (``old_offsets`` before it); everything is restored if the solve fails.
        """
        old_x, old_pose = self._x.copy(), self._pose.copy()
        old_tension = None if self._tension is None else self._tension.copy()
        old_contact = (self._contact_lambda.copy(), self._contact_normal.copy())
        self._predict(old_pose, new_pose, slip)
        self._pose = new_pose
        self._x[self.clamped.ravel()] = clamp_new.reshape(-1, 3)
        report = self._solve(max_iterations=self.max_iterations, time_budget=self.time_budget)
        if not np.all(np.isfinite(self._x)):
            self._x, self._pose, self._tension = old_x, old_pose, old_tension
            self._contact_lambda, self._contact_normal = old_contact
            self._x_equilibrium = old_x.copy()
            self._offsets = old_offsets
            raise RobotError("rim equilibrium solve produced a non-finite state; step undone")
        self.last_step = report
        if not report.success:
            logger.warning("rim equilibrium not converged: %s", report.message)

    def stop(self) -> None:
        """Stop both arms (quasi-static: no motion is in progress, so nothing changes)."""

    # ------------------------------------------------------------------ state
    def rim(self) -> FloatArray:
        """Ground-truth rim nodes, shape (n_nodes, 3), m (never used by a controller)."""
        return self._x.copy()

    @property
    def perimeter(self) -> float:
        """Rest perimeter ``ω`` of this bag's rim, m."""
        return self.physics.perimeter

    @property
    def n_nodes(self) -> int:
        """Number of rim nodes."""
        return self.physics.n_nodes

    @property
    def strain(self) -> float:
        """Relative change of the rim's total length ``(L − ω)/ω`` (0 = rest length)."""
        return float(self._rim_length(self._x) / self.physics.perimeter - 1.0)

    @property
    def slack(self) -> float:
        """``1 − max(chord / rest length)`` over the two free arcs between the grasps.

        Positive: the rim between the grasps is slack; 0: the grasps are as far apart as
        the rim allows; negative: they stretch it.
        """
        return float(1.0 - np.max(self._chord_ratios(self._x)))

    @property
    def taut(self) -> bool:
        """The grasps ask for (almost) more rim than exists: :attr:`slack` ≤ 0.5 %."""
        return self.slack <= 0.005

    def grasp_positions(self) -> FloatArray:
        """Handle nodes (the arms' tool points), shape (2, 3), m: left, right."""
        return np.stack([self._pose[0:3], self._pose[6:9]])

    def grasp_transforms(self) -> FloatArray:
        """Rigid frames of the two grippers, shape (2, 4, 4) (gripper → world)."""
        out = np.zeros((2, 4, 4))
        for g in range(2):
            out[g, :3, :3] = Rotation.from_rotvec(self._pose[6 * g + 3 : 6 * g + 6]).as_matrix()
            out[g, :3, 3] = self._pose[6 * g : 6 * g + 3]
            out[g, 3, 3] = 1.0
        return out

    def clamped_positions(self) -> FloatArray:
        """Rim nodes held by the grippers, shape (2, clamp_nodes, 3), m."""
        return self._x[self.clamped].copy()

    def held_offsets(self) -> FloatArray:
        """The clamped nodes in each gripper's frame at zero rotation, (2, clamp_nodes, 3), m.

        A clamped node of grasp ``g`` is at ``p_g + R(φ_g) o`` for the pose
        ``[p_L, φ_L, p_R, φ_R]``: what :class:`~soibag.loop.GuardConfig`'s
        ``held_points`` states for a real gripper.  These are the nominal offsets, what
        the gripper believes it holds: a slip (:meth:`slip`, :class:`GraspSlip`) does not
        change them; the truth is ``o + grasp_slip()[g]``.
        """
        return self._nominal_offsets.copy()

    def grasp_slip(self) -> FloatArray:
        """How far each grasp has slipped so far, shape (2, 3), m (ground truth).

        In each gripper's frame at zero rotation: the clamped nodes of grasp ``g`` are at
        ``p_g + R(φ_g)(held_offsets()[g] + grasp_slip()[g])``.  Zero without a fault.
        """
        out: FloatArray = self._offsets[:, 0] - self._nominal_offsets[:, 0]
        return out

    def energy(self) -> float:
        """Total energy of the current state (without the step's friction), J."""
        prob = self._problem(friction=False)
        return float(prob.energy(self._x[self._free_nodes].ravel()))

    # ------------------------------------------------------------------ internals
    def _setup_topology(self) -> None:
        n = self.physics.n_nodes
        is_free = np.ones(n, dtype=bool)
        is_free[self.clamped.ravel()] = False
        self._free_nodes: IntArray = np.flatnonzero(is_free).astype(np.intp)
        chains: list[IntArray] = []
        run: list[int] = []
        for i in range(n):
            if is_free[i]:
                run.append(i)
            elif run:
                chains.append(np.array(run, dtype=np.intp))
                run = []
        if run:
            chains.append(np.array(run, dtype=np.intp))
        self._chains = chains
        # warm-start weights of the two grasps' rigid motions for each free node (its
        # fraction of the way along its arc, from the grasp the arc starts at)
        left = set(self.clamped[0].tolist())
        blend = np.zeros((2, n))
        for chain in chains:
            start = 0 if (int(chain[0]) - 1) % n in left else 1
            t = np.arange(1, chain.size + 1) / (chain.size + 1)
            blend[start, chain] = 1.0 - t
            blend[1 - start, chain] = t
        self._blend: FloatArray = blend[:, self._free_nodes]
        # rest lengths of the two free arcs (edges between the clamps' inner nodes)
        self._arc_ends = [(int(c[0]) - 1, int(c[-1]) + 1) for c in chains]
        self._arc_edges = [len(c) + 1 for c in chains]
        self._arc_chords = (
            np.array([a % n for a, _ in self._arc_ends], dtype=np.intp),
            np.array([b % n for _, b in self._arc_ends], dtype=np.intp),
            np.array(self._arc_edges, dtype=np.float64) * self.physics.edge_length,
        )
        # where the arcs' end nodes sit in ``clamped.ravel()``
        where = {int(v): i for i, v in enumerate(self.clamped.ravel())}
        self._arc_clamp_index = (
            np.array([where[int(a)] for a in self._arc_chords[0]], dtype=np.intp),
            np.array([where[int(b)] for b in self._arc_chords[1]], dtype=np.intp),
        )
        # free coordinate index of every full coordinate (-1: clamped)
        fidx = -np.ones(3 * n, dtype=np.intp)
        fc = (3 * self._free_nodes[:, None] + np.arange(3)).ravel()
        fidx[fc] = np.arange(fc.size)
        self._fidx = fidx
        self._nf = int(fc.size)
        idx = np.arange(n)
        self._nxt: IntArray = (idx + 1) % n  # the next and previous node around the ring
        self._prv: IntArray = (idx - 1) % n
        bend_nodes = np.stack([(idx - 1) % n, idx, (idx + 1) % n], axis=1)  # (n,3)
        edge_nodes = np.stack([idx, (idx + 1) % n], axis=1)  # (n,2)
        self._band_u = 0
        plans = []
        for nodes in (bend_nodes, edge_nodes, idx[:, None]):
            m = nodes.shape[1]
            coords = (3 * nodes[:, :, None] + np.arange(3)).reshape(n, 3 * m)
            rows = fidx[coords][:, :, None]
            cols = fidx[coords][:, None, :]
            rows, cols = np.broadcast_arrays(rows, cols)
            keep = (rows >= 0) & (cols >= 0) & (rows <= cols)
            plans.append((keep.ravel(), rows.ravel()[keep.ravel()], cols.ravel()[keep.ravel()]))
            if keep.any():
                self._band_u = max(
                    self._band_u,
                    int(np.max(cols.ravel() - rows.ravel(), where=keep.ravel(), initial=0)),
                )
        u = self._band_u
        # node-pair blocks (i, i), (i, i+1), (i, i+2), 3×3 each, into the upper band
        srcs, dests = [], []
        for b, off in enumerate((0, 1, 2)):
            pj = (idx + off) % n
            for a in range(3):
                for c in range(3):
                    if off == 0 and a > c:
                        continue
                    r, col = fidx[3 * idx + a], fidx[3 * pj + c]
                    ok = (r >= 0) & (col >= 0)
                    lo, hi = np.minimum(r, col)[ok], np.maximum(r, col)[ok]
                    srcs.append(((b * 3 + a) * 3 + c) * n + idx[ok])
                    dests.append((u + lo - hi) * self._nf + hi)
        src, dest = np.concatenate(srcs), np.concatenate(dests)
        # free-coordinate ranges of the two arcs; uncoupled (no band entry joins them)
        # unless a single clamped node lets a bending term span the gap
        chain_of = np.empty(self._nf, dtype=np.intp)
        ranges = []
        for ci, chain in enumerate(chains):
            lo_c = int(fidx[3 * chain[0]])
            hi_c = int(fidx[3 * chain[-1] + 2]) + 1
            chain_of[lo_c:hi_c] = ci
            ranges.append((lo_c, hi_c))
        row = u - dest // self._nf  # superdiagonal index of each entry
        col = dest % self._nf
        coupled = bool(np.any(chain_of[col - row] != chain_of[col]))
        self._eig_blocks: list[tuple[int, int]] | None = None if coupled else ranges
        self._band_map = (src, dest, bool(np.unique(dest).size == dest.size))
        # forward-difference offsets of (e0, e1) for the unperturbed edges and the six
        # probes of the bending Hessian: (2, 3, 7, 1)
        pert = np.zeros((2, 3, 7, 1))
        h = 1e-6 * self.physics.edge_length
        for k in range(3):
            pert[0, k, 1 + k] = h
            pert[1, k, 4 + k] = h
        self._fd_perturbation: FloatArray = pert

    def _grasp_rotations(self, *poses: FloatArray) -> FloatArray:
        """Rotation matrices (len(poses), 2, 3, 3) of the grippers of each pose (12,).

        The matrices of the last few poses are kept on the instance (a step needs those
        of its old and new pose several times), so each is built by ``Rotation`` once.
        """
        cache = self._rotation_cache
        keys = [np.asarray(p, dtype=np.float64).tobytes() for p in poses]
        missing = [i for i, k in enumerate(keys) if k not in cache]
        if missing:
            if len(cache) > 8:
                # clearing drops poses that were found above: rebuild every one asked for
                cache.clear()
                missing = list(range(len(keys)))
            rots = _rotations(np.stack([poses[i] for i in missing]))
            for i, r in zip(missing, rots, strict=True):
                cache[keys[i]] = r
        return np.stack([cache[k] for k in keys])

    def _clamp_positions(self, pose: FloatArray) -> FloatArray:
        """Clamped rim nodes (2, clamp_nodes, 3) for the pose vector ``pose`` (12,)."""
        rot = self._grasp_rotations(pose)[0]
        out: FloatArray = pose.reshape(2, 6)[:, None, 0:3] + np.einsum(
            "gkj,gij->gki", self._offsets, rot
        )
        return out

    def _rim_length(self, x: FloatArray) -> float:
        return ring_length(x, check=False)

    def _chord_ratios(self, x: FloatArray) -> FloatArray:
        a, b, rest = self._arc_chords
        chord = x[b] - x[a]
        out: FloatArray = np.sqrt(np.sum(chord * chord, axis=1)) / rest
        return out

    def _surface(self, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distance (N,) and outward normal (N,3) to the nearest of object/boxes."""
        d = np.full(pts.shape[0], np.inf)
        nrm = np.zeros_like(pts)
        if self.obj is not None:
            cached = self._reach_box
            if cached is None or cached[0] is not self.obj:
                # the object's bounds grown by the reach (read once: trimesh re-hashes the
                # mesh on every ``bounds`` access)
                reach = self.physics.contact_margin + 0.02
                bounds = np.asarray(self.obj.bounds, dtype=np.float64)
                cached = (self.obj, bounds[0] - reach, bounds[1] + reach)
                self._reach_box = cached
            near = np.all((pts >= cached[1]) & (pts <= cached[2]), axis=1)
            if np.all(near):  # (typical while in contact) no masking needed
                dd, nn = self.obj.signed_distance_and_normal(pts)
                d = np.array(dd, dtype=np.float64)
                nrm = np.array(nn, dtype=np.float64)
            elif np.any(near):
                dd, nn = self.obj.signed_distance_and_normal(pts[near])
                d[near] = np.asarray(dd, dtype=np.float64)
                nrm[near] = np.asarray(nn, dtype=np.float64)
        for c, s, rot in self._boxes:
            dd, nn = box_signed_distance_and_normal(pts, c, s, rot)
            closer = dd < d
            d[closer] = dd[closer]
            nrm[closer] = nn[closer]
        return d, nrm

    def _check_grasps_clear(self, *poses: FloatArray) -> None:
        """Refuse poses that put a clamped node or a handle inside the object or a box."""
        if self.obj is None and not self._boxes:
            return
        self._grasp_rotations(*poses)  # one Rotation call for all of them
        pts = np.concatenate(
            [
                np.concatenate([self._clamp_positions(p).reshape(-1, 3), p.reshape(2, 6)[:, :3]])
                for p in poses
            ]
        )
        d, _ = self._surface(pts)
        if np.any(d < 0.0):
            raise SafetyViolation(
                "command would drive a grasp into the object or an obstacle "
                f"(penetration {float(-np.min(d)) * 1000:.1f} mm); refused"
            )

    def _check_tear(self, pose: FloatArray, clamp: FloatArray | None = None) -> None:
        """Refuse a pose that stretches an arc past 1.05× its rest length.

        ``clamp`` (2, clamp_nodes, 3): the pose's clamped nodes, when already known.
        """
        if clamp is None:
            clamp = self._clamp_positions(pose)
        # the arcs end at clamped nodes: their chords need only the clamp positions
        rest = self._arc_chords[2]
        cp = clamp.reshape(-1, 3)
        chord = cp[self._arc_clamp_index[1]] - cp[self._arc_clamp_index[0]]
        ratio = float(np.max(np.sqrt(np.sum(chord * chord, axis=1)) / rest))
        if ratio > 1.05:
            raise SafetyViolation(
                f"command would stretch the rim between the grasps to {ratio:.3f}× its "
                "length (the bag would tear); refused"
            )

    def _problem(self, *, friction: bool = True) -> _StepProblem:
        return _StepProblem(self, friction=friction)

    def _predict(
        self, old_pose: FloatArray, new_pose: FloatArray, slip: FloatArray | None = None
    ) -> None:
        """Warm start: move each free arc by a blend of its two grasps' rigid motions.

        ``slip`` (2, 3), m: a jump of each grasp's clamped nodes in its frame (a fault),
        blended into the free arcs the same way.
        """
        x = self._x
        old_x = x.copy()
        r_old, r_new = self._grasp_rotations(old_pose, new_pose)
        free = self._free_nodes
        pts = x[free]
        delta = np.zeros_like(pts)
        for g in range(2):
            p_old, p_new = old_pose[6 * g : 6 * g + 3], new_pose[6 * g : 6 * g + 3]
            rel = r_new[g] @ r_old[g].T
            move = p_new + (pts - p_old) @ rel.T - pts
            if slip is not None:
                move += r_new[g] @ slip[g]
            delta += self._blend[g][:, None] * move
        x[free] = pts + delta
        if self.obj is not None or self._boxes:
            # keep the prediction out of the contact band: a node predicted deeper than it
            # was stays where it was (the solve moves it along the surface)
            cache = self._surface_cache
            if cache is not None and np.array_equal(cache[0], old_x[free]):
                before = cache[1]
            else:
                before, _ = self._surface(old_x[free])
            d, _ = self._surface(x[free])
            target = np.minimum(np.maximum(before, 0.0), self.physics.contact_margin)
            deeper = d < target
            if np.any(deeper):
                x[free[deeper]] = old_x[free[deeper]]

    def _direction(
        self, prob: _StepProblem, st: _Terms, tension: FloatArray, *, escape: bool = False
    ) -> tuple[FloatArray, bool]:
        """Newton direction at the evaluated state ``st`` with the tension estimate.

        Returns the direction and whether the Hessian was indefinite.  There (the state
        is past a buckling point, e.g. a symmetric rim pulled open), the step is taken
        with ``H + σI``, ``σ = 2|λ_min|``, which keeps the downhill pull of the unstable
        mode.  When the gradient has no component along that mode (a symmetric saddle),
        or with ``escape``, a move of ``_NC_STEP`` along its eigenvector is added (``+``
        sign unless the gradient points the other way), so a saddle is left along its
        unstable mode instead of being converged to.
        """
        g = st.grad
        ab = prob.hessian(st, tension=tension)
        # exact (mixed) Newton where the Hessian is positive definite: banded Cholesky
        # factorisation and solve in one LAPACK call (info > 0: not positive definite)
        _, sol, info = scipy.linalg.lapack.dpbsv(ab, g)
        if info < 0:  # pragma: no cover - the arguments are well formed
            raise RobotError(f"LAPACK dpbsv rejected argument {-info}")
        if info > 0:
            lam, vec = _lowest_eigenpair(ab, self._eig_blocks)
            shifted = ab.copy()
            shifted[-1] += 2.0 * abs(lam)
            cb = _cholesky_shifted(shifted)
            d0: FloatArray = -scipy.linalg.cho_solve_banded((cb, False), g, check_finite=False)
            gv = float(g @ vec)
            if escape or abs(gv) <= 1e-8 * float(np.linalg.norm(g)):
                sign = -1.0 if gv > 0.0 else 1.0
                d0 = d0 + vec * (sign * _NC_STEP / max(float(np.max(np.abs(vec))), 1e-300))
                logger.debug("saddle (λ_min = %.3g): negative-curvature step", lam)
            return d0, True
        d: FloatArray = -sol
        return d, False

    def _solve(self, *, max_iterations: int, time_budget: float) -> StepReport:
        """Newton iteration to the equilibrium from the current (predicted) state.

        Mixed formulation of the stiff edges: the edge tensions ``λ`` are tracked as
        separate unknowns, warm-started from the last equilibrium, and used in the
        springs' geometric stiffness; after each step they are updated to the linearised
        tension ``EA·(L + ∂L·Δy − l0)/l0``.  The right-hand side is the gradient of the
        total (penalty) energy, and the matrix is positive definite (or made so), so each
        direction is a descent direction of that energy and the Armijo line search keeps
        it decreasing.  The mixed update avoids the spurious tensions that a predicted
        state puts in the stiff springs, so few iterations are needed.
        """
        t0 = time.perf_counter()
        prob = self._problem()
        y = self._x[self._free_nodes].ravel().copy()
        st = prob._terms(y, gradient=True)
        tension = prob.ks * st.stretch if self._tension is None else self._tension.copy()
        it = 0
        n_factor = 0
        msg = "converged"
        success = False
        max_disp = 0.01  # m per iteration per coordinate: no tunnelling through surfaces
        free = self._free_nodes
        indefinite = False
        while True:
            g = st.grad
            res = float(np.max(np.abs(g))) if g.size else 0.0
            escape = False
            if res <= self.tol:
                if not indefinite:
                    success = True
                    break
                # converged after passing an indefinite region: is it a saddle?
                try:
                    scipy.linalg.cholesky_banded(
                        prob.hessian(st, tension=tension), check_finite=False
                    )
                    success = True
                    break
                except np.linalg.LinAlgError:
                    escape = True  # an unstable equilibrium: leave it
            if it >= max_iterations:
                msg = f"iteration budget ({max_iterations}) exhausted"
                break
            if time.perf_counter() - t0 > time_budget:
                msg = f"time budget ({time_budget:g} s) exhausted"
                break
            it += 1
            d, indefinite = self._direction(prob, st, tension, escape=escape)
            n_factor += 1
            big = float(np.max(np.abs(d)))
            if big > max_disp:
                d *= max_disp / big
            slope = float(g @ d)
            e = st.energy
            alpha = 1.0
            trial = prob._terms(y + d, gradient=True)
            e_try = trial.energy
            while e_try > e + 1e-4 * alpha * slope and alpha > 1e-10:
                if e_try <= e + 1e-13 * abs(e):  # round-off level: the energy is flat
                    break
                alpha *= 0.5
                e_try = prob.energy(y + alpha * d)
            if alpha <= 1e-10:
                msg = "line search failed (round-off level reached)"
                break
            if alpha < 1.0:
                trial = prob._terms(y + alpha * d, gradient=True)
            # linearised tension after the step (mixed update)
            step = np.zeros((self.physics.n_nodes, 3))
            step[free] = (alpha * d).reshape(-1, 3)
            dl = dot_rows(st.t, step[prob.nxt] - step)
            tension = prob.ks * (st.stretch + dl)
            y = y + alpha * d
            st = trial
            logger.debug(
                "iteration %d: residual %.3e N, step %.3e m, alpha %.3g", it, res, big, alpha
            )
        e = st.energy
        g = st.grad
        self._x[self._free_nodes] = y.reshape(-1, 3)
        lengths = st.length  # the last evaluation is at y
        self._tension = prob.ks * (lengths - prob.l0)
        self._contact_lambda, self._contact_normal = prob.contact_state(self._x, st)
        self._x_equilibrium = self._x.copy()
        # the surface distances of the free nodes here: the next predictor's "before"
        self._surface_cache = (
            None if st.contact is None else (self._x[self._free_nodes].copy(), st.contact[1])
        )
        l0 = self.physics.edge_length
        return StepReport(
            success=success,
            iterations=it,
            residual=float(np.max(np.abs(g))) if g.size else 0.0,
            energy=float(e),
            time_s=time.perf_counter() - t0,
            strain=float(np.sum(lengths) / self.physics.perimeter - 1.0),
            max_edge_strain=float(np.max(lengths) / l0 - 1.0),
            taut=self.taut,
            n_contacts=int(np.count_nonzero(self._contact_lambda > 0.0)),
            hessian_updates=n_factor,
            message=msg,
        )


def _rotations(pose: FloatArray) -> FloatArray:
    """Rotation matrices (..., 2, 3, 3) of the two grippers of pose vectors (..., 12)."""
    lead = pose.shape[:-1]
    mats = Rotation.from_rotvec(pose.reshape(-1, 6)[:, 3:6]).as_matrix()
    out: FloatArray = mats.reshape(*lead, 2, 3, 3)
    return out


def _lowest_eigenpair(
    ab: FloatArray, blocks: list[tuple[int, int]] | None = None
) -> tuple[float, FloatArray]:
    """Smallest eigenvalue and its unit eigenvector of a symmetric banded matrix.

    The eigenvalue comes from LAPACK's banded solver (values only, about half the cost
    of also forming the vector); the vector by inverse iteration with the shift just
    below it, which converges in a few banded solves.  When the matrix is block
    diagonal (``blocks``: the two free arcs of the rim, which no term couples), each
    block is solved on its own (the reduction costs grow with the square of the size),
    unless their lowest eigenvalues nearly coincide.

    Parameters
    ----------
    ab : ndarray, shape (u + 1, m)
        Upper banded storage (``scipy.linalg.solveh_banded``'s layout).
    blocks : list of (start, stop), optional
        Column ranges of uncoupled diagonal blocks, covering ``0 … m`` in order.

    Returns
    -------
    lam : float
        The smallest eigenvalue.
    vec : ndarray, shape (m,)
        Its eigenvector, unit 2-norm (sign arbitrary).
    """
    m = ab.shape[1]
    scale = max(float(np.max(np.abs(ab))), 1e-300)
    start = np.cos(0.7 * np.arange(m)) + 0.5  # a fixed start, not orthogonal in practice
    if blocks is not None and len(blocks) > 1:
        # a block with a Cholesky factor has only positive eigenvalues: it cannot hold
        # the (negative) smallest one, and its eigenvalue is not needed (+inf here)
        lams = []
        for lo, hi in blocks:
            try:
                scipy.linalg.cholesky_banded(ab[:, lo:hi], check_finite=False)
                lams.append(math.inf)
            except np.linalg.LinAlgError:
                lams.append(_lowest_eigenvalue(ab[:, lo:hi]))
        order = np.argsort(lams)
        low = lams[int(order[0])]
        # accept unless the two lowest nearly coincide (a positive definite block's lowest
        # eigenvalue is above 0, so the gap is then at least |low|)
        gap = min(lams[int(order[1])], 0.0) - low if low < 0.0 else 0.0
        if gap > 1e-6 * scale:
            lo, hi = blocks[int(order[0])]
            vec = np.zeros(m)
            vec[lo:hi] = _inverse_iteration(ab[:, lo:hi], low, start[lo:hi], scale)
            return low, vec
    lam = _lowest_eigenvalue(ab)
    return lam, _inverse_iteration(ab, lam, start, scale)


def _lowest_eigenvalue(ab: FloatArray) -> float:
    """Smallest eigenvalue of a symmetric matrix in upper banded storage (LAPACK)."""
    w = scipy.linalg.eig_banded(
        ab, lower=False, eigvals_only=True, select="i", select_range=(0, 0), check_finite=False
    )
    return float(w[0])


def _inverse_iteration(ab: FloatArray, lam: float, start: FloatArray, scale: float) -> FloatArray:
    """Unit eigenvector of the banded ``ab`` for its smallest eigenvalue ``lam``.

    Inverse iteration with the shift ``lam − δ``, ``δ = 1e-9·scale`` (grown if that is
    not below the spectrum), from ``start``.
    """
    delta = 1e-9 * scale
    while True:
        shifted = ab.copy()
        shifted[-1] -= lam - delta
        try:
            cb = scipy.linalg.cholesky_banded(shifted, check_finite=False)
            break
        except np.linalg.LinAlgError:
            delta *= 10.0
            if delta > scale:  # pragma: no cover - LAPACK's eigenvalue is accurate
                raise RobotError("rim Hessian eigenvector could not be found") from None
    vec = start / np.linalg.norm(start)
    for _ in range(12):
        new = scipy.linalg.cho_solve_banded((cb, False), vec, check_finite=False)
        new /= np.linalg.norm(new)
        if float(new @ vec) < 0.0:
            new = -new
        done = float(np.max(np.abs(new - vec))) <= 1e-14
        vec = new
        if done:
            break
    return vec


def _cholesky_shifted(ab: FloatArray) -> FloatArray:
    """Banded Cholesky factor of ``H + σI`` for a symmetric PSD banded ``H``.

    ``σ`` starts at ``1e-12·max(diag)`` and grows ×10 until the factorisation succeeds,
    so the Newton direction it gives is a descent direction.
    """
    diag = ab[-1]
    scale = max(float(np.max(np.abs(diag))) if diag.size else 1.0, 1e-300)
    shift = 1e-12 * scale
    while True:
        ab_r = ab.copy()
        ab_r[-1] += shift
        try:
            out: FloatArray = scipy.linalg.cholesky_banded(ab_r, check_finite=False)
            return out
        except np.linalg.LinAlgError:
            shift *= 10.0
            if shift > 1e6 * scale:  # pragma: no cover - a PSD H never gets here
                raise RobotError("rim Hessian could not be factorised") from None


def _normal_probes(pts: FloatArray) -> FloatArray:
    """Forward-difference probes (3, m, 3) of the surface normal at points (m, 3), m.

    ``[k]`` is every point moved by ``_NORMAL_FD`` along axis ``k``.
    """
    probes = np.empty((3, *pts.shape))
    probes[:] = pts
    for k in range(3):
        probes[k, :, k] += _NORMAL_FD
    return probes


def _curvature_norm(e0: FloatArray, e1: FloatArray, l_ref: float) -> tuple[FloatArray, FloatArray]:
    """Smoothed magnitude of the curvature binormal and its gradient w.r.t. the edges.

    Parameters
    ----------
    e0, e1 : ndarray, shape (3, M)
        Incoming and outgoing edge vectors at each node, one row per component, m.
    l_ref : float
        Reference edge length, m (guards the denominator of a folded-back rim).

    Returns
    -------
    s : ndarray, shape (M,)
        ``sqrt(|κb|² + ε²)`` with ``κb = 2 e0 × e1 / (|e0||e1| + e0·e1)``.
    ge : ndarray, shape (6, M)
        ``∂s/∂e0`` and ``∂s/∂e1`` (one row per component), 1/m.
    """
    # rows x, y, z, x, y of each edge: rows 1:4 and 2:5 are the cyclic permutations
    # (y, z, x) and (z, x, y) that cross products need, as views
    sq = e0 * e0
    n0 = np.sqrt(sq[0] + sq[1] + sq[2])
    sq = e1 * e1
    n1 = np.sqrt(sq[0] + sq[1] + sq[2])
    sq = e0 * e1
    den = np.maximum(n0 * n1 + (sq[0] + sq[1] + sq[2]), 1e-12 * l_ref * l_ref)
    inv = 1.0 / den
    e0x = np.concatenate((e0, e0[:2]))
    e1x = np.concatenate((e1, e1[:2]))
    kb = e0x[1:4] * e1x[2:5]
    kb -= e0x[2:5] * e1x[1:4]
    kb *= 2.0 * inv
    sq = kb * kb
    kk = sq[0] + sq[1] + sq[2]
    s = np.sqrt(kk + _EPS_KAPPA**2)
    ux = np.concatenate((kb, kb[:2]))
    ux /= s  # u = κb/s, the gradient of s = |κb| w.r.t. κb
    # ∂κb/∂e0 = (−2[e1]× − κb ∂den/∂e0ᵀ)/den, ∂κb/∂e1 = (2[e0]× − κb ∂den/∂e1ᵀ)/den,
    # contracted with u; u·κb = |κb|²/s
    c = kk / s
    ge = np.empty((6, *n0.shape))
    g0 = ge[0:3]
    np.multiply(e1x[1:4], ux[2:5], out=g0)
    g0 -= e1x[2:5] * ux[1:4]
    g0 *= 2.0
    g0 -= (c * (n1 / n0)) * e0 + c * e1
    g0 *= inv
    g1 = ge[3:6]
    np.multiply(ux[1:4], e0x[2:5], out=g1)
    g1 -= ux[2:5] * e0x[1:4]
    g1 *= 2.0
    g1 -= (c * (n0 / n1)) * e1 + c * e0
    g1 *= inv
    return s, ge


class _Terms:
    """Intermediate results of one energy/gradient evaluation (reused by the Hessian)."""

    energy: float
    grad: FloatArray
    x: FloatArray
    ev: FloatArray  # (3, n): edge vectors, components as rows
    e0: FloatArray  # (3, n): incoming edge at each node
    length: FloatArray
    stretch: FloatArray
    t: FloatArray
    ge: FloatArray  # (6, n): ∂s/∂(e0, e1) of each bending term
    gp: FloatArray  # (6, 6, n): the same at the six forward-difference probes
    ds: FloatArray
    contact: tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]] | None
    fric: tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]] | None
    hnode: FloatArray | None  # (n, 3, 3): contact and friction blocks, built lazily
    probed: tuple[IntArray, FloatArray] | None  # free positions, their normals (3, m, 3)


class _StepProblem:
    """Energy of one step's equilibrium over the free nodes' coordinates.

    The clamped nodes, the lagged friction anchors and the contact normal forces are
    frozen at construction; :meth:`energy`, :meth:`gradient` and :meth:`evaluate` take
    the free coordinates ``y`` (3·n_free,) in m.  The benchmark's SLSQP reference
    minimises exactly :meth:`energy`.
    """

    def __init__(self, sim: BagRimSim, *, friction: bool = True) -> None:
        ph = sim.physics
        self.sim = sim
        self.n = ph.n_nodes
        self.nxt, self.prv = sim._nxt, sim._prv
        self.x_full = sim._x.copy()
        self.free = sim._free_nodes
        self.l0 = ph.edge_length
        self.ks = ph.axial_stiffness / self.l0
        # DER bending B (|κb| − κ0)² / (2 l_v) with Voronoi length l_v = l0
        self.kb = ph.stiffness / self.l0
        theta0 = ph.rest_curvature * self.l0
        k0 = 2.0 * math.tan(0.5 * theta0)
        self.s0 = math.sqrt(k0 * k0 + _EPS_KAPPA**2)
        self.w = ph.node_weight
        self.kc = ph.contact_stiffness
        self.margin = ph.contact_margin
        self.has_contact = sim.obj is not None or bool(sim._boxes)
        self.mu = ph.friction
        lam = sim._contact_lambda if friction else np.zeros(self.n)
        self.fric_nodes = np.flatnonzero((lam > 0.0) & (self.mu > 0.0))
        self.fric_force = self.mu * lam[self.fric_nodes]
        # anchors: where the contact nodes were at the last equilibrium (not where the
        # warm start put them)
        self.fric_anchor = sim._x_equilibrium[self.fric_nodes].copy()
        nrm = sim._contact_normal[self.fric_nodes]
        self.fric_proj = np.eye(3)[None] - nrm[:, :, None] * nrm[:, None, :]
        self.fd_h = 1e-6 * self.l0
        # free nodes (positions in ``free``) whose normal probes are queried together with
        # the surface distances of a gradient evaluation: those near contact at the last one
        self._probe_nodes: IntArray = np.zeros(0, dtype=np.intp)

    def _full(self, y: FloatArray) -> FloatArray:
        x = self.x_full.copy()
        x[self.free] = y.reshape(-1, 3)
        return x

    def energy(self, y: FloatArray) -> float:
        """Total energy, J, of the free coordinates ``y`` (3·n_free,), m."""
        return self.evaluate(y, 0)[0]

    def gradient(self, y: FloatArray) -> FloatArray:
        """Gradient of :meth:`energy`, N, shape (3·n_free,)."""
        g = self.evaluate(y, 1)[1]
        if g is None:  # pragma: no cover - always built for order >= 1
            raise RuntimeError("gradient not assembled")
        return g

    def contact_state(
        self, x: FloatArray, st: _Terms | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Normal contact force magnitude (n,), N, and contact normals (n,3) at ``x``.

        ``st``, when given, is an evaluation (with gradient) at ``x``: its surface query
        is reused.
        """
        lam = np.zeros(self.n)
        nrm = np.zeros((self.n, 3))
        if not self.has_contact:
            return lam, nrm
        if st is not None and st.contact is not None:
            _, d, nn, pen, _ = st.contact
        else:
            d, nn = self.sim._surface(x[self.free])
            pen = np.maximum(self.margin - d, 0.0)
        lam[self.free] = self.kc * pen * pen / self.margin
        nrm[self.free] = nn
        return lam, nrm

    def evaluate(
        self,
        y: FloatArray,
        order: int,
        *,
        projected: bool = False,
        tension: FloatArray | None = None,
    ) -> tuple[float, FloatArray | None, FloatArray | None]:
        """Energy (J), and with ``order`` ≥ 1 its gradient, with 2 its banded Hessian.

        The Hessian is returned in the upper banded storage of
        ``scipy.linalg.solveh_banded``; it is the exact Hessian (the surface curvature
        of the contact term by differences of its normals).  With ``projected``,
        every term's block is made positive semi-definite (compressed springs lose their
        transverse stiffness, bending blocks have their negative eigenvalues clipped), so
        the sum is too.  ``tension`` (n,), N, replaces the springs' own tension
        ``EA·(L − l0)/l0`` in their geometric (transverse) stiffness: the mixed
        formulation of :meth:`BagRimSim._solve`.
        """
        if order == 0:
            return self._terms(y, gradient=False).energy, None, None
        st = self._terms(y, gradient=True)
        if order == 1:
            return st.energy, st.grad, None
        return st.energy, st.grad, self.hessian(st, projected=projected, tension=tension)

    def _terms(self, y: FloatArray, *, gradient: bool) -> _Terms:
        """Energy, and optionally gradient, at ``y``, keeping what the Hessian needs."""
        x = self._full(y)
        st = _Terms()
        st.contact = None
        st.probed = None
        st.hnode = None
        # ---- stretching (edge i joins node i and i+1)
        ev = x.take(self.nxt, axis=0)
        ev -= x
        evt = np.ascontiguousarray(ev.T)  # components as rows
        sq = evt * evt
        length = np.sqrt(sq[0] + sq[1] + sq[2])
        stretch = length - self.l0
        energy = 0.5 * self.ks * float(stretch @ stretch)
        # ---- bending at node i (e0 = edge i-1, e1 = edge i)
        e0t = evt.take(self.prv, axis=1)
        if gradient:
            # with the six forward-difference probes of the Hessian in the same batch
            pert = self.sim._fd_perturbation
            s_all, g_all = _curvature_norm(
                e0t[:, None, :] + pert[0], evt[:, None, :] + pert[1], self.l0
            )
            sb, get = s_all[0], g_all[:, 0]
            st.gp = g_all[:, 1:]
        else:
            sb, get = _curvature_norm(e0t, evt, self.l0)
        ds = sb - self.s0
        energy += 0.5 * self.kb * float(ds @ ds)
        # ---- gravity
        energy += self.w * float(np.sum(x[:, 2]))
        # ---- contact with the object and boxes (free nodes only)
        probed: tuple[IntArray, FloatArray] | None = None
        if self.has_contact:
            xf = x[self.free]
            cand = self._probe_nodes
            if gradient and cand.size:
                # the normal probes of the contact Hessian in the same surface query
                pts = np.concatenate((xf, _normal_probes(xf[cand]).reshape(-1, 3)))
                d_all, n_all = self.sim._surface(pts)
                nfree = xf.shape[0]
                dist, nn = d_all[:nfree], n_all[:nfree]
                probed = (cand, n_all[nfree:].reshape(3, cand.size, 3))
            else:
                dist, nn = self.sim._surface(xf)
            if gradient:
                self._probe_nodes = np.flatnonzero(dist < self.margin + _PROBE_BAND)
            pen = np.maximum(self.margin - dist, 0.0)
            energy += self.kc / (3.0 * self.margin) * float(np.sum(pen**3))
        # ---- lagged, smoothed Coulomb friction
        if self.fric_nodes.size:
            dx = x[self.fric_nodes] - self.fric_anchor
            tang = np.einsum("iab,ib->ia", self.fric_proj, dx)
            slip = np.sqrt(dot_rows(tang, tang))
            small = slip < _FRICTION_EPS
            psi = np.where(small, 0.5 * slip**2 / _FRICTION_EPS, slip - 0.5 * _FRICTION_EPS)
            energy += float(self.fric_force @ psi)
        st.energy = energy
        if not gradient:
            return st

        tt = evt / length  # unit edge vectors, components as rows
        f = (self.ks * stretch) * tt
        gradt = f.take(self.prv, axis=1)
        gradt -= f
        gedge = (self.kb * ds) * get  # dE_i/d(e0, e1), (6, n)
        gradt += gedge[0:3]
        gradt -= gedge[3:6]  # node i
        gradt -= gedge[0:3].take(self.nxt, axis=1)  # node i-1 of term i+1
        gradt += gedge[3:6].take(self.prv, axis=1)  # node i+1 of term i-1
        gradt[2] += self.w
        grad = gradt.T
        t = tt.T
        st.fric = None
        if self.has_contact:
            active = pen > 0.0
            st.contact = (x, dist, nn, pen, active)
            st.probed = probed
            act = np.flatnonzero(active)
            if act.size:
                pa = pen[act]
                grad[self.free[act]] -= (self.kc * pa * pa / self.margin)[:, None] * nn[act]
        if self.fric_nodes.size:
            coef = self.fric_force / np.where(small, _FRICTION_EPS, np.maximum(slip, 1e-300))
            grad[self.fric_nodes] += coef[:, None] * tang
            st.fric = (coef, tang, slip, small)
        st.grad = grad[self.free].ravel()
        st.x, st.ev, st.e0, st.length, st.stretch = x, evt, e0t, length, stretch
        st.t, st.ge, st.ds = t, get, ds
        return st

    def node_hessian(self, st: _Terms) -> FloatArray:
        """Per-node 3×3 Hessian blocks (n, 3, 3) of contact and friction at ``st``, N/m.

        Contact: ``k_n n nᵀ − f ∇²d`` with the surface's curvature ``∇²d = ∇n`` by forward
        differences of the normals (all probes in one query); friction: the smoothed
        Coulomb term's Hessian.  Built only when a Hessian is needed.
        """
        if st.hnode is not None:
            return st.hnode
        hdiag = np.zeros((self.n, 3, 3))
        if st.contact is not None:
            x, _, nn, pen, active = st.contact
            act = np.flatnonzero(active)
            m = act.size
            if m:
                na = nn[act]
                pa = pen[act]
                kn = 2.0 * self.kc * pa / self.margin
                # the surface's curvature: − f′ ∇²d, with ∇²d = ∇n by forward differences
                nk = np.empty((3, m, 3))
                have = np.zeros(m, dtype=bool)
                if st.probed is not None:  # probed with the distances
                    cand, cand_n = st.probed
                    pos = np.minimum(np.searchsorted(cand, act), cand.size - 1)
                    have = cand[pos] == act
                    nk[:, have] = cand_n[:, pos[have]]
                if not np.all(have):
                    miss = ~have
                    xa = x[self.free[act[miss]]]
                    nk[:, miss] = self.sim._surface(_normal_probes(xa).reshape(-1, 3))[1].reshape(
                        3, -1, 3
                    )
                nk -= na
                nk /= _NORMAL_FD  # (probe axis k, node, normal component i): ∂n_i/∂x_k
                dn = np.transpose(nk, (1, 2, 0))
                hess_d = 0.5 * (dn + np.transpose(nk, (1, 0, 2)))
                force = self.kc * pa * pa / self.margin
                blk = kn[:, None, None] * na[:, :, None] * na[:, None, :]
                blk -= force[:, None, None] * hess_d
                hdiag[self.free[act]] = blk
        if st.fric is not None:
            coef, tang, slip, small = st.fric
            tt = tang[:, :, None] * tang[:, None, :]
            tt /= (np.where(small, 1.0, slip) ** 2)[:, None, None]
            tt[small] = 0.0
            hdiag[self.fric_nodes] += coef[:, None, None] * (self.fric_proj - tt)
        st.hnode = hdiag
        return hdiag

    def hessian(
        self, st: _Terms, *, projected: bool = False, tension: FloatArray | None = None
    ) -> FloatArray:
        """Banded Hessian at the state of :meth:`_terms` (see :meth:`evaluate`)."""
        n = self.n
        t, length = st.t, st.length
        trans = st.stretch / length if tension is None else tension / (self.ks * length)
        if projected:
            trans = np.maximum(trans, 0.0)
        # springs: EA/l0 (t tᵀ + τ (I − t tᵀ)), τ the transverse (geometric) factor,
        # stored (row, column, edge)
        tc = t.T
        kblk = tc[:, None, :] * tc[None, :, :]
        kblk *= self.ks * (1.0 - trans)
        kblk.reshape(9, n)[::4] += self.ks * trans
        # bending: k_b (∇s ∇sᵀ + (s − s0) ∇²s), ∇²s by forward differences of ∇s
        # (the probes were evaluated with the gradient); layout (component, probe, n)
        ge, ds = st.ge, st.ds
        hss = st.gp - ge[:, None, :]
        hss += np.transpose(hss, (1, 0, 2))
        hss *= (0.5 / self.fd_h) * ds
        het = ge[:, None, :] * ge[None, :, :]
        het += hss
        if projected:
            w, v = np.linalg.eigh(np.transpose(het, (2, 0, 1)))
            he_p = np.einsum("nij,nj,nkj->nik", v, np.maximum(w, 0.0), v)
            het = np.ascontiguousarray(np.transpose(he_p, (1, 2, 0)))
        het *= self.kb
        # node-pair blocks: term i acts on nodes (i−1, i, i+1) through e0 = x_i − x_{i−1},
        # e1 = x_{i+1} − x_i; with he = [[A, C], [Cᵀ, B]] its node blocks are
        # (i−1,i−1) A, (i−1,i) C − A, (i−1,i+1) −C, (i,i) A − C − Cᵀ + B, (i,i+1) C − B,
        # (i+1,i+1) B; edge i adds K_i to (i,i), (i+1,i+1) and −K_i to (i,i+1).
        # Blocks are stored (block, row, column, node).
        nxt, prv = self.nxt, self.prv
        a_blk, c_blk = het[:3, :3], het[:3, 3:]
        b_blk, ct_blk = het[3:, 3:], het[3:, :3]
        a_next, c_next = a_blk.take(nxt, axis=2), c_blk.take(nxt, axis=2)
        blocks = np.empty((3, 3, 3, n))
        diag = blocks[0]
        np.add(a_next, a_blk, out=diag)
        diag -= c_blk
        diag -= ct_blk
        diag += b_blk
        diag += b_blk.take(prv, axis=2)
        diag += kblk
        diag += kblk.take(prv, axis=2)
        if st.contact is not None or st.fric is not None:
            diag += np.transpose(self.node_hessian(st), (1, 2, 0))
        off1 = blocks[1]  # (i, i+1)
        np.subtract(c_next, a_next, out=off1)
        off1 += c_blk
        off1 -= b_blk
        off1 -= kblk
        np.negative(c_next, out=blocks[2])  # (i, i+2)
        src, dest, unique = self.sim._band_map
        u = self.sim._band_u
        nf = self.sim._nf
        vals = blocks.reshape(-1)[src]
        if unique:
            ab = np.zeros((u + 1) * nf)
            ab[dest] = vals
        else:  # a ring so small that two block pairs share an entry
            ab = np.asarray(
                np.bincount(dest, weights=vals, minlength=(u + 1) * nf), dtype=np.float64
            )
        out: FloatArray = ab.reshape(u + 1, nf)
        return out


def _checked_physics(ph: RimPhysics) -> RimPhysics:
    """Validate every parameter; raise ValueError/TypeError naming the bad one."""
    n = check_int(ph.n_nodes, "n_nodes", minimum=1)
    k = check_int(ph.clamp_nodes, "clamp_nodes", minimum=1)
    if n < 2 * k + 4:
        raise ValueError(
            f"n_nodes must be at least 2*clamp_nodes + 4 = {2 * k + 4} (each free arc needs "
            f"two nodes), got {n}"
        )
    vals: dict[str, Any] = {"n_nodes": n, "clamp_nodes": k}
    for name in ("perimeter", "axial_stiffness", "contact_stiffness", "contact_margin"):
        vals[name] = check_positive(getattr(ph, name), name)
    for name in ("stiffness", "mass", "fabric_mass", "friction", "gravity", "handle_length"):
        vals[name] = check_positive(getattr(ph, name), name, allow_zero=True)
    vals["rest_curvature"] = check_positive(ph.rest_curvature, "rest_curvature", allow_zero=True)
    share = check_finite_scalar(ph.fabric_share, "fabric_share")
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"fabric_share must lie in [0, 1], got {share}")
    vals["fabric_share"] = share
    if vals["rest_curvature"] * vals["perimeter"] / n >= math.pi:
        raise ValueError("rest_curvature is too large for the node spacing")
    return replace(ph, **vals)


def _randomised(ph: RimPhysics, gen: np.random.Generator, fixed_curvature: bool) -> RimPhysics:
    """Draw a bag from the population around ``ph`` (see :class:`BagRimSim`)."""
    per = ph.perimeter * float(gen.uniform(0.98, 1.02))
    out = replace(
        ph,
        perimeter=per,
        stiffness=ph.stiffness * float(2.0 ** gen.uniform(-1.0, 1.0)),
        axial_stiffness=ph.axial_stiffness * float(2.0 ** gen.uniform(-1.0, 1.0)),
        mass=ph.mass * float(gen.uniform(0.7, 1.3)),
        fabric_mass=ph.fabric_mass * float(gen.uniform(0.7, 1.3)),
        friction=float(gen.uniform(0.1, 0.6)),
        rest_curvature=ph.rest_curvature if fixed_curvature else 2.0 * math.pi / per,
    )
    return _checked_physics(out)
