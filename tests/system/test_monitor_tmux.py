"""``spm monitor`` as a user sees it: in tmux, on an 80 x 24 terminal, against a real ``spm launch``.

The monitor is started first, in a directory with no runs yet, with no option at all (the
newest run directory under ``runs/``); then a 3 s ``spm launch`` makes its run directory
there. The screens are read with ``tmux capture-pane`` (``-J``: a line the terminal wrapped
comes back whole, so one longer than 80 columns would show):

* before the run directory exists and while it has no ``launch.json``, the monitor says what
  it waits for;
* live: the title with the run's time, the six tracking errors labelled with their units,
  ``s`` of each leg as a whole bar in the same columns, the drive and supervisor states, the
  loop's timing and the stalls, nothing over 80 columns;
* at the run's end it ends by itself (no key is sent) with exit code 0, leaving the final
  figures on the terminal: the errors over every tick, equal to the launch summary's;
* started again on the finished run it says so at once, with the summary's figures, and
  exits with 5, never showing a waiting or live screen.

The delay from the run's last tick to the monitor's exit is measured (the servo's monotonic
start time plus the record's last tick against the shell's clock after the monitor exits)
and printed; the issue asks for 2 s, and this test asserts only a generous 10 s, since on
this shared VM a stall of the machine can hold any process for a second (timing belongs in
benchmarks). Skipped, saying so, when tmux is not installed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support.security import PY, Procs

TMUX = shutil.which("tmux")
pytestmark = pytest.mark.skipif(TMUX is None, reason="tmux is not installed (apt-get install tmux): the monitor's "
                                                     "screen is read from a tmux pane")
COLS, ROWS = 80, 24
RUN_S = 3.0
END_BOUND_S = 10.0  # asserted; the 2 s is measured and printed (see the module's docstring)
ERROR_ROWS = (("x", "mm"), ("y", "mm"), ("z", "mm"), ("alpha", "deg"), ("beta", "deg"), ("gamma", "deg"))


class Tmux:
    """A tmux server of the test's own (its own socket), killed at ``close``."""

    def __init__(self, tmp: Path):
        self.sock = str(tmp / "tmux.sock")

    def __call__(self, *args) -> str:
        return subprocess.run([TMUX, "-S", self.sock, *args], check=True, capture_output=True, text=True,
                              timeout=10).stdout

    def start(self, name: str, cwd: Path, argv: list[str]) -> None:
        """``argv`` in a new 80 x 24 session; the pane stays after it, showing its exit code and the time."""
        cmd = (f"cd {cwd} && {' '.join(argv)}; rc=$?; date +%s.%N > {cwd}/{name}.exit_time; "
               f"echo monitor exit code $rc; sleep 600")
        self("new-session", "-d", "-x", str(COLS), "-y", str(ROWS), "-s", name, cmd)

    def screen(self, name: str, history: bool = False) -> list[str]:
        out = self("capture-pane", "-p", "-J", "-t", name, *(["-S", "-60"] if history else []))
        return out.rstrip("\n").split("\n")

    def close(self) -> None:
        subprocess.run([TMUX, "-S", self.sock, "kill-server"], capture_output=True, timeout=10)


def _wait(what: str, predicate, timeout_s: float, poll_s: float = 0.1):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = predicate()
        if got:
            return got
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


@pytest.fixture(scope="module")
def watched(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("monitor")
    tmux = Tmux(tmp)
    procs = Procs(tmp)
    monitor = [PY, "-m", "spm_cli.main", "monitor"]
    seen = {"screens": []}
    try:
        tmux.start("live", tmp, monitor)  # before any run: it waits for one
        seen["no_run"] = _wait("the monitor's first screen", lambda: (lambda s: s if "WAITING" in s[0] else None)(
            tmux.screen("live")), 30)
        # the launcher's process id stands in the name, as in spm launch's own run directories: this test's
        run_dir = tmp / "runs" / f"launch-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        launch = procs.start([PY, "-m", "spm_cli.main", "launch", "--duration", str(RUN_S), "--no-plots", "--json",
                              "--out", str(run_dir)], "launch", death_signal=signal.SIGTERM)
        end = time.monotonic() + 120
        while time.monotonic() < end and not (tmp / "live.exit_time").exists():
            ready = (run_dir / "launch.json").exists()
            s = tmux.screen("live")
            seen["screens"].append((ready, s))
            time.sleep(0.1)
        seen["final"] = tmux.screen("live", history=True)
        assert launch.wait(60) == 0, launch.stderr()
        seen["summary"] = json.loads((run_dir / "summary.json").read_text())
        seen["servo"] = json.loads((run_dir / "servo.json").read_text())
        seen["exit_time"] = float((tmp / "live.exit_time").read_text())
        from servo_loop.record import load_record

        last_tick_s = float(load_record(run_dir)["t_s"][-1])
        wall_minus_mono = time.time() - time.monotonic()
        seen["run_end_wall"] = seen["servo"]["t0_ns"] * 1e-9 + last_tick_s + wall_minus_mono
        # the same run, finished: said so at once
        t0 = time.time()
        tmux.start("done", tmp, monitor)
        seen["done"] = _wait("the monitor on the finished run to exit", lambda: (lambda s: s if any(
            x.startswith("monitor exit code") for x in s) else None)(tmux.screen("done", history=True)), 30)
        seen["done_s"] = float((tmp / "done.exit_time").read_text()) - t0
        seen["run_dir"] = run_dir
        yield seen
    finally:
        tmux.close()
        procs.close()


def _fits(lines):
    assert lines and all(len(x) <= COLS for x in lines), [x for x in lines if len(x) > COLS]


def _live(seen):
    live = [s for _, s in seen["screens"] if "LIVE" in s[0]]
    assert live, "no live screen was seen"
    return live


def test_it_waits_for_a_run_that_has_not_started(watched):
    first = watched["no_run"]
    _fits(first)
    assert "no launch run directory under runs/ yet: waiting for spm launch to make one." in " ".join(first)
    starting = [s for ready, s in watched["screens"] if not ready and "the run is starting" in " ".join(s)]
    assert starting, "no screen said it waited for launch.json while there was none"
    assert f"waiting for runs/{watched['run_dir'].name}/launch.json" in " ".join(starting[-1])
    _fits(starting[-1])


def test_the_live_screen_labels_its_figures_within_80_columns(watched):
    live = _live(watched)
    for s in live:
        _fits(s)
        assert len(s) <= ROWS
    s = live[-1]
    assert s[0].startswith(f"spm monitor  {watched['run_dir'].name}")
    assert re.search(r"LIVE  t \d+\.\d\d of 3\.00 s$", s[0]), s[0]
    text = "\n".join(s)
    assert re.search(r"drive [A-Z_]+ +supervisor ", text) and "controller enhanced" in text
    assert re.search(r"dynamics (fresh|stale|fallback|none), [\d.]+ ms old, \d+ rejected +missed deadlines \d+", text)
    assert re.search(r"period p50 +[\d.]+ p99 +[\d.]+ max +\d+ +ticks \d+", text)
    assert re.search(r"wake +p50 +[\d.]+ p99 +[\d.]+ max +\d+ +stalls >5 ms: \d+", text)
    for name, unit in ERROR_ROWS:  # labelled with units, three numbers each: now, rms, max
        row = next((x for x in s if x.split()[:2] == [name, unit]), None)
        assert row is not None, (name, text)
        float(row.split()[2]), float(row.split()[3]), float(row.split()[4])
    legs = [x for x in s if x.startswith("leg ")]
    assert [x[:5] for x in legs] == [f"leg {i}" for i in range(1, 7)], text
    for x in legs:  # whole bars in the same columns: '[', the layer's edges (or '=' filled to them), zero, ']'
        assert x[14] == "[" and x[25] in ":=" and x[35] == "|" and x[45] in ":=" and x[56] == "]", x
    assert "s0 0.060 m/s" in text and "against the boundary layer" in text


def test_it_ends_by_itself_at_the_runs_end_with_the_final_figures(watched):
    final = [x for x in watched["final"] if x]
    _fits(final)
    assert final[-1] == "monitor exit code 0", final
    top = next(i for i, x in enumerate(final) if x.startswith("spm monitor  "))
    block = final[top:-1]
    assert len(block) <= ROWS - 1  # the final figures and the prompt after them fit the terminal
    summary, servo = watched["summary"], watched["servo"]
    stopped = summary.get("supervisor_stop_s") is not None
    assert re.search(r"(ENDED|STOPPED)  t \d+\.\d\d of 3\.00 s$", block[0]), block[0]
    text = "\n".join(block)
    assert f"ENDED ({servo['exit_reason']})" in " ".join(block), text
    assert f"ticks {servo['ticks']}" in text and f"missed deadlines {servo['deadline_misses']}" in text
    assert f"stalls >5 ms: {servo['stalls']['count']}" in text
    assert f"over {summary['ticks']} ticks (record)" in text
    if not stopped:  # the errors over every tick: the launch summary's (which cuts a stopped run at its stop)
        for name, unit in ERROR_ROWS:
            row = next(x for x in block if x.split()[:2] == [name, unit]).split()
            want_rms, want_max = summary["rms_error"][f"{name}_{unit}"], summary["max_error"][f"{name}_{unit}"]
            tol = 0.0015 if unit == "mm" else 0.00015  # one unit in the last place shown
            assert abs(float(row[3]) - want_rms) <= tol and abs(float(row[4]) - want_max) <= tol, (row, want_rms)
    delay_s = watched["exit_time"] - watched["run_end_wall"]
    sys.stderr.write(f"\nspm monitor exited {delay_s:.2f} s after the run's last tick\n")
    assert 0 < delay_s < END_BOUND_S


def test_on_a_finished_run_it_says_so_at_once(watched):
    s = [x for x in watched["done"] if x]
    _fits(s)
    assert s[-1] == "monitor exit code 5", s
    text = " ".join(s)
    assert f"the run runs/{watched['run_dir'].name} has already ended (its summary.json is written)" in text
    assert "WAITING" not in text and "LIVE" not in text
    rms = watched["summary"]["rms_error"]["x_mm"]
    assert any(x.split()[:3] == ["x", "mm", f"{rms:.3f}"] for x in s), s
    sys.stderr.write(f"\nspm monitor on the finished run: exit 5 after {watched['done_s']:.2f} s\n")
