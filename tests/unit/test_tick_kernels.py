"""The per-tick helper kernels against the plain numpy they replace: the same bits, and the same fallbacks."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from hil.sim_drive import clip_and_quantize, copy_truth, latch_command
from servo_loop.velocity import velocity_update, velocity_update_into
from spm_model.data import DynamicsData, copy_terms

FINITE = st.floats(-1e4, 1e4, allow_nan=False)


def vec(n):
    return st.lists(FINITE, min_size=n, max_size=n).map(np.array)


@given(vec(6), vec(6), vec(36), vec(6), vec(6), vec(36))
def test_copy_terms_kernel_copies_exactly_what_numpy_assigns(pose, twist, M, V, G, J):
    src = DynamicsData()
    src.pose[:], src.twist[:], src.M[:], src.V[:], src.G[:], src.J[:] = pose, twist, M.reshape(6, 6), V, G, \
        J.reshape(6, 6)
    dst = DynamicsData()
    arrays = [dst.pose, dst.twist, dst.M, dst.V, dst.G, dst.J]
    copy_terms(dst, src)
    for name in ("pose", "twist", "M", "V", "G", "J"):
        assert getattr(dst, name).tobytes() == getattr(src, name).tobytes(), name
    assert all(a is b for a, b in zip(arrays, [dst.pose, dst.twist, dst.M, dst.V, dst.G, dst.J]))  # in place


def test_copy_terms_falls_back_to_numpy_for_other_arrays():
    src = DynamicsData()
    src.M[:] = np.arange(36.0).reshape(6, 6)
    src.pose = np.arange(6, dtype=np.float32)  # another dtype: numpy converts
    src.J = np.asfortranarray(np.arange(36.0).reshape(6, 6))  # another layout
    dst = DynamicsData()
    copy_terms(dst, src)
    assert np.array_equal(dst.pose, np.arange(6.0)) and np.array_equal(dst.J, src.J) and np.array_equal(dst.M, src.M)
    ro = DynamicsData()
    ro.V.flags.writeable = False
    try:
        copy_terms(ro, src)
    except ValueError:  # numpy's error for a read-only target, as before
        pass
    else:
        raise AssertionError("copied into a read-only array")


@given(st.lists(st.integers(-10**6, 10**6), min_size=12, max_size=12), st.floats(0.0, 5e-3), st.booleans(), vec(6))
def test_velocity_update_into_is_velocity_update_then_copies(counts, dt, primed, v0):
    c, prev = np.array(counts[:6], dtype=np.int64), np.array(counts[6:], dtype=np.int64)
    pos = c * 2.08e-6
    v1, p1 = v0.copy(), prev.copy()
    a = velocity_update(c, p1, 2.08e-6, dt, 6.4e-4, v1, primed)
    v2, p2, legs, rates = v0.copy(), prev.copy(), np.empty(6), np.empty(6)
    b = velocity_update_into(c, p2, 2.08e-6, dt, 6.4e-4, v2, primed, pos, legs, rates)
    assert a == b and v1.tobytes() == v2.tobytes() == rates.tobytes() and p1.tobytes() == p2.tobytes()
    assert legs.tobytes() == pos.tobytes()


@given(vec(6), st.floats(1.0, 1e3), st.sampled_from([0.0, 0.35, 1.0]), st.booleans())
def test_latch_command_is_clip_and_quantize_then_the_copy(force, peak, step, at_once):
    out1, out2 = np.zeros(6), np.zeros(6)
    u = np.full(6, 7.0)
    r1 = clip_and_quantize(force, peak, step, out1)
    r2 = latch_command(force, peak, step, out2, u, at_once)
    assert r1 == r2 and out1.tobytes() == out2.tobytes()
    assert u.tobytes() == (out1 if at_once else np.full(6, 7.0)).tobytes()
    bad = force.copy()
    bad[2] = np.nan
    u[:] = 7.0
    assert latch_command(bad, peak, step, out2, u, True) == -1 and np.all(u == 7.0)


@given(vec(6), vec(6), vec(9))
def test_copy_truth_copies_the_three_blocks(pose, legs, dist):
    state = np.concatenate([pose, np.zeros(6)])
    a, b, c = np.empty(6), np.empty(6), np.empty(9)
    copy_truth(a, b, c, state, legs, dist)
    assert a.tobytes() == pose.tobytes() and b.tobytes() == legs.tobytes() and c.tobytes() == dist.tobytes()


# ---- the packed per-tick kernels against the code they stand for: the same bits


@given(st.sampled_from(["conventional", "enhanced", "pid"]), vec(6), vec(6), vec(36), vec(6),
       st.floats(0.0, 3e-2), st.integers(1, 4))
def test_packed_controller_update_is_controller_update_on_separate_arrays(kind, e, ed, M, V, dt, n):
    from servo_loop.controllers import Controller, ControllerConfig, controller_update

    c = Controller(ControllerConfig(kind=kind))
    gains, state, u, s, phi = c.gains.copy(), c.state.copy(), np.zeros(6), np.zeros(6), np.zeros(6)
    l_d, ld_d, ldd_d = np.full(6, 0.6), np.zeros(6), np.full(6, 0.1)
    l, ld = l_d + e * 1e-6, ld_d + ed * 1e-5
    Mm, G = (M.reshape(6, 6) * 1e-3 + np.eye(6) * 20.0), V * 0.5
    for i in range(n):
        t = i * dt
        c.update(t, dt, l, ld, l_d, ld_d, ldd_d, Mm, V, G)
        controller_update(c.kind, gains, state, t, dt, l, ld, l_d, ld_d, ldd_d, Mm, V, G, c.pid_int_limit_n, u, s,
                          phi)
    assert c.u.tobytes() == u.tobytes() and c.s.tobytes() == s.tobytes() and c.phi_hat.tobytes() == phi.tobytes()
    assert c.state.tobytes() == state.tobytes() and c.gains.tobytes() == gains.tobytes()
    assert all(a.base is c._buf for a in (c.u, c.s, c.phi_hat, c.state))  # views: written in place


@given(st.lists(st.integers(-40, 40), min_size=6, max_size=6), st.booleans(), vec(6), vec(6),
       st.sampled_from([0.0, 5e-4, 1e-3, 2e-3, float("nan")]), st.floats(0.0, 1.0))
def test_packed_leg_checks_is_leg_checks_with_the_limits_and_max_dt(dcounts, primed, dl, v, dt, t):
    from servo_loop.supervisor import Supervisor, SupervisorLimits, leg_checks, leg_checks_packed

    sup = Supervisor(SupervisorLimits(), (0.5, 0.8), 1e-3)
    lim = sup.lim
    q = 2.08e-6
    prev = np.full(6, 300_000, dtype=np.int64)
    counts = prev + np.array(dcounts, dtype=np.int64)
    pos = (counts + 0.5) * q
    vel, l_d, ld_d = v * 1e-4, pos + dl * 1e-6, v * 1e-5
    f1, f2 = np.full(6, np.nan), np.full(6, np.nan)
    f1[0] = f2[0] = 0.2
    p1, p2, o1, o2 = prev.copy(), prev.copy(), np.zeros(3), np.zeros(3)
    r1 = leg_checks(counts, p1, primed, pos, vel, l_d, ld_d, np.zeros(6), q, max(dt, sup.period_s), t, sup.lo, sup.hi,
                    lim.max_leg_speed_mps, lim.max_tracking_error_m, lim.frozen_encoder_s, lim.frozen_min_rate_mps,
                    f1, o1)
    r2 = leg_checks_packed(counts, p2, primed, pos, vel, l_d, ld_d, q, dt, t, sup._limits, f2, o2)
    assert r1 == r2 and p1.tobytes() == p2.tobytes() and f1.tobytes() == f2.tobytes() and o1.tobytes() == o2.tobytes()


@given(st.floats(0.0, 10.0), st.integers(0, 10**6), st.integers(0, 10**9), st.floats(0.0, 1.0),
       st.lists(st.integers(0, 10**12), min_size=6, max_size=6), st.booleans(), vec(6),
       st.lists(st.integers(-1, 2**62), min_size=4, max_size=4), st.floats(-1e3, 1e6), st.integers(0, 4),
       st.lists(st.integers(0, 2**15), min_size=5, max_size=5), st.booleans(), st.integers(0, 2**62),
       st.integers(-1, 10**7))
def test_pack_tick_row_is_the_numpy_assignments_around_pack_row(t_s, k, late, dt, stamps, est, x, ids, age, status,
                                                                 ints, new, wake, pns):
    from servo_loop.active_dynamics import ActiveDynamics
    from servo_loop.loop import _LEGS0, _POSE_DES0, _SNAP_SEQ, _TAIL_END, _W_HAT0, pack_row, pack_tick_row
    from servo_loop.record import COLUMNS
    from protocol.messages import DynamicsSnapshot

    act = ActiveDynamics()
    snap = DynamicsSnapshot.empty()
    snap.seq, snap.state_seq, snap.publish_time_ns, snap.compute_start_ns, snap.compute_end_ns = \
        ids[0], ids[1], 5, ids[2] % 10**9, ids[2] % 10**9 + ids[3] % 10**7
    act.accept(snap, 5 + ids[3])
    drive_state, st_read, st_write, misses, reason = ints

    c0, c1, c2, c3, c4, c5 = sorted(stamps)
    vs = [x * (i + 1) for i in range(8)]
    J, M = np.arange(36.0).reshape(6, 6) * 0.1, np.eye(6) * 3.0 + 0.01
    ref, row = np.full(len(COLUMNS), np.nan), np.full(len(COLUMNS), np.nan)
    ref[0:10] = (t_s, k, late * 1e-3, dt * 1e6, (c1 - c0) * 1e-3, (c2 - c1) * 1e-3, (c3 - c2) * 1e-3,
                 (c4 - c3) * 1e-3, (c5 - c4) * 1e-3, (c5 - c0) * 1e-3)
    pack_row(ref, _LEGS0, *vs[:7], _POSE_DES0, vs[7], _W_HAT0, J, M, est)
    ref[_SNAP_SEQ:_TAIL_END] = (
        act.seq, act.state_seq, age, status, drive_state, st_read, st_write, misses, reason, 1.0 if new else 0.0,
        act.transport_ns * 1e-3 if new else np.nan, act.compute_ns * 1e-3 if new else np.nan, wake,
        pns * 1e-3 if pns >= 0 else np.nan)
    pack_tick_row(row, t_s, k, late, dt, c0, c1, c2, c3, c4, c5, _LEGS0, *vs[:7], _POSE_DES0, vs[7], _W_HAT0, J, M,
                  est, act.row_ids, age, status, drive_state, st_read, st_write, misses, reason, new, wake, pns)
    assert row.tobytes() == ref.tobytes()


def test_compute_into_a_snapshot_gives_what_compute_then_set_terms_gives():
    from dynamics_server.compute import DynamicsComputer
    from protocol.messages import DynamicsSnapshot
    from spm_model import PlatformModel

    m = PlatformModel()
    a, b = DynamicsComputer(m), DynamicsComputer(m)
    rng = np.random.default_rng(3)
    snap_a, snap_b = DynamicsSnapshot.empty(), DynamicsSnapshot.empty()
    for i in range(12):
        pose = m.home + rng.uniform(-1, 1, 6) * np.array([0.03, 0.03, 0.02, 0.05, 0.05, 0.1])
        legs = m.ik(pose).lengths_m if i != 5 else np.full(6, np.nan)  # one impossible state: FK fails
        rates = rng.normal(size=6) * 0.05
        ok_a = a.compute(legs, rates)
        if ok_a:
            snap_a.set_terms(a.data)
        ok_b = b.compute_into(legs, rates, snap_b)
        assert ok_a == ok_b == (i != 5) and a.guess.tobytes() == b.guess.tobytes()
        if ok_a:
            assert (snap_a.fk_iterations, snap_a.fk_residual_m, snap_a.fk_converged) == \
                (snap_b.fk_iterations, snap_b.fk_residual_m, snap_b.fk_converged)
            for name in ("pose", "twist", "M", "V", "G", "J"):
                assert getattr(snap_a, name).tobytes() == getattr(snap_b, name).tobytes(), name
