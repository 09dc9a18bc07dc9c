"""What to bag: :class:`BaggingTask` (the object, the bag, the bagging SOI's parameters)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_int, check_positive, check_ring, check_vector
from soibag.ellipse_fit import LAMBDAS_EXPERIMENT, BaggingSOI, bagging_soi
from soibag.errors import ControlFault, PlanningFailed, SoibagError
from soibag.frames import align_ring, rotvec_matrices
from soibag.objects import BaggableObject
from soibag.planning import PlannerConfig, SOIPlan, plan_soi_path
from soibag.scene import RimTool, Scene

__all__ = ["BaggingTask", "gripper_tools", "plan_task", "task_soi"]

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, repr=False)
class BaggingTask:
    """What to bag: the object, the bag, and the bagging SOI's parameters.

    Parameters
    ----------
    obj : BaggableObject
        The object; its bottom outline ``V`` gives the bagging SOI (eq20).
    perimeter : float or None
        The bag's nominal rim length ``ω``, m; ``None``: unknown, measured by the loop
        at the first frame (:mod:`soibag.loop.perimeter`, which also checks a given one).
    n_x : int, optional
        Number of SOI keypoints.
    gamma : float, optional
        Lift ``γ`` of ``x*`` above ``x†`` (eq46), m.
    scene : Scene, optional
        Object and obstacles for planning; default ``Scene(obj)``.
    lambda1, lambda2, lambda3 : float, optional
        Bounds of C1–C3 of the bagging SOI; default
        :data:`~soibag.ellipse_fit.LAMBDAS_EXPERIMENT` (the paper's experiments).

    Raises
    ------
    TypeError
        ``obj`` is not a BaggableObject or ``scene`` not a Scene.
    ValueError
        A non-positive or non-finite perimeter, gamma or bound, or fewer than 3 keypoints.
    """

    obj: BaggableObject
    perimeter: float | None
    n_x: int = 32
    gamma: float = 0.05
    scene: Scene | None = None
    lambda1: float = LAMBDAS_EXPERIMENT.lambda1
    lambda2: float = LAMBDAS_EXPERIMENT.lambda2
    lambda3: float = LAMBDAS_EXPERIMENT.lambda3

    __repr__ = summary_repr

    def __post_init__(self) -> None:
        if not isinstance(self.obj, BaggableObject):
            raise TypeError(f"obj must be a BaggableObject, got {type(self.obj).__name__}")
        if self.scene is not None and not isinstance(self.scene, Scene):
            raise TypeError(f"scene must be a Scene or None, got {type(self.scene).__name__}")
        if self.perimeter is not None:
            object.__setattr__(self, "perimeter", check_positive(self.perimeter, "perimeter (m)"))
        object.__setattr__(self, "n_x", check_int(self.n_x, "n_x", minimum=3))
        for name in ("gamma", "lambda1", "lambda2", "lambda3"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))

    @property
    def known_perimeter(self) -> float:
        """``perimeter``, m; raises ``ValueError`` when it is None (not measured yet)."""
        if self.perimeter is None:
            raise ValueError(
                "the task's perimeter is unknown (None): measure it first (the loop does, "
                "at the first frame)"
            )
        return self.perimeter

    def with_perimeter(self, perimeter: float) -> BaggingTask:
        """The same task with ``perimeter`` (m): a measured one in place of None."""
        return replace(self, perimeter=perimeter)

    @property
    def planning_scene(self) -> Scene:
        """The scene the planner avoids: ``scene``, or ``Scene(obj)``."""
        return self.scene if self.scene is not None else Scene(self.obj)


def task_soi(task: BaggingTask) -> BaggingSOI:
    """The task's bagging SOI ``x†``, ``x*`` (eq16–eq46).

    Parameters
    ----------
    task : BaggingTask
        The object, the perimeter, ``n_x``, ``γ`` and the bounds of C1–C3.

    Returns
    -------
    BaggingSOI

    Raises
    ------
    ControlFault
        No bagging SOI satisfies C1–C3 (``kind="plan_failed"``).
    ValueError
        The task's perimeter is None (:attr:`BaggingTask.known_perimeter`).
    """
    omega = task.known_perimeter
    try:
        return bagging_soi(
            task.obj.bottom_vertices(), omega, task.n_x, lambda1=task.lambda1,
            lambda2=task.lambda2, lambda3=task.lambda3, gamma=task.gamma,
        )  # fmt: skip
    except (SoibagError, ValueError) as exc:
        raise ControlFault(f"no bagging SOI: {exc}", kind="plan_failed") from exc


def gripper_tools(
    x: ArrayLike, poses: ArrayLike, held_offsets: ArrayLike, clearance: float
) -> tuple[RimTool, RimTool]:
    """The two grippers as :class:`~soibag.scene.RimTool` s on the rim ``x``.

    Gripper ``g`` holds the rim at the keypoint nearest the centre of its held points
    (``p_g + R(φ_g) o``, ``o`` the ``held_offsets``) and reaches from there to its tool
    point ``p_g``: the tool's offset is ``p_g`` minus that centre, in the world, at the
    gripper's orientation now.

    Parameters
    ----------
    x : array_like, shape (n_x, 3)
        The tracked rim, m.
    poses : array_like, shape (12,)
        The arms' pose ``[p_L, φ_L, p_R, φ_R]``, m and rad.
    held_offsets : array_like, shape (2, k, 3)
        The held points in each gripper's frame at zero rotation, m
        (:attr:`~soibag.loop.GuardConfig.held_points`).
    clearance : float
        The tools' clearance from the obstacles, m, ``>= 0``.

    Returns
    -------
    tuple of RimTool
        ``"gripper 0"`` (left), ``"gripper 1"`` (right).

    Raises
    ------
    ValueError
        Bad shapes or values (named), or both grippers nearest the same keypoint.
    """
    r = check_ring(x, "x")
    p = check_vector(poses, "poses", 12)
    h = np.asarray(held_offsets, dtype=np.float64)
    if h.ndim != 3 or h.shape[0] != 2 or h.shape[1] < 1 or h.shape[2] != 3:
        raise ValueError(f"held_offsets (m) must have shape (2, k, 3), got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("held_offsets (m) must be finite")
    rot = rotvec_matrices(np.stack([p[3:6], p[9:12]]))
    tips = np.stack([p[0:3], p[6:9]])
    centres = tips + np.einsum("gij,gj->gi", rot, h.mean(axis=1))
    nodes = np.argmin(np.linalg.norm(r[None, :, :] - centres[:, None, :], axis=2), axis=1)
    if int(nodes[0]) == int(nodes[1]):
        raise ValueError(f"both grippers hold the rim nearest keypoint {int(nodes[0])}")
    return (RimTool(int(nodes[0]), tips[0] - r[nodes[0]], clearance, "gripper 0"),
            RimTool(int(nodes[1]), tips[1] - r[nodes[1]], clearance, "gripper 1"))  # fmt: skip


def plan_task(
    task: BaggingTask,
    soi: BaggingSOI,
    x0: FloatArray,
    *,
    planner: str,
    config: PlannerConfig,
    rng: np.random.Generator,
    tools: Sequence[RimTool] = (),
) -> SOIPlan:
    """Plan ``G`` from the tracked rim ``x0`` to the task's ``x†`` and ``x*``.

    With ``tools`` (:func:`gripper_tools`), the plan keeps the grippers clear of the
    obstacles as well as the rim; should that plan fail, the rim alone is planned (a
    warning logged), so the tools never make a task unplannable that was plannable
    without them (the command guard still keeps them clear).

    Parameters
    ----------
    task : BaggingTask
        The task (its perimeter and planning scene).
    soi : BaggingSOI
        :func:`task_soi`.
    x0 : ndarray, shape (n_x, 3)
        The tracked rim, m; ``x†`` and ``x*`` are aligned to its keypoint order.
    planner : str
        :func:`~soibag.planning.plan_soi_path`'s planner.
    config : PlannerConfig
        Its settings.
    rng : numpy.random.Generator
        Its random source.
    tools : sequence of RimTool, optional
        The grippers to keep clear (default none: the rim only).

    Returns
    -------
    SOIPlan

    Raises
    ------
    ControlFault
        The planner failed (``kind="plan_failed"``).
    ValueError
        The task's perimeter is None (:attr:`BaggingTask.known_perimeter`).
    """
    omega = task.known_perimeter
    base = task.planning_scene
    scenes = [base]
    if tools and base.obstacles:
        with_tools = Scene(base.obj, base.obstacles, bag_depth=base.bag_depth, up=base.up,
                           footprint_rule=base.footprint_rule, tools=tuple(tools))  # fmt: skip
        scenes.insert(0, with_tools)
    xd, xs = align_ring(soi.x_dagger, x0), align_ring(soi.x_star, x0)
    for k, scene in enumerate(scenes):
        last = k == len(scenes) - 1
        try:
            plan = plan_soi_path(x0, xd, xs, perimeter=omega, scene=scene,
                                 planner=planner, config=config, rng=rng)  # fmt: skip
        except (PlanningFailed, ValueError) as exc:
            if last:
                raise ControlFault(f"planning failed: {exc}", kind="plan_failed") from exc
            logger.warning("planning with the grippers failed (%s): planning the rim alone", exc)
            continue
        if plan.success or last:
            break
        logger.warning("planning with the grippers failed (%s): planning the rim alone",
                       plan.message)  # fmt: skip
    if not plan.success:
        raise ControlFault(f"planning failed: {plan.message}", kind="plan_failed")
    return plan
