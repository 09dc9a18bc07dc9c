"""What to bag: :class:`BaggingTask` (the object, the bag, the bagging SOI's parameters)."""

from __future__ import annotations

from dataclasses import dataclass

from soibag._format import summary_repr
from soibag._validate import check_int, check_positive
from soibag.ellipse_fit import LAMBDAS_EXPERIMENT
from soibag.objects import BaggableObject
from soibag.scene import Scene

__all__ = ["BaggingTask"]


@dataclass(frozen=True, repr=False)
class BaggingTask:
    """What to bag: the object, the bag, and the bagging SOI's parameters.

    Parameters
    ----------
    obj : BaggableObject
        The object; its bottom outline ``V`` gives the bagging SOI (eq20).
    perimeter : float
        The bag's nominal rim length ``ω``, m.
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
        A non-positive perimeter, gamma or bound, or fewer than 3 keypoints.
    """

    obj: BaggableObject
    perimeter: float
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
        object.__setattr__(self, "perimeter", check_positive(self.perimeter, "perimeter (m)"))
        object.__setattr__(self, "n_x", check_int(self.n_x, "n_x", minimum=3))
        for name in ("gamma", "lambda1", "lambda2", "lambda3"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))

    @property
    def planning_scene(self) -> Scene:
        """The scene the planner avoids: ``scene``, or ``Scene(obj)``."""
        return self.scene if self.scene is not None else Scene(self.obj)
