"""Shared constants and builders of the test suite.

Test modules import them directly (``from helpers import OMEGA, render_curve``); pytest
puts this directory on ``sys.path``.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from soibag.ellipse_fit import bagging_soi
from soibag.errors import SoibagWarning
from soibag.geometry import Box
from soibag.hardware.protocols import CameraIntrinsics, RGBDFrame
from soibag.objects import catalogue
from soibag.scene import Scene
from soibag.sim.camera import SimDepthCamera, StaticRim, look_at
from soibag.synthetic import RimCurve

#: The paper's bag: rim perimeter ω, metres.
OMEGA = 0.68
#: Keypoints per rim in the planning tests.
N_X = 16
#: A small pinhole camera for perception tests.
SMALL_CAMERA = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
#: Its pose: above and in front of a rim at 0.45 m.
FRONT_POSE = look_at((0.0, -0.40, 1.00), (0.0, 0.0, 0.45))


@contextlib.contextmanager
def no_soibag_warning() -> Iterator[None]:
    """A block in which any :class:`~soibag.errors.SoibagWarning` is an error."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", SoibagWarning)
        yield


def render_curve(
    curve: RimCurve,
    intrinsics: CameraIntrinsics = SMALL_CAMERA,
    T_world_camera: np.ndarray = FRONT_POSE,
    *,
    tube_radius: float = 0.004,
    occluders: Sequence[Box] = (),
    rng: int = 0,
) -> RGBDFrame:
    """A noise-free RGB-D frame of a synthetic rim (and box occluders) over a grey table."""
    source = StaticRim(curve.nodes(400), occluders=occluders)
    camera = SimDepthCamera(
        source, rng=rng, intrinsics=intrinsics, T_world_camera=T_world_camera,
        tube_radius=tube_radius, render_grippers=False, background="table",
        table_color=(110, 110, 100), depth_noise=0.0, dropout=0.0, outliers=0.0,
    )
    return camera.capture()


def box_between(lo: Sequence[float], hi: Sequence[float]) -> Box:
    """The axis-aligned box with corners ``lo`` and ``hi``."""
    a, b = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return Box(center=0.5 * (a + b), size=b - a)


def grapefruit_soi(n_x: int = N_X) -> tuple[Scene, np.ndarray, np.ndarray]:
    """The grapefruit's scene and its bagging SOI ``x†`` and goal ``x*`` (ω = 0.68 m)."""
    obj = catalogue()["grapefruit"]
    soi = bagging_soi(obj.bottom_vertices(), OMEGA, n_x)
    return Scene(obj), soi.x_dagger, soi.x_star


class Corrupting(concurrent.futures.Executor):
    """Hands every job to ``inner``, one of them with an argument its worker refuses."""

    def __init__(
        self, inner: concurrent.futures.Executor, bad: Callable[[Any], Any | None]
    ) -> None:
        self.inner, self.bad = inner, bad

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def, override]
        first = self.bad(args[0])
        return self.inner.submit(fn, *((first,) if first is not None else args[:1]), *args[1:])
