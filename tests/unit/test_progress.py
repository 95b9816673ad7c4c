"""The live progress line: on a terminal only, within 80 columns, erased before the summary; what it shows."""

import io

import numpy as np

from experiments.simulate import RunOptions, simulate
from protocol.messages import Telemetry
from spm_cli.progress import WIDTH, ProgressLine


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_it_is_silent_when_not_a_terminal():
    out = io.StringIO()
    line = ProgressLine(10.0, stream=out)
    assert not line.enabled
    simulate(RunOptions(duration_s=0.2), progress=line.update_from_view)
    line.done()
    assert out.getvalue() == ""


def test_it_shows_time_tracking_so_far_and_misses_within_80_columns_then_erases_itself():
    out = Tty()
    line = ProgressLine(10.0, "simulate ", stream=out)
    assert line.enabled
    s, _ = simulate(RunOptions(duration_s=0.5), progress=line.update_from_view)
    text = out.getvalue()
    shown = [x for x in text.split("\r") if x.strip()]
    assert shown and all(len(x) <= WIDTH for x in text.split("\r"))
    assert shown[0].startswith("simulate ") and "/10 s" in shown[0] and "rms x" in shown[0] and "misses 0" in shown[0]
    line.done()
    assert out.getvalue().endswith("\r" + " " * WIDTH + "\r")  # erased: the summary starts on a clean line


def test_the_rms_so_far_is_the_rms_of_the_samples_given():
    out = Tty()
    line = ProgressLine(4.0, stream=out)
    m = Telemetry.empty()
    for e in (3.0, -4.0):  # rms 3.536 mm in x
        m.pose_error = np.array([e, 0.0, 1.0, 0, 0, 0])
        m.t_s, m.deadline_misses, m.staleness_ms, m.dynamics_status = 1.0, 2, 4.0, "fresh"
        line.update_from_telemetry(m)
    assert line.text(1.0, 2, 4.0, "fresh") == "  1.0/4 s  rms x 3.536 y 0.000 z 1.000 mm  misses 2  dyn  4.0 ms fresh"
    line.update_from_telemetry(None)  # nothing new: nothing changes
    assert "rms x 3.536" in line.text(1.0, 2, 4.0)
