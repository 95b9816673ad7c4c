"""Two hosts for real (issue: security): the dynamics server in its own network namespace, over zenoh with usrpwd.

The test creates a network namespace and a veth pair of its own (unique names, a random
``10.231.X.Y/30`` that overlaps nothing on the machine): the root namespace's end is ``.1``,
the namespace's end ``.2``. The dynamics server runs inside (``ip netns exec``), listening
only on ``tcp/10.231.X.2:0`` with ``--allow-remote`` and a usrpwd auth file; the servo runs in
the root namespace with ``allow_remote=True``, listens on loopback as always, connects to the
server's real endpoint (from its ready line) with its own credentials, and runs a short
experiment on autostart. Snapshots flow and are used, both processes exit 0, the kernel shows
the sockets where they should be, and a session with a wrong password cannot link to the
server across the veth either. The namespace and veth are removed in the fixture's teardown
whatever happens; without root, ``ip`` or namespace support the test skips and says why.
"""

from __future__ import annotations

import ipaddress
import json
import os
import random
import secrets
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from protocol.zenoh_config import UserPassword, ZenohSettings, open_session, parse_endpoint, policy_violations
from protocol.credentials import load_credentials
from servo_loop.record import load_record
from tests.support.processes import retry_spoiled_in
from tests.support.security import (Procs, env_with, is_loopback_ip, process_sockets, read_config_log, server_argv,
                              servo_argv, make_credentials, write_servo_config)

pytestmark = pytest.mark.slow

RUN_S = 2.5


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def _used_networks() -> list:
    """Every IPv4 network already configured on the machine (addresses and routes)."""
    nets = []
    out = _ip("-4", "-o", "addr", "show").stdout + "\n" + _ip("-4", "route", "show", "table", "all").stdout
    for tok in out.split():
        try:
            nets.append(ipaddress.ip_network(tok, strict=False))
        except ValueError:
            continue
    return [n for n in nets if n.prefixlen > 0]


NS_PREFIX = "spmsec-"


def _remove_stale_namespaces() -> None:
    """Namespaces of earlier runs whose test process is gone (killed before its teardown could run).

    Names are ``spmsec-<pid of the test process>-<random>``; deleting the namespace also destroys
    its veth pair. A namespace of a live test process is never touched.
    """
    for line in _ip("netns", "list", check=False).stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        parts = name[len(NS_PREFIX):].split("-")
        if not name.startswith(NS_PREFIX) or len(parts) != 2 or not parts[0].isdigit():
            continue
        if not Path(f"/proc/{parts[0]}").exists():
            _ip("netns", "del", name, check=False)


@pytest.fixture
def netns_host():
    """A namespace ``name`` with ``ns_ip`` on its end of a veth whose root end has ``host_ip``; removed at teardown."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create a network namespace and a veth pair")
    if shutil.which("ip") is None:
        pytest.skip("needs the ip command (iproute2) to create a network namespace")
    _remove_stale_namespaces()
    tag = secrets.token_hex(4)
    name = f"{NS_PREFIX}{os.getpid()}-{tag}"
    veth_host, veth_ns = f"sph{tag}", f"spn{tag}"  # interface names: <= 15 characters
    rng = random.SystemRandom()
    used = _used_networks()
    for _ in range(50):
        net = ipaddress.ip_network(f"10.231.{rng.randrange(256)}.{4 * rng.randrange(64)}/30")
        if not any(net.overlaps(u) for u in used):
            break
    else:
        pytest.skip("no free 10.231.x.y/30 on this machine")
    host_ip, ns_ip = str(net[1]), str(net[2])
    r = _ip("netns", "add", name, check=False)
    if r.returncode != 0:
        pytest.skip(f"this machine does not permit network namespaces: ip netns add: {r.stderr.strip()}")
    try:
        for args in (("link", "add", veth_host, "type", "veth", "peer", "name", veth_ns),
                     ("link", "set", veth_ns, "netns", name),
                     ("addr", "add", f"{host_ip}/30", "dev", veth_host),
                     ("link", "set", veth_host, "up"),
                     ("-n", name, "addr", "add", f"{ns_ip}/30", "dev", veth_ns),
                     ("-n", name, "link", "set", veth_ns, "up"),
                     ("-n", name, "link", "set", "lo", "up")):
            r = _ip(*args, check=False)
            if r.returncode != 0:
                pytest.skip(f"could not set up the test network: ip {' '.join(args)}: {r.stderr.strip()}")
        yield {"name": name, "host_ip": host_ip, "ns_ip": ns_ip, "net": net}
    finally:
        # anything still running inside is ours (the namespace is unique to this test)
        for pid in _ip("netns", "pids", name, check=False).stdout.split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        _ip("link", "del", veth_host, check=False)  # removes both ends
        _ip("netns", "del", name, check=False)
        assert name not in _ip("netns", "list", check=False).stdout.split(), f"namespace {name} left behind"
        assert _ip("link", "show", veth_host, check=False).returncode != 0, f"veth {veth_host} left behind"


def _copy_private(src: Path, dst: Path) -> Path:
    """``cp -rp``: the credentials directory with its owner-only modes (as ``scp -rp`` to another host)."""
    shutil.copytree(src, dst, copy_function=shutil.copy2)
    return dst


def test_servo_and_dynamics_server_on_two_hosts_with_usrpwd(tmp_path, netns_host):
    h = netns_host

    def once(d):
        # one run's credentials (spm credentials DIR), copied privately to each "host" (docs/security.md)
        made = make_credentials(d / "made")
        users = load_credentials(made).users
        server_auth = _copy_private(made.parent, d / "server_host") / made.name
        servo_auth = _copy_private(made.parent, d / "servo_host") / made.name
        log = d / "zenoh_sessions.jsonl"
        env = env_with(**{"SPM_ZENOH_CONFIG_LOG": log})
        ns = f"spmsec/netns{secrets.token_hex(6)}"
        procs = Procs(d)
        sockets = {"dynamics_server": {}, "servo": {}}
        try:
            server = procs.start(["ip", "netns", "exec", h["name"]]
                                 + server_argv(ns, d / "server", auth_file=server_auth,
                                               listen=(f"tcp/{h['ns_ip']}:0",), allow_remote=True),
                                 "dynamics_server", env)
            ready_s = server.wait_event("ready", 120)
            eps = ready_s["endpoints"]
            assert len(eps) == 1
            proto, host, port = parse_endpoint(eps[0])
            assert (proto, host) == ("tcp", h["ns_ip"]) and port > 0
            run_dir = write_servo_config(d / "servo", ns, eps, duration_s=RUN_S, auth_file=servo_auth,
                                         allow_remote=True)
            servo = procs.start(servo_argv(run_dir), "servo", env)
            servo.wait_event("ready", 120)
            # a wrong password cannot link across the veth either
            intruder = open_session(ZenohSettings(listen=(), connect=tuple(eps), allow_remote=True,
                                                  auth=UserPassword("servo", "not-" + users["servo"]),
                                                  connect_timeout_ms=500))
            try:
                deadline = time.monotonic() + RUN_S + 60
                while servo.p.poll() is None and time.monotonic() < deadline:
                    for role, pid in (("dynamics_server", server.pid), ("servo", servo.pid)):
                        try:
                            for s in process_sockets(pid):
                                sockets[role][(s["proto"], s["state"], s["local"], s["remote"])] = s
                        except OSError:
                            pass
                    assert intruder.info.peers_zid() == []
                    time.sleep(0.05)
            finally:
                intruder.close()
            rc_servo = servo.wait(30)
            done = servo.wait_event("done", 5)
            rc_server = server.stop(15)
        finally:
            procs.close()
        assert rc_servo == 0, servo.stderr()
        assert rc_server == 0, server.stderr()
        assert done["ran"] is True

        # snapshots flowed across the two hosts and the servo used them
        summary = json.loads((d / "servo" / "servo.json").read_text())
        stats = json.loads((d / "server" / "dynamics_server.json").read_text())
        cols = load_record(d / "servo")
        return (server.pid, servo.pid, log, eps, port, sockets, summary, stats, cols), summary

    # a stop this VM's stalls caused (servo_loop's supervisor, right after a stall) ends the run
    # early and leaves too few snapshots to check; such a run is repeated (process_support)
    (server_pid, servo_pid, log, eps, port, sockets, summary, stats, cols) = retry_spoiled_in(tmp_path, once)
    assert stats["states_seen"] > 100 and stats["published"] > 100, \
        (stats, summary["ticks"], summary.get("exit_reason"), summary.get("supervisor"), summary.get("stalls"))
    # several may be accepted in one tick (the ring is drained); the newest of them is the one used
    assert summary["snapshots_used"] > 100 and summary["link"]["accepted"] >= summary["snapshots_used"]
    assert summary["snapshots_used"] <= stats["published"]
    assert int((cols["snap_new"] > 0).sum()) == summary["snapshots_used"]

    # the kernel's view: the server listens on its namespace address only and is reached from .1;
    # the servo listens on loopback only and talks to nothing but loopback and the server
    srv, sv = list(sockets["dynamics_server"].values()), list(sockets["servo"].values())
    listen_srv = [s for s in srv if s["state"] == "LISTEN"]
    assert listen_srv and all(s["local"] == (h["ns_ip"], port) for s in listen_srv), listen_srv
    assert any(s["state"] == "ESTABLISHED" and s["remote"][0] == h["host_ip"] for s in srv), srv
    assert all(s["local"][0] == h["ns_ip"] for s in srv), srv
    listen_sv = [s for s in sv if s["state"] == "LISTEN"]
    assert listen_sv and all(s["local"][0] == "127.0.0.1" for s in listen_sv), listen_sv
    assert any(s["state"] == "ESTABLISHED" and s["remote"] == (h["ns_ip"], port) for s in sv), sv
    for s in srv + sv:
        assert s["proto"] == "tcp", s
        for ip, _ in (s["local"], s["remote"]):
            assert ip == "0.0.0.0" and s["state"] == "LISTEN" or is_loopback_ip(ip) \
                or ipaddress.ip_address(ip) in h["net"], s

    # the configurations as opened: authentication on, no scouting, remote only where allowed
    roles = {server_pid: "dynamics_server", servo_pid: "servo"}  # ip netns exec execs python: same pid
    logged = read_config_log(log)
    entries = {roles.get(e["pid"], f"unexpected pid {e['pid']}"): e for e in logged}
    assert len(logged) == 2 and set(entries) == {"dynamics_server", "servo"}, logged
    srv_cfg, sv_cfg = entries["dynamics_server"], entries["servo"]
    assert srv_cfg["allow_remote"] is True and srv_cfg["listen/endpoints"] == [f"tcp/{h['ns_ip']}:0"]
    assert srv_cfg["locators"] == eps and srv_cfg["transport/auth/usrpwd/user"] == "dynamics"
    assert sv_cfg["allow_remote"] is True and sv_cfg["connect/endpoints"] == eps
    assert sv_cfg["listen/endpoints"] == ["tcp/127.0.0.1:0"] and sv_cfg["transport/auth/usrpwd/user"] == "servo"
    assert policy_violations({**sv_cfg, "connect/endpoints": []}) == []  # loopback apart from the server
    for e in (srv_cfg, sv_cfg):
        assert e["scouting/multicast/enabled"] is False and e["scouting/gossip/enabled"] is False
        assert e["transport/auth/usrpwd/dictionary_file"] and e["transport/auth/usrpwd/password"] == "<hidden>"
