"""Single-DOF motion limits set by the leg stroke, in closed form (the paper's Table 1).

Moving one coordinate from home with the others held, a leg's squared length is a quadratic
in a translation ``q`` and ``A + B cos(theta) + C sin(theta)`` in a rotation ``theta`` about a
base axis through the centroid; each stroke bound gives its crossings exactly. The limit in a
direction is the first crossing of any leg at either bound.
"""

from __future__ import annotations

import math

import numpy as np

from .params import PlatformParams

TABLE_1 = {  # the paper's Table 1: [min, max]; m for x, y, z (z absolute), degrees for angles
    "x": (-0.12, 0.13), "y": (-0.11, 0.11), "z": (0.72, 0.82),
    "alpha": (-9.8, 9.8), "beta": (-9.2, 11.2), "gamma": (-21.5, 21.5),
}
TOLERANCE = {"x": 0.003, "y": 0.003, "z": 0.003, "alpha": 0.3, "beta": 0.3, "gamma": 0.3}
_AXES = np.eye(3)


def _translation_roots(d: np.ndarray, e: np.ndarray, bound: float) -> list[float]:
    # |d + q e|^2 = bound^2
    de = float(d @ e)
    disc = de * de - float(d @ d) + bound * bound
    if disc < 0.0:
        return []
    s = math.sqrt(disc)
    return [-de - s, -de + s]


def _rotation_roots(w: np.ndarray, p: np.ndarray, n: np.ndarray, bound: float) -> list[float]:
    # |w + R(theta) p|^2 = A + B cos + C sin, R about unit axis n (Rodrigues)
    wn, pn = float(w @ n), float(p @ n)
    A = float(p @ p + w @ w) + 2.0 * wn * pn
    B = 2.0 * (float(w @ p) - wn * pn)
    C = 2.0 * float(w @ np.cross(n, p))
    rho = math.hypot(B, C)
    rhs = bound * bound - A
    if rho == 0.0 or abs(rhs) > rho:
        return []
    phi = math.atan2(C, B)
    a = math.acos(rhs / rho)
    out = []
    for t in (phi + a, phi - a):
        out.append((t + math.pi) % (2.0 * math.pi) - math.pi)
    return out


def single_dof_limits(params: PlatformParams) -> dict[str, tuple[float, float]]:
    """``{dof: (min, max)}``: m for x, y (offsets from home) and z (absolute), degrees for the angles.

    A direction in which no leg ever reaches a bound reports +-inf.
    """
    g = params.geometry
    B, P = g.base_joints_m(), g.platform_joints_m()
    home = np.array([0.0, 0.0, g.home_height_m])
    bounds = (g.stroke_min_m, g.stroke_max_m)
    out = {}
    for k, name in enumerate(("x", "y", "z")):
        roots = [q for i in range(6) for b in bounds for q in _translation_roots(home + P[i] - B[i], _AXES[k], b)]
        lo = max((q for q in roots if q < 0.0), default=-math.inf)
        hi = min((q for q in roots if q > 0.0), default=math.inf)
        if name == "z":
            lo, hi = lo + g.home_height_m, hi + g.home_height_m
        out[name] = (lo, hi)
    for k, name in enumerate(("alpha", "beta", "gamma")):
        roots = [t for i in range(6) for b in bounds for t in _rotation_roots(home - B[i], P[i], _AXES[k], b)]
        lo = max((t for t in roots if t < 0.0), default=-math.inf)
        hi = min((t for t in roots if t > 0.0), default=math.inf)
        out[name] = (math.degrees(lo), math.degrees(hi))
    return out

