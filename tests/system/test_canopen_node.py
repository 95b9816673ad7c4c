"""The CANopen master drive against the drive node in its own process (slow: real processes, a namespace, real time).

Function, not timing: an injected following error reaches the master as FAULT with its code
(EMCY), the truth ring gives the node's pose for the master's sample, and a killed node is
detected by the heartbeat consumer as COMM_ERROR and FAULT(COMMUNICATION). Each test makes its
own rig (namespace + node) and removes it; nothing is left running.
"""

from __future__ import annotations

import os
import shutil
import signal
import time

import numpy as np
import pytest

from servo_loop.drive import DriveState, EncoderSample, FaultCode, Status
from servo_loop.fieldbus import mapping as M

pytestmark = pytest.mark.slow


@pytest.fixture
def rig(tmp_path):
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 for the CAN namespace")
    pytest.importorskip("canopen")
    from hil.canopen_factory import RT_PRIORITY, Rig

    r = Rig(run_dir=str(tmp_path), rt_priority=RT_PRIORITY)
    try:
        yield r
    finally:
        r.close()
        from servo_loop.fieldbus.transport import namespace_exists

        assert not namespace_exists(r.netns)


def _drive(rig, **kw):
    from hil.canopen_factory import RT_PRIORITY
    from servo_loop.fieldbus.canopen_drive import CanopenDriveConfig, Cia402CanopenDrive
    from spm_model import default_params

    cfg = CanopenDriveConfig(transport=rig.spec, node_id=rig.node_id, truth_ring=rig.ring, rx_priority=RT_PRIORITY, **kw)
    return Cia402CanopenDrive(default_params(), cfg)


def _cycle(d, n, force=None):
    s = EncoderSample()
    st = 0
    for _ in range(n):
        t = time.monotonic_ns()
        d.prepare(t + 1_000_000)
        while time.monotonic_ns() < t + 1_000_000:
            pass
        st = d.read(time.monotonic_ns(), s)
        if force is not None:
            d.write(force, time.monotonic_ns())
    return st, s


def test_an_injected_following_error_reaches_the_master_as_fault_with_its_code(rig):
    from spm_model import PlatformModel

    # lenient watchdogs on both sides (this VM starves a test process's threads for 100s of ms under load):
    # the test is about the EMCY, not about a lost master or node
    d = _drive(rig, heartbeat_misses=100, master_timeout_ms=2000, sync_loss_cycles=2000)
    try:
        d.open(time.monotonic_ns())
        assert d.state == DriveState.SWITCH_ON_DISABLED
        assert not d.enable(time.monotonic_ns()) & Status.REFUSED and d.state == DriveState.OPERATION_ENABLED
        m = PlatformModel()
        _cycle(d, 50, m.static_forces(m.home))
        pose, legs, dist = np.zeros(6), np.zeros(6), np.zeros(9)
        assert d.truth() is not None and d.truth().fill(pose, legs, dist)
        assert np.abs(pose - m.home).max() < 1e-3  # the node's true pose: held at home
        d.sdo_write(M.SIM_CONTROL, M.SIM_INJECT_CODE, 0x8611)
        for _ in range(200):
            st, _ = _cycle(d, 1)
            if d.state == DriveState.FAULT:
                break
        assert d.state == DriveState.FAULT and st & Status.FAULT
        assert d.fault_code == FaultCode.FOLLOWING_ERROR
        assert [c for _, c, _ in d.emcy_log] == [0x8611]
        assert d.sdo_read(M.ERROR_CODE) == 0x8611  # 0x603F holds it too
        assert not d.fault_reset(time.monotonic_ns()) & Status.REFUSED
        assert d.state == DriveState.SWITCH_ON_DISABLED and d.fault_code == FaultCode.NONE
    finally:
        d.close(time.monotonic_ns())
    events = (rig.run_dir / "drive_node_events.jsonl").read_text()
    assert '"injected_fault"' in events and '"code": 34321' in events


def test_a_killed_node_is_a_lost_heartbeat(rig):
    d = _drive(rig, heartbeat_ms=10, heartbeat_misses=3)
    try:
        d.open(time.monotonic_ns())
        st, _ = _cycle(d, 20)
        assert not st & Status.COMM_ERROR
        os.killpg(rig.proc.pid, signal.SIGKILL)
        t_kill = time.monotonic_ns()
        while not st & Status.COMM_ERROR and time.monotonic_ns() - t_kill < 2_000_000_000:
            st, _ = _cycle(d, 1)
        lost_after_ms = (time.monotonic_ns() - t_kill) * 1e-6
        assert st & Status.COMM_ERROR and st & Status.FAULT, lost_after_ms
        assert d.state == DriveState.FAULT and d.fault_code == FaultCode.COMMUNICATION and d.heartbeat_lost == 1
        assert d.command(1, time.monotonic_ns()) & Status.REFUSED  # nothing but a reset, once it answers again
    finally:
        d.close(time.monotonic_ns())
