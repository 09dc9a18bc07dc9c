"""Tests of soibag.sim.camera: the simulated RGB-D camera.

References: the closed-form pinhole projection, exact tube geometry (distance to the rim's
polyline), a brute-force per-pixel ray caster written independently (Möller–Trumbore
triangles, cylinders and spheres), and the configured noise statistics.
"""

from __future__ import annotations

import re
import zlib
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from helpers import no_soibag_warning
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from soibag.errors import UnitsWarning
from soibag.hardware.protocols import CameraIntrinsics, DepthCamera, RGBDFrame
from soibag.sim.camera import (
    LABEL_BACKGROUND,
    LABEL_GRIPPER,
    LABEL_OBJECT,
    LABEL_RIM,
    LABEL_TABLE,
    SimCameraOptions,
    SimDepthCamera,
    top_down_camera_pose,
)

NOISELESS = {"depth_noise": 0.0, "dropout": 0.0, "outliers": 0.0}


class StandIn:
    """The minimal simulator interface the camera needs."""

    def __init__(self, rim: np.ndarray, poses: np.ndarray | None = None, obj: object = None):
        self._rim = np.asarray(rim, dtype=float)
        if poses is None:
            poses = np.zeros(12)
            poses[0:3] = self._rim[0] + [0.0, 0.0, 0.03]
            poses[6:9] = self._rim[len(self._rim) // 2] + [0.0, 0.0, 0.03]
        self._poses = np.asarray(poses, dtype=float)
        self.obj = obj

    def rim(self) -> np.ndarray:
        return self._rim.copy()

    def poses(self) -> np.ndarray:
        return self._poses.copy()


def circle(radius: float, z: float, n: int = 64, centre: tuple[float, float] = (0.0, 0.0)):
    th = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.column_stack(
        [centre[0] + radius * np.cos(th), centre[1] + radius * np.sin(th), np.full(n, z)]
    )


def closed_form_projection(T_world_camera, K, p):
    """Independent pinhole projection: world point -> (u, v, Z)."""
    Tinv = np.linalg.inv(T_world_camera)
    pc = Tinv[:3, :3] @ p + Tinv[:3, 3]
    uvw = K @ pc
    return uvw[0] / uvw[2], uvw[1] / uvw[2], pc[2]


def seg_distance(points, ring):
    """Distance of each point (N,3) to the closed polyline ``ring`` (n,3)."""
    A = ring
    B = np.roll(ring, -1, axis=0)
    best = np.full(len(points), np.inf)
    for a, b in zip(A, B, strict=True):
        ab = b - a
        s = np.clip(((points - a) @ ab) / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (a + s[:, None] * ab), axis=1))
    return best


def deproject(frame: RGBDFrame, mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    z = frame.depth[v, u].astype(float)
    k = frame.intrinsics
    pc = np.column_stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])
    T = frame.T_world_camera
    return pc @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------------------------
# Brute-force reference renderer (one python iteration per pixel)
# --------------------------------------------------------------------------------------------


def brute_force_render(T_world_camera, K, width, height, ring, r, triangles_by_label):
    Tinv = np.linalg.inv(T_world_camera)
    ring_c = ring @ Tinv[:3, :3].T + Tinv[:3, 3]
    A = ring_c
    B = np.roll(ring_c, -1, axis=0)
    L = np.linalg.norm(B - A, axis=1)
    axis = (B - A) / L[:, None]
    tris = []
    labels_of = []
    for lab, tri in triangles_by_label.items():
        tc = tri.reshape(-1, 3) @ Tinv[:3, :3].T + Tinv[:3, 3]
        tris.append(tc.reshape(-1, 3, 3))
        labels_of.append(np.full(len(tri), lab))
    tri_c = np.concatenate(tris) if tris else np.zeros((0, 3, 3))
    tri_lab = np.concatenate(labels_of) if labels_of else np.zeros(0, int)
    e1 = tri_c[:, 1] - tri_c[:, 0]
    e2 = tri_c[:, 2] - tri_c[:, 0]
    depth = np.zeros((height, width))
    label = np.zeros((height, width), dtype=int)
    for v in range(height):
        for u in range(width):
            d = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
            best, best_lab = np.inf, LABEL_BACKGROUND
            # spheres at the nodes
            dc = ring_c @ d
            disc = dc**2 - (d @ d) * (np.einsum("ij,ij->i", ring_c, ring_c) - r * r)
            ok = disc >= 0
            if np.any(ok):
                t = (dc[ok] - np.sqrt(disc[ok])) / (d @ d)
                t = t[t > 0]
                if t.size and t.min() < best:
                    best, best_lab = t.min(), LABEL_RIM
            # cylinder bodies, in each segment's perpendicular plane
            dpar = axis @ d
            dperp = d[None, :] - dpar[:, None] * axis
            m = -A - np.einsum("ij,ij->i", -A, axis)[:, None] * axis
            qa = np.einsum("ij,ij->i", dperp, dperp)
            qb = np.einsum("ij,ij->i", m, dperp)
            qc = np.einsum("ij,ij->i", m, m) - r * r
            disc = qb**2 - qa * qc
            ok = (disc >= 0) & (qa > 1e-15)
            if np.any(ok):
                t = (-qb[ok] - np.sqrt(disc[ok])) / qa[ok]
                s = np.einsum("ij,ij->i", t[:, None] * d - A[ok], axis[ok])
                good = (t > 0) & (s >= 0) & (s <= L[ok])
                if np.any(good) and t[good].min() < best:
                    best, best_lab = t[good].min(), LABEL_RIM
            # triangles (Möller–Trumbore, both sides)
            if len(tri_c):
                pvec = np.cross(d, e2)
                det = np.einsum("ij,ij->i", e1, pvec)
                okd = np.abs(det) > 1e-14
                inv = np.where(okd, 1.0 / np.where(okd, det, 1.0), 0.0)
                tvec = -tri_c[:, 0]
                bu = np.einsum("ij,ij->i", tvec, pvec) * inv
                qvec = np.cross(tvec, e1)
                bv = (qvec @ d) * inv
                t = np.einsum("ij,ij->i", e2, qvec) * inv
                hit = okd & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0)
                if np.any(hit):
                    k = np.flatnonzero(hit)[np.argmin(t[hit])]
                    if t[k] < best:
                        best, best_lab = t[k], tri_lab[k]
            if np.isfinite(best):
                depth[v, u] = best
                label[v, u] = best_lab
    return depth, label


def gripper_triangles(poses, size, offset):
    tris = []
    for k in (0, 6):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(poses[k + 3 : k + 6]).as_matrix()
        T[:3, 3] = poses[k : k + 3]
        T = T @ trimesh.transformations.translation_matrix(offset)
        box = trimesh.creation.box(extents=size, transform=T)
        tris.append(np.asarray(box.triangles))
    return np.concatenate(tris)


# --------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------


def test_is_a_depth_camera_and_frame_is_well_formed():
    cam = SimDepthCamera(StandIn(circle(0.1, 0.3)), rng=0)
    assert isinstance(cam, DepthCamera)
    f = cam.capture()
    assert isinstance(f, RGBDFrame)
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
    k = f.intrinsics
    assert (k.width, k.height) == (640, 480)
    assert k.fx == pytest.approx(390.0) and k.cx == pytest.approx(319.5)
    # default: looking straight down from 1.40 m above the rim's centroid
    np.testing.assert_allclose(f.T_world_camera, top_down_camera_pose([0, 0, 1.40]), atol=1e-12)
    np.testing.assert_allclose(f.T_world_camera[:3, :3] @ [0, 0, 1], [0, 0, -1])


def test_projection_matches_closed_form():
    rng = np.random.default_rng(3)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([2.9, 0.3, -0.2]).as_matrix()
    T[:3, 3] = [0.1, -0.05, 1.3]
    cam = SimDepthCamera(StandIn(circle(0.1, 0.3)), T_world_camera=T, fx=400.0, fy=380.0)
    pts = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.6], size=(50, 3))
    uv, z = cam.project(pts)
    for p, (u, v), zz in zip(pts, uv, z, strict=True):
        eu, ev, ez = closed_form_projection(T, cam.intrinsics.matrix, p)
        assert u == pytest.approx(eu, abs=1e-9) and v == pytest.approx(ev, abs=1e-9)
        assert zz == pytest.approx(ez, abs=1e-12)


@settings(max_examples=15, deadline=None)
@given(
    px=st.floats(-0.15, 0.15),
    py=st.floats(-0.15, 0.15),
    pz=st.floats(0.1, 0.6),
    tilt=st.floats(0.0, 0.4),
    yaw=st.floats(-np.pi, np.pi),
)
def test_rendered_point_lands_on_predicted_pixel(px, py, pz, tilt, yaw):
    # A tiny ring (0.5 mm) around p, drawn as a 3 mm tube: a blob centred on p's pixel.
    p = np.array([px, py, pz])
    T = top_down_camera_pose([0.0, 0.0, 1.4])
    R_tilt = Rotation.from_rotvec([tilt * np.cos(yaw), tilt * np.sin(yaw), 0.0]).as_matrix()
    T[:3, :3] = R_tilt @ T[:3, :3]
    ring = p + circle(0.0005, 0.0, n=12)
    cam = SimDepthCamera(
        StandIn(ring), T_world_camera=T, tube_radius=0.003, render_grippers=False, **NOISELESS
    )
    rend = cam.render()
    eu, ev, ez = closed_form_projection(T, cam.intrinsics.matrix, p)
    if not (3 <= eu <= 636 and 3 <= ev <= 476):
        return  # off-screen (tilted camera); nothing to check
    iu, iv = round(eu), round(ev)
    assert rend.labels[iv, iu] == LABEL_RIM
    mask = rend.labels == LABEL_RIM
    vv, uu = np.nonzero(mask)
    assert abs(uu.mean() - eu) < 0.5 and abs(vv.mean() - ev) < 0.5
    # the front of a 3 mm blob around p
    assert ez - 0.0035 <= rend.frame.depth[iv, iu] <= ez
    g = rend.frame.color[iv, iu].astype(int)
    assert g[1] > g[0] + 40 and g[1] > g[2] + 40  # green


def test_tube_depth_matches_geometry():
    ring = circle(0.12, 0.3) + np.column_stack(
        [np.zeros(64), np.zeros(64), 0.02 * np.sin(2 * np.linspace(0, 2 * np.pi, 64))]
    )
    r = 0.004
    cam = SimDepthCamera(StandIn(ring), tube_radius=r, render_grippers=False, **NOISELESS)
    rend = cam.render()
    mask = rend.labels == LABEL_RIM
    assert mask.sum() > 500
    pts = deproject(rend.frame, mask)
    dist = seg_distance(pts, ring)
    # every rim pixel sees a point on the tube's surface (float32 depth: ~0.1 µm at 1 m)
    np.testing.assert_allclose(dist, r, atol=2e-5)
    # the pixel over each node sees the tube's top, within the tube radius of Z - r
    uv, z = cam.project(ring)
    iu, iv = np.rint(uv).astype(int).T
    d = rend.frame.depth[iv, iu]
    assert np.all(rend.labels[iv, iu] == LABEL_RIM)
    assert np.all(np.abs(d - (z - r)) < r)
    # the colour is a Lambert-shaded green
    col = rend.frame.color[mask].astype(int)
    assert np.all(col[:, 1] > col[:, 0]) and np.all(col[:, 1] > col[:, 2])


def test_z_buffer_matches_brute_force_with_occlusion():
    # A box hangs over part of the rim; the grippers are on; a small image for the reference.
    ring = circle(0.1, 0.3, n=40)
    box = trimesh.creation.box(extents=[0.08, 0.06, 0.16])
    box.apply_translation([-0.09, 0.0, 0.48])
    obj = SimpleNamespace(mesh=box)
    poses = np.zeros(12)
    poses[0:3] = [0.0, 0.1, 0.33]
    poses[3:6] = [0.3, 0.2, 0.0]
    poses[6:9] = [0.0, -0.1, 0.33]
    sim = StandIn(ring, poses, obj)
    W, H, f = 56, 44, 190.0
    size, offset = (0.03, 0.04, 0.08), (0.0, 0.0, 0.02)
    cam = SimDepthCamera(
        sim,
        width=W,
        height=H,
        fx=f,
        fy=f,
        tube_radius=0.01,
        gripper_size=size,
        gripper_offset=offset,
        **NOISELESS,
    )
    rend = cam.render()
    T = cam.T_world_camera
    ref_depth, ref_label = brute_force_render(
        T,
        cam.intrinsics.matrix,
        W,
        H,
        ring,
        0.01,
        {
            LABEL_OBJECT: np.asarray(box.triangles),
            LABEL_GRIPPER: gripper_triangles(poses, size, offset),
        },
    )
    labels = rend.labels
    for lab in (LABEL_RIM, LABEL_OBJECT, LABEL_GRIPPER):
        assert np.any(ref_label == lab)
    mismatch = labels != ref_label
    assert mismatch.sum() <= 2, np.argwhere(mismatch)
    same = ~mismatch & (ref_label != LABEL_BACKGROUND)
    np.testing.assert_allclose(rend.clean_depth[same], ref_depth[same], rtol=1e-6, atol=1e-6)
    # the box occludes the rim below it: the rim's nodes under the box are not seen
    under = np.flatnonzero((np.abs(ring[:, 0] + 0.09) < 0.035) & (np.abs(ring[:, 1]) < 0.025))
    assert under.size >= 2
    uv, _ = cam.project(ring[under])
    iu, iv = np.rint(uv).astype(int).T
    assert np.all(labels[iv, iu] == LABEL_OBJECT)
    np.testing.assert_allclose(rend.clean_depth[iv, iu], 1.40 - 0.56, atol=1e-5)


@pytest.mark.parametrize(
    "name",
    [
        "coffee_box",
        "canned_pineapple",
        "grapefruit",
        "triangular_prism",
        "milk_carton",
        "water_bottle",
    ],
)
def test_catalogue_objects_match_brute_force_with_tilted_camera(name):
    from soibag.objects import catalogue

    obj = catalogue()[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    # a wobbly rim just below the object, partly hidden behind it from a tilted camera
    th = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
    rad = 0.09 + 0.01 * np.sin(3 * th + rng.uniform(0, 6))
    ring = np.column_stack([rad * np.cos(th), 0.8 * rad * np.sin(th), 0.37 + 0.02 * np.cos(th)])
    poses = np.zeros(12)
    poses[0:3] = ring[0] + [0, 0, 0.03]
    poses[3:6] = rng.uniform(-0.4, 0.4, 3)
    poses[6:9] = ring[16] + [0, 0, 0.03]
    poses[9:12] = rng.uniform(-0.4, 0.4, 3)
    T = top_down_camera_pose([0.0, 0.0, 0.0])
    R = Rotation.from_rotvec([0.35, -0.2, 0.5]).as_matrix() @ T[:3, :3]
    T[:3, :3] = R
    T[:3, 3] = [0.0, 0.0, 0.45] - 0.8 * R[:, 2]  # 0.8 m from the object, looking at it
    W, H, f = 48, 36, 120.0
    size, offset = (0.03, 0.04, 0.08), (0.0, 0.0, 0.02)
    cam = SimDepthCamera(
        StandIn(ring, poses, obj),
        T_world_camera=T,
        width=W,
        height=H,
        fx=f,
        fy=f * 1.05,
        tube_radius=0.006,
        gripper_size=size,
        gripper_offset=offset,
        **NOISELESS,
    )
    rend = cam.render()
    ref_depth, ref_label = brute_force_render(
        T,
        cam.intrinsics.matrix,
        W,
        H,
        ring,
        0.006,
        {
            LABEL_OBJECT: np.asarray(obj.mesh.triangles),
            LABEL_GRIPPER: gripper_triangles(poses, size, offset),
        },
    )
    assert np.sum(ref_label == LABEL_OBJECT) > 30 and np.sum(ref_label == LABEL_RIM) > 10
    mismatch = rend.labels != ref_label
    assert mismatch.sum() <= 2, np.argwhere(mismatch)
    same = ~mismatch & (ref_label != LABEL_BACKGROUND)
    np.testing.assert_allclose(rend.clean_depth[same], ref_depth[same], rtol=1e-6, atol=1e-6)


def test_wide_field_of_view_matches_brute_force():
    # Off-axis tubes project stretched (up to 1/cos² of the angle): the footprint must hold.
    ring = circle(0.42, 0.7, n=24) + np.column_stack(
        [np.zeros(24), np.zeros(24), 0.1 * np.sin(np.linspace(0, 4 * np.pi, 24, endpoint=False))]
    )
    W, H, f = 120, 90, 33.0
    cam = SimDepthCamera(
        StandIn(ring),
        T_world_camera=top_down_camera_pose([0.0, 0.0, 1.0]),
        width=W,
        height=H,
        fx=f,
        fy=f,
        tube_radius=0.05,
        render_grippers=False,
        min_depth=0.05,
        **NOISELESS,
    )
    rend = cam.render()
    ref_depth, ref_label = brute_force_render(
        cam.T_world_camera, cam.intrinsics.matrix, W, H, ring, 0.05, {}
    )
    assert np.sum(ref_label == LABEL_RIM) > 100
    mismatch = rend.labels != ref_label
    assert mismatch.sum() <= 2, np.argwhere(mismatch)
    same = ~mismatch & (ref_label != LABEL_BACKGROUND)
    np.testing.assert_allclose(rend.clean_depth[same], ref_depth[same], rtol=1e-6, atol=1e-6)


def test_grippers_occlude_the_clamped_rim_in_grey():
    ring = circle(0.11, 0.3)
    cam = SimDepthCamera(StandIn(ring), **NOISELESS)
    rend = cam.render()
    uv, _ = cam.project(ring[[0, 32]])
    iu, iv = np.rint(uv).astype(int).T
    assert np.all(rend.labels[iv, iu] == LABEL_GRIPPER)
    col = rend.frame.color[rend.labels == LABEL_GRIPPER].astype(int)
    assert np.all(np.ptp(col, axis=1) <= 10)  # grey, not green
    off = SimDepthCamera(StandIn(ring), render_grippers=False, **NOISELESS).render()
    assert np.all(off.labels[iv, iu] == LABEL_RIM)
    assert not np.any(off.labels == LABEL_GRIPPER)


def test_depth_noise_statistics_on_flat_table():
    ring = circle(0.05, 0.3)
    sigma1 = 0.002
    cam = SimDepthCamera(
        StandIn(ring),
        rng=11,
        background="table",
        table_height=0.0,
        depth_noise=sigma1,
        dropout=0.0,
        outliers=0.0,
        render_grippers=False,
    )
    f = cam.render()
    patch = f.frame.depth[20:140, 20:160].astype(float)  # table only
    assert np.all(f.labels[20:140, 20:160] == LABEL_TABLE)
    z = 1.40
    assert patch.std() == pytest.approx(sigma1 * z * z, rel=0.02)  # ~3.6 standard errors
    assert patch.mean() == pytest.approx(z, abs=4 * sigma1 * z * z / np.sqrt(patch.size))
    np.testing.assert_allclose(f.clean_depth[20:140, 20:160], z, atol=1e-6)


def test_dropout_and_outliers_fractions():
    cam = SimDepthCamera(
        StandIn(circle(0.05, 0.3)),
        rng=5,
        background="table",
        depth_noise=0.0,
        dropout=0.1,
        outliers=0.01,
        render_grippers=False,
    )
    f = cam.render()
    n = f.frame.depth.size
    zero = (f.frame.depth == 0).mean()
    assert zero == pytest.approx(0.1 * (1 - 0.01), abs=0.006)
    off = (f.frame.depth > 0) & (np.abs(f.frame.depth - f.clean_depth) > 1e-4)
    assert off.sum() == pytest.approx(0.01 * n * 0.9, rel=0.15)
    assert f.frame.depth.max() <= cam.options.max_depth
    # no reading behind the scene without a table
    bg = SimDepthCamera(StandIn(circle(0.05, 0.3)), **NOISELESS).render()
    assert np.all(bg.frame.depth[bg.labels == LABEL_BACKGROUND] == 0.0)


def test_deterministic_per_seed_and_clock():
    sim = StandIn(circle(0.1, 0.3))
    a = SimDepthCamera(sim, rng=7, background="table", dropout=0.02, outliers=0.01)
    b = SimDepthCamera(sim, rng=7, background="table", dropout=0.02, outliers=0.01)
    c = SimDepthCamera(sim, rng=8, background="table", dropout=0.02, outliers=0.01)
    fa = [a.capture() for _ in range(2)]
    fb = [b.capture() for _ in range(2)]
    fc = c.capture()
    for x, y in zip(fa, fb, strict=True):
        np.testing.assert_array_equal(x.depth, y.depth)
        np.testing.assert_array_equal(x.color, y.color)
        assert x.stamp == y.stamp
    assert not np.array_equal(fa[0].depth, fc.depth)
    assert not np.array_equal(fa[0].depth, fa[1].depth)  # fresh noise per frame
    assert fa[1].stamp - fa[0].stamp == pytest.approx(1.0 / 30.0)
    ticks = iter([5.0, 5.25])
    d = SimDepthCamera(sim, clock=lambda: next(ticks))
    assert [d.capture().stamp for _ in range(2)] == [5.0, 5.25]


def test_object_cache_follows_the_mesh():
    ring = circle(0.1, 0.3)
    box = trimesh.creation.box(extents=[0.05, 0.05, 0.1])
    box.apply_translation([0.0, 0.0, 0.45])
    sim = StandIn(ring, obj=SimpleNamespace(mesh=box))
    cam = SimDepthCamera(sim, T_world_camera=top_down_camera_pose([0, 0, 1.4]), **NOISELESS)
    d0 = cam.render().clean_depth[240, 320]
    assert d0 == pytest.approx(1.4 - 0.5, abs=1e-5)
    box.apply_translation([0.0, 0.0, 0.1])  # the mesh moved: re-rendered
    assert cam.render().clean_depth[240, 320] == pytest.approx(1.4 - 0.6, abs=1e-5)
    sim.obj = None
    assert cam.render().labels[240, 320] == LABEL_BACKGROUND


def test_with_bag_rim_sim_and_rim_cloud():
    from soibag.objects import catalogue
    from soibag.perception import rim_cloud
    from soibag.sim import BagRimSim

    sim = BagRimSim(obj=catalogue()["coffee_box"])
    cam = SimDepthCamera(sim, rng=0)
    rend = cam.render()
    assert np.any(rend.labels == LABEL_OBJECT) and np.any(rend.labels == LABEL_GRIPPER)
    np.testing.assert_allclose(rend.frame.T_world_camera[:3, 3], [0.0, 0.0, 1.40], atol=1e-9)
    cloud = rim_cloud(rend.frame)
    assert len(cloud) > 200
    dist = seg_distance(cloud, sim.rim())
    # noise at ~1.1 m is ~2 mm; the odd outlier pixel may land far away
    assert np.mean(dist < 0.004 + 0.008) > 0.98


@pytest.mark.parametrize(
    "options, exc",
    [
        ({"depth_noise": -0.001}, ValueError),
        ({"depth_noise": float("nan")}, ValueError),
        ({"T_world_camera": np.eye(3)}, ValueError),
        ({"T_world_camera": np.diag([1.0, 1.0, 2.0, 1.0])}, ValueError),
        ({"T_world_camera": np.diag([1.0, 1.0, -1.0, 1.0])}, ValueError),
        ({"fx": 0.0}, ValueError),
        ({"fy": -390.0}, ValueError),
        ({"width": 0}, ValueError),
        ({"tube_radius": 0.0}, ValueError),
        ({"dropout": 1.5}, ValueError),
        ({"outliers": -0.1}, ValueError),
        ({"background": "wall"}, ValueError),
        ({"min_depth": 2.0, "max_depth": 1.0}, ValueError),
        ({"gripper_size": (0.1, -0.1, 0.1)}, ValueError),
        ({"rim_color": (0, 300, 0)}, ValueError),
        ({"light_direction": (0, 0, 0)}, ValueError),
        ({"fps": 0.0}, ValueError),
        ({"intrinsics": (640, 480, 390, 390, 320, 240)}, TypeError),
        ({"clock": 3.0}, TypeError),
        ({"exposure": 1.0}, TypeError),
    ],
)
def test_bad_options(options, exc):
    with pytest.raises(exc):
        SimDepthCamera(StandIn(circle(0.1, 0.3)), **options)


def test_bad_intrinsics_and_sim():
    with pytest.raises(ValueError, match="focal"):
        SimDepthCamera(
            StandIn(circle(0.1, 0.3)), intrinsics=CameraIntrinsics(64, 48, -1.0, 1.0, 32, 24)
        )
    with pytest.raises(TypeError, match="rim"):
        SimDepthCamera(SimpleNamespace(poses=lambda: np.zeros(12)))
    with pytest.raises(TypeError, match="rng"):
        SimDepthCamera(StandIn(circle(0.1, 0.3)), rng="seed")
    bad = circle(0.1, 0.3)
    cam = SimDepthCamera(StandIn(bad))
    bad[3, 2] = np.nan
    cam._sim = StandIn(bad)  # the simulator's state turned NaN
    with pytest.raises(ValueError, match="NaN"):
        cam.capture()
    cam2 = SimDepthCamera(StandIn(circle(0.1, 0.3), poses=np.zeros(11)))
    with pytest.raises(ValueError, match="poses"):
        cam2.capture()
    cam3 = SimDepthCamera(
        StandIn(circle(0.1, 0.3), obj=SimpleNamespace(mesh=None)),
        T_world_camera=np.eye(4),
    )
    with pytest.raises(TypeError, match="mesh"):
        cam3.capture()
    with pytest.raises(TypeError, match="mesh"):
        SimDepthCamera(StandIn(circle(0.1, 0.3), obj=SimpleNamespace(mesh=None)))
    nan_mesh = SimpleNamespace(vertices=np.full((4, 3), np.nan), faces=np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="vertices"):
        SimDepthCamera(StandIn(circle(0.1, 0.3), obj=SimpleNamespace(mesh=nan_mesh)))
    bad_faces = SimpleNamespace(vertices=np.eye(3), faces=np.array([[0, 1, 7]]))
    cam4 = SimDepthCamera(
        StandIn(circle(0.1, 0.3), obj=SimpleNamespace(mesh=bad_faces)), T_world_camera=np.eye(4)
    )
    with pytest.raises(ValueError, match="faces"):
        cam4.capture()


def test_bad_projection_pose_and_rim_input():
    cam = SimDepthCamera(StandIn(circle(0.1, 0.3)), **NOISELESS)
    with pytest.raises(ValueError, match="points"):
        cam.project(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="points"):
        cam.project(np.array([[0.0, np.nan, 0.3]]))
    with pytest.raises(ValueError, match="points"):
        cam.project(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="position"):
        top_down_camera_pose([0.0, 0.0])
    with pytest.raises(ValueError, match="position"):
        top_down_camera_pose([0.0, np.inf, 1.0])
    # a point on the optical centre's plane has no pixel: uv is set to 0, z reports it
    uv, z = cam.project(np.array([[0.3, 0.2, 1.40]]))
    assert z[0] == pytest.approx(0.0, abs=1e-12) and np.all(np.isfinite(uv))
    # a "rim" of two nodes is no ring
    cam._sim = StandIn(circle(0.1, 0.3)[:2])
    with pytest.raises(ValueError, match=r"sim\.rim"):
        cam.capture()


def test_custom_intrinsics_and_pose_are_used():
    intr = CameraIntrinsics(320, 240, 200.0, 210.0, 150.0, 130.0)
    T = top_down_camera_pose([0.05, 0.0, 1.0])
    cam = SimDepthCamera(StandIn(circle(0.1, 0.3)), intrinsics=intr, T_world_camera=T)
    f = cam.capture()
    assert f.intrinsics == intr and f.depth.shape == (240, 320)
    np.testing.assert_allclose(f.T_world_camera, T)


def test_benchmark_smoke():
    from soibag.benchmarks.sim_camera import run

    report = run(quick=True)
    for row in ("capture", "reference", "rim_cloud"):
        assert row in report
    # what it measured: faster than the reference, the same image, points on the rim
    cold, warm = (float(v) for v in re.search(
        r"over the reference: ([\d.]+)× cold, ([\d.]+)× warm", report).groups())
    assert cold > 1.0 and warm > 1.0
    assert re.search(r"agreement: 0 of \d+ pixels labelled differently", report)
    p95 = float(re.search(r"95th percentile ([\d.]+) mm", report).group(1))
    assert p95 < 10.0  # within the tube radius plus pixel quantisation


def test_failed_composite_leaves_the_cache_clean(monkeypatch: pytest.MonkeyPatch) -> None:
    import soibag.sim.camera as camera_module

    T = top_down_camera_pose([0.0, 0.0, 1.4])
    cam = SimDepthCamera(
        StandIn(circle(0.1, 0.3)), T_world_camera=T, render_grippers=False, **NOISELESS
    )
    lower = StandIn(circle(0.1 * 1.2 / 1.1, 0.2))  # the same pixels, farther away
    expected = SimDepthCamera(lower, T_world_camera=T, render_grippers=False, **NOISELESS)
    real = camera_module._composite

    def failing(layers, zbuf, color, labels):  # type: ignore[no-untyped-def]
        real(layers, zbuf, color, labels)
        raise MemoryError("simulated")

    monkeypatch.setattr(camera_module, "_composite", failing)
    with pytest.raises(MemoryError):
        cam.render()
    monkeypatch.setattr(camera_module, "_composite", real)
    cam._sim = lower  # a stale z-buffer would hide the farther rim behind the old one
    np.testing.assert_array_equal(cam.render().clean_depth, expected.render().clean_depth)


def test_lengths_in_millimetres_warn() -> None:
    with no_soibag_warning():
        SimCameraOptions()
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 1400.0]  # the camera height in mm
    with pytest.warns(UnitsWarning) as rec:
        SimCameraOptions(tube_radius=4.0, T_world_camera=T)
    text = "\n".join(str(w.message) for w in rec)
    assert "tube_radius = 4 m" in text and "T_world_camera" in text
    assert "millimetres" in text


def test_render_repr_is_one_line() -> None:
    from soibag.sim import BagRimSim

    rend = SimDepthCamera(BagRimSim(), rng=0).render()
    text = repr(rend)
    assert text.startswith("SimRender(frame=RGBDFrame(...), labels=array(480, 640)")
    assert "\n" not in text


# -- any rim source: StaticRim over a synthetic curve, box occluders; the pose helper -------


def test_look_at_and_top_down_pose() -> None:
    from soibag.sim.camera import look_at, top_down_camera_pose

    T = look_at((0.0, -0.4, 1.0), (0.0, 0.0, 0.45))
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    view = np.array([0.0, 0.4, -0.55]) / np.linalg.norm([0.0, 0.4, -0.55])
    np.testing.assert_allclose(R[:, 2], view, atol=1e-12)
    assert R[2, 1] < 0.0  # image "down" points downwards in the world
    np.testing.assert_allclose(T[:3, 3], [0.0, -0.4, 1.0])
    # the top-down preset, by hand: x = +x, y = -y, z = -z
    np.testing.assert_allclose(top_down_camera_pose([0.1, 0.2, 1.4])[:3, :3],
                               np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    with pytest.raises(ValueError, match="coincide"):
        look_at((0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="parallel"):
        look_at((0, 0, 1), (0, 0, 0))


def test_static_rim_of_a_curve_projects_onto_green_pixels() -> None:
    from helpers import render_curve

    from soibag.sim.camera import look_at
    from soibag.synthetic import RimCurve

    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    intr = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    T = look_at((0.0, -0.4, 1.0), (0.0, 0.0, 0.45))
    frame = render_curve(curve, intr, T, tube_radius=0.006)
    assert frame.color.shape == (120, 160, 3)
    green = (frame.color[..., 1] > frame.color[..., 0] + 40) & (
        frame.color[..., 1] > frame.color[..., 2] + 40
    )
    assert green.sum() > 200
    # every node of the rim projects onto (or next to) a green pixel at about its depth
    pc = (curve.nodes(40) - T[:3, 3]) @ T[:3, :3]
    u = np.round(150.0 * pc[:, 0] / pc[:, 2] + 79.5).astype(int)
    v = np.round(150.0 * pc[:, 1] / pc[:, 2] + 59.5).astype(int)
    for ui, vi, zi in zip(u, v, pc[:, 2], strict=True):
        win = green[vi - 2 : vi + 3, ui - 2 : ui + 3]
        assert win.any()
        dz = frame.depth[vi - 2 : vi + 3, ui - 2 : ui + 3][win]
        assert np.min(np.abs(dz - zi)) < 0.01
    # the table is behind the rim
    assert np.median(frame.depth[~green]) > np.median(frame.depth[green])


def test_static_rim_occluder_hides_the_rim() -> None:
    from helpers import box_between, render_curve

    from soibag.sim.camera import StaticRim
    from soibag.synthetic import RimCurve

    curve = RimCurve(center=np.array([0.0, 0.0, 0.45]))
    a = render_curve(curve)
    b = render_curve(curve, occluders=[box_between([-0.3, -0.3, 0.6], [0.3, 0.3, 0.62])])
    ga = (a.color[..., 1] > 100) & (a.color[..., 0] < 100)
    gb = (b.color[..., 1] > 100) & (b.color[..., 0] < 100)
    assert ga.sum() > 100 and gb.sum() == 0
    src = StaticRim(curve.nodes(50), occluders=[box_between([0, 0, 0], [1, 1, 1])])
    assert src.obj is not None and src.obj.mesh.faces.shape == (12, 3)
    np.testing.assert_array_equal(src.poses(), np.zeros(12))
    with pytest.raises(TypeError, match="occluders"):
        StaticRim(curve.nodes(50), occluders=[(0, 0, 0)])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="poses"):
        StaticRim(curve.nodes(50), poses=np.zeros(6))
    with pytest.raises(ValueError, match="x"):
        StaticRim(np.full((5, 3), np.nan))


def test_side_camera_pose_by_hand() -> None:
    from soibag.sim.camera import look_at, side_camera_pose

    target = np.array([0.02, -0.01, 0.25])
    # azimuth 0, elevation 30 deg, 0.7 m: the eye at target + 0.7 (cos 30, 0, sin 30)
    T = side_camera_pose(target, azimuth=0.0, elevation=np.pi / 6, distance=0.7)
    eye = target + 0.7 * np.array([np.sqrt(3) / 2, 0.0, 0.5])
    np.testing.assert_allclose(T[:3, 3], eye, atol=1e-12)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the optical axis points from the eye to the target; image x is horizontal (+y, to
    # the right of a camera looking along -x), image "down" points downwards in the world
    np.testing.assert_allclose(R[:, 2], [-np.sqrt(3) / 2, 0.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0.5, 0.0, -np.sqrt(3) / 2], atol=1e-12)
    # azimuth turns the eye about +z around the target; the distance is kept
    T2 = side_camera_pose(target, azimuth=np.pi / 2, elevation=-0.2, distance=0.5)
    np.testing.assert_allclose(
        T2[:3, 3], target + 0.5 * np.array([0.0, np.cos(0.2), -np.sin(0.2)]), atol=1e-12
    )
    np.testing.assert_allclose(T2, look_at(T2[:3, 3], target), atol=1e-12)
    # the defaults: diagonal, 15 deg up, 0.7 m away; the target projects to the image centre
    T3 = side_camera_pose(target)
    d = T3[:3, 3] - target
    assert np.linalg.norm(d) == pytest.approx(0.7)
    assert np.degrees(np.arcsin(d[2] / 0.7)) == pytest.approx(15.0)
    assert np.degrees(np.arctan2(d[1], d[0])) == pytest.approx(45.0)
    cam = SimDepthCamera(StandIn(circle(0.1, 0.25)), T_world_camera=T3)
    uv, z = cam.project(target[None])
    np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-9)
    assert z[0] == pytest.approx(0.7)
    for bad in (np.pi / 2, -np.pi / 2, 2.0):
        with pytest.raises(ValueError, match="elevation"):
            side_camera_pose(target, elevation=bad)
    with pytest.raises(ValueError, match="distance"):
        side_camera_pose(target, distance=0.0)
    with pytest.raises(ValueError, match="azimuth"):
        side_camera_pose(target, azimuth=np.nan)
    with pytest.raises(ValueError, match="target"):
        side_camera_pose([0.0, 0.0])
    with pytest.raises(TypeError, match="elevation"):
        side_camera_pose(target, elevation="up")  # type: ignore[arg-type]


def test_the_scenes_obstacles_are_drawn_and_hide_the_rim_under_them() -> None:
    from soibag.geometry import Box
    from soibag.objects import catalogue
    from soibag.scene import Scene
    from soibag.sim import BagRimSim

    obj = catalogue()["coffee_box"]
    plain = BagRimSim(obj=obj)
    x = np.asarray(plain.rim())
    # a plate over the rim's +y half, between the rim and the object's bottom
    lo, hi = x.min(axis=0), x.max(axis=0)
    top = np.array([0.0, 0.5 * hi[1] + 0.02, hi[2] + 0.02])  # clear of the grasps (y = 0)
    plate = Box(center=top, size=[0.4, hi[1], 0.01])
    walled = BagRimSim(obj=obj, scene=Scene(obj, obstacles=(plate,)))
    np.testing.assert_allclose(walled.rim(), x)  # the plant is the same
    a = SimDepthCamera(plain, rng=0).render()
    b = SimDepthCamera(walled, rng=0).render()
    # the plate's pixels: object-coloured solid at the plate's depth (camera 1 m above)
    u, z = SimDepthCamera(walled, rng=0).project((top + np.array([0.0, 0.0, 0.005]))[None])
    col, row = (round(float(v)) for v in u[0])
    assert b.labels[row, col] == LABEL_OBJECT and a.labels[row, col] != LABEL_OBJECT
    assert float(b.clean_depth[row, col]) == pytest.approx(float(z[0]), abs=2e-3)
    # the rim under the plate is hidden: its +y half is gone from the image
    seen_a = np.count_nonzero(a.labels == LABEL_RIM)
    seen_b = np.count_nonzero(b.labels == LABEL_RIM)
    assert 0.3 * seen_a < seen_b < 0.7 * seen_a
    assert lo[1] < 0.0 < hi[1]
