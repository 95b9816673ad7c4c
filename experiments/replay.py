"""Replay of measured timing: ``spm simulate --staleness trace:RUN_DIR``.

A ``spm launch`` run records, per tick, whether a new snapshot was taken and how old it was
(``snap_new``, ``staleness_ms``), and how late the tick woke (``wake_late_us``), along with each
snapshot's compute and transport times. The replay runs the same servo in virtual time and,
at every tick where the real servo took a new snapshot, delivers one computed from the
simulated state of the tick the real one came from (same age); it also re-plays the real
loop's late wake-ups (the stalls and their skipped deadlines) on the virtual clock, and the
ticks whose drive write came late after their read (a stall inside the tick), so that a stall
held the force in the replay exactly as long as it did on the real system, and the command
written after it was computed from the same (old) reading.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from servo_loop.clock import VirtualClock
from servo_loop.record import load_record
from spm_model import OptionError

REPLAY_LATE_US = 200.0  # wake-ups (and writes) later than this are re-played on the virtual clock


def _end_wake_late_us(run_dir) -> float:
    """How late the servo woke after the run's last deadline (``servo.json``; 0 if it ended on a tick).

    A stall that runs past the end leaves no row in the record, only its missed deadlines in the
    servo's summary. Runs recorded before the summary carried it replay without it.
    """
    try:
        servo = json.loads((Path(run_dir) / "servo.json").read_text())
        return float(servo.get("end_wake_late_us") or 0.0)
    except (OSError, ValueError, TypeError, AttributeError):
        return 0.0


class TraceSchedule:
    def __init__(self, source: dict, stalls: list, max_lag: int, period_ns: int, name: str,
                 write_delays: dict | None = None):
        self.source = source  # tick index -> tick index of the state the snapshot came from
        self.stalls = stalls  # (deadline index, late_ns)
        self.max_lag = max_lag
        self.period_ns = period_ns
        self.name = name
        # tick index -> ns from wake-up to drive write (> REPLAY_LATE_US)
        self.write_delays: dict[int, int] = write_delays or {}

    @classmethod
    def load(cls, run_dir, period_s: float = 1e-3) -> "TraceSchedule":
        try:
            c = load_record(run_dir)
        except (OSError, ValueError, KeyError) as e:
            raise OptionError("--staleness", f"trace:{run_dir}", f"has no readable record ({e})") from None
        if c["t_s"].size == 0:
            raise OptionError("--staleness", f"trace:{run_dir}", "holds an empty record")
        p_ms = period_s * 1e3
        tick = c["tick"].astype(np.int64)
        new = c["snap_new"] > 0
        lag = np.rint(c["staleness_ms"] / p_ms).astype(np.int64)
        source = {int(k): int(k - g) for k, g, n in zip(tick, lag, new) if n}
        prev = np.r_[-1, tick[:-1]]
        stalls = [(int(p + 1), int(round(L * 1e3))) for p, L in zip(prev, c["wake_late_us"]) if L > REPLAY_LATE_US]
        end = _end_wake_late_us(run_dir)
        if end > REPLAY_LATE_US:  # the run ended inside a stall: its deadlines were missed, no tick recorded it
            stalls.append((int(tick[-1] + 1), int(round(end * 1e3))))
        # the time from each wake-up to the drive write (read + poll + update), where it was long
        to_write = c["read_us"] + c["poll_us"] + c["update_us"]
        writes = {int(k): int(w * 1e3) for k, w in zip(tick, to_write) if w > REPLAY_LATE_US}
        return cls(source, stalls, int(lag[new].max()) if new.any() else 0, int(round(period_s * 1e9)), str(run_dir),
                   writes)

    def clock(self) -> VirtualClock:
        """A virtual clock that wakes late where the real loop did (the loop's t0 is one period after 0)."""
        clk = VirtualClock()
        clk.add_stalls(((d_idx + 1) * self.period_ns, late) for d_idx, late in self.stalls)
        clk.write_delays = dict(self.write_delays)
        return clk

    def source_for_tick(self, k: int) -> int | None:
        return self.source.get(int(k))
