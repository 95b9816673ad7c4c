"""The decimated telemetry the servo publishes (~100 Hz): an observer of the tick view, over zenoh.

``TelemetryPublisher`` is registered with ``ServoLoop.observe(publisher, every=10)`` by the servo
process; each call fills one preallocated ``Telemetry`` message from the read-only
``servo_loop.view.TickView`` and puts it (``express``, low priority, ``DROP``: a slow monitor
never holds the loop). The period and wake-up statistics come from the loop's histograms
(``servo_loop.histograms``); the exact distributions come afterwards from the per-tick record.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import zenoh

from protocol.codec import encode
from protocol.messages import Telemetry

from .active_dynamics import STATUS_NAMES
from .view import TickView


class TelemetryPublisher:
    """``publisher(view)``: one telemetry message from the tick just run. Close it (or use ``with``) to undeclare."""

    def __init__(self, session: zenoh.Session, key: str, run_id: int, rejected: Callable[[], dict] | None = None):
        self.pub = session.declare_publisher(key, express=True, priority=zenoh.Priority.DATA_LOW,
                                             congestion_control=zenoh.CongestionControl.DROP)
        self.msg = Telemetry.empty()
        self.msg.run_id = run_id
        self.rejected = rejected  # () -> {reason: count} of the snapshots the link rejected
        self.seq = 0
        self.errors = 0
        self._err = np.zeros(6)

    def __call__(self, view: TickView) -> None:
        m = self.msg
        m.seq = self.seq
        self.seq += 1
        m.time_ns = view.wake_ns
        m.t_s = max(0.0, view.t_s)
        m.controller = view.controller
        m.drive_state = view.drive_state
        m.dynamics_status = STATUS_NAMES.get(view.dynamics_status, "none")
        m.staleness_ms = max(0.0, view.staleness_ms)
        h = view.histograms
        if h is not None:
            m.period_us[0], m.period_us[1], m.period_us[2] = h.period.percentile(50), h.period.percentile(99), \
                h.period.max
            m.wake_latency_us[0], m.wake_latency_us[1], m.wake_latency_us[2] = h.wake.percentile(50), \
                h.wake.percentile(99), h.wake.max
        m.deadline_misses = view.deadline_misses
        m.ticks = view.ticks
        truth = view.pose_true
        pose = truth if math.isfinite(truth[0]) else view.model_pose  # the model's FK pose without a plant truth
        e = self._err
        np.subtract(pose, view.pose_des, out=e)
        m.pose_error[0:3] = e[0:3] * 1e3
        m.pose_error[3:6] = np.degrees(e[3:6])
        m.s[:] = view.s
        m.s0 = view.s0_mps
        m.u[:] = view.u
        m.rejected = self.rejected() if self.rejected is not None else {}
        m.supervisor = view.supervisor_text
        try:
            self.pub.put(encode(m))
        except (zenoh.ZError, ValueError):  # telemetry must never stop the loop: counted
            self.errors += 1

    def close(self) -> None:
        self.pub.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
