"""Summary figures of a run, computed from its per-tick record (pure functions of arrays).

The keys are those ``spm simulate --json`` promises: tracking errors of the true pose
against the command in the six operating coordinates, the sliding functions against the
boundary layer, forces, saturation, chattering, the disturbance estimate, staleness.
"""

from __future__ import annotations

import numpy as np

from hil.plant import PlantConfig
from servo_loop.drive import FaultCode, Status
from servo_loop.supervisor import SupervisorLimits
from servo_loop.loop import STALL_NS

AXES = (("x_mm", 1e3), ("y_mm", 1e3), ("z_mm", 1e3), ("alpha_deg", 180 / np.pi), ("beta_deg", 180 / np.pi),
        ("gamma_deg", 180 / np.pi))
CHATTER_CUTOFF_HZ = 50.0
ESTIMATE_FROM_S = 2.0
STEADY_FROM_S = 0.1  # after the start transient (the command starts already moving)
STALL_MS = STALL_NS * 1e-6  # a wake-up later than this is a stall (the loop's own threshold)
AFTER_STALL_S = 0.1  # how long a stall's aftermath lasts (the loop's time constants are ~23 ms)


def _block(cols, prefix, names=None):
    if names is None:
        return np.column_stack([cols[f"{prefix}{j + 1}"] for j in range(6)])
    return np.column_stack([cols[f"{prefix}_{n}"] for n in names])


POSE = ("x", "y", "z", "alpha", "beta", "gamma")


def pose_errors(cols) -> np.ndarray:
    """(n, 6) true pose minus command, in mm and degrees."""
    e = _block(cols, "pose_true", POSE) - _block(cols, "pose_des", POSE)
    return e * np.array([s for _, s in AXES])


def chattering_index(u: np.ndarray, dt_s: float, cutoff_hz: float = CHATTER_CUTOFF_HZ) -> float:
    """Largest over legs of the RMS of each force command's content above ``cutoff_hz`` (N)."""
    if u.shape[0] < 8:
        return 0.0
    x = u - u.mean(axis=0)
    f = np.fft.rfftfreq(x.shape[0], dt_s)
    X = np.fft.rfft(x, axis=0)
    X[f < cutoff_hz] = 0.0
    hp = np.fft.irfft(X, n=x.shape[0], axis=0)
    return float(np.sqrt(np.mean(hp ** 2, axis=0)).max())


def percentiles(a, keys=(50, 99)) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {**{f"p{k}": None for k in keys}, "max": None}
    out = {f"p{k}": float(np.percentile(a, k)) for k in keys}
    out["max"] = float(a.max())
    return out


def disturbance_estimate(cols, applied_xy: np.ndarray) -> dict:
    """Correlation and relative RMS error of the estimate ``w_hat`` against the applied centroid force."""
    t = cols["t_s"]
    m = t >= ESTIMATE_FROM_S
    out = {}
    for i, ax in enumerate(("x", "y")):
        est = cols[f"w_hat_f{ax}"][m]
        ref = applied_xy[m, i]
        if est.size < 3 or np.std(ref) == 0 or np.std(est) == 0:
            out[f"{ax}_corr"] = None
            out[f"{ax}_rel_rms"] = None
            continue
        out[f"{ax}_corr"] = float(np.corrcoef(est, ref)[0, 1])
        out[f"{ax}_rel_rms"] = float(np.sqrt(np.mean((est - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))
    return out


def controlled_part(cols, applied_xy=None):
    """The ticks before a supervisor breach (after it the drive holds still and ignores the commands)."""
    sup = cols.get("supervisor")
    if sup is None:
        return cols, applied_xy, None
    hit = np.flatnonzero(np.nan_to_num(sup) > 0)
    if hit.size == 0:
        return cols, applied_xy, None
    n = int(hit[0])
    return ({k: v[:n] for k, v in cols.items()}, None if applied_xy is None else applied_xy[:n],
            float(cols["t_s"][n]))


def summarize(cols, controller: str, s0_mps: float, period_s: float, applied_xy=None,
              peak_force_limit_n: float | None = None) -> dict:
    """The summary figures; over the controlled part only when the supervisor stopped the run.

    ``peak_force_limit_n``: the drive's peak force (N); with it, ``peak_force_applied_n`` (the
    commanded forces as the drive limits them) is given beside the commanded ``peak_force_n``.
    """
    cols, applied_xy, stop_s = controlled_part(cols, applied_xy)
    if cols["t_s"].size == 0:
        return {"controller": controller, "duration_s": 0.0, "ticks": 0, "supervisor_stop_s": stop_s,
                "error": "stopped by the supervisor before the first tick"}
    e = pose_errors(cols)
    s = _block(cols, "s")
    u = _block(cols, "u_cmd")
    limited = (cols["write_status"].astype(np.int64) & int(Status.LIMITED)) != 0
    steady = cols["t_s"] >= STEADY_FROM_S
    res = {
        "controller": controller,
        "duration_s": float(cols["t_s"][-1]) if cols["t_s"].size else 0.0,
        "ticks": int(cols["t_s"].size),
        "rms_error": {k: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, (k, _) in enumerate(AXES)},
        "max_error": {k: float(np.abs(e[:, i]).max()) for i, (k, _) in enumerate(AXES)},
        # after the start transient: the paper trajectory's command starts 2.61 mm above home, where the
        # platform stands, so the whole run's max z error is that offset at t = 0
        "max_error_steady": {k: float(np.abs(e[steady, i]).max()) if np.any(steady) else None
                             for i, (k, _) in enumerate(AXES)},
        "start_error": {k: float(e[0, i]) for i, (k, _) in enumerate(AXES)},
        "max_abs_s": float(np.abs(s).max()),
        "frac_outside_boundary": float(np.mean(np.any(np.abs(s) > s0_mps, axis=1))),
        "peak_force_n": float(np.abs(u).max()),  # commanded
        "peak_force_applied_n": (float(np.minimum(np.abs(u), peak_force_limit_n).max())
                                 if peak_force_limit_n is not None else None),
        "drive_peak_force_n": peak_force_limit_n,
        "saturated_frac": float(np.mean(limited)),
        # after the start transient (the command starts already moving): the paper's "no saturation"
        "saturated_frac_steady": float(np.mean(limited[steady])) if np.any(steady) else 0.0,
        "chattering_index_n": chattering_index(u, period_s),
        "chattering_index_steady_n": chattering_index(u[cols["t_s"] >= STEADY_FROM_S], period_s),
        "disturbance_estimate": (disturbance_estimate(cols, applied_xy)
                                 if controller == "enhanced" and applied_xy is not None else None),
        "staleness_ms": percentiles(cols["staleness_ms"]),
        "supervisor_stop_s": stop_s,  # figures above cover [0, this) when the supervisor stopped the run
    }
    return res


def boundary_exits_vs_stalls(cols, s0_mps: float, stall_ms: float = STALL_MS, window_ms: float = 50.0) -> dict:
    """Ticks with some ``|s_j| > s0``, and how many of them are *not* within ``window_ms`` after a stall.

    A stall is a wake-up more than ``stall_ms`` late. On real hardware a stall holds the force for
    its whole length, so leaving the boundary layer right after one is expected; anywhere else
    it is a control problem.
    """
    s = _block(cols, "s")
    out = np.any(np.abs(s) > s0_mps, axis=1)
    t = cols["t_s"]
    stall_t = t[cols["wake_late_us"] > stall_ms * 1e3]
    if stall_t.size:
        idx = np.searchsorted(stall_t, t[out], side="right") - 1
        near = (idx >= 0) & ((t[out] - stall_t[np.maximum(idx, 0)]) <= window_ms * 1e-3)
    else:  # no stall at all: none of them is near one
        near = np.zeros(int(out.sum()), dtype=bool)
    return {"ticks_outside": int(out.sum()), "not_near_stall": int((~near).sum()), "stalls": int(stall_t.size),
            "window_ms": window_ms}


def away_from_stalls(cols, stall_ms: float = STALL_MS, after_s: float = AFTER_STALL_S,
                     stall_t_s=None) -> np.ndarray:
    """(n,) bool: the ticks not within ``after_s`` after (or 2 ms before) a wake-up ``stall_ms`` late.

    ``stall_t_s``: the stalls' times (s) to use instead of this record's own (e.g. a real run's,
    applied to its replay).
    """
    t = cols["t_s"]
    stalls = np.sort(t[cols["wake_late_us"] > stall_ms * 1e3] if stall_t_s is None else np.asarray(stall_t_s, float))
    if stalls.size == 0:
        return np.ones(t.size, bool)
    # the windows all have one length, so the one opened last before a tick is the one that ends last
    lo, hi = stalls - 0.002, stalls + after_s
    i = np.searchsorted(lo, t, side="right") - 1
    return ~((i >= 0) & (t < hi[np.maximum(i, 0)]))


#: Supervisor stops that a stall of the machine can cause by itself: a stall holds the last force
#: for its whole length, so the platform drifts (into a soft limit, past the speed limit, away from
#: the command, or into a saturated recovery). A drive fault or consecutive misses are their own case.
STALL_CAUSED_STOPS = ("force saturation", "leg speed", "leg soft limit", "tracking error")
#: Stops that a stall makes by itself, with the least stall that can: more than 150 missed ticks
#: in one wake-up (``SupervisorLimits.max_consecutive_misses``), and a drive fault of the drive's
#: command watchdog (``FaultCode.COMMUNICATION``; the simulated drive's trips after 250 ms).
STALL_MADE_STOPS = {"consecutive deadline misses": float(SupervisorLimits().max_consecutive_misses),  # at 1 ms
                    "drive fault": PlantConfig().watchdog_s * 1e3}
STOP_STALL_MS = 20.0  # a stall this long or longer can cause such a stop ...
STOP_AFTER_STALL_S = 0.5  # ... if the stop comes within this long after it (the drift and the braking)


def stall_before_stop(supervisor: dict | None, stalls: list) -> dict | None:
    """The stall a supervisor stop came soon after, if the stop is one a stall can cause.

    ``supervisor``: the servo's ``supervisor`` summary (``reason``, ``t_s``); ``stalls``: its
    ``stalls.list``, ``[[t_s, late_ms], ...]`` (``t_s``: the wake-up that ended the stall). Returns
    ``{"t_s", "ms", "stop_after_ms", "stalled_ms", "stalls", "why"}`` for the longest stall of at
    least ``STOP_STALL_MS`` that the stop came within ``STOP_AFTER_STALL_S`` after, with the
    summed length and the count of all the listed stalls in that window before the stop (a
    burst: each holds the force) and how such a stall stops a run; or None (no stop, another
    reason, or no such stall: the controller's own doing). For
    the stops a stall makes by itself (``STALL_MADE_STOPS``) the stall must be at least as long as
    it takes, and a drive fault counts only if it is the watchdog's.
    """
    sup = supervisor or {}
    t_stop = sup.get("t_s")
    reason = sup.get("reason")
    if t_stop is None:
        return None
    min_ms = STOP_STALL_MS
    if reason in STALL_MADE_STOPS:  # the stall itself: too many missed ticks, or the drive's watchdog
        if reason == "drive fault" and sup.get("value") != FaultCode.COMMUNICATION:
            return None
        min_ms = STALL_MADE_STOPS[reason]
    elif reason not in STALL_CAUSED_STOPS:
        return None
    # (a list rounded to the microsecond, as servo.json wrote it before, puts a stall up to 0.5 us
    # after a stop at its own wake-up: accepted)
    window = [(t, ms) for t, ms in stalls or [] if t - 1e-6 <= t_stop <= t + STOP_AFTER_STALL_S]
    near = [(ms, t) for t, ms in window if ms >= min_ms]
    if not near:
        return None
    ms, t = max(near)
    if reason == "drive fault":
        why = f"the drive's watchdog faults after {STALL_MADE_STOPS[reason]:g} ms without a command"
    elif reason in STALL_MADE_STOPS:
        why = f"the supervisor stops after more than {STALL_MADE_STOPS[reason]:g} ticks missed in one wake-up"
    else:
        why = "a stall holds the last force for its whole length"
    return {"t_s": float(t), "ms": float(ms), "stop_after_ms": float(max(t_stop - t, 0.0) * 1e3),
            "stalled_ms": float(sum(m for _, m in window)), "stalls": len(window), "why": why}


def rms_away_from_stalls(cols, stall_ms: float = STALL_MS, after_s: float = AFTER_STALL_S) -> dict:
    """RMS pose errors (mm, deg) over the ticks away from stalls, and the share of ticks that is.

    On this kind of machine the tracking of a real-time run is the controller's plus what the
    stalls did (a stall holds the force for its whole length); this separates the two. The
    supervisor-stopped tail is left out as in ``summarize``.
    """
    cols, _, _ = controlled_part(cols)
    keep = away_from_stalls(cols, stall_ms, after_s)
    e = pose_errors(cols)[keep]
    out = {k: (float(np.sqrt(np.mean(e[:, i] ** 2))) if e.size else None) for i, (k, _) in enumerate(AXES)}
    out.update({"fraction_of_ticks": float(keep.mean()) if keep.size else 0.0, "stall_ms": stall_ms,
                "after_ms": after_s * 1e3})
    return out
