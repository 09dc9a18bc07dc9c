"""A run's record and report: :class:`RunRecorder` (JSON lines or MCAP) and :class:`BaggingReport`.

A live run and a replay build the report with the same code from the same records, so a
replayed report equals the live one field by field.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._format import summary_repr
from soibag._validate import check_points
from soibag.errors import SoibagWarning
from soibag.frames import align_ring
from soibag.loop.judge import BaggingVerdict, Outcome, UnseenEvidence, judge_bagging
from soibag.loop.mcap_log import McapRunLog, is_mcap, read_mcap_records, require_mcap
from soibag.loop.phases import Phase
from soibag.objects import BaggableObject
from soibag.planning import SOIPlan

__all__ = ["CYCLE_STAGES", "STAGES", "BaggingReport", "RunRecorder", "build_report", "jsonable",
           "plan_from_dict", "plan_to_dict"]  # fmt: skip

FloatArray = NDArray[np.float64]

logger = logging.getLogger(__name__)

#: Per-frame stages timed by :func:`~soibag.loop.run.run_bagging` (seconds each, in this
#: order).  ``capture`` is the camera read (on the simulator: the render) and ``arm`` the
#: time ``arm.step`` took (on the simulator: the bag's physics).
STAGES: tuple[str, ...] = ("capture", "perception", "tracking", "jacobian", "control", "arm")
#: The stages of a frame's ``cycle``: what the controller computes once a frame is in.
CYCLE_STAGES: tuple[str, ...] = ("perception", "tracking", "jacobian", "control")

# why a run that did not bag stopped, before the success test's own reason
_WHY = {
    Outcome.NEVER_ENCIRCLED: "gave up below the gate: placed, the rim never came to "
    "encircle the object's bottom outline",
    Outcome.STALLED_AT_GOAL: "stopped at the goal",
    Outcome.IDLE: "the commands stayed zero",
}


def jsonable(value: Any) -> Any:
    """``value`` with numpy arrays and scalars turned into lists and Python numbers.

    Parameters
    ----------
    value : object
        Arrays, numpy scalars, and tuples, lists and mappings of them (nested).
    """
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | list):
        return [jsonable(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    return value


def plan_to_dict(plan: SOIPlan) -> dict[str, Any]:
    """Every field of a plan, JSON-serialisable.

    Parameters
    ----------
    plan : SOIPlan
        A plan.
    """
    return {f.name: jsonable(getattr(plan, f.name)) for f in dataclasses.fields(plan)}


def plan_from_dict(data: Mapping[str, Any]) -> SOIPlan:
    """The plan :func:`plan_to_dict` wrote.

    Parameters
    ----------
    data : mapping
        :func:`plan_to_dict`'s output, read back from JSON.
    """
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(SOIPlan):
        if f.name not in data and f.default is not dataclasses.MISSING:
            continue  # a field added since the recording: its default
        v = data[f.name]
        if f.name in ("pre_bagging", "bagging", "waypoints"):
            v = np.asarray(v, dtype=np.float64)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return SOIPlan(**kwargs)


@dataclass(frozen=True, repr=False)
class BaggingReport:
    """Outcome of one closed-loop run (``run_bagging``, :meth:`RunRecorder.replay`).

    Attributes
    ----------
    success : bool
        The bag ended around the object (:attr:`verdict`) and no fault stopped the run.
    outcome : Outcome
        What the run came to.
    reason : str
        ``"bagged"``; or why the run stopped, then every failed criterion of the success
        test on the last tracked rim; or the fault.
    steps : int
        Control steps sent to the arms.
    phases : tuple of Phase
        The supervisor's phase at each step (the one whose targets the command served).
    final_error : float
        Mean keypoint distance of the last tracked rim to ``x*``, m (inf without one).
    plan : SOIPlan or None
        The (last) planned path ``G`` (None for the servo supervisor).
    timings : dict of str to float
        Median time per frame of each stage of :data:`STAGES` and of the ``cycle``, s.
    timings_p95 : dict of str to float
        The same, 95th percentile.
    setup_s : dict of str to float
        One-off times: ``first_frame``, ``probe`` (the Jacobian probe) and ``plan``, s.
    verdict : BaggingVerdict or None
        The success test on the last tracked rim (None when no rim was ever tracked).
    controller : str
        The controller's registry name (or class name).
    n_replans : int
        Re-plans during the run.
    estimates : ndarray, shape (T + 1, n_x, 3)
        The tracked rim before each step and at the end, m (``T`` fewer after a fault).
    errors : ndarray, shape (T,)
        Mean keypoint distance to the current target at each step, m.
    commands : ndarray, shape (T, 12)
        The commands sent, m and rad.
    time_s : float
        Wall-clock time of the whole run, s.
    perimeter : float
        The bag's perimeter the run ended with, m (``nan`` when it was never known: a
        task with ``perimeter=None`` refused at the first frame).
    perimeter_source : str
        ``"given"``, ``"measured"`` (the task gave None), ``"corrected"`` (the given one
        was inconsistent with a measurement and replaced) or ``"unknown"``
        (:mod:`soibag.loop.perimeter`).
    perimeter_events : tuple of dict
        Every perimeter measurement and decision
        (:meth:`soibag.loop.perimeter.PerimeterEvent.to_dict`: ``step``, ``action``,
        ``before``, ``after``, ``method``, ``measured``, ``uncertainty``,
        ``visible_fraction``, ``n_frames``, ``ok``, ``message``).
    """

    success: bool
    outcome: Outcome
    reason: str
    steps: int
    phases: tuple[Phase, ...]
    final_error: float
    plan: SOIPlan | None
    timings: dict[str, float]
    timings_p95: dict[str, float]
    setup_s: dict[str, float]
    verdict: BaggingVerdict | None
    controller: str
    n_replans: int
    estimates: FloatArray
    errors: FloatArray
    commands: FloatArray
    time_s: float
    perimeter: float = math.nan
    perimeter_source: str = "given"
    perimeter_events: tuple[dict[str, Any], ...] = ()

    __repr__ = summary_repr


def _verdict(header: Mapping[str, Any], observed: Sequence[Mapping[str, Any]],
             last: FloatArray, perimeter: float, obj: BaggableObject | None,
             extra_margin: float = 0.0) -> BaggingVerdict:  # fmt: skip
    pen = max([float(header.get("x0_penetration", 0.0))] + [s["penetration"] for s in observed])
    lengths: list[Any] = [header.get("x0_length")] + [s.get("length") for s in observed]
    if math.isfinite(perimeter) and None not in lengths:
        # the stretch against the perimeter the run ended with (it may have been
        # corrected during the run: :mod:`soibag.loop.perimeter`)
        st = max(float(v) for v in lengths) / perimeter - 1.0
    else:  # a record from before lengths were written
        st = max([float(header.get("x0_stretch", -1.0))] + [s["stretch"] for s in observed])
    seen = observed[-1].get("observed") if observed else None  # older records: all seen
    ev = observed[-1].get("unseen") if observed else None
    unseen = None if ev is None else UnseenEvidence(
        float(ev["lowest"]), str(ev["message"]), bool(ev["admissible"]), int(ev["n_hidden"])
    )  # fmt: skip
    return judge_bagging(
        last, np.asarray(header["bottom_vertices"], dtype=np.float64), gamma=float(header["gamma"]),
        penetration=pen, stretch=st, penetration_tol=float(header["penetration_tol"]),
        max_stretch=float(header["max_stretch"]),
        enclose_margin=float(header.get("enclose_margin", 0.0)) + extra_margin,
        observed=None if seen is None else np.asarray(seen, dtype=bool),
        perimeter=perimeter if math.isfinite(perimeter) else None,
        length_tol=float(header.get("length_tol", 0.03)),
        surface=None if obj is None else obj.signed_distance, unseen=unseen,
    )  # fmt: skip


def build_report(
    header: Mapping[str, Any],
    plan: SOIPlan | None,
    steps: Sequence[Mapping[str, Any]],
    final: Mapping[str, Any] | None,
    end: Mapping[str, Any] | None,
    obj: BaggableObject | None = None,
) -> BaggingReport:
    """The report of a run from its records (the same code for a live run and a replay).

    Parameters
    ----------
    header, steps, final, end : mapping
        The run's ``start`` record, its ``step`` records, its ``final`` and ``end``
        records (None when missing).
    plan : SOIPlan or None
        The last ``plan`` record's plan.
    obj : BaggableObject, optional
        The object, to cut the last rim's unseen arcs by
        (:func:`~soibag.loop.judge.judge_bagging`'s ``surface``) when the final record
        does not hold their evidence (``"unseen"``, which a live run writes).

    Returns
    -------
    BaggingReport
    """
    n_x = int(header["n_x"])
    observed = [*steps, final] if final is not None else list(steps)
    estimates = np.asarray([s["estimate"] for s in observed], dtype=np.float64).reshape(-1, n_x, 3)
    timings: dict[str, float] = {}
    timings_p95: dict[str, float] = {}
    for name in (*STAGES, "cycle") if steps else ():
        keys = CYCLE_STAGES if name == "cycle" else (name,)
        vals = np.asarray([sum(s["timings"][k] for k in keys) for s in steps])
        timings[name] = float(np.median(vals))
        timings_p95[name] = float(np.percentile(vals, 95))
    # the camera check's residual widens the enclose margin (soibag.loop.calibration)
    extra = float(((end or {}).get("calibration") or {}).get("margin", 0.0))
    ended = (end or {}).get("perimeter", header.get("perimeter"))
    perimeter = math.nan if ended is None else float(ended)
    verdict = (
        _verdict(header, observed, estimates[-1], perimeter, obj, extra)
        if estimates.shape[0] else None
    )
    final_error = math.inf
    goal = header.get("x_star", plan.waypoints[-1] if plan is not None else None)
    if verdict is not None and goal is not None:
        last = estimates[-1]
        aligned = align_ring(np.asarray(goal, dtype=np.float64), last)  # nodes slide
        final_error = float(np.linalg.norm(last - aligned, axis=1).mean())
    fault = None if end is None else end.get("fault")
    if end is None:
        outcome = Outcome.INTERRUPTED
        reason = "the record ends without an end record (the run was interrupted)"
    elif fault is not None:
        outcome, reason = Outcome(end.get("outcome", "fault")), str(fault)
    elif verdict is None:
        outcome, reason = Outcome.FAULT, "no rim was tracked"
    elif verdict.success:
        outcome, reason = Outcome.BAGGED, "bagged"
    else:
        outcome = Outcome(end.get("outcome", Outcome.OUT_OF_STEPS.value))
        if outcome is Outcome.BAGGED:  # bagged at the goal, not on the final frame
            outcome = Outcome.STALLED_AT_GOAL
        why = _WHY.get(outcome, f"out of steps ({len(steps)} sent)")
        reason = f"{why}; the last tracked rim: {verdict.reason}"
    return BaggingReport(
        success=outcome is Outcome.BAGGED,
        outcome=outcome,
        reason=reason,
        steps=len(steps),
        phases=tuple(Phase(s["phase"]) for s in steps),
        final_error=final_error,
        plan=plan,
        timings=timings,
        timings_p95=timings_p95,
        setup_s={k: float(v) for k, v in (end or {}).get("setup_s", {}).items()},
        verdict=verdict,
        controller=str(header["controller"]),
        n_replans=int((end or {}).get("n_replans", 0)),
        estimates=estimates,
        errors=np.asarray([s["error"] for s in steps], dtype=np.float64),
        commands=np.asarray([s["command"] for s in steps], dtype=np.float64).reshape(-1, 12),
        time_s=float(end["time_s"]) if end is not None else math.nan,
        perimeter=perimeter,
        perimeter_source=str((end or header).get("perimeter_source", "given")),
        perimeter_events=tuple(dict(e) for e in (end or header).get("perimeter_events", ())),
    )


def _report(records: Sequence[Mapping[str, Any]], path: str | Path) -> BaggingReport:
    """The report of a run's records (``path`` names the file in error messages)."""
    header = next((r for r in records if r.get("type") == "start"), None)
    if header is None:
        raise ValueError(f"{path}: no 'start' record: not a RunRecorder file")
    phases, outcomes = {p.value for p in Phase}, {o.value for o in Outcome}
    for r in records:
        if r.get("type") == "step" and r.get("phase") not in phases:
            raise ValueError(f"{path}:{r['line']}: unknown phase {r.get('phase')!r}")
        if r.get("type") == "end" and r.get("outcome", "fault") not in outcomes:
            raise ValueError(f"{path}:{r['line']}: unknown outcome {r.get('outcome')!r}")
    plans = [r for r in records if r.get("type") == "plan"]
    steps = [r for r in records if r.get("type") == "step"]
    end = next((r for r in records if r.get("type") == "end"), None)
    final = next((r for r in records if r.get("type") == "final"), None)
    plan = plan_from_dict(plans[-1]["plan"]) if plans else None
    return build_report(header, plan, steps, final, end)


def _verdict_json(report: BaggingReport) -> str:
    """The ``/soibag/verdict`` message of an MCAP log: the report's outcome as JSON."""
    verdict = None if report.verdict is None else dataclasses.asdict(report.verdict)
    return json.dumps(jsonable({
        "success": report.success, "outcome": report.outcome.value, "reason": report.reason,
        "steps": report.steps, "final_error": report.final_error, "verdict": verdict,
    }))  # fmt: skip


class RunRecorder:
    """Writes every record of a run to a file as it happens: JSON lines, or MCAP.

    A record is a JSON object with a ``"type"``: ``"start"`` (the task, the controller,
    the loop's tolerances, ``x†`` and ``x*``), ``"plan"`` (every field of the
    :class:`SOIPlan`, after each (re-)plan), ``"step"`` (time, phase, poses, command,
    estimate, errors, stage timings), ``"final"`` (the rim the run was judged on) and
    ``"end"`` (the outcome, the fault if any, the set-up times); :meth:`replay` rebuilds
    the :class:`BaggingReport` from them.

    * A path ending in ``.mcap``: an MCAP file with ROS 2 messages that Foxglove and
      ``ros2 bag`` open as they are (:mod:`soibag.loop.mcap_log`: the rim cloud as
      ``sensor_msgs/msg/PointCloud2``, the tracked keypoints, ``x†``, ``x*``, the plan and
      the object's bottom outline as ``geometry_msgs/msg/PoseArray``, each arm's pose and
      command, the phase and the verdict), with every record's JSON on
      ``/soibag/record``.  It needs the ``mcap`` extra.  Each record is one chunk,
      flushed before :meth:`write` returns, so a file never closed (a crash, a kill)
      reads back every record written before the cut.
    * Any other path: JSON lines, one record per line, flushed after each, so a crash
      loses nothing already recorded.

    Parameters
    ----------
    path : str or Path
        The file to write (truncated when opened).

    Raises
    ------
    ImportError
        A ``.mcap`` path without the ``mcap`` extra installed (checked here, before a
        run starts).

    Notes
    -----
    Use as a context manager, or call :meth:`close` (an MCAP file gets its index and
    footer then); ``run_bagging`` opens it if it is not open yet.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        #: ``"mcap"`` for a ``.mcap`` path, else ``"jsonl"``.
        self.format = "mcap" if self.path.suffix.lower() == ".mcap" else "jsonl"
        if self.format == "mcap":
            require_mcap()
        self._fh: IO[str] | None = None
        self._log: McapRunLog | None = None
        self._kept: list[dict[str, Any]] = []  # an MCAP log's records, for its verdict

    def open(self) -> None:
        """Open (truncate) the file; a no-op when already open."""
        if self._fh is not None or self._log is not None:
            return
        if self.format == "mcap":
            self._log = McapRunLog(self.path)
            self._kept = []
        else:
            self._fh = self.path.open("w", encoding="utf-8")

    def close(self) -> None:
        """Close the file (an MCAP file is finished: its summary and footer written)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> RunRecorder:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def write(self, record: Mapping[str, Any], *, cloud: ArrayLike | None = None) -> None:
        """Append one record (a mapping with a ``"type"``) and flush.

        Parameters
        ----------
        record : mapping
            JSON-serialisable after numpy arrays are turned into lists, with a ``"type"``
            (str).
        cloud : array_like, shape (N, 3), optional
            The rim cloud the record's estimate was tracked from, world frame, m: an MCAP
            log writes it on ``/soibag/rim_cloud``; JSON lines leave it out.

        Raises
        ------
        TypeError
            ``record`` is not a mapping with a str ``"type"``.
        ValueError
            ``cloud`` is not finite ``(N, 3)``.
        """
        if not isinstance(record, Mapping) or not isinstance(record.get("type"), str):
            raise TypeError(f"record must be a mapping with a str 'type', got {record!r:.80}")
        pts = None if cloud is None else check_points(cloud, "cloud", min_points=0)
        self.open()
        data = jsonable(record)
        text = json.dumps(data)
        if self._log is not None:
            self._kept.append({**data, "line": len(self._kept) + 1})
            verdict = None
            if data["type"] == "end" and any(r["type"] == "start" for r in self._kept):
                try:  # the replay's report of what was written, on /soibag/verdict
                    verdict = _verdict_json(_report(self._kept, self.path))
                except (KeyError, TypeError, ValueError) as exc:  # hand-made records
                    logger.warning("%s: no verdict message: the records make no report "
                                   "(%s: %s)", self.path, type(exc).__name__, exc)  # fmt: skip
            self._log.write(data, text, cloud=pts, verdict=verdict)
            return
        fh = self._fh
        if fh is None:  # pragma: no cover - open() sets it
            raise RuntimeError("the recorder is not open")
        fh.write(text + "\n")
        fh.flush()

    @staticmethod
    def load(path: str | Path) -> list[dict[str, Any]]:
        """Read a recorded run's records, JSON lines or MCAP (told apart by the content).

        Whatever a crash cut short is left out with a :class:`~soibag.errors.SoibagWarning`
        saying so: a truncated last line, an MCAP file's incomplete last chunk.

        Parameters
        ----------
        path : str or Path
            A file written by a :class:`RunRecorder`.

        Returns
        -------
        list of dict
            Each with its 1-based line number (JSON lines) or record number (MCAP)
            under ``"line"``.

        Raises
        ------
        ValueError
            The file is neither (a ``.mcap`` path without MCAP's magic bytes, or not
            UTF-8 text), or an MCAP file without the soibag records.
        ImportError
            An MCAP file without the ``mcap`` extra installed.
        """
        path = Path(path)
        out: list[dict[str, Any]] = []
        if is_mcap(path):
            got = read_mcap_records(path)
            for n, text in enumerate(got.texts, start=1):
                try:
                    out.append({**json.loads(text), "line": n})
                except json.JSONDecodeError:
                    _warn(f"{path}: skipping unreadable record {n}")
            if not got.complete:
                _warn(f"{path}: the MCAP file is cut short ({got.problem}): its recorder was "
                      f"not closed (a crash or a kill?); read the {len(got.texts)} records "
                      "before the cut")  # fmt: skip
            return out
        if path.suffix.lower() == ".mcap" and path.stat().st_size > 0:
            raise ValueError(f"{path}: not an MCAP file (it does not start with MCAP's magic "
                             "bytes)")  # fmt: skip
        try:
            with path.open(encoding="utf-8") as fh:
                for n, line in enumerate(fh, start=1):
                    try:
                        out.append({**json.loads(line), "line": n})
                    except json.JSONDecodeError:
                        _warn(f"{path}: skipping unreadable line {n}")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: not a RunRecorder file (neither MCAP nor UTF-8 JSON "
                             f"lines: {exc.reason} at byte {exc.start})") from exc  # fmt: skip
        return out

    @staticmethod
    def replay(path: str | Path) -> BaggingReport:
        """Rebuild the :class:`BaggingReport` of a recorded run (JSON lines or MCAP).

        Parameters
        ----------
        path : str or Path
            A file written by a :class:`RunRecorder`.

        Returns
        -------
        BaggingReport
            Equal, field by field, to the one ``run_bagging`` returned; a record without
            its end (a crash) gives ``outcome=INTERRUPTED``.

        Raises
        ------
        ValueError
            The file has no ``"start"`` record, or a step names an unknown phase or the
            end an unknown outcome (the message gives the line or record number); or
            :meth:`load` refuses it.
        """
        return _report(RunRecorder.load(path), path)


def _warn(message: str) -> None:
    """A record cut short or unreadable: a warning a user sees."""
    warnings.warn(message, SoibagWarning, stacklevel=3)
