"""Measure a CAN transport between two processes: send cost, round trip, and the 1 kHz SYNC/PDO cycle.

    python -m experiments.fieldbus_bench --interface udp_multicast [--seconds 5] [--json]
    python -m experiments.fieldbus_bench --interface remote

A responder process (``--role responder``) answers on the same bus: it echoes a request
frame at once (the round trip), and answers each SYNC with three 8-byte frames (the packed
TPDOs of the six-axis drive). The measuring side, on 1 ms absolute deadlines (sleep, then
spin), sends SYNC plus two 6-byte frames (the packed RPDOs) and polls without blocking for
the three answers. Raw python-can frames with the CANopen COB-IDs: a measurement of the bus,
not a CANopen implementation. Distributions (p50, p90, p99, max) in microseconds.

``udp_multicast`` runs in a namespace this tool creates and removes; ``remote`` starts a
python-can-remote relay on 127.0.0.1 and stops it.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import time

import numpy as np

from servo_loop.fieldbus import transport as T

SYNC_ID, RPDO_IDS, TPDO_IDS = 0x080, (0x201, 0x301), (0x181, 0x281, 0x381)
REQ_ID, ECHO_ID, STOP_ID = 0x601, 0x581, 0x7FF


def dist_us(ns: list[int] | np.ndarray) -> dict:
    a = np.asarray(ns, dtype=float) * 1e-3
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 1), "p90": round(float(np.percentile(a, 90)), 1),
            "p99": round(float(np.percentile(a, 99)), 1), "max": round(float(a.max()), 1)}


def responder(spec: T.TransportSpec) -> None:
    import can

    bus = T.open_bus(spec)
    tpdos = [can.Message(arbitration_id=i, data=bytearray(8), is_extended_id=False) for i in TPDO_IDS]
    echo = can.Message(arbitration_id=ECHO_ID, data=bytearray(8), is_extended_id=False)
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    try:
        while True:
            m = bus.recv(1.0)
            if m is None:
                continue
            i = m.arbitration_id
            if i == SYNC_ID:
                for t in tpdos:
                    t.data[0] = m.data[0] if m.dlc else 0  # the SYNC counter: which cycle this answers
                    bus.send(t)
            elif i == REQ_ID:
                echo.data[:] = m.data
                bus.send(echo)
            elif i == STOP_ID:
                break
    finally:
        bus.shutdown()


def _drain(bus, until_ns: int = 0):
    while True:
        m = bus.recv(0.0)
        if m is None and time.monotonic_ns() >= until_ns:
            return


def measure(bus, seconds: float) -> dict:
    import can

    out = {}
    msg = can.Message(arbitration_id=0x401, data=bytearray(8), is_extended_id=False)
    # 1. the CPU cost of one send (8-byte frame), paced at 0.5 ms
    cpu = []
    for _ in range(1000):
        t0 = time.thread_time_ns()
        bus.send(msg)
        cpu.append(time.thread_time_ns() - t0)
        _drain(bus, time.monotonic_ns() + 500_000)
    out["send_cpu_us"] = dist_us(cpu)
    # 2. round trip: request, blocking receive of the echo
    req = can.Message(arbitration_id=REQ_ID, data=bytearray(8), is_extended_id=False)
    rtt, lost = [], 0
    for k in range(1000):
        req.data[0:4] = k.to_bytes(4, "little")
        t0 = time.monotonic_ns()
        bus.send(req)
        while True:
            m = bus.recv(0.5)
            if m is None:
                lost += 1
                break
            if m.arbitration_id == ECHO_ID and bytes(m.data[0:4]) == k.to_bytes(4, "little"):
                rtt.append(time.monotonic_ns() - t0)
                break
        _drain(bus, time.monotonic_ns() + 300_000)
    out["round_trip_us"] = dist_us(rtt)
    out["round_trip_lost"] = lost
    # 3. the 1 kHz cycle: SYNC + 2 RPDOs, poll for the 3 TPDOs until 0.1 ms before the next deadline
    sync = can.Message(arbitration_id=SYNC_ID, data=bytearray(1), is_extended_id=False)  # with the SYNC counter
    rpdos = [can.Message(arbitration_id=i, data=bytearray(6), is_extended_id=False) for i in RPDO_IDS]
    n = int(seconds * 1000)
    back, send_cpu, poll_cpu, own, jitter = [], [], [], 0, []
    missing = late = 0
    period = 1_000_000
    t0 = time.monotonic_ns() + 10 * period
    prev = None
    for k in range(n):
        deadline = t0 + k * period
        ahead = deadline - time.monotonic_ns() - 200_000
        if ahead > 0:
            time.sleep(ahead * 1e-9)
        while time.monotonic_ns() < deadline:
            pass
        c0 = time.thread_time_ns()
        for r in rpdos:
            bus.send(r)
        counter = k % 240 + 1
        sync.data[0] = counter
        t_sync = time.monotonic_ns()
        bus.send(sync)
        send_cpu.append(time.thread_time_ns() - c0)
        if prev is not None:
            jitter.append(abs(t_sync - prev - period))
        prev = t_sync
        got = 0
        c1 = time.thread_time_ns()
        stop_at = deadline + period - 100_000
        while got < 3 and time.monotonic_ns() < stop_at:
            m = bus.recv(0.0)
            if m is None:
                continue
            if m.arbitration_id in TPDO_IDS:
                if m.data[0] != counter:
                    late += 1  # the answer to an earlier cycle's SYNC
                    continue
                got += 1
                if got == 3:
                    back.append(time.monotonic_ns() - t_sync)
            else:
                own += 1
        poll_cpu.append(time.thread_time_ns() - c1)
        if got < 3:
            missing += 1
    out["cycle"] = {"cycles": n, "tpdos_back_after_sync_us": dist_us(back), "cycles_missing_a_tpdo": missing,
                    "tpdos_late_for_their_cycle": late,
                    "send_3_frames_cpu_us": dist_us(send_cpu), "poll_cpu_us": dist_us(poll_cpu),
                    "sync_period_error_us": dist_us(jitter), "own_frames_received": own}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.fieldbus_bench", description=__doc__.splitlines()[0])
    p.add_argument("--interface", default="udp_multicast", choices=["udp_multicast", "remote"])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--role", default="measure", choices=["measure", "responder"])
    p.add_argument("--options", default="{}", help=argparse.SUPPRESS)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.role == "responder":
        responder(T.TransportSpec.from_options(json.loads(a.options)))
        return 0
    procs = []
    ns = None
    if a.interface == "udp_multicast":
        ns = f"spmbench-{os.getpid()}-{secrets.token_hex(2)}"
        opts = {"interface": "udp_multicast", "netns": ns}
    else:
        port = 20000 + secrets.randbelow(20000)
        opts = {"interface": "remote", "channel": f"ws://127.0.0.1:{port}/"}
    spec = T.TransportSpec.from_options(opts)
    try:
        if ns:
            T.create_namespace(ns)
        else:
            procs.append(subprocess.Popen(T.remote_server_argv(spec, sys.executable), stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, start_new_session=True))
            time.sleep(1.5)
        resp = subprocess.Popen([sys.executable, "-m", "experiments.fieldbus_bench", "--role", "responder",
                                 "--options", json.dumps(opts)], stdout=subprocess.PIPE, text=True,
                                start_new_session=True)
        procs.append(resp)
        if resp.stdout.readline().strip() != "ready":
            raise SystemExit("the responder did not start")
        bus = T.open_bus(spec)
        try:
            time.sleep(0.2)
            res = {"date": time.strftime("%Y-%m-%d"), "interface": a.interface, **measure(bus, a.seconds)}
            import can

            bus.send(can.Message(arbitration_id=STOP_ID, data=b"", is_extended_id=False))
        finally:
            bus.shutdown()
    finally:
        for pr in reversed(procs):
            T.stop_process_group(pr, 2.0)
        if ns:
            T.remove_namespace(ns)
    print(json.dumps(res, indent=None if a.json else 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
