"""Authenticated sessions by default (issue 12 §1), with the real processes.

One credentials file per run (``protocol.credentials``: a password for each role, the zenoh
user/password dictionary, optionally TLS; ``--auth-file`` / ``ServoProcessConfig.auth_file``)
is given to every process; ``spm launch`` makes a fresh one for each run. For user/password
and for TLS, a dynamics server and a servo started by hand run with it and the run works;
meanwhile intruder sessions with wrong credentials (wrong password, unknown user, none; for
TLS: a certificate of another CA, no client certificate, plain TCP) connect to both
processes' endpoints and publish well-formed snapshots for the servo's namespace and run id
(seqs ``INTRUDER_OFFSET`` above the first legitimate one) and well-formed servo states for
the server (seqs far above the servo's, which the server would echo as ``state_seq``). None of
them ever gets a peer, and the servo's record holds no snapshot seq and no state seq of theirs.

The check is shown to be able to fail: an "insider" with the run's dynamics credentials (a
leaked file), linked the same way, injects (every 50 ms) a copy of the server's newest snapshot
with a seq a little ahead, marked by its compute time, and those are used by the servo (they
are the server's own physics, so the plausibility gate takes them too; ``test_attacks`` has
the forgeries it does not). What the servo used is the server's own snapshots and the
insider's, nothing else.

The launcher is run with such files too (and with its own per-run ones, the default): its
control session authenticates as well.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import secrets
import signal
import shutil
import stat
import time

import numpy as np
import pytest

from protocol.codec import decode_snapshot, encode
from protocol.credentials import ROLES, access_control, create_credentials, load_credentials, role_keys
from protocol.gate import REJECTION_REASONS, SnapshotGate
from protocol.keys import Keys
from protocol.zenoh_config import (TlsSettings, UserPassword, ZenohSettings, build_config, effective_config,
                                   listening_endpoints, open_session, parse_endpoint, policy_violations,
                                   secure_settings, security_from_file)
from servo_loop.record import load_record
from spm_model import OptionError
from tests.support.processes import retry_spoiled_in
from tests.support.security import (PY, Procs, Publisher, env_with, forged_snapshot, forged_state, make_credentials,
                                    make_pki, read_config_log, role_settings, server_argv, servo_argv,
                                    write_servo_config)

pytestmark = pytest.mark.slow

RUN_S = 5.0
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="needs the openssl CLI to generate test certificates (the cryptography "
                                          "package is not installed either)")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl CLI to generate test certificates")
    d = tmp_path_factory.mktemp("pki")
    return {"good": make_pki(d / "good"), "other": make_pki(d / "other", "other-ca")}


# --------------------------------------------------------------------------------------------- the settings


def test_credentials_are_fresh_private_and_checked(tmp_path):
    a, b = create_credentials(tmp_path / "a"), create_credentials(tmp_path / "b")
    ca, cb = load_credentials(a), load_credentials(b)
    assert sorted(ca.users) == sorted(ROLES) and len(set(ca.users.values())) == len(ROLES)
    assert not set(ca.users.values()) & set(cb.users.values())  # every run its own passwords
    assert stat.S_IMODE(os.stat(tmp_path / "a").st_mode) == 0o700
    for f in (a, ca.dictionary_file):
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600
    assert repr(ca).count(ca.users["servo"]) == 0  # no password in a log line
    with pytest.raises(OptionError, match="role"):
        ca.password("mallory")
    os.chmod(a, 0o644)  # readable by others: refused, naming the mode
    with pytest.raises(OptionError, match="0644"):
        load_credentials(a)
    os.chmod(a, 0o600)
    os.chmod(ca.dictionary_file, 0o640)
    with pytest.raises(OptionError, match="0640"):
        load_credentials(a)
    os.chmod(ca.dictionary_file, 0o600)
    doc = json.loads(a.read_text())
    for bad in ({**doc, "kind": "other"}, {**doc, "version": 2}, {**doc, "extra": 1},
                {**doc, "users": {k: v for k, v in doc["users"].items() if k != "monitor"}},
                {**doc, "users": {**doc["users"], "servo": "a:b"}}, {**doc, "dictionary_file": "missing.txt"},
                {**doc, "tls": "yes"}, [], "not json"):
        bad_path = tmp_path / "a" / "bad.json"
        fd = os.open(bad_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(bad if isinstance(bad, str) else json.dumps(bad))
        with pytest.raises(OptionError, match="--auth-file"):
            load_credentials(bad_path)
    with pytest.raises(OptionError, match="--auth-file"):
        load_credentials(tmp_path / "none.json")


def test_secure_settings_for_a_role(tmp_path):
    f = create_credentials(tmp_path)
    creds = load_credentials(f)
    auth, tls = security_from_file(f, "servo")
    assert auth == UserPassword("servo", creds.users["servo"], creds.dictionary_file) and tls is None
    s = secure_settings(f, role="dynamics", namespace="spm/x", connect=("tcp/127.0.0.1:7447",))
    assert s.auth.user == "dynamics" and s.listen == ("tcp/127.0.0.1:0",) and s.connect == ("tcp/127.0.0.1:7447",)
    assert s.access_control == access_control("spm/x")
    eff = effective_config(build_config(s))
    assert eff["access_control/enabled"] is True and eff["access_control/default_permission"] == "allow"
    assert eff["transport/auth/usrpwd/password"] == "<hidden>"
    assert secure_settings(None) == ZenohSettings()
    with pytest.raises(OptionError, match="role"):
        secure_settings(f)  # a credentials file without a role
    with pytest.raises(OptionError, match="access_control"):
        ZenohSettings(access_control=access_control("spm/x"))  # rules on users, without authentication
    # every role publishes on its own keys only; each is denied every other role's (and the monitor all)
    keys = role_keys("spm/x")
    rules = {r["id"]: r for r in access_control("spm/x")["rules"]}
    for role in ROLES:
        denied = set(rules[f"deny-{role}"]["key_exprs"])
        assert not denied & set(keys[role])
        assert all(k in denied for r, ks in keys.items() if r != role for k in ks) or denied == {"spm/x/**"}
    assert rules["deny-monitor"]["key_exprs"] == ["spm/x/**"]


@needs_openssl
def test_tls_turns_every_tcp_endpoint_into_tls(tmp_path, pki):
    f = make_credentials(tmp_path, tls=pki["good"])
    s = secure_settings(f, role="servo", connect=("tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"))
    assert s.listen == ("tls/127.0.0.1:0",) and s.connect == ("tls/127.0.0.1:7447", "tls/127.0.0.1:7448")
    assert s.auth.user == "servo" and s.tls == pki["good"]  # user/password over TLS
    assert effective_config(build_config(secure_settings(f, role="servo")))["transport/link/protocols"] == \
        ["tls", "quic"]


# --------------------------------------------------------------------------------------------- real processes


#: Offset above the first legitimate seq and state seq the insider sees: neither the server nor the
#: servo gets there in a short run (one seq per cycle), whatever their seqs start from. Intruders'
#: snapshot seqs and servo-state seqs start INTRUDER_OFFSET above (the server would echo a state's seq
#: as its snapshot's state_seq).
INTRUDER_OFFSET = 10**12
#: The insider marks its injections by their compute time (us; the record's ``snap_compute_us``): its
#: copies keep the server's state_seq, which the servo's gate checks against the states it sent.
INSIDER_COMPUTE_US = 4321.0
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
    """Server + servo started by hand with the credentials ``auth_file``; intruders and an insider against
    both. Returns the evidence."""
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
        ev["server_pid"], ev["servo_pid"] = server.pid, servo.pid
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
        # the insider: every INJECT_EVERY_S the server's newest snapshot again, seq + SEQ_LEAD, compute time marked
        last = [0.0]

        def inject(k):
            smp = latest.try_recv()
            if smp is None or time.monotonic() - last[0] < INJECT_EVERY_S:
                return None
            snap = decode_snapshot(smp.payload.to_bytes())
            if snap.server_id == "insider":  # its own (a session hears its own puts)
                return None
            snap.seq += SEQ_LEAD
            snap.compute_start_ns = snap.compute_end_ns - int(INSIDER_COMPUTE_US * 1000)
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
    assert not np.any(state_seqs >= INTRUDER_OFFSET), "the server served an intruder's servo state"
    assert server["states_seen"] > 0 and server["decode_errors"] == 0 and server["foreign_states"] == 0
    # what the servo used is the server's own snapshots (its seq range) and the insider's marked ones
    insider = np.abs(cols["snap_compute_us"][new] - INSIDER_COMPUTE_US) < 1e-3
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
    # the sessions of both processes were opened with the authentication (each its role), loopback only
    assert len(ev["sessions"]) == 2 and {e["pid"] for e in ev["sessions"]} == ev["pids"]
    role_of = {ev["server_pid"]: "dynamics", ev["servo_pid"]: "servo"}
    for e in ev["sessions"]:
        assert policy_violations(e) == [] and e["scouting/multicast/enabled"] is False
        assert e["transport/auth/usrpwd/user"] == role_of[e["pid"]] and e["transport/auth/usrpwd/password"] == \
            "<hidden>" and e["transport/auth/usrpwd/dictionary_file"]
        assert e["access_control/enabled"] is True
        if expect_auth == "tls":
            assert e["transport/link/protocols"] == ["tls", "quic"] and e["transport/link/tls/enable_mtls"] is True
            assert all(parse_endpoint(x)[0] == "tls" for x in e["locators"] + e["connect/endpoints"])


def test_usrpwd_run_works_and_wrong_credentials_cannot_connect_or_inject(tmp_path):
    auth = make_credentials(tmp_path / "sec")
    users = load_credentials(auth).users

    def intruder(auth_):
        return lambda eps: ZenohSettings(listen=(), connect=eps, auth=auth_, connect_timeout_ms=300)

    intruders = {"wrong-password": intruder(UserPassword("servo", "not-" + users["servo"])),
                 "unknown-user": intruder(UserPassword("mallory", users["servo"])),
                 "no-credentials": intruder(None)}
    ev = _run_attacked_unspoiled(tmp_path, auth, intruders, lambda eps: role_settings(auth, "dynamics", eps))
    _check(ev, "usrpwd")


@needs_openssl
def test_tls_run_works_and_wrong_certificates_cannot_connect_or_inject(tmp_path, pki):
    auth = make_credentials(tmp_path / "sec", tls=pki["good"])
    good = pki["good"]
    dyn = security_from_file(auth, "dynamics")[0]  # the intruders even hold a valid password: no certificate

    def tls_intruder(tls):
        return lambda eps: ZenohSettings(listen=(), connect=eps, tls=tls, auth=dyn, connect_timeout_ms=500)

    def plain_tcp(eps):
        return ZenohSettings(listen=(), connect=tuple("tcp/" + e[4:] for e in eps), auth=dyn, connect_timeout_ms=500)

    intruders = {"other-ca": tls_intruder(pki["other"]),
                 "no-client-certificate": tls_intruder(TlsSettings(good.root_ca_certificate, mutual=False)),
                 "plain-tcp": plain_tcp}
    ev = _run_attacked_unspoiled(tmp_path, auth, intruders, lambda eps: role_settings(auth, "dynamics", eps))
    _check(ev, "tls")


# --------------------------------------------------------------------------------------------- the launcher


def _launch(tmp, auth_file):
    log = tmp / "zenoh_sessions.jsonl"
    procs = Procs(tmp)
    try:
        argv = [PY, "-m", "spm_cli.main", "launch", "--duration", "1", "--no-plots", "--json", "--out", str(tmp / "run")]
        if auth_file is not None:
            argv += ["--auth-file", str(auth_file)]
        p = procs.start(argv, "launch", env_with(**{"SPM_ZENOH_CONFIG_LOG": log}), death_signal=signal.SIGTERM)
        rc = p.wait(180)
        assert rc == 0, p.stderr()
        summary = p.lines[-1]
    finally:
        procs.close()
    return summary, read_config_log(log)


@pytest.mark.parametrize("kind", ["per-run", "usrpwd", "tls"])
def test_launch_authenticates_every_session(tmp_path, kind, request):
    """``spm launch``: server, servo and the launcher's own control session all authenticate, each as its role,
    with fresh credentials of the run's own (the default) or the user's ``--auth-file``."""
    auth = None
    if kind == "usrpwd":
        auth = make_credentials(tmp_path / "sec")
    elif kind == "tls":
        auth = make_credentials(tmp_path / "sec", tls=request.getfixturevalue("pki")["good"])
    s, sessions = _launch(tmp_path, auth)
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0} and s["left_running"] == []
    assert s["exit_code"] == 0 and s["ended_early"] is None
    assert s["snapshots"]["used"] > 0 and s["snapshots"]["rejected"] == {}
    info = json.loads((tmp_path / "run" / "launch.json").read_text())
    if auth is None:  # the run's own, private, in the run directory
        assert info["credentials"] == str(tmp_path / "run" / "credentials" / "credentials.json")
        assert stat.S_IMODE(os.stat(info["credentials"]).st_mode) == 0o600
        assert stat.S_IMODE(os.stat(tmp_path / "run" / "credentials").st_mode) == 0o700
        pw = load_credentials(info["credentials"]).users
        run_dir_text = "".join(p.read_text(errors="replace") for p in (tmp_path / "run").glob("*.json"))
        assert not any(v in run_dir_text for v in pw.values())  # no password outside the private files
    else:
        assert info["credentials"] == str(auth)
    assert sorted(e["transport/auth/usrpwd/user"] for e in sessions) == ["dynamics", "launcher", "servo"]
    for e in sessions:
        assert policy_violations(e) == [] and e["access_control/enabled"] is True
        if kind == "tls":
            assert all(parse_endpoint(x)[0] == "tls" for x in e.get("locators", []) + e["connect/endpoints"])


def test_a_session_without_credentials_cannot_reach_an_authenticated_process(tmp_path):
    """The counterpart of the launcher test: a server with usrpwd is unreachable for a plain session.

    An authenticated peer can read the server's admin space (its locators, links and metrics:
    the documented limit), but no password is in it."""
    auth = make_credentials(tmp_path / "sec")
    users = load_credentials(auth).users
    procs = Procs(tmp_path)
    try:
        server = procs.start(server_argv("spmsec/plain" + secrets.token_hex(4), tmp_path / "server", auth_file=auth),
                             "dynamics_server", env_with())
        eps = tuple(server.wait_event("ready", 120)["endpoints"])
        plain = open_session(ZenohSettings(listen=(), connect=eps, connect_timeout_ms=500))
        good = open_session(role_settings(auth, "monitor", eps))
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
            assert not any(v.encode() in a for a in admin for v in users.values())
            assert [r for r in plain.get(f"@/{zid}/**", timeout=0.5) if r.ok is not None] == []
        finally:
            plain.close()
            good.close()
        assert server.stop(15) == 0
    finally:
        procs.close()
