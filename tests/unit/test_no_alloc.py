"""No kernel allocates: NRT allocation counts are the same for 1 and 200 calls inside a jitted loop."""

import numpy as np
import pytest
from numba import njit
from numba.core.runtime import _nrt_python, rtsys

from spm_model import dynamics as dyn
from spm_model import kinematics as kin

_nrt_python.memsys_enable_stats()


@njit
def _loop_ik(n, v, pose, R, arms, units, lengths):
    for _ in range(n):
        kin.leg_geometry(v, pose, R, arms, units, lengths)


@njit
def _loop_fk(n, v, lengths, guess, out, work, piv):
    for _ in range(n):
        kin.forward_kinematics(v, lengths, guess, out, work, piv, 1e-10, 30)


@njit
def _loop_traj(n, v, pose, rate, acc, l, ld, ldd, work):
    for _ in range(n):
        kin.legs_from_pose_derivatives(v, pose, rate, acc, l, ld, ldd, work)


@njit
def _loop_jsd(n, v, pose, twist, g, M, V, G, J, work, piv):
    for _ in range(n):
        dyn.joint_space_dynamics(v, pose, twist, g, M, V, G, J, work, piv)


@njit
def _loop_id(n, v, pose, twist, acc, wrench, g, u, work, piv):
    for _ in range(n):
        dyn.inverse_dynamics(v, pose, twist, acc, wrench, g, u, work, piv)


@njit
def _loop_rk4(n, v, state, u, wrench, g, work, piv):
    for _ in range(n):
        dyn.rk4_step(v, state, u, wrench, g, 1e-3, 2, work, piv)


def _allocs(fn, *args):
    fn(1, *args)  # compile
    s0 = rtsys.get_allocation_stats().alloc
    fn(1, *args)
    s1 = rtsys.get_allocation_stats().alloc
    fn(200, *args)
    s2 = rtsys.get_allocation_stats().alloc
    return s1 - s0, s2 - s1


@pytest.mark.parametrize("which", ["ik", "fk", "traj", "joint_space_dynamics", "inverse_dynamics", "rk4"])
def test_kernel_does_not_allocate(model, which):
    v = model.vector
    pose = model.home + np.array([0.01, 0.02, 0.01, 0.02, 0.03, 0.05])
    tw = np.array([0.1, 0.2, 0.1, 0.3, 0.2, 0.1])
    kw, dw = kin.KinematicsWork(), dyn.DynamicsWork()
    g = model.gravity
    z = np.zeros(6)
    args = {
        "ik": (_loop_ik, v, pose, kw.R, kw.arms, kw.units, kw.lengths),
        "fk": (_loop_fk, v, model.ik(pose).lengths_m, model.home, np.empty(6), kw.fk, kw.piv),
        "traj": (_loop_traj, v, pose, tw, tw, np.empty(6), np.empty(6), np.empty(6), kw.traj),
        "joint_space_dynamics": (_loop_jsd, v, pose, tw, g, dw.M, dw.V, dw.G, dw.J, dw.dyn, dw.piv),
        "inverse_dynamics": (_loop_id, v, pose, tw, tw, z, g, dw.u, dw.dyn, dw.piv),
        "rk4": (_loop_rk4, v, np.concatenate([pose, z]), model.static_forces(pose), z, g, dw.rk, dw.piv),
    }[which]
    one, many = _allocs(*args)
    assert many == one, f"{which}: {many - one} allocations in 199 extra calls"


def _snapshot_payloads(n):
    from protocol.codec import encode
    from protocol.messages import DynamicsSnapshot

    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        s = DynamicsSnapshot.empty()
        s.run_id, s.seq, s.state_seq, s.fk_converged = 7, 100 + k, k, True
        A = rng.normal(size=(6, 6))
        s.M[:] = A @ A.T + 6 * np.eye(6)
        s.V[:], s.G[:], s.pose[:] = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        out.append(encode(s))
    return out


def test_the_servo_allocates_no_snapshot_per_received_one():
    """The gate decodes every payload into one of its two preallocated snapshots, into their own arrays.

    Checked three ways over 3000 snapshots: every accepted one is one of the two buffers, whose
    arrays keep their memory; no ``DynamicsSnapshot`` object comes into being; and the heap does
    not grow (the transient msgpack objects of one message are all that is ever allocated).
    """
    import gc
    import tracemalloc

    from protocol.gate import SnapshotGate
    from protocol.messages import DynamicsSnapshot

    payloads = _snapshot_payloads(3200)
    gate = SnapshotGate(7)
    for p in payloads[:200]:  # warm-up: first calls compile, caches fill
        gate.offer(p, 10 ** 18)
    buffers = {id(b) for b in gate._buffers}
    data_ptrs = {(id(b), a): getattr(b, a).ctypes.data for b in gate._buffers for a in ("pose", "twist", "M", "V",
                                                                                           "G", "J")}

    def live_snapshots():
        # by type: an object whose attribute access raises (canopen's placeholder network, once imported) is no snapshot
        return sum(issubclass(type(o), DynamicsSnapshot) for o in gc.get_objects())

    n0 = live_snapshots()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    seen = set()
    for p in payloads[200:]:
        snap = gate.offer(p, 10 ** 18)
        assert snap is not None
        seen.add(id(snap))
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert gate.accepted == 3200 and seen == buffers  # both buffers, nothing else
    assert all(getattr(b, a).ctypes.data == data_ptrs[(id(b), a)] for b in gate._buffers
               for a in ("pose", "twist", "M", "V", "G", "J"))
    assert live_snapshots() == n0
    assert grown < 4096, f"the heap grew by {grown} bytes over 3000 snapshots"
