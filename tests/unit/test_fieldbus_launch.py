"""What ``spm launch --drive canopen`` decides before anything starts (``experiments.fieldbus_launch.plan``), and its figures."""

from __future__ import annotations

import os

import numpy as np
import pytest

from experiments import fieldbus_launch as F
from spm_model import OptionError, SetupError


def test_other_drives_have_no_fieldbus():
    assert F.plan("simulated", {}, 1_000_000) is None and F.plan("canopen-sim", {}, 1_000_000) is None


def test_a_run_gets_a_namespace_and_port_of_its_own_and_the_bus_load_is_printed(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(F.T.shutil, "which", lambda name: "/usr/sbin/ip")
    lines = []
    a, b = F.plan("canopen", {}, 1_000_000, lines.append), F.plan("canopen", {}, 1_000_000)
    assert a.spec.netns.startswith(f"spmcan-{os.getpid()}-") and a.create_netns
    assert (a.spec.netns, a.spec.port) != (b.spec.netns, b.spec.port)
    assert a.drive_options["netns"] == a.spec.netns and a.drive_options["port"] == str(a.spec.port)
    assert lines == [f"spm launch: CAN bus ({a.spec.describe()}): 6 frames and 703 bits per 1000 us cycle at "
                     "1 Mbit/s: bus load 70.3% (worst cycle 105.0%)"]
    # spm launch's defaults for this machine, each overridable
    assert (a.cfg.node_rt_priority, a.cfg.rx_priority) == (20, 20) and a.servo_env() is None
    assert a.cfg.node_cpu == (os.cpu_count() - 1 if os.cpu_count() >= 2 else None)
    pinned = F.plan("canopen", {"servo_cpu": "auto"}, 1_000_000)
    if os.cpu_count() >= 2:
        assert pinned.servo_env()["SPM_SERVO_MAIN_CPU"] != str(pinned.cfg.node_cpu)


def test_not_root_is_one_line_before_anything_starts(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(SetupError) as e:
        F.plan("canopen", {}, 1_000_000)
    assert "not root" in str(e.value) and "CAN namespace" in str(e.value) and "\n" not in str(e.value)


def test_a_bus_load_above_80_percent_is_refused_naming_the_settings():
    with pytest.raises(OptionError) as e:
        F.plan("canopen", {"bitrate": "500000"}, 1_000_000)
    assert "bitrate=500000" in str(e.value) and "140.6%" in str(e.value) and "80%" in str(e.value)


def test_the_virtual_bus_cannot_reach_another_process(monkeypatch):
    with pytest.raises(OptionError, match="virtual"):
        F.plan("canopen", {"interface": "virtual"}, 1_000_000)


def test_command_delay_is_each_write_to_the_next_node_sync():
    writes = np.array([100, 1_100, 2_050])
    syncs = np.array([50, 250, 1_300, 2_000, 2_400])
    assert F.command_delays_ns(writes, syncs).tolist() == [150, 200, 350]
    assert F.command_delays_ns(np.array([3_000]), syncs).size == 0  # no SYNC after it (the run ended)
