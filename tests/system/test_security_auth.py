"""Optional authentication for multi-host use (issue: security), with the real processes.

One JSON file (``--auth-file`` / ``ServoProcessConfig.auth_file``) configures zenoh
user/password authentication (a dictionary file lists the legitimate users) and/or mutual
TLS. For each kind, a dynamics server and a servo (autostart) run with it and the run works;
meanwhile intruder sessions with wrong credentials (wrong password, unknown user, none; for
TLS: a certificate of another CA, no client certificate, plain TCP) connect to both
processes' endpoints and publish well-formed snapshots for the servo's namespace and run id
(seqs ``INTRUDER_OFFSET`` above the first legitimate one: the server never gets there in a
short run, and the servo's gate would take them) and well-formed servo states for the server
(seqs far above the servo's, which the server would echo as ``state_seq``). None of them ever
gets a peer, and the servo's record holds no snapshot seq and no state seq of theirs.

The check is shown to be able to fail: an "insider" with valid credentials, linked the same
way, injects (every 50 ms) a copy of the server's newest snapshot with a seq a little ahead and
a marked ``state_seq``, and those do appear in the servo's record. What the servo used is the
server's own snapshots and the insider's, nothing else.

The launcher is run with the same files too: its own control session needs the credentials.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import secrets
import signal
import shutil
import time

import numpy as np
import pytest

from protocol.codec import decode_snapshot, encode
from protocol.gate import REJECTION_REASONS, SnapshotGate
from protocol.keys import Keys
from protocol.zenoh_config import (TlsSettings, UserPassword, ZenohSettings, build_config, effective_config,
                                   listening_endpoints,
                                   open_session, parse_endpoint, policy_violations, secure_settings,
                                   security_from_file, with_security)
from servo_loop.record import load_record
from spm_model import OptionError
from tests.support.processes import retry_spoiled_in
from tests.support.security import (PY, Procs, Publisher, env_with, forged_snapshot, forged_state, make_pki,
                              read_config_log, server_argv, servo_argv, write_auth_file,
                              write_servo_config)

pytestmark = pytest.mark.slow

RUN_S = 5.0
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="needs the openssl CLI to generate test certificates (the cryptography "
                                          "package is not installed either)")

USERS = {"dynamics": "dyn-k7Qp2", "servo": "servo-x9Lm4", "insider": "in-z3Rt8"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl CLI to generate test certificates")
    d = tmp_path_factory.mktemp("pki")
    return {"good": make_pki(d / "good"), "other": make_pki(d / "other", "other-ca")}


# --------------------------------------------------------------------------------------------- the settings


def test_secure_settings_from_one_file(tmp_path):
    f = write_auth_file(tmp_path, user="servo", password=USERS["servo"], users=USERS)
    auth, tls = security_from_file(f)
    assert auth.user == "servo" and auth.dictionary_file and tls is None
    s = secure_settings(f, connect=("tcp/127.0.0.1:7447",))
    assert s.auth == auth and s.listen == ("tcp/127.0.0.1:0",) and s.connect == ("tcp/127.0.0.1:7447",)
    assert secure_settings(None) == ZenohSettings()
    assert with_security(ZenohSettings(auth=auth), None).auth == auth  # no file: left as it was
    # usrpwd without a dictionary on a listening session would refuse every peer: an error up front
    no_dict = tmp_path / "nodict.json"
    no_dict.write_text(json.dumps({"usrpwd": {"user": "servo", "password": "pw"}}))
    with pytest.raises(OptionError):
        secure_settings(no_dict)
    assert secure_settings(no_dict, listen=()).auth.dictionary_file is None  # a pure client may do without
    for bad in ('{"usrpwd": {"user": "u"}}', '{"tls": {}}', '{"other": 1}', "[]", "not json"):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(OptionError):
            secure_settings(tmp_path / "bad.json")


@needs_openssl
def test_tls_turns_every_tcp_endpoint_into_tls(tmp_path, pki):
    f = write_auth_file(tmp_path, user="servo", password="x", tls=pki["good"])
    s = secure_settings(f, connect=("tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"))
    assert s.listen == ("tls/127.0.0.1:0",) and s.connect == ("tls/127.0.0.1:7447", "tls/127.0.0.1:7448")
    assert s.auth is None and s.tls == pki["good"]
    assert effective_config(build_config(secure_settings(f)))["transport/link/protocols"] == ["tls", "quic"]
    assert with_security(ZenohSettings(listen=(), connect=("tcp/127.0.0.1:7447",)), f).connect == \
        ("tls/127.0.0.1:7447",)


# --------------------------------------------------------------------------------------------- real processes


#: Offsets above the first legitimate seq and state seq the insider sees: neither the server nor the
#: servo gets there in a short run (one seq per cycle), whatever their seqs start from. Intruders'
#: snapshot seqs and servo-state seqs start INTRUDER_OFFSET above (the server would echo a state's seq
#: as its snapshot's state_seq); the insider marks its injections' state_seq INSIDER_OFFSET above.
INTRUDER_OFFSET = 10**12
INSIDER_OFFSET = 3 * 10**12
PERIOD_S = 0.02  # each intruder publishes a snapshot and a servo state this often (light on a 2-core machine)
INJECT_EVERY_S = 0.05  # the insider injects one snapshot this often
SEQ_LEAD = 5  # its seq's lead over the server's newest (so the gate takes it; the server's next few are replays)


def _open_all(settings: list) -> list:
    """Open the sessions at once (an intruder's open waits out its connect timeout); all or none."""
    opened, failed = [], None
    with concurrent.futures.ThreadPoolExecutor(len(settings)) as pool:
        futures = [pool.submit(open_session, s) for s in settings]
        for f in futures:
            try:
                opened.append(f.result())
            except Exception as e:  # noqa: BLE001 - close the others, then raise
                failed = e
    if failed is not None:
        for s in opened:
            s.close()
        raise failed
    return opened


def _run_attacked(tmp, auth_file, intruder_settings: dict, insider_settings) -> dict:
    """Server + servo with ``auth_file``; intruders and an insider against both. Returns the evidence."""
    import zenoh

    ns = f"spmsec/auth{secrets.token_hex(6)}"
    keys = Keys(ns)
    log = tmp / "zenoh_sessions.jsonl"
    env = env_with(**{"SPM_ZENOH_CONFIG_LOG": log})
    opened: list = []
    pubs: list[tuple[str, Publisher]] = []
    ev = {"peers_seen": {name: set() for name in intruder_settings}, "insider_injected": 0, "insider_peers": 0}
    forged_snapshot(1, 1, "warm-up")  # the model and the codec built before the run's clock runs
    SnapshotGate(1)
    procs = Procs(tmp)
    try:
        server = procs.start(server_argv(ns, tmp / "server", auth_file=auth_file), "dynamics_server", env)
        s_eps = server.wait_event("ready", 120)["endpoints"]
        run_dir = write_servo_config(tmp / "servo", ns, s_eps, duration_s=RUN_S, auth_file=auth_file)
        servo = procs.start(servo_argv(run_dir), "servo", env)
        ready = servo.wait_event("ready", 120)  # it starts running as soon as it sees the server
        t_ready = time.monotonic()
        run_id, v_eps = ready["run_id"], ready["endpoints"]
        ev["pids"] = {server.pid, servo.pid}
        both = tuple(s_eps + v_eps)
        # the insider fully linked to both before going on, however loaded the machine
        opened = _open_all([make(both) for make in intruder_settings.values()]
                           + [dataclasses.replace(insider_settings(both), require_connect=True,
                                                  connect_timeout_ms=20_000)])
        intruders, insider = opened[:-1], opened[-1]
        latest = insider.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(1))
        # the first legitimate snapshot fixes the seq ranges (the server's seqs need not start at 0)
        smp = latest.try_recv()
        while smp is None:
            assert time.monotonic() - t_ready < 30, "the insider received no snapshot from the server"
            time.sleep(0.005)
            smp = latest.try_recv()
        first = decode_snapshot(smp.payload.to_bytes())
        ev["first_seq"], ev["first_state_seq"] = first.seq, first.state_seq
        snap_seq0, state_seq0 = first.seq + INTRUDER_OFFSET, first.state_seq + INTRUDER_OFFSET
        # the forgeries are well formed: the servo's gate would take them if they ever arrived
        assert SnapshotGate(run_id).offer(forged_snapshot(run_id, snap_seq0, "x"), time.monotonic_ns())
        for i, (name, bad) in enumerate(zip(intruder_settings, intruders)):
            b = 10**9 * i
            pubs.append((f"{name} snapshots", Publisher(
                bad, keys.snapshot, lambda k, b=snap_seq0 + b, n=name: forged_snapshot(run_id, b + k, n), PERIOD_S)))
            pubs.append((f"{name} states", Publisher(
                bad, keys.servo_state, lambda k, b=state_seq0 + b: forged_state(run_id, b + k), PERIOD_S)))
        # the insider: every INJECT_EVERY_S the server's newest snapshot again, seq + SEQ_LEAD, state_seq marked
        last = [0.0]

        def inject(k):
            smp = latest.try_recv()
            if smp is None or time.monotonic() - last[0] < INJECT_EVERY_S:
                return None
            snap = decode_snapshot(smp.payload.to_bytes())
            if snap.state_seq - first.state_seq >= INTRUDER_OFFSET:  # its own (a session hears its own puts)
                return None
            snap.seq += SEQ_LEAD
            snap.state_seq += INSIDER_OFFSET
            snap.server_id = "insider"
            last[0] = time.monotonic()
            ev["insider_injected"] += 1
            return encode(snap)

        pubs.append(("insider", Publisher(insider, keys.snapshot, inject, period_s=0.004)))
        for _, p in pubs:
            p.start()
        while servo.p.poll() is None and time.monotonic() - t_ready < RUN_S + 60:
            for name, bad in zip(intruder_settings, intruders):
                ev["peers_seen"][name] |= {str(z) for z in bad.info.peers_zid()}
                assert list(bad.info.links()) == [], name
            ev["insider_peers"] = max(ev["insider_peers"], len(insider.info.peers_zid()))
            time.sleep(0.05)
        for _, p in pubs:
            p.stop()
        ev["intruders_sent"] = {label: p.sent for label, p in pubs if label != "insider"}
        ev["rc_servo"] = servo.wait(60)
        ev["done"] = servo.wait_event("done", 5)
        ev["rc_server"] = server.stop(15)
        ev["servo_stderr"], ev["server_stderr"] = servo.stderr(), server.stderr()
    finally:
        try:
            for _, p in pubs:
                p.stop()
            for s in opened:
                try:
                    s.close()
                except Exception:  # noqa: BLE001 - the processes must still be stopped
                    pass
        finally:
            procs.close()
    ev["servo"] = json.loads((tmp / "servo" / "servo.json").read_text())
    ev["server"] = json.loads((tmp / "server" / "dynamics_server.json").read_text())
    ev["record"] = load_record(tmp / "servo")
    ev["sessions"] = read_config_log(log)
    return ev


def _run_attacked_unspoiled(tmp, auth_file, intruder_settings: dict, insider_settings) -> dict:
    """``_run_attacked``, repeated (each time in a fresh directory) while this VM's stalls spoil the run."""
    def once(d):
        ev = _run_attacked(d, auth_file, intruder_settings, insider_settings)
        return ev, ev["servo"]

    return retry_spoiled_in(tmp, once)


def _check(ev, expect_auth: str):
    assert ev["rc_servo"] == 0, ev["servo_stderr"]
    assert ev["rc_server"] == 0, ev["server_stderr"]
    assert ev["done"]["ran"] is True
    # the intruders never had a peer, although they published all along
    assert all(seen == set() for seen in ev["peers_seen"].values()), ev["peers_seen"]
    servo, server, cols = ev["servo"], ev["server"], ev["record"]
    # ... during the run (~200 each; a run its own supervisor cut short says so here)
    assert all(n >= 20 for n in ev["intruders_sent"].values()), (ev["intruders_sent"], servo.get("supervisor"))
    new = cols["snap_new"] > 0
    used = cols["snap_seq"][new].astype(np.int64) - ev["first_seq"]  # exact: float64 holds ints < 2**53
    state_seqs = cols["snap_state_seq"][new].astype(np.int64) - ev["first_state_seq"]
    assert used.size == servo["snapshots_used"] > 0 and servo["link"]["accepted"] >= used.size
    # no snapshot of an intruder, and no snapshot the server computed from an intruder's servo state
    assert used.max() < INTRUDER_OFFSET, "an intruder's snapshot was used"
    assert not np.any((state_seqs >= INTRUDER_OFFSET) & (state_seqs < INSIDER_OFFSET)), \
        "the server served an intruder's servo state"
    assert server["states_seen"] > 0 and server["decode_errors"] == 0
    # what the servo used is the server's own snapshots (its seq range) and the insider's marked ones
    insider = state_seqs >= INSIDER_OFFSET
    assert (~insider).sum() > 0 and np.all(np.diff(used) > 0)
    assert used.min() >= -1000 and used.max() < server["published"] + server["publish_errors"] + SEQ_LEAD
    assert (~insider).sum() <= server["published"]
    # the control: a peer with valid credentials, linked the same way, does get its snapshots used
    assert ev["insider_peers"] == 2 and ev["insider_injected"] > 0, (ev["insider_peers"], ev["insider_injected"],
                                                                      servo["ticks"], servo.get("supervisor"))
    assert insider.sum() > 0, "no injection of the insider was used: the test could not have seen one"
    # nothing else was offered: no rejection but the server's snapshots the injections overtook
    assert {k: servo["link"].get(k) for k in REJECTION_REASONS if k != "replayed" and servo["link"].get(k)} == {}, \
        servo["link"]
    # the sessions of both processes were opened with the authentication, loopback only
    assert len(ev["sessions"]) == 2 and {e["pid"] for e in ev["sessions"]} == ev["pids"]
    for e in ev["sessions"]:
        assert policy_violations(e) == [] and e["scouting/multicast/enabled"] is False
        if expect_auth == "usrpwd":
            assert e["transport/auth/usrpwd/user"] == "spm" and e["transport/auth/usrpwd/password"] == "<hidden>"
            assert e["transport/auth/usrpwd/dictionary_file"]
        else:
            assert e["transport/link/protocols"] == ["tls", "quic"] and e["transport/link/tls/enable_mtls"] is True
            assert all(parse_endpoint(x)[0] == "tls" for x in e["locators"] + e["connect/endpoints"])


def test_usrpwd_run_works_and_wrong_credentials_cannot_connect_or_inject(tmp_path):
    users = {"spm": "spm-" + secrets.token_hex(8), "insider": "in-" + secrets.token_hex(8)}
    auth = write_auth_file(tmp_path / "sec", user="spm", password=users["spm"], users=users)

    def intruder(auth_):
        return lambda eps: ZenohSettings(listen=(), connect=eps, auth=auth_, connect_timeout_ms=300)

    intruders = {"wrong-password": intruder(UserPassword("spm", "not-" + users["spm"])),
                 "unknown-user": intruder(UserPassword("mallory", users["spm"])),
                 "no-credentials": intruder(None)}
    ev = _run_attacked_unspoiled(tmp_path, auth, intruders, intruder(UserPassword("insider", users["insider"])))
    _check(ev, "usrpwd")


@needs_openssl
def test_tls_run_works_and_wrong_certificates_cannot_connect_or_inject(tmp_path, pki):
    auth = write_auth_file(tmp_path / "sec", user="unused", password="unused", tls=pki["good"])
    good = pki["good"]

    def tls_intruder(tls):
        return lambda eps: ZenohSettings(listen=(), connect=eps, tls=tls, connect_timeout_ms=500)

    def plain_tcp(eps):
        return ZenohSettings(listen=(), connect=tuple("tcp/" + e[4:] for e in eps), connect_timeout_ms=500)

    intruders = {"other-ca": tls_intruder(pki["other"]),
                 "no-client-certificate": tls_intruder(TlsSettings(good.root_ca_certificate, mutual=False)),
                 "plain-tcp": plain_tcp}
    ev = _run_attacked_unspoiled(tmp_path, auth, intruders, tls_intruder(good))
    _check(ev, "tls")


# --------------------------------------------------------------------------------------------- the launcher


def _launch(tmp, auth_file):
    log = tmp / "zenoh_sessions.jsonl"
    procs = Procs(tmp)
    try:
        p = procs.start([PY, "-m", "spm_cli.main", "launch", "--duration", "1", "--no-plots", "--json", "--out",
                         str(tmp / "run"), "--auth-file", str(auth_file)], "launch",
                        env_with(**{"SPM_ZENOH_CONFIG_LOG": log}), death_signal=signal.SIGTERM)
        rc = p.wait(180)
        assert rc == 0, p.stderr()
        summary = p.lines[-1]
    finally:
        procs.close()
    return summary, read_config_log(log)


@pytest.mark.parametrize("kind", ["usrpwd", "tls"])
def test_launch_with_an_auth_file(tmp_path, kind, request):
    """``spm launch --auth-file``: server, servo and the launcher's own control session all authenticate."""
    if kind == "usrpwd":
        users = {"spm": "pw-" + secrets.token_hex(8)}
        auth = write_auth_file(tmp_path / "sec", user="spm", password=users["spm"], users=users)
    else:
        pki = request.getfixturevalue("pki")
        auth = write_auth_file(tmp_path / "sec", user="unused", password="unused", tls=pki["good"])
    s, sessions = _launch(tmp_path, auth)
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0} and s["left_running"] == []
    assert s["snapshots"]["used"] > 0 and s["snapshots"]["rejected"] == {}
    assert len(sessions) == 3  # server, servo, launcher
    for e in sessions:
        assert policy_violations(e) == []
        if kind == "usrpwd":
            assert e["transport/auth/usrpwd/user"] == "spm"
        else:
            assert all(parse_endpoint(x)[0] == "tls" for x in e.get("locators", []) + e["connect/endpoints"])


def test_a_session_without_credentials_cannot_reach_an_authenticated_process(tmp_path):
    """The counterpart of the launcher test: a server with usrpwd is unreachable for a plain session.

    An authenticated peer can read the server's admin space (its locators, links and metrics:
    the documented limit), but no password is in it."""
    users = {"spm": "pw-" + secrets.token_hex(8)}
    auth = write_auth_file(tmp_path / "sec", user="spm", password=users["spm"], users=users)
    procs = Procs(tmp_path)
    try:
        server = procs.start(server_argv("spmsec/plain" + secrets.token_hex(4), tmp_path / "server", auth_file=auth),
                             "dynamics_server", env_with())
        eps = tuple(server.wait_event("ready", 120)["endpoints"])
        plain = open_session(ZenohSettings(listen=(), connect=eps, connect_timeout_ms=500))
        good = open_session(secure_settings(auth, listen=(), connect=eps))
        try:
            deadline = time.monotonic() + 3.0
            while not good.info.peers_zid() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert len(good.info.peers_zid()) == 1
            assert plain.info.peers_zid() == []
            assert listening_endpoints(good) == []  # a pure client of the server
            zid = str(good.info.peers_zid()[0])
            admin = [r.ok.payload.to_bytes() for r in good.get(f"@/{zid}/**", timeout=3.0) if r.ok is not None]
            assert admin and any(eps[0].encode() in a for a in admin)  # readable: the locators
            assert not any(users["spm"].encode() in a for a in admin)
            assert [r for r in plain.get(f"@/{zid}/**", timeout=0.5) if r.ok is not None] == []
        finally:
            plain.close()
            good.close()
        assert server.stop(15) == 0
    finally:
        procs.close()
