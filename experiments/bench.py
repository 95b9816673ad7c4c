"""Benchmarks behind ``spm bench``: medians after warm-up, each section a function.

Timing lives here, never in tests. Every figure is a median of many calls from Python after
the kernels are compiled and warmed; ratios (kernel against numpy reference) are measured in
the same run so that a loaded machine affects both sides alike.
"""

from __future__ import annotations

import time

import numpy as np


def median_us(fn, n: int, warmup: int = 20, repeats: int = 5) -> float:
    """Median over ``repeats`` batches of the mean per-call time of ``n`` calls, microseconds."""
    for _ in range(warmup):
        fn()
    batches = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter_ns() - t0) / n / 1e3)
    return float(np.median(batches))


def bench_model(quick: bool = False) -> dict:
    """IK, warm-started FK and the joint-space dynamics, kernel and numpy reference."""
    from spm_model import PlatformModel
    from spm_model import dynamics as dyn
    from spm_model import kinematics as kin
    from spm_model import reference as ref

    n = 2000 if quick else 20000
    nr = 50 if quick else 300
    m = PlatformModel()
    v = m.vector
    rng = np.random.default_rng(0)
    pose = m.home + np.array([0.02, -0.015, 0.01, 0.03, -0.02, 0.05])
    twist = np.array([0.15, -0.1, 0.08, 0.2, -0.15, 0.3])
    # the state 1 ms earlier, as the dynamics server's warm start sees it
    prev_rate = np.empty(6)
    kin.twist_to_pose_rate(pose, twist, prev_rate)
    prev = pose - 1e-3 * prev_rate
    kw = kin.KinematicsWork()
    dw = dyn.DynamicsWork()
    lengths = m.ik(pose).lengths_m
    out = np.empty(6)
    g = m.gravity
    u_hold = m.static_forces(pose)
    zero = np.zeros(6)
    it, res, ok = kin.forward_kinematics(v, lengths, prev, out, kw.fk, kw.piv, 1e-10, 30)
    # FK from a random spread of 1 ms-old states, to report the iteration count honestly
    iters = []
    for _ in range(200):
        p = m.home + rng.uniform(-1, 1, 6) * np.array([0.08, 0.08, 0.03, 0.1, 0.1, 0.25])
        tw = rng.normal(size=6) * np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])
        kin.twist_to_pose_rate(p, tw, prev_rate)
        lg = m.ik(p).lengths_m
        iters.append(kin.forward_kinematics(v, lg, p - 1e-3 * prev_rate, out, kw.fk, kw.piv, 1e-10, 30)[0])
    res = {
        "ik_us": median_us(lambda: kin.leg_geometry(v, pose, kw.R, kw.arms, kw.units, kw.lengths), n),
        "fk_warm_us": median_us(lambda: kin.forward_kinematics(v, lengths, prev, out, kw.fk, kw.piv, 1e-10, 30), n),
        "fk_iterations": int(it),
        "fk_iterations_max_1ms_old": int(max(iters)),
        "fk_residual_m": float(res),
        "dynamics_us": median_us(lambda: dyn.joint_space_dynamics(v, pose, twist, g, dw.M, dw.V, dw.G, dw.J, dw.dyn,
                                                                  dw.piv), n),
        "forward_dynamics_us": median_us(lambda: dyn.forward_dynamics(v, pose, twist, u_hold, zero, g, out, dw.dyn,
                                                                      dw.piv), n),
        "ik_numpy_us": median_us(lambda: ref.leg_geometry(v, pose), nr * 10),
        "fk_warm_numpy_us": median_us(lambda: ref.forward_kinematics(v, lengths, prev), nr),
        "dynamics_numpy_us": median_us(lambda: ref.joint_space_dynamics(v, pose, twist, g), nr // 3 + 1),
    }
    for k in ("ik", "fk_warm", "dynamics"):
        res[f"{k}_speedup"] = res[f"{k}_numpy_us"] / res[f"{k}_us"]
    return res


def bench_servo(quick: bool = False) -> dict:
    """One controller update from Python, and the 10 s paper simulation's speed."""
    from servo_loop.controllers import Controller, ControllerConfig
    from spm_model import PlatformModel

    from .simulate import RunOptions, SimulationSetup, simulate, warm_up_kernels

    m = PlatformModel()
    d = m.joint_dynamics(m.home)
    c = Controller(ControllerConfig(kind="enhanced"))
    l = m.ik(m.home).lengths_m
    z = np.zeros(6)
    c.update(0.0, 0.0, l, z, l, z, z, d.M, d.V, d.G)
    upd = median_us(lambda: c.update(0.5, 1e-3, l, z, l, z, z, d.M, d.V, d.G), 2000 if quick else 20000)
    opts = RunOptions(duration_s=2.0 if quick else 10.0)
    setup = SimulationSetup(opts)
    warm_up_kernels(setup)
    rtf = [simulate(opts, setup, warm=False)[0]["realtime_factor"] for _ in range(1 if quick else 5)]
    return {"servo_update_us": upd, "sim_realtime_factor": float(np.median(rtf)),
            "sim_realtime_factor_runs": [float(r) for r in rtf]}


def bench_transport(quick: bool = False) -> dict:
    """Snapshot codec (``codec_us``: encode + decode of one snapshot; the servo's own calls alone:
    ``codec_decode_snapshot_us``, ``codec_encode_state_us``); zenoh one-way latency between two processes on loopback and session start-up, with the
    run's authentication and access control (``zenoh_one_way_us``, as a launch runs) and without."""
    from .bench_rt import codec_parts_us, codec_us, zenoh_auth_cost

    return {"codec_us": codec_us(1000 if quick else 5000), **codec_parts_us(1000 if quick else 5000),
            **zenoh_auth_cost(600 if quick else 3000, rounds=1 if quick else 6, opens=2 if quick else 3)}


def bench_loop(quick: bool = False) -> dict:
    """The real servo loop (a spm launch run) beside a bare loop on the same deadlines."""
    from .bench_rt import loop_comparison

    return loop_comparison(3.0 if quick else 10.0)


SECTIONS = {"model": bench_model, "servo": bench_servo, "transport": bench_transport, "loop": bench_loop}


def run(sections=None, quick: bool = False) -> dict:
    out = {}
    for name, fn in SECTIONS.items():
        if sections and name not in sections:
            continue
        out.update(fn(quick=quick))
    return out
