"""Leg rates from encoder counts, the way a DSP gets them: backward difference plus a low-pass filter.

``v_raw = (n_k - n_{k-1}) q / dt`` with ``q`` the leg travel per decoded count (2.08 um) and
``dt`` the measured time between the two samples; then a first-order low-pass,
``v_k = v_{k-1} + a (v_raw - v_{k-1})`` with ``a = 1 - exp(-dt / tau)`` and
``tau = 1 / (2 pi f_c)``. At 1 ms one count is 2.08 mm/s of raw velocity; the default
``f_c = 250 Hz`` halves that quantisation noise for 0.64 ms of lag, small against the
controller's 44 rad/s bandwidth (the lag costs 1.6 deg of phase there).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from spm_model import ParameterError

DEFAULT_CUTOFF_HZ = 250.0


@njit(cache=True, nogil=True)
def velocity_update(counts, prev_counts, metres_per_count, dt_s, tau_s, v, initialized):
    """Update the filtered rates ``v`` (6,) in place from new ``counts`` (6,) int64; returns True once primed."""
    if not initialized or dt_s <= 0.0:
        for j in range(6):
            prev_counts[j] = counts[j]
        if not initialized:
            for j in range(6):
                v[j] = 0.0
        return True
    a = 1.0 - math.exp(-dt_s / tau_s)
    for j in range(6):
        raw = (counts[j] - prev_counts[j]) * metres_per_count / dt_s
        v[j] += a * (raw - v[j])
        prev_counts[j] = counts[j]
    return True


@njit(cache=True, nogil=True)
def velocity_update_into(counts, prev_counts, metres_per_count, dt_s, tau_s, v, initialized, position, legs_out,
                         rates_out):
    """``velocity_update``, then the measured legs and the new rates copied out (the servo state's, in one call)."""
    primed = velocity_update(counts, prev_counts, metres_per_count, dt_s, tau_s, v, initialized)
    for j in range(6):
        legs_out[j] = position[j]
        rates_out[j] = v[j]
    return primed


class VelocityEstimator:
    """Preallocated state of the encoder-rate filter."""

    def __init__(self, metres_per_count: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ):
        if not (math.isfinite(cutoff_hz) and 1.0 <= cutoff_hz <= 5000.0):
            raise ParameterError("velocity_cutoff_hz", cutoff_hz, "must be between 1 and 5000 Hz")
        self.q = float(metres_per_count)
        self.tau_s = 1.0 / (2.0 * math.pi * cutoff_hz)
        self.prev = np.zeros(6, dtype=np.int64)
        self.v = np.zeros(6)
        self.primed = False

    def update(self, counts: np.ndarray, dt_s: float) -> np.ndarray:
        self.primed = velocity_update(counts, self.prev, self.q, dt_s, self.tau_s, self.v, self.primed)
        return self.v

    def update_into(self, counts: np.ndarray, dt_s: float, position_m: np.ndarray, legs_out: np.ndarray,
                    rates_out: np.ndarray) -> np.ndarray:
        """``update``, and ``position_m`` (m) and the rates (m/s) copied into ``legs_out``/``rates_out`` (6,)."""
        self.primed = velocity_update_into(counts, self.prev, self.q, dt_s, self.tau_s, self.v, self.primed,
                                           position_m, legs_out, rates_out)
        return self.v

    def reset(self) -> None:
        self.primed = False
        self.v[:] = 0.0
