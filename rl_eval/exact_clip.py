"""``np.clip`` on one number, picked the way numpy picks it, without the ufunc machinery (~0.1 us, not ~8).

The env's fast paths (:mod:`rl_eval.envs.fast_road`) and the action map (:mod:`rl_eval.actions`) clip scalars many
times a step; a clip only selects one of its arguments, so the same selection gives the same bits. numpy has two
rules, which differ only in the sign of a zero at a zero bound: one for scalar bounds (:func:`clip_scalar`) and one
for bounds given as arrays, element by element (:func:`clip_elementwise`).
"""

from __future__ import annotations

import math

import numpy as np


def clip_scalar(x, lo, hi):
    """``np.clip(x, lo, hi)`` for scalars, without the ufunc machinery: the same value.

    numpy 2's float clip loop with constant bounds (``numpy/_core/src/npymath/clip.cpp``) is
    ``if (x < lo) x = lo; if (x > hi) x = hi;``, and a NaN bound gives that bound; this is that
    rule (a NaN ``x`` passes through, a tie keeps ``x``: -0.0 stays -0.0). A clip only selects one
    of its arguments, it computes nothing, so no rounding can differ. ``_numpy_agrees`` confirms the
    rule on the edge cases against the installed numpy at import, else ``np.clip`` is used.
    """
    if lo != lo or hi != hi:
        return lo if lo != lo else hi
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


def clip_elementwise(x: float, lo: float, hi: float) -> float:
    """One element of ``np.clip(x_array, lo_array, hi_array)`` (bounds given per element, not as scalars).

    numpy 2's loop for array bounds is ``min(max(x, lo), hi)`` with ``max(a, b) = a if isnan(a) else (a if a > b
    else b)`` and ``min`` likewise: a NaN ``x`` passes through, and a tie gives the bound (-0.0 against a bound of
    0.0 gives 0.0). Bounds are finite numbers here.
    """
    if x != x:
        return x
    if not x > lo:
        x = lo
    if not x < hi:
        x = hi
    return x


_VALUES = (-2.0, -1.0, -0.0, 0.0, 0.5, 1.0, 2.0, math.inf, -math.inf, math.nan)
_BOUNDS = ((-1.0, 1.0), (0.0, 0.0), (-0.0, 0.0), (0.0, -0.0), (-0.0, -0.0), (0.0, 1.0))


def _numpy_agrees() -> tuple[bool, bool]:
    """Do the two rules pick what the installed numpy picks, on the edge cases (bits compared)?"""

    def same(a, b) -> bool:
        return np.float64(a).tobytes() == np.float64(b).tobytes()

    nan_bounds = ((math.nan, 1.0), (-1.0, math.nan))
    scalar = all(same(np.clip(x, lo, hi), clip_scalar(x, lo, hi)) for x in _VALUES for lo, hi in _BOUNDS + nan_bounds)
    elementwise = all(
        same(np.clip(np.array([x, 0.5]), np.array([lo, -1.0]), np.array([hi, 1.0]))[0], clip_elementwise(x, lo, hi))
        for x in _VALUES
        for lo, hi in _BOUNDS
    )
    return scalar, elementwise


_SCALAR_AGREES, _ELEMENTWISE_AGREES = _numpy_agrees()
if not _SCALAR_AGREES:  # another numpy's rule: use numpy itself
    clip_scalar = np.clip  # noqa: F811
if not _ELEMENTWISE_AGREES:

    def clip_elementwise(x: float, lo: float, hi: float) -> float:  # noqa: F811
        return float(np.clip(np.array([x]), np.array([lo]), np.array([hi]))[0])
