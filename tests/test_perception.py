"""Tests of soibag.perception: HSV segmentation, deprojection, voxel downsampling."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from helpers import box_between, no_soibag_warning, render_curve
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from soibag.errors import UnitsWarning
from soibag.hardware.protocols import CameraIntrinsics, RGBDFrame
from soibag.perception import (
    DEFAULT_HSV_HIGH,
    DEFAULT_HSV_LOW,
    hsv_mask,
    node_visibility,
    rim_cloud,
    voxel_downsample,
)
from soibag.synthetic import RimCurve

GREEN = (30, 200, 60)


def _frame(
    color: np.ndarray, depth: np.ndarray, intr: CameraIntrinsics, T: np.ndarray | None = None
) -> RGBDFrame:
    return RGBDFrame(
        color=color.astype(np.uint8),
        depth=depth.astype(np.float32),
        intrinsics=intr,
        T_world_camera=np.eye(4) if T is None else T,
    )


def _reference_mask(
    rgb: np.ndarray, low: tuple[float, float, float], high: tuple[float, float, float]
) -> np.ndarray:
    out = np.zeros(rgb.shape[0], dtype=bool)
    for i, (r, g, b) in enumerate(rgb.astype(float) / 255.0):
        h, s, v = colorsys.rgb_to_hsv(r, g, b)
        h *= 360.0
        wraps = low[0] > high[0]
        hue_ok = (h >= low[0] or h <= high[0]) if wraps else (low[0] <= h <= high[0])
        out[i] = hue_ok and low[1] <= s <= high[1] and low[2] <= v <= high[2]
    return out


# ----------------------------------------------------------------------- segmentation
def test_default_range_accepts_shaded_rim_green_and_rejects_others() -> None:
    colours = [
        GREEN,
        tuple(int(c * 0.45) for c in GREEN),  # deep shading
        tuple(int(c * 0.8) for c in GREEN),
        (40, 180, 90),
        (120, 120, 120),  # grey
        (230, 190, 160),  # skin
        (150, 100, 50),  # wood
        (40, 60, 200),  # blue
        (220, 30, 30),  # red
        (255, 255, 255),
        (0, 0, 0),
        (230, 230, 40),  # yellow
    ]
    img = np.array(colours, dtype=np.uint8).reshape(1, -1, 3)
    mask = hsv_mask(img)[0]
    assert mask.tolist() == [True] * 4 + [False] * 8


def test_hsv_mask_matches_colorsys_reference() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(3000, 3), dtype=np.uint8)
    for low, high in [
        (DEFAULT_HSV_LOW, DEFAULT_HSV_HIGH),
        ((340.0, 0.3, 0.2), (20.0, 1.0, 1.0)),  # red range wrapping through 0°
        ((200.0, 0.1, 0.1), (260.0, 0.8, 0.9)),
    ]:
        got = hsv_mask(rgb.reshape(1, -1, 3), hsv_low=low, hsv_high=high)[0]
        want = _reference_mask(rgb, low, high)
        # integer thresholds may differ from the float reference on exact boundaries only
        hsv = np.array([colorsys.rgb_to_hsv(*(c / 255.0)) for c in rgb.astype(float)])
        near = (
            (np.abs(hsv[:, 1] - low[1]) < 4e-3)
            | (np.abs(hsv[:, 1] - high[1]) < 4e-3)
            | (np.abs(hsv[:, 2] - low[2]) < 4e-3)
            | (np.abs(hsv[:, 2] - high[2]) < 4e-3)
            | (np.abs(hsv[:, 0] * 360.0 - low[0]) < 1e-6)
            | (np.abs(hsv[:, 0] * 360.0 - high[0]) < 1e-6)
        )
        assert np.array_equal(got[~near], want[~near])
        assert want.sum() > 30


def _integer_reference_mask(
    rgb: np.ndarray, low: tuple[float, float, float], high: tuple[float, float, float]
) -> np.ndarray:
    """The documented integer rule, evaluated plainly on every pixel (int64, all sectors)."""
    c64 = rgb.astype(np.int64)
    r, g, b = c64[:, 0], c64[:, 1], c64[:, 2]
    mx = np.maximum(np.maximum(r, g), b)
    c = mx - np.minimum(np.minimum(r, g), b)
    ok = mx >= max(1, min(255, int(np.ceil(255.0 * low[2] - 1e-9))))
    if high[2] < 1.0:
        ok &= mx <= int(np.floor(255.0 * high[2] + 1e-9))
    ok &= 256 * c >= round(low[1] * 256.0) * mx
    if high[1] < 1.0:
        ok &= 256 * c <= round(high[1] * 256.0) * mx
    rf, gf, bf = r.astype(float), g.astype(float), b.astype(float)
    safe = np.where(c > 0, c, 1).astype(float)
    hue = np.where(
        mx == r,
        ((gf - bf) / safe) % 6.0,
        np.where(mx == g, (bf - rf) / safe + 2.0, (rf - gf) / safe + 4.0),
    )
    hue = np.where(c > 0, hue * 60.0, 0.0)
    lo, hi = low[0] % 360.0, high[0] % 360.0
    if high[0] - low[0] >= 360.0:
        hue_ok = np.ones_like(ok)
    elif lo <= hi:
        hue_ok = (hue >= lo) & (hue <= hi)
    else:
        hue_ok = (hue >= lo) | (hue <= hi)
    return ok & hue_ok


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (3, 5), (181, 200), (480, 640)])
def test_hsv_mask_equals_plain_integer_rule(shape: tuple[int, int]) -> None:
    # the blocked, pre-tested implementation must give exactly the plain rule's mask, on
    # sizes below, at and across block boundaries, for greys, saturated and dark colours
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    img = rng.integers(0, 256, size=(*shape, 3), dtype=np.uint8)
    if img.size > 30:
        img[::3, ::2] = img[::3, ::2] // 64 * 64  # exact ties between channels
        img[1::4] = rng.integers(0, 24, size=img[1::4].shape, dtype=np.uint8) + 100  # greys
    flat = img.reshape(-1, 3)
    for low, high in [
        (DEFAULT_HSV_LOW, DEFAULT_HSV_HIGH),
        ((340.0, 0.3, 0.2), (20.0, 1.0, 1.0)),
        ((200.0, 0.1, 0.1), (260.0, 0.8, 0.9)),
        ((0.0, 0.0, 0.0), (360.0, 1.0, 1.0)),  # no pre-test: every pixel a candidate
        ((0.0, 0.0, 0.5), (359.0, 0.0, 1.0)),  # greys only
        ((-30.0, 0.95, 0.01), (30.0, 1.0, 0.99)),
    ]:
        got = hsv_mask(img, hsv_low=low, hsv_high=high).reshape(-1)
        want = _integer_reference_mask(flat, low, high)
        assert np.array_equal(got, want), (shape, low, high)
    if shape == (480, 640):
        assert 0 < int(want.sum()) < flat.shape[0]


def test_segmentation_of_synthetic_image() -> None:
    h, w = 40, 60
    img = np.full((h, w, 3), 110, dtype=np.uint8)
    img[10:14, 5:50] = GREEN  # a bar of rim
    img[20:30, 20:25] = (200, 40, 40)  # a red distractor
    img[30:33, 30:40] = (10, 90, 27)  # shaded rim
    mask = hsv_mask(img)
    expected = np.zeros((h, w), dtype=bool)
    expected[10:14, 5:50] = True
    expected[30:33, 30:40] = True
    assert np.array_equal(mask, expected)


# ----------------------------------------------------------------------- deprojection
def test_deprojection_hand_computed() -> None:
    intr = CameraIntrinsics(width=20, height=16, fx=500.0, fy=400.0, cx=10.0, cy=8.0)
    color = np.zeros((16, 20, 3), dtype=np.uint8)
    depth = np.zeros((16, 20))
    # (row v, column u, depth)
    for v, u, z in [(8, 10, 1.0), (0, 0, 2.0), (15, 19, 0.5), (4, 15, 1.5)]:
        color[v, u] = GREEN
        depth[v, u] = z
    color[3, 3] = GREEN  # a rim pixel without a depth reading: no point
    pts = rim_cloud(_frame(color, depth, intr), depth_offset=0.0)
    want = np.array(
        [
            [(0 - 10) * 2.0 / 500, (0 - 8) * 2.0 / 400, 2.0],
            [(15 - 10) * 1.5 / 500, (4 - 8) * 1.5 / 400, 1.5],
            [0.0, 0.0, 1.0],
            [(19 - 10) * 0.5 / 500, (15 - 8) * 0.5 / 400, 0.5],
        ]
    )
    np.testing.assert_allclose(pts, want, atol=1e-12)
    # camera pose: world = R p + t
    rot = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = [0.1, -0.4, 0.9]
    moved = rim_cloud(_frame(color, depth, intr, T), depth_offset=0.0)
    np.testing.assert_allclose(moved, want @ rot.T + T[:3, 3], atol=1e-12)


def test_depth_range_workspace_and_stride() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    color = np.zeros((6, 8, 3), dtype=np.uint8)
    color[:] = GREEN
    depth = np.full((6, 8), 1.0)
    depth[0, 0] = 0.01  # too near
    depth[0, 1] = 9.0  # too far
    frame = _frame(color, depth, intr)
    pts = rim_cloud(frame)
    assert pts.shape == (46, 3)
    box = ((-1.0, -1.0, 0.5), (0.0, 0.0, 1.5))  # keep x <= 0 and y <= 0
    cropped = rim_cloud(frame, workspace=box)
    assert np.all(cropped[:, 0] <= 0.0) and np.all(cropped[:, 1] <= 0.0)
    assert 0 < cropped.shape[0] < pts.shape[0]
    strided = rim_cloud(frame, stride=2)
    assert strided.shape[0] == 12 - 1  # (0, 0) is too near
    u = np.round(strided[:, 0] * 100.0 / strided[:, 2] + 4.0)
    assert np.all(u % 2 == 0)


def test_depth_offset_moves_along_rays() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    color = np.zeros((6, 8, 3), dtype=np.uint8)
    color[:] = GREEN
    frame = _frame(color, np.full((6, 8), 1.0), intr)
    a = rim_cloud(frame, depth_offset=0.0)
    b = rim_cloud(frame, depth_offset=0.003)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1) - np.linalg.norm(a, axis=1), 0.003)
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-12)


def test_no_rim_visible_gives_empty_cloud() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    frame = _frame(np.full((6, 8, 3), 100), np.ones((6, 8)), intr)
    pts = rim_cloud(frame)
    assert pts.shape == (0, 3)


@pytest.fixture(scope="module")
def rendered() -> tuple[RimCurve, RGBDFrame]:
    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    return curve, render_curve(curve, tube_radius=0.005, rng=0)


def test_rim_cloud_of_rendered_frame_lies_on_the_tube(rendered: tuple[RimCurve, RGBDFrame]) -> None:
    curve, frame = rendered
    pts = rim_cloud(frame, depth_offset=0.0)
    assert pts.shape[0] > 1000
    dense = curve.points(2048)
    d = np.asarray(cKDTree(dense).query(pts)[0])
    assert np.percentile(d, 95) < 0.005 + 0.002  # tube radius + pixel quantisation
    # recentring by π r / 4 brings the mean distance to the centre line down
    centred = rim_cloud(frame, depth_offset=0.25 * np.pi * 0.005)
    dc = np.asarray(cKDTree(dense).query(centred)[0])
    assert dc.mean() < 0.75 * d.mean()


def test_coarse_search_finds_the_same_pixels(rendered: tuple[RimCurve, RGBDFrame]) -> None:
    _, frame = rendered
    full = rim_cloud(frame)
    for coarse in (2, 3):
        fast = rim_cloud(frame, coarse=coarse)
        assert fast.shape == full.shape
        np.testing.assert_allclose(np.sort(fast, axis=0), np.sort(full, axis=0))


def test_node_visibility_with_occluder() -> None:
    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    box = box_between([0.06, -0.12, 0.48], [0.2, 0.12, 0.6])
    frame = render_curve(curve, occluders=[box], rng=1)
    nodes = curve.nodes(40)
    vis = node_visibility(frame, nodes)
    # nodes under the box (x > 0.06, seen from above-front) are hidden, the far side is seen
    assert not vis[nodes[:, 0] > 0.09].any()
    assert vis[nodes[:, 0] < -0.02].all()
    behind = node_visibility(
        frame, nodes + np.array([0.0, 0.0, 5.0])
    )  # behind the camera / off image
    assert not behind.any()


# ------------------------------------------------------------------------------ voxel
def test_voxel_downsample_against_brute_force() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.1, 0.1, size=(2000, 3))
    w = rng.uniform(0.5, 2.0, size=2000)
    voxel = 0.02
    cent, counts = voxel_downsample(pts, voxel, weights=w)
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, key in enumerate(map(tuple, np.floor(pts / voxel).astype(int))):
        groups.setdefault(key, []).append(i)
    assert cent.shape[0] == len(groups)
    want = sorted(
        (tuple(np.average(pts[ix], axis=0, weights=w[ix])), float(w[ix].sum()))
        for ix in groups.values()
    )
    got = sorted((tuple(c), float(n)) for c, n in zip(cent, counts, strict=True))
    np.testing.assert_allclose([g[0] for g in got], [x[0] for x in want], atol=1e-12)
    np.testing.assert_allclose([g[1] for g in got], [x[1] for x in want], rtol=1e-12)
    c2, n2 = voxel_downsample(pts, voxel)
    assert n2.sum() == 2000 and c2.shape == cent.shape
    one, n1 = voxel_downsample(pts[:1], voxel)
    np.testing.assert_allclose(one, pts[:1]) and np.testing.assert_allclose(n1, [1.0])


# ---------------------------------------------------------------------------- bad input
def test_bad_inputs() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    with pytest.raises(ValueError):
        RGBDFrame(
            color=np.zeros((6, 8, 3), np.uint8),
            depth=np.zeros((5, 8), np.float32),
            intrinsics=intr,
            T_world_camera=np.eye(4),
        )
    with pytest.raises(ValueError):
        CameraIntrinsics(8, 6, 0.0, 100.0, 4.0, 3.0)
    with pytest.raises(ValueError):
        CameraIntrinsics(8, 6, 100.0, -1.0, 4.0, 3.0)
    frame = _frame(np.zeros((6, 8, 3)), np.ones((6, 8)), intr)
    with pytest.raises(TypeError, match="frame"):
        rim_cloud(np.zeros((6, 8, 3)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hsv_low"):
        rim_cloud(frame, hsv_low=(80.0, 1.5, 0.2))
    with pytest.raises(ValueError, match="hsv_high"):
        rim_cloud(frame, hsv_high=(80.0, 0.5))
    with pytest.raises(ValueError, match="stride"):
        rim_cloud(frame, stride=0)
    with pytest.raises(ValueError, match="coarse"):
        rim_cloud(frame, coarse=0)
    with pytest.raises(ValueError, match="max_depth"):
        rim_cloud(frame, min_depth=2.0, max_depth=1.0)
    with pytest.raises(ValueError, match="workspace"):
        rim_cloud(frame, workspace=((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="depth_offset"):
        rim_cloud(frame, depth_offset=float("nan"))
    with pytest.raises(TypeError, match="color"):
        hsv_mask(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="color"):
        hsv_mask(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="points"):
        voxel_downsample(np.zeros((0, 3)), 0.01)
    with pytest.raises(ValueError, match="points"):
        voxel_downsample(np.array([[0.0, np.nan, 0.0]]), 0.01)
    with pytest.raises(ValueError, match="voxel"):
        voxel_downsample(np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="weights"):
        voxel_downsample(np.zeros((3, 3)), 0.1, weights=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="voxel"):
        voxel_downsample(np.array([[0.0, 0.0, 0.0], [1e6, 1e6, 1e6]]), 1e-9)
    with pytest.raises(ValueError, match="nodes"):
        node_visibility(frame, np.zeros((3, 2)))


def test_depth_visibility_prior_feeds_the_tracker() -> None:
    """node_visibility → SPRTracker.update(visibility=...): hidden nodes follow the ring."""
    from soibag.spr_gmm import SPRTracker

    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    tracker = SPRTracker(40)
    first = tracker.update(rim_cloud(render_curve(curve, rng=0)))
    assert not first.lost
    moved = curve.moved(translation=(0.004, 0.002, 0.0))
    box = box_between([0.06, -0.12, 0.47], [0.2, 0.12, 0.6])
    frame = render_curve(moved, occluders=[box], rng=1)
    vis = node_visibility(frame, first.nodes)
    assert 3 <= int((~vis).sum()) < 20
    res = tracker.update(rim_cloud(frame), visibility=vis)
    assert not res.lost and np.all(res.hidden[~vis])
    dense = moved.points(4096)
    d = np.asarray(cKDTree(dense).query(res.nodes)[0])
    assert d.max() < 0.010


# ------------------------------------------------------------ depth offset, depth scale
def test_default_depth_offset_is_pi_r_over_4() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    color = np.zeros((6, 8, 3), dtype=np.uint8)
    color[:] = GREEN
    frame = _frame(color, np.full((6, 8), 1.0), intr)
    raw = np.linalg.norm(rim_cloud(frame, depth_offset=0.0), axis=1)
    for r in (0.004, 0.01):
        pushed = np.linalg.norm(rim_cloud(frame, tube_radius=r), axis=1)
        np.testing.assert_allclose(pushed - raw, 0.25 * np.pi * r, atol=1e-12)
    with pytest.raises(ValueError, match="tube_radius"):
        rim_cloud(frame, tube_radius=-0.004)


def test_pi_r_over_4_is_the_mean_visible_depth_of_a_tube() -> None:
    # independent reference: the mean of sqrt(r^2 - s^2) over s uniform in [-r, r]
    from scipy.integrate import quad

    r = 0.004
    mean = quad(lambda s: np.sqrt(r * r - s * s), -r, r)[0] / (2.0 * r)
    assert mean == pytest.approx(0.25 * np.pi * r, rel=1e-6)


def test_default_depth_offset_centres_the_cloud_on_the_sim_rim_axis() -> None:
    from soibag.frames import resample_ring
    from soibag.sim import BagRimSim, SimDepthCamera

    sim = BagRimSim(rng=0)
    cam = SimDepthCamera(sim, rng=1, render_grippers=False)  # 4 mm tube, the default
    frame = cam.capture()
    axis = resample_ring(sim.rim(), 20000)  # the ground-truth centre line
    tree = cKDTree(axis)
    eye = frame.T_world_camera[:3, 3]

    def mean_along_ray(pts: np.ndarray) -> float:
        _, i = tree.query(pts)
        ray = (pts - eye) / np.linalg.norm(pts - eye, axis=1, keepdims=True)
        return float(np.mean(np.einsum("ij,ij->i", pts - axis[i], ray)))

    raw = mean_along_ray(rim_cloud(frame, depth_offset=0.0))
    centred = mean_along_ray(rim_cloud(frame))
    assert -0.0035 < raw < -0.0025  # the near surface, about pi r / 4 in front
    assert abs(centred) < 0.0005  # on the centre line within half a millimetre
    assert abs(centred) < 0.15 * abs(raw)


def test_depth_far_beyond_range_warns_of_units() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    color = np.zeros((6, 8, 3), dtype=np.uint8)
    color[:] = GREEN
    frame = _frame(color, np.full((6, 8), 1400.0), intr)  # millimetres, as floats
    with pytest.warns(UnitsWarning, match="millimetres"):
        assert rim_cloud(frame).shape == (0, 3)


def test_integer_depth_is_refused_with_the_depth_scale() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    color = np.zeros((6, 8, 3), dtype=np.uint8)
    raw = np.full((6, 8), 1400, dtype=np.uint16)  # a RealSense z16 image
    with pytest.raises(TypeError, match="depth scale"):
        RGBDFrame(color, raw, intr, np.eye(4))  # type: ignore[arg-type]
    frame = RGBDFrame(color, raw.astype(np.float32) * 0.001, intr, np.eye(4))
    assert frame.depth.dtype == np.float32 and float(frame.depth.max()) == pytest.approx(1.4)


def test_frame_repr_is_one_line() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    frame = _frame(np.zeros((6, 8, 3)), np.ones((6, 8)), intr)
    text = repr(frame)
    assert "\n" not in text and "color=array(6, 8, 3)" in text and len(text) < 200


def test_workspace_and_tube_radius_in_millimetres_warn() -> None:
    intr = CameraIntrinsics(8, 6, 100.0, 100.0, 4.0, 3.0)
    color = np.zeros((6, 8, 3), dtype=np.uint8)
    color[:] = GREEN
    frame = _frame(color, np.full((6, 8), 1.0), intr)
    with no_soibag_warning():
        rim_cloud(frame, workspace=((-1.0, -1.0, 0.0), (1.0, 1.0, 1.5)))
    with pytest.warns(UnitsWarning, match="millimetres") as rec:
        rim_cloud(frame, workspace=((-1000.0, -1000.0, 0.0), (1000.0, 1000.0, 1500.0)))
    assert "workspace = 1500 m" in str(rec[0].message)
    with pytest.warns(UnitsWarning, match="tube_radius = 4 m"):
        rim_cloud(frame, tube_radius=4.0)
