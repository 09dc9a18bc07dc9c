"""Matplotlib figures of the paper's kind (the optional ``plot`` extra).

Install from the repository with ``pip install -e ".[plot]"``.  Every function returns a
:class:`matplotlib.figure.Figure` built with the object-oriented API (no pyplot state, no
window, any backend): save it with ``fig.savefig(path)``.  matplotlib is imported inside
the functions, so ``import soibag.plot`` works without it.

Lengths are drawn in centimetres (a bag's rim spans tens of them), depth images in metres;
every axis says its unit.

* :func:`plot_estimate` — Fig. 7: the raw rim cloud ``P_t``, the GMM/SPR nodes ``Q_t`` and
  the ProjectStableConfig ellipse through them.
* :func:`plot_bagging_sois` — Fig. 15 a–f: bagging SOIs over the objects' bottom outlines.
* :func:`plot_plan` — Fig. 15 g–l: a deformation path, blue → red (pre-bagging) → green
  (bagging), around the object and the obstacle boxes.
* :func:`plot_scene` — the object, the obstacles and any rims in one 3-D view.
* :func:`plot_tracking_frame` — one camera frame: colour, depth and the tracked nodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag._validate import as_rng, check_int, check_points, check_positive, check_ring
from soibag.ellipse_fit import BaggingSOI
from soibag.frames import Frame
from soibag.hardware.protocols import RGBDFrame
from soibag.objects import BaggableObject

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from soibag.benchmarks.planner_curves import PlannerCurves
    from soibag.benchmarks.table2 import Table2
    from soibag.loop import BaggingReport

__all__ = [
    "plot_bagging_run",
    "plot_bagging_soi",
    "plot_bagging_sois",
    "plot_estimate",
    "plot_plan",
    "plot_planner_curves",
    "plot_scene",
    "plot_table2",
    "plot_tracking_frame",
]

FloatArray = NDArray[np.float64]

#: Drawing scale: metres to centimetres.
_CM = 100.0
#: Colours of the three key shapes of a deformation path (the paper's Fig. 15 g–l).
_START, _DAGGER, _GOAL = "#1f4fd8", "#d62728", "#2ca02c"
#: Colours of the object's mesh and of the obstacle boxes in every 3-D scene.
_OBJECT, _OBSTACLE = "tab:orange", "0.15"
#: Colour of each supervisor phase (by :class:`~soibag.loop.Phase` value) in a run's band.
_PHASE_COLOURS: dict[str, str] = {
    "follow_path": "#4c72b0",
    "hold_gate": "#dd8452",
    "place": "#c44e52",
    "at_goal": "#55a868",
    "servo_pre_bagging": "#8172b3",
    "servo_goal": "#64b5cd",
    "done": "#8c8c8c",
    "failed": "#222222",
}


def _figure(ncols: int, size: tuple[float, float]) -> Figure:
    """A new constrained-layout figure of ``size`` inches (``ncols`` is not used)."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            'soibag.plot needs matplotlib: pip install -e ".[plot]" in the repository'
        ) from exc
    return Figure(figsize=size, layout="constrained")


def _closed(ring: FloatArray) -> FloatArray:
    out: FloatArray = np.vstack([ring, ring[:1]])
    return out


def _equal_3d(ax: Any, points: FloatArray, *, pad: float = 0.05) -> None:
    """Equal scale on the three axes of a 3-D axes around ``points`` (N, 3), cm."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo)) * (1.0 + pad) + 1e-9
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))


def _label_3d(ax: Any, frame: str = "world") -> None:
    ax.set_xlabel(f"x, {frame} (cm)", labelpad=2)
    ax.set_ylabel(f"y, {frame} (cm)", labelpad=2)
    ax.set_zlabel(f"z, {frame} (cm)", labelpad=2)
    ax.tick_params(labelsize=7, pad=0)


def _axes_3d(fig: Figure, spec: Any = 111) -> Any:
    return fig.add_subplot(spec, projection="3d")


def _box_faces(center: FloatArray, size: FloatArray, rotation: FloatArray) -> FloatArray:
    """The six faces (6, 4, 3) of a box, world coordinates (same unit as the input)."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    world = (corners * size) @ rotation.T + center
    quads = [
        [0, 1, 3, 2],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 3, 7, 6],
        [0, 2, 6, 4],
        [1, 3, 7, 5],
    ]
    out: FloatArray = world[np.array(quads)]
    return out


def _obstacle_boxes(scene: object) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """``(center, size, rotation)`` of each box in ``scene.obstacles`` (metres)."""
    boxes = []
    for i, box in enumerate(getattr(scene, "obstacles", ()) or ()):
        try:
            c = np.asarray(box.center, dtype=np.float64).reshape(3)
            s = np.asarray(box.size, dtype=np.float64).reshape(3)
            r = np.asarray(getattr(box, "rotation", np.eye(3)), dtype=np.float64).reshape(3, 3)
        except (AttributeError, ValueError) as exc:
            raise TypeError(
                f"scene.obstacles[{i}] must have center (3,), size (3,) and rotation (3, 3)"
            ) from exc
        boxes.append((c, s, r))
    return boxes


def _draw_object(ax: Any, obj: BaggableObject | None) -> tuple[list[FloatArray], list[Any]]:
    """Draw the object's mesh (translucent orange); its vertices (cm) and legend entry."""
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # type: ignore[import-untyped,unused-ignore]

    if obj is None:
        return [], []
    verts = np.asarray(obj.mesh.vertices, dtype=np.float64) * _CM
    faces = np.asarray(obj.mesh.faces)
    ax.add_collection3d(
        Poly3DCollection(verts[faces], facecolor=_OBJECT, edgecolor="none", alpha=0.35)
    )
    return [verts], [Patch(facecolor=_OBJECT, alpha=0.6, label=f"{obj.name} (object)")]


def _draw_obstacles(ax: Any, scene: object | None) -> tuple[list[FloatArray], list[Any]]:
    """Draw ``scene.obstacles`` as dark translucent boxes; their corners (cm), legend entry."""
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # type: ignore[import-untyped,unused-ignore]

    boxes = _obstacle_boxes(scene) if scene is not None else []
    extents: list[FloatArray] = []
    for c, s, r in boxes:
        quads = _box_faces(c * _CM, s * _CM, r)
        ax.add_collection3d(
            Poly3DCollection(
                quads, facecolor=_OBSTACLE, edgecolor="black", linewidth=0.5, alpha=0.25
            )
        )
        extents.append(quads.reshape(-1, 3))
    handles = [
        Patch(
            facecolor=_OBSTACLE,
            alpha=0.4,
            edgecolor="black",
            lw=0.5,
            label="obstacle" if len(boxes) == 1 else f"obstacles ({len(boxes)})",
        )
    ]
    return extents, handles if boxes else []


def _draw_scene(
    ax: Any, scene: object | None, obj: BaggableObject | None
) -> tuple[list[FloatArray], list[Any]]:
    """Draw the object's mesh and the obstacle boxes: their points (cm) and legend entries.

    The one renderer of a scene, shared by :func:`plot_plan`, :func:`plot_scene` and
    :func:`plot_bagging_run`.  ``obj`` defaults to ``scene.obj``.
    """
    if obj is None and scene is not None:
        obj = getattr(scene, "obj", None)
    pts, handles = _draw_object(ax, obj)
    box_pts, box_handles = _draw_obstacles(ax, scene)
    return pts + box_pts, handles + box_handles


# ------------------------------------------------------------------------------- Fig. 7
def plot_estimate(
    cloud: ArrayLike,
    nodes: ArrayLike,
    perimeter: float,
    *,
    projection: Any = None,
    max_points: int = 3000,
    rng: np.random.Generator | int | None = 0,
) -> Figure:
    """The rim estimate of one frame (the paper's Fig. 7 b–c).

    Left, the raw rim cloud ``P_t`` (blue dots) and the SOI ``Q_t`` estimated by the
    GMM/SPR registration (red, joined in ring order, node 0 marked).  Right, ``Q_t``
    (black) and the ProjectStableConfig ellipse of eq40 through it (red curve), with the
    stable keypoints it returns.  Both in the world frame, centimetres, on the same scale.

    Parameters
    ----------
    cloud : array_like, shape (N, 3)
        Raw rim points ``P_t``, metres (for example :func:`soibag.perception.rim_cloud`).
    nodes : array_like, shape (n_x, 3)
        Estimated keypoints ``Q_t`` in ring order, metres (``SPRResult.nodes``).
    perimeter : float
        The rim's length ``ω``, metres, for the projection.
    projection : StableProjection, optional
        A result of :func:`soibag.stable_projection.project_stable` on ``nodes``;
        computed here when omitted.
    max_points : int, optional
        At most this many cloud points are drawn (a random subset).
    rng : numpy.random.Generator or int or None, optional
        Chooses the subset.

    Returns
    -------
    matplotlib.figure.Figure
        Two 3-D axes.
    """
    p = check_points(cloud, "cloud", min_points=1)
    q = check_ring(nodes, "nodes")
    omega = check_positive(perimeter, "perimeter")
    max_points = check_int(max_points, "max_points", minimum=1)
    if projection is None:
        from soibag.stable_projection import project_stable

        projection = project_stable(q, omega)
    stable = np.asarray(projection.x, dtype=np.float64)
    curve = np.asarray(projection.ellipse.points(400), dtype=np.float64)
    if p.shape[0] > max_points:
        p = p[as_rng(rng).choice(p.shape[0], max_points, replace=False)]
    pc, qc, sc, cc = p * _CM, q * _CM, stable * _CM, curve * _CM

    fig = _figure(1, (11.0, 5.4))
    spec = fig.add_gridspec(1, 2)
    everything = np.vstack([pc, qc, cc])
    ax = _axes_3d(fig, spec[0, 0])
    ax.scatter(
        *pc.T,
        s=1.5,
        color="tab:blue",
        alpha=0.35,
        depthshade=False,
        label=f"raw cloud P_t ({len(p)} pts shown)",
    )
    ring = _closed(qc)
    ax.plot(*ring.T, "-", color="tab:red", lw=1.0)
    ax.scatter(*qc.T, s=14, color="tab:red", depthshade=False, label=f"GMM nodes Q_t ({len(q)})")
    ax.scatter(*qc[0], s=50, marker="s", color="black", depthshade=False, label="node 0")
    ax.set_title("(b) raw cloud and GMM/SPR estimate", fontsize=10)
    _label_3d(ax)
    _equal_3d(ax, everything)
    ax.view_init(elev=35, azim=-60)
    ax.legend(loc="upper left", fontsize=7, bbox_to_anchor=(0.0, 1.0), framealpha=0.9)

    ax2 = _axes_3d(fig, spec[0, 1])
    ax2.scatter(*qc.T, s=14, color="black", depthshade=False, label="Q_t")
    ax2.plot(*_closed(cc).T, "-", color="tab:red", lw=1.6, label="ProjectStableConfig ellipse")
    ax2.scatter(
        *sc.T, s=10, marker="^", color="tab:red", depthshade=False, label="stable keypoints"
    )
    ratio = float(getattr(projection, "perimeter_ratio", np.nan))
    cost = float(getattr(projection, "cost", np.nan))
    ax2.set_title(
        f"(c) stable projection: perimeter {ratio * omega * _CM:.1f} cm of "
        f"{omega * _CM:.1f} cm, J2 = {cost * 1e4:.3g} cm²",
        fontsize=10,
    )
    _label_3d(ax2)
    _equal_3d(ax2, everything)
    ax2.view_init(elev=35, azim=-60)
    ax2.legend(loc="upper left", fontsize=7, bbox_to_anchor=(0.0, 1.0), framealpha=0.9)
    return fig


# ------------------------------------------------------------------------- Fig. 15 a–f
def plot_bagging_sois(
    items: Sequence[tuple[BaggableObject, BaggingSOI]], *, ncols: int = 3
) -> Figure:
    """The bagging SOI of each object seen in its mapping frame (the paper's Fig. 15 a–f).

    Each panel shows the object's bottom outline ``V`` (blue, filled), the bagging
    ellipse (red line), the keypoints ``x†`` (red dots, node 1 labelled; they run
    counter-clockwise), the ellipse's centre and the outline's centroid, in the mapping
    frame ``F_m`` of eq16 in centimetres, with C1–C3 in the title.  One legend for all
    panels sits below them.

    Parameters
    ----------
    items : sequence of (BaggableObject, BaggingSOI)
        The objects and their :func:`soibag.ellipse_fit.bagging_soi` results.
    ncols : int, optional
        Panels per row.

    Returns
    -------
    matplotlib.figure.Figure
    """
    if len(items) == 0:
        raise ValueError("items must hold at least one (object, soi) pair")
    ncols = check_int(ncols, "ncols", minimum=1)
    nrows = -(-len(items) // ncols)
    ncols = min(ncols, len(items))
    # as many legend columns as the figure's width holds (about 1.6 in each), the height
    # grown by the legend's rows: the legend is never cut off, nor squeezes the panels
    n_entries = 5
    legend_cols = max(1, min(n_entries, int(3.6 * ncols / 1.6)))
    legend_rows = -(-n_entries // legend_cols)
    fig = _figure(ncols, (3.6 * ncols, 3.6 * nrows + 0.3 + 0.25 * legend_rows))
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax in axes.flat[len(items) :]:
        ax.set_visible(False)
    for ax, (obj, soi) in zip(axes.flat, items, strict=False):
        v = soi.frame.from_world(obj.bottom_vertices())[:, :2] * _CM
        ring = _closed(v)
        ell = _closed(soi.ellipse.points(400) * _CM)
        xd = soi.frame.from_world(soi.x_dagger)[:, :2] * _CM
        ax.fill(ring[:, 0], ring[:, 1], color="tab:blue", alpha=0.25, label="outline V")
        ax.plot(ring[:, 0], ring[:, 1], "o-", color="tab:blue", ms=2, lw=1)
        ax.plot(ell[:, 0], ell[:, 1], color="tab:red", lw=1, label="bagging ellipse")
        ax.plot(xd[:, 0], xd[:, 1], "o", color="tab:red", ms=4, label="x† keypoints")
        inward = soi.ellipse.center * _CM - xd[0]
        inward = inward / max(float(np.linalg.norm(inward)), 1e-12)
        ax.annotate(
            "1",
            xd[0],
            textcoords="offset points",
            xytext=tuple(9.0 * inward),
            fontsize=8,
            ha="center",
            va="center",
        )
        ax.plot(*(soi.ellipse.center * _CM), "s", color="tab:red", ms=5, label="ellipse centre")
        ax.plot(*(v.mean(axis=0)), "s", color="tab:blue", mfc="none", ms=8, label="centroid of V")
        ax.set_aspect("equal")
        ax.set_title(
            f"{obj.name}\nc1={soi.c1:.3f}  c2={soi.c2 * _CM:.3f} cm  c3={soi.c3:.1e}", fontsize=9
        )
        ax.set_xlabel("x in F_m (cm)")
        ax.set_ylabel("y in F_m (cm)")
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=legend_cols, fontsize=8)
    return fig


#: The former name of :func:`plot_bagging_sois` (kept for the examples of 0.1).
plot_bagging_soi = plot_bagging_sois


# ------------------------------------------------------------------------- Fig. 15 g–l
def plot_plan(
    plan: Any,
    scene: Any = None,
    *,
    n_shown: int = 10,
    title: str | None = None,
    ax: Any = None,
    colorbar: bool = True,
) -> Figure:
    """A deformation path ``G`` around the object and the obstacles (the paper's Fig. 15 g–l).

    Each rim's colour says where on ``G`` it is: one ramp over the waypoint index ``k``,
    from blue (``x0``, ``k = 0``) through red (``x†``, the end of ``G_pre-bagging``) to
    green (``x*``, the end of ``G_bagging``), explained by a colour bar marking the three;
    the start, the bagging SOI and the goal are drawn thicker.  The object is the
    translucent orange mesh, each obstacle a dark translucent box; the legend names
    them and the three key rims.  World frame, centimetres.

    Parameters
    ----------
    plan : SOIPlan or similar
        Anything with ``pre_bagging`` (K1, n_x, 3) and ``bagging`` (K2, n_x, 3) arrays of
        rims in metres (:func:`soibag.planning.plan_soi_path`'s result); ``success`` and
        ``planner`` are shown when present.
    scene : Scene, optional
        Its ``obj`` (a :class:`~soibag.objects.BaggableObject`) and ``obstacles`` (boxes
        with ``center`` (3,), ``size`` (3,), ``rotation`` (3, 3), metres) are drawn.
    n_shown : int, optional
        Rims drawn from each stage (evenly spread, both ends included).
    title : str, optional
        Axes title (default: the planner, the number of waypoints and the outcome).
    ax : mpl_toolkits.mplot3d.axes3d.Axes3D, optional
        Draw into this 3-D axes (to compose panels); a new figure otherwise.
    colorbar : bool, optional
        Draw the colour bar of the ramp beside the axes (leave it out of composed panels
        that share one, drawn by the caller).

    Returns
    -------
    matplotlib.figure.Figure
        The figure holding the axes (and the colour bar's).
    """
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LinearSegmentedColormap, Normalize
    from matplotlib.lines import Line2D

    stages = []
    for name in ("pre_bagging", "bagging"):
        arr = np.asarray(getattr(plan, name, None), dtype=np.float64)
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[1] < 3:
            raise ValueError(f"plan.{name} must have shape (K, n_x, 3), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"plan.{name} contains NaN or infinite values")
        stages.append(arr)
    if stages[0].shape[0] == 0 and stages[1].shape[0] == 0:
        raise ValueError("plan has no waypoints to draw")
    n_shown = check_int(n_shown, "n_shown", minimum=2)
    if ax is None:
        fig = _figure(1, (7.6 if colorbar else 6.4, 5.8))
        ax = _axes_3d(fig)
    else:
        fig = ax.get_figure()
    extents, scene_handles = _draw_scene(ax, scene, None)
    # one colour ramp over the whole path: waypoint k of G, x0 (blue) -> x† (red) -> x* (green)
    k1, k2 = stages[0].shape[0], stages[1].shape[0]
    n_way = k1 + k2 - 1 if k1 and k2 else k1 + k2  # G_bagging starts at G_pre-bagging's end
    last = max(n_way - 1, 1)
    k_dagger = k1 - 1 if k1 else 0
    if k1 <= 1:  # no pre-bagging stage: x† -> x*
        ramp, marks = [(0.0, _DAGGER), (1.0, _GOAL)], {0: "x†", n_way - 1: "x*"}
    elif k2 <= 1:  # no bagging stage: x0 -> x†
        ramp, marks = [(0.0, _START), (1.0, _DAGGER)], {0: "x0", n_way - 1: "x†"}
    else:
        ramp = [(0.0, _START), (k_dagger / last, _DAGGER), (1.0, _GOAL)]
        marks = {0: "x0", k_dagger: "x†", n_way - 1: "x*"}
    cmap = LinearSegmentedColormap.from_list("soi_path", ramp)
    norm = Normalize(0.0, float(last))
    for stage, rims in enumerate(stages):
        if rims.shape[0] == 0:
            continue
        offset = k_dagger if stage == 1 else 0
        idx = np.unique(np.linspace(0, rims.shape[0] - 1, min(n_shown, rims.shape[0])).round())
        for j in idx.astype(int):
            ends = j in (0, rims.shape[0] - 1)
            ring = _closed(rims[j] * _CM)
            colour = cmap(norm(offset + j))
            ax.plot(*ring.T, color=colour, lw=2.2 if ends else 0.9, alpha=1.0 if ends else 0.8)
        extents.append(rims.reshape(-1, 3) * _CM)
    handles: list[Any] = [
        Line2D([], [], color=_START, lw=2.2, label="x0 (start)"),
        Line2D([], [], color=_DAGGER, lw=2.2, label="x† (bagging SOI)"),
        Line2D([], [], color=_GOAL, lw=2.2, label="x* (goal)"),
        *scene_handles,
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.9)
    if colorbar:
        bar = fig.colorbar(
            ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.55, pad=0.05, aspect=25
        )
        bar.set_ticks(list(marks), labels=[f"{m} (k = {k})" for k, m in marks.items()])
        bar.ax.tick_params(labelsize=7)
        bar.set_label("rim colour: waypoint k of the path G", fontsize=8)
    if title is None:
        ok = getattr(plan, "success", None)
        title = f"{getattr(plan, 'planner', 'plan')}: {n_way} waypoints" + (
            "" if ok is None else (", success" if ok else ", FAILED")
        )
    ax.set_title(title, fontsize=10)
    _label_3d(ax)
    _equal_3d(ax, np.vstack(extents))
    ax.view_init(elev=22, azim=-58)
    out: Figure = fig
    return out


def plot_scene(
    scene: Any = None,
    *,
    obj: BaggableObject | None = None,
    rims: Sequence[tuple[str, ArrayLike]] = (),
    ax: Any = None,
) -> Figure:
    """The object, the obstacle boxes and any rims in one 3-D view (world frame, cm).

    Parameters
    ----------
    scene : Scene, optional
        Its ``obj`` and ``obstacles`` (boxes with ``center``, ``size``, ``rotation``,
        metres) are drawn.
    obj : BaggableObject, optional
        An object to draw when ``scene`` has none (or no scene is given).
    rims : sequence of (str, array_like (n, 3)), optional
        Labelled rings in metres (for example ``("x0", x0)``, ``("x†", soi.x_dagger)``),
        drawn closed with their keypoints, each in its own colour.
    ax : mpl_toolkits.mplot3d.axes3d.Axes3D, optional
        Draw into this 3-D axes; a new figure otherwise.

    Returns
    -------
    matplotlib.figure.Figure
    """
    if ax is None:
        fig = _figure(1, (6.4, 5.8))
        ax = _axes_3d(fig)
    else:
        fig = ax.get_figure()
    extents, handles = _draw_scene(ax, scene, obj)
    palette = (_START, _DAGGER, _GOAL, "tab:purple", "tab:brown", "tab:cyan", "tab:pink")
    for i, (label, ring) in enumerate(rims):
        r = check_ring(ring, f"rims[{i}]") * _CM
        color = palette[i % len(palette)]  # never the object's orange
        (line,) = ax.plot(*_closed(r).T, "-", lw=1.5, color=color, label=str(label))
        ax.scatter(*r.T, s=8, color=color, depthshade=False)
        handles.append(line)
        extents.append(r)
    if not extents:
        raise ValueError("nothing to draw: give a scene with an object or obstacles, or rims")
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.9)
    n_obs = len(_obstacle_boxes(scene)) if scene is not None else 0
    shown = getattr(obj, "name", None) or getattr(getattr(scene, "obj", None), "name", "scene")
    ax.set_title(f"{shown}, {n_obs} obstacle(s)", fontsize=10)
    _label_3d(ax)
    _equal_3d(ax, np.vstack(extents))
    ax.view_init(elev=22, azim=-58)
    out: Figure = fig
    return out


# --------------------------------------------------------------------------- tracking
def _project(frame: RGBDFrame, points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pinhole image coordinates (N, 2) and depth (N,) of world points (N, 3)."""
    cam = Frame.from_matrix(frame.T_world_camera).from_world(points)
    z = cam[:, 2]
    zs = np.where(z > 1e-9, z, np.nan)
    intr = frame.intrinsics
    uv = np.column_stack([intr.fx * cam[:, 0] / zs + intr.cx, intr.fy * cam[:, 1] / zs + intr.cy])
    return uv, z


def plot_tracking_frame(
    frame: RGBDFrame,
    nodes: ArrayLike,
    *,
    hidden: ArrayLike | None = None,
    cloud: ArrayLike | None = None,
    truth: ArrayLike | None = None,
    crop: bool = True,
    margin: int = 40,
) -> Figure:
    """One camera frame with the tracked rim: colour, depth and a top view.

    Left, the colour image with the tracked nodes projected through the frame's
    intrinsics and ``T_world_camera`` (red; hidden nodes hollow; node 0 a black square).
    Middle, the depth image in metres (colour bar; no reading blank) with the same
    nodes.  Right, a top view in the world (cm) of the rim cloud (blue), the nodes (red)
    and, when given, the true rim (green).

    Parameters
    ----------
    frame : RGBDFrame
        The frame (colour, depth, intrinsics, pose).
    nodes : array_like, shape (n_x, 3)
        Tracked keypoints in ring order, world frame, metres (``SPRResult.nodes``).
    hidden : array_like of bool, shape (n_x,), optional
        Nodes without data (``SPRResult.hidden``), drawn hollow.
    cloud : array_like, shape (N, 3), optional
        The frame's rim cloud, metres (:func:`soibag.perception.rim_cloud`).
    truth : array_like, shape (M, 3), optional
        The true rim in ring order, metres (a simulator's ``rim()``).
    crop : bool, optional
        Show only the image region around the nodes (pixel axes keep their coordinates).
    margin : int, optional
        Pixels kept around the nodes when cropping.

    Returns
    -------
    matplotlib.figure.Figure
        Three axes.
    """
    if not isinstance(frame, RGBDFrame):
        raise TypeError(f"frame must be an RGBDFrame, got {type(frame).__name__}")
    q = check_ring(nodes, "nodes")
    hid = np.zeros(len(q), dtype=bool)
    if hidden is not None:
        hid = np.asarray(hidden)
        if hid.shape != (len(q),) or hid.dtype != np.bool_:
            raise ValueError(f"hidden must be a bool array of shape ({len(q)},)")
    margin = check_int(margin, "margin", minimum=0)
    uv, z = _project(frame, q)
    h, w = frame.depth.shape
    u0, u1, v0, v1 = 0, w, 0, h
    front = np.isfinite(uv).all(axis=1) & (z > 0)
    if crop and front.any():
        lo = np.floor(uv[front].min(axis=0)).astype(int) - margin
        hi = np.ceil(uv[front].max(axis=0)).astype(int) + margin
        u0, v0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
        u1, v1 = min(int(hi[0]) + 1, w), min(int(hi[1]) + 1, h)
        if u1 <= u0 or v1 <= v0:
            u0, u1, v0, v1 = 0, w, 0, h
    extent = (u0 - 0.5, u1 - 0.5, v1 - 0.5, v0 - 0.5)

    fig = _figure(1, (15.0, 4.8))
    axes = fig.subplots(1, 3, width_ratios=[1.0, 1.15, 0.95])

    def nodes_on(ax: Any, color: str) -> None:
        vis, hide = front & ~hid, front & hid
        ax.plot(uv[vis, 0], uv[vis, 1], "o", ms=4, color=color, label="tracked nodes")
        if hide.any():
            ax.plot(
                uv[hide, 0], uv[hide, 1], "o", ms=5, mfc="none", color=color, label="hidden nodes"
            )
        if front[0]:
            ax.plot(*uv[0], "s", ms=6, color="black", label="node 0")
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("u, image column (px)")
        ax.set_ylabel("v, image row (px)")

    ax = axes[0]
    ax.imshow(frame.color[v0:v1, u0:u1], extent=extent, interpolation="nearest")
    nodes_on(ax, "tab:red")
    ax.set_title("colour image and tracked nodes", fontsize=10)

    ax = axes[1]
    depth = np.where(frame.depth > 0, frame.depth, np.nan)[v0:v1, u0:u1].astype(np.float64)
    finite = depth[np.isfinite(depth)]
    lo_d, hi_d = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    im = ax.imshow(
        depth,
        extent=extent,
        cmap="viridis",
        vmin=lo_d,
        vmax=max(hi_d, lo_d + 1e-3),
        interpolation="nearest",
    )
    fig.colorbar(im, ax=ax, shrink=0.85, label="depth (m)")
    nodes_on(ax, "tab:red")
    ax.set_title("depth image (m) and tracked nodes", fontsize=10)

    ax = axes[2]
    if cloud is not None:
        c = check_points(cloud, "cloud", min_points=0) * _CM
        ax.plot(c[:, 0], c[:, 1], ".", ms=1.5, color="tab:blue", alpha=0.5, label="rim cloud")
    if truth is not None:
        t = _closed(check_ring(truth, "truth") * _CM)
        ax.plot(t[:, 0], t[:, 1], "-", color="tab:green", lw=1.2, label="true rim")
    qc = q * _CM
    ax.plot(*_closed(qc)[:, :2].T, "-", color="tab:red", lw=0.8)
    ax.plot(qc[~hid, 0], qc[~hid, 1], "o", ms=3.5, color="tab:red", label="tracked nodes")
    if hid.any():
        ax.plot(
            qc[hid, 0], qc[hid, 1], "o", ms=4.5, mfc="none", color="tab:red", label="hidden nodes"
        )
    ax.plot(*qc[0, :2], "s", ms=6, color="black", label="node 0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x, world (cm)")
    ax.set_ylabel("y, world (cm)")
    ax.set_title("top view (cm)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=7, framealpha=0.9, bbox_to_anchor=(1.0, 1.0))
    return fig


# ---------------------------------------------------------------- the closed loop (Fig. 14)


def plot_bagging_run(
    report: BaggingReport | str | Path,
    obj: BaggableObject | None = None,
    *,
    scene: Any = None,
    snapshots: int = 6,
) -> Figure:
    """A closed-loop run like the paper's Fig. 14: rim snapshots, the path, the error.

    Left: the tracked rim at ``snapshots`` instants over the run in 3-D (coloured from
    early to late), the planned path ``G`` (its keypoint 0 as a line, ``x†`` and ``x*``
    dashed), the object's bottom outline and, with ``scene``, its obstacle boxes (drawn as
    in :func:`plot_plan`).  Right: the mean keypoint distance to the
    current target and the grasps' rise per step; under it a band coloured by the
    supervisor's phase at each step (one rectangle per run of steps in one phase, a legend
    naming the phases; empty for a run without steps).  A run that tracked no rim (a fault
    on the first frame) gets the figure with a note in place of the rims.

    Parameters
    ----------
    report : BaggingReport or str or Path
        A run's report, or a :class:`~soibag.pipeline.RunRecorder` file (replayed).
    obj : BaggableObject, optional
        The object, to draw its bottom outline (default: ``scene.obj``).
    scene : Scene, optional
        The run's scene (``BaggingTask.scene``): its ``obstacles`` (boxes with ``center``
        (3,), ``size`` (3,), ``rotation`` (3, 3), metres) are drawn as dark translucent
        boxes.
    snapshots : int, optional
        Number of rim snapshots (at least 2).

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    ValueError
        ``snapshots`` below 2.
    TypeError
        An obstacle of ``scene`` without ``center``, ``size`` and ``rotation``.
    """
    from soibag.loop import BaggingReport, RunRecorder

    if snapshots < 2:
        raise ValueError(f"snapshots must be at least 2, got {snapshots}")
    boxes = _obstacle_boxes(scene) if scene is not None else []  # checked before any work
    rep = report if isinstance(report, BaggingReport) else RunRecorder.replay(report)
    if obj is None and scene is not None:
        obj = getattr(scene, "obj", None)
    fig = _figure(2, (12.0, 5.4))
    grid = fig.add_gridspec(1, 2)
    # right: the error over the steps, the phase band under it, the band's legend
    right = grid[0, 1].subgridspec(3, 1, height_ratios=(1.0, 0.07, 0.04))
    ax = fig.add_subplot(grid[0, 0], projection="3d")
    cm = 100.0
    n_rims = rep.estimates.shape[0]
    ks: list[int] = []  # the snapshots' indices (none without a tracked rim)
    if n_rims:
        ks = [int(k) for k in np.unique(np.linspace(0, n_rims - 1, snapshots).round())]
    if not n_rims:  # a fault before the first rim was tracked
        ax.text2D(0.5, 0.5, "no rim was tracked", ha="center", va="center", color="0.4",
                  transform=ax.transAxes)  # fmt: skip
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    for j, k in enumerate(ks):
        x = np.vstack([rep.estimates[k], rep.estimates[k][:1]]) * cm
        ax.plot(
            x[:, 0],
            x[:, 1],
            x[:, 2],
            color=cmap(j / max(1, len(ks) - 1)),
            lw=1.6,
            label=f"rim, step {k}",
        )
    if rep.plan is not None:
        g = rep.plan.waypoints * cm
        ax.plot(
            g[:, 0, 0],
            g[:, 0, 1],
            g[:, 0, 2],
            ":",
            color="black",
            lw=1,
            label="path G (keypoint 0)",
        )
        for w, name in ((rep.plan.pre_bagging[-1], "x†"), (rep.plan.waypoints[-1], "x*")):
            ring = np.vstack([w, w[:1]]) * cm
            ax.plot(
                ring[:, 0],
                ring[:, 1],
                ring[:, 2],
                "--",
                color="tab:red",
                lw=0.9,
                alpha=0.8 if name == "x*" else 0.45,
                label=f"planned {name}",
            )
    if obj is not None:
        v = obj.bottom_vertices() * cm
        ring = np.vstack([v, v[:1]])
        ax.plot(ring[:, 0], ring[:, 1], ring[:, 2], color=_OBJECT, lw=2, label="object bottom V")
    _, obstacle_handles = _draw_obstacles(ax, scene) if boxes else ([], [])
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_zlabel("z (cm)")
    ax.set_title(
        f"{rep.controller}: {'bagged' if rep.success else 'failed'} in {rep.steps} steps",
        fontsize=10,
    )
    if ax.get_lines() or obstacle_handles:
        ax.legend(
            handles=[*ax.get_lines(), *obstacle_handles],
            fontsize=7,
            loc="upper left",
            bbox_to_anchor=(-0.05, 1.0),
        )
    ax2 = fig.add_subplot(right[0])
    steps = np.arange(rep.errors.shape[0])
    ax2.plot(steps, rep.errors * cm, color="tab:blue", label="mean keypoint error to target")
    ax2.set_ylabel("error (cm)")
    ax2.grid(alpha=0.3)
    _phase_band(fig.add_subplot(right[1], sharex=ax2), fig.add_subplot(right[2]), rep)
    ax2.tick_params(labelbottom=False)
    if rep.commands.shape[0]:
        ax3 = ax2.twinx()
        rise = np.cumsum(0.5 * (rep.commands[:, 2] + rep.commands[:, 8])) * cm
        ax3.plot(steps, rise, color="tab:green", lw=1, label="grasps' rise")
        ax3.set_ylabel("grasps' rise since start (cm)")
        lines = ax2.get_lines() + ax3.get_lines()
        ax2.legend(lines, [str(ln.get_label()) for ln in lines], fontsize=8, loc="upper right")
    import textwrap

    why = rep.reason if rep.success else f"{rep.outcome.value}: {rep.reason}"
    ax2.set_title(textwrap.fill(why, 80), fontsize=9)
    return fig


def _phase_band(band: Any, key: Any, rep: BaggingReport) -> None:
    """The supervisor's phase per step as coloured rectangles in ``band``; legend in ``key``.

    One rectangle per run of consecutive steps in one phase, step ``k`` spanning
    ``[k - 0.5, k + 0.5)`` (the error of step ``k`` is drawn at ``x = k``).
    """
    import itertools

    from matplotlib.patches import Patch, Rectangle

    handles: dict[str, Any] = {}
    start = 0
    for phase, group in itertools.groupby(rep.phases):
        n = len(list(group))
        colour = _PHASE_COLOURS.get(phase.value, "#bbbbbb")
        band.add_patch(
            Rectangle((start - 0.5, 0.0), n, 1.0, facecolor=colour, edgecolor="white", lw=0.6,
                      label=phase.value)
        )  # fmt: skip
        handles.setdefault(phase.value, Patch(facecolor=colour, label=phase.value))
        start += n
    band.set_ylim(0.0, 1.0)
    band.set_yticks([])
    band.set_ylabel("phase", rotation=0, ha="right", va="center", fontsize=9)
    band.set_xlabel("control step")
    if start:
        band.set_xlim(-0.5, start - 0.5)
    else:
        band.set_xlim(-0.5, 0.5)
        band.set_xticks([])
        band.text(0.5, 0.5, "no control steps", ha="center", va="center", fontsize=8,
                  color="0.4", transform=band.transAxes)  # fmt: skip
    key.set_axis_off()
    if handles:
        key.legend(
            handles=list(handles.values()),
            loc="center",
            ncol=len(handles),
            fontsize=8,
            frameon=False,
        )


# ---------------------------------------------------------------- Table 2


def plot_table2(table: Table2) -> Figure:
    """The reproduced Table 2 as success rates with Wilson 95 % intervals.

    Left: planning success per scene and planner (the paper's four objects, then any
    planning-only scenes beyond the paper).  Right: manipulation (closed-loop) success per
    object and controller.  Bars are ours, each with its Wilson interval; hollow diamonds
    are the paper's rates where it has one (its real bags, not the same experiment).

    Parameters
    ----------
    table : Table2
        A result of :func:`soibag.benchmarks.table2.run_table2`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from soibag.benchmarks.table2 import PAPER_TABLE2, Table2, wilson_interval

    if not isinstance(table, Table2):
        raise TypeError(f"table must be a Table2, got {type(table).__name__}")
    planners = [
        ("ffg_rrt", "FFG-RRT", "ffg_rrt"),
        ("ts_rrt", "TS-RRT", "ts_rrt"),
        ("cbirrt", "CBiRRT (ours)", "ours"),
    ]
    controllers = [
        ("ibvs", "IBVS", "ibvs"),
        ("ssvs", "SSVS", "ssvs"),
        ("mpc", "MPC (ours)", "ours"),
    ]
    colours = ["#8c8c8c", "#e69f00", "#0072b2"]
    fig = _figure(2, (12.0, 4.8))
    panels = (
        ("planning", "planning success", [*table.objects, *table.scenes], planners),
        ("manipulation", "manipulation success", list(table.objects), controllers),
    )
    for col, (kind, title, names, methods) in enumerate(panels):
        ax = fig.add_subplot(1, 2, col + 1)
        width = 0.8 / len(methods)
        drawn = False
        for j, (method, label, paper_key) in enumerate(methods):
            xs, rates, lo_err, hi_err, paper_x, paper_rate = [], [], [], [], [], []
            for i, name in enumerate(names):
                k, n = table.successes(kind, name, method)  # type: ignore[arg-type]
                if n == 0:
                    continue
                lo, hi = wilson_interval(k, n)
                x = i + (j - (len(methods) - 1) / 2) * width
                xs.append(x)
                rates.append(k / n)
                lo_err.append(k / n - lo)
                hi_err.append(hi - k / n)
                cell = PAPER_TABLE2.get(name, {}).get(paper_key)
                text = None if cell is None else cell[0 if kind == "planning" else 2]
                if text is not None and "/" in text:
                    a, b = text.split("/")
                    paper_x.append(x)
                    paper_rate.append(int(a) / int(b))
            if not xs:
                continue
            drawn = True
            ax.bar(
                xs,
                rates,
                width * 0.9,
                color=colours[j],
                label=label,
                yerr=[lo_err, hi_err],
                capsize=2,
                error_kw={"lw": 0.8},
            )
            if paper_x:
                ax.plot(
                    paper_x,
                    paper_rate,
                    "D",
                    mfc="none",
                    mec="black",
                    ms=5,
                    label="paper" if j == 0 else None,
                )
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels([n.replace("_", " ") for n in names], rotation=25, ha="right")
        ax.set_ylim(0.0, 1.12)
        ax.set_ylabel("success rate (Wilson 95 % interval)")
        trials = table.planning_trials if kind == "planning" else table.manipulation_trials
        ax.set_title(f"{title}, {trials} trial{'s' if trials != 1 else ''} per bar")
        if kind == "planning" and table.scenes:
            edge = len(table.objects) - 0.5
            ax.axvline(edge, color="black", lw=0.8, ls=":")
            ax.text(edge + 0.05, 1.06, "beyond the paper", fontsize=8, va="center")
        if drawn:
            ax.legend(
                loc="upper center", bbox_to_anchor=(0.5, -0.32), ncol=4, frameon=False, fontsize=8
            )
    return fig


def plot_planner_curves(curves: PlannerCurves) -> Figure:
    """Planners' success against the time budget (OMPL's Planner Arena curve).

    One panel per scene group (the paper's scenes, the hard scenes): for each planner the
    share of its runs solved within a budget, for every budget from the smallest of
    ``curves.budgets`` to the largest (each run's own time is where its step is), on a
    logarithmic budget axis, with the Wilson 95 % interval as a band; the table's budgets
    are marked on the axis.

    Parameters
    ----------
    curves : PlannerCurves
        A result of :func:`soibag.benchmarks.planner_curves.run_planner_curves`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from soibag.benchmarks.planner_curves import PlannerCurves, solved_within
    from soibag.benchmarks.table2 import wilson_interval

    if not isinstance(curves, PlannerCurves):
        raise TypeError(f"curves must be a PlannerCurves, got {type(curves).__name__}")
    labels = {"cbirrt": "CBiRRT (ours)", "ffg_rrt": "FFG-RRT", "ts_rrt": "TS-RRT"}
    colours = {"cbirrt": "#0072b2", "ffg_rrt": "#8c8c8c", "ts_rrt": "#e69f00"}
    groups = [g for g in ("paper", "hard") if any(curves.group(r.scene) == g for r in curves.runs)]
    fig = _figure(len(groups), (5.2 * len(groups), 4.0))
    budgets = np.geomspace(curves.budgets[0], curves.budgets[-1], 400)
    styles = {"cbirrt": "-", "ffg_rrt": "--", "ts_rrt": "-."}
    for col, group in enumerate(groups):
        ax = fig.add_subplot(1, len(groups), col + 1)
        scenes = list(dict.fromkeys(r.scene for r in curves.runs if curves.group(r.scene) == group))
        n = 0
        for planner in curves.planners():
            runs = curves.select(planner, group)
            if not runs:
                continue
            n = len(runs)
            counts = [sum(solved_within(r, float(b)) for r in runs) for b in budgets]
            rate = np.array(counts) / n
            band = np.array([wilson_interval(k, n) for k in counts])
            colour = colours.get(planner)
            ax.step(budgets, rate, where="post", color=colour, lw=1.8,
                    ls=styles.get(planner, "-"), label=labels.get(planner, planner))  # fmt: skip
            ax.fill_between(budgets, band[:, 0], band[:, 1], step="post", color=colour,
                            alpha=0.15, lw=0)  # fmt: skip
        ax.set_xscale("log")
        for b in curves.budgets:
            ax.axvline(b, color="black", lw=0.5, alpha=0.3)
        ax.set_ylim(0.0, 1.05)
        ax.set_xlabel("time budget (s)")
        ax.set_ylabel("share of runs solved (Wilson 95 % band)")
        title = "the paper's scenes" if group == "paper" else "the hard scenes"
        ax.set_title(f"{title}: {len(scenes)} scene{'s' if len(scenes) != 1 else ''}, "
                     f"{n} runs per planner", fontsize=10)  # fmt: skip
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    return fig
