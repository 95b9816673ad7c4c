"""A rogue peer for tests: floods a namespace's snapshot key with garbage, replays and foreign snapshots."""

import json
import sys
import time

import numpy as np
import zenoh

from protocol.codec import DecodeError, decode_snapshot, encode
from protocol.keys import Keys
from protocol.messages import DynamicsSnapshot
from protocol.zenoh_config import ZenohSettings, open_session


def main(endpoints, namespace, run_id, seconds, rate_hz):
    s = open_session(ZenohSettings(listen=(), connect=tuple(endpoints)))
    keys = Keys(namespace)
    pub = s.declare_publisher(keys.snapshot, congestion_control=zenoh.CongestionControl.BLOCK)
    other = s.declare_publisher(Keys(namespace + "x").snapshot, congestion_control=zenoh.CongestionControl.BLOCK)
    replay = s.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(1))
    rng = np.random.default_rng(7)
    snap = DynamicsSnapshot.empty()
    snap.M[:] = np.eye(6) * 30
    snap.fk_converged = True
    snap.server_id = "rogue"
    sent = {"garbage": 0, "replayed": 0, "foreign_run": 0, "foreign_namespace": 0}
    time.sleep(0.5)
    print(json.dumps({"peers": [str(z) for z in s.info.peers_zid()]}), file=sys.stderr, flush=True)
    end = time.monotonic() + seconds
    t_start = time.monotonic_ns()
    captured = None
    k = 0
    while time.monotonic() < end:
        smp = replay.try_recv()
        if smp is not None and captured is None:
            # a legitimate snapshot, replayed from now on (not one of our own: a session receives
            # its own publications too)
            try:
                if decode_snapshot(smp.payload.to_bytes()).server_id != "rogue":
                    captured = smp.payload.to_bytes()
            except DecodeError:
                pass
        kind = k % 4
        if kind == 0:
            pub.put(rng.bytes(int(rng.integers(1, 1500))))
            sent["garbage"] += 1
        elif kind == 1:
            if captured is not None:
                pub.put(captured)
                sent["replayed"] += 1
        elif kind == 2:
            snap.run_id = (run_id + 1) % 2 ** 64 or 1
            snap.seq = 2 ** 62 + k
            snap.compute_start_ns = snap.compute_end_ns = snap.publish_time_ns = time.monotonic_ns()
            pub.put(encode(snap))
            sent["foreign_run"] += 1
        else:
            snap.run_id = run_id
            snap.seq = 2 ** 62 + k
            snap.compute_start_ns = snap.compute_end_ns = snap.publish_time_ns = time.monotonic_ns()
            other.put(encode(snap))  # the right run, the wrong namespace: must never arrive
            sent["foreign_namespace"] += 1
        k += 1
        time.sleep(1.0 / rate_hz)
    sent["t_start_ns"], sent["t_end_ns"] = t_start, time.monotonic_ns()
    print(json.dumps(sent), flush=True)
    s.close()


if __name__ == "__main__":
    main(json.loads(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]))
