"""Zenoh configuration rules and real sessions on loopback: exchange, effective config, port discovery, auth, TLS.

Every session is opened through ``protocol.zenoh_config.open_session`` by the ``sessions``
fixture, which closes it at teardown and checks that its effective configuration has
multicast scouting off and only loopback endpoints. Ports are OS-assigned (``:0``) and read
back with ``listening_endpoints``; no test uses a fixed port.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time

import numpy as np
import pytest
import zenoh

from protocol.codec import decode_servo_state, decode_snapshot, encode
from protocol.gate import SnapshotGate
from protocol.keys import Keys
from protocol.messages import DynamicsSnapshot, ServoState, new_run_id
from protocol.zenoh_config import (DEFAULT_LISTEN, EndpointDiscoveryError, TlsSettings, UserPassword, ZenohSettings,
                                   build_config, effective_config, is_loopback_endpoint, listening_endpoints,
                                   open_session, parse_endpoint, policy_violations, write_usrpwd_dictionary)
from spm_model import OptionError


@pytest.fixture
def sessions():
    """Factory opening sessions via ``open_session``; all are checked and closed at teardown."""
    opened: list[zenoh.Session] = []

    def open_(settings: ZenohSettings | None = None) -> zenoh.Session:
        s = open_session(settings)
        opened.append(s)
        return s

    yield open_
    try:
        for s in opened:
            if not s.is_closed():
                eff = effective_config(s)
                assert eff["scouting/multicast/enabled"] is False
                assert policy_violations(eff) == [], eff
    finally:
        for s in opened:
            s.close()


def publisher(session, key):
    return session.declare_publisher(key, express=True, priority=zenoh.Priority.REAL_TIME,
                                     congestion_control=zenoh.CongestionControl.DROP)


def latest(session, key):
    return session.declare_subscriber(key, zenoh.handlers.RingChannel(1))


def deliver(pub, sub, payload: bytes, timeout_s: float = 3.0):
    """Publish ``payload`` until the subscriber's ring channel yields a sample, or give up (None)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.put(payload)
        sample = sub.try_recv()
        if sample is not None:
            return sample
        time.sleep(0.01)
    return None


def next_event(sub, timeout_s: float = 3.0):
    """The next sample of a FIFO subscriber, or None after ``timeout_s`` (never blocks forever)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is not None:
            return sample
        time.sleep(0.005)
    return None


def snapshot_payload(run_id: int, seq: int) -> bytes:
    s = DynamicsSnapshot.empty()
    s.run_id, s.seq, s.state_seq, s.state_sample_time_ns = run_id, seq, seq, time.monotonic_ns()
    s.compute_start_ns = s.compute_end_ns = s.publish_time_ns = time.monotonic_ns()
    s.M = np.diag([80.0, 80, 80, 9, 9, 12])
    s.fk_converged, s.server_id = True, "test-dyn"
    return encode(s)


# --------------------------------------------------------------------------------------------- settings


def test_default_settings_are_loopback_peer_without_scouting():
    s = ZenohSettings()
    assert s.mode == "peer" and s.listen == DEFAULT_LISTEN == ("tcp/127.0.0.1:0",) and s.connect == ()
    assert not s.multicast_scouting and not s.gossip and not s.allow_remote
    eff = effective_config(build_config(s))
    assert eff["scouting/multicast/enabled"] is False and eff["scouting/multicast/listen"] is False
    assert eff["scouting/gossip/enabled"] is False
    assert eff["listen/endpoints"] == ["tcp/127.0.0.1:0"] and eff["connect/endpoints"] == []
    assert eff["adminspace/permissions"] == {"read": True, "write": False}
    assert policy_violations(eff) == []


def test_zenoh_defaults_would_break_the_rules():
    """A bare zenoh.Config listens on every interface and scouts: the check notices."""
    bad = policy_violations(effective_config(zenoh.Config()))
    assert any("multicast" in b for b in bad) and any("listen/endpoints" in b for b in bad)


@pytest.mark.parametrize("ep,ok", [
    ("tcp/127.0.0.1:0", True), ("tcp/127.9.9.9:7447", True), ("udp/[::1]:7447", True), ("tcp/localhost:1", True),
    ("tcp/0.0.0.0:0", False), ("tcp/[::]:0", False), ("tcp/192.168.1.10:7447", False), ("tcp/example.com:7447", False),
    ("tcp/127.0.0.1", False), ("http/127.0.0.1:80", False), ("tcp/127.0.0.1:0#iface=eth0", False),
])
def test_is_loopback_endpoint(ep, ok):
    assert is_loopback_endpoint(ep) is ok


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1", "tcp127.0.0.1:1", "ws/127.0.0.1:1", "tcp/127.0.0.1:65536",
                                "tcp/127.0.0.1:-1", "tcp/127.0.0.1:0x10", "tcp/[::1:1", "tcp/1.2.3:4",
                                "tcp/127.0.0.1:7447?prio=1", "tcp/127.0.0.1:7447#bind=10.0.0.1:0",
                                "udp/224.0.0.224:7446", "tcp/a_b:1", "", 7447])
def test_invalid_endpoints_are_refused(ep):
    with pytest.raises(OptionError):
        parse_endpoint(ep)
    with pytest.raises(OptionError) as ei:
        ZenohSettings(listen=(ep,))
    assert ei.value.name == "listen"


def test_non_loopback_needs_allow_remote():
    for kw in ({"listen": ("tcp/0.0.0.0:0",)}, {"connect": ("tcp/10.1.2.3:7447",)}, {"gossip": True},
               {"multicast_scouting": True}):
        with pytest.raises(OptionError):
            ZenohSettings(**kw)
    s = ZenohSettings(listen=("tcp/0.0.0.0:0",), connect=("tcp/robot.lab:7447",), allow_remote=True)
    assert s.connect == ("tcp/robot.lab:7447",)
    with pytest.raises(OptionError):
        ZenohSettings(multicast_scouting=True, allow_remote=True, multicast_address="10.0.0.1:7446")
    eff = effective_config(build_config(ZenohSettings(multicast_scouting=True, allow_remote=True)))
    assert eff["scouting/multicast/enabled"] is True and policy_violations(eff, allow_remote=True) == []


def test_other_setting_rules():
    with pytest.raises(OptionError):
        ZenohSettings(connect=("tcp/127.0.0.1:0",))  # port 0 cannot be connected to
    with pytest.raises(OptionError):
        ZenohSettings(mode="router")
    with pytest.raises(OptionError):
        ZenohSettings(mode="client")  # no connect endpoint
    with pytest.raises(OptionError):
        ZenohSettings(mode="client", listen=DEFAULT_LISTEN, connect=("tcp/127.0.0.1:7447",))
    assert ZenohSettings(mode="client", connect=("tcp/127.0.0.1:7447",)).listen == ()
    with pytest.raises(OptionError):
        ZenohSettings(listen="tcp/127.0.0.1:0")  # a string, not a tuple
    with pytest.raises(OptionError):
        ZenohSettings(listen=("tls/127.0.0.1:0",))  # TLS endpoint without certificates
    with pytest.raises(OptionError):
        ZenohSettings(tls=TlsSettings("ca.pem", "c.pem", "k.pem"))  # plain tcp with TLS configured
    with pytest.raises(OptionError):
        TlsSettings("ca.pem")  # mutual TLS needs this node's certificate
    with pytest.raises(OptionError):
        ZenohSettings(connect_timeout_ms=0)
    with pytest.raises(OptionError):
        UserPassword("bad:user", "pw")
    with pytest.raises(OptionError):
        UserPassword("user", "")
    assert "s3cret" not in repr(ZenohSettings(auth=UserPassword("u", "s3cret")))
    assert effective_config(build_config(ZenohSettings(auth=UserPassword("u", "s3cret"))))[
        "transport/auth/usrpwd/password"] == "<hidden>"
    with pytest.raises(OptionError):
        build_config(ZenohSettings(auth=UserPassword("u", "p", dictionary_file="/nonexistent/dict.txt")))


# --------------------------------------------------------------------------------------------- sessions


def test_listening_endpoints_reports_the_os_assigned_port(sessions):
    a = sessions()
    eps = listening_endpoints(a)
    assert len(eps) == 1
    proto, host, port = parse_endpoint(eps[0])
    assert proto == "tcp" and host == "127.0.0.1" and port > 0
    with socket.create_connection((host, port), timeout=2.0):  # something really listens there
        pass
    assert effective_config(a)["locators"] == eps
    b = sessions(ZenohSettings(listen=("tcp/127.0.0.1:0", "udp/127.0.0.1:0")))
    protos = sorted(parse_endpoint(e)[0] for e in listening_endpoints(b))
    assert protos == ["tcp", "udp"]
    assert len({parse_endpoint(e)[2] for e in eps + listening_endpoints(b)}) == 3


def test_listening_endpoints_needs_the_admin_space(sessions):
    s = sessions(ZenohSettings(admin_space=False))
    with pytest.raises(EndpointDiscoveryError):
        listening_endpoints(s, timeout_s=0.5)


def test_effective_config_of_every_kind_of_session(sessions):
    a = sessions()
    ep = listening_endpoints(a)
    opened = [a, sessions(ZenohSettings(listen=(), connect=tuple(ep))),
              sessions(ZenohSettings(listen=("tcp/[::1]:0",) if socket.has_ipv6 else ("tcp/127.0.0.2:0",))),
              sessions(ZenohSettings(mode="client", connect=tuple(ep)))]
    for s in opened:
        eff = effective_config(s)
        assert eff["scouting/multicast/enabled"] is False
        assert eff["scouting/gossip/enabled"] is False
        assert all(is_loopback_endpoint(e) for e in eff["listen/endpoints"] + eff["connect/endpoints"])
        assert all(is_loopback_endpoint(e) for e in eff.get("locators", []))
        assert policy_violations(eff) == []
    with pytest.raises(LookupError):
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        raw = zenoh.open(cfg)
        try:
            effective_config(raw)
        finally:
            raw.close()


def test_two_peers_exchange_servo_state_and_snapshot(sessions):
    keys = Keys("spmtest")
    servo = sessions()
    dyn = sessions(ZenohSettings(listen=(), connect=tuple(listening_endpoints(servo))))
    assert dyn.info.peers_zid() == [servo.info.zid()] or str(servo.info.zid()) in map(str, dyn.info.peers_zid())
    run = new_run_id()

    # servo -> dynamics server
    state = ServoState(run, 41, time.monotonic_ns(), np.full(6, 0.75), np.zeros(6), 8, 0x27)
    sub_state = latest(dyn, keys.servo_state)
    got = deliver(publisher(servo, keys.servo_state), sub_state, encode(state))
    assert got is not None, "ServoState not delivered"
    back = decode_servo_state(got.payload.to_bytes())
    assert back.seq == 41 and back.run_id == run and np.array_equal(back.legs_m, state.legs_m)

    # dynamics server -> servo, through the gate
    sub_snap = latest(servo, keys.snapshot)
    got = deliver(publisher(dyn, keys.snapshot), sub_snap, snapshot_payload(run, 1))
    assert got is not None, "DynamicsSnapshot not delivered"
    gate = SnapshotGate(run)
    snap = gate.offer(got.payload.to_bytes(), time.monotonic_ns())
    assert snap is not None and snap.seq == 1 and decode_snapshot(got.payload.to_bytes()).server_id == "test-dyn"
    assert gate.accepted == 1

    # the ring channel keeps only the newest sample; a FIFO subscriber on the same key sees all
    # of them and tells when the last has arrived (a BLOCK publisher so none is dropped)
    fifo = servo.declare_subscriber(keys.snapshot, zenoh.handlers.FifoChannel(64))
    pub = dyn.declare_publisher(keys.snapshot, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.1)
    while sub_snap.try_recv() is not None:
        pass
    for seq in range(2, 12):
        pub.put(snapshot_payload(run, seq))
    seen, deadline = [], time.monotonic() + 5.0
    while (not seen or seen[-1] != 11) and time.monotonic() < deadline:
        sample = fifo.try_recv()
        if sample is None:
            time.sleep(0.005)
        else:
            seen.append(decode_snapshot(sample.payload.to_bytes()).seq)
    # late repeats of seq 1 from deliver() may still arrive first
    assert [q for q in seen if q != 1] == list(range(2, 12))
    time.sleep(0.05)  # both local subscribers are served by the same dispatch
    newest = sub_snap.try_recv()
    assert newest is not None and decode_snapshot(newest.payload.to_bytes()).seq == 11
    assert sub_snap.try_recv() is None


def test_liveliness_tokens(sessions):
    keys = Keys("spmtest-live")
    servo = sessions()
    dyn = sessions(ZenohSettings(listen=(), connect=tuple(listening_endpoints(servo))))
    watcher = servo.liveliness().declare_subscriber(keys.alive_any, zenoh.handlers.FifoChannel(16), history=True)
    token = dyn.liveliness().declare_token(keys.alive_dynamics)
    ev = next_event(watcher)
    assert ev is not None and str(ev.key_expr) == keys.alive_dynamics and ev.kind == zenoh.SampleKind.PUT
    token.undeclare()
    ev = next_event(watcher)
    assert ev is not None and str(ev.key_expr) == keys.alive_dynamics and ev.kind == zenoh.SampleKind.DELETE


# --------------------------------------------------------------------------------------------- authentication


@pytest.fixture
def credentials(tmp_path):
    return write_usrpwd_dictionary(tmp_path / "credentials.txt", {"servo": "servo-pw", "dynamics": "dyn-pw"})


def test_wrong_password_cannot_connect_or_inject(sessions, credentials):
    keys = Keys("spmtest-auth")
    servo = sessions(ZenohSettings(auth=UserPassword("servo", "servo-pw", dictionary_file=credentials)))
    ep = tuple(listening_endpoints(servo))
    sub = latest(servo, keys.snapshot)
    run = new_run_id()
    intruders = [sessions(ZenohSettings(listen=(), connect=ep, auth=auth, connect_timeout_ms=300))
                 for auth in (UserPassword("dynamics", "wrong-pw"), UserPassword("intruder", "dyn-pw"), None)]
    pubs = [publisher(bad, keys.snapshot) for bad in intruders]
    assert all(bad.info.peers_zid() == [] for bad in intruders)
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:  # ~1 s of valid snapshots from each intruder
        for pub in pubs:
            pub.put(snapshot_payload(run, 1))
        assert sub.try_recv() is None
        time.sleep(0.01)
    assert servo.info.peers_zid() == []
    with pytest.raises(zenoh.ZError):
        sessions(ZenohSettings(listen=(), connect=ep, auth=UserPassword("dynamics", "wrong-pw"),
                               require_connect=True, connect_timeout_ms=300))
    good = sessions(ZenohSettings(listen=(), connect=ep, auth=UserPassword("dynamics", "dyn-pw")))
    got = deliver(publisher(good, keys.snapshot), sub, snapshot_payload(run, 2))
    assert got is not None and decode_snapshot(got.payload.to_bytes()).seq == 2


# --------------------------------------------------------------------------------------------- TLS


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_pki(d, name: str = "ca"):
    """A CA and one certificate (IP SAN 127.0.0.1, serverAuth+clientAuth) signed by it, as PEM files in ``d``."""
    d.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", f"/CN={name}", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr", "-subj", "/CN=node",
             cwd=d)
    (d / "node.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                                "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
             "node.pem", "-days", "2", "-extfile", "node.ext", cwd=d)
    return TlsSettings(str(d / "ca.pem"), str(d / "node.pem"), str(d / "node.key"))


@pytest.mark.skipif(shutil.which("openssl") is None,
                    reason="needs the openssl CLI to generate test certificates (the cryptography package is not "
                           "installed either)")
def test_mutual_tls(sessions, tmp_path):
    keys = Keys("spmtest-tls")
    tls = make_pki(tmp_path / "pki")
    other = make_pki(tmp_path / "other", "other-ca")
    servo = sessions(ZenohSettings(listen=("tls/127.0.0.1:0",), tls=tls))
    ep = tuple(listening_endpoints(servo))
    assert parse_endpoint(ep[0])[0] == "tls"
    assert effective_config(servo)["transport/link/protocols"] == ["tls", "quic"]
    sub = latest(servo, keys.snapshot)
    run = new_run_id()
    # a certificate from another CA is refused, and so is a client that trusts the right CA but
    # presents no certificate of its own (mutual TLS)
    no_cert = TlsSettings(tls.root_ca_certificate, mutual=False)
    for bad_tls in (other, no_cert):
        stranger = sessions(ZenohSettings(listen=(), connect=ep, tls=bad_tls, connect_timeout_ms=500))
        assert stranger.info.peers_zid() == []
        assert deliver(publisher(stranger, keys.snapshot), sub, snapshot_payload(run, 1), timeout_s=1.0) is None
        stranger.close()
    # the right CA and certificate work
    dyn = sessions(ZenohSettings(listen=(), connect=ep, tls=tls))
    got = deliver(publisher(dyn, keys.snapshot), sub, snapshot_payload(run, 2))
    assert got is not None and decode_snapshot(got.payload.to_bytes()).seq == 2
    assert all(link.src.startswith("tls/") for link in dyn.info.links())


def test_without_gossip_a_peer_reaches_only_directly_linked_peers(sessions):
    """B and C both connect to A only: with gossip off they never learn of each other, so B's data
    does not reach C (peers do not route between other peers). The launcher must therefore give
    each process explicit connect endpoints for every process it exchanges data with."""
    a = sessions()
    ep = tuple(listening_endpoints(a))
    b = sessions(ZenohSettings(connect=ep))
    c = sessions(ZenohSettings(connect=ep))
    sub_c, sub_a = latest(c, "spmtest-mesh/k"), latest(a, "spmtest-mesh/k")
    pub_b = publisher(b, "spmtest-mesh/k")
    assert deliver(pub_b, sub_a, b"to-a") is not None  # the direct link works
    assert deliver(pub_b, sub_c, b"to-c", timeout_s=1.0) is None
    assert len(b.info.peers_zid()) == 1 and len(c.info.peers_zid()) == 1
    # connecting C to B directly fixes it
    d = sessions(ZenohSettings(connect=tuple(listening_endpoints(b))))
    assert deliver(pub_b, latest(d, "spmtest-mesh/k"), b"to-d") is not None
