"""Declared configuration fields: a unit and a kind per field, one validator for all.

Every sub-configuration of :class:`~soibag.loop.config.LoopConfig` declares its fields
with :func:`config_field` and validates them in ``__post_init__`` with
:func:`validate_fields`, so every message names the field, its unit and the bad value.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Any

from soibag._validate import check_int, check_positive

__all__ = ["config_field", "validate_fields"]


def config_field(default: Any, unit: str, kind: str) -> Any:
    """A dataclass field with its unit and validation kind in its metadata.

    Parameters
    ----------
    default : object
        The default value.
    unit : str
        The unit named in error messages (``"m"``, ``"rad"``, ``"control periods"``).
    kind : str
        ``"positive"``, ``"nonneg"``, ``"count"`` (int ≥ 1), ``"count0"`` (int ≥ 0),
        ``"fraction"`` ([0, 1)), ``"gain"`` ((0, 1]) or ``"flag"`` (bool).
    """
    return field(default=default, metadata={"unit": unit, "kind": kind})


def validate_fields(obj: Any, prefix: str) -> None:
    """Validate and normalise every field of a dataclass declared with :func:`config_field`.

    Parameters
    ----------
    obj : dataclass instance
        A frozen sub-configuration, from its ``__post_init__``.
    prefix : str
        Its section name in messages (``"gate"`` gives ``gate.clearance (m) must ...``).

    Raises
    ------
    ValueError, TypeError
        A value outside its kind.
    """
    for f in dataclasses.fields(obj):
        kind = f.metadata.get("kind")
        if kind is None:
            continue
        name = f"{prefix}.{f.name} ({f.metadata['unit']})"
        value = getattr(obj, f.name)
        if kind == "positive":
            out: Any = check_positive(value, name)
        elif kind == "nonneg":
            out = check_positive(value, name, allow_zero=True)
        elif kind == "count":
            out = check_int(value, name, minimum=1)
        elif kind == "count0":
            out = check_int(value, name, minimum=0)
        elif kind == "fraction":  # [0, 1)
            out = check_positive(value, name, allow_zero=True)
            if out >= 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {out}")
        elif kind == "gain":  # (0, 1]
            out = check_positive(value, name)
            if out > 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {out}")
        elif kind == "flag":
            if not isinstance(value, bool):
                raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
            out = value
        else:  # pragma: no cover - a field declared with an unknown kind
            raise TypeError(f"unknown validation kind {kind!r} of {name}")
        object.__setattr__(obj, f.name, out)
