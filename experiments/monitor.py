"""``spm monitor``: watch a run of ``spm launch`` live, on one screen of 80 columns.

What it watches (``Target``): the run directory given with ``--run-dir`` (which may not exist
yet: an ``spm launch --out DIR`` started afterwards), by default the newest launch run
directory under ``runs/`` (``experiments.run_dirs``), with ``--next`` the first one made after
the monitor started, or a namespace at endpoints of your own (``--connect``, ``--namespace``).

It waits until the run is ready (``launch.json``: both processes up), saying what it waits
for; then it connects its own zenoh session to both processes' endpoints as the ``monitor``
role (which may publish nothing), subscribes to the servo's decimated telemetry (~100 Hz,
``protocol.messages.Telemetry``) and to the servo's liveliness token, and redraws one screen
(``screen_lines``: at most ``WIDTH`` columns, ``HEIGHT`` lines) ten times a second: loop
timing, staleness, the six tracking errors with their units, ``s`` of each leg against the
boundary layer as a bar, drive and supervisor states, stalls. With the run directory on this
host it also reads the servo's per-tick record as it grows (``RecordTail``), so that the
errors' RMS and largest values and the stalls are over every tick, as the launch summary's
are; otherwise they are over the telemetry seen (a lower bound of the stalls). On a terminal
the screen is drawn with curses (the standard library's: nothing to add for one screen of
text); when the output is not a terminal it prints a plain line (``plain_line``) every second;
``--json`` prints one JSON object at the end.

It ends by itself at the run's end: when the servo's liveliness token goes, when ``servo.json``
appears or the servo's process is gone, or when the telemetry stops after showing the run's
last tick (``t`` at the run's duration) or a supervisor stop (``end_reason``). It then reads
``servo.json`` if it comes within ``SERVO_JSON_WAIT_S`` and leaves the final figures on the
terminal (the screen, printed once more after curses has let go of it). A run that has
already finished (``experiments.run_dirs.run_status``) is said to be so at once, with its
figures, and exit code ``EXIT_FINISHED``.
"""

from __future__ import annotations

import math
import signal
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import run_dirs

WIDTH = 80  # every line of the screen, the plain lines and the final figures fit in this many columns
HEIGHT = 23  # lines of the screen at most; left on the terminal without its blank lines, with room for a prompt
REFRESH_S = 0.1  # screen redraws
PLAIN_EVERY_S = 1.0  # one plain line per second when the output is not a terminal
POLL_S = 0.02  # the watch loop's sleep between draining the subscribers
END_SILENCE_S = 0.25  # telemetry silence that ends a run whose last message showed its end (t, or a stop)
LOST_SILENCE_S = 5.0  # silence that ends the watch when nothing else can tell (no liveliness token ever seen)
SERVO_JSON_WAIT_S = 1.0  # after the end: how long the servo's own final figures are waited for (~50 ms here)
END_T_MARGIN_S = 0.05  # telemetry within this of the run's duration shows its last ticks (it comes every 10 ms)
STALL_MS = 5.0  # a wake-up later than this is a stall (servo_loop.loop.STALL_NS)
RECORD_EVERY_S = 0.25  # how often the servo's record is read (the rows it flushed since)

#: ``spm monitor`` exit codes (documented in docs/experiments.md and in ``spm monitor --help``)
EXIT_WATCHED = 0
EXIT_BAD_INPUT = 2
EXIT_FINISHED = 5
EXIT_NEVER_LIVE = 6
EXIT_LEFT = 130
EXIT_CODES = {
    EXIT_WATCHED: "watched the run live until it ended (or for --duration)",
    EXIT_BAD_INPUT: "bad input, refused before anything started",
    EXIT_FINISHED: "the run had already ended (or was abandoned) before it could be watched",
    EXIT_NEVER_LIVE: "--duration ran out before any telemetry came",
    EXIT_LEFT: "left before the run's end (Ctrl-C, q, SIGTERM)",
}

ERRORS = (("x", "mm"), ("y", "mm"), ("z", "mm"), ("alpha", "deg"), ("beta", "deg"), ("gamma", "deg"))
_DECIMALS = {"mm": 3, "deg": 4}
BAR_CELLS = 41  # -2 s0 .. +2 s0, ten cells per s0
BAR_PREFIX = 14  # columns before the bar's '[' ("leg 1 +0.0123 ")


# --------------------------------------------------------------------------------------------- what was seen


@dataclass
class Tracker:
    """What the monitor has seen of one run's telemetry, accumulated message by message.

    Attributes
    ----------
    messages, undecodable, foreign : int
        Telemetry messages taken, refused by the decoder, of another run id (ignored).
    last : protocol.messages.Telemetry or None
        The newest message.
    first_arrival_s, last_arrival_s : float or None
        Monotonic times (s) at which the first and the newest message were taken.
    sum_sq_error : list of float
        Sums of the squared pose errors over the messages (mm^2, mm^2, mm^2, deg^2, ...).
    max_abs_error : list of float
        Largest absolute pose errors seen (mm, mm, mm, deg, deg, deg).
    max_abs_s_mps : list of float
        Largest ``|s|`` of each leg seen (m/s).
    stalls_seen : int
        Times the largest wake-up latency rose to a new value over 5 ms: a lower bound of the
        stalls (a stall no longer than an earlier one does not show in the telemetry; the
        record does, ``RecordTail``).
    """

    messages: int = 0
    undecodable: int = 0
    foreign: int = 0
    last: object = None
    first_arrival_s: float | None = None
    last_arrival_s: float | None = None
    sum_sq_error: list = field(default_factory=lambda: [0.0] * 6)
    max_abs_error: list = field(default_factory=lambda: [0.0] * 6)
    max_abs_s_mps: list = field(default_factory=lambda: [0.0] * 6)
    stalls_seen: int = 0
    _prev_wake_max_us: float = 0.0

    def add(self, m, arrival_s: float) -> None:
        """Take one decoded ``Telemetry`` message ``m``, taken off the wire at monotonic ``arrival_s`` (s)."""
        self.messages += 1
        if self.first_arrival_s is None:
            self.first_arrival_s = arrival_s
        self.last_arrival_s = arrival_s
        for i in range(6):
            e = float(m.pose_error[i])
            if math.isfinite(e):
                self.sum_sq_error[i] += e * e
                self.max_abs_error[i] = max(self.max_abs_error[i], abs(e))
            s = abs(float(m.s[i]))
            if math.isfinite(s):
                self.max_abs_s_mps[i] = max(self.max_abs_s_mps[i], s)
        w = float(m.wake_latency_us[2])
        if w > STALL_MS * 1e3 and w > self._prev_wake_max_us:
            self.stalls_seen += 1
        self._prev_wake_max_us = max(self._prev_wake_max_us, w)
        self.last = m

    def rms_error(self) -> list:
        """RMS of each pose error over the messages taken (mm, mm, mm, deg, deg, deg); NaN before any."""
        n = self.messages
        return [math.sqrt(v / n) if n else math.nan for v in self.sum_sq_error]

    def rate_hz(self) -> float:
        """Messages per second between the first and the newest; NaN before two."""
        if self.messages < 2 or self.last_arrival_s == self.first_arrival_s:
            return math.nan
        return (self.messages - 1) / (self.last_arrival_s - self.first_arrival_s)

    def longest_stall_ms(self) -> float:
        """The largest wake-up latency so far (ms) when it is a stall (over 5 ms), else 0."""
        m = self.last
        if m is None:
            return 0.0
        w = float(m.wake_latency_us[2]) * 1e-3
        return w if w > STALL_MS else 0.0


@dataclass
class Frame:
    """Everything one screen shows (``screen_lines``).

    Attributes
    ----------
    name : str
        What is watched: the run directory's name, or the namespace.
    phase : str
        ``"waiting"`` (no telemetry yet), ``"live"``, ``"ended"`` (the run ended),
        ``"left"`` (the user left first) or ``"timeup"`` (``--duration`` ran out).
    note : str
        What the monitor waits for, or how the run ended: wrapped onto the screen.
    tracker : Tracker
    duration_s : float or None
        The run's duration (s), when ``launch.json`` says it.
    waited_s : float
        Seconds since the monitor started.
    silence_s : float or None
        Seconds since the newest telemetry was taken.
    final : dict or None
        The servo's ``servo.json``, when the run ended and it was written in time.
    now_s : float or None
        Monotonic time (s) of the frame, to show the newest telemetry's age when the servo runs
        on this host (its ``time_ns`` is the same clock); None otherwise.
    record : RecordTail or None
        The servo's record read so far, when it can be (a run directory on this host): the
        stalls and the errors' RMS and largest values over every tick; else the telemetry's
        own (a lower bound of the stalls; the errors over the messages seen).
    """

    name: str
    phase: str = "waiting"
    note: str = ""
    tracker: Tracker = field(default_factory=Tracker)
    duration_s: float | None = None
    waited_s: float = 0.0
    silence_s: float | None = None
    final: dict | None = None
    now_s: float | None = None
    record: RecordTail | None = None


class RecordTail:
    """The servo's per-tick record (``RUN_DIR/record.bin``) read as it grows: exact figures over every tick so far.

    The servo flushes whole rows at least every 100 ms (``servo_loop.record.FileRecord``); each
    ``poll`` reads the rows added since the last one (whole rows only) and adds them up: the
    stalls (wake-ups later than ``STALL_MS``, as the servo counts them), the sums of squares and
    the largest absolute values of the six pose errors (the true pose against the command, as
    the launch summary computes them) and the largest ``|s|`` of each leg. A record that keeps
    one tick in N (``every`` > 1: soak runs), or of another run, is not used.

    Attributes
    ----------
    rows : int
        Rows read so far.
    stalls : int
    longest_stall_ms : float
    error_rows : int
        Rows with a true pose (a drive that offers none leaves it NaN, and 0 here).
    sum_sq_error, max_abs_error : list of float
        mm^2 / mm, deg^2 / deg, in the order of ``ERRORS``.
    max_abs_s_mps : list of float
    usable : bool
        False once the record turned out to be thinned out, or another run's.
    """

    def __init__(self, run_dir: Path, run_id: int | None = None):
        self.dir = Path(run_dir)
        self.run_id = run_id
        self.offset = 0
        self.rows = 0
        self.stalls = 0
        self.longest_stall_ms = 0.0
        self.error_rows = 0
        self.sum_sq_error = [0.0] * 6
        self.max_abs_error = [0.0] * 6
        self.max_abs_s_mps = [0.0] * 6
        self.usable = True
        self._ncol = None

    def _columns(self) -> bool:
        meta = run_dirs.read_json(self.dir / "record.json")
        if not isinstance(meta, dict) or not isinstance(meta.get("columns"), list):
            return False  # not written yet
        cols, m = meta["columns"], meta.get("meta") or {}
        need = ["wake_late_us"] + [f"s{j + 1}" for j in range(6)] + \
            [f"pose_{k}_{n}" for k in ("true", "des") for n, _ in ERRORS]
        if any(c not in cols for c in need) or m.get("every", 1) != 1 or \
                (self.run_id is not None and m.get("run_id") not in (None, self.run_id)):
            self.usable = False
            return False
        self._ncol = len(cols)
        self._late = cols.index("wake_late_us")
        self._s = [cols.index(f"s{j + 1}") for j in range(6)]
        self._true = [cols.index(f"pose_true_{n}") for n, _ in ERRORS]
        self._des = [cols.index(f"pose_des_{n}") for n, _ in ERRORS]
        return True

    def poll(self) -> bool:
        """Read the rows written since the last call; whether the record is usable (and has been found)."""
        if not self.usable or (self._ncol is None and not self._columns()):
            return False
        import numpy as np

        row = 8 * self._ncol
        try:
            with open(self.dir / "record.bin", "rb") as f:
                f.seek(self.offset)
                raw = f.read()
        except OSError:
            return self.rows > 0
        n = len(raw) // row
        if n:
            a = np.frombuffer(raw[: n * row], dtype="<f8").reshape(n, self._ncol)
            late = a[:, self._late]
            stalls = late[late > STALL_MS * 1e3]
            self.stalls += int(stalls.size)
            if stalls.size:
                self.longest_stall_ms = max(self.longest_stall_ms, float(stalls.max()) * 1e-3)
            scale = np.array([1e3 if u == "mm" else 180.0 / math.pi for _, u in ERRORS])
            e = (a[:, self._true] - a[:, self._des]) * scale
            ok = np.all(np.isfinite(e), axis=1)
            if ok.any():
                e = e[ok]
                self.error_rows += int(e.shape[0])
                for i in range(6):
                    self.sum_sq_error[i] += float(np.sum(e[:, i] ** 2))
                    self.max_abs_error[i] = max(self.max_abs_error[i], float(np.abs(e[:, i]).max()))
            sv = np.abs(a[:, self._s])
            for j in range(6):
                col = sv[:, j][np.isfinite(sv[:, j])]
                if col.size:
                    self.max_abs_s_mps[j] = max(self.max_abs_s_mps[j], float(col.max()))
            self.offset += n * row
            self.rows += n
        return self.rows > 0

    def rms_error(self) -> list:
        """RMS of each pose error over the rows with a true pose (mm, mm, mm, deg, deg, deg); NaN before any."""
        n = self.error_rows
        return [math.sqrt(v / n) if n else math.nan for v in self.sum_sq_error]


# --------------------------------------------------------------------------------------------- the screen


def num(v, width: int, decimals: int, sign: bool = False) -> str:
    """``v`` right-aligned in exactly ``width`` columns, fewer decimals if it needs them; ``#`` if it cannot fit."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "-".rjust(width)
    if not math.isfinite(v):
        return ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")).rjust(width)
    for d in range(decimals, -1, -1):
        s = f"{v:+.{d}f}" if sign else f"{v:.{d}f}"
        if len(s) <= width:
            return s.rjust(width)
    return "#" * width


def _wrap(text: str, width: int = WIDTH) -> list:
    """``text`` in lines of at most ``width`` columns, broken at spaces only (paths stay whole if they fit)."""
    return textwrap.wrap(text, width, break_on_hyphens=False)


def fit(line: str, width: int = WIDTH) -> str:
    """``line`` in printable ASCII (anything else, e.g. from the wire, becomes ``?``: one column per character),
    without trailing blanks, cut to ``width`` columns."""
    return "".join(c if " " <= c <= "~" else "?" for c in line).rstrip()[:width]


def s_bar(s_mps: float, s0_mps: float, cells: int = BAR_CELLS) -> str:
    """``s`` against the boundary layer as ``cells`` characters: ``|`` zero, ``:`` at +-s0, ``=`` filled inside the
    layer, ``#`` outside it, ``<``/``>`` where it runs off the scale (+-2 s0). Blank when s0 is not positive."""
    half = cells // 2
    per = half // 2  # cells per s0
    chars = [" "] * cells
    chars[half] = "|"
    chars[half - per] = chars[half + per] = ":"
    try:
        r = float(s_mps) / float(s0_mps)
    except (ZeroDivisionError, TypeError, ValueError):
        return "".join(chars)
    if not math.isfinite(r):
        return "".join(chars)
    n = int(round(abs(r) * per))
    sign = 1 if r >= 0 else -1
    for k in range(1, min(n, half) + 1):
        chars[half + sign * k] = "=" if k <= per else "#"
    if n > half:
        chars[half + sign * half] = ">" if sign > 0 else "<"
    return "".join(chars)


def _scale_line(s0_mps: float) -> str:
    """The bar's scale, its labels over the bar's columns, after the boundary layer's width."""
    head = f"s0 {num(s0_mps, 5, 3).strip()} m/s"
    cols = [" "] * (BAR_PREFIX + 1 + BAR_CELLS + 1)
    for label, cell in (("-2s0", 0), ("-s0", 10), ("0", 20), ("+s0", 30), ("+2s0", 40)):
        start = BAR_PREFIX + 1 + cell - len(label) // 2
        start = min(max(start, BAR_PREFIX), len(cols) - len(label))
        cols[start:start + len(label)] = label
    line = "".join(cols)
    line = head.ljust(BAR_PREFIX)[:BAR_PREFIX] + line[BAR_PREFIX:]
    return fit(line + "  |s|/s0    max")


def _drive_name(code: int) -> str:
    from servo_loop.drive import DriveState

    try:
        return DriveState(int(code)).name
    except ValueError:
        return f"state {code}"


def _title(frame: Frame) -> str:
    m = frame.tracker.last
    tag = {"waiting": "WAITING", "live": "LIVE", "ended": "ENDED", "left": "LEFT", "timeup": "TIME UP"}.get(
        frame.phase, frame.phase.upper())
    if frame.phase == "ended" and m is not None and m.supervisor != "ok":
        tag = "STOPPED"
    if m is not None:
        t = f"t {num(m.t_s, 6, 2).strip()}" + (f" of {frame.duration_s:.2f}" if frame.duration_s else "") + " s"
    else:
        t = f"{frame.waited_s:.0f} s"
    right = f"{tag}  {t}"
    left = f"spm monitor  {frame.name}"
    room = WIDTH - len(right) - 2
    if len(left) > room:
        left = left[:room - 3] + "..."
    return fit(left.ljust(room + 2) + right)


def _final_loop(final: dict) -> tuple:
    """(period, wake) p50/p99/max (us), ticks, misses, stalls from ``servo.json``."""
    def trio(d):
        d = d or {}
        return [d.get("p50"), d.get("p99"), d.get("max")]

    return (trio(final.get("period_us")), trio(final.get("wake_latency_us")), final.get("ticks"),
            final.get("deadline_misses"), (final.get("stalls") or {}).get("count"))


def screen_lines(frame: Frame) -> list:
    """The screen for ``frame``: a list of at most ``HEIGHT`` lines of at most ``WIDTH`` columns each.

    Parameters
    ----------
    frame : Frame
        What to show. Before any telemetry: the title, the note (what the monitor waits for)
        and how long it has waited. With telemetry: controller, drive and supervisor states,
        dynamics status and staleness, rejected snapshots, missed deadlines, the loop's period
        and wake-up latency (the largest is the longest stall) with the stalls over 5 ms, the six
        tracking errors (now, and RMS and largest over every tick of the record, or over the
        messages seen, each with its unit), ``s`` of each leg as a bar against the boundary
        layer ``s0`` with ``|s|/s0`` now and its largest, and a status line (the telemetry's
        rate, or how the run ended). After the end, the loop's figures are the servo's own
        (``servo.json``) when ``frame.final`` holds them.

    Returns
    -------
    list of str
    """
    tr = frame.tracker
    m = tr.last
    lines = [_title(frame)]
    if m is None:
        lines.append("")
        lines += _wrap(frame.note, WIDTH) or [""]
        if frame.phase == "waiting":
            lines += ["", f"waiting for {frame.waited_s:.0f} s; q or Ctrl-C leaves"]
        return [fit(x) for x in lines[:HEIGHT]]

    sup = "ok" if m.supervisor == "ok" else f"STOP {m.supervisor}"
    lines.append(f"controller {m.controller}   drive {_drive_name(m.drive_state)}   supervisor {sup}")
    rej = sum(int(v) for v in (m.rejected or {}).values())
    final = frame.final if frame.phase == "ended" else None
    if final:
        period, wake, ticks, misses, stalls = _final_loop(final)
        stalls = f": {stalls}"
    else:
        period, wake, ticks, misses = list(m.period_us), list(m.wake_latency_us), m.ticks, m.deadline_misses
        if frame.record is not None:
            stalls = f": {frame.record.stalls}"
        else:  # the telemetry alone: each new longest wake-up over 5 ms is a stall, but not every stall shows
            stalls = f" seen: {tr.stalls_seen}"
    # the longest stall is the largest wake-up latency, on the same line
    lines.append(f"dynamics {m.dynamics_status}, {num(m.staleness_ms, 6, 2).strip()} ms old, {rej} rejected   "
                 f"missed deadlines {misses}")
    lines.append(f"loop us   period p50 {num(period[0], 7, 1)} p99 {num(period[1], 7, 1)} max {num(period[2], 7, 0)}"
                 f"   ticks {ticks}")
    lines.append(f"          wake   p50 {num(wake[0], 7, 1)} p99 {num(wake[1], 7, 1)} max {num(wake[2], 7, 0)}"
                 f"   stalls >5 ms{stalls}")
    lines.append("")
    rec = frame.record
    if rec is not None and rec.error_rows:
        over, rms, mx, smax = f"over {rec.rows} ticks (record)", rec.rms_error(), rec.max_abs_error, rec.max_abs_s_mps
    else:
        over, rms, mx, smax = f"over {tr.messages} telemetry samples", tr.rms_error(), tr.max_abs_error, \
            tr.max_abs_s_mps
    lines.append(f"tracking error      now        rms     max|e|   {over}")
    for i, (name, unit) in enumerate(ERRORS):
        d = _DECIMALS[unit]
        lines.append(f"  {name:<6}{unit:<4}{num(m.pose_error[i], 10, d, sign=True)} {num(rms[i], 10, d)} "
                     f"{num(mx[i], 10, d)}")
    lines.append("")
    lines.append("s of each leg (m/s) against the boundary layer s0: the bar spans -2 s0 .. +2 s0")
    s0 = float(m.s0)
    lines.append(_scale_line(s0))
    for i in range(6):
        s = float(m.s[i])
        r = abs(s) / s0 if s0 > 0 else math.nan
        rmax = max(smax[i], tr.max_abs_s_mps[i]) / s0 if s0 > 0 else math.nan
        lines.append(f"leg {i + 1} {num(s, 7, 4, sign=True)} [{s_bar(s, s0)}] {num(r, 7, 2)} {num(rmax, 6, 2)}")
    status = _status(frame)
    if len(lines) + len(status) > HEIGHT:  # a long end note: the blank lines make room for it
        lines = [x for x in lines if x]
    return [fit(x) for x in (lines + status)[:HEIGHT]]


def _status(frame: Frame) -> list:
    """The last line(s): the telemetry's rate while live, else the note (how it ended), at most 3 lines."""
    tr = frame.tracker
    if frame.phase == "live":
        if frame.silence_s is not None and frame.silence_s > 1.0:
            return [f"no telemetry for {frame.silence_s:.1f} s (the machine stalling, or the run ending)"]
        rate = tr.rate_hz()
        rate_s = f"{rate:.0f} Hz" if math.isfinite(rate) else "-"
        age = ""
        if frame.now_s is not None and tr.last is not None:  # the servo's CLOCK_MONOTONIC is this host's
            age = f", newest {num(frame.now_s - tr.last.time_ns * 1e-9, 5, 2).strip()} s old"
        return [f"telemetry {rate_s}, {tr.messages} messages{age}; q or Ctrl-C leaves"]
    return _wrap(frame.note, WIDTH)[:3] or [""]


def final_lines(frame: Frame) -> list:
    """The screen as it is left on the terminal at the end: without its blank lines, so that with the shell's
    prompt after it it fits a terminal of 24 lines."""
    return [x for x in screen_lines(frame) if x]


def plain_line(tracker: Tracker) -> str:
    """One line (at most ``WIDTH`` columns) of the newest telemetry, for output that is not a terminal."""
    m = tracker.last
    if m is None:
        return "no telemetry yet"
    e = m.pose_error
    s0 = float(m.s0)
    r = max(abs(float(v)) for v in m.s) / s0 if s0 > 0 else math.nan
    sup = "" if m.supervisor == "ok" else "  STOP"
    return fit(f"t {num(m.t_s, 6, 2)} s  x {num(e[0], 6, 3, True)} y {num(e[1], 6, 3, True)} "
               f"z {num(e[2], 6, 3, True)} mm  |s|/s0 {num(r, 4, 2)}  stale {num(m.staleness_ms, 5, 1).strip()} ms  "
               f"missed {m.deadline_misses}{sup}")


def finished_message(run_dir, why: str) -> str:
    """The one sentence that says a run has already ended."""
    return f"spm monitor: the run {run_dir} has already ended ({why}): nothing live to watch."


def finished_lines(run_dir, why: str, summary: dict | None, servo: dict | None) -> list:
    """What ``spm monitor`` says of a run that has already ended: lines of at most ``WIDTH`` columns.

    Parameters
    ----------
    run_dir : Path or str
        The run directory (or, without one, where the run was: ``"in namespace NS"``).
    why : str
        How it was told (``experiments.run_dirs.run_status``, or the servo's liveliness token).
    summary, servo : dict or None
        The run's ``summary.json`` and ``servo.json``, when written.
    """
    lines = _wrap(finished_message(run_dir, why), WIDTH)
    s = summary or {}
    v = servo or {}
    if summary is not None:
        lines.append(f"ended: {s.get('servo_exit_reason') or '-'}; spm launch exit code {s.get('exit_code')}; "
                     f"{num(s.get('duration_s'), 6, 2).strip()} s, {s.get('ticks')} ticks")
        rms, mx = s.get("rms_error") or {}, s.get("max_error") or {}
        lines.append("tracking error      rms     max|e|   (launch summary, every tick)")
        for name, unit in ERRORS:
            d = _DECIMALS[unit]
            k = f"{name}_{unit}"
            lines.append(f"  {name:<6}{unit:<4}{num(rms.get(k), 10, d)} {num(mx.get(k), 10, d)}")
        lp, st = s.get("loop") or {}, s.get("stalls") or {}
        out = s.get("frac_outside_boundary")
        lines.append(f"max |s| {num(s.get('max_abs_s'), 6, 4).strip()} m/s"
                     + (f", outside the boundary layer {100 * out:.1f}% of ticks" if out is not None else ""))
        lines.append(f"missed deadlines {lp.get('deadline_misses')}; stalls >5 ms {st.get('count')}, longest "
                     f"{num(st.get('longest_ms'), 5, 1).strip()} ms")
    elif servo is not None:
        lines.append(f"ended: {v.get('exit_reason') or '-'}; {v.get('ticks')} ticks, missed deadlines "
                     f"{v.get('deadline_misses')}; stalls >5 ms {(v.get('stalls') or {}).get('count')}")
        lines.append("(no summary.json yet: spm launch writes it when both processes have ended)")
    lines.append("spm monitor --next waits for the next run; spm report DIR renders this one.")
    return [fit(x) for x in lines]


# --------------------------------------------------------------------------------------------- ending


def end_reason(last, silence_s: float | None, token: bool | None, servo_done: str | None,
               duration_s: float | None) -> str | None:
    """Why the watched run has ended, in words, or None while it goes on.

    Parameters
    ----------
    last : protocol.messages.Telemetry or None
        The newest telemetry (None before any).
    silence_s : float or None
        Seconds since it was taken.
    token : bool or None
        The servo's liveliness token: None never seen, True present, False gone.
    servo_done : str or None
        What the run directory says of the servo's end (``servo.json`` written, process gone), if anything.
    duration_s : float or None
        The run's duration (s), when known.
    """
    if token is False:
        return "the servo's liveliness token went away"
    if servo_done:
        return servo_done
    if last is None or silence_s is None:
        return None
    if silence_s >= END_SILENCE_S:
        if duration_s is not None and last.t_s >= duration_s - END_T_MARGIN_S:
            return f"its telemetry reached the run's end (t {last.t_s:.2f} of {duration_s:g} s) and stopped"
        if last.supervisor != "ok":
            return f"the supervisor stopped the platform: {last.supervisor}"
    if silence_s >= LOST_SILENCE_S and token is None:
        return f"no telemetry for {LOST_SILENCE_S:g} s and no liveliness token of the servo seen"
    return None


# --------------------------------------------------------------------------------------------- displays


class PlainDisplay:
    """For output that is not a terminal: what it waits for (once per change), a line a second, the final lines."""

    def __init__(self, out=None):
        self.out = out if out is not None else sys.stdout
        self._note = None
        self._last_s = -math.inf

    def show(self, frame: Frame, now_s: float, force: bool = False) -> None:
        if frame.tracker.last is None:
            if frame.note != self._note:
                self._note = frame.note
                self._write(_wrap(frame.note, WIDTH))
        elif now_s - self._last_s >= PLAIN_EVERY_S:
            self._last_s = now_s
            self._write([plain_line(frame.tracker)])

    def key(self):
        return None

    def close(self, lines: list) -> None:
        self._write(lines)

    def _write(self, lines) -> None:
        for x in lines:
            self.out.write(x + "\n")
        self.out.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


class QuietDisplay(PlainDisplay):
    """``--json``: nothing until the one JSON object."""

    def show(self, frame: Frame, now_s: float, force: bool = False) -> None:
        return None

    def close(self, lines: list) -> None:
        return None


class CursesDisplay:
    """The live screen with curses; at the end it gives the terminal back and prints the final screen on it."""

    def __init__(self, out=None):
        self.out = out if out is not None else sys.stdout
        self.scr = None
        self._last_s = -math.inf

    def __enter__(self):
        import curses

        self.curses = curses
        self.scr = curses.initscr()
        try:
            curses.noecho()
            curses.cbreak()
            self.scr.nodelay(True)
            self.scr.keypad(True)
            try:
                curses.curs_set(0)
            except curses.error:  # a terminal without an invisible cursor
                pass
        except BaseException:
            curses.endwin()
            raise
        return self

    def show(self, frame: Frame, now_s: float, force: bool = False) -> None:
        if now_s - self._last_s < REFRESH_S and not force:
            return
        self._last_s = now_s
        c, scr = self.curses, self.scr
        h, w = scr.getmaxyx()
        scr.erase()
        for i, x in enumerate(screen_lines(frame)[:h]):
            try:
                scr.addnstr(i, 0, x, w, c.A_BOLD if i == 0 else c.A_NORMAL)
            except c.error:  # the bottom right corner: written, but curses cannot move the cursor past it
                pass
        scr.refresh()

    def key(self):
        ch = self.scr.getch()
        return "q" if ch in (ord("q"), ord("Q")) else None

    def _end(self) -> None:
        if self.scr is not None:
            self.scr = None
            self.curses.endwin()

    def close(self, lines: list) -> None:
        self._end()
        for x in lines:
            self.out.write(x + "\n")
        self.out.flush()

    def __exit__(self, *exc):
        self._end()
        return None


def display_for(as_json: bool, out=None):
    """``QuietDisplay`` with ``--json``, ``CursesDisplay`` on a terminal that curses knows, else ``PlainDisplay``."""
    out = out if out is not None else sys.stdout
    if as_json:
        return QuietDisplay(out)
    try:
        tty = out.isatty() and sys.stdin.isatty()
    except (AttributeError, ValueError):
        tty = False
    if tty:
        import curses

        try:
            curses.setupterm(fd=out.fileno())
            return CursesDisplay(out)
        except (curses.error, OSError, ValueError):  # TERM unknown or unset
            pass
    return PlainDisplay(out)


# --------------------------------------------------------------------------------------------- the watch


@dataclass
class Target:
    """What to watch.

    Attributes
    ----------
    pick : str
        ``"given"`` (``run_dir``), ``"newest"`` (the newest launch run directory under
        ``root``), ``"next"`` (the first one under ``root`` made after the monitor started) or
        ``"connect"`` (``endpoints`` and ``namespace``, no run directory).
    run_dir : Path or None
    root : Path
    endpoints : tuple of str
    namespace : str or None
    auth_file : str or None
        Credentials; default with a run directory: the run's own (``launch.json``).
    """

    pick: str
    run_dir: Path | None = None
    root: Path = run_dirs.RUNS_ROOT
    endpoints: tuple = ()
    namespace: str | None = None
    auth_file: str | None = None


def read_launch_info(run_dir: Path) -> dict:
    """``RUN_DIR/launch.json``, checked: an object with a namespace, endpoints and the launch options.

    Raises
    ------
    spm_model.OptionError
        Named ``--run-dir``, when it is not readable JSON of that shape, names no endpoints or an invalid namespace.
    """
    import json

    from protocol.keys import validate_namespace
    from spm_model import OptionError

    p = Path(run_dir) / "launch.json"
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise OptionError("--run-dir", str(run_dir), f"launch.json is not readable JSON ({e})") from None
    if not (isinstance(d, dict) and isinstance(d.get("namespace"), str) and isinstance(d.get("options"), dict)
            and isinstance(d.get("endpoints", {}), dict)):
        raise OptionError("--run-dir", str(run_dir), "launch.json must be an object with namespace, endpoints and "
                                                     "options (written by spm launch)")
    eps = [e for v in d["endpoints"].values() if isinstance(v, list) for e in v]
    if not eps or not all(isinstance(e, str) for e in eps):
        raise OptionError("--run-dir", str(run_dir), "launch.json names no endpoints (written by spm launch)")
    try:
        validate_namespace(d["namespace"])
    except OptionError as e:
        raise OptionError("--run-dir", str(run_dir), f"launch.json: {e}") from None
    d["_endpoints"] = eps
    return d


def run_credentials(run_dir: Path, info: dict) -> str | None:
    """The run's credentials file named by ``launch.json`` (relative to where spm launch ran), found again
    under the run directory when the monitor runs elsewhere."""
    path = info.get("credentials") or (info.get("options") or {}).get("auth_file")
    if path is None or Path(path).is_file():
        return path
    from protocol.credentials import FILE_NAME

    own = Path(run_dir) / run_dirs.CREDENTIALS_DIR / FILE_NAME
    return str(own) if own.is_file() else path


class _Signals:
    """SIGTERM while watching: leave as on Ctrl-C (the terminal given back, the figures printed)."""

    def __init__(self):
        self.left = False

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGTERM, self._on)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _on(self, signum, frame):
        self.left = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


def watch(target: Target, duration_s: float | None = None, display=None, clock=time.monotonic,
          sleep=time.sleep) -> dict:
    """Watch one run until it ends (or ``duration_s`` s, or the user leaves); returns the result, ``exit_code`` in it.

    Parameters
    ----------
    target : Target
    duration_s : float or None
        Longest time to watch (s), counted from the moment the monitor is connected to the run
        (waiting for the run to get ready does not count); None: until the run ends.
    display : PlainDisplay, QuietDisplay or CursesDisplay
        Where the screen goes (``display_for``); default ``PlainDisplay`` on stdout.
    clock, sleep : callables
        Monotonic seconds and a sleep of seconds.

    Returns
    -------
    dict
        ``state`` (``"ended"``, ``"finished"``, ``"timeup"``, ``"never_live"``, ``"left"``),
        ``exit_code`` (``EXIT_*``), ``run_dir``, the figures of the newest telemetry
        (``t_s``, ``ticks``, ``deadline_misses``, ``staleness_ms``, ...), the monitor's own
        ``rms_error`` and ``max_error`` over the messages (keys ``x_mm`` ... ``gamma_deg``),
        ``stalls_seen``, ``messages``, ``undecodable``, ``max_abs_s``; after the run's end
        ``ended`` (``why``, ``seen_after_last_telemetry_s``, ``exit_after_last_telemetry_s``) and
        the servo's own figures (``servo.json``) as ``final``.
    """
    w = _Watch(target, duration_s, display if display is not None else PlainDisplay(), clock, sleep)
    with _Signals() as sig, w.display:
        w.sig = sig
        try:
            return w.run()
        except KeyboardInterrupt:
            return w.leave("left before the run's end (Ctrl-C).")


class _Watch:
    """One watch: finding the run, waiting for it, following its telemetry, telling its end."""

    def __init__(self, target: Target, duration_s, display, clock, sleep):
        self.target, self.display, self.clock, self.sleep = target, display, clock, sleep
        self.t0 = clock()
        self.end_at = math.inf  # set once connected: --duration counts from there
        self.duration_s = duration_s
        self.run_dir = target.run_dir
        name = _display_name(self.run_dir) if self.run_dir is not None else \
            (f"ns {target.namespace}" if target.pick == "connect" else "")
        self.frame = Frame(name=name)
        self.sig = None
        self.record = None

    # ----------------------------------------------------------------------------- the phases
    def run(self) -> dict:
        info = None
        if self.target.pick != "connect":
            info, done = self._wait_for_launch()
            if done is not None:
                return done  # finished, left or never live while waiting
        if info is not None:
            eps, ns, run_id = info["_endpoints"], info["namespace"], info.get("run_id")
            auth = self.target.auth_file if self.target.auth_file is not None else \
                run_credentials(self.run_dir, info)
            d = (info.get("options") or {}).get("duration_s")
            self.frame.duration_s = float(d) if isinstance(d, (int, float)) else None
            pid = (info.get("pids") or {}).get("servo")
        else:
            eps, ns, run_id, auth, pid = list(self.target.endpoints), self.target.namespace, None, \
                self.target.auth_file, None
        return self._live(eps, ns, run_id, auth, pid)

    def _wait_for_launch(self) -> tuple:
        """``(launch_info, None)``: the run directory's ``launch.json``, checked; ``(None, result)`` if the watch
        ended before it came."""
        t, frame = self.target, self.frame
        before = {p.name for p in run_dirs.launch_run_dirs(t.root)} if t.pick == "next" else set()
        warm = False
        while True:
            now = self.clock()
            frame.waited_s = now - self.t0
            if self.run_dir is None:
                self.run_dir = run_dirs.newest_run_dir(t.root, exclude=before)
                if self.run_dir is not None:
                    frame.name = _display_name(self.run_dir)
            if self.run_dir is None:
                frame.note = (f"no launch run directory under {t.root}/ yet"
                              + (" made after this monitor started" if t.pick == "next" else "")
                              + ": waiting for spm launch to make one.")
            else:
                state, why = run_dirs.run_status(self.run_dir)
                if state == "finished":
                    return None, self.finished(why)
                if state == "ready":
                    return _launch_info_settled(self.run_dir, self.clock, self.sleep), None
                frame.note = (f"waiting for {self.run_dir}/launch.json: the run is starting (both processes get "
                              "ready, then it starts)." if state == "starting" else
                              f"waiting for {self.run_dir}: no such directory yet (spm launch --out makes it).")
            if self._leaving():
                return None, self.leave("left before the run went live.")
            self.display.show(frame, now)
            if not warm:  # what connecting needs (about a second of imports), while the run gets ready
                warm = True
                _warm_imports()
            self.sleep(0.1)

    def _live(self, eps, ns, run_id, auth, pid) -> dict:
        import zenoh

        from protocol.keys import Keys
        from protocol.zenoh_config import open_session, secure_settings

        keys = Keys(ns)
        frame = self.frame
        tr = frame.tracker
        frame.note = f"connecting to the run's {len(eps)} endpoints ({', '.join(eps)})."
        self.display.show(frame, self.clock(), force=True)
        settings = secure_settings(auth, role="monitor", namespace=ns, listen=(), connect=tuple(eps))
        token = None
        next_check = next_record = 0.0
        servo_done = None
        record = self.record = RecordTail(self.run_dir, run_id) if self.run_dir is not None else None
        with open_session(settings) as s, \
                s.declare_subscriber(keys.telemetry, zenoh.handlers.FifoChannel(1024)) as sub, \
                s.liveliness().declare_subscriber(keys.alive_servo, zenoh.handlers.FifoChannel(16),
                                                  history=True) as alive:
            frame.note = (f"connected to the run's {len(eps)} endpoints; waiting for the servo's telemetry "
                          "(it comes once the run has started).")
            self.display.show(frame, self.clock(), force=True)
            # subscribed first, then the codec (about a second of imports unless the monitor waited for the run):
            # the telemetry queues meanwhile, so a monitor started on a running run misses none of it from here
            _warm_imports()
            from protocol.codec import DecodeError, decode_telemetry

            if self.duration_s is not None:
                self.end_at = self.clock() + self.duration_s
            while True:
                now = self.clock()
                frame.waited_s = now - self.t0
                for _ in range(2000):  # everything that came since the last pass
                    smp = sub.try_recv()
                    if smp is None:
                        break
                    try:
                        m = decode_telemetry(smp.payload.to_bytes())
                    except DecodeError:
                        tr.undecodable += 1
                        continue
                    if run_id is not None and m.run_id != run_id:
                        tr.foreign += 1
                        continue
                    tr.add(m, now)
                while (ev := alive.try_recv()) is not None:
                    token = ev.kind == zenoh.SampleKind.PUT
                if tr.last is not None:
                    frame.phase = "live"
                frame.silence_s = now - tr.last_arrival_s if tr.last_arrival_s is not None else None
                frame.now_s = now if self.run_dir is not None else None
                if self.run_dir is not None and now >= next_check:  # files and processes: 10 times a second
                    next_check = now + 0.1
                    if (self.run_dir / "servo.json").is_file():
                        servo_done = "its servo has ended (servo.json is written)"
                    elif isinstance(pid, int) and not run_dirs.pid_alive(pid, b"servo_loop"):
                        servo_done = f"its servo (pid {pid}) is gone"
                if record is not None and now >= next_record:
                    next_record = now + RECORD_EVERY_S
                    frame.record = record if record.poll() else None
                why = end_reason(tr.last, frame.silence_s, token, servo_done, frame.duration_s)
                if why is not None:
                    if tr.last is None:  # it ended before any of its telemetry came
                        return self.finished(why)
                    return self.ended(why, now)
                if self._leaving():
                    return self.leave("left before the run's end.")
                if now >= self.end_at:
                    if tr.last is None:
                        return self.never_live()
                    frame.phase = "timeup"
                    frame.note = f"watched for --duration {self.duration_s:g} s; the run goes on."
                    return self._close(_result(frame, self.run_dir, "timeup", EXIT_WATCHED))
                self.display.show(frame, now)
                self.sleep(POLL_S)

    # ----------------------------------------------------------------------------- how it ends
    def _leaving(self) -> bool:
        return (self.sig is not None and self.sig.left) or self.display.key() == "q"

    def _close(self, res: dict) -> dict:
        self.display.close(final_lines(self.frame))
        return res

    def leave(self, note: str) -> dict:
        self.frame.phase = "left"
        self.frame.note = note
        return self._close(_result(self.frame, self.run_dir, "left", EXIT_LEFT))

    def never_live(self) -> dict:
        self.frame.phase = "timeup"
        self.frame.note = f"--duration {self.duration_s:g} s ran out before any telemetry came"
        return self._close(_result(self.frame, self.run_dir, "never_live", EXIT_NEVER_LIVE))

    def finished(self, why: str) -> dict:
        run_dir = self.run_dir
        where = run_dir if run_dir is not None else f"in namespace {self.target.namespace}"
        summary = run_dirs.read_json(run_dir / "summary.json") if run_dir is not None else None
        servo = run_dirs.read_json(run_dir / "servo.json") if run_dir is not None else None
        lines = finished_lines(where, why, summary, servo)
        if isinstance(self.display, QuietDisplay):  # --json: the one object on stdout, the words on stderr
            sys.stderr.write(finished_message(where, why) + "\n")
        self.display.close(lines)
        res = {"state": "finished", "exit_code": EXIT_FINISHED, "run_dir": str(run_dir) if run_dir else None,
               "why": why}
        if summary is not None:
            res["summary"] = {k: summary.get(k) for k in ("exit_code", "servo_exit_reason", "duration_s", "ticks",
                                                           "rms_error", "max_error", "max_abs_s", "stalls")}
        return res

    def ended(self, why: str, seen_s: float) -> dict:
        frame = self.frame
        tr = frame.tracker
        waited = self.clock()
        if self.run_dir is not None:  # the servo's own figures, written as it ends
            end = self.clock() + SERVO_JSON_WAIT_S
            while frame.final is None:
                frame.final = run_dirs.read_json(self.run_dir / "servo.json")
                if frame.final is not None or self.clock() >= end:
                    break
                self.sleep(0.02)
        if self.record is not None:  # its last rows (the servo closes its record before it writes servo.json)
            frame.record = self.record if self.record.poll() else None
        seen_after = seen_s - tr.last_arrival_s
        frame.phase = "ended"
        exit_reason = (frame.final or {}).get("exit_reason")
        frame.note = (f"ENDED ({exit_reason or why}) {seen_after:.2f} s after the last telemetry"
                      + ("; loop figures from servo.json" if frame.final else ""))
        res = _result(frame, self.run_dir, "ended", EXIT_WATCHED)
        res["ended"] = {"why": why, "servo_exit_reason": exit_reason, "seen_after_last_telemetry_s": seen_after,
                        "servo_json_wait_s": self.clock() - waited,
                        "exit_after_last_telemetry_s": self.clock() - tr.last_arrival_s}
        return self._close(res)


def _result(frame: Frame, run_dir, state: str, code: int) -> dict:
    tr = frame.tracker
    res = {"state": state, "exit_code": code, "run_dir": str(run_dir) if run_dir is not None else None,
           "messages": tr.messages, "undecodable": tr.undecodable, "foreign_run": tr.foreign,
           "max_abs_s": max(tr.max_abs_s_mps), "stalls_seen": tr.stalls_seen}
    m = tr.last
    if m is not None:
        res.update({"t_s": m.t_s, "ticks": m.ticks, "deadline_misses": m.deadline_misses,
                    "staleness_ms": m.staleness_ms, "dynamics_status": m.dynamics_status,
                    "drive_state": _drive_name(m.drive_state), "period_us": [float(v) for v in m.period_us],
                    "wake_latency_us": [float(v) for v in m.wake_latency_us], "rejected": dict(m.rejected),
                    "supervisor": m.supervisor, "s0_mps": m.s0})
    rec = frame.record
    if rec is not None and rec.error_rows:  # over every tick, as the launch summary computes them
        res.update(error_source="record", error_rows=rec.error_rows,
                   rms_error={f"{n}_{u}": v for (n, u), v in zip(ERRORS, rec.rms_error())},
                   max_error={f"{n}_{u}": v for (n, u), v in zip(ERRORS, rec.max_abs_error)},
                   max_abs_s=max(max(rec.max_abs_s_mps), res["max_abs_s"]))
    elif m is not None:  # over the telemetry messages seen
        res.update(error_source="telemetry", error_rows=tr.messages,
                   rms_error={f"{n}_{u}": v for (n, u), v in zip(ERRORS, tr.rms_error())},
                   max_error={f"{n}_{u}": v for (n, u), v in zip(ERRORS, tr.max_abs_error)})
    if rec is not None:
        res["record_stalls"] = {"count": rec.stalls, "longest_ms": rec.longest_stall_ms, "rows": rec.rows}
    if frame.final is not None:
        res["final"] = {k: frame.final.get(k) for k in ("exit_reason", "ticks", "deadline_misses", "period_us",
                                                         "wake_latency_us", "staleness_ms")}
        res["final"]["stalls"] = {k: v for k, v in (frame.final.get("stalls") or {}).items() if k != "list"}
    return res


def _display_name(run_dir: Path) -> str:
    """The run directory's own name (``runs/launch-X/`` -> ``launch-X``, ``.`` -> the working directory's)."""
    import os

    return Path(os.path.abspath(run_dir)).name or str(run_dir)


def _warm_imports() -> None:
    """Import what the live phase needs, and decode one telemetry message: the codec's kernels are loaded on
    their first call (about a second here), which would otherwise hold the first screen of the run."""
    import zenoh  # noqa: F401

    import protocol.zenoh_config  # noqa: F401
    import servo_loop.drive  # noqa: F401
    from protocol.codec import decode_telemetry, encode
    from protocol.messages import Telemetry

    global _WARM
    if not _WARM:
        decode_telemetry(encode(Telemetry.empty()))
        _WARM = True


_WARM = False  # _warm_imports has decoded its message


def _launch_info_settled(run_dir: Path, clock, sleep) -> dict:
    """``launch.json``, read again for up to 1 s while it does not parse: it may be being written."""
    from spm_model import OptionError

    end = clock() + 1.0
    while True:
        try:
            return read_launch_info(run_dir)
        except OptionError:
            if clock() >= end:
                raise
            sleep(0.05)
