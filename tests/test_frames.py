"""Tests of soibag.frames against closed forms and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from soibag.frames import (
    Frame,
    align_ring,
    farthest_point_sampling,
    plane_frame,
    resample_ring,
)


def random_frame(seed: int) -> Frame:
    rng = np.random.default_rng(seed)
    return Frame(Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3))


class TestFrame:
    def test_matrix_round_trip(self) -> None:
        f = random_frame(0)
        g = Frame.from_matrix(f.matrix)
        np.testing.assert_allclose(g.rotation, f.rotation)
        np.testing.assert_allclose(g.origin, f.origin)

    def test_to_from_world_inverse(self) -> None:
        f = random_frame(1)
        p = np.random.default_rng(2).normal(size=(10, 3))
        np.testing.assert_allclose(f.from_world(f.to_world(p)), p, atol=1e-12)
        # against the homogeneous matrix product
        ph = np.column_stack([p, np.ones(10)])
        np.testing.assert_allclose(f.to_world(p), (f.matrix @ ph.T).T[:, :3], atol=1e-12)
        np.testing.assert_allclose(f.inverse().to_world(p), f.from_world(p), atol=1e-12)

    def test_single_point_and_composition(self) -> None:
        a, b = random_frame(3), random_frame(4)
        p = np.array([0.1, -0.2, 0.3])
        np.testing.assert_allclose((a @ b).to_world(p), a.to_world(b.to_world(p)), atol=1e-12)
        np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-12)

    def test_immutable(self) -> None:
        f = Frame.identity()
        with pytest.raises(ValueError):
            f.origin[0] = 1.0

    @pytest.mark.parametrize(
        ("rotation", "origin"),
        [
            (np.diag([1.0, 1.0, -1.0]), np.zeros(3)),  # reflection
            (2.0 * np.eye(3), np.zeros(3)),  # not orthonormal
            (np.eye(3), np.zeros(2)),  # wrong origin shape
            (np.eye(2), np.zeros(3)),  # wrong rotation shape
            (np.eye(3), np.array([np.nan, 0.0, 0.0])),
        ],
    )
    def test_bad_input(self, rotation: np.ndarray, origin: np.ndarray) -> None:
        with pytest.raises(ValueError):
            Frame(rotation, origin)

    def test_bad_matrix(self) -> None:
        m = np.eye(4)
        m[3, 0] = 1.0
        with pytest.raises(ValueError, match="last row"):
            Frame.from_matrix(m)
        with pytest.raises(ValueError, match="points"):
            Frame.identity().to_world(np.zeros((4, 2)))
        with pytest.raises(ValueError, match="NaN"):
            Frame.identity().from_world(np.array([np.nan, 0.0, 0.0]))
        with pytest.raises(TypeError):
            Frame.identity() @ np.eye(4)  # type: ignore[operator]
        with pytest.raises(ValueError, match="points"):
            Frame.identity().to_world(np.zeros((2, 3, 3)))


class TestPlaneFrame:
    @pytest.mark.parametrize("seed", range(6))
    def test_rotated_plane_known_normal(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        rot = Rotation.random(random_state=seed).as_matrix()
        xy = rng.uniform(-0.1, 0.1, size=(30, 2))
        pts = np.column_stack([xy, np.zeros(30)]) @ rot.T + rng.normal(size=3)
        f = plane_frame(pts)
        normal = rot[:, 2] if rot[2, 2] >= 0 else -rot[:, 2]
        np.testing.assert_allclose(f.rotation[:, 2], normal, atol=1e-9)
        np.testing.assert_allclose(f.origin, pts.mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(f.rotation.T @ f.rotation, np.eye(3), atol=1e-12)
        assert np.linalg.det(f.rotation) > 0
        # all points lie in the frame's xy plane
        np.testing.assert_allclose(f.from_world(pts)[:, 2], 0.0, atol=1e-12)

    def test_normal_acute_to_up(self) -> None:
        pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
        assert plane_frame(pts).rotation[2, 2] == pytest.approx(1.0)
        assert plane_frame(pts, up=(0, 0, -1)).rotation[2, 2] == pytest.approx(-1.0)
        # vertex order does not flip the normal (the paper's cross product would)
        assert plane_frame(pts[::-1]).rotation[2, 2] == pytest.approx(1.0)

    def test_in_plane_axes_deterministic(self) -> None:
        pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
        rng = np.random.default_rng(0)
        f1 = plane_frame(pts)
        f2 = plane_frame(rng.permutation(pts))
        np.testing.assert_allclose(f1.rotation, f2.rotation)
        np.testing.assert_allclose(f1.rotation[:, 0], [1, 0, 0], atol=1e-12)

    def test_in_plane_x_axis_rule(self) -> None:
        # the x axis is world x projected onto the plane, or world y when world x is
        # within 25 degrees of the normal
        sq = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
        for tilt_deg, expect_y in ((60.0, False), (70.0, True)):
            rot = Rotation.from_rotvec([0.0, np.deg2rad(tilt_deg), 0.0]).as_matrix()
            f = plane_frame(sq @ rot.T)
            n = f.rotation[:, 2]
            ref = np.array([0.0, 1.0, 0.0]) if expect_y else np.array([1.0, 0.0, 0.0])
            x = ref - (ref @ n) * n
            np.testing.assert_allclose(f.rotation[:, 0], x / np.linalg.norm(x), atol=1e-12)
            np.testing.assert_allclose(f.rotation[:, 1], np.cross(n, f.rotation[:, 0]), atol=1e-12)

    def test_least_squares_with_noise(self) -> None:
        rng = np.random.default_rng(5)
        xy = rng.uniform(-0.1, 0.1, size=(500, 2))
        pts = np.column_stack([xy, rng.normal(scale=1e-4, size=500)])
        assert abs(plane_frame(pts).rotation[2, 2]) > 1 - 1e-5

    @pytest.mark.parametrize(
        "pts",
        [
            np.zeros((2, 3)),
            np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]),  # collinear
            np.ones((5, 3)),  # coincident
            np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]),
            np.zeros((4, 2)),
        ],
    )
    def test_bad_input(self, pts: np.ndarray) -> None:
        with pytest.raises(ValueError):
            plane_frame(pts)

    def test_zero_up(self) -> None:
        with pytest.raises(ValueError, match="up"):
            plane_frame(np.eye(3), up=(0, 0, 0))


def brute_force_fps(points: np.ndarray, n: int, start: int) -> list[int]:
    chosen = [start]
    for _ in range(n - 1):
        d = cdist(points, points[chosen]).min(axis=1)
        chosen.append(int(np.argmax(d)))
    return chosen


class TestFarthestPointSampling:
    @pytest.mark.parametrize("dim", [2, 3, 5])
    def test_against_brute_force(self, dim: int) -> None:
        pts = np.random.default_rng(dim).normal(size=(200, dim))
        got = farthest_point_sampling(pts, 20, start=7)
        assert got.tolist() == brute_force_fps(pts, 20, 7)
        assert len(set(got.tolist())) == 20

    def test_square_corners(self) -> None:
        grid = np.array([[x, y] for x in np.linspace(0, 1, 11) for y in np.linspace(0, 1, 11)])
        idx = farthest_point_sampling(grid, 4, start=0)
        corners = {tuple(p) for p in grid[idx]}
        assert corners == {(0.0, 0.0), (1.0, 1.0), (0.0, 1.0), (1.0, 0.0)}

    @pytest.mark.parametrize("scale", [1e-200, 1e200])
    def test_extreme_scales_pick_as_at_unit_scale(self, scale: float) -> None:
        pts = np.random.default_rng(1).normal(size=(100, 3))
        ref = farthest_point_sampling(pts, 10, start=3)
        np.testing.assert_array_equal(farthest_point_sampling(pts * scale, 10, start=3), ref)

    def test_repeated_points_give_distinct_indices(self) -> None:
        pts = np.zeros((5, 3))  # degenerate: every point the same
        idx = farthest_point_sampling(pts, 5, start=2)
        assert sorted(idx.tolist()) == [0, 1, 2, 3, 4]
        two = np.array([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0]])
        idx = farthest_point_sampling(two, 4)
        assert sorted(idx.tolist()) == [0, 1, 2, 3]
        assert idx[1] in (1, 3)  # the far point comes before the duplicate of the start

    def test_bad_input(self) -> None:
        pts = np.zeros((5, 3))
        with pytest.raises(ValueError, match="n must be at most"):
            farthest_point_sampling(pts, 6)
        with pytest.raises(ValueError, match="n must be at least"):
            farthest_point_sampling(pts, 0)
        with pytest.raises(ValueError, match="start"):
            farthest_point_sampling(pts, 2, start=5)
        with pytest.raises(ValueError, match="points"):
            farthest_point_sampling(np.zeros((0, 3)), 1)
        with pytest.raises(TypeError, match="n must be an integer"):
            farthest_point_sampling(pts, 2.5)  # type: ignore[arg-type]


class TestResampleRing:
    def test_square(self) -> None:
        sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
        out = resample_ring(sq, 8)
        expected = [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1], [0.5, 1], [0, 1], [0, 0.5]]
        np.testing.assert_allclose(out[:, :2], expected, atol=1e-12)

    def test_equal_spacing(self) -> None:
        rng = np.random.default_rng(0)
        t = np.sort(rng.uniform(0, 2 * np.pi, 300))
        ring = np.column_stack([np.cos(t), 0.5 * np.sin(t), np.zeros(300)])
        out = resample_ring(ring, 40)
        seg = np.linalg.norm(np.roll(out, -1, axis=0) - out, axis=1)
        assert seg.std() / seg.mean() < 0.02
        np.testing.assert_allclose(out[0], ring[0])

    @pytest.mark.parametrize("scale", [1e-200, 1e200])
    def test_extreme_scales(self, scale: float) -> None:
        sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
        np.testing.assert_allclose(
            resample_ring(sq * scale, 8) / scale, resample_ring(sq, 8), rtol=0, atol=1e-12
        )

    def test_duplicate_points(self) -> None:
        sq = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
        out = resample_ring(sq, 4)
        np.testing.assert_allclose(out[:, :2], [[0, 0], [1, 0], [1, 1], [0, 1]], atol=1e-12)

    def test_trusted_path_matches_brute_force(self) -> None:
        # reference: walk the closed polyline at L/n steps by explicit segment search
        rng = np.random.default_rng(3)
        ring = rng.normal(size=(9, 3))
        closed = np.vstack([ring, ring[:1]])
        seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        ref = []
        for s in np.arange(13) * cum[-1] / 13:
            i = max(j for j in range(9) if cum[j] <= s)
            ref.append(closed[i] + (s - cum[i]) / seg[i] * (closed[i + 1] - closed[i]))
        for check in (True, False):
            np.testing.assert_allclose(resample_ring(ring, 13, check=check), ref, atol=1e-12)
        with pytest.raises(ValueError, match="zero length"):
            resample_ring(np.ones((4, 3)), 5, check=False)

    def test_bad_input(self) -> None:
        with pytest.raises(ValueError, match="zero length"):
            resample_ring(np.ones((4, 3)), 5)
        with pytest.raises(ValueError, match="n must be at least 3"):
            resample_ring(np.eye(3), 2)
        with pytest.raises(ValueError, match="NaN"):
            resample_ring(np.array([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]]), 4)


class TestAlignRing:
    @pytest.mark.parametrize("seed", range(4))
    def test_recovers_shift_and_reversal(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        t = np.linspace(0, 2 * np.pi, 17, endpoint=False)
        ref = np.column_stack([np.cos(t), 0.7 * np.sin(t), 0.1 * np.cos(2 * t)])
        shifted = np.roll(ref, int(rng.integers(17)), axis=0)
        if seed % 2:
            shifted = shifted[::-1]
        noisy = shifted + rng.normal(scale=1e-3, size=shifted.shape)
        out = align_ring(noisy, ref)
        np.testing.assert_allclose(out, ref, atol=1e-2)

    @pytest.mark.parametrize("scale", [1e-200, 1e200])
    def test_extreme_scales(self, scale: float) -> None:
        rng = np.random.default_rng(2)
        ref = rng.normal(size=(9, 3))
        ring = np.roll(ref, 4, axis=0)[::-1] + rng.normal(scale=1e-3, size=(9, 3))
        np.testing.assert_array_equal(
            align_ring(ring * scale, ref * scale), align_ring(ring, ref) * scale
        )

    def test_against_brute_force(self) -> None:
        rng = np.random.default_rng(9)
        ring, ref = rng.normal(size=(12, 3)), rng.normal(size=(12, 3))
        cands = [np.roll(r, -s, axis=0) for r in (ring, ring[::-1]) for s in range(12)]
        best = min(cands, key=lambda c: float(np.sum((c - ref) ** 2)))
        np.testing.assert_allclose(align_ring(ring, ref), best)

    def test_bad_input(self) -> None:
        with pytest.raises(ValueError, match="same shape"):
            align_ring(np.zeros((5, 3)), np.zeros((6, 3)))
        with pytest.raises(ValueError, match="at least 3"):
            align_ring(np.zeros((2, 3)), np.zeros((2, 3)))
        ring = np.eye(3)
        with pytest.raises(ValueError, match="reference"):
            align_ring(ring, np.where(np.eye(3) > 0, np.nan, 0.0))
        with pytest.raises(ValueError, match="ring"):
            align_ring(np.zeros((3, 2)), np.zeros((3, 2)))


# -- rotation vectors to matrices (the hot paths' Rodrigues formula) ------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 1e-3, 0.5, 3.0, math.pi])
def test_rotvec_matrix_matches_scipy(angle: float) -> None:
    from soibag.frames import rotvec_matrices, rotvec_matrix

    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    axes = rng.normal(size=(5, 3))
    w = axes / np.linalg.norm(axes, axis=1, keepdims=True) * angle
    want = Rotation.from_rotvec(w).as_matrix()
    np.testing.assert_allclose(rotvec_matrices(w), want, rtol=0, atol=1e-15)
    for k in range(5):
        np.testing.assert_allclose(rotvec_matrix(w[k]), want[k], rtol=0, atol=1e-15)
    assert rotvec_matrices(np.zeros((0, 3))).shape == (0, 3, 3)


@pytest.mark.parametrize("bad", [[0.0, 0.0], [0.0, np.nan, 0.0], [[0.0, 0.0, 0.0]], "x"])
def test_rotvec_matrix_bad_input(bad: object) -> None:
    from soibag.frames import rotvec_matrix

    with pytest.raises((ValueError, TypeError), match="rotvec"):
        rotvec_matrix(bad)  # type: ignore[arg-type]
