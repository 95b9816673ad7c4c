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
