"""The closed bagging loop under its former name: :mod:`soibag.loop` re-exported.

Every public name this module had is importable from here as before; the loop itself
lives in :mod:`soibag.loop`, one module per concern, and the polygon helpers in
:mod:`soibag.geometry`.
"""

from soibag import loop
from soibag.geometry import (
    encircle_placement,
    points_in_polygon,
    polygon_distance,
    signed_clearance,
)
from soibag.loop import *  # noqa: F403 - this module is the loop's names under another name

__all__ = [
    *loop.__all__,
    "encircle_placement",
    "points_in_polygon",
    "polygon_distance",
    "signed_clearance",
]
