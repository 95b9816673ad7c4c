"""SnapshotGate: every offered payload is either accepted or counted under exactly one rejection reason."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.codec import DECODE_REASONS, encode
from protocol.gate import GATE_REASONS, REJECTION_REASONS, SnapshotGate
from protocol.messages import DynamicsSnapshot

RUN = 0x1234_5678_9ABC_DEF0
NOW = 5_000_000_000


def snapshot(seq: int, run_id: int = RUN, sample_ns: int = NOW - 3_000_000, converged: bool = True) -> bytes:
    s = DynamicsSnapshot.empty()
    s.run_id, s.seq, s.state_seq, s.state_sample_time_ns = run_id, seq, seq, sample_ns
    s.compute_start_ns, s.compute_end_ns, s.publish_time_ns = 1, 2, 3
    s.M = 20.0 * np.eye(6)
    s.fk_converged, s.fk_iterations, s.fk_residual_m = converged, 2, 1e-12
    s.server_id = "dyn"
    return encode(s)


def accounted(g: SnapshotGate, offered: int) -> None:
    assert set(g.counts) == set(REJECTION_REASONS)
    assert g.accepted + sum(g.counts.values()) == offered == g.offered


def test_accepts_increasing_sequence_and_rejects_each_reason():
    g = SnapshotGate(RUN)
    assert g.offer(snapshot(1), NOW).seq == 1
    assert g.offer(snapshot(3), NOW).seq == 3  # gaps are fine
    assert g.offer(snapshot(3), NOW) is None and g.counts["replayed"] == 1
    assert g.offer(snapshot(2), NOW) is None and g.counts["replayed"] == 2
    assert g.offer(snapshot(9, run_id=RUN + 1), NOW) is None and g.counts["foreign_run"] == 1
    assert g.offer(snapshot(10, sample_ns=NOW + 10_000_000), NOW) is None and g.counts["from_future"] == 1
    assert g.offer(snapshot(10, sample_ns=NOW + 100_000), NOW).seq == 10  # inside the tolerance
    assert g.offer(snapshot(11, converged=False), NOW) is None and g.counts["fk_not_converged"] == 1
    assert g.offer(b"\x93\x01\x02\x03", NOW) is None and g.counts["malformed"] == 1
    assert g.offer(b"x" * 5000, NOW) is None and g.counts["too_large"] == 1
    assert g.offer(None, NOW) is None and g.counts["malformed"] == 2
    assert g.offer(snapshot(12), None) is None and g.counts["internal"] == 1  # a bad now_ns never raises
    assert g.last_error
    assert g.accepted == 3 and g.last_seq == 10
    accounted(g, 12)
    assert g.rejected == 9


def test_rejected_snapshots_do_not_move_the_sequence():
    g = SnapshotGate(RUN)
    g.offer(snapshot(5, converged=False), NOW)
    g.offer(snapshot(6, run_id=1), NOW)
    assert g.last_seq is None
    assert g.offer(snapshot(1), NOW).seq == 1


def test_counts_keys_cover_decode_and_gate_reasons():
    assert set(DECODE_REASONS) | set(GATE_REASONS) | {"internal"} == set(REJECTION_REASONS)
    g = SnapshotGate(RUN)
    assert all(v == 0 for v in g.counts.values()) and g.accepted == 0


@pytest.mark.parametrize("bad", [-1, 2**64, True, 1.0, "1"])
def test_constructor_validates_run_id(bad):
    with pytest.raises(ValueError):
        SnapshotGate(bad)
    with pytest.raises(ValueError):
        SnapshotGate(RUN, future_tolerance_ns=-1)


EVENTS = st.one_of(
    st.tuples(st.just("ok"), st.integers(0, 40)),
    st.tuples(st.just("foreign"), st.integers(0, 40)),
    st.tuples(st.just("future"), st.integers(0, 40)),
    st.tuples(st.just("noconv"), st.integers(0, 40)),
    st.tuples(st.just("junk"), st.binary(max_size=64)),
    st.tuples(st.just("trunc"), st.integers(1, 40)),
)


@given(events=st.lists(EVENTS, max_size=40))
def test_counters_account_for_every_offer(events):
    g = SnapshotGate(RUN)
    last = None
    expected = dict.fromkeys(REJECTION_REASONS, 0)
    accepted = 0
    for kind, arg in events:
        if kind == "junk":
            out = g.offer(arg, NOW)
            assert out is None or out.run_id == RUN
            if out is not None:  # pragma: no cover - random bytes are never a valid snapshot
                accepted += 1
            continue
        if kind == "trunc":
            data = snapshot(arg)[: -arg]
            assert g.offer(data, NOW) is None
            continue
        data = {"ok": lambda s: snapshot(s),
                "foreign": lambda s: snapshot(s, run_id=RUN ^ 1),
                "future": lambda s: snapshot(s, sample_ns=NOW + 1_000_000),
                "noconv": lambda s: snapshot(s, converged=False)}[kind](arg)
        out = g.offer(data, NOW)
        if kind == "foreign":
            reason = "foreign_run"
        elif last is not None and arg <= last:
            reason = "replayed"
        elif kind == "future":
            reason = "from_future"
        elif kind == "noconv":
            reason = "fk_not_converged"
        else:
            reason = None
        if reason is None:
            assert out is not None and out.seq == arg
            last = arg
            accepted += 1
        else:
            assert out is None
            expected[reason] += 1
    assert g.accepted == accepted
    for reason in ("foreign_run", "replayed", "from_future", "fk_not_converged"):
        assert g.counts[reason] == expected[reason], reason
    assert g.counts["internal"] == 0
    accounted(g, len(events))
