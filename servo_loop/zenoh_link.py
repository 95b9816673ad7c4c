"""The servo's dynamics link over zenoh: publish the servo state, take the newest accepted snapshot.

No Python callback runs on the snapshot path: snapshots land in a small ring channel, ``poll``
drains it with ``try_recv`` (never blocks; at most ``ring_depth`` per tick, the oldest first) and
passes every payload through the ``protocol.gate.SnapshotGate`` (decoding, run id, order, time and
FK checks, each rejection counted); the newest accepted one is used. The state is published with ``express`` (no batching), real-time priority and
``DROP`` congestion control, so the servo never waits for the network. The dynamics server's
liveliness token is watched through a FIFO channel polled every tick: when it goes (the server
died, or its link did), ``server_lost`` tells the loop to fall back at once instead of waiting
for the snapshot age, and the gate forgets the lost server's sequence numbers so that a
restarted one is taken up. Every state the link publishes is kept (``StateHistory``), so that
the gate can check each snapshot against the state it answers and the servo's own model
(``protocol.plausibility``). Every payload that arrives on the snapshot key is also counted, by a
second subscriber on a ring of ``COUNT_DEPTH`` drained every tick (no Python callback either: a
callback takes the GIL from a zenoh thread and can stall the loop, docs/architecture.md):
``superseded = arrived - offered`` is what the snapshot ring
overwrote (more than ``ring_depth`` payloads between two ticks, or before the loop started),
so every arrival is accounted for as accepted, rejected with a reason, or superseded.
"""

from __future__ import annotations

import zenoh

from protocol.codec import ServoStateEncoder
from protocol.gate import REJECTION_REASONS, SnapshotGate
from protocol.keys import Keys
from protocol.link import DynamicsLink
from protocol.messages import DynamicsSnapshot, ServoState
from protocol.plausibility import PlausibilityBounds, PlausibilityCheck, StateHistory

COUNT_DEPTH = 4096  # arrivals counted exactly while fewer than this arrive between two ticks


class ZenohLink(DynamicsLink):
    """The real dynamics server over a zenoh session (``protocol.link.DynamicsLink``).

    Declares its publisher and subscribers on construction and undeclares them in ``close``
    (or at the end of a ``with`` block); the session itself belongs to the caller.
    """

    name = "zenoh"

    def __init__(self, session: zenoh.Session, keys: Keys, run_id: int, ring_depth: int = 8, model=None,
                 bounds: PlausibilityBounds | None = None):
        """``model``: the servo's ``PlatformModel``; with it every snapshot is also checked for plausibility
        against the states this link published (``protocol.plausibility``; ``bounds`` default from the model)."""
        self.session = session
        self.keys = keys
        self.history = StateHistory()
        check = None if model is None else PlausibilityCheck(model, self.history, bounds)
        self.gate = SnapshotGate(run_id, plausibility=check)
        self.ring_depth = ring_depth
        self._handles = []
        self._closed = False
        try:
            self.pub = self._keep(session.declare_publisher(keys.servo_state, express=True,
                                                            priority=zenoh.Priority.REAL_TIME,
                                                            congestion_control=zenoh.CongestionControl.DROP))
            self.sub = self._keep(session.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(ring_depth)))
            self.alive_sub = self._keep(session.liveliness().declare_subscriber(
                keys.alive_dynamics, zenoh.handlers.FifoChannel(64), history=True))
            self._count_sub = self._keep(session.declare_subscriber(keys.snapshot,
                                                                    zenoh.handlers.RingChannel(COUNT_DEPTH)))
        except BaseException:
            self.close()
            raise
        self.arrived = 0
        self._alive = False
        self._lost = False  # the server's token went away since the last accepted snapshot
        self.server_losses = 0
        self.liveliness_events = 0
        self._encode = ServoStateEncoder()
        self.published = 0
        self.publish_errors = 0

    def _keep(self, handle):
        self._handles.append(handle)
        return handle

    @property
    def server_alive(self) -> bool:
        return self._alive

    @property
    def server_lost(self) -> bool:
        return self._lost

    def _count_arrivals(self) -> None:
        s = self._count_sub.try_recv()
        while s is not None:
            self.arrived += 1
            s = self._count_sub.try_recv()

    @property
    def counts(self) -> dict:
        c = dict(self.gate.counts)
        c["accepted"] = self.gate.accepted
        c["resynced"] = self.gate.resynced
        c["offered"] = self.gate.offered
        c["arrived"] = self.arrived
        c["superseded"] = max(0, self.arrived - self.gate.offered)  # overwritten in the ring between ticks
        c["server_losses"] = self.server_losses
        c["published_states"] = self.published
        c["publish_errors"] = self.publish_errors
        c["liveliness_events"] = self.liveliness_events
        return c

    def rejected(self) -> dict:
        """Rejected snapshots by reason, only the reasons that occurred (for telemetry)."""
        return {k: int(v) for k, v in self.gate.counts.items() if v and k in REJECTION_REASONS}

    def start(self, now_ns: int) -> None:
        self.drain_liveliness()

    def drain_liveliness(self) -> None:
        """Take in the server's liveliness events (also called by the process while it waits to start)."""
        ev = self.alive_sub.try_recv()
        while ev is not None:
            self.liveliness_events += 1
            alive = ev.kind == zenoh.SampleKind.PUT
            if self._alive and not alive:
                self._lost = True
                self.server_losses += 1
                self.gate.forget_sequence()  # a restarted server starts a new sequence
            self._alive = alive
            ev = self.alive_sub.try_recv()

    def poll(self, now_ns: int, state: ServoState) -> DynamicsSnapshot | None:
        self.drain_liveliness()
        self._count_arrivals()
        best = None
        for _ in range(self.ring_depth):
            s = self.sub.try_recv()
            if s is None:
                break
            snap = self.gate.offer(s.payload.to_bytes(), now_ns)
            if snap is not None:
                best = snap
        if best is not None:
            self._lost = False
        return best

    def publish(self, state: ServoState, now_ns: int) -> None:
        self.history.record(state)  # what the snapshots answering it are checked against
        try:
            self.pub.put(self._encode(state))
            self.published += 1
        except (zenoh.ZError, ValueError):  # a failed put (or an unencodable state) is counted, never raised
            self.publish_errors += 1

    def close(self) -> None:
        """Undeclare everything this link declared (in reverse order); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        while self._handles:
            self._handles.pop().undeclare()
