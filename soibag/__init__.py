"""soibag: dual-arm robotic bagging with constraint-aware structure-of-interest planning.

The bag's opening rim (the structure of interest, SOI) is an ordered ring of keypoints
``(n_x, 3)`` in metres; soibag estimates it from depth images, generates the bagging
shape from the object's bottom outline, plans a deformation path on the stable-shape
manifold, and drives two arms along it.  See the documentation's conventions page.

The main entry points are re-exported here and imported on first use, so
``import soibag`` stays cheap: ``soibag.bagging_soi`` is ``soibag.ellipse_fit.bagging_soi``.
"""

from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Re-exported name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "Frame": "soibag.frames",
    "plane_frame": "soibag.frames",
    "BaggableObject": "soibag.objects",
    "catalogue": "soibag.objects",
    "load_object": "soibag.objects",
    "BaggingSOI": "soibag.ellipse_fit",
    "bagging_soi": "soibag.ellipse_fit",
    "ellipse_perimeter": "soibag.geometry",
    "Ellipse3D": "soibag.geometry",
    "project_stable": "soibag.stable_projection",
    "Box": "soibag.geometry",
    "Scene": "soibag.scene",
    "PlannerConfig": "soibag.planning",
    "SOIPlan": "soibag.planning",
    "plan_soi_path": "soibag.planning",
    "SPRConfig": "soibag.spr_gmm",
    "SPRTracker": "soibag.spr_gmm",
    "spr_register": "soibag.spr_gmm",
    "rim_cloud": "soibag.perception",
    "BagRimSim": "soibag.sim",
    "SimDepthCamera": "soibag.sim",
    "SafetyLimits": "soibag.hardware.safety",
    "saturate": "soibag.hardware.safety",
    "BaggingTask": "soibag.loop",
    "BaggingController": "soibag.loop",
    "run_bagging": "soibag.loop",
}

__all__ = [
    "BagRimSim",
    "BaggableObject",
    "BaggingController",
    "BaggingSOI",
    "BaggingTask",
    "Box",
    "Ellipse3D",
    "Frame",
    "PlannerConfig",
    "SOIPlan",
    "SPRConfig",
    "SPRTracker",
    "SafetyLimits",
    "Scene",
    "SimDepthCamera",
    "__version__",
    "bagging_soi",
    "catalogue",
    "ellipse_perimeter",
    "load_object",
    "plan_soi_path",
    "plane_frame",
    "project_stable",
    "rim_cloud",
    "run_bagging",
    "saturate",
    "spr_register",
]

if TYPE_CHECKING:
    from soibag.ellipse_fit import BaggingSOI, bagging_soi
    from soibag.frames import Frame, plane_frame
    from soibag.geometry import Box, Ellipse3D, ellipse_perimeter
    from soibag.hardware.safety import SafetyLimits, saturate
    from soibag.loop import BaggingController, BaggingTask, run_bagging
    from soibag.objects import BaggableObject, catalogue, load_object
    from soibag.perception import rim_cloud
    from soibag.planning import PlannerConfig, SOIPlan, plan_soi_path
    from soibag.scene import Scene
    from soibag.sim import BagRimSim, SimDepthCamera
    from soibag.spr_gmm import SPRConfig, SPRTracker, spr_register
    from soibag.stable_projection import project_stable


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'soibag' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(__all__)


# A library never configures logging for its users; it only stays quiet by default.
logging.getLogger(__name__).addHandler(logging.NullHandler())
