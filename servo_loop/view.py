"""A read-only view of the tick the loop just ran: what the record, telemetry and progress displays see.

The loop fills one preallocated row of ``servo_loop.record.COLUMNS`` per tick (measured and
desired legs, ``s``, forces, the estimate, the snapshot in use, the drive's status words,
stage times, and the truth columns when the drive offers ``PlantTruth``). A :class:`TickView`
exposes that row and the few run-level facts an observer needs, all read-only: observers
(``ServoLoop.observe``) get the view, never the loop, so nothing downstream can command the
drive or change the loop's state.
"""

from __future__ import annotations

import numpy as np

from .record import COLUMNS, INDEX, block


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


class TickView:
    """Named, read-only access to the current tick's row and to the run's counters.

    Arrays are read-only views made once (no allocation per tick). Scalars are read from the
    row on access. ``row`` is the whole tick row, in ``COLUMNS`` order.
    """

    __slots__ = ("_row", "row", "_stats", "_verdict", "_model_pose", "_hist", "controller", "s0_mps", "run_id",
                 "period_s", "_legs", "_pose_true", "_pose_des", "_s", "_u", "t0_ns")

    _T, _TICK, _LATE, _STALE = INDEX["t_s"], INDEX["tick"], INDEX["wake_late_us"], INDEX["staleness_ms"]
    _DYN, _DRIVE, _MISSED, _WAKE = INDEX["dyn_status"], INDEX["drive_state"], INDEX["missed_total"], INDEX["wake_ns"]
    _DT, _COMPUTE, _SUP = INDEX["dt_us"], INDEX["compute_us"], INDEX["supervisor"]

    def __init__(self, row: np.ndarray, stats, verdict, model_pose: np.ndarray, hist, controller: str, s0_mps: float,
                 run_id: int, period_s: float):
        assert row.shape == (len(COLUMNS),)
        self._row = row
        self.row = _readonly(row)
        self._stats = stats
        self._verdict = verdict
        self._model_pose = _readonly(model_pose)
        self._hist = hist
        self.controller = controller
        self.s0_mps = float(s0_mps)
        self.run_id = int(run_id)
        self.period_s = float(period_s)
        self._legs = self.row[block("l_meas")]
        self._pose_true = self.row[block("pose_true")]
        self._pose_des = self.row[block("pose_des")]
        self._s = self.row[block("s")]
        self._u = self.row[block("u_cmd")]
        self.t0_ns = 0

    # ---- this tick
    @property
    def k(self) -> int:
        """Deadline index of this tick."""
        return int(self._row[self._TICK])

    @property
    def t_s(self) -> float:
        """Run time of this tick's wake-up (s)."""
        return float(self._row[self._T])

    @property
    def wake_ns(self) -> int:
        """This tick's wake-up on the servo's clock (ns)."""
        return int(self._row[self._WAKE])

    @property
    def wake_late_us(self) -> float:
        return float(self._row[self._LATE])

    @property
    def dt_us(self) -> float:
        """Time since the previous tick's wake-up (us; 0 on the first tick)."""
        return float(self._row[self._DT])

    @property
    def compute_us(self) -> float:
        """The tick's own time, read to publish (us)."""
        return float(self._row[self._COMPUTE])

    @property
    def legs_m(self) -> np.ndarray:
        return self._legs

    @property
    def s(self) -> np.ndarray:
        """Sliding functions (m/s), (6,)."""
        return self._s

    @property
    def u(self) -> np.ndarray:
        """Commanded leg forces (N), (6,)."""
        return self._u

    @property
    def pose_des(self) -> np.ndarray:
        """The commanded pose (m, rad, absolute), (6,)."""
        return self._pose_des

    @property
    def pose_true(self) -> np.ndarray:
        """The plant's true pose (NaN when the drive offers no truth), (6,)."""
        return self._pose_true

    @property
    def model_pose(self) -> np.ndarray:
        """The pose of the dynamics in use (the server's forward kinematics), (6,)."""
        return self._model_pose

    @property
    def staleness_ms(self) -> float:
        return float(self._row[self._STALE])

    @property
    def dynamics_status(self) -> int:
        """``servo_loop.active_dynamics`` status code of the dynamics in use."""
        return int(self._row[self._DYN])

    @property
    def drive_state(self) -> int:
        return int(self._row[self._DRIVE])

    # ---- the run so far
    @property
    def ticks(self) -> int:
        return self._stats.ticks

    @property
    def deadline_misses(self) -> int:
        return self._stats.deadline_misses

    @property
    def stalls(self) -> int:
        return self._stats.stalls

    @property
    def longest_stall_ms(self) -> float:
        return self._stats.longest_stall_ms

    @property
    def supervisor_code(self) -> int:
        return int(self._row[self._SUP])

    @property
    def supervisor_text(self) -> str:
        """``"ok"`` or the latched quick-stop reason with its leg and value."""
        return self._verdict.text if self._verdict is not None else "ok"

    @property
    def histograms(self):
        """``servo_loop.telemetry.LoopHistograms`` of the period and wake-up latency, or None."""
        return self._hist
