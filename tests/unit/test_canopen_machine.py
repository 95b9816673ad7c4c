"""The rule by which a CANopen system test that failed on this machine's timing is skipped (tests/support/canopen_machine.py)."""

from __future__ import annotations

import json

import pytest

from tests.support.canopen_machine import REFERENCE_US, SLOWDOWN_SKIP, skip_if_too_slow, slowdown, tick_figures


def _run(tmp_path, name, p50, misses=10, ticks=3000):
    d = tmp_path / name
    d.mkdir()
    (d / "servo.json").write_text(json.dumps({"tick_compute_us": {"p50": p50}, "deadline_misses": misses,
                                              "ticks": ticks}))
    return d


def _bench(*ratios):
    return {k: v * r for (k, v), r in zip(REFERENCE_US.items(), ratios)}


def test_the_figures_come_from_servo_json_and_none_without_it(tmp_path):
    assert tick_figures(_run(tmp_path, "a", 812.5, 700, 2300)) == {"tick_p50_us": 812.5, "misses": 700,
                                                                    "ticks": 2300}
    assert tick_figures(tmp_path / "missing") is None


def test_the_slowdown_is_the_median_kernel_ratio():
    assert slowdown(_bench(1.0, 1.0, 1.0)) == pytest.approx(1.0)
    assert slowdown(_bench(1.79, 1.79, 1.82)) == pytest.approx(1.79)
    assert slowdown(_bench(3.0, 1.07, 1.11)) == pytest.approx(1.11)  # one kernel's spike does not excuse


def test_a_slow_machine_skips_naming_the_figures_and_a_usual_one_lets_the_failure_stand(tmp_path):
    figs = [tick_figures(_run(tmp_path, "slow", 919.9, 793, 2208)), None]
    b = _bench(1.79, 1.79, 1.82)
    with pytest.raises(pytest.skip.Exception, match=r"a clean run: .*1\.79x slower.*tick p50 920 us, 793 of 2208"):
        skip_if_too_slow(figs, "a clean run", (slowdown(b), b))
    b = _bench(SLOWDOWN_SKIP - 0.01, 1.1, 1.1)
    note = skip_if_too_slow(figs, "a clean run", (slowdown(b), b))
    assert note.startswith("(the machine measured right after: 1.10x") and "the failure stands" in note
