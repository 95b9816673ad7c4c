"""Measure the CANopen drive against the drive node in real time: SYNC jitter, sample age, command delay, CPU per call.

    python -m experiments.canopen_bench [--seconds 10] [--rt-priority 20]

A loop shaped like ``ServoLoop`` (read, write the static load, ``prepare`` the next deadline,
spin to it) runs the master for ``--seconds`` at 1 kHz against a node process on the project's
namespace. Reported as distributions (p50, p90, p99, max; us), with the date: the SYNC period
error, the sample age at read (read time minus the SYNC's send time), stale reads, the command
delay (a write to the node's receipt of the next SYNC, where it takes effect), the node's SYNC
queueing and answer times, TPDOs back after SYNC, and the CPU of read, write and prepare.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from experiments.fieldbus_bench import dist_us


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.canopen_bench")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rt-priority", type=int, default=20)
    a = p.parse_args(argv)
    import tempfile

    from hil.canopen_factory import Rig
    from servo_loop.drive import EncoderSample
    from servo_loop.fieldbus.canopen_drive import CanopenDriveConfig, Cia402CanopenDrive
    from spm_model import PlatformModel, default_params

    tmp = tempfile.mkdtemp(prefix="spm-canopen-bench-")
    rig = Rig(run_dir=tmp, rt_priority=a.rt_priority)
    try:
        cfg = CanopenDriveConfig(transport=rig.spec, truth_ring=rig.ring, rx_priority=a.rt_priority,
                                 heartbeat_misses=50, sync_loss_cycles=1000)
        d = Cia402CanopenDrive(default_params(), cfg)
        m = PlatformModel()
        hold = m.static_forces(m.home)
        d.open(time.monotonic_ns())
        d.enable(time.monotonic_ns())
        s = EncoderSample()
        n = int(a.seconds * 1000)
        pc = time.perf_counter_ns
        age, stale, rd, wr, pr, t_write, t_sync = [], 0, [], [], [], [], []
        P = 1_000_000
        t0 = time.monotonic_ns() + 5 * P
        for k in range(n):
            dl = t0 + k * P
            if dl - time.monotonic_ns() > 300_000:
                c = pc()
                d.prepare(dl)
                pr.append(pc() - c)
            while time.monotonic_ns() < dl:
                pass
            now = time.monotonic_ns()
            c = pc()
            st = d.read(now, s)
            rd.append(pc() - c)
            if st & 64:
                stale += 1
            else:
                age.append(now - s.sample_time_ns)
                t_sync.append(s.sample_time_ns)
            c = pc()
            d.write(hold, time.monotonic_ns())
            wr.append(pc() - c)
            t_write.append(time.monotonic_ns())
        d.close(time.monotonic_ns())
        ts = np.unique(np.array(t_sync, dtype=np.int64))
        rec = np.fromfile(f"{tmp}/drive_node_truth.f64").reshape(-1, 38)
        tn = np.sort(rec[:, 1].astype(np.int64))
        tw = np.array(t_write, dtype=np.int64)
        j = np.searchsorted(tn, tw)  # the node's receipt of the first SYNC after each write: where it acts
        ok = j < len(tn)
        delay = tn[j[ok]] - tw[ok]
        n_sets = d.counters["sets"]
        out = {"date": time.strftime("%Y-%m-%d %H:%M"), "seconds": a.seconds, "rt_priority": a.rt_priority,
               "transport": rig.spec.describe(), "budget": d.budget.as_dict(),
               "sync_period_error_us (of the SYNCs that read used)": dist_us(np.abs(np.diff(ts) - P)),
               "sample_age_at_read_us": dist_us(age), "stale_reads": stale, "reads": n,
               "command_delay_us": dist_us(delay), "tpdos_back_after_sync_us": dist_us(d.tpdo_back_ns[:min(n_sets, len(d.tpdo_back_ns))]),
               "node_sync_queue_us": dist_us(np.nan_to_num(rec[:, 36]) * 1e3),
               "node_answer_us": dist_us(rec[:, 37] * 1e3),
               "cpu_read_us": dist_us(rd), "cpu_write_us": dist_us(wr), "cpu_prepare_us": dist_us(pr),
               "counters": d.counters}
        print(json.dumps(out))
    finally:
        rig.close()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
