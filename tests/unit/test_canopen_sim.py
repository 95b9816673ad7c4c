"""``--drive canopen-sim``, the deterministic twin of the CANopen drive's timing (``hil.canopen_sim``).

Where the SYNC goes (prepare, ``sync_after_write_us`` after the tick's write), when the sample
is latched and the torques act (``sync_to_node_us`` after the SYNC), when the TPDOs are back
(``tpdo_back_us``: a read before that is stale), what the sample is stamped with (the SYNC's
send time), and that a whole ``spm simulate`` run is the same twice. The conformance suite runs
against it as a built-in factory (``tests/unit/test_drive_conformance.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from hil.canopen_sim import CanopenTwinDrive, make_drive
from servo_loop.drive import DriveRequest, EncoderSample, Status
from spm_model import OptionError, PlatformModel, default_params

P = 1_000_000


def _twin(**options) -> CanopenTwinDrive:
    return make_drive(DriveRequest(params=default_params(), disturbance="none", realtime=False,
                                   options={k: str(v) for k, v in options.items()}))


def _enabled(d: CanopenTwinDrive, t0: int = 9 * P) -> EncoderSample:
    s = EncoderSample()
    d.open(t0)
    d.read(t0, s)
    assert not d.enable(t0) & Status.REFUSED
    return s


def test_the_sample_is_latched_at_the_sync_and_stamped_with_its_send_time():
    d = _twin(sync_after_write_us=100, sync_to_node_us=50, tpdo_back_us=300)
    s = _enabled(d)
    m = PlatformModel()
    hold = m.static_forces(m.home)
    d.write(hold, 10 * P)
    d.prepare(11 * P)  # the SYNC: 100 us after the write
    assert d.read(11 * P, s) == 0
    assert s.sample_time_ns == 10 * P + 100_000
    # the truth is the plant's at the node's SYNC, 50 us later: the inner drive was integrated to it
    assert d.inner.plant is d.plant


def test_a_read_before_the_tpdos_are_back_is_stale_and_repeats_the_previous_sample():
    d = _twin(sync_after_write_us=100, sync_to_node_us=50, tpdo_back_us=800)
    s = _enabled(d)
    m = PlatformModel()
    d.write(m.static_forces(m.home), 10 * P)
    t_open = s.sample_time_ns
    d.prepare(11 * P)
    st = d.read(11 * P, s)  # SYNC at 10.1 ms, back at 10.9 ms: in time
    assert not st & Status.STALE_SAMPLE and s.sample_time_ns == 10 * P + 100_000
    d.write(m.static_forces(m.home), 11 * P)
    d.prepare(12 * P)
    st = d.read(11 * P + 850_000, s)  # before 11.1 + 0.8 ms: nothing new
    assert st & Status.STALE_SAMPLE and s.sample_time_ns == 10 * P + 100_000 > t_open


def test_a_command_acts_from_the_nodes_sync_after_it():
    # the same force written at 10 ms, the SYNC sent 100 us or 500 us after it, the node 50 us later:
    # at 10.9 ms the force has acted for 750 us or 350 us, and the plant has moved accordingly
    extended = {}
    for after in (100, 500):
        d = _twin(sync_after_write_us=after, sync_to_node_us=50, tpdo_back_us=300)
        _enabled(d)
        m = PlatformModel()
        d.write(m.static_forces(m.home) + 200.0, 10 * P)
        d.prepare(11 * P)
        probe = EncoderSample()
        d.inner.read(10 * P + 900_000, probe)  # the plant itself, at a fixed time
        extended[after] = d.inner.true_lengths - m.ik(m.home).lengths_m
    assert np.all(extended[100] > 0) and np.all(extended[500] > 0)
    ratio = extended[500] / extended[100]  # from rest, s ~ t^2: (350 / 750)^2 = 0.22
    assert np.all(np.abs(ratio - (350 / 750) ** 2) < 0.05), ratio


def test_the_same_options_give_the_same_samples_twice():
    runs = []
    for _ in range(2):
        d = _twin()
        s = _enabled(d)
        m = PlatformModel()
        out = []
        for k in range(50):
            d.write(m.static_forces(m.home) + 30.0 * np.sin(0.3 * k), (10 + k) * P)
            d.prepare((11 + k) * P)
            d.read((11 + k) * P, s)
            out.append((s.sample_time_ns, *s.counts))
        runs.append(out)
    assert runs[0] == runs[1]


@pytest.mark.parametrize("key, value", [("tpdo_back_us", "950"), ("tpdo_back_us", "abc"), ("sync_to_node_us", "-1"),
                                        ("bitrate", "500000"), ("bitrate", "999"), ("bogus", "1")])
def test_bad_twin_options_are_one_line_option_errors(key, value):
    with pytest.raises(OptionError) as e:
        _twin(**{key: value})
    assert "--drive-option" in str(e.value) and "\n" not in str(e.value)


def test_tpdos_cannot_come_back_before_the_node_had_the_sync():
    with pytest.raises(OptionError, match="sync_to_node_us"):
        _twin(sync_to_node_us=300, tpdo_back_us=200)


def test_spm_simulate_with_the_twin_is_deterministic_and_reports_its_timing(tmp_path):
    from experiments.simulate import RunOptions, simulate

    outs = []
    for _ in range(2):
        summary, cols = simulate(RunOptions(duration_s=0.5, drive="canopen-sim"), warm=False)
        outs.append((summary, cols))
    (s1, c1), (s2, c2) = outs
    timing = {"read_us", "poll_us", "update_us", "write_us", "publish_us", "compute_us", "prepare_us"}
    for name in c1:
        if name not in timing:
            assert np.array_equal(c1[name], c2[name], equal_nan=True), name
    assert s1["rms_error"] == s2["rms_error"]
    drv = s1["drive"]
    assert drv["name"] == "canopen-sim" and drv["tpdo_back_us"] == 390.0 and drv["bus_load"] == pytest.approx(0.703)
    assert drv["syncs"] >= 500 and drv["stale_reads"] == 0 and drv["fallback_syncs"] == 0


def test_spm_simulate_refuses_the_real_canopen_drive_in_virtual_time():
    from experiments.simulate import RunOptions, SimulationSetup

    with pytest.raises(OptionError, match="canopen-sim"):
        SimulationSetup(RunOptions(duration_s=0.5, drive="canopen"))
