"""Real-time benchmarks behind ``spm bench``: zenoh one-way latency, codec cost, the servo loop's timing.

``zenoh_one_way``: a sink process subscribes on loopback and reports, for every snapshot, its
arrival time minus the publish time stamped in it (one host, one CLOCK_MONOTONIC);
``zenoh_auth_cost`` runs it with and without the run's authentication and access control,
alternated, and times session start-up for both. The loop
comparison runs a bare loop on the same absolute deadlines (sleep-then-spin clock, nothing
done per tick) before and after a real ``spm launch`` run, so the servo's wake-up latency can
be put beside the machine's own in one benchmark run.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np


def _pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


BENCH_NAMESPACE = "spm-bench"  # the benchmark's keys: the snapshot key of this namespace, as in a run


def sink_main(n: int, timeout_s: float, credentials: str | None = None) -> None:
    """The sink process: print its endpoint, receive ``n`` snapshots, print one-way latencies (us).

    ``credentials``: a credentials file (``protocol.credentials``); the sink then authenticates
    as the servo and applies the run's access control, exactly as the servo process does.
    """
    import zenoh

    from protocol.codec import decode_snapshot
    from protocol.keys import Keys
    from protocol.zenoh_config import listening_endpoints, open_session, secure_settings

    settings = secure_settings(credentials, role="servo" if credentials else None,
                               namespace=BENCH_NAMESPACE if credentials else None)
    with open_session(settings) as s, \
            s.declare_subscriber(Keys(BENCH_NAMESPACE).snapshot, zenoh.handlers.FifoChannel(4096)) as sub:
        print(json.dumps({"endpoints": listening_endpoints(s)}), flush=True)
        lat = []
        end = time.monotonic() + timeout_s
        while len(lat) < n and time.monotonic() < end:
            smp = sub.try_recv()
            if smp is None:
                continue  # spin: the arrival time is taken as soon as the sample is there
            now = time.monotonic_ns()
            lat.append((now - decode_snapshot(smp.payload.to_bytes()).publish_time_ns) / 1e3)
        print(json.dumps({"latency_us": lat}), flush=True)


def zenoh_one_way(n: int = 3000, rate_hz: float = 400.0, credentials: str | None = None,
                  opens: int = 0) -> dict:
    """One-way latency of a snapshot between two processes on loopback (us), and session start-up (ms).

    ``credentials``: both sides authenticate (the sink as the servo, the source as the dynamics
    server) under the run's access control, as a launch does; None: plain sessions. ``opens``:
    before the stream, the source opens (until linked to the sink: ``require_connect``) and
    closes that many sessions, each timed: ``open_ms``.
    """
    import zenoh

    from protocol.codec import encode
    from protocol.keys import Keys
    from protocol.messages import DynamicsSnapshot
    from protocol.zenoh_config import open_session, secure_settings

    argv = [sys.executable, "-m", "experiments.bench_rt", "sink", str(n)] + ([credentials] if credentials else [])
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    open_ms = []
    try:
        eps = json.loads(p.stdout.readline())["endpoints"]
        settings = secure_settings(credentials, role="dynamics" if credentials else None,
                                   namespace=BENCH_NAMESPACE if credentials else None, listen=(),
                                   connect=tuple(eps), require_connect=True, connect_timeout_ms=20_000)
        for _ in range(opens):
            t0 = time.perf_counter_ns()
            s = open_session(settings)
            open_ms.append((time.perf_counter_ns() - t0) / 1e6)
            s.close()
        with open_session(settings) as s, \
                s.declare_publisher(Keys(BENCH_NAMESPACE).snapshot, express=True, priority=zenoh.Priority.REAL_TIME,
                                    congestion_control=zenoh.CongestionControl.DROP) as pub:
            time.sleep(0.5)  # let the subscription propagate
            snap = DynamicsSnapshot.empty()
            snap.M[:] = np.eye(6)
            snap.fk_converged = True
            period = int(1e9 / rate_hz)
            t0 = time.monotonic_ns()
            for k in range(n + 50):
                while time.monotonic_ns() < t0 + k * period:
                    pass
                snap.seq = k
                now = time.monotonic_ns()
                snap.compute_start_ns = snap.compute_end_ns = snap.publish_time_ns = now
                pub.put(encode(snap))
            out = json.loads(p.stdout.readline())
    finally:
        p.wait(30)
    lat = np.array(out["latency_us"])[100:]  # the first ones wait for the subscription to settle
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "n": int(lat.size),
            "latency_us": lat, "open_ms": open_ms}


def zenoh_auth_cost(n: int = 3000, rounds: int = 6, opens: int = 3) -> dict:
    """What authentication and access control cost: plain and authenticated runs alternated, ``rounds`` each.

    Each round runs ``zenoh_one_way`` plain, then with the run's credentials (``n / rounds``
    snapshots each), so that a load on this shared machine weighs on both alike. Returns the
    ``spm bench`` keys: ``zenoh_one_way_us`` (authenticated, as a launch runs: p50/p99 over all
    rounds), ``zenoh_one_way_plain_us``, ``zenoh_auth_latency_ratio`` (the median over the
    rounds of p50 authenticated / p50 plain, each pair measured back to back),
    ``zenoh_auth_latency_ratios`` (each round's) and ``zenoh_session_open_ms`` (``auth`` and
    ``plain``: p50/p99/max of the time to open a session until it is linked to the sink).
    """
    import tempfile

    from protocol.credentials import create_credentials

    per = max(300, n // rounds)
    lat = {"plain": [], "auth": []}
    opened = {"plain": [], "auth": []}
    ratios = []
    with tempfile.TemporaryDirectory(prefix="spm-bench-") as d:
        creds = str(create_credentials(d))
        for _ in range(rounds):
            p50 = {}
            for kind, c in (("plain", None), ("auth", creds)):
                r = zenoh_one_way(per, credentials=c, opens=opens)
                lat[kind].append(r["latency_us"])
                opened[kind] += r["open_ms"]
                p50[kind] = r["p50"]
            ratios.append(p50["auth"] / p50["plain"])

    def summary(a):
        a = np.concatenate(a)
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}

    return {"zenoh_one_way_us": summary(lat["auth"]), "zenoh_one_way_plain_us": summary(lat["plain"]),
            "zenoh_auth_latency_ratio": float(np.median(ratios)), "zenoh_auth_latency_ratios": ratios,
            "zenoh_session_open_ms": {k: _pct(v) for k, v in opened.items()}}


def codec_us(n: int = 5000) -> float:
    """Median encode + decode of one snapshot (us)."""
    from protocol.codec import decode_snapshot, encode
    from protocol.messages import DynamicsSnapshot

    snap = DynamicsSnapshot.empty()
    snap.M[:] = np.eye(6) * 20
    snap.fk_converged = True
    for _ in range(200):
        decode_snapshot(encode(snap))
    t = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            decode_snapshot(encode(snap))
        t.append((time.perf_counter_ns() - t0) / n / 1e3)
    return float(np.median(t))


def codec_parts_us(n: int = 5000) -> dict:
    """The servo's own codec calls, each alone (us, median of 5 batches of ``n``).

    ``codec_decode_snapshot_us``: ``decode_snapshot_into`` of one snapshot into a preallocated
    one, as the servo's gate decodes every received snapshot (all checks: schema, fields,
    bounds, finiteness, ordered timestamps, SPD ``M``); ``codec_encode_state_us``: the servo's
    ``ServoStateEncoder`` of one servo state, as it publishes every tick.
    """
    from protocol.codec import ServoStateEncoder, decode_snapshot_into, encode
    from protocol.messages import DynamicsSnapshot, ServoState

    rng = np.random.default_rng(0)
    snap = DynamicsSnapshot.empty()
    a = rng.normal(size=(6, 6))
    snap.M[:] = a @ a.T + 6 * np.eye(6)
    for arr in (snap.pose, snap.twist, snap.V, snap.G, snap.J):
        arr[...] = rng.normal(size=arr.shape)
    snap.run_id, snap.seq, snap.state_seq, snap.fk_iterations, snap.fk_residual_m = 2**63 + 7, 4000, 9990, 2, 1e-12
    t = time.monotonic_ns()
    snap.state_sample_time_ns, snap.compute_start_ns, snap.compute_end_ns, snap.publish_time_ns = \
        t, t + 10_000, t + 2_000_000, t + 2_010_000
    snap.fk_converged, snap.server_id = True, "dynamics-server"
    data, out = encode(snap), DynamicsSnapshot.empty()
    state = ServoState.empty()
    state.run_id, state.seq, state.sample_time_ns, state.drive_state, state.drive_status = 2**63 + 7, 9999, t, 7, 0x1237
    state.legs_m[:] = rng.uniform(0.6, 0.9, 6)
    state.leg_rates_mps[:] = rng.normal(size=6) * 0.1
    enc = ServoStateEncoder()
    return {"codec_decode_snapshot_us": _median_us(lambda: decode_snapshot_into(data, out), n),
            "codec_encode_state_us": _median_us(lambda: enc(state), n)}


def _median_us(fn, n: int, warmup: int = 200, repeats: int = 5) -> float:
    """Median over ``repeats`` batches of the mean time of ``n`` calls of ``fn`` (us)."""
    for _ in range(warmup):
        fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        t.append((time.perf_counter_ns() - t0) / n / 1e3)
    return float(np.median(t))


def bare_loop(seconds: float, period_ns: int = 1_000_000) -> np.ndarray:
    """A loop that does nothing, on the servo's clock and deadlines; wake-up latencies (us)."""
    from servo_loop.clock import RealClock

    clock = RealClock()
    n = int(seconds * 1e9 / period_ns)
    late = np.empty(n)
    t0 = clock.now_ns() + period_ns
    k = i = 0
    while k < n:
        d = t0 + k * period_ns
        w = clock.sleep_until(d)
        lt = w - d
        late[i] = lt / 1e3
        i += 1
        k += 1 + (lt // period_ns if lt >= period_ns else 0)
    return late[:i]


def loop_comparison(seconds: float = 6.0, quick: bool = False) -> dict:
    """Bare loop, then a real ``spm launch`` run, then the bare loop again: wake-up p99s side by side."""
    import tempfile
    from pathlib import Path

    from servo_loop.record import load_record

    from .launch import LaunchOptions, launch

    half = max(1.0, seconds / 2)
    bare1 = bare_loop(half)
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        summary = launch(LaunchOptions(duration_s=seconds, out_dir=str(run), plots=False), log=lambda s: None)
        cols = load_record(run)
    bare2 = bare_loop(half)
    bare = np.concatenate([bare1, bare2])
    servo_wake = cols["wake_late_us"]
    tick = cols["compute_us"]
    cpu = cols["tick_cpu_us"]
    cpu_stage = {"read_and_poll": cols["read_cpu_us"], "update": cols["update_cpu_us"],
                 "write_and_publish": cpu - cols["read_cpu_us"] - cols["update_cpu_us"]}
    return {
        # the real servo's tick (read -> publish, a spm launch run): wall time, and the servo thread's CPU
        # time of the same ticks (time.thread_time_ns), which the machine's preemption does not inflate
        "servo_tick_us": {"p50": float(np.percentile(tick, 50)), "p99": float(np.percentile(tick, 99))},
        "servo_tick_cpu_us": _pct(cpu),
        "servo_stage_us": {k: float(np.nanpercentile(cols[f"{k}_us"], 50))
                           for k in ("read", "poll", "update", "write", "publish")},
        "servo_stage_cpu_us": {k: float(np.nanpercentile(v, 50)) for k, v in cpu_stage.items()},
        # the simulated drive integrates its plant in the wait before each tick (Drive.prepare): its
        # cost, outside servo_tick_us (read -> publish), shown here so that none of the loop's work is hidden
        "drive_prepare_us": _pct(cols["prepare_us"]),
        "servo_wake_p99_us": float(np.percentile(servo_wake, 99)),
        "bare_wake_p99_us": float(np.percentile(bare, 99)),
        "servo_over_bare_wake_p99": float(np.percentile(servo_wake, 99) / max(np.percentile(bare, 99), 1e-9)),
        "servo_wake_latency_us": _pct(servo_wake),
        "bare_wake_latency_us": _pct(bare),
        "servo_deadline_misses": summary["loop"]["deadline_misses"],
        "bare_deadline_misses": int(np.sum(np.floor(bare / 1000.0))),
        # the machine's own noise in each window: wake-ups more than 5 ms late per second, and the
        # share of ticks woken more than 100 us late (the p99 sits on this knee)
        "servo_stalls_per_s": float(np.sum(servo_wake > 5000) / seconds),
        "bare_stalls_per_s": float(np.sum(bare > 5000) / (2 * half)),
        "servo_late_100us_frac": float(np.mean(servo_wake > 100)),
        "bare_late_100us_frac": float(np.mean(bare > 100)),
        "loop_seconds": seconds,
        "servo_staleness_ms_p50": summary["staleness_ms"]["p50"],
    }


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "sink":
        sink_main(int(sys.argv[2]), 60.0, sys.argv[3] if len(sys.argv) > 3 else None)
