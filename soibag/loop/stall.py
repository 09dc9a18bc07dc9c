"""One stall detector: has a distance stopped improving?"""

from __future__ import annotations

import math

from soibag._validate import check_int, check_positive

__all__ = ["StallDetector"]


class StallDetector:
    """Counts the steps since a distance last improved by a given amount.

    ``update(e)`` takes this step's distance: an ``e`` below the best so far by more than
    ``progress`` becomes the new best and restarts the count; any other adds one.  The
    detector has stalled once the count reaches ``steps``.

    Parameters
    ----------
    steps : int
        Steps without progress that make a stall (>= 1).
    progress : float
        The improvement that counts as progress (> 0), in the distance's unit (m).

    Raises
    ------
    ValueError, TypeError
        A non-positive ``steps`` or ``progress``.
    """

    def __init__(self, steps: int, progress: float) -> None:
        self.steps = check_int(steps, "steps", minimum=1)
        self.progress = check_positive(progress, "progress")
        self.best = math.inf
        self.since = 0

    def reset(self) -> None:
        """Forget the best distance and the count."""
        self.best, self.since = math.inf, 0

    def update(self, e: float) -> bool:
        """Record this step's distance ``e``; True when the detector has stalled."""
        if e < self.best - self.progress:
            self.best, self.since = e, 0
        else:
            self.since += 1
        return self.since >= self.steps

    @property
    def stalled(self) -> bool:
        """Whether ``steps`` steps have passed without progress."""
        return self.since >= self.steps

    def __repr__(self) -> str:
        return f"StallDetector(steps={self.steps}, progress={self.progress}, since={self.since})"
