"""The built-in bag simulator: a physical rim held by two arms."""

from soibag.sim.camera import RimSource, SimDepthCamera, StaticRim, look_at
from soibag.sim.rim import BagRimSim, GraspSlip, RimPhysics, StepReport

__all__ = [
    "BagRimSim",
    "GraspSlip",
    "RimPhysics",
    "RimSource",
    "SimDepthCamera",
    "StaticRim",
    "StepReport",
    "look_at",
]
