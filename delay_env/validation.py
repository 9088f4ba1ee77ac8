"""Validation helpers, public for every package of the project and for plugin authors.

Each helper checks one argument and returns it in canonical form (a float, an int, a 2-D array); every
failure is a ``ValueError`` whose message names the parameter and the value it got, as the conventions of
``docs/design.md`` ask::

    from delay_env.validation import integer, positive_float, probability
    n = integer("n_runs", n_runs, minimum=1)
    dt = positive_float("dt", dt)
    p = probability("p1", p1, low_open=True)

:func:`check_memory` refuses, before allocating, an array that would not fit in this machine's memory.
"""

from __future__ import annotations

import functools
import numbers
import os
import warnings

import numpy as np


def numeric_array(name: str, value) -> np.ndarray:
    """``value`` as a float array; strings, booleans and other non-numbers raise (``np.array('60', float)``
    would silently accept ``'60'``)."""
    raw = np.asarray(value)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be a real number or an array of real numbers, got {value!r}")
    return np.array(raw, dtype=float)


def as_matrix(name: str, value, *, shape: tuple[int | None, int | None] | None = None) -> np.ndarray:
    """Return ``value`` as a finite read-only float 2-D array (scalars become 1x1)."""
    array = numeric_array(name, value)
    if array.ndim == 0:
        array = array.reshape(1, 1)
    if array.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {array.shape}")
    if shape is not None:
        for axis, expected in enumerate(shape):
            if expected is not None and array.shape[axis] != expected:
                raise ValueError(f"{name} has shape {array.shape}, expected {_fmt_shape(shape)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    array.setflags(write=False)
    return array


def _fmt_shape(shape) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"


def finite_float(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def positive_float(name: str, value) -> float:
    value = finite_float(name, value)
    if value <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


def probability(name: str, value, *, low_open: bool = False, high_open: bool = False) -> float:
    """A float in [0, 1]; ``low_open``/``high_open`` exclude the end points."""
    value = finite_float(name, value)
    low_ok = value > 0 if low_open else value >= 0
    high_ok = value < 1 if high_open else value <= 1
    if not (low_ok and high_ok):
        interval = ("(" if low_open else "[") + "0, 1" + (")" if high_open else "]")
        raise ValueError(f"{name} must lie in {interval}, got {value}")
    return value


def integer(name: str, value, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def renamed(name: str, value, old_name: str, old_value, default):
    """The value of parameter ``name`` (``default`` unless given), or, with a :class:`DeprecationWarning`,
    that of its old spelling ``old_name`` when that is given (not None). Both given: ``TypeError``."""
    if old_value is None:
        return value
    if value != default:
        raise TypeError(f"{old_name} is the deprecated spelling of {name}; give {name} only")
    warnings.warn(f"{old_name} is deprecated; use {name}", DeprecationWarning, stacklevel=3)
    return old_value


def check_finite(name: str, array: np.ndarray) -> None:
    """Raise naming the first non-finite entry as (run, time[, ...]) index."""
    bad = ~np.isfinite(array)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        labels = ("run", "time", "component")[: len(index)]
        where = ", ".join(f"{label} {i}" for label, i in zip(labels, index, strict=False))
        raise ValueError(f"{name} contains {array[index]} at {where}")


def format_bytes(n_bytes: float) -> str:
    """``7.3 TiB``-style size."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n_bytes < 1024 or unit == "TiB":
            return f"{n_bytes:.0f} {unit}" if unit == "B" else f"{n_bytes:.1f} {unit}"
        n_bytes /= 1024
    raise AssertionError("unreachable")


@functools.cache
def physical_memory() -> int | None:
    """Bytes of physical memory of this machine, or None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(what: str, n_bytes: float, *, detail: str = "", hint: str = "") -> None:
    """Raise before allocating ``n_bytes`` for ``what`` if that exceeds this machine's physical memory.

    ``what`` names the parameters (``"max_delay=1000000"``), ``detail`` what the memory is for, ``hint`` what
    to do; the message says how much memory the parameters need.
    """
    limit = physical_memory()
    if limit is not None and n_bytes > limit:
        raise ValueError(f"{what} needs {format_bytes(n_bytes)} of memory" + (f" ({detail})" if detail else "")
                         + f", more than this machine's {format_bytes(limit)}" + (f"; {hint}" if hint else ""))


def non_finite_at(array: np.ndarray) -> tuple[int, ...] | None:
    """Index of the first non-finite entry of ``array`` (row-major), or None; cheap when all are finite."""
    with np.errstate(all="ignore"):
        total = float(np.sum(array))
    if np.isfinite(total):  # NaN and inf propagate into the sum; an overflowing sum is checked in full
        return None
    bad = ~np.isfinite(array)
    if not bad.any():
        return None
    return tuple(int(i) for i in np.argwhere(bad)[0])
