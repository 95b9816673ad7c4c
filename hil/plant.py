"""The simulated platform: true dynamics integrated between servo ticks with the force held.

The truth may differ from the controller's nominal model: payload mass and inertia (and its
centre of mass), leg inertia, Coulomb friction in the screws. Forces reach the legs through
the drive's DAC (quantised) and an optional first-order amplifier lag; the disturbance of
``hil.disturbance`` acts through the external wrench and the base acceleration. The legs
meet rubber bumpers past the stroke (``spm_model.dynamics.passive_leg_force``) and, at
``end_stop_travel_m`` beyond it, the hard stop: a perfectly inelastic contact that the state
never passes (``hard_stop_projection``). Hitting an end stop is modelled, not ignored.

Integration: classic RK4 (``spm_model.dynamics.rk4_step``) in substeps of at most
``max_substep_s`` (a segment shorter than a quarter of that, such as the time between a tick's
read and its write, takes one midpoint step); the disturbance is evaluated at each substep's midpoint and the amplifier
lag is integrated exactly over it. Three modes, set by the drive: ``BRAKED`` (holding brakes
on: the platform does not move), ``TORQUE`` (the held command drives the legs) and
``QUICK_STOP`` (the drive's own velocity loop decelerates every leg on a ramp).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from spm_model import ParameterError, PlatformParams, default_params, layout as L
from spm_model import dynamics as dyn
from spm_model import kinematics as kin
from spm_model.linalg import lu_factor, lu_solve

from .disturbance import Disturbance, disturbance_at, no_disturbance

BRAKED, TORQUE, QUICK_STOP = 0, 1, 2
QS_STILL_MPS, QS_STILL_S = 0.005, 0.005  # the quick stop brakes once every leg rests below 5 mm/s for 5 ms
FLAG_OVER_TRAVEL, FLAG_NUMERIC, FLAG_STOPPED = 1, 2, 4

_W, PLANT_WORK = L.work_offsets(("dist", 9), ("gv", 3), ("u", 6), ("len", 6), ("ld", 6), ("jdn", 6), ("R", 9),
                                ("arms", 18), ("units", 18), ("J", 36), ("H", 36), ("y", 6), ("d", 6), ("pr", 6),
                                ("scr", 36))
_W_DIST, _W_GV, _W_U, _W_LEN, _W_LD, _W_JDN = _W["dist"], _W["gv"], _W["u"], _W["len"], _W["ld"], _W["jdn"]
_W_R, _W_ARMS, _W_UNITS, _W_J, _W_H = _W["R"], _W["arms"], _W["units"], _W["J"], _W["H"]
_W_Y, _W_D, _W_PR, _W_SCR = _W["y"], _W["d"], _W["pr"], _W["scr"]
HARD_STOP_SWEEPS = 6


@njit(cache=True, nogil=True)
def hard_stop_projection(model, state, hard_min, hard_max, work, piv):
    """Enforce the hard stops: a perfectly inelastic contact, mass-weighted (Gauss-Seidel over legs).

    For each leg past a hard limit, the pose is moved back along ``H^-1 J_i^T`` (the direction of
    least kinetic energy, ``H = Mx + m_a J^T J``) until the leg sits at the limit, and an outward
    leg rate is removed by the impulse ``-(J_i nu) H^-1 J_i^T / (J_i H^-1 J_i^T)``. Returns the
    number of legs that were in contact.
    """
    R = work[_W_R:_W_R + 9].reshape(3, 3)
    arms = work[_W_ARMS:_W_ARMS + 18].reshape(6, 3)
    units = work[_W_UNITS:_W_UNITS + 18].reshape(6, 3)
    lens = work[_W_LEN:_W_LEN + 6]
    J = work[_W_J:_W_J + 36].reshape(6, 6)
    H = work[_W_H:_W_H + 36].reshape(6, 6)
    y = work[_W_Y:_W_Y + 6]
    d = work[_W_D:_W_D + 6]
    pr = work[_W_PR:_W_PR + 6]
    scr = work[_W_SCR:_W_SCR + 36]
    contacts = 0
    ma = model[L.M_A]
    for sweep in range(HARD_STOP_SWEEPS):
        kin.leg_geometry(model, state[0:6], R, arms, units, lens)
        any_leg = False
        for i in range(6):
            if lens[i] > hard_max or lens[i] < hard_min:
                any_leg = True
        if not any_leg:
            break
        kin.leg_jacobian(units, arms, J)
        dyn._task_mass_matrix(model, R, arms, units, lens, H, scr)
        for a in range(6):
            for b in range(6):
                t = 0.0
                for k in range(6):
                    t += J[k, a] * J[k, b]
                H[a, b] += ma * t
        if lu_factor(H, piv) == 0.0:
            break
        for i in range(6):
            over = lens[i] - hard_max
            under = hard_min - lens[i]
            if over <= 0.0 and under <= 0.0:
                continue
            if sweep == 0:
                contacts += 1
            for k in range(6):
                d[k] = J[i, k]
            lu_solve(H, piv, d, y)
            den = 0.0
            vi = 0.0
            for k in range(6):
                den += J[i, k] * y[k]
                vi += J[i, k] * state[6 + k]
            # position: move the leg back to the limit (first order; the sweeps refine it)
            dl = -over if over > 0.0 else under
            for k in range(6):
                d[k] = dl / den * y[k]
            kin.twist_to_pose_rate(state[0:6], d, pr)
            for k in range(6):
                state[k] += pr[k]
            # velocity: no further motion into the stop
            if (over > 0.0 and vi > 0.0) or (under > 0.0 and vi < 0.0):
                for k in range(6):
                    state[6 + k] -= vi / den * y[k]
    return contacts


@dataclass(frozen=True)
class PlantConfig:
    """How the true platform differs from the nominal model, and the drive electronics."""

    payload_error: float = 0.0  # true payload mass and inertia are (1 + this) x nominal
    payload_com_offset_m: tuple = (0.0, 0.0, 0.0)  # true payload centre of mass shift, platform frame
    leg_inertia_error: float = 0.0  # true leg masses and inertias are (1 + this) x nominal
    coulomb_friction_n: float | None = None  # None: the actuator's value (plant truth)
    amplifier_tau_s: float = 0.0  # first-order current-loop lag; 0 disables it
    dac_bits: int = 12  # +-peak force over 2^bits levels (a 12-bit DAC: 0.35 N per step)
    max_substep_s: float = 1e-3  # RK4 at 1 ms matches 0.1 ms substeps to 1e-4 (tests/unit/test_plant.py)
    quick_stop_decel_mps2: float = 8.0  # the drive's quick-stop ramp: 0.3 m/s stops in 37 ms and 6 mm
    quick_stop_gain_nspm: float = 4000.0  # the drive's velocity-loop gain during a quick stop
    quick_stop_integral_npm: float = 8.0e4  # its integral gain (finds the holding force), N/m
    quick_stop_timeout_s: float = 2.5  # brakes engage at the latest this long after the quick stop began
    # The drive's communication watchdog: no new command for this long and it faults, ramps the legs
    # down (its fault reaction) and brakes. Real drives use 10-100 ms; the shared VMs this project
    # runs on stall for up to ~150 ms now and then (docs/architecture.md), and in this plant 200 ms
    # of a held force costs ~5 mm, 500 ms a crash into the end stops: hence 250 ms. 0 disables it.
    watchdog_s: float = 0.25

    def __post_init__(self):
        for f in ("payload_error", "leg_inertia_error"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > -1.0):
                raise ParameterError(f, v, "must be a finite fraction > -1")
        if not (math.isfinite(self.amplifier_tau_s) and 0.0 <= self.amplifier_tau_s <= 0.1):
            raise ParameterError("amplifier_tau_s", self.amplifier_tau_s, "must be between 0 and 0.1 s")
        if not (isinstance(self.dac_bits, int) and 0 <= self.dac_bits <= 24):
            raise ParameterError("dac_bits", self.dac_bits, "must be an integer 0..24 (0: no quantisation)")
        if not (math.isfinite(self.watchdog_s) and 0 <= self.watchdog_s <= 10):
            raise ParameterError("watchdog_s", self.watchdog_s, "must be between 0 (off) and 10 s")
        if not (math.isfinite(self.max_substep_s) and 1e-5 <= self.max_substep_s <= 1e-3):
            raise ParameterError("max_substep_s", self.max_substep_s, "must be between 1e-5 and 1e-3 s")
        if self.coulomb_friction_n is not None and not (math.isfinite(self.coulomb_friction_n)
                                                        and self.coulomb_friction_n >= 0):
            raise ParameterError("coulomb_friction_n", self.coulomb_friction_n, "must be >= 0")

    def true_params(self, nominal: PlatformParams) -> PlatformParams:
        p = nominal.with_payload_scale(self.payload_error)
        off = np.asarray(self.payload_com_offset_m, dtype=float)
        if np.any(off != 0):
            p = p.replace(payload=dataclasses.replace(p.payload, com_m=tuple(p.payload.com + off)))
        if self.leg_inertia_error != 0.0:
            f = 1.0 + self.leg_inertia_error
            p = p.replace(
                cylinder=dataclasses.replace(p.cylinder, mass_kg=p.cylinder.mass_kg * f,
                                             transverse_inertia_kgm2=p.cylinder.transverse_inertia_kgm2 * f),
                piston=dataclasses.replace(p.piston, mass_kg=p.piston.mass_kg * f,
                                           transverse_inertia_kgm2=p.piston.transverse_inertia_kgm2 * f))
        if self.coulomb_friction_n is not None:
            p = p.replace(actuator=dataclasses.replace(p.actuator, coulomb_friction_n=self.coulomb_friction_n))
        return p


@njit(cache=True, nogil=True)
def plant_advance(model, state, t0_s, dt_s, max_sub_s, mode, u_cmd, u_app, amp_tau_s, sines, table_t, table_v,
                  qs, v_ref, qs_int, hard_min, hard_max, work, rk_work, piv, dist_out):
    """Advance the true state ``[pose, twist]`` (12,) by ``dt_s`` from time ``t0_s``.

    After every substep the hard stops are enforced (``hard_stop_projection``); contact with one
    sets ``FLAG_OVER_TRAVEL`` (the drive faults on it, as on a limit switch).

    ``u_app`` (6,) is the force reaching the legs (amplifier output), updated in place; in
    ``QUICK_STOP`` mode it is the drive's own PI velocity-loop output around the held ``u_cmd``,
    with ``v_ref`` (6,) the ramped leg-rate targets, ``qs_int`` (6,) the loop's integral state
    and ``qs = [decel, kp, ki, timeout, elapsed, settled]`` (the last two updated here): the stop
    is complete when every leg has rested below ``QS_STILL_MPS`` for ``QS_STILL_S`` after the ramp,
    or at the timeout. ``dist_out``
    (9,) receives the disturbance at the last substep. Returns flag bits (``FLAG_*``).
    """
    flags = 0
    if dt_s <= 0.0:
        return flags
    n = int(math.ceil(dt_s / max_sub_s - 1e-9))
    if n < 1:
        n = 1
    h = dt_s / n
    dist = work[_W_DIST:_W_DIST + 9]
    gv = work[_W_GV:_W_GV + 3]
    ubar = work[_W_U:_W_U + 6]
    lens = work[_W_LEN:_W_LEN + 6]
    ld = work[_W_LD:_W_LD + 6]
    jdn = work[_W_JDN:_W_JDN + 6]
    R = work[_W_R:_W_R + 9].reshape(3, 3)
    arms = work[_W_ARMS:_W_ARMS + 18].reshape(6, 3)
    units = work[_W_UNITS:_W_UNITS + 18].reshape(6, 3)
    g = model[L.GRAV]
    for i in range(n):
        tm = t0_s + (i + 0.5) * h
        disturbance_at(tm, sines, table_t, table_v, dist)
        gv[0] = -dist[6]
        gv[1] = -dist[7]
        gv[2] = -g - dist[8]
        if mode == BRAKED:
            for k in range(6, 12):
                state[k] = 0.0
            continue
        if mode == TORQUE:
            if amp_tau_s > 0.0:
                e = math.exp(-h / amp_tau_s)
                c = amp_tau_s / h * (1.0 - e)
                for j in range(6):
                    ubar[j] = u_cmd[j] + (u_app[j] - u_cmd[j]) * c
                    u_app[j] = u_cmd[j] + (u_app[j] - u_cmd[j]) * e
            else:
                for j in range(6):
                    u_app[j] = u_cmd[j]
                    ubar[j] = u_cmd[j]
        else:  # QUICK_STOP: the drive's velocity loop on its own (true) leg rates
            kin.leg_geometry(model, state[0:6], R, arms, units, lens)
            kin.leg_velocity_terms(units, arms, lens, state[6:12], ld, jdn)
            dv = qs[0] * h
            for j in range(6):
                if v_ref[j] > dv:
                    v_ref[j] -= dv
                elif v_ref[j] < -dv:
                    v_ref[j] += dv
                else:
                    v_ref[j] = 0.0
                err = v_ref[j] - ld[j]
                qs_int[j] += err * h
                ubar[j] = u_cmd[j] + qs[1] * err + qs[2] * qs_int[j]
                u_app[j] = ubar[j]
            qs[4] += h
        if h < 0.25 * max_sub_s:  # a short segment (the write's offset within a tick): midpoint RK2
            rc = dyn.midpoint_step(model, state, ubar, dist[0:6], gv, h, rk_work, piv)
        else:
            rc = dyn.rk4_step(model, state, ubar, dist[0:6], gv, h, 1, rk_work, piv)
        if rc == 0.0:
            flags |= FLAG_NUMERIC
        if hard_stop_projection(model, state, hard_min, hard_max, work, piv) > 0:
            flags |= FLAG_OVER_TRAVEL
    for k in range(12):
        if not (abs(state[k]) < 1e6):
            flags |= FLAG_NUMERIC
    if mode == QUICK_STOP:
        kin.leg_geometry(model, state[0:6], R, arms, units, lens)
        kin.leg_velocity_terms(units, arms, lens, state[6:12], ld, jdn)
        ramp_done = True
        still = True
        for j in range(6):
            if v_ref[j] != 0.0:
                ramp_done = False
            if abs(ld[j]) > QS_STILL_MPS:
                still = False
        if ramp_done and still:
            qs[5] += dt_s
        else:
            qs[5] = 0.0
        if qs[5] >= QS_STILL_S or qs[4] >= qs[3]:
            flags |= FLAG_STOPPED
    for c in range(9):
        dist_out[c] = dist[c]
    return flags


@njit(cache=True, nogil=True)
def plant_advance_two(model, state, t0_s, dt1_s, mode1, u1, dt2_s, mode2, u2, max_sub_s, u_app, amp_tau_s, sines,
                      table_t, table_v, qs, v_ref, qs_int, hard_min, hard_max, work, rk_work, piv, dist_out,
                      lengths_out):
    """Two consecutive segments (old command until the write, new one after) and the true leg lengths, in one call."""
    flags = 0
    if dt1_s > 0.0:
        flags |= plant_advance(model, state, t0_s, dt1_s, max_sub_s, mode1, u1, u_app, amp_tau_s, sines, table_t,
                               table_v, qs, v_ref, qs_int, hard_min, hard_max, work, rk_work, piv, dist_out)
    if dt2_s > 0.0:
        flags |= plant_advance(model, state, t0_s + dt1_s, dt2_s, max_sub_s, mode2, u2, u_app, amp_tau_s, sines,
                               table_t, table_v, qs, v_ref, qs_int, hard_min, hard_max, work, rk_work, piv, dist_out)
    kin.leg_geometry(model, state[0:6], work[_W_R:_W_R + 9].reshape(3, 3), work[_W_ARMS:_W_ARMS + 18].reshape(6, 3),
                     work[_W_UNITS:_W_UNITS + 18].reshape(6, 3), lengths_out)
    return flags


# The plant's own arrays live in one buffer (``Plant._buf``), so that the per-tick call hands the kernel
# one array instead of eight: numba unboxes every argument of every call (~0.1 us each here).
_B, PLANT_BUF = L.work_offsets(("state", 12), ("u_app", 6), ("qs", 6), ("v_ref", 6), ("qs_int", 6), ("dist", 9),
                               ("work", PLANT_WORK), ("rk", dyn.RK_WORK_SIZE))
_B_STATE, _B_UAPP, _B_QS, _B_VREF, _B_QSINT, _B_DIST = _B["state"], _B["u_app"], _B["qs"], _B["v_ref"], \
    _B["qs_int"], _B["dist"]
_B_WORK, _B_RK = _B["work"], _B["rk"]


@njit(cache=True, nogil=True)
def plant_advance_two_packed(model, buf, t0_s, dt1_s, mode1, u1, dt2_s, mode2, u2, max_sub_s, amp_tau_s, sines,
                             table_t, table_v, hard_min, hard_max, piv, lengths_out):
    """``plant_advance_two`` with the plant's arrays taken from its one buffer (``PLANT_BUF`` float64)."""
    return plant_advance_two(model, buf[_B_STATE:_B_STATE + 12], t0_s, dt1_s, mode1, u1, dt2_s, mode2, u2, max_sub_s,
                             buf[_B_UAPP:_B_UAPP + 6], amp_tau_s, sines, table_t, table_v, buf[_B_QS:_B_QS + 6],
                             buf[_B_VREF:_B_VREF + 6], buf[_B_QSINT:_B_QSINT + 6], hard_min, hard_max,
                             buf[_B_WORK:_B_WORK + PLANT_WORK], buf[_B_RK:_B_RK + dyn.RK_WORK_SIZE], piv,
                             buf[_B_DIST:_B_DIST + 9], lengths_out)


class Plant:
    """The true platform, with its state, its clock and its disturbance (virtual or real time).

    ``state``, ``u_app``, ``qs``, ``v_ref``, ``qs_int``, ``dist`` and the work areas are views into
    one buffer (``_buf``); assign into them (``plant.state[:] = ...``), never rebind them.
    """

    def __init__(self, nominal: PlatformParams | None = None, config: PlantConfig | None = None,
                 disturbance: Disturbance | None = None):
        self.nominal = nominal if nominal is not None else default_params()
        self.config = config if config is not None else PlantConfig()
        self.params = self.config.true_params(self.nominal)
        self.vector = self.params.model_vector()
        g = self.params.geometry
        self.hard_min = g.stroke_min_m - g.end_stop_travel_m
        self.hard_max = g.stroke_max_m + g.end_stop_travel_m
        self.disturbance = disturbance if disturbance is not None else no_disturbance()
        self._buf = buf = np.zeros(PLANT_BUF)
        self.state = buf[_B_STATE:_B_STATE + 12]
        self.state[:] = np.concatenate([g.home_pose(), np.zeros(6)])
        self.t_s = 0.0
        self.u_app = buf[_B_UAPP:_B_UAPP + 6]
        self.v_ref = buf[_B_VREF:_B_VREF + 6]
        self.qs = buf[_B_QS:_B_QS + 6]
        self.qs[:] = [self.config.quick_stop_decel_mps2, self.config.quick_stop_gain_nspm,
                      self.config.quick_stop_integral_npm, self.config.quick_stop_timeout_s, 0.0, 0.0]
        self.qs_int = buf[_B_QSINT:_B_QSINT + 6]
        self.dist = buf[_B_DIST:_B_DIST + 9]
        self._work = buf[_B_WORK:_B_WORK + PLANT_WORK]
        self._rk = buf[_B_RK:_B_RK + dyn.RK_WORK_SIZE]
        self._piv = np.zeros(6, dtype=np.int64)
        self._kw = kin.KinematicsWork()
        self._max_sub_s = float(self.config.max_substep_s)
        self._amp_tau_s = float(self.config.amplifier_tau_s)
        self.flags = 0

    def advance(self, dt_s: float, mode: int, u_cmd: np.ndarray) -> int:
        """Integrate ``dt_s`` seconds with ``u_cmd`` (N) held; returns flag bits."""
        d = self.disturbance
        f = plant_advance(self.vector, self.state, self.t_s, dt_s, self.config.max_substep_s, mode, u_cmd,
                          self.u_app, self.config.amplifier_tau_s, d.sines, d.table_t, d.table_v, self.qs,
                          self.v_ref, self.qs_int, self.hard_min, self.hard_max, self._work, self._rk, self._piv,
                          self.dist)
        self.t_s += dt_s
        self.flags |= f
        return f

    def advance_two(self, dt1_s: float, mode1: int, u1: np.ndarray, dt2_s: float, mode2: int, u2: np.ndarray,
                    lengths_out: np.ndarray) -> int:
        """``advance`` over two segments with their own commands, then the true leg lengths into ``lengths_out``."""
        d = self.disturbance
        f = plant_advance_two_packed(self.vector, self._buf, self.t_s, dt1_s, mode1, u1, dt2_s, mode2, u2,
                                     self._max_sub_s, self._amp_tau_s, d.sines, d.table_t, d.table_v, self.hard_min,
                                     self.hard_max, self._piv, lengths_out)
        self.t_s += (0.0 if 0.0 > dt1_s else dt1_s) + (0.0 if 0.0 > dt2_s else dt2_s)  # max(dt, 0.0), NaN and all
        self.flags |= f
        return f

    # ------------------------------------------------------------------ truth
    @property
    def pose(self) -> np.ndarray:
        return self.state[0:6]

    @property
    def twist(self) -> np.ndarray:
        return self.state[6:12]

    def legs(self, out: np.ndarray) -> np.ndarray:
        """True leg lengths (m) into ``out`` (6,)."""
        w = self._kw
        kin.leg_geometry(self.vector, self.state[0:6], w.R, w.arms, w.units, out)
        return out

    def leg_rates(self, out: np.ndarray) -> np.ndarray:
        w = self._kw
        kin.leg_geometry(self.vector, self.state[0:6], w.R, w.arms, w.units, w.lengths)
        kin.leg_velocity_terms(w.units, w.arms, w.lengths, self.state[6:12], out, w.jdot_nu)
        return out

    def start_quick_stop(self) -> None:
        self.leg_rates(self.v_ref)
        self.qs_int[:] = 0.0
        self.qs[4] = 0.0  # elapsed
        self.qs[5] = 0.0  # time at rest
