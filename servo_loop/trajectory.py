"""Command trajectories: the paper's eq. (21), the aggressive workspace motion, CSV files of timed poses, callables.

A pose trajectory gives the pose offset from home and its first two time derivatives
(``[x, y, z]`` in m, ``[alpha, beta, gamma]`` in rad, Euler angle rates), analytically. The
servo consumes it as a *leg* trajectory sampled once, before the run, on the servo's 1 ms
grid: lengths, rates and accelerations from ``spm_model``'s inverse kinematics with
analytic derivatives, checked against the stroke so that a command that leaves it is refused
with the time and the leg.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from spm_model import OptionError, PlatformModel
from spm_model.argcheck import Spec
from spm_model import kinematics as kin

CSV_HEADER = ("t", "x", "y", "z", "alpha", "beta", "gamma")


class PoseTrajectory:
    """Pose offsets from home and their derivatives; subclasses implement ``evaluate``."""

    name = "trajectory"
    duration_s: float

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(X, Xd, Xdd)``, each (len(t), 6): offsets from home (m, rad) and their time derivatives."""
        raise NotImplementedError

    def describe(self) -> dict:
        return {"name": self.name, "duration_s": self.duration_s}


class PaperTrajectory(PoseTrajectory):
    """Eq. (21) of the paper, 0 <= t <= 10 s; derivatives in closed form."""

    name = "paper"

    def __init__(self, duration_s: float = 10.0):
        if not 0 < duration_s <= 10.0:
            raise OptionError("--duration", duration_s, "the paper's trajectory (21) is defined for 0 < t <= 10 s; "
                                                           "use --trajectory aggressive or a CSV for longer runs")
        self.duration_s = float(duration_s)

    def evaluate(self, t):
        t = np.asarray(t, dtype=float)
        pi = math.pi
        X = np.zeros((t.size, 6))
        Xd = np.zeros_like(X)
        Xdd = np.zeros_like(X)
        a = 1.0 - np.exp(-pi * t)  # ramp-in (1 - e^{-pi t}) and its derivatives
        ad = pi * np.exp(-pi * t)
        add = -pi * pi * np.exp(-pi * t)

        def ramp_sin(amp, w, phase_cos=False):
            s, c = (np.cos(w * t), -np.sin(w * t)) if phase_cos else (np.sin(w * t), np.cos(w * t))
            # f = amp a s ; f' = amp (a' s + a w c) ; f'' = amp (a'' s + 2 a' w c - a w^2 s)
            return amp * a * s, amp * (ad * s + a * w * c), amp * (add * s + 2 * ad * w * c - a * w * w * s)

        X[:, 0], Xd[:, 0], Xdd[:, 0] = ramp_sin(0.03, 1.88 * pi, phase_cos=True)
        X[:, 1], Xd[:, 1], Xdd[:, 1] = ramp_sin(0.04, 1.88 * pi)
        # z = 0.02 / (1 + 0.9 t) sin(theta),  theta = 2 pi t (0.1 + 5.9 t) / 10.5 + pi / 24 (a chirp)
        A = 0.02 / (1.0 + 0.9 * t)
        Ad = -0.02 * 0.9 / (1.0 + 0.9 * t) ** 2
        Add = 2.0 * 0.02 * 0.81 / (1.0 + 0.9 * t) ** 3
        th = 2 * pi * t * (0.1 + 5.9 * t) / 10.5 + pi / 24
        thd = 2 * pi * (0.1 + 11.8 * t) / 10.5
        thdd = 2 * pi * 11.8 / 10.5
        s, c = np.sin(th), np.cos(th)
        X[:, 2] = A * s
        Xd[:, 2] = Ad * s + A * c * thd
        Xdd[:, 2] = Add * s + 2 * Ad * c * thd + A * (c * thdd - s * thd * thd)
        d2r = pi / 180.0
        X[:, 4], Xd[:, 4], Xdd[:, 4] = ramp_sin(4.0 * d2r, 0.86 * pi)
        X[:, 5], Xd[:, 5], Xdd[:, 5] = ramp_sin(5.0 * d2r, 0.74 * pi)
        return X, Xd, Xdd


class AggressiveTrajectory(PoseTrajectory):
    """~1 Hz motion over most of Table 1's workspace, one operating coordinate at a time.

    The six coordinates take turns, each for ``segment_s``: ``A_i sin^2(pi tau / T) sin(2 pi f tau)``
    with ``f = 1.2 Hz`` (two cycles per segment) and ``A_i`` 75% of the smaller side of its single-DOF
    limit (x 89 mm, y 83 mm, z 35 mm, alpha 7.3 deg, beta 6.9 deg, gamma 16.1 deg). Combined
    motions of all six at once would leave the 94 mm leg stroke long before they span the table;
    taking turns spans it and stays inside. The sin^2 window starts and ends every segment at
    rest, so the command is smooth (C-infinity) and periodic: it can loop for a soak test.
    """

    name = "aggressive"
    AMPLITUDES = (0.089, 0.083, 0.035, math.radians(7.3), math.radians(6.9), math.radians(16.1))

    def __init__(self, duration_s: float = 10.0, segment_s: float = 5.0 / 3.0, frequency_hz: float = 1.2):
        self.duration_s = float(duration_s)
        self.T = float(segment_s)
        self.w = 2 * math.pi * frequency_hz

    def evaluate(self, t):
        t = np.asarray(t, dtype=float)
        X = np.zeros((t.size, 6))
        Xd = np.zeros_like(X)
        Xdd = np.zeros_like(X)
        seg = np.floor(t / self.T).astype(int)
        tau = t - seg * self.T
        axis = seg % 6
        k = math.pi / self.T
        win, wd, wdd = np.sin(k * tau) ** 2, k * np.sin(2 * k * tau), 2 * k * k * np.cos(2 * k * tau)
        w = self.w
        sn, cs = np.sin(w * tau), np.cos(w * tau)
        amp = np.asarray(self.AMPLITUDES)[axis]
        rows = np.arange(t.size)
        X[rows, axis] = amp * win * sn
        Xd[rows, axis] = amp * (wd * sn + win * w * cs)
        Xdd[rows, axis] = amp * (wdd * sn + 2 * wd * w * cs - win * w * w * sn)
        return X, Xd, Xdd


def aggressive_trajectory(duration_s: float = 10.0) -> AggressiveTrajectory:
    """The ~1 Hz workspace-spanning command of the staleness sweeps (see ``AggressiveTrajectory``)."""
    return AggressiveTrajectory(duration_s)


def _natural_spline_second_derivatives(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Second derivatives at the knots of the natural cubic spline (C2) through ``(t, y)``, y (n, k)."""
    n = t.size
    h = np.diff(t)
    m = np.zeros_like(y)
    if n < 3:
        return m
    # tridiagonal system for interior knots (Thomas algorithm)
    a = h[:-1].copy()
    b = 2.0 * (h[:-1] + h[1:])
    c = h[1:].copy()
    d = 6.0 * ((y[2:] - y[1:-1]) / h[1:, None] - (y[1:-1] - y[:-2]) / h[:-1, None])
    for i in range(1, n - 2):
        w = a[i] / b[i - 1]
        b[i] -= w * c[i - 1]
        d[i] -= w * d[i - 1]
    x = np.zeros_like(d)
    x[-1] = d[-1] / b[-1]
    for i in range(n - 4, -1, -1):
        x[i] = (d[i] - c[i] * x[i + 1]) / b[i]
    m[1:-1] = x
    return m


class CsvTrajectory(PoseTrajectory):
    """Timed poses from a CSV file, interpolated by a natural cubic spline (continuous acceleration).

    Header ``t,x,y,z,alpha,beta,gamma``: seconds, metres from home, degrees. Times must start at
    0 and strictly increase; at least two rows. The spline passes through every row with zero
    acceleration at the first and the last (natural end conditions). A run must not outlast it:
    ``RunSetup`` refuses a CSV shorter than ``--duration``.
    """

    def __init__(self, path: str | Path):
        p = Path(path)
        self.name = p.name
        self.path = p
        rows = self._read(p)
        self.t = rows[:, 0]
        y = rows[:, 1:].copy()
        y[:, 3:] = np.radians(y[:, 3:])
        self.y = y
        self.m = _natural_spline_second_derivatives(self.t, y)
        self.duration_s = float(self.t[-1])

    @staticmethod
    def _read(p: Path) -> np.ndarray:
        opt = "--trajectory"
        if not p.is_file():
            raise OptionError(opt, str(p), "must be 'paper', 'aggressive' or an existing CSV file")
        with p.open(newline="") as f:
            reader = csv.reader(f)
            try:
                header = [h.strip() for h in next(reader)]
            except StopIteration:
                raise OptionError(opt, str(p), "is empty; expected header t,x,y,z,alpha,beta,gamma") from None
            if tuple(header) != CSV_HEADER:
                raise OptionError(opt, str(p), f"header {','.join(header)!r} must be t,x,y,z,alpha,beta,gamma")
            vals = []
            for lineno, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                try:
                    r = [float(c) for c in row]
                except ValueError:
                    raise OptionError(opt, str(p), f"line {lineno}: {row!r} is not 7 numbers") from None
                if len(r) != 7 or not all(math.isfinite(v) for v in r):
                    raise OptionError(opt, str(p), f"line {lineno}: needs 7 finite numbers")
                vals.append(r)
        a = np.array(vals)
        if a.shape[0] < 2:
            raise OptionError(opt, str(p), "needs at least two timed poses")
        if a[0, 0] != 0.0 or np.any(np.diff(a[:, 0]) <= 0):
            raise OptionError(opt, str(p), "times must start at 0 and strictly increase")
        return a

    def evaluate(self, t):
        t = np.clip(np.asarray(t, dtype=float), self.t[0], self.t[-1])
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.size - 2)
        t0, t1 = self.t[i], self.t[i + 1]
        h = (t1 - t0)[:, None]
        a = (t1[:, None] - t[:, None]) / h
        b = 1.0 - a
        y0, y1, m0, m1 = self.y[i], self.y[i + 1], self.m[i], self.m[i + 1]
        X = a * y0 + b * y1 + ((a ** 3 - a) * m0 + (b ** 3 - b) * m1) * h * h / 6.0
        Xd = (y1 - y0) / h + (-(3 * a * a - 1) * m0 + (3 * b * b - 1) * m1) * h / 6.0
        Xdd = a * m0 + b * m1
        return X, Xd, Xdd

    def describe(self):
        return {"name": self.name, "path": str(self.path), "duration_s": self.duration_s, "points": int(self.t.size)}


class CallableTrajectory(PoseTrajectory):
    """A Python callable ``f(t_array) -> (X, Xd, Xdd)`` (offsets from home, m and rad, and derivatives)."""

    def __init__(self, fn: Callable, duration_s: float, name: str = "callable"):
        self.fn = fn
        self.duration_s = float(duration_s)
        self.name = name

    def evaluate(self, t):
        X, Xd, Xdd = self.fn(np.asarray(t, dtype=float))
        return tuple(np.asarray(a, dtype=float).reshape(-1, 6) for a in (X, Xd, Xdd))


def trajectory_from_option(value: str, duration_s: float | None = None) -> PoseTrajectory:
    """``--trajectory paper|aggressive|aggressive:F|FILE.csv`` (F: the aggressive one's frequency, Hz)."""
    d = 10.0 if duration_s is None else duration_s
    if value == "paper":
        return PaperTrajectory(d)
    if value == "aggressive":
        return aggressive_trajectory(d)
    if value.startswith("aggressive:"):
        allowed = "aggressive:F needs a frequency F in (0, 1.2] Hz (1.2 is the default; faster exceeds the drive)"
        _, (f,) = Spec("--trajectory", {"aggressive": ("F",)}, allowed).parse(value)
        if not 0 < f <= 1.2:
            raise OptionError("--trajectory", value, allowed)
        t = AggressiveTrajectory(d, frequency_hz=f)
        t.name = value
        return t
    return CsvTrajectory(value)


def is_analytic(value: str) -> bool:
    """Whether ``--trajectory value`` is defined for any ``--duration`` (not a CSV with its own length)."""
    return value in ("paper", "aggressive") or value.startswith("aggressive:")


@dataclass(frozen=True)
class LegTrajectory:
    """The command sampled on the servo grid: ``t_k = k period_s``, k = 0..n-1.

    ``pose`` is absolute (m, rad); ``l``, ``ld``, ``ldd`` leg lengths, rates, accelerations
    (m, m/s, m/s^2), each (n, 6).
    """

    period_s: float
    t: np.ndarray
    pose: np.ndarray
    pose_offset: np.ndarray
    l: np.ndarray
    ld: np.ndarray
    ldd: np.ndarray
    name: str

    @property
    def n(self) -> int:
        return int(self.t.size)


def sample_legs(traj: PoseTrajectory, model: PlatformModel, period_s: float, duration_s: float,
                margin_m: float = 0.0) -> LegTrajectory:
    """Sample ``traj`` on the servo grid and map it to legs; refuse a command that leaves the stroke.

    ``margin_m``: the command must also stay that far inside the stroke (the supervisor's soft limits).
    """
    n = int(round(duration_s / period_s)) + 1
    t = np.arange(n) * period_s
    X, Xd, Xdd = traj.evaluate(t)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Xd)) and np.all(np.isfinite(Xdd))):
        raise OptionError("--trajectory", traj.name, "produced non-finite poses or derivatives")
    pose = X + model.home
    l = np.empty((n, 6))
    ld = np.empty((n, 6))
    ldd = np.empty((n, 6))
    work = np.zeros(kin.TRAJ_WORK_SIZE)
    v = model.vector
    lmin = model.params.geometry.stroke_min_m + margin_m
    lmax = model.params.geometry.stroke_max_m - margin_m
    for k in range(n):
        kin.legs_from_pose_derivatives(v, pose[k], Xd[k], Xdd[k], l[k], ld[k], ldd[k], work)
    bad = (l < lmin) | (l > lmax) | ~np.isfinite(l)
    if bad.any():
        k, leg = map(int, np.argwhere(bad)[0])
        where = "the stroke" if margin_m == 0 else f"the stroke less the {margin_m * 1e3:g} mm soft margin"
        raise OptionError(
            "--trajectory", traj.name,
            f"leaves {where} at t = {t[k]:.3f} s: leg {leg + 1} length {l[k, leg]:.5f} m outside "
            f"[{lmin:.5f}, {lmax:.5f}] m")
    return LegTrajectory(period_s, t, pose, X, l, ld, ldd, traj.name)
