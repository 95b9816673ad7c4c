"""A live progress line on a terminal: run time, tracking so far, the loop's misses, the dynamics' age.

Shown only when the stream is a terminal and the command was not asked for ``--json``; it is
rewritten in place (``\\r``) at most ``RATE_HZ`` times a second, always shorter than 80
columns, and erased before the summary is printed. It is fed either the servo's telemetry
(``spm launch``, ``spm demo``: ``update_from_telemetry``) or the loop's ``TickView``
(``spm simulate``: ``update_from_view``).
"""

from __future__ import annotations

import math
import sys
import time

RATE_HZ = 4.0
WIDTH = 79


class ProgressLine:
    """One line on ``stream`` (stderr by default), for a run of ``duration_s`` seconds.

    ``enabled`` None: on when ``stream`` is a terminal. The RMS tracking errors so far are over
    the samples it was given (telemetry arrives at ~100 Hz, decimated from the 1 ms ticks).
    """

    def __init__(self, duration_s: float, label: str = "", stream=None, enabled: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.duration_s = float(duration_s)
        self.label = label
        self.enabled = (self.stream.isatty() if enabled is None else bool(enabled))
        self._sq = [0.0, 0.0, 0.0]
        self._n = 0
        self._last_wall = -math.inf
        self._shown = False

    def text(self, t_s: float, misses: int, staleness_ms: float, status: str = "") -> str:
        """The line for the samples so far (without ``\\r``), at most ``WIDTH`` characters."""
        if self._n:
            rms = [math.sqrt(q / self._n) for q in self._sq]
            err = f"rms x {rms[0]:.3f} y {rms[1]:.3f} z {rms[2]:.3f} mm"
        else:
            err = "rms -"
        line = (f"{self.label}{t_s:5.1f}/{self.duration_s:g} s  {err}  misses {misses}  "
                f"dyn {staleness_ms:4.1f} ms {status}").rstrip()
        return line[:WIDTH]

    def _show(self, line: str) -> None:
        now = time.monotonic()
        if now - self._last_wall < 1.0 / RATE_HZ:
            return
        self._last_wall = now
        self.stream.write("\r" + line.ljust(WIDTH))
        self.stream.flush()
        self._shown = True

    def _add(self, ex_mm: float, ey_mm: float, ez_mm: float) -> None:
        if all(math.isfinite(v) for v in (ex_mm, ey_mm, ez_mm)):
            self._sq[0] += ex_mm * ex_mm
            self._sq[1] += ey_mm * ey_mm
            self._sq[2] += ez_mm * ez_mm
            self._n += 1

    def update_from_telemetry(self, m) -> None:
        """One ``protocol.messages.Telemetry`` (or None: nothing new)."""
        if not self.enabled or m is None:
            return
        self._add(float(m.pose_error[0]), float(m.pose_error[1]), float(m.pose_error[2]))
        self._show(self.text(m.t_s, int(m.deadline_misses), float(m.staleness_ms), m.dynamics_status))

    def update_from_view(self, v) -> None:
        """One ``servo_loop.view.TickView`` (an observer of ``ServoLoop``)."""
        if not self.enabled:
            return
        e = v.pose_true - v.pose_des
        self._add(1e3 * float(e[0]), 1e3 * float(e[1]), 1e3 * float(e[2]))
        self._show(self.text(v.t_s, int(v.deadline_misses), float(v.staleness_ms)))

    def done(self) -> None:
        """Erase the line (the summary follows)."""
        if self._shown:
            self.stream.write("\r" + " " * WIDTH + "\r")
            self.stream.flush()
            self._shown = False
