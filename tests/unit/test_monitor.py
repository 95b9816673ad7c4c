"""``spm monitor``'s pure parts: the screen, the bars, how a run's end is told, the record's tail, run directories.

The screen is a function of what was seen (``experiments.monitor.screen_lines(Frame)``): at
most 23 lines of at most 80 columns whatever the values, the six tracking errors labelled with
their units, ``s`` of each leg as a bar against the boundary layer. The watch itself is tested
here where it needs no process (a finished run, a run that never comes, on fake clocks); the
real thing, in tmux against a real ``spm launch``, is tests/system/test_monitor_tmux.py.
"""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from experiments import run_dirs
from experiments.monitor import (BAR_CELLS, BAR_PREFIX, EXIT_CODES, EXIT_FINISHED, EXIT_LEFT, HEIGHT, STALL_MS,
                                 WIDTH, Frame, PlainDisplay, QuietDisplay, RecordTail, Target, Tracker, end_reason,
                                 final_lines, finished_lines, num, plain_line, s_bar, screen_lines, watch)
from protocol.messages import Telemetry


def telemetry(t_s=2.345, s=(0.0123, -0.03, 0.07, -0.2, 0.0, 0.059), s0=0.06, supervisor="ok", **kw) -> Telemetry:
    m = Telemetry.empty()
    m.t_s, m.controller, m.drive_state, m.dynamics_status, m.staleness_ms = t_s, "enhanced", 4, "fresh", 4.8
    m.period_us[:] = [1000.0, 1012.3, 45012.0]
    m.wake_latency_us[:] = [12.3, 95.1, 45000.0]
    m.deadline_misses, m.ticks = 45, 2345
    m.pose_error[:] = [0.123, -0.045, 1.234, 0.0123, -0.0031, 0.0008]
    m.s[:] = s
    m.s0 = s0
    m.supervisor = supervisor
    for k, v in kw.items():
        setattr(m, k, v)
    return m


def live_frame(m=None, **kw) -> Frame:
    tr = Tracker()
    tr.add(m if m is not None else telemetry(), 10.0)
    return Frame(name="launch-20261216-194403-12345", phase="live", tracker=tr, duration_s=3.0, silence_s=0.01, **kw)


def check_fits(lines):
    assert 0 < len(lines) <= HEIGHT, len(lines)
    for x in lines:
        assert len(x) <= WIDTH, (len(x), x)


# --------------------------------------------------------------------------------------------- the screen

def test_the_live_screen_labels_every_figure_and_fits_80_columns():
    lines = screen_lines(live_frame())
    check_fits(lines)
    text = "\n".join(lines)
    assert lines[0].startswith("spm monitor  launch-20261216-194403-12345") and "LIVE" in lines[0]
    assert "t 2.35 of 3.00 s" in lines[0]
    assert "controller enhanced" in text and "drive OPERATION_ENABLED" in text and "supervisor ok" in text
    assert "dynamics fresh, 4.80 ms old" in text
    assert "period p50  1000.0 p99  1012.3 max   45012   ticks 2345" in text and "missed deadlines 45" in text
    # the telemetry alone: every new longest wake-up over 5 ms is a stall, so one seen (45 ms, the largest)
    assert "wake   p50    12.3 p99    95.1 max   45000   stalls >5 ms seen: 1" in text
    rows = {x.split()[0]: x.split() for x in lines if x.startswith("  ")}
    for name, unit, now in (("x", "mm", "+0.123"), ("y", "mm", "-0.045"), ("z", "mm", "+1.234"),
                            ("alpha", "deg", "+0.0123"), ("beta", "deg", "-0.0031"), ("gamma", "deg", "+0.0008")):
        assert rows[name][1:3] == [unit, now], rows[name]
    legs = [x for x in lines if x.startswith("leg ")]
    assert [x[:5] for x in legs] == [f"leg {i}" for i in range(1, 7)]
    for x in legs:  # every bar whole, in the same columns
        assert x[BAR_PREFIX] == "[" and x[BAR_PREFIX + 1 + BAR_CELLS] == "]"
    assert legs[3].split("]")[1].split() == ["3.33", "3.33"]  # |s|/s0 now and the largest seen
    scale = next(x for x in lines if x.startswith("s0 0.060 m/s"))
    assert scale[BAR_PREFIX + 1 + 20] == "0"  # the scale's zero over the bars' zero
    assert lines[-1] == "telemetry -, 1 messages; q or Ctrl-C leaves"
    f = live_frame(telemetry(time_ns=5_000_000_000), now_s=5.25)  # the servo on this host: its clock is ours
    assert screen_lines(f)[-1] == "telemetry -, 1 messages, newest 0.25 s old; q or Ctrl-C leaves"


def test_the_bar_shows_s_against_the_boundary_layer():
    assert s_bar(0.0, 0.06) == " " * 10 + ":" + " " * 9 + "|" + " " * 9 + ":" + " " * 10
    inside = s_bar(0.06, 0.06)  # at the layer's edge: ten cells of '='
    assert inside[21:31] == "=" * 10 and "#" not in inside
    out = s_bar(-0.09, 0.06)  # 1.5 s0 the other way: ten '=' inside, five '#' outside
    assert out[10:20] == "=" * 10 and out[5:10] == "#" * 5 and out[:5] == " " * 5
    assert s_bar(0.3, 0.06)[-1] == ">" and s_bar(-0.3, 0.06)[0] == "<"  # off the scale (+-2 s0)
    assert s_bar(0.01, 0.0).strip(" :|") == "" and s_bar(math.nan, 0.06).strip(" :|") == ""
    assert all(len(s_bar(v, 0.06)) == BAR_CELLS for v in (-1e9, -0.06, 0, 0.02, 1e9))


finite = st.floats(-1e7, 1e7, allow_nan=False)
any_float = st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf))


@given(err=st.lists(any_float, min_size=6, max_size=6), s=st.lists(any_float, min_size=6, max_size=6),
       s0=st.one_of(st.just(0.0), st.floats(1e-6, 10)), t=st.floats(0, 1e6), stale=st.floats(0, 1e9),
       counts=st.integers(0, 2 ** 64 - 1), sup=st.text(max_size=128), ctl=st.text(max_size=64),
       drive=st.integers(0, 255), rej=st.dictionaries(st.text(max_size=32), st.integers(0, 2 ** 64 - 1), max_size=32),
       phase=st.sampled_from(["live", "ended", "left", "timeup"]), name=st.text(min_size=1, max_size=200),
       note=st.text(max_size=400))
def test_every_screen_fits_80_columns_and_23_lines_whatever_the_values(err, s, s0, t, stale, counts, sup, ctl, drive,
                                                                       rej, phase, name, note):
    m = telemetry(t_s=t, s=s, s0=s0, supervisor=sup or "ok", controller=ctl, drive_state=drive, staleness_ms=stale,
                  deadline_misses=counts, ticks=counts, rejected=rej)
    m.pose_error[:] = err
    m.period_us[:] = [stale, stale * 2, counts]
    f = live_frame(m, note=note)
    f.phase, f.name = phase, name.replace("\n", " ")
    f.final = {"ticks": counts, "stalls": {"count": counts, "longest_ms": stale}} if phase == "ended" else None
    check_fits(screen_lines(f))
    assert all(" " <= c <= "~" for x in screen_lines(f) for c in x)  # one column each, no control characters
    check_fits(final_lines(f))
    assert len(final_lines(f)) <= HEIGHT - 1  # with the shell's prompt after it, a 24-line terminal holds it
    assert len(plain_line(f.tracker)) <= WIDTH


def test_the_waiting_screen_says_what_it_waits_for():
    f = Frame(name="launch-x", note="waiting for runs/launch-x/launch.json: the run is starting (both processes get "
                                    "ready, then it starts).", waited_s=3.2)
    lines = screen_lines(f)
    check_fits(lines)
    assert "WAITING" in lines[0] and "3 s" in lines[0]
    assert "waiting for runs/launch-x/launch.json" in "\n".join(lines)
    assert lines[-1] == "waiting for 3 s; q or Ctrl-C leaves"


def test_the_ended_screen_shows_the_servos_own_figures_and_how_it_ended():
    f = live_frame(telemetry(t_s=3.0, supervisor="soft limit: leg 4 at 0.2453 m, 1.0 mm inside the soft margin "
                                                 "of the stroke; holding 512 N"))
    f.phase = "ended"
    f.final = {"ticks": 2987, "deadline_misses": 13, "stalls": {"count": 1, "longest_ms": 12.3},
               "period_us": {"p50": 1000.0, "p99": 1200.0, "max": 13000.0},
               "wake_latency_us": {"p50": 1.0, "p99": 200.0, "max": 12300.0}}
    f.note = ("ENDED (supervisor: soft limit: leg 4 at 0.2453 m, 1.0 mm inside the soft margin of the stroke; "
              "holding 512 N) 0.31 s after the last telemetry; loop figures from servo.json")
    lines = screen_lines(f)
    check_fits(lines)
    text = "\n".join(lines)
    assert "STOPPED" in lines[0]
    assert "ticks 2987" in text and "missed deadlines 13" in text and "max   12300   stalls >5 ms: 1" in text
    assert "holding 512 N" in text  # the whole stop reason: the blank lines made room for it
    assert "" not in final_lines(f)


def test_the_record_gives_the_errors_over_every_tick(tmp_path):
    rec = _record(tmp_path, n=100, late_us=[], err_mm=2.0)
    assert rec.poll()
    f = live_frame(record=rec)
    text = "\n".join(screen_lines(f))
    assert "over 100 ticks (record)" in text
    x = next(r for r in screen_lines(f) if r.startswith("  x"))
    assert x.split()[3:] == ["2.000", "2.000"]  # rms and max over the record, the now from the telemetry


def test_numbers_keep_their_width():
    assert num(3.14159, 7, 2) == "   3.14" and num(-3.1, 7, 2, sign=True) == "  -3.10"
    assert num(123456.7, 7, 1) == " 123457" and num(1e12, 5, 1) == "#####"
    assert num(math.nan, 5, 1) == "  nan" and num(None, 3, 1) == "  -"


def test_a_finished_runs_lines_fit_and_name_every_error_with_its_unit():
    lines = finished_lines(Path("runs/launch-20261216-194403-12345"), "its summary.json is written", _summary(), None)
    for x in lines:
        assert len(x) <= WIDTH
    text = "\n".join(lines)
    assert "has already ended" in text and "launch exit code 0" in text
    for name, unit in (("x", "mm"), ("gamma", "deg")):
        assert any(r.split()[:2] == [name, unit] for r in lines)


# --------------------------------------------------------------------------------------------- what was seen

def test_the_tracker_adds_up_the_messages():
    tr = Tracker()
    for i, (e, w) in enumerate([(1.0, 100.0), (-3.0, 8000.0), (2.0, 6000.0), (0.0, 9000.0)]):
        m = telemetry()
        m.pose_error[:] = e
        m.wake_latency_us[:] = [1.0, 2.0, w]
        tr.add(m, float(i))
    assert tr.messages == 4 and tr.rate_hz() == pytest.approx(1.0)
    assert tr.rms_error()[0] == pytest.approx(math.sqrt((1 + 9 + 4) / 4))
    assert tr.max_abs_error[5] == 3.0
    # new longest wake-ups over 5 ms: 8 and 9 ms (the 6 ms one is hidden behind the 8 ms: a lower bound)
    assert tr.stalls_seen == 2 and tr.longest_stall_ms() == 9.0


def test_stalls_are_counted_as_the_servo_counts_them():
    from servo_loop.loop import STALL_NS

    assert STALL_MS == STALL_NS * 1e-6


def _record(d: Path, n: int, late_us, err_mm: float = 0.0, every: int = 1, run_id: int = 7) -> RecordTail:
    from servo_loop.record import COLUMNS, INDEX, FileRecord

    with FileRecord(d, meta={"run_id": run_id}, every=every) as r:
        for k in range(n):
            row = np.zeros(len(COLUMNS))
            row[INDEX["wake_late_us"]] = late_us[k] if k < len(late_us) else 10.0
            row[INDEX["pose_true_x"]] = err_mm * 1e-3
            row[INDEX["s3"]] = -0.05 * (k == 5)
            r.append(row, 0)
    return RecordTail(d, run_id)


def test_the_record_tail_reads_whole_rows_as_they_come(tmp_path):
    rec = _record(tmp_path, n=10, late_us=[0, 6000, 4000, 12000, 5000.5], err_mm=1.0)
    raw = (tmp_path / "record.bin").read_bytes()
    row = len(raw) // 10
    (tmp_path / "record.bin").write_bytes(raw[: 4 * row + row // 2])  # four rows and a half written so far
    assert rec.poll() and rec.rows == 4 and rec.stalls == 2 and rec.longest_stall_ms == 12.0
    (tmp_path / "record.bin").write_bytes(raw)
    assert rec.poll() and rec.rows == 10 and rec.stalls == 3  # 5000.5 us is over 5 ms
    assert rec.error_rows == 10 and rec.rms_error()[0] == pytest.approx(1.0) and rec.max_abs_s_mps[2] == 0.05
    assert rec.poll() and rec.rows == 10  # nothing new


def test_a_thinned_out_or_foreign_record_is_not_used(tmp_path):
    assert not _record(tmp_path / "a", n=20, late_us=[], every=10).poll()
    assert not RecordTail(_record(tmp_path / "b", n=3, late_us=[]).dir, run_id=8).poll()
    assert not RecordTail(tmp_path / "none").poll()  # not written yet


# --------------------------------------------------------------------------------------------- the end

def test_how_the_end_of_a_run_is_told():
    m = telemetry(t_s=2.99)
    assert end_reason(None, None, None, None, 3.0) is None
    assert end_reason(m, 0.1, True, None, 3.0) is None  # the last ticks, but the telemetry may still come
    assert "reached the run's end" in end_reason(m, 0.3, True, None, 3.0)
    assert end_reason(telemetry(t_s=1.0), 3.0, True, None, 3.0) is None  # a long stall mid-run: the token is there
    assert "liveliness token went away" in end_reason(telemetry(t_s=1.0), 0.0, False, None, 3.0)
    assert end_reason(None, None, None, "its servo has ended (servo.json is written)", 3.0).startswith("its servo")
    assert "supervisor stopped" in end_reason(telemetry(t_s=1.0, supervisor="tracking error"), 0.3, True, None, 3.0)
    assert end_reason(telemetry(t_s=1.0), 4.9, None, None, None) is None
    assert "no telemetry for 5 s" in end_reason(telemetry(t_s=1.0), 5.0, None, None, None)  # --connect, no token


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def _summary() -> dict:
    return {"servo_exit_reason": "end of run", "exit_code": 0, "duration_s": 3.0, "ticks": 2987,
            "rms_error": {"x_mm": 0.3, "y_mm": 0.3, "z_mm": 0.27, "alpha_deg": 0.016, "beta_deg": 0.019,
                          "gamma_deg": 0.008},
            "max_error": {"x_mm": 0.76, "y_mm": 0.67, "z_mm": 2.61, "alpha_deg": 0.034, "beta_deg": 0.038,
                          "gamma_deg": 0.020},
            "max_abs_s": 0.019, "frac_outside_boundary": 0.0, "loop": {"deadline_misses": 148},
            "stalls": {"count": 2, "longest_ms": 27.5}}


def test_a_finished_run_is_said_so_at_once(tmp_path):
    d = tmp_path / "runs" / "launch-20261216-194403-12345"
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps(_summary()))
    out, clock = io.StringIO(), FakeClock()
    res = watch(Target("newest", root=tmp_path / "runs"), None, PlainDisplay(out), clock, clock.sleep)
    assert res["exit_code"] == EXIT_FINISHED and res["state"] == "finished" and clock.t == 100.0  # no wait at all
    text = out.getvalue()
    assert "has already ended (its summary.json is written)" in " ".join(text.split()) and "stalls >5 ms 2" in text
    assert all(len(x) <= WIDTH for x in text.splitlines())
    assert res["summary"]["rms_error"]["x_mm"] == 0.3


def test_a_run_whose_processes_are_gone_without_a_summary_is_finished(tmp_path):
    dead = _dead_pid()
    d = tmp_path / f"launch-20261216-194403-{dead}"
    d.mkdir()
    assert run_dirs.run_status(d) == ("finished", f"its launcher (pid {dead}) is gone and the run never got ready "
                                                  "(no launch.json)")
    (d / "launch.json").write_text(json.dumps({"pids": {"servo": dead}}))
    assert run_dirs.run_status(d)[0] == "finished" and f"servo (pid {dead}) is gone" in run_dirs.run_status(d)[1]
    (d / "launch.json").write_text(json.dumps({"pids": {"servo": os.getpid()}}))  # alive, but not a servo: reused
    assert run_dirs.run_status(d)[0] == "finished"
    (d / "servo.json").write_text("{}")
    assert run_dirs.run_status(d) == ("finished", "its servo has ended (servo.json is written)")


def test_run_states_while_a_run_gets_ready(tmp_path):
    d = tmp_path / f"launch-20261216-194403-{os.getpid()}"
    assert run_dirs.run_status(d)[0] == "absent"
    d.mkdir()
    assert run_dirs.run_status(d)[0] == "starting"  # its launcher (this process) is alive
    assert run_dirs.run_status(tmp_path)[0] == "starting"  # an --out directory: no launcher pid in its name
    (d / "launch.json").write_text("{}")
    assert run_dirs.run_status(d)[0] == "ready"


def test_the_newest_run_directory_and_the_next(tmp_path):
    assert run_dirs.newest_run_dir(tmp_path / "runs") is None
    for name in ("launch-20261216-194403-9", "launch-20261216-194402-99999", "sweep-20261216-200000",
                 "launch-20261215-235959-5"):
        (tmp_path / "runs" / name).mkdir(parents=True)
    assert run_dirs.newest_run_dir(tmp_path / "runs").name == "launch-20261216-194403-9"
    assert run_dirs.newest_run_dir(tmp_path / "runs", exclude=[tmp_path / "runs" / "launch-20261216-194403-9"]).name \
        == "launch-20261216-194402-99999"
    assert run_dirs.launcher_pid(Path("runs/launch-20261216-194403-9")) == 9
    assert run_dirs.launcher_pid(Path("my-run")) is None


def test_the_default_run_directory_is_the_launchs():
    from experiments.launch import LaunchOptions, _run_dir

    d = _run_dir(LaunchOptions())
    assert d.parent == run_dirs.RUNS_ROOT and run_dirs.launcher_pid(d) == os.getpid()


class LeaveAfter(PlainDisplay):
    """A display whose user presses q after ``n`` screens."""

    def __init__(self, out, n):
        super().__init__(out)
        self.n = n

    def key(self):
        self.n -= 1
        return "q" if self.n <= 0 else None


def test_waiting_for_a_run_that_has_not_started_is_not_bounded_by_duration(tmp_path):
    out, clock = io.StringIO(), FakeClock()
    res = watch(Target("next", root=tmp_path / "runs"), 2.0, LeaveAfter(out, 100), clock, clock.sleep)
    # --duration counts once connected: 10 s of waiting (100 screens) and it still waited, until q
    assert res["exit_code"] == EXIT_LEFT and res["state"] == "left" and clock.t > 109.8
    text = out.getvalue()
    assert "waiting for spm launch to make one" in " ".join(text.split()) and "left before the run went live" in text


def test_a_run_directory_named_before_it_exists_is_waited_for(tmp_path):
    out, clock = io.StringIO(), FakeClock()
    res = watch(Target("given", run_dir=tmp_path / "later"), 1.0, LeaveAfter(out, 30), clock, clock.sleep)
    assert res["exit_code"] == EXIT_LEFT
    assert f"waiting for {tmp_path / 'later'}: no such directory yet" in " ".join(out.getvalue().split())


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# --------------------------------------------------------------------------------------------- the command

def test_the_help_lists_the_exit_codes():
    from spm_cli.commands.system_cmds import MONITOR_EPILOG

    table = {int(x.split()[0]): x.split(None, 1)[1] for x in MONITOR_EPILOG.splitlines()
             if x.startswith("  ") and x.split()[0].isdigit()}
    assert table == EXIT_CODES
    assert all(len(x) <= WIDTH for x in MONITOR_EPILOG.splitlines())
