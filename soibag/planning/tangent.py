"""Tangent spaces of the stable rim manifold, for the tangent-space baselines.

A stable rim (the output of ``project_stable``) is an ellipse of perimeter ``ω`` (within
C4's band) sampled at ``n_x`` keypoints equally spaced in arc length.  Its neighbours on
the manifold are reached by moving the centre (3 directions), rotating the plane (3),
sliding every keypoint along the curve together (1), changing the axis ratio at fixed
perimeter (1) and the perimeter within C4's band (1, a scaling about the centre): a
9-dimensional manifold in the ``3 n_x``-dimensional space of rims.  :func:`tangent_basis`
returns an orthonormal basis of its tangent space at a rim, from the analytic derivatives
of that parameterisation (the ratio column by a central difference that re-spaces the
keypoints at equal arc length, as the projection does).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from soibag.geometry import Ellipse3D, ellipse_perimeter

__all__ = ["tangent_basis", "tangent_step"]

FloatArray = NDArray[np.float64]

# Relative step of the finite difference in the axis ratio.
_RATIO_FD = 1e-4


def tangent_basis(x: FloatArray, ellipse: Ellipse3D) -> FloatArray:
    """Orthonormal basis of the manifold's tangent space at the stable rim ``x``.

    Parameters
    ----------
    x : ndarray, shape (n_x, 3)
        A stable rim (keypoints on ``ellipse``), metres.
    ellipse : Ellipse3D
        Its ellipse (either semi-axis may be the larger).

    Returns
    -------
    ndarray, shape (3 n_x, k)
        Orthonormal columns (``k ≤ 9``, fewer when directions coincide, e.g. the ratio
        and rotation about the normal of a circle), in the flat row-major layout of eq1.
    """
    if ellipse.b > ellipse.a:
        # the same curve with a >= b (u' = v, v' = -u, same normal): the ratio column
        # below differentiates in b/a <= 1
        ellipse = Ellipse3D(
            ellipse.center, ellipse.b, ellipse.a, ellipse.v, -ellipse.u, check=False
        )
    c, a, b, u, v = ellipse.center, ellipse.a, ellipse.b, ellipse.u, ellipse.v
    n = x.shape[0]
    rel = x - c
    theta = np.arctan2((rel @ v) / b, (rel @ u) / a)
    cols: list[FloatArray] = []
    for k in range(3):  # translation
        e = np.zeros(3)
        e[k] = 1.0
        cols.append(np.tile(e, n))
    for k in range(3):  # rotation about the world axes through the centre
        w = np.zeros(3)
        w[k] = 1.0
        cols.append(np.cross(w, rel).ravel())
    tangent = -a * np.sin(theta)[:, None] * u + b * np.cos(theta)[:, None] * v
    speed = np.linalg.norm(tangent, axis=1)
    cols.append((tangent / speed[:, None]).ravel())  # common slide along the curve (arc)
    cols.append(_ratio_column(x, ellipse, theta).ravel())
    cols.append((rel / ellipse.perimeter).ravel())  # perimeter within C4's band: scaling
    jac = np.column_stack(cols)
    q, r = np.linalg.qr(jac)
    keep = np.abs(np.diag(r)) > 1e-9 * np.abs(np.diag(r)).max()
    basis: FloatArray = q[:, keep]
    return basis


def _ratio_column(x: FloatArray, ellipse: Ellipse3D, theta: FloatArray) -> FloatArray:
    """d x / d(b/a) at fixed perimeter, equal-arc re-spacing included (central difference)."""
    c, a, b, u, v = ellipse.center, ellipse.a, ellipse.b, ellipse.u, ellipse.v
    ratio = b / a
    omega = ellipse.perimeter
    h = _RATIO_FD * max(ratio, 1e-3)
    hi = min(1.0, ratio + h)
    lo = hi - 2.0 * h
    rings = []
    for r in (lo, hi):
        a_r = omega / ellipse_perimeter(1.0, r)
        # the keypoints re-spaced and phased exactly as project_stable places them
        e_r = Ellipse3D(c, a_r, r * a_r, u, v, check=False)
        rings.append(e_r.equal_arc_keypoints(theta, check=False))
    out: FloatArray = (rings[1] - rings[0]) / (hi - lo)
    return out


def tangent_step(
    basis: FloatArray, origin: FloatArray, frm: FloatArray, to: FloatArray, step: float
) -> FloatArray:
    """Step from ``frm`` toward ``to`` within the tangent plane at ``origin``.

    Parameters
    ----------
    basis : ndarray, shape (3 n_x, k)
        Orthonormal tangent basis at ``origin``.
    origin : ndarray, shape (n_x, 3)
        The chart's origin (a stable rim), metres.
    frm : ndarray, shape (n_x, 3)
        Current point of the chart (on the tangent plane), metres.
    to : ndarray, shape (n_x, 3)
        Target, anywhere; it is projected onto the tangent plane first, metres.
    step : float
        Largest keypoint displacement of the step, metres.

    Returns
    -------
    ndarray, shape (n_x, 3)
        The new point on the tangent plane (``to``'s projection when within ``step``).
    """
    d = (to - origin).ravel()
    target = origin + (basis @ (basis.T @ d)).reshape(origin.shape)
    delta = target - frm
    disp = float(np.sqrt(np.max(np.einsum("ij,ij->i", delta, delta))))
    if disp <= step:
        return target
    out: FloatArray = frm + (step / disp) * delta
    return out
