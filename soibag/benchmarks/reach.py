"""How wide a rim held at two grasps can open: ``soibag bench reach``.

The bagging SOI ``x†`` (:func:`~soibag.ellipse_fit.bagging_soi`) is an ellipse of the
bag's whole perimeter in the plane of the object's bottom, and the feasibility limit of
:func:`~soibag.benchmarks.robustness.size_limit` is the largest object such an ellipse
can enclose.  A rim held at two points is not such an ellipse: its free arcs sag between
the grasps, so its horizontal projection — what decides whether it passes around the
object — is narrower.  This benchmark measures what a simulated bag can actually hold.

:func:`held_rims` settles one :class:`~soibag.sim.BagRimSim` bag in free space at
``n_shapes`` random grasp configurations: a separation, a height difference and each
gripper's rotation (half of them mirror-symmetric, the way the paper's arms hold a bag).
:func:`enclosure_margin` finds, for an object's bottom outline, the largest clearance
with which one of these held rims encloses it (over the outline's rotation and position
in the rim's plan view).  The margin is a *found* value, a lower bound on what the bag
can do: a configuration the sample misses could do better.

:func:`run_reach` does it for the bag of every trial of
:func:`~soibag.benchmarks.robustness.run_robustness` (bags differ: the simulator draws
each trial's physics), so the two read side by side.  An object whose reach margin is
below the loop's verdict margin (``JudgeConfig.enclose_margin``, 3 mm, plus the
tracker's error) can hardly be bagged with that bag and two grasps by any controller
that, as ours and the paper's, first opens the rim around the outline below the object;
one with a wide margin that the loop fails is the loop's failure.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import as_rng, check_int, check_positive
from soibag.benchmarks.executors import error_text, run_jobs
from soibag.benchmarks.report import format_table
from soibag.benchmarks.robustness import ObjectSpec, robustness_starts
from soibag.benchmarks.table2 import wilson_interval
from soibag.geometry import signed_distances
from soibag.loop.judge import JudgeConfig
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim

__all__ = [
    "HELD_ROTATION",
    "HELD_SEPARATION",
    "HELD_TILT",
    "WITHIN_REACH",
    "HeldRims",
    "Reach",
    "ReachMargin",
    "ReachTrial",
    "enclosure_margin",
    "held_rims",
    "reach_trial",
    "run_reach",
    "split_by_reach",
]

FloatArray = NDArray[np.float64]

#: Range of the grasps' separation, as a fraction of the round rim's diameter ``ω/π``.
HELD_SEPARATION = (0.5, 1.2)
#: Largest height difference of the two grasps, m.
HELD_TILT = 0.05
#: Largest component of each gripper's rotation vector from its start, rad.
HELD_ROTATION = 0.8
#: A trial whose bag, held at two grasps, was found to enclose its object by less than
#: this is beyond the bag's reach (:func:`split_by_reach`): the success test's margin
#: (``JudgeConfig.enclose_margin``), m.
WITHIN_REACH = JudgeConfig().enclose_margin
# The translation search of enclosure_margin: steps of the three 5 × 5 grids, m.
_SEARCH_STEPS = (0.006, 0.002, 0.0007)
# Placement angles of the screening pass (every rim), and the outline rotations checked
# per batch (bounds the memory of a batch to ~10 MB for a 64-gon).
_SCREEN_ANGLES = 12
_ANGLE_BATCH = 6


def _mirror(w: FloatArray) -> FloatArray:
    """A rotation vector mirrored across the plane normal to x (a pseudovector)."""
    out: FloatArray = np.array([w[0], -w[1], -w[2]])
    return out


def _area2(xy: FloatArray) -> float:
    return float(np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(xy[:, 1], np.roll(xy[:, 0], -1)))


def _centred_ccw(xy: FloatArray) -> FloatArray:
    """The polygon counter-clockwise, moved so that its area centroid is the origin."""
    x, y = xy[:, 0], xy[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y  # sums to twice the signed area
    c = np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()])
    # the centroid does not depend on the orientation (both sums change sign)
    out: FloatArray = xy - c / (3.0 * float(cross.sum()))
    return out if cross.sum() > 0.0 else out[::-1]


@dataclass(frozen=True, repr=False)
class HeldRims:
    """Rims held at two grasps in free space (:func:`held_rims`).

    Attributes
    ----------
    outlines : ndarray, shape (K, n_nodes, 2)
        Each rim's horizontal projection, counter-clockwise, its area centroid at the
        origin, m.
    poses : ndarray, shape (K, 12)
        The grasp poses ``r`` that hold each (:meth:`BagRimSim.poses`), m and rad.
    perimeter : float
        The bag's perimeter ``ω``, m.
    bag : int or None
        The bag (:func:`held_rims`'s ``bag``).
    failed : int
        Sampled configurations the simulator could not settle (not in ``outlines``).
    time_s : float
        Wall time of the sampling, s.
    """

    outlines: FloatArray
    poses: FloatArray
    perimeter: float
    bag: int | None
    failed: int
    time_s: float

    __repr__ = summary_repr

    @property
    def area_fractions(self) -> FloatArray:
        """Each projection's area over the round rim's ``ω²/4π``, shape (K,)."""
        a = np.array([0.5 * _area2(o) for o in self.outlines])
        out: FloatArray = a / (self.perimeter**2 / (4.0 * math.pi))
        return out


def held_rims(
    perimeter: float = 0.68,
    n_shapes: int = 300,
    *,
    rng: np.random.Generator | int | None = 0,
    n_nodes: int = 64,
    settle_steps: int = 8,
    bag: int | None = None,
) -> HeldRims:
    """One simulated bag held at ``n_shapes`` random grasp configurations.

    Each configuration starts :class:`~soibag.sim.BagRimSim` (the bag ``bag``) with the
    grasps a separation ``d`` apart, drawn uniformly in :data:`HELD_SEPARATION` times
    ``ω/π``, then moves them in ``settle_steps`` equal steps to a height difference in
    ``±HELD_TILT`` and rotation vectors with components in ``±HELD_ROTATION``.  Every
    other configuration has the right gripper's rotation the mirror image of the left's
    (symmetric about the plane between the grasps); the others draw both.  The settled
    rim is kept when every step converged.

    Parameters
    ----------
    perimeter : float, optional
        The bag's perimeter ``ω``, m.
    n_shapes : int, optional
        Configurations to sample, at least 1.
    rng : numpy.random.Generator or int or None, optional
        The configurations' draws.
    n_nodes : int, optional
        The simulated rim's nodes, at least 8.
    settle_steps : int, optional
        Simulator steps from the start to each configuration, at least 1.
    bag : int or None, optional
        The bag: :class:`~soibag.sim.BagRimSim`'s ``rng`` (the seed
        :func:`~soibag.scenarios.bagging_start` draws for a trial's bag); ``None`` keeps
        the nominal physics.

    Returns
    -------
    HeldRims

    Raises
    ------
    ValueError, TypeError
        A bad perimeter or count.
    RuntimeError
        No configuration could be settled.
    """
    omega = check_positive(perimeter, "perimeter")
    k = check_int(n_shapes, "n_shapes", minimum=1)
    nodes = check_int(n_nodes, "n_nodes", minimum=8)
    steps = check_int(settle_steps, "settle_steps", minimum=1)
    if bag is not None:
        bag = check_int(bag, "bag", minimum=0)
    gen = as_rng(rng)
    t0 = time.perf_counter()
    lo, hi = HELD_SEPARATION
    outlines: list[FloatArray] = []
    poses: list[FloatArray] = []
    failed = 0
    for i in range(k):
        d = float(gen.uniform(lo, hi)) * omega / math.pi
        dz = float(gen.uniform(-HELD_TILT, HELD_TILT))
        left = gen.uniform(-HELD_ROTATION, HELD_ROTATION, 3)
        right = _mirror(left) if i % 2 == 0 else gen.uniform(-HELD_ROTATION, HELD_ROTATION, 3)
        try:
            sim = BagRimSim(omega, nodes, separation=d, rng=bag)
            target = sim.poses()
            target[2] -= 0.5 * dz
            target[8] += 0.5 * dz
            target[3:6], target[9:12] = left, right
            ok = True
            for j in range(steps):
                sim.step((target - sim.poses()) / (steps - j))
                ok = ok and sim.last_step is not None and sim.last_step.success
        except (ValueError, RuntimeError):  # a configuration the simulator refuses
            ok = False
        if not ok:
            failed += 1
            continue
        outlines.append(_centred_ccw(sim.rim()[:, :2]))
        poses.append(sim.poses())
    if not outlines:
        raise RuntimeError(f"none of the {k} sampled grasp configurations settled")
    return HeldRims(
        outlines=np.asarray(outlines),
        poses=np.asarray(poses),
        perimeter=omega,
        bag=bag,
        failed=failed,
        time_s=time.perf_counter() - t0,
    )


@dataclass(frozen=True, repr=False)
class ReachMargin:
    """The best enclosure of an outline by a held rim (:func:`enclosure_margin`).

    Attributes
    ----------
    margin : float
        The smallest distance of the outline's vertices inside the rim's projection, m
        (negative: some vertex outside, by that much).
    index : int
        The rim (row of :attr:`HeldRims.outlines`).
    angle : float
        The outline's rotation about its vertex centroid, rad.
    shift : ndarray, shape (2,)
        Where that centroid sits relative to the rim's area centroid, m.
    """

    margin: float
    index: int
    angle: float
    shift: FloatArray

    __repr__ = summary_repr


def _rotations(v: FloatArray, angles: FloatArray) -> FloatArray:
    """``v`` (m, 2) rotated by each angle: (A, m, 2)."""
    c, s = np.cos(angles), np.sin(angles)
    out: FloatArray = np.stack(
        [c[:, None] * v[None, :, 0] - s[:, None] * v[None, :, 1],
         s[:, None] * v[None, :, 0] + c[:, None] * v[None, :, 1]],
        axis=-1,
    )  # fmt: skip
    return out


def enclosure_margin(
    outline: ArrayLike, rims: HeldRims, *, angles: int = 24, candidates: int = 4
) -> ReachMargin:
    """The largest clearance with which one of the held rims encloses ``outline``.

    Every rim is screened with the outline's centroid on the rim's area centroid at 12
    rotations; the ``candidates`` best are then searched over ``angles`` rotations and, per
    rotation, a translation refined on three 5 × 5 grids (steps 6, 2 and 0.7 mm).

    Parameters
    ----------
    outline : array_like, shape (m, 2) or (m, 3)
        The object's bottom outline (its vertices; ``z`` is ignored), m, m ≥ 1.
    rims : HeldRims
        The rims (:func:`held_rims`).
    angles : int, optional
        Rotations of the outline searched per candidate (over a full turn), at least 1.
    candidates : int, optional
        Rims searched in full, at least 1.

    Returns
    -------
    ReachMargin

    Raises
    ------
    ValueError, TypeError
        A bad outline (shape, non-finite), ``rims`` not a HeldRims, or a bad count.
    """
    v = np.asarray(outline, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] < 1 or v.shape[1] not in (2, 3) or not np.all(np.isfinite(v)):
        raise ValueError(f"outline must be finite with shape (m, 2) or (m, 3), got {v.shape}")
    if not isinstance(rims, HeldRims):
        raise TypeError(f"rims must be a HeldRims, got {type(rims).__name__}")
    n_ang = check_int(angles, "angles", minimum=1)
    n_cand = check_int(candidates, "candidates", minimum=1)
    v = v[:, :2] - v[:, :2].mean(axis=0)
    screen = _rotations(v, 2.0 * math.pi * np.arange(_SCREEN_ANGLES) / _SCREEN_ANGLES)
    quick = np.array(
        [signed_distances(screen, rim, check=False).min(axis=1).max() for rim in rims.outlines]
    )
    theta = 2.0 * math.pi * np.arange(n_ang) / n_ang
    turned = _rotations(v, theta)
    offsets = np.arange(-2, 3, dtype=np.float64)
    grid = np.stack(np.meshgrid(offsets, offsets), axis=-1).reshape(-1, 2)  # (25, 2)
    best = ReachMargin(-math.inf, -1, 0.0, np.zeros(2))
    for k in np.argsort(quick)[::-1][:n_cand]:
        rim = rims.outlines[k]
        for b in range(0, n_ang, _ANGLE_BATCH):
            pts = turned[b : b + _ANGLE_BATCH]  # (a, m, 2)
            t = np.zeros((pts.shape[0], 2))  # each rotation's own translation
            for h in _SEARCH_STEPS:
                trial = t[:, None, :] + h * grid[None]  # (a, 25, 2)
                d = signed_distances(pts[:, None] + trial[:, :, None], rim, check=False)
                m = d.min(axis=2)  # (a, 25)
                j = np.argmax(m, axis=1)
                t = trial[np.arange(pts.shape[0]), j]
                value = m[np.arange(pts.shape[0]), j]
            a = int(np.argmax(value))
            if float(value[a]) > best.margin:
                best = ReachMargin(float(value[a]), int(k), float(theta[b + a]), t[a].copy())
    return best


@dataclass(frozen=True, repr=False)
class ReachTrial:
    """The reach of one trial's bag over its object (:func:`reach_trial`).

    Attributes
    ----------
    obj : ObjectSpec
        The object.
    start : int
        The start's index for that object (as in ``soibag bench robustness``).
    bag : int
        The bag (:func:`held_rims`'s ``bag``).
    margin : ReachMargin
        The best enclosure found.
    separation : float
        Distance between the two grasps that hold it, m.
    area : float
        Its plan-view area over the round rim's.
    max_area : float
        The largest plan-view area fraction among the bag's held rims.
    failed : int
        Configurations that did not settle.
    time_s : float
        Wall time, s.
    """

    obj: ObjectSpec
    start: int
    bag: int
    margin: ReachMargin
    separation: float
    area: float
    max_area: float
    failed: int
    time_s: float

    __repr__ = summary_repr


def reach_trial(
    obj: ObjectSpec, start: int, bag: int, n_shapes: int, rng: int, perimeter: float
) -> ReachTrial:
    """The reach margin of ``obj`` for one bag (a pure function: safe in a worker).

    Parameters
    ----------
    obj : ObjectSpec
        The object.
    start : int
        The start's index (recorded only).
    bag : int
        The bag (:func:`held_rims`).
    n_shapes : int
        Held rims to sample.
    rng : int
        Their draws.
    perimeter : float
        The bag's perimeter, m.

    Returns
    -------
    ReachTrial
    """
    t0 = time.perf_counter()
    rims = held_rims(perimeter, n_shapes, rng=rng, bag=bag)
    m = enclosure_margin(obj.local_outline(), rims)
    r = rims.poses[m.index]
    fr = rims.area_fractions
    return ReachTrial(
        obj=obj,
        start=start,
        bag=bag,
        margin=m,
        separation=float(np.linalg.norm(r[6:9] - r[0:3])),
        area=float(fr[m.index]),
        max_area=float(fr.max()),
        failed=rims.failed,
        time_s=time.perf_counter() - t0,
    )


@dataclass(frozen=True, repr=False)
class Reach:
    """The reach of each trial's bag over its object (:func:`run_reach`).

    Attributes
    ----------
    trials : tuple of ReachTrial
        Object by object, start by start.
    n_shapes : int
        Held rims sampled per bag.
    seed : int
        The run's seed (the starts' and bags' of ``soibag bench robustness --seed``).
    time_s : float
        Wall time of the whole run, s.
    """

    trials: tuple[ReachTrial, ...]
    n_shapes: int
    seed: int
    time_s: float

    __repr__ = summary_repr

    def to_markdown(self) -> str:
        """A table: each trial's bag, its reach margin and the grasps that hold it."""
        rows = [
            [
                t.obj.name,
                str(t.start),
                t.obj.describe(),
                f"{1e3 * t.margin.margin:.1f}",
                f"{100 * t.separation:.1f}",
                f"{t.area:.2f}",
                f"{t.max_area:.2f}",
            ]
            for t in self.trials
        ]
        head = (
            f"reach of the bags of soibag bench robustness --seed {self.seed} (each trial's "
            f"bag held at {self.n_shapes} random two-grasp configurations in free space); "
            "reach margin: the largest clearance found with which one of them encloses the "
            "object's bottom outline (a lower bound on what the bag can hold; the loop's "
            "verdict needs 3 mm and more); area: its plan view over the round rim's, and the "
            "largest among the bag's held rims"
        )
        table = format_table(
            ["object", "start", "shape", "reach margin mm", "grasp separation cm", "area",
             "largest area"],
            rows,
        )  # fmt: skip
        return f"{head}\n{table}\nwall time {self.time_s:.0f} s\n"

    def to_json(self) -> str:
        """Every trial as JSON."""
        data = {
            "seed": self.seed,
            "shapes": self.n_shapes,
            "trials": [
                {
                    "object": t.obj.name,
                    "shape": t.obj.describe(),
                    "start": t.start,
                    "bag": t.bag,
                    "margin": t.margin.margin,
                    "angle": t.margin.angle,
                    "shift": t.margin.shift.tolist(),
                    "separation": t.separation,
                    "area": t.area,
                    "max_area": t.max_area,
                    "failed": t.failed,
                    "time_s": t.time_s,
                }
                for t in self.trials
            ],
            "time_s": self.time_s,
        }
        return json.dumps(data, indent=1) + "\n"


def run_reach(
    objects: Sequence[ObjectSpec],
    starts_per_object: int = 2,
    *,
    n_shapes: int = 150,
    seed: int = 0,
    perimeter: float = 0.68,
    executor: concurrent.futures.Executor | None = None,
) -> Reach:
    """The reach margin of each robustness trial's bag over its object.

    The bags are those of :func:`~soibag.benchmarks.robustness.robustness_starts` with
    the same objects and ``seed`` (start ``j`` of object ``i``:
    :func:`~soibag.scenarios.bagging_start`'s bag), so the rows match the trials of
    ``soibag bench robustness``; each bag's held rims are drawn with ``rng=seed``.

    Parameters
    ----------
    objects : sequence of ObjectSpec
        The objects (:func:`~soibag.benchmarks.robustness.generate_object_specs`).
    starts_per_object : int, optional
        Starts (bags) per object, at least 1.
    n_shapes : int, optional
        Held rims sampled per bag (:func:`held_rims`).
    seed : int, optional
        The robustness run's seed, at least 0.
    perimeter : float, optional
        The bag's perimeter, m.
    executor : concurrent.futures.Executor, optional
        Where the bags run (default: one after another here).

    Returns
    -------
    Reach

    Raises
    ------
    ValueError, TypeError
        No objects, a non-ObjectSpec, or a bad count, seed or perimeter.
    RuntimeError
        A bag whose held rims could not be computed (its error).
    """
    specs = tuple(objects)
    if not specs:
        raise ValueError("objects must not be empty")
    k = check_int(starts_per_object, "starts_per_object", minimum=1)
    s = check_int(seed, "seed", minimum=0)
    n = check_int(n_shapes, "n_shapes", minimum=1)
    omega = check_positive(perimeter, "perimeter")
    t0 = time.perf_counter()
    jobs = []
    for st in robustness_starts(specs, ["none"], k, seed=s):
        bag = bagging_start(st.obj.build(), st.start_seed).get("rng")
        if bag is None:  # pragma: no cover - bagging_start always draws a bag
            raise RuntimeError("bagging_start drew no bag")
        jobs.append((st.obj, st.start, int(bag), n, s, omega))

    def failed(i: int, exc: BaseException, tb: str) -> ReachTrial:
        raise RuntimeError(f"bag {jobs[i][2]} of {jobs[i][0].name}: {error_text(exc)}") from exc

    results = dict(run_jobs(reach_trial, jobs, executor, failed))
    trials = tuple(results[i] for i in range(len(jobs)))
    return Reach(trials, n, s, time.perf_counter() - t0)


def split_by_reach(
    reach: Reach, robustness: Mapping[str, Any], *, margin: float = WITHIN_REACH
) -> str:
    """The robustness runs counted apart for the trials within and beyond their bag's reach.

    A trial is within reach when its bag held at two grasps was found to enclose the
    object by at least ``margin`` (:attr:`ReachMargin.margin`); beyond it, no controller
    that first opens the rim around the outline below the object can be expected to bag
    it (a found margin is a lower bound, so "beyond" means none was found).  Each run of
    ``robustness`` is matched to the reach trial of the same object and start.

    Parameters
    ----------
    reach : Reach
        :func:`run_reach` of the robustness run's objects and seed.
    robustness : mapping
        What ``soibag bench robustness --out`` wrote, parsed (``json.load``): its
        ``"seed"`` and ``"runs"`` (each with ``"obj"`` (its ``"name"``), ``"start"``,
        ``"fault"``, ``"success"`` by the ground truth and ``"verdict"``, the loop's).
    margin : float, optional
        The reach margin a trial needs to count as within reach, m.

    Returns
    -------
    str
        A Markdown table, fault by fault: the runs within reach and those beyond, each
        bagged of all with its Wilson 95 % interval, the false successes; then the trials
        beyond reach with their margins.

    Raises
    ------
    ValueError
        A robustness run of another seed, a run no reach trial matches, or a margin that
        is not finite.
    KeyError
        A run without one of the fields above.
    """
    if not math.isfinite(margin):
        raise ValueError(f"margin must be finite (m), got {margin}")
    seed = robustness.get("seed")
    if seed != reach.seed:
        raise ValueError(
            f"the robustness run's seed {seed} is not the reach run's {reach.seed}: their "
            "objects and bags differ"
        )
    by_trial = {(t.obj.name, t.start): t for t in reach.trials}
    counts: dict[str, list[int]] = {}  # fault: [within, bagged within, beyond, bagged, false]
    for run in robustness["runs"]:
        key = (str(run["obj"]["name"]), int(run["start"]))
        trial = by_trial.get(key)
        if trial is None:
            raise ValueError(f"no reach trial for {key[0]} start {key[1]} (run reach with the "
                             "robustness run's --objects, --starts and --kinds)")  # fmt: skip
        c = counts.setdefault(str(run["fault"]), [0, 0, 0, 0, 0])
        within = trial.margin.margin >= margin
        ok = bool(run["success"])
        c[0 if within else 2] += 1
        c[1 if within else 3] += int(ok)
        c[4] += int(bool(run["verdict"]) and not ok)

    def rate(k: int, n: int) -> tuple[str, str]:
        if n == 0:
            return "0/0", ""
        lo, hi = wilson_interval(k, n)
        return f"{k}/{n}", f"[{lo:.2f}, {hi:.2f}]"

    rows = []
    for fault, (n_in, k_in, n_out, k_out, false) in counts.items():
        rows.append([fault, *rate(k_in, n_in), *rate(k_out, n_out), str(false)])
    head = (
        f"the robustness runs by their bag's reach: within reach, the bag held at two grasps "
        f"was found to enclose the object by at least {1e3 * margin:.1f} mm (the success "
        "test's margin); success by the simulator's ground truth, Wilson 95 % interval; "
        "false: the loop said bagged, the ground truth not"
    )
    table = format_table(
        ["fault", "within reach", "95 % interval", "beyond reach", "95 % interval", "false"],
        rows,
    )
    beyond = [t for t in reach.trials if t.margin.margin < margin]
    tail = "beyond reach: " + (
        ", ".join(f"{t.obj.name} start {t.start} ({1e3 * t.margin.margin:.1f} mm)" for t in beyond)
        if beyond
        else "none"
    )
    return f"{head}\n{table}\n{tail}\n"
