"""The gate accepts only the plausible: a sequence no single message can lock, and the physics the servo knows.

Genuine snapshots are the dynamics server's own computation (``dynamics_server.compute``) from
states the servo published; each forgery changes one thing and must be rejected under its
own reason, with the genuine stream accepted around it.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynamics_server.compute import DynamicsComputer
from protocol.codec import encode
from protocol.gate import RESYNC_AFTER, SEQ_PER_MS, SEQ_SLACK, SnapshotGate
from protocol.messages import DynamicsSnapshot, ServoState
from protocol.plausibility import PlausibilityBounds, PlausibilityCheck, StateHistory

RUN = 0x5EED_0000_1111_2222
MS = 1_000_000


@pytest.fixture(scope="module")
def rig(model):
    """The servo's side (history, check) and a server computing genuine snapshots from its states."""
    bounds = PlausibilityBounds.from_model(model)
    return model, bounds


class Servo:
    """The servo's states (a gentle motion about home) and the genuine snapshots answering them."""

    def __init__(self, model, bounds):
        self.model = model
        self.history = StateHistory()
        self.gate = SnapshotGate(RUN, plausibility=PlausibilityCheck(model, self.history, bounds))
        self.computer = DynamicsComputer(model)
        self.seq = 1_000_000
        self.k = 0

    def state(self, k: int) -> ServoState:
        t = 1e-3 * k
        pose = self.model.home + np.array([0.01 * np.sin(t), 0.005, 0.002 * np.cos(3 * t), 0.01, -0.02, 0.03 * t])
        twist = np.array([0.01 * np.cos(t), 0, -0.006 * np.sin(3 * t), 0, 0, 0.03])
        s = ServoState.empty()
        s.run_id, s.seq, s.sample_time_ns = RUN, k, 10 * MS + k * MS
        s.legs_m[:] = self.model.ik(pose).lengths_m
        s.leg_rates_mps[:] = self.model.leg_rates(pose, twist)[0]
        return s

    def publish(self) -> ServoState:
        s = self.state(self.k)
        self.history.record(s)
        self.k += 1
        return s

    def snapshot(self, state: ServoState, seq: int | None = None) -> DynamicsSnapshot:
        assert self.computer.compute(state.legs_m, state.leg_rates_mps)
        snap = DynamicsSnapshot.empty()
        snap.set_terms(self.computer.data)
        snap.run_id, snap.state_seq, snap.state_sample_time_ns = RUN, state.seq, state.sample_time_ns
        snap.seq = self.seq if seq is None else seq
        if seq is None:
            self.seq += 1
        snap.compute_start_ns = snap.compute_end_ns = snap.publish_time_ns = state.sample_time_ns + 2 * MS
        snap.server_id = "dynamics-server/cafe0001"
        return snap

    def now(self) -> int:
        return 10 * MS + self.k * MS


def test_genuine_snapshots_pass_and_each_forgery_is_rejected_under_its_reason(rig):
    model, bounds = rig
    sv = Servo(model, bounds)
    g = sv.gate

    def offer(snap) -> bool:
        return g.offer(encode(snap), sv.now()) is not None

    forgeries = {
        "implausible_inertia": lambda s: s.M.__imul__(30.0),  # the model's inertia x30
        "implausible_gravity": lambda s: s.G.__iadd__(np.array([0, 0, 40.0, 0, 0, 0])),
        "implausible_velocity": lambda s: s.V.__iadd__(5e4),
        "jacobian_mismatch": lambda s: s.J.__setitem__((0, 0), s.J[0, 0] + 1e-3),
        "twist_mismatch": lambda s: s.twist.__iadd__(np.array([0.05, 0, 0, 0, 0, 0])),
        "pose_mismatch": lambda s: s.pose.__iadd__(np.array([0, 0, 0.002, 0, 0, 0])),
    }
    for _ in range(5):
        assert offer(sv.snapshot(sv.publish()))
    for reason, forge in forgeries.items():
        snap = sv.snapshot(sv.publish())
        forge(snap)
        if reason in ("implausible_inertia",):
            snap.M[:] = 0.5 * (snap.M + snap.M.T)  # still symmetric positive definite: it decodes
        assert not offer(snap), reason
        assert g.counts[reason] == 1, (reason, {k: v for k, v in g.counts.items() if v})
        assert offer(sv.snapshot(sv.publish())), f"the genuine stream after a {reason} forgery"
    # a snapshot computed from a forged state (legs +2 mm, the real seq and time): the servo never had those legs
    real = sv.publish()
    forged = ServoState(real.run_id, real.seq, real.sample_time_ns, real.legs_m + 0.002, real.leg_rates_mps.copy(), 0, 0)
    assert not offer(sv.snapshot(forged)) and g.counts["pose_mismatch"] == 2
    # an answer to a state the servo never published, or with another sample time
    past = sv.state(sv.k - 3)
    ghost = ServoState(RUN, past.seq + 5000, past.sample_time_ns, past.legs_m, past.leg_rates_mps, 0, 0)
    assert not offer(sv.snapshot(ghost)) and g.counts["unknown_state"] == 1
    s = sv.publish()
    s2 = ServoState(s.run_id, s.seq, s.sample_time_ns + 1, s.legs_m, s.leg_rates_mps, 0, 0)
    assert not offer(sv.snapshot(s2)) and g.counts["unknown_state"] == 2
    assert offer(sv.snapshot(sv.publish()))
    assert g.accepted == 5 + len(forgeries) + 1


def test_a_huge_sequence_jump_is_rejected_and_locks_nobody_out(rig):
    model, bounds = rig
    sv = Servo(model, bounds)
    g = sv.gate
    for _ in range(3):
        assert g.offer(encode(sv.snapshot(sv.publish())), sv.now()) is not None
    # a genuine snapshot re-sent with its seq raised by 10^9 (what an attacker with the server's credentials did)
    jumped = sv.snapshot(sv.publish())
    jumped.seq += 10 ** 9
    assert g.offer(encode(jumped), sv.now()) is None and g.counts["seq_jump"] == 1
    for _ in range(20):  # the real server goes on, not one of its snapshots lost
        assert g.offer(encode(sv.snapshot(sv.publish())), sv.now()) is not None
    assert g.counts["replayed"] == 0


def test_the_window_grows_with_the_time_since_the_last_snapshot(rig):
    model, bounds = rig
    sv = Servo(model, bounds)
    g = sv.gate
    g.offer(encode(sv.snapshot(sv.publish())), sv.now())
    # 100 ms later a server that lost snapshots may be up to SLACK + 100 ms x rate ahead, not more
    for _ in range(100):
        sv.publish()
    allowed = SEQ_SLACK + SEQ_PER_MS * 100
    late = sv.snapshot(sv.publish(), seq=g.last_seq + int(allowed) - 5)
    assert g.offer(encode(late), sv.now()) is not None
    too_far = sv.snapshot(sv.publish(), seq=g.last_seq + int(SEQ_SLACK + SEQ_PER_MS * 2) + 10)
    assert g.offer(encode(too_far), sv.now()) is None and g.counts["seq_jump"] == 1


def test_a_floor_raised_inside_the_window_is_followed_back_to_the_servers_stream(rig):
    model, bounds = rig
    sv = Servo(model, bounds)
    g = sv.gate
    for _ in range(3):
        g.offer(encode(sv.snapshot(sv.publish())), sv.now())
    # a plausible forgery 200 ahead (inside the window): it is accepted, and the real stream is below it
    ahead = sv.snapshot(sv.publish(), seq=sv.seq + 200)
    assert g.offer(encode(ahead), sv.now()) is not None
    lost = 0
    for _ in range(3 * RESYNC_AFTER):
        if g.offer(encode(sv.snapshot(sv.publish())), sv.now()) is None:
            lost += 1
    assert lost == RESYNC_AFTER - 1 and g.resynced == 1  # a few snapshots, not the next 200
    assert g.counts["replayed"] == RESYNC_AFTER - 1


def test_forgetting_the_sequence_takes_up_a_restarted_server(rig):
    model, bounds = rig
    sv = Servo(model, bounds)
    g = sv.gate
    g.offer(encode(sv.snapshot(sv.publish())), sv.now())
    sv.seq += 10 ** 9  # a restarted server: its sequence starts far above (the wall clock's microseconds)
    assert g.offer(encode(sv.snapshot(sv.publish())), sv.now()) is None and g.counts["seq_jump"] == 1
    g.forget_sequence()  # its predecessor's liveliness token went away
    assert g.offer(encode(sv.snapshot(sv.publish())), sv.now()) is not None


def test_the_bounds_come_from_the_workspace_and_are_the_same_every_start(model):
    a, b = PlausibilityBounds.from_model(model), PlausibilityBounds.from_model(model)
    assert a == b and a.samples >= 400
    home = model.joint_dynamics(model.home)
    ev = np.linalg.eigvalsh(home.M)
    assert a.lam_lo_kg < ev[0] and ev[-1] < a.lam_hi_kg
    assert a.lam_hi_kg < 30 * ev[-1] / 2  # an inertia 30 times the model's is out of bounds anywhere
