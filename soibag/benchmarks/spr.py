"""Benchmark of SOI state estimation (Sec. IV-A): ``spr_register`` against pycpd.

Cases (the same clouds for both methods, warm-started from the previous frame's nodes):

* ``5.5k``  — 5000 rim points + 500 uniform outliers, 2 mm noise, 40 nodes;
* ``22k``   — 20000 rim points + 2000 outliers;
* ``occl``  — 5.5k points with a quarter of the rim hidden (errors on the hidden nodes);
* a 100-frame tracking sequence of a moving, deforming rim rendered as 640×480 RGB-D
  frames by :class:`soibag.sim.SimDepthCamera` (noise-free, an arm-like box passing over
  the rim in frames 40–59): perception (:func:`soibag.perception.rim_cloud`) + :class:`SPRTracker`;
* anchored at the grippers: a simulated bag (:class:`soibag.sim.BagRimSim`) whose right
  arm moves 8 cm out and 4 cm down while the rim near it is cut from every cloud (as the
  object or the gripper hides it), tracked from the same clouds with and without the held
  points as anchors, in turn in one process: how far the true rim near the hidden
  gripper is from each tracked ring, and the time of each update.

pycpd's ``DeformableRegistration`` (an optional ``bench`` extra) is run with the same
outlier weight, initial σ² and kernel width, once to convergence and once stopped at our
iteration count.  Reported per case: time, node-to-rim RMS (mm), node RMS against the
ground-truth nodes (mm), spacing CV, and the ratios.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from soibag.benchmarks.report import format_table, median_time
from soibag.frames import resample_ring, ring_alignment
from soibag.geometry import Box, nearest_both, spacing_cv
from soibag.hardware.protocols import CameraIntrinsics
from soibag.loop.grasps import GraspMonitor
from soibag.objects import catalogue
from soibag.perception import rim_cloud
from soibag.scenarios import bagging_start
from soibag.sim import BagRimSim
from soibag.sim.camera import SimDepthCamera, StaticRim, look_at
from soibag.spr_gmm import SPRConfig, SPRTracker, spr_register
from soibag.synthetic import RimCurve, sample_rim_cloud

__all__ = ["run"]

FloatArray = NDArray[np.float64]
N_NODES = 40
TUBE_RADIUS = 0.004
#: the rim's visible surface lies on average π r / 4 in front of its centre line
DEPTH_OFFSET = 0.25 * np.pi * TUBE_RADIUS
#: The tracking scene's table: a grey floor under the rim (low chroma, not rim-coloured).
GREY_TABLE = (110, 110, 100)


def _rim_rms(nodes: FloatArray, dense: FloatArray) -> float:
    d2 = nearest_both(nodes, dense, check=False)[0] ** 2
    return float(np.sqrt(d2.mean()))


def _node_dist(nodes: FloatArray, dense: FloatArray) -> FloatArray:
    d2 = nearest_both(nodes, dense, check=False)[0] ** 2
    out: FloatArray = np.sqrt(d2)
    return out


def _node_rms(nodes: FloatArray, truth: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.sum((nodes - truth) ** 2, axis=1))))


def _scene() -> tuple[RimCurve, RimCurve]:
    prev = RimCurve(perimeter=0.68, aspect=0.6, saddle=0.010, sag=0.008)
    now = prev.moved(
        translation=(0.005, -0.003, 0.002),
        rotation=Rotation.from_rotvec([0.010, -0.008, 0.020]).as_matrix(),
        aspect=0.585,
        saddle=0.012,
    )
    return prev, now


def _pycpd(
    points: FloatArray, init: FloatArray, sigma2: float, iters: int, tol: float
) -> FloatArray:
    from pycpd import DeformableRegistration  # optional `bench` extra

    reg = DeformableRegistration(
        X=points,
        Y=init,
        alpha=2.0,
        beta=0.1,
        w=0.1,
        sigma2=sigma2,
        max_iterations=iters,
        tolerance=tol,
    )
    ty, _ = reg.register()
    return np.asarray(ty, dtype=np.float64)


def _registration_rows(quick: bool) -> tuple[list[list[str]], list[str]]:
    try:
        import pycpd  # noqa: F401

        have_pycpd = True
    except ImportError:  # pragma: no cover - pycpd is in the bench/test extras
        have_pycpd = False
    prev, now = _scene()
    init = prev.nodes(N_NODES)
    sigma2 = 0.01**2
    cfg = SPRConfig(sigma2_init=sigma2)
    cases = [
        ("5.5k", 5000, 500, None),
        ("22k", 20000, 2000, None),
        ("occl 25%", 5000, 500, (0.85, 0.25)),
    ]
    conv_iters = 100
    if quick:
        cases = [("5.5k", 5000, 500, None)]
        conv_iters = 10
    rows: list[list[str]] = []
    notes: list[str] = []
    for name, n_rim, n_out, occ in cases:
        cloud = sample_rim_cloud(
            now, n_rim, n_outliers=n_out, n_nodes=N_NODES, noise=0.002, occlusion=occ, rng=7
        )
        pts = cloud.points
        res = spr_register(pts, init, cfg)

        def ours_call(pts: FloatArray = pts) -> object:
            return spr_register(pts, init, cfg)

        t_ours = median_time(ours_call, repeat=3 if quick else 21)
        entries = [("soibag spr", res.nodes, t_ours, res.iterations)]
        hidden_truth = ~cloud.node_visible
        n_ours = len(entries)
        if have_pycpd:
            t0 = time.perf_counter()
            conv = _pycpd(pts, init, sigma2, conv_iters, 1e-9)
            t_conv = time.perf_counter() - t0
            t0 = time.perf_counter()
            same = _pycpd(pts, init, sigma2, res.iterations, 0.0)
            t_same = time.perf_counter() - t0
            entries.append(("pycpd (converged)", conv, t_conv, -1))
            entries.append((f"pycpd ({res.iterations} it)", same, t_same, res.iterations))
        ref_rim = _rim_rms(entries[n_ours][1], cloud.dense) if have_pycpd else np.nan
        ref_node = _node_rms(entries[n_ours][1], cloud.nodes) if have_pycpd else np.nan
        for label, nodes, t, it in entries:
            rim = _rim_rms(nodes, cloud.dense)
            nrms = _node_rms(nodes, cloud.nodes)
            hid = "-"
            if occ is not None:
                hid = f"{1e3 * float(_node_dist(nodes, cloud.dense)[hidden_truth].max()):.1f}"
            speed = entries[n_ours][2] / t if have_pycpd else np.nan
            rows.append(
                [
                    name,
                    label,
                    f"{1e3 * t:.2f}",
                    "conv" if it < 0 else str(it),
                    f"{1e3 * rim:.2f}",
                    f"{1e3 * nrms:.2f}",
                    hid,
                    f"{spacing_cv(nodes):.3f}",
                    f"{speed:.1f}x",
                    f"{rim / ref_rim:.2f}",
                    f"{nrms / ref_node:.2f}",
                ]
            )
    if not have_pycpd:
        notes.append("pycpd is not installed (pip install soibag[bench]): no reference rows")
    return rows, notes


def _tracking(quick: bool) -> tuple[list[list[str]], list[str]]:
    n_frames = 6 if quick else 100
    intr = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    T = look_at((0.0, -0.40, 1.00), (0.0, 0.0, 0.45))
    base = RimCurve(
        perimeter=0.68, aspect=0.6, saddle=0.010, sag=0.008, center=np.array([0.0, 0.0, 0.45])
    )
    frames = []
    truths = []
    denses = []
    for k in range(n_frames):
        ph = 2.0 * np.pi * k / 100.0
        curve = RimCurve(
            perimeter=0.68,
            aspect=0.6 + 0.08 * np.sin(ph),
            saddle=0.010 + 0.006 * np.sin(2 * ph),
            sag=0.008,
            center=base.center
            + np.array([0.03 * np.sin(ph), 0.02 * (1 - np.cos(ph)), 0.01 * np.sin(3 * ph)]),
            rotation=Rotation.from_rotvec([0.05 * np.sin(ph), 0.0, 0.25 * np.sin(ph)]).as_matrix(),
        )
        occluders: list[Box] = []
        if 40 <= k < 60:  # an arm passing over part of the rim
            x0 = -0.20 + 0.02 * (k - 40)
            occluders.append(
                Box(center=np.array([x0 + 0.03, -0.06, 0.54]), size=np.array([0.06, 0.12, 0.12]))
            )
        # the one renderer, noise-free (the tracker's error is measured, not the camera's)
        camera = SimDepthCamera(
            StaticRim(curve.nodes(400), occluders=occluders),
            rng=k,
            intrinsics=intr,
            T_world_camera=T,
            tube_radius=TUBE_RADIUS,
            render_grippers=False,
            background="table",
            table_color=GREY_TABLE,
            depth_noise=0.0,
            dropout=0.0,
            outliers=0.0,
            start_time=k / 30.0,
        )
        frames.append(camera.capture())
        truths.append(curve.nodes(N_NODES))
        denses.append(curve.points(2048))
    tracker = SPRTracker(N_NODES)
    t_perc: list[float] = []
    t_track: list[float] = []
    errs: list[float] = []
    node_errs: list[float] = []
    max_err = 0.0
    flips = 0
    lost = 0
    reinit = 0
    shift0: tuple[int, bool] | None = None
    prev_nodes: FloatArray | None = None
    slipped = 0
    n_pts: list[int] = []
    for k, frame in enumerate(frames):
        t0 = time.perf_counter()
        pts = rim_cloud(frame, depth_offset=DEPTH_OFFSET)
        t1 = time.perf_counter()
        res = tracker.update(pts)
        if k > 0:  # frame 0 builds the ring (init_ring), not a tracking step
            t_perc.append(t1 - t0)
            t_track.append(time.perf_counter() - t1)
        n_pts.append(pts.shape[0])
        lost += int(res.lost)
        reinit += int(res.reinitialised and k > 0)
        if res.nodes.shape[0] != N_NODES:
            continue
        d = _node_dist(res.nodes, denses[k])
        errs.append(float(np.sqrt(np.mean(d**2))))
        max_err = max(max_err, float(d.max()))
        sh = ring_alignment(res.nodes, truths[k])
        if shift0 is None:
            shift0 = sh
        if prev_nodes is not None and ring_alignment(res.nodes, prev_nodes) != (0, False):
            flips += 1  # node identities jumped or the ring reversed between frames
        prev_nodes = res.nodes
        if sh != shift0:
            slipped += 1
        s, rev = shift0
        aligned = np.roll(res.nodes[::-1] if rev else res.nodes, -s, axis=0)
        node_errs.append(_node_rms(aligned, truths[k]))
    tp = np.array(t_perc) * 1e3
    tt = np.array(t_track) * 1e3
    tot = tp + tt
    rows = [
        ["frames", str(n_frames)],
        ["rim points per frame (mean)", f"{np.mean(n_pts):.0f}"],
        [
            "tracking time median / p95 / max (ms)",
            f"{np.median(tt):.2f} / {np.percentile(tt, 95):.2f} / {tt.max():.2f}",
        ],
        [
            "perception time mean / median / min / max (ms)",
            f"{tp.mean():.2f} / {np.median(tp):.2f} / {tp.min():.2f} / {tp.max():.2f}",
        ],
        [
            "per-frame total mean / median / min / max (ms)",
            f"{tot.mean():.2f} / {np.median(tot):.2f} / {tot.min():.2f} / {tot.max():.2f}",
        ],
        [
            "node-to-rim RMS mean / max node (mm)",
            f"{1e3 * np.mean(errs):.2f} / {1e3 * max_err:.2f}",
        ],
        ["node RMS vs truth, fixed alignment (mm)", f"{1e3 * np.mean(node_errs):.2f}"],
        ["ordering flips (index jump or reversal between frames)", str(flips)],
        ["frames whose identity slipped >= half a spacing vs truth", str(slipped)],
        ["lost frames", str(lost)],
        ["reinitialisations after frame 0", str(reinit)],
    ]
    return rows, []


def _anchored(quick: bool) -> list[list[str]]:
    """The rim next to a hidden gripper, tracked with and without the held points."""
    steps = 10 if quick else 40
    start = bagging_start(catalogue()["coffee_box"], 1000)
    start["center"] = start["center"] - np.array([0.0, 0.0, 0.2])  # clear of the box
    sim = BagRimSim(**start)
    camera = SimDepthCamera(sim, rng=1000)
    held_at = GraspMonitor(held_offsets=sim.held_offsets()).held_points
    u = np.zeros(12)
    u[6], u[8] = 0.08 / steps, -0.04 / steps  # the right arm out and down
    trackers = {name: SPRTracker(32, perimeter=0.68) for name in ("anchored", "cloud only")}
    times: dict[str, list[float]] = {name: [] for name in trackers}
    worst = dict.fromkeys(trackers, 0.0)
    lost = dict.fromkeys(trackers, 0)
    for k in range(steps + 1):
        held = held_at(sim.poses())
        centre = held[1].mean(axis=0)
        cloud = rim_cloud(camera.capture())
        cloud = cloud[np.linalg.norm(cloud - centre, axis=1) > 0.08]  # the right grasp hidden
        truth = sim.rim()
        near = truth[np.linalg.norm(truth - centre, axis=1) < 0.08]
        for name, tracker in trackers.items():
            anchors = held.reshape(-1, 3) if name == "anchored" else None
            t0 = time.perf_counter()
            res = tracker.update(cloud, anchors=anchors)
            dt = time.perf_counter() - t0
            lost[name] += int(res.lost)
            if k:  # frame 0 builds the ring
                times[name].append(dt)
                ring = resample_ring(res.nodes, 600)
                worst[name] = max(worst[name], float(nearest_both(near, ring)[0].max()))
        if k < steps:
            sim.step(u)
    base = float(np.median(times["cloud only"]))
    return [
        [name, f"{1e3 * worst[name]:.1f}", f"{1e3 * np.median(times[name]):.2f}",
         f"{float(np.median(times[name])) / base:.2f}", str(lost[name])]
        for name in trackers
    ]  # fmt: skip


def run(quick: bool = False) -> str:
    """Run the SPR benchmark and return the printed report.

    Parameters
    ----------
    quick : bool, optional
        Smaller cases and fewer repetitions (a smoke run).

    Returns
    -------
    str
    """
    rows, notes = _registration_rows(quick)
    header = [
        "case",
        "method",
        "time ms",
        "iters",
        "rim RMS mm",
        "node RMS mm",
        "hidden max mm",
        "spacing CV",
        "speed vs pycpd",
        "rim ratio",
        "node ratio",
    ]
    out = ["## spr: SPR registration vs pycpd DeformableRegistration (40 nodes, warm start)", ""]
    out.append(format_table(header, rows))
    t_rows, t_notes = _tracking(quick)
    out += ["", "## spr: tracking sequence (640x480 RGB-D, perception + SPRTracker)", ""]
    out.append(format_table(["metric", "value"], t_rows))
    for n in notes + t_notes:
        out.append(f"note: {n}")
    out.append(
        f"ratios are against pycpd run to convergence (tolerance 1e-9 m², <= "
        f"{10 if quick else 100} iterations); "
        "'hidden max' is the largest distance of a truly hidden node to the true rim"
    )
    out += ["", "## spr: anchored at the grippers (a simulated bag, the right grasp hidden)", ""]
    out.append(format_table(["tracker", "worst rim error at the hidden grasp mm",
                             "update median ms", "time ratio", "lost frames"],
                            _anchored(quick)))  # fmt: skip
    out.append("the same clouds tracked in turn in one process; the error: the largest "
               "distance of the true rim within 8 cm of the hidden grasp to the tracked ring")
    return "\n".join(out)
