"""Resampling observed tracks onto a regular time grid by linear interpolation (no extrapolation).

Dimension letters: N observation rows, A tracks, G grid steps, D value columns.

Sources recorded at another rate than the model's time base (ETH/UCY at 2.5 Hz, DUT at 23.98 fps)
are brought onto a grid ``t0 + k * dt`` here, one way for every source:

* a track is valid at a grid time only inside one of its *observed segments*: between two of its
  consecutive observations at most ``max_gap`` seconds apart (or exactly at an observation).
  Grid times before its first, after its last observation, or inside a longer gap (a missed
  annotation) stay invalid: nothing is extrapolated or bridged;
* values are linear in time between the two bracketing observations; a grid time within
  ``1e-6`` s of an observation takes that observation's value exactly;
* angle columns (``angle_cols``) are interpolated along the shorter arc and wrapped to (-pi, pi].
"""

from __future__ import annotations

import numpy as np

from stopnet.errors import DataFormatError
from stopnet.scene import wrap_angle

_T_EPS = 1e-6  # [s] a grid time this close to an observation takes its value exactly


def time_grid(t_min: float, t_max: float, dt: float) -> np.ndarray:
    """float64 [G] times ``t_min + k * dt`` for k = 0 .. floor((t_max - t_min) / dt) (with tolerance)."""
    n = int(np.floor((t_max - t_min) / dt + 1e-6)) + 1
    return t_min + dt * np.arange(n, dtype=np.float64)


def resample_tracks(
    t: np.ndarray,
    track: np.ndarray,
    values: np.ndarray,
    grid: np.ndarray,
    max_gap: float,
    angle_cols: tuple[int, ...] = (),
    where: str = "tracks",
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate long-format observations onto ``grid`` per track (module docstring).

    Args:
        t: float [N] observation times [s].
        track: int [N] track index in [0, A) of each row (A = track.max() + 1).
        values: float [N, D] the observed values of each row.
        grid: float [G] increasing output times [s].
        max_gap: the longest time between two consecutive observations of a track that is still
            interpolated across [s].
        angle_cols: columns of ``values`` holding angles [rad].
        where: names the input in errors.

    Returns:
        (out float64 [A, G, D], valid bool [A, G]); invalid entries are 0.

    Raises:
        DataFormatError: a track observed twice at the same time.
    """
    t = np.asarray(t, np.float64)
    track = np.asarray(track, np.int64)
    values = np.asarray(values, np.float64)
    A = int(track.max()) + 1 if track.size else 0
    G, D = len(grid), values.shape[1]
    out = np.zeros((A, G, D), np.float64)
    valid = np.zeros((A, G), bool)
    order = np.lexsort((t, track))
    t, track, values = t[order], track[order], values[order]
    bounds = np.searchsorted(track, np.arange(A + 1))
    for a in range(A):
        ta, va = t[bounds[a] : bounds[a + 1]], values[bounds[a] : bounds[a + 1]]
        if ta.size == 0:
            continue
        if (np.diff(ta) <= 0).any():
            raise DataFormatError(f"{where}: track {a} is observed twice at t = {ta[np.argmin(np.diff(ta))]:g} s")
        inside = (grid >= ta[0] - _T_EPS) & (grid <= ta[-1] + _T_EPS)
        gi = np.flatnonzero(inside)
        if gi.size == 0:
            continue
        g = grid[gi]
        # Bracketing observations lo <= g <= hi (hi = lo + 1, or lo itself at the last one).
        hi = np.clip(np.searchsorted(ta, g - _T_EPS, side="left"), 0, ta.size - 1)
        exact = np.abs(ta[hi] - g) <= _T_EPS
        lo = np.where(exact, hi, np.maximum(hi - 1, 0))
        span = ta[hi] - ta[lo]
        ok = exact | (span <= max_gap + _T_EPS)
        w = np.where(exact | (span <= 0), 0.0, (g - ta[lo]) / np.where(span > 0, span, 1.0))[:, None]
        v_lo, v_hi = va[lo], va[hi]
        val = v_lo + w * (v_hi - v_lo)
        for c in angle_cols:
            val[:, c] = wrap_angle(v_lo[:, c] + w[:, 0] * wrap_angle(v_hi[:, c] - v_lo[:, c]))
        val[exact] = va[hi[exact]]
        out[a, gi[ok]] = val[ok]
        valid[a, gi[ok]] = True
    return out, valid
