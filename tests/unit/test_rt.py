"""The opt-in real-time settings: validation, and the spin before each deadline per scheduling class."""

import math

import pytest

from servo_loop.clock import DEFAULT_SPIN_US, RealClock
from servo_loop.rt import FULL_PERIOD_SPIN_US, RT_SPIN_US, RtSettings, apply_rt, effective_spin_us
from spm_model import OptionError


def test_whole_period_spin_without_rt_and_a_sleep_under_sched_fifo():
    assert effective_spin_us(RtSettings()) == FULL_PERIOD_SPIN_US == DEFAULT_SPIN_US
    # under SCHED_FIFO most of the period must sleep: less than half of the 1 ms period spins
    assert 0 < effective_spin_us(RtSettings(enabled=True)) == RT_SPIN_US < 500
    assert effective_spin_us(RtSettings(enabled=True, spin_us=50)) == 50
    assert effective_spin_us(RtSettings(spin_us=0)) == 0


@pytest.mark.parametrize("bad", [-1, math.nan, math.inf, "300", True, 2e9])
def test_bad_spin_is_refused_with_its_name(bad):
    with pytest.raises(OptionError) as e:
        RtSettings(spin_us=bad)
    assert "--spin-us" in str(e.value)


def test_disabled_settings_change_nothing():
    assert apply_rt(RtSettings()) == {"enabled": False}


def test_real_clock_returns_at_or_after_the_deadline_with_a_sleep():
    c = RealClock(spin_us=RT_SPIN_US)
    for _ in range(20):
        d = c.now_ns() + 1_000_000
        assert c.sleep_until(d) >= d
