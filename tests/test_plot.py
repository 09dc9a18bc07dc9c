"""The figures are real matplotlib figures with the expected content."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import matplotlib
import numpy as np
import pytest
from helpers import render_curve

matplotlib.use("Agg")

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from soibag.ellipse_fit import bagging_soi
from soibag.hardware.protocols import CameraIntrinsics
from soibag.loop import BaggingReport, Outcome, Phase
from soibag.objects import catalogue
from soibag.plot import (
    plot_bagging_run,
    plot_bagging_sois,
    plot_estimate,
    plot_plan,
    plot_scene,
    plot_tracking_frame,
)
from soibag.sim.camera import look_at
from soibag.stable_projection import project_stable
from soibag.synthetic import RimCurve, sample_rim_cloud

ROOT = Path(__file__).resolve().parents[1]


def _closed(a: np.ndarray) -> np.ndarray:
    return np.vstack([a, a[:1]])


def _lines3d(ax: object) -> list[np.ndarray]:
    return [np.column_stack(line.get_data_3d()) for line in ax.get_lines()]  # type: ignore[attr-defined]


def _poly_faces(poly: Poly3DCollection) -> np.ndarray:
    """The 3-D polygons of a collection (matplotlib >= 3.9 keeps them as ``_faces``)."""
    faces = getattr(poly, "_faces", None)
    if faces is None:  # older matplotlib: homogeneous vertices with per-polygon slices
        vec = poly._vec[:3].T  # type: ignore[attr-defined]
        faces = np.stack([vec[sl] for sl in poly._segslices])  # type: ignore[attr-defined]
    return np.asarray(faces, dtype=np.float64)


def _labels(fig_or_ax: object) -> list[str]:
    leg = fig_or_ax.get_legend() if hasattr(fig_or_ax, "get_legend") else None  # type: ignore[attr-defined]
    return [t.get_text() for t in leg.get_texts()] if leg is not None else []


def test_plot_bagging_sois(tmp_path: Path) -> None:
    items = [(o, bagging_soi(o.bottom_vertices(), 0.68, 16)) for o in catalogue().values()]
    fig = plot_bagging_sois(items, ncols=4)
    assert isinstance(fig, Figure)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == len(items)
    # the red keypoints drawn are x† in F_m, in centimetres
    obj, soi = items[0]
    ax = visible[0]
    xs = [
        line
        for line in ax.get_lines()
        if line.get_marker() == "o" and line.get_color() == "tab:red"
    ]
    np.testing.assert_allclose(
        np.column_stack(xs[0].get_data()), soi.frame.from_world(soi.x_dagger)[:, :2] * 100
    )
    assert obj.name in ax.get_title() and "cm" in ax.get_title()
    assert ax.get_xlabel() == "x in F_m (cm)" and ax.get_ylabel() == "y in F_m (cm)"
    # the node-1 label sits inside the ellipse (never clipped at the axes' edge)
    (label,) = ax.texts
    assert label.get_text() == "1"
    assert label.xyann[0] * (soi.frame.from_world(soi.x_dagger)[0, 0]) <= 0.0
    # one legend for the figure, below the panels
    assert len(fig.legends) == 1 and "x† keypoints" in [t.get_text() for t in fig.legends[0].texts]
    path = tmp_path / "f.png"
    fig.savefig(path)
    assert path.stat().st_size > 10_000


def test_plot_bagging_sois_bad_input() -> None:
    with pytest.raises(ValueError, match="items"):
        plot_bagging_sois([])
    soi = bagging_soi(catalogue()["coffee_box"].bottom_vertices(), 0.68, 16)
    with pytest.raises(ValueError, match="ncols"):
        plot_bagging_sois([(catalogue()["coffee_box"], soi)], ncols=0)


def _inside(inner: object, outer: object, tol: float = 0.5) -> bool:
    """Whether the display box ``inner`` lies within ``outer`` (pixels, a rounding's slack)."""
    return bool(
        inner.x0 >= outer.x0 - tol  # type: ignore[attr-defined]
        and inner.y0 >= outer.y0 - tol  # type: ignore[attr-defined]
        and inner.x1 <= outer.x1 + tol  # type: ignore[attr-defined]
        and inner.y1 <= outer.y1 + tol  # type: ignore[attr-defined]
    )


@pytest.mark.parametrize("n_items", [1, 2, 6])
def test_plot_bagging_sois_legend_within_the_figure(n_items: int) -> None:
    """One panel (example 08's figure) to six: the legend, titles and labels all show."""
    objects = list(catalogue().values())[:n_items]
    items = [(o, bagging_soi(o.bottom_vertices(), 0.68, 16)) for o in objects]
    fig = plot_bagging_sois(items, ncols=min(n_items, 3))
    canvas = FigureCanvasAgg(fig)  # as savefig draws it: the layout is final
    canvas.draw()
    renderer = canvas.get_renderer()
    page = fig.bbox
    (legend,) = fig.legends
    box = legend.get_window_extent(renderer)
    assert _inside(box, page), (box, page)
    assert len(legend.get_texts()) == 5  # every entry, none dropped to fit
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        assert _inside(ax.title.get_window_extent(renderer), page), ax.get_title()
        label = ax.xaxis.label.get_window_extent(renderer)
        assert _inside(label, page) and not label.overlaps(box), ax.get_title()


def test_plot_estimate_draws_cloud_nodes_and_projection() -> None:
    curve = RimCurve()
    rc = sample_rim_cloud(curve, 2000, n_outliers=0, n_nodes=24, rng=0)
    proj = project_stable(rc.nodes, curve.perimeter)
    fig = plot_estimate(rc.points, rc.nodes, curve.perimeter, projection=proj, max_points=500)
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    left, right = fig.axes
    assert all(ax.name == "3d" for ax in fig.axes)
    # left: the cloud subset (500 of 2000), the nodes (in cm), their ring
    offsets = [np.column_stack(c._offsets3d) for c in left.collections]
    assert offsets[0].shape == (500, 3)
    np.testing.assert_allclose(offsets[1], rc.nodes * 100)
    np.testing.assert_allclose(_lines3d(left)[0], _closed(rc.nodes) * 100)
    # right: the ProjectStableConfig ellipse (400 samples, closed) and its keypoints
    np.testing.assert_allclose(_lines3d(right)[0], _closed(proj.ellipse.points(400)) * 100)
    np.testing.assert_allclose(np.column_stack(right.collections[1]._offsets3d), proj.x * 100)
    for ax in fig.axes:
        assert ax.get_xlabel().endswith("(cm)") and ax.get_zlabel().endswith("(cm)")
    assert "cm" in right.get_title()
    assert "GMM nodes Q_t (24)" in _labels(left)
    # without a projection it calls project_stable itself: the same curve
    again = plot_estimate(rc.points, rc.nodes, curve.perimeter, max_points=500)
    np.testing.assert_allclose(_lines3d(again.axes[1])[0], _lines3d(right)[0], atol=1e-9)


def test_plot_estimate_bad_input() -> None:
    nodes = RimCurve().nodes(16)
    with pytest.raises(ValueError, match="cloud"):
        plot_estimate(np.zeros((0, 3)), nodes, 0.68)
    with pytest.raises(ValueError, match="nodes"):
        plot_estimate(nodes, nodes[:2], 0.68)
    with pytest.raises(ValueError, match="perimeter"):
        plot_estimate(nodes, nodes, -1.0)


def _fake_plan() -> SimpleNamespace:
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.column_stack([0.1 * np.cos(t), 0.1 * np.sin(t), np.zeros(16)])
    pre = np.stack([ring + np.array([0.0, 0.0, 0.2 + 0.01 * k]) for k in range(20)])
    bag = np.stack([pre[-1] + np.array([0.0, 0.0, 0.01 * k]) for k in range(6)])
    return SimpleNamespace(pre_bagging=pre, bagging=bag, success=True, planner="cbirrt")


def test_plot_plan_colours_and_obstacles() -> None:
    plan = _fake_plan()
    box = SimpleNamespace(
        center=np.array([0.3, 0.0, 0.2]), size=np.array([0.05, 0.2, 0.3]), rotation=np.eye(3)
    )
    scene = SimpleNamespace(obj=catalogue()["coffee_box"], obstacles=[box])
    fig = plot_plan(plan, scene, n_shown=5)
    assert isinstance(fig, Figure)
    ax, _bar = fig.axes  # the path and its colour bar
    lines = ax.get_lines()
    assert len(lines) == 5 + 5  # n_shown rims of each stage
    np.testing.assert_allclose(_lines3d(ax)[0], _closed(plan.pre_bagging[0]) * 100)
    np.testing.assert_allclose(_lines3d(ax)[-1], _closed(plan.bagging[-1]) * 100)
    assert matplotlib.colors.to_hex(lines[0].get_color()) == "#1f4fd8"  # x0 blue
    assert matplotlib.colors.to_hex(lines[4].get_color()) == "#d62728"  # x† red
    assert matplotlib.colors.to_hex(lines[-1].get_color()) == "#2ca02c"  # x* green
    polys = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
    assert len(polys) == 2  # the object's mesh and the one box
    box_faces = _poly_faces(polys[1])  # six quads, in cm
    assert box_faces.shape == (6, 4, 3)
    np.testing.assert_allclose(box_faces.reshape(-1, 3).min(axis=0), [27.5, -10.0, 5.0])
    np.testing.assert_allclose(box_faces.reshape(-1, 3).max(axis=0), [32.5, 10.0, 35.0])
    assert "obstacle" in _labels(ax) and "x† (bagging SOI)" in _labels(ax)
    assert "coffee_box (object)" in _labels(ax)
    assert "cbirrt" in ax.get_title() and "success" in ax.get_title()


def test_plot_plan_colour_bar_explains_the_ramp() -> None:
    """The rims' colours are a colour bar's: waypoint k of G, x0, x† and x* marked."""
    plan = _fake_plan()  # 20 pre-bagging rims, 6 bagging rims from x†: G has 25
    fig = plot_plan(plan, n_shown=20)
    ax, cax = fig.axes
    assert cax.get_ylabel() == "rim colour: waypoint k of the path G"
    bar = cax._colorbar  # type: ignore[attr-defined]
    assert bar.norm.vmin == 0.0 and bar.norm.vmax == 24.0
    ticks = dict(zip(cax.get_yticks(), [t.get_text() for t in cax.get_yticklabels()],
                     strict=True))  # fmt: skip
    assert ticks == {0.0: "x0 (k = 0)", 19.0: "x† (k = 19)", 24.0: "x* (k = 24)"}
    # every rim drawn has the bar's colour of its index on G: pre-bagging 0..19, then 19..24
    index = [*range(20), *range(19, 25)]
    colours = [matplotlib.colors.to_rgba(line.get_color()) for line in ax.get_lines()]
    assert len(colours) == len(index)
    for k, colour in zip(index, colours, strict=True):
        np.testing.assert_allclose(colour, bar.cmap(bar.norm(k)), atol=1e-9)
    # the ramp's three anchors are the legend's colours (the same blue, red, green)
    np.testing.assert_allclose(colours[0], matplotlib.colors.to_rgba("#1f4fd8"), atol=0.01)
    np.testing.assert_allclose(colours[19], matplotlib.colors.to_rgba("#d62728"), atol=0.01)
    np.testing.assert_allclose(colours[-1], matplotlib.colors.to_rgba("#2ca02c"), atol=0.01)
    # composed panels may leave it out
    assert len(plot_plan(plan, colorbar=False).axes) == 1
    # a plan of one stage: the bar spans that stage
    only = SimpleNamespace(pre_bagging=plan.pre_bagging, bagging=np.zeros((0, 16, 3)))
    cax = plot_plan(only).axes[1]
    assert [t.get_text() for t in cax.get_yticklabels()] == ["x0 (k = 0)", "x† (k = 19)"]


def test_plot_plan_bad_input() -> None:
    with pytest.raises(ValueError, match="pre_bagging"):
        plot_plan(SimpleNamespace(pre_bagging=np.zeros((3, 16)), bagging=np.zeros((2, 16, 3))))
    bad = _fake_plan()
    bad.bagging[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        plot_plan(bad)
    with pytest.raises(TypeError, match="obstacles"):
        plot_plan(_fake_plan(), SimpleNamespace(obj=None, obstacles=[object()]))


def test_plot_scene() -> None:
    obj = catalogue()["grapefruit"]
    soi = bagging_soi(obj.bottom_vertices(), 0.68, 16)
    fig = plot_scene(obj=obj, rims=[("x†", soi.x_dagger), ("x*", soi.x_star)])
    (ax,) = fig.axes
    np.testing.assert_allclose(_lines3d(ax)[1], _closed(soi.x_star) * 100)
    assert _labels(ax) == ["grapefruit (object)", "x†", "x*"]
    assert "grapefruit" in ax.get_title()
    with pytest.raises(ValueError, match="nothing to draw"):
        plot_scene()
    with pytest.raises(ValueError, match=r"rims\[0\]"):
        plot_scene(obj=obj, rims=[("bad", np.zeros((2, 3)))])


def test_plot_tracking_frame_projects_the_nodes() -> None:
    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    intr = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    T = look_at((0.0, -0.40, 1.00), (0.0, 0.0, 0.45))
    frame = render_curve(curve, intr, T)
    nodes = curve.nodes(20)
    hidden = np.zeros(20, dtype=bool)
    hidden[:3] = True
    fig = plot_tracking_frame(frame, nodes, hidden=hidden, cloud=nodes, truth=curve.points(500))
    assert isinstance(fig, Figure)
    colour, depth, top = fig.axes[:3]
    assert len(fig.axes) == 4  # and the depth colour bar
    assert fig.axes[3].get_ylabel() == "depth (m)"
    # independent pinhole projection: camera coordinates by the inverse pose, then K
    cam = (nodes - T[:3, 3]) @ T[:3, :3]
    u = 300.0 * cam[:, 0] / cam[:, 2] + 159.5
    v = 300.0 * cam[:, 1] / cam[:, 2] + 119.5
    for ax in (colour, depth):
        shown, hollow = ax.get_lines()[0], ax.get_lines()[1]
        np.testing.assert_allclose(np.column_stack(shown.get_data()), np.c_[u, v][~hidden])
        np.testing.assert_allclose(np.column_stack(hollow.get_data()), np.c_[u, v][hidden])
        assert ax.get_xlabel().endswith("(px)") and ax.get_ylabel().endswith("(px)")
        assert ax.get_xlim()[0] <= u.min() and ax.get_xlim()[1] >= u.max()
    assert colour.images[0].get_array().shape[2] == 3
    assert top.get_xlabel() == "x, world (cm)"
    assert "true rim" in _labels(top)
    full = plot_tracking_frame(frame, nodes, crop=False)
    assert full.axes[0].images[0].get_array().shape[:2] == (240, 320)


def test_plot_tracking_frame_bad_input() -> None:
    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    intr = CameraIntrinsics(80, 60, 75.0, 75.0, 39.5, 29.5)
    frame = render_curve(curve, intr, look_at((0.0, -0.3, 1.2), (0.0, 0.0, 0.45)))
    with pytest.raises(TypeError, match="RGBDFrame"):
        plot_tracking_frame("frame", curve.nodes(8))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hidden"):
        plot_tracking_frame(frame, curve.nodes(8), hidden=np.zeros(7, dtype=bool))


def _report(phases: tuple[Phase, ...], outcome: Outcome = Outcome.BAGGED) -> BaggingReport:
    """A run's report by hand: a rim rising 1 cm per step, one step per phase entry."""
    n = len(phases)
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.column_stack([0.1 * np.cos(t), 0.08 * np.sin(t), np.zeros(16)])
    u = np.zeros(12)
    u[[2, 8]] = 0.01
    return BaggingReport(
        success=outcome is Outcome.BAGGED,
        outcome=outcome,
        reason="bagged" if outcome is Outcome.BAGGED else f"out of steps ({n} sent); " * 8,
        steps=n,
        phases=phases,
        final_error=0.0,
        plan=None,
        timings={},
        timings_p95={},
        setup_s={},
        verdict=None,
        controller="mpc",
        n_replans=0,
        estimates=np.stack([ring + np.array([0.0, 0.0, 0.01 * k]) for k in range(n + 1)]),
        errors=np.linspace(0.03, 0.005, n),
        commands=np.tile(u, (n, 1)),
        time_s=1.0,
    )


def _band(fig: Figure) -> object:
    (band,) = [ax for ax in fig.axes if ax.get_ylabel() == "phase"]
    return band


def test_plot_bagging_run_phase_band(tmp_path: Path) -> None:
    f, h, a = Phase.FOLLOW_PATH, Phase.HOLD_GATE, Phase.AT_GOAL
    phases = (f,) * 31 + (h,) * 5 + (f,) * 4 + (a,) * 2
    fig = plot_bagging_run(_report(phases))
    err, band = fig.axes[1], _band(fig)
    assert err.get_lines()[0].get_ydata().shape == (42,)
    # one rectangle per run of steps in one phase; step k spans [k - 0.5, k + 0.5)
    patches = band.patches  # type: ignore[attr-defined]
    assert [p.get_label() for p in patches] == [
        "follow_path",
        "hold_gate",
        "follow_path",
        "at_goal",
    ]
    spans = [(p.get_x(), p.get_width()) for p in patches]
    assert spans == [(-0.5, 31), (30.5, 5), (35.5, 4), (39.5, 2)]
    assert band.get_xlim() == err.get_xlim() == (-0.5, 41.5)  # type: ignore[attr-defined]
    # one colour per phase: the two follow_path runs alike, the three phases apart
    colours = [matplotlib.colors.to_hex(p.get_facecolor()) for p in patches]
    assert colours[0] == colours[2] and len(set(colours)) == 3
    # the legend names each phase present once, in the colours of the band
    (key,) = [ax for ax in fig.axes[2:] if ax.get_legend() is not None]  # not 3-D's, err's
    legend = key.get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["follow_path", "hold_gate", "at_goal"]
    handles = [matplotlib.colors.to_hex(p.get_facecolor()) for p in legend.get_patches()]
    assert handles == [colours[0], colours[1], colours[3]]
    # nothing covers the error plot: the legend lies below it and the band
    fig.savefig(tmp_path / "run.png")
    box = legend.get_window_extent()
    assert box.y1 <= band.get_window_extent().y0  # type: ignore[attr-defined]
    assert not box.overlaps(err.get_window_extent())
    assert (tmp_path / "run.png").stat().st_size > 10_000


def test_plot_bagging_run_servo_phases_and_a_failed_title() -> None:
    phases = (Phase.SERVO_PRE_BAGGING,) * 7 + (Phase.SERVO_GOAL,) * 3
    fig = plot_bagging_run(_report(phases, Outcome.OUT_OF_STEPS))
    labels = [p.get_label() for p in _band(fig).patches]  # type: ignore[attr-defined]
    assert labels == ["servo_pre_bagging", "servo_goal"]
    title = fig.axes[1].get_title()
    assert title.startswith("out_of_steps: out of steps (10 sent)")
    assert max(len(line) for line in title.splitlines()) <= 80  # wrapped, not cut off


def test_plot_bagging_run_without_steps(tmp_path: Path) -> None:
    """A run that sent no command (``max_steps=0``) still gets its figure: an empty band."""
    rep = _report(())
    assert rep.steps == 0 and rep.estimates.shape == (1, 16, 3)
    fig = plot_bagging_run(rep)
    band = _band(fig)
    assert len(band.patches) == 0  # type: ignore[attr-defined]
    assert [t.get_text() for t in band.texts] == ["no control steps"]  # type: ignore[attr-defined]
    assert all(ax.get_legend() is None for ax in fig.axes[1:])
    fig.savefig(tmp_path / "empty.png")
    assert (tmp_path / "empty.png").stat().st_size > 10_000
    # a fault on the first frame: no rim at all, still a figure, with a note
    rep = dataclasses.replace(rep, estimates=np.zeros((0, 16, 3)), outcome=Outcome.FAULT)
    fig = plot_bagging_run(rep)
    assert [t.get_text() for t in fig.axes[0].texts] == ["no rim was tracked"]
    assert len(_band(fig).patches) == 0  # type: ignore[attr-defined]
    fig.savefig(tmp_path / "fault.png")


def test_plot_bagging_run_draws_the_scene_obstacles() -> None:
    """``scene=``: the obstacles as plan plots draw them, the outline of ``scene.obj``."""
    obj = catalogue()["coffee_box"]
    boxes = [
        SimpleNamespace(center=np.array([0.3, 0.0, 0.2]), size=np.array([0.05, 0.2, 0.3]),
                        rotation=np.eye(3)),
        SimpleNamespace(center=np.array([-0.3, 0.1, 0.4]), size=np.array([0.1, 0.1, 0.1]),
                        rotation=np.eye(3)),
    ]  # fmt: skip
    scene = SimpleNamespace(obj=obj, obstacles=boxes)
    fig = plot_bagging_run(_report((Phase.FOLLOW_PATH,) * 4), scene=scene)
    ax = fig.axes[0]
    polys = [c for c in ax.collections if isinstance(c, Poly3DCollection)]
    assert len(polys) == 2  # one per box, no object mesh over the rims
    for poly, box in zip(polys, boxes, strict=True):
        corners = _poly_faces(poly).reshape(-1, 3)
        np.testing.assert_allclose(corners.min(axis=0), (box.center - box.size / 2) * 100)
        np.testing.assert_allclose(corners.max(axis=0), (box.center + box.size / 2) * 100)
    # drawn as plot_plan draws them: the same colours
    plan_polys = [c for c in plot_plan(_fake_plan(), scene).axes[0].collections
                  if isinstance(c, Poly3DCollection)]  # fmt: skip
    np.testing.assert_allclose(polys[0].get_facecolor(), plan_polys[1].get_facecolor())
    assert "obstacles (2)" in _labels(ax) and "object bottom V" in _labels(ax)
    outline = [ln for ln in ax.get_lines() if ln.get_label() == "object bottom V"]
    np.testing.assert_allclose(np.column_stack(outline[0].get_data_3d())[:-1],
                               obj.bottom_vertices() * 100)  # fmt: skip
    # without a scene: no box
    bare = plot_bagging_run(_report((Phase.FOLLOW_PATH,) * 4))
    assert not [c for c in bare.axes[0].collections if isinstance(c, Poly3DCollection)]


def test_plot_bagging_run_bad_scene(tmp_path: Path) -> None:
    bad = SimpleNamespace(obj=None, obstacles=[object()])
    with pytest.raises(TypeError, match=r"scene.obstacles\[0\]"):
        plot_bagging_run(_report((Phase.FOLLOW_PATH,)), scene=bad)
    # checked before the record is read: the scene's error, not the missing file's
    with pytest.raises(TypeError, match="obstacles"):
        plot_bagging_run(tmp_path / "missing.jsonl", scene=bad)


def test_camera_tracking_example_shares_one_depth_scale() -> None:
    """examples/02: the three depth panels share one norm and one colour bar."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "camera_tracking", ROOT / "examples" / "02_camera_tracking.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    fig = module.tracking_figure()
    depth = [ax.images[0] for ax in fig.axes if "depth (crop)" in ax.get_title()]
    assert len(depth) == 3
    norms = {id(im.norm) for im in depth}
    assert len(norms) == 1, "each depth panel has its own scale"
    bars = [ax for ax in fig.axes if ax.get_ylabel() == "depth from the camera (m)"]
    assert len(bars) == 1
    assert bars[0]._colorbar.mappable.norm is depth[0].norm  # type: ignore[attr-defined]
    # the scale spans the 1st-99th percentile of the three panels' readings together
    values = np.concatenate([np.ma.filled(im.get_array(), np.nan).ravel() for im in depth])
    lo, hi = np.nanpercentile(values, [1, 99])
    assert depth[0].norm.vmin == pytest.approx(lo) and depth[0].norm.vmax == pytest.approx(hi)
    # the rim rises toward the camera: the frames differ on that one scale
    medians = [np.nanmedian(np.ma.filled(im.get_array(), np.nan)) for im in depth]
    assert medians[0] != medians[-1]


@pytest.mark.parametrize(
    ("script", "figures"),
    [
        ("00_bagging_soi.py", ["bagging_soi.png"]),
        (
            "01_rim_response.py",
            [
                "rim_opening_vs_separation.png",
                "rim_sag.png",
                "rim_around_object.png",
                "rim_sequence.png",
            ],
        ),
        ("02_camera_tracking.py", ["camera_tracking.png"]),
        (
            "03_paper_figures.py",
            [
                "fig07_estimate.png",
                "tracking_frame.png",
                "fig15af_bagging_sois.png",
                "fig15gl_plans.png",
                "scene.png",
                "hard_scenes.png",
            ],
        ),
    ],
)
def test_example_scripts(tmp_path: Path, script: str, figures: list[str]) -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    for name in figures:
        assert (tmp_path / name).stat().st_size > 10_000, name
