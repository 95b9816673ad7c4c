"""Disturbances acting on the simulated platform: the paper's eq. (22.a) and (22.b), none, or user-supplied.

A disturbance is nine channels over time: the external wrench at the centroid (force N and
moment N m, base frame; channels 0-5) and the base's translational acceleration (m/s^2,
channels 6-8). Each is a sum of sinusoids ``amp sin(omega t + phase)`` plus an optional
sampled table (linear interpolation, zero outside it), so the plant kernel evaluates it
inside its integration steps without Python.

Signs. (22.a) is a force applied to the centroid. (22.b) is a base motion; the base
acceleration ``xddot_b`` acts on every body as the d'Alembert force ``-m xddot_b``. With the
printed ``x_b = -0.385 sin(0.86 pi t) - ...`` that force on the 64 kg payload is
``-180 sin(0.86 pi t) - ...``: the magnitudes of (22.a), opposite in sign. The y amplitude
printed as 2.11 m is taken as 0.211 m (2.11 m would be ~1500 N, against the 150 N of (22.a)); the
fourth amplitude, 0.048 m, gives 92 N where (22.a) says 80 N, and is kept as printed.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from numba import njit

from spm_model import OptionError

N_CHANNELS = 9
CSV_HEADER = ("t", "fx", "fy", "fz", "mx", "my", "mz", "abx", "aby", "abz")


@njit(cache=True, nogil=True)
def disturbance_at(t_s, sines, table_t, table_v, out):
    """Evaluate the nine channels at ``t_s`` into ``out`` (9,)."""
    for c in range(9):
        out[c] = 0.0
    for r in range(sines.shape[0]):
        out[int(sines[r, 0])] += sines[r, 1] * math.sin(sines[r, 2] * t_s + sines[r, 3])
    n = table_t.shape[0]
    if n >= 2 and table_t[0] <= t_s <= table_t[n - 1]:
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if table_t[mid] <= t_s:
                lo = mid
            else:
                hi = mid
        f = (t_s - table_t[lo]) / (table_t[hi] - table_t[lo])
        for c in range(9):
            out[c] += table_v[lo, c] + f * (table_v[hi, c] - table_v[lo, c])


class Disturbance:
    """Sinusoid rows ``[channel, amp, omega_rad_s, phase_rad]`` plus an optional table."""

    def __init__(self, name: str, sines=None, table_t=None, table_v=None):
        self.name = name
        self.sines = np.zeros((0, 4)) if sines is None else np.asarray(sines, dtype=float).reshape(-1, 4)
        self.table_t = np.zeros(0) if table_t is None else np.asarray(table_t, dtype=float)
        self.table_v = np.zeros((0, N_CHANNELS)) if table_v is None else np.asarray(table_v, dtype=float)

    def evaluate(self, t) -> np.ndarray:
        """(len(t), 9) channel values."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros((t.size, N_CHANNELS))
        row = np.empty(N_CHANNELS)
        for i, ti in enumerate(t):
            disturbance_at(ti, self.sines, self.table_t, self.table_v, row)
            out[i] = row
        return out

    def applied_force_xy(self, t, upper_body_mass_kg: float) -> np.ndarray:
        """(len(t), 2): the horizontal force the disturbance puts on the upper body (N).

        The centroid force of (22.a), plus ``-m a_b`` of the base motion on the upper body: the
        reference against which the enhanced SMC's disturbance estimate is judged (Fig. 7).
        """
        v = self.evaluate(t)
        return v[:, 0:2] - upper_body_mass_kg * v[:, 6:8]

    def scaled(self, factor: float) -> "Disturbance":
        """The same disturbance with every amplitude (sinusoids and table values) times ``factor``.

        ``factor == 1`` returns ``self``, so an unscaled run is bit-for-bit the one without a scale.
        """
        factor = float(factor)
        if not (math.isfinite(factor) and factor >= 0):
            raise OptionError("disturbance_scale", factor, "must be a finite number >= 0")
        if factor == 1.0:
            return self
        sines = self.sines.copy()
        sines[:, 1] *= factor
        return Disturbance(f"{self.name}x{factor:g}", sines, self.table_t.copy(), self.table_v * factor)

    def describe(self) -> dict:
        return {"name": self.name, "sinusoids": self.sines.tolist(), "table_points": int(self.table_t.size)}


def no_disturbance() -> Disturbance:
    return Disturbance("none")


def paper_forces() -> Disturbance:
    """Eq. (22.a): forces at the centroid, N."""
    pi = math.pi
    return Disturbance("forces", [[0, 180.0, 0.86 * pi, 0.0], [0, 120.0, 1.26 * pi, 0.0],
                                  [1, 150.0, 1.06 * pi, 0.0], [1, 80.0, 1.74 * pi, 0.0]])


def paper_base_motion() -> Disturbance:
    """Eq. (22.b) with the y amplitude corrected to 0.211 m: base acceleration ``xddot_b``, m/s^2."""
    pi = math.pi
    rows = []
    for ch, amp, w in ((6, 0.385, 0.86 * pi), (6, 0.12, 1.26 * pi), (7, 0.211, 1.06 * pi), (7, 0.048, 1.74 * pi)):
        # x_b = -amp sin(w t)  =>  xddot_b = +amp w^2 sin(w t)
        rows.append([ch, amp * w * w, w, 0.0])
    return Disturbance("base-motion", rows)


def csv_disturbance(path: str | Path) -> Disturbance:
    """A table ``t,fx,fy,fz,mx,my,mz,abx,aby,abz`` (s, N, N m, m/s^2), linearly interpolated."""
    p = Path(path)
    opt = "--disturbance"
    if not p.is_file():
        raise OptionError(opt, str(p), "must be forces, base-motion, none or an existing CSV file")
    with p.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(h.strip() for h in rows[0]) != CSV_HEADER:
        raise OptionError(opt, str(p), f"header must be {','.join(CSV_HEADER)}")
    try:
        a = np.array([[float(c) for c in r] for r in rows[1:] if r], dtype=float)
    except ValueError:
        raise OptionError(opt, str(p), "rows must hold 10 numbers") from None
    if a.ndim != 2 or a.shape[1] != 10 or a.shape[0] < 2 or not np.all(np.isfinite(a)):
        raise OptionError(opt, str(p), "needs at least two rows of 10 finite numbers")
    if np.any(np.diff(a[:, 0]) <= 0):
        raise OptionError(opt, str(p), "times must strictly increase")
    return Disturbance(p.name, table_t=a[:, 0], table_v=a[:, 1:])


def disturbance_from_option(value: str) -> Disturbance:
    """``--disturbance forces|base-motion|none|FILE.csv``."""
    if value == "forces":
        return paper_forces()
    if value == "base-motion":
        return paper_base_motion()
    if value == "none":
        return no_disturbance()
    return csv_disturbance(value)
