"""The dynamics the controller uses now: the latest accepted snapshot, however old, and its status.

The terms (``M``, ``V``, ``G``, ``J`` and the pose and twist they belong to) live in one
preallocated ``spm_model.DynamicsData``; ``accept`` copies a new snapshot into it. Status:
``initial`` (computed by the servo itself at start-up, before any snapshot), ``fresh`` (age
below ``stale_after_ms``), ``stale`` (older, still used) and ``fallback`` (older than
``fallback_after_ms`` or the server is gone: the dynamics at the last good pose with zero
velocity, computed once by the servo's own copy of the model). The age (staleness) is the
tick's sample time minus the sample time of the state the snapshot was computed from.
"""

from __future__ import annotations

import math

import numpy as np

from spm_model import DynamicsData, copy_terms

NONE, INITIAL, FRESH, STALE, FALLBACK = 0, 1, 2, 3, 4
STATUS_NAMES = {NONE: "none", INITIAL: "fresh", FRESH: "fresh", STALE: "stale", FALLBACK: "fallback"}


class ActiveDynamics:
    """The terms in use (``data``) and where they came from (snapshot ids and times, status)."""

    def __init__(self, stale_after_ms: float = 20.0, fallback_after_ms: float = math.inf):
        self.data = DynamicsData()
        self.seq = -1
        self.state_seq = -1
        self.state_sample_time_ns = 0
        self.received_ns = 0
        self.transport_ns = 0
        self.compute_ns = 0
        # seq, state_seq, transport and compute times (us) as the record's row takes them (floats), set with them
        self.row_ids = np.array([-1.0, -1.0, 0.0, 0.0])
        self.server_id = ""
        self.status = NONE
        self.stale_after_ns = stale_after_ms * 1e6
        self.fallback_after_ns = fallback_after_ms * 1e6
        self.accepted = 0

    def use(self, data: DynamicsData, state_sample_time_ns: int, status: int) -> None:
        """Use the servo's own terms (start-up or fallback) as of the state sampled at ``state_sample_time_ns``."""
        copy_terms(self.data, data)
        self.state_sample_time_ns = int(state_sample_time_ns)
        self.status = status

    def accept(self, snap, now_ns: int) -> None:
        """Use ``snap`` (a ``protocol.messages.DynamicsSnapshot``) from now on (copied: the link reuses it)."""
        copy_terms(self.data, snap)
        self.state_sample_time_ns = int(snap.state_sample_time_ns)
        self.status = FRESH
        self.seq = snap.seq
        self.state_seq = snap.state_seq
        self.server_id = snap.server_id
        self.received_ns = now_ns
        self.transport_ns = now_ns - snap.publish_time_ns
        self.compute_ns = snap.compute_end_ns - snap.compute_start_ns
        ids = self.row_ids
        ids[0] = self.seq
        ids[1] = self.state_seq
        ids[2] = self.transport_ns * 1e-3
        ids[3] = self.compute_ns * 1e-3
        self.accepted += 1

    def refresh_status(self, sample_time_ns: int) -> int:
        """Re-grade the status by age; returns the new status (the caller handles FALLBACK's model)."""
        if self.status in (FRESH, STALE, INITIAL):
            age = sample_time_ns - self.state_sample_time_ns
            if age > self.fallback_after_ns and self.status != INITIAL:
                return FALLBACK
            self.status = STALE if age > self.stale_after_ns else (FRESH if self.status != INITIAL else INITIAL)
        return self.status
