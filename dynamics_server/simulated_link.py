"""The dynamics server's own computation under a timing model, in virtual time: ``spm simulate``'s dynamics link.

It runs ``dynamics_server.compute`` on the servo's measured legs and delivers snapshots as the
``--staleness`` model says (``dynamics_server.timing.StalenessModel``): the whole server, its
cycle and its transport, as one deterministic, seeded timing model. It implements the servo's
``protocol.link.DynamicsLink``, as the zenoh link to the real server does, so the same servo
loop runs over either.

Staleness is the age of the snapshot in use at a tick: the tick's sample time minus the
sample time of the state it was computed from.
"""

from __future__ import annotations

import heapq
from typing import Protocol

import numpy as np

from protocol.link import DynamicsLink
from protocol.messages import DynamicsSnapshot

from .compute import DynamicsComputer
from .timing import MAX_TRANSPORT_MS, StalenessModel

#: States the simulated link keeps (one per tick): MAX_TRANSPORT_MS at the shortest --period (0.1 ms), and some.
HISTORY = int(MAX_TRANSPORT_MS / 0.1) + 8
_DRAW_BATCH = 256

__all__ = ["SimulatedLink", "TraceSource", "StalenessModel"]


class TraceSource(Protocol):
    """Where ``trace:RUN_DIR`` takes its timing from (``experiments.replay.TraceSchedule`` reads it off a run)."""

    max_lag: int  # the largest age, in ticks, of a snapshot the recorded run used

    def source_for_tick(self, k: int) -> int | None:
        """The tick whose state the snapshot taken at tick ``k`` came from (None: no new snapshot at ``k``)."""


class SimulatedLink(DynamicsLink):
    """Delivers snapshots computed from the servo's own states as the timing model says (virtual time)."""

    name = "simulated"

    def __init__(self, model: StalenessModel, computer: DynamicsComputer, run_id: int = 0, seed: int = 0,
                 trace: TraceSource | None = None):
        self.model = model
        self.computer = computer
        self.run_id = run_id
        self.rng = np.random.default_rng(seed)
        self.seq = 0
        self.last_delivered_seq = -1
        self._pending: list = []  # heap of (deliver_ns, seq, snapshot)
        self._prev = None  # (seq, sample_ns, legs, rates) of the previous tick
        self._next_ns = None  # next cycle start (pc) or next period (period)
        self._counts = {"computed": 0, "delivered": 0, "superseded": 0, "out_of_order": 0, "fk_failed": 0}
        self.trace = trace  # experiments.replay.TraceSchedule for trace:RUN_DIR
        self._hist: dict = {}  # recent states by tick (trace replay)
        self._free: list = []  # recycled snapshot objects
        self._last = None  # the snapshot delivered at the previous poll
        # the last HISTORY states (the pc model's transport looks back up to MAX_TRANSPORT_MS)
        self._slots = [(np.zeros(6), np.zeros(6)) for _ in range(HISTORY)]
        self._ring: list = [None] * HISTORY
        self._n_taken = 0
        self._up_ns = int(round(model.up_ms * 1e6))
        self._down_ns = int(round(model.down_ms * 1e6))
        self._kind = "pc-transport" if model.transported else ("pc" if model.kind == "pc0" else model.kind)
        self._draws: list = []  # the next uniform(a_ms, b_ms) draws, in the order the model asks for them
        self._drawn = 0

    def _uniform_ms(self) -> float:
        """The model's next ``rng.uniform(a_ms, b_ms)``: drawn in batches, the same numbers in the same order.

        numpy's ``Generator.uniform(a, b, size=n)`` gives exactly the n values n scalar calls would
        (``a + (b - a) * next_double``, one double each), and nothing else draws from this link's
        generator, so a batch changes no run; a scalar call costs ~2-4 us here, a batch's share 0.1.
        """
        i = self._drawn
        if i == len(self._draws):
            self._draws = self.rng.uniform(self.model.a_ms, self.model.b_ms, size=_DRAW_BATCH).tolist()
            i = 0
        self._drawn = i + 1
        return self._draws[i]

    @property
    def counts(self) -> dict:
        return dict(self._counts)

    def publish(self, state, now_ns: int) -> None:
        pass  # the state was taken in poll (same tick)

    def _compute(self, src, start_ns: int, end_ns: int, deliver_ns: int | None = None) -> None:
        """Compute from state ``src``: the cycle runs ``start_ns`` -> ``end_ns`` (its publish time) and the
        snapshot reaches the servo at ``deliver_ns`` (``end_ns``: no transport)."""
        if deliver_ns is None:
            deliver_ns = end_ns
        seq_s, sample_ns, legs, rates = src
        # snapshots are recycled: the servo copies what it accepts, so a delivered one is free again;
        # the computation writes into it directly (what ``set_terms`` would copy from the computer's data)
        free = self._free
        snap = free.pop() if free else DynamicsSnapshot.empty()
        ok = self.computer.compute_into(legs, rates, snap)
        counts = self._counts
        counts["computed"] += 1
        if not ok:
            counts["fk_failed"] += 1
            free.append(snap)
            return
        snap.run_id, snap.seq, snap.state_seq, snap.state_sample_time_ns = self.run_id, self.seq, seq_s, sample_ns
        snap.compute_start_ns, snap.compute_end_ns, snap.publish_time_ns = start_ns, end_ns, end_ns
        snap.server_id = "sim"
        heapq.heappush(self._pending, (deliver_ns, self.seq, snap))
        self.seq += 1

    def _take(self, state) -> tuple:
        """This tick's state as ``(seq, sample_ns, legs, rates)``, its arrays copied into the ring's next slot.

        The ring (``HISTORY`` preallocated slots, used in turn) holds the states a timing model
        looks back to: ``pc`` starts a cycle from the newest state that has reached the server,
        the last tick's or, with transport, an older one; a trace replay keeps its own copies.
        """
        if self._kind == "trace":
            return state.seq, state.sample_time_ns, state.legs_m.copy(), state.leg_rates_mps.copy()
        i = self._n_taken % HISTORY
        self._n_taken += 1
        legs, rates = self._slots[i]
        legs[...] = state.legs_m  # [...]: numpy's cheapest whole-array assignment (half of [:]'s cost)
        rates[...] = state.leg_rates_mps
        cur = (state.seq, state.sample_time_ns, legs, rates)
        self._ring[i] = cur
        return cur

    def _arrived_by(self, t_ns: int) -> tuple:
        """The newest kept state sampled at or before ``t_ns`` (the oldest kept if none is)."""
        n = self._n_taken
        for j in range(n - 1, max(n - HISTORY, 0) - 1, -1):
            st = self._ring[j % HISTORY]
            if st[1] <= t_ns:
                return st
        return self._ring[max(n - HISTORY, 0) % HISTORY]

    def poll(self, now_ns: int, state):
        m = self.model
        cur = self._take(state)
        kind = self._kind
        if kind == "pc":  # (pc0, and pc with no transport) the model as it was before issue 14, bit for bit
            if self._next_ns is None:
                self._next_ns = now_ns
            while self._next_ns <= now_ns:
                start = self._next_ns
                # the newest servo state at the cycle's start
                src = cur if start >= cur[1] or self._prev is None else self._prev
                dur = int(round(self._uniform_ms() * 1e6))
                self._compute(src, start, start + dur)
                self._next_ns = start + max(dur, 1)
        elif kind == "none":
            self._compute(cur, now_ns, now_ns)
        elif kind == "const":
            self._compute(cur, now_ns, cur[1] + int(round(m.a_ms * 1e6)))
        elif kind == "uniform":
            self._compute(cur, now_ns, cur[1] + int(round(self._uniform_ms() * 1e6)))
        elif kind == "period":
            if self._next_ns is None:
                self._next_ns = now_ns
            if now_ns >= self._next_ns:
                self._compute(cur, now_ns, now_ns + int(round(m.b_ms * 1e6)))
                p = int(round(m.a_ms * 1e6))
                while self._next_ns <= now_ns:
                    self._next_ns += p
        elif kind == "pc-transport":
            up, down = self._up_ns, self._down_ns
            if self._next_ns is None:
                self._next_ns = now_ns + up  # the server's first cycle starts when the first state reaches it
            while self._next_ns <= now_ns:
                start = self._next_ns
                # the newest servo state that has reached the server at the cycle's start
                src = self._arrived_by(start - up)
                dur = int(round(self._uniform_ms() * 1e6))
                self._compute(src, start, start + dur, start + dur + down)
                self._next_ns = start + max(dur, 1)
        elif kind == "trace":
            self._hist[cur[0]] = cur
            while len(self._hist) > self.trace.max_lag + 2:
                self._hist.pop(next(iter(self._hist)))
            src = self.trace.source_for_tick(state.seq)
            if src is not None:
                # the state of the tick the real snapshot came from, or the oldest kept before it
                cand = [q for q in self._hist if q <= src]
                self._compute(self._hist[max(cand)] if cand else self._hist[next(iter(self._hist))], now_ns, now_ns)
        self._prev = cur
        if self._last is not None:  # the servo has copied it by now
            self._free.append(self._last)
            self._last = None
        best = None
        while self._pending and self._pending[0][0] <= now_ns:
            _, seq, snap = heapq.heappop(self._pending)
            if seq <= self.last_delivered_seq:
                self._counts["out_of_order"] += 1
                self._free.append(snap)
                continue
            if best is not None:
                self._counts["superseded"] += 1
                self._free.append(best)
            best = snap
            self.last_delivered_seq = seq
        if best is not None:
            self._counts["delivered"] += 1
            self._last = best
        return best
