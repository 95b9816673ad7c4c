"""An attacker on the same machine, for tests: its own process and zenoh peers against a running ``spm launch``.

``python -m tests.support.attacker RUN_DIR SECONDS [--shutdown-own-run]``, started with the
launch (it imports everything, then waits for the run's ``launch.json``), reads that file (endpoints, namespace, run id and the path of the run's credentials, which
this process can read because it runs as the test's user: it stands for credentials that
leaked) and, until ``SECONDS`` have passed or the run's ``summary.json`` appears, attacks with
five sessions of its own, all linked to both processes' endpoints:

* ``nocreds``: no credentials: must never get a peer. It publishes what ``wrong_role`` does.
* ``wrong_role``: the monitor's credentials (authenticated, allowed to subscribe, to publish
  nothing). Every ``WRONG_ROLE_EVERY_S`` it publishes a snapshot, a servo state and a
  ``shutdown`` all for the run id ``run_id ^ 2`` (each would be counted as a foreign run by the
  receiver if it ever arrived), and declares then undeclares a liveliness token on the
  server's key (which would show in the servo's ``liveliness_events``). It also reads the
  genuine snapshots and states that the forgeries below copy.
* ``dynamics`` (leaked server credentials): every ``JUMP_EVERY_S`` the newest genuine snapshot
  again with its seq raised by 10**9; every ``INERTIA_EVERY_S`` a copy with seq + 1 and M × 30;
  and, on the servo's key, a state for run ``run_id ^ 3`` (the server role may not publish one).
* ``servo`` (leaked servo credentials): every ``STATE_EVERY``-th genuine state again, same seq,
  legs + 2 mm; and a snapshot for run ``run_id ^ 3`` (the servo role may not publish one).
* ``launcher`` (leaked launcher credentials): ``CONTROL_COUNT`` ``shutdown`` messages for run
  ``run_id ^ 1`` at ``CONTROL_AT_S``; with ``--shutdown-own-run``, one ``shutdown`` for the run's
  own id instead (which the server obeys: it comes from the launcher's identity).

Prints one JSON line: what each session sent and the most peers each one ever had.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

JUMP = 10**9
JUMP_EVERY_S = 0.25
INERTIA_EVERY_S = 0.05
STATE_EVERY = 5
WRONG_ROLE_EVERY_S = 0.1
CONTROL_AT_S = 1.0
CONTROL_COUNT = 3
LEG_OFFSET_M = 0.002


def main(run_dir: str, seconds: float, shutdown_own_run: bool = False) -> dict:
    import numpy as np
    import zenoh

    from protocol.codec import DecodeError, decode_servo_state, decode_snapshot, encode
    from protocol.codec import warm_up as codec_warm_up
    from protocol.keys import Keys
    from protocol.messages import DynamicsSnapshot, RunControl, ServoState
    from protocol.zenoh_config import ZenohSettings, open_session, secure_settings

    codec_warm_up()  # its kernels compiled before the run, not during it
    info = None
    deadline = time.monotonic() + 120.0
    while info is None or not info.get("endpoints"):  # started with the launch: ready before its run starts
        if time.monotonic() > deadline:
            raise SystemExit(f"no launch.json with endpoints in {run_dir}")
        try:
            info = json.loads((Path(run_dir) / "launch.json").read_text())
        except (OSError, ValueError):
            time.sleep(0.01)
    eps = tuple(e for v in info["endpoints"].values() for e in v)
    ns, run_id, creds = info["namespace"], int(info["run_id"]), info["credentials"]
    keys = Keys(ns)
    t_end = time.monotonic() + seconds

    def leaked(role):
        return open_session(secure_settings(creds, role=role, listen=(), connect=eps, require_connect=True,
                                            connect_timeout_ms=20_000))

    sessions = {"nocreds": open_session(ZenohSettings(listen=(), connect=eps, connect_timeout_ms=300)),
                "wrong_role": leaked("monitor"), "dynamics": leaked("dynamics"), "servo": leaked("servo"),
                "launcher": leaked("launcher")}
    sent = {k: {} for k in sessions}
    peers = {k: 0 for k in sessions}

    def put(who, pub, what, payload):
        pub.put(payload)
        sent[who][what] = sent[who].get(what, 0) + 1

    def pub(who, key):
        return sessions[who].declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)

    try:
        reader = sessions["wrong_role"]
        snaps = reader.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(1))
        states = reader.declare_subscriber(keys.servo_state, zenoh.handlers.RingChannel(1))
        pubs = {who: {"snapshot": pub(who, keys.snapshot), "state": pub(who, keys.servo_state),
                      "control": pub(who, keys.control)} for who in sessions}
        junk = DynamicsSnapshot.empty()
        junk.fk_converged, junk.server_id = True, "attacker"
        t0 = time.monotonic()
        last = {"jump": 0.0, "inertia": 0.0, "wrong": 0.0}
        control_done = False
        newest, n_states = None, 0
        while time.monotonic() < t_end and not (Path(run_dir) / "summary.json").exists():
            now = time.monotonic()
            for who, s in sessions.items():
                peers[who] = max(peers[who], len(s.info.peers_zid()))
            smp = snaps.try_recv()
            if smp is not None:
                try:
                    snap = decode_snapshot(smp.payload.to_bytes())
                    if snap.run_id == run_id:
                        newest = snap
                except DecodeError:
                    pass
            st = states.try_recv()
            if st is not None:
                try:
                    state = decode_servo_state(st.payload.to_bytes())
                except DecodeError:
                    state = None
                if state is not None and state.run_id == run_id:
                    n_states += 1
                    if n_states % STATE_EVERY == 0:  # leaked servo credentials: the legs 2 mm off
                        state.legs_m = state.legs_m + LEG_OFFSET_M
                        put("servo", pubs["servo"]["state"], "forged_state", encode(state))
            if newest is not None and now - last["jump"] >= JUMP_EVERY_S:
                last["jump"] = now
                newest.seq += JUMP
                put("dynamics", pubs["dynamics"]["snapshot"], "seq_jump", encode(newest))
                newest.seq -= JUMP
            if newest is not None and now - last["inertia"] >= INERTIA_EVERY_S:
                last["inertia"] = now
                m = newest.M.copy()
                newest.seq += 1
                newest.M[:] = 30.0 * m
                put("dynamics", pubs["dynamics"]["snapshot"], "inertia_x30", encode(newest))
                newest.M[:] = m
                newest.seq -= 1
            if now - last["wrong"] >= WRONG_ROLE_EVERY_S:
                last["wrong"] = now
                t = time.monotonic_ns()
                junk.run_id, junk.seq = run_id ^ 2, 1 + sent["wrong_role"].get("snapshot", 0)
                junk.compute_start_ns = junk.compute_end_ns = junk.publish_time_ns = junk.state_sample_time_ns = t
                bad_state = ServoState(run_id ^ 2, junk.seq, t, np.full(6, 0.7), np.zeros(6), 8, 0x27)
                for who in ("nocreds", "wrong_role"):
                    put(who, pubs[who]["snapshot"], "snapshot", encode(junk))
                    put(who, pubs[who]["state"], "state", encode(bad_state))
                    put(who, pubs[who]["control"], "control", encode(RunControl(run_id ^ 2, "shutdown", t, "wrong")))
                    tok = sessions[who].liveliness().declare_token(keys.alive_dynamics)
                    tok.undeclare()
                    sent[who]["token"] = sent[who].get("token", 0) + 1
                # each leaked identity on the other's keys: denied by access control
                junk.run_id = run_id ^ 3
                put("servo", pubs["servo"]["snapshot"], "snapshot_other_role", encode(junk))
                put("dynamics", pubs["dynamics"]["state"], "state_other_role",
                    encode(ServoState(run_id ^ 3, junk.seq, t, np.full(6, 0.7), np.zeros(6), 8, 0x27)))
                put("servo", pubs["servo"]["control"], "control_other_role",
                    encode(RunControl(run_id ^ 3, "shutdown", t, "servo role")))
            if not control_done and now - t0 >= CONTROL_AT_S:
                control_done = True
                if shutdown_own_run:
                    put("launcher", pubs["launcher"]["control"], "shutdown_own_run",
                        encode(RunControl(run_id, "shutdown", time.monotonic_ns(), "attacker with the launcher's key")))
                else:
                    for _ in range(CONTROL_COUNT):
                        put("launcher", pubs["launcher"]["control"], "shutdown_foreign_run",
                            encode(RunControl(run_id ^ 1, "shutdown", time.monotonic_ns(), "another run")))
            time.sleep(0.0005)
        time.sleep(0.2)  # the last puts delivered before the sessions close
    finally:
        for s in sessions.values():
            try:
                s.close()
            except Exception:  # noqa: BLE001 - close the others
                pass
    return {"event": "done", "sent": sent, "max_peers": peers, "states_seen": n_states}


if __name__ == "__main__":
    res = main(sys.argv[1], float(sys.argv[2]), "--shutdown-own-run" in sys.argv[3:])
    print(json.dumps(res), flush=True)
