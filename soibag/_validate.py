"""Input validation shared by every public function.

Each checker converts its argument to a float64 (or int) numpy array and raises
:class:`ValueError` or :class:`TypeError` whose message names the argument and what was
wrong with it.  None of them uses ``assert``.
"""

from __future__ import annotations

import math
import numbers
import sys
import warnings
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from soibag.errors import UnitsWarning

__all__ = [
    "as_rng",
    "check_array",
    "check_direction",
    "check_finite_scalar",
    "check_int",
    "check_points",
    "check_positive",
    "check_rigid_transform",
    "check_ring",
    "check_rotation",
    "check_unit_interval",
    "check_vector",
    "check_weights",
    "user_stacklevel",
    "warn_length_scale",
    "warn_user",
]

FloatArray = NDArray[np.float64]

#: Range of lengths, m, that a bag, its rim or its workspace plausibly spans.  A length
#: outside it is far more often a unit mistake (millimetres) than a real bag.
BAG_LENGTH_RANGE: tuple[float, float] = (0.01, 5.0)


def _as_float_array(value: ArrayLike, name: str) -> FloatArray:
    if value is None:
        raise TypeError(f"{name} must be array-like, got None")
    dtype = getattr(value, "dtype", None)
    if isinstance(dtype, np.dtype) and dtype.kind in "cUSV":
        # complex values would lose their imaginary part, strings would be parsed
        raise TypeError(f"{name} must hold real numbers, got dtype {dtype}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be array-like of numbers: {exc}") from None
    except OverflowError:  # a Python int beyond float64's range
        raise ValueError(f"{name} contains values too large for float64") from None
    return arr


def check_array(
    value: ArrayLike, name: str, *, shape: Sequence[int | None], finite: bool = True
) -> FloatArray:
    """Return ``value`` as a float64 array of the given shape.

    Parameters
    ----------
    value : array_like
        The input.
    name : str
        Argument name used in error messages.
    shape : sequence of int or None
        Required shape; ``None`` entries match any length.
    finite : bool, optional
        Reject NaN and infinities.

    Returns
    -------
    ndarray
        A float64 copy-or-view with the required shape.
    """
    # a float64 array is taken as it is (np.asarray would return it unchanged)
    arr = (
        value
        if type(value) is np.ndarray and value.dtype == np.float64
        else (_as_float_array(value, name))
    )
    if arr.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, arr.shape, strict=True)
    ):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if finite and not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def check_points(
    value: ArrayLike, name: str, *, dim: int | None = 3, min_points: int = 1
) -> FloatArray:
    """Return ``value`` as a finite ``(N, dim)`` float64 array with ``N >= min_points``.

    Parameters
    ----------
    value : array_like, shape (N, dim)
        Points as rows.
    name : str
        Argument name used in error messages.
    dim : int or None, optional
        Required number of columns (``None``: any).
    min_points : int, optional
        Minimum number of rows.

    Returns
    -------
    ndarray, shape (N, dim)
    """
    arr = check_array(value, name, shape=(None, dim))
    if arr.shape[0] < min_points:
        raise ValueError(f"{name} needs at least {min_points} points, got {arr.shape[0]}")
    return arr


def check_ring(
    value: ArrayLike, name: str, *, n: int | None = None, min_points: int = 3
) -> FloatArray:
    """Return an ordered ring of keypoints as a finite ``(n, 3)`` float64 array.

    Parameters
    ----------
    value : array_like, shape (n, 3)
        Keypoints in ring order.
    name : str
        Argument name used in error messages.
    n : int or None, optional
        Required number of keypoints.
    min_points : int, optional
        Minimum number of keypoints (a ring needs three).

    Returns
    -------
    ndarray, shape (n, 3)
    """
    arr = check_points(value, name, dim=3, min_points=min_points)
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} must have {n} keypoints, got {arr.shape[0]}")
    return arr


def check_vector(value: ArrayLike, name: str, size: int) -> FloatArray:
    """Return a finite float64 vector of the given length.

    Parameters
    ----------
    value : array_like, shape (size,)
    name : str
        Argument name used in error messages.
    size : int
        Required length.

    Returns
    -------
    ndarray, shape (size,)
    """
    return check_array(value, name, shape=(size,))


def check_direction(value: ArrayLike, name: str) -> FloatArray:
    """Return a non-zero 3-vector scaled to unit length.

    Parameters
    ----------
    value : array_like, shape (3,)
    name : str
        Argument name used in error messages.

    Returns
    -------
    ndarray, shape (3,)
        The unit vector along ``value`` (a new, writable array).
    """
    vec = check_vector(value, name, 3)
    scale = float(np.max(np.abs(vec)))
    if scale == 0.0:
        raise ValueError(f"{name} must be a non-zero vector")
    out: FloatArray = vec / scale  # scaled first: the norm of huge entries would overflow
    out /= np.linalg.norm(out)
    return out


def check_rotation(value: ArrayLike, name: str) -> FloatArray:
    """Return a proper rotation matrix (orthonormal within 1e-6, determinant +1).

    Parameters
    ----------
    value : array_like, shape (3, 3)
    name : str
        Argument name used in error messages.

    Returns
    -------
    ndarray, shape (3, 3)
        A float64 copy.
    """
    rot = check_array(value, name, shape=(3, 3)).copy()
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) <= 0.0:
        # a scaled or mirrored matrix would misplace every point it maps
        raise ValueError(f"{name} must be a proper rotation matrix (orthonormal, det +1)")
    return rot


def check_rigid_transform(value: ArrayLike, name: str) -> FloatArray:
    """Return a 4×4 homogeneous rigid transform (proper rotation, last row ``[0, 0, 0, 1]``).

    Parameters
    ----------
    value : array_like, shape (4, 4)
    name : str
        Argument name used in error messages.

    Returns
    -------
    ndarray, shape (4, 4)
        A float64 copy.
    """
    mat = check_array(value, name, shape=(4, 4)).copy()
    if not np.allclose(mat[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1]")
    check_rotation(mat[:3, :3], f"the rotation of {name}")
    return mat


def check_finite_scalar(value: object, name: str) -> float:
    """Return ``value`` as a finite float, raising ``TypeError``/``ValueError`` otherwise."""
    if type(value) is float and math.isfinite(value):  # the common case, without the ABCs
        return value
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "fiu":
            value = value.item()
        else:
            raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    try:
        out = float(value)
    except OverflowError:  # a Python int beyond float64's range
        raise ValueError(f"{name} must be finite, got an integer too large for float64") from None
    if not np.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out


def check_positive(value: object, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite float that is positive (or non-negative)."""
    out = check_finite_scalar(value, name)
    if out < 0.0 or (out == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be {bound}, got {out}")
    return out


def check_unit_interval(value: object, name: str, *, open_low: bool = False) -> float:
    """Return ``value`` as a float in ``[0, 1]`` (or ``(0, 1]`` with ``open_low``)."""
    out = check_finite_scalar(value, name)
    if out > 1.0 or out < 0.0 or (open_low and out == 0.0):
        interval = "(0, 1]" if open_low else "[0, 1]"
        raise ValueError(f"{name} must lie in {interval}, got {out}")
    return out


def check_int(value: object, name: str, *, minimum: int | None = None) -> int:
    """Return ``value`` as an int, at least ``minimum`` if given."""
    if type(value) is int:  # the common case, without the ABCs (bool is not int's type)
        if minimum is not None and value < minimum:
            raise ValueError(f"{name} must be at least {minimum}, got {value}")
        return value
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    out = int(value)
    if minimum is not None and out < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {out}")
    return out


def as_rng(rng: object) -> np.random.Generator:
    """Return a ``numpy.random.Generator`` from a generator, an int seed or ``None``.

    Parameters
    ----------
    rng : numpy.random.Generator, int or None
        A generator is returned as is; a seed or ``None`` makes a new one.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        return np.random.default_rng()
    if isinstance(rng, bool):
        raise TypeError("rng must be a numpy Generator, an int seed or None, got bool")
    if isinstance(rng, numbers.Integral):
        return np.random.default_rng(int(rng))
    raise TypeError(f"rng must be a numpy Generator, an int seed or None, got {type(rng).__name__}")


def check_weights(
    weights: ArrayLike | None, n: int, *, name: str = "weights", nonzero: bool = False
) -> FloatArray | None:
    """Point weights as a float64 array of shape ``(n,)``, or None when not given.

    Parameters
    ----------
    weights : array_like of shape (n,), or None
        Non-negative weights, one per point (for example voxel counts).
    n : int
        The number of points.
    name : str, optional
        The argument name used in the message.
    nonzero : bool, optional
        Also refuse weights that sum to zero.

    Returns
    -------
    ndarray of shape (n,), or None
        A float64 copy (None for None).

    Raises
    ------
    ValueError
        A wrong shape, NaN/inf, a negative weight, or (with ``nonzero``) all zero.
    """
    if weights is None:
        return None
    w = check_array(weights, name, shape=(n,))
    if nonzero:
        if np.any(w < 0.0) or not float(w.sum()) > 0.0:
            raise ValueError(f"{name} must be non-negative and not all zero")
    elif np.any(w < 0.0):
        raise ValueError(f"{name} must be non-negative")
    return w


def _in_package(name: object) -> bool:
    return isinstance(name, str) and (name == "soibag" or name.startswith("soibag."))


def user_stacklevel() -> int:
    """The ``stacklevel`` of ``warnings.warn`` that names the first caller outside soibag.

    Counted for a ``warnings.warn`` call made in the function that calls this one: 1 is
    that function, 2 its caller, and so on up to the first frame whose module is not
    ``soibag`` or one of its submodules (the user's call, however deep inside the
    library the warning arose).

    Returns
    -------
    int
        At least 2.
    """
    frame = sys._getframe(2)  # the caller of the function that warns
    level = 2
    while frame.f_back is not None and _in_package(frame.f_globals.get("__name__")):
        frame = frame.f_back
        level += 1
    return level


def warn_user(message: str, category: type[Warning]) -> None:
    """``warnings.warn(message, category)`` attributed to the user's call.

    The warning's file and line are those of the first caller outside soibag
    (:func:`user_stacklevel`), so the default filter shows it once per line of the user's
    code and the message points where the mistake is.

    Parameters
    ----------
    message : str
        The warning's text.
    category : type of Warning
        A subclass of :class:`soibag.errors.SoibagWarning`, for example
        :class:`~soibag.errors.UnitsWarning`.
    """
    warnings.warn(message, category, stacklevel=user_stacklevel())


def warn_length_scale(
    value: object, name: str, *, low: float | None = None, high: float | None = None
) -> None:
    """Warn (:class:`~soibag.errors.UnitsWarning`) when a length looks like it is not in metres.

    soibag works in SI units.  A rim perimeter of ``680`` or a cloud spanning hundreds of
    units is almost always millimetres passed where metres were meant; the computation
    may still "succeed" on it, so the warning names the argument, its value, the
    plausible range and the likely cause.  It is a ``warnings.warn`` pointing at the
    user's call (:func:`warn_user`), so it is shown by default; nothing is raised and the
    value is not changed.

    Parameters
    ----------
    value : float or array_like
        A length, m, or an array of lengths (its largest absolute finite entry is used).
    name : str
        The argument name used in the message.
    low, high : float, optional
        The plausible range, m (default :data:`BAG_LENGTH_RANGE`).
    """
    lo = BAG_LENGTH_RANGE[0] if low is None else low
    hi = BAG_LENGTH_RANGE[1] if high is None else high
    arr = np.abs(np.asarray(value, dtype=np.float64))
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return
    size = float(arr.max())
    if size > hi:
        warn_user(
            f"{name} = {size:.6g} m is far larger than a bag (> {hi:g} m): soibag works in "
            "metres; was it given in millimetres?",
            UnitsWarning,
        )
    elif 0.0 < size < lo:
        warn_user(
            f"{name} = {size:.6g} m is far smaller than a bag (< {lo:g} m): soibag works in "
            "metres; was it given in kilometres or already scaled?",
            UnitsWarning,
        )
