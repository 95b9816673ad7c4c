"""Security defaults (issue: security): nothing listens beyond loopback, multicast scouting and gossip are off.

Three independent views of every zenoh session the project opens:

* the audit log: with ``SPM_ZENOH_CONFIG_LOG`` set, ``protocol.zenoh_config.open_session``
  appends each session's effective configuration (read back from the built ``zenoh.Config``)
  and its real locators (read from the session's admin space). One ``spm launch`` (dynamics
  server, servo, launcher), an ``spm monitor`` during it and ``spm bench --only transport``
  (sink process and source session) must together log exactly those six sessions, each one
  loopback-only, without multicast scouting or gossip;
* the kernel: the sockets the launched processes really hold (``/proc/<pid>/fd`` and
  ``/proc/<pid>/net/*``, and ``ss -ltnp`` when installed): listening only on 127.0.0.1, every
  connection between loopback addresses, no UDP socket at all (multicast scouting would bind one);
* the source: no ``zenoh.open`` outside ``protocol/zenoh_config.py`` (so nothing can bypass
  ``open_session`` and its checks), and no non-loopback address in any default configuration.
"""

from __future__ import annotations

import ast
import ipaddress
import json
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from protocol.zenoh_config import (DEFAULT_LISTEN, DEFAULT_MULTICAST_ADDRESS, ZenohSettings, build_config,
                                   effective_config, is_loopback_endpoint, policy_violations)
from tests.support.security import PY, ROOT, Procs, env_with, is_loopback_ip, process_sockets, read_config_log
from spm_model import OptionError

pytestmark = pytest.mark.slow

LAUNCH_S = 4.0  # long enough for a monitor to start, connect and see telemetry while the run goes on


@pytest.fixture(scope="module")
def audited(tmp_path_factory):
    """One launch with a monitor during it, then the transport benchmark, all logging their sessions."""
    tmp = tmp_path_factory.mktemp("audit")
    log = tmp / "zenoh_sessions.jsonl"
    env = env_with(**{"SPM_ZENOH_CONFIG_LOG": log})
    run = tmp / "run"
    procs = Procs(tmp)
    res = {"log": log, "run": run, "sockets": {}, "ss": None}
    try:
        launch = procs.start([PY, "-m", "spm_cli.main", "launch", "--duration", str(LAUNCH_S), "--no-plots",
                              "--json", "--out", str(run)], "launch", env,
                             death_signal=signal.SIGTERM)
        deadline = time.monotonic() + 120
        info = None
        while info is None:  # launch.json: both processes ready, the run about to start
            assert time.monotonic() < deadline and launch.p.poll() is None, f"launch did not start: {launch.stderr()}"
            time.sleep(0.05)
            try:
                info = json.loads((run / "launch.json").read_text())
            except (OSError, ValueError):  # not there, or being written
                pass
        monitor = procs.start([PY, "-m", "spm_cli.main", "monitor", "--run-dir", str(run), "--duration", "1.5",
                               "--json"], "monitor", env, death_signal=signal.SIGTERM)
        pids = {"dynamics_server": info["pids"]["dynamics_server"], "servo": info["pids"]["servo"],
                "launcher": launch.pid, "monitor": monitor.pid}
        seen: dict[str, dict] = {k: {} for k in pids}
        # sample every process's sockets while the monitor runs (and the launch with it)
        while monitor.p.poll() is None:
            for role, pid in pids.items():
                try:
                    for s in process_sockets(pid):
                        seen[role][(s["proto"], s["state"], s["local"], s["remote"])] = s
                except OSError:  # the process is gone (or not yet there)
                    pass
            if res["ss"] is None and shutil.which("ss") and seen["launcher"]:
                res["ss"] = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, timeout=10).stdout
            time.sleep(0.05)
        res["sockets"] = {k: list(v.values()) for k, v in seen.items()}
        assert monitor.wait(30) == 0, monitor.stderr()
        res["monitor"] = monitor.lines[-1] if monitor.lines else {}
        rc = launch.wait(120)
        assert rc == 0, launch.stderr()
        res["launch"] = launch.lines[-1]
        res["pids"] = pids
        res["info"] = info
        bench = procs.start([PY, "-m", "spm_cli.main", "bench", "--only", "transport", "--quick", "--json"], "bench",
                            env, death_signal=signal.SIGTERM)
        assert bench.wait(180) == 0, bench.stderr()
        res["bench"] = bench.lines[-1]
        res["pids"]["bench_source"] = bench.pid
    finally:
        procs.close()
    res["entries"] = read_config_log(log)
    return res


def _role(entry, pids) -> str:
    for role, pid in pids.items():
        if entry["pid"] == pid:
            return role
    if "bench_rt" in entry["argv0"] and "sink" in entry["argv0"]:
        return "bench_sink"
    return f"unexpected: {entry['argv0']} (pid {entry['pid']})"


def test_the_runs_really_ran(audited):
    s = audited["launch"]
    assert s["exit_codes"] == {"servo": 0, "dynamics_server": 0} and s["left_running"] == []
    assert s["snapshots"]["used"] > 0
    # the monitor's link to both is shown by its sockets below; how much telemetry it saw is not checked
    # (the servo's supervisor may end a run early on this VM's stalls, and the telemetry with it)
    assert audited["monitor"]["undecodable"] == 0
    assert audited["bench"]["zenoh_one_way_us"]["n"] > 0


def test_every_session_opened_is_logged_once_per_process(audited):
    from experiments.bench_rt import BENCH_NAMESPACE

    roles = sorted(_role(e, audited["pids"]) for e in audited["entries"])
    run_roles = ["dynamics_server", "servo", "launcher", "monitor"]
    # the quick transport bench: one plain and one authenticated sink; per sink, the source opens two timed
    # sessions and the one it streams on
    assert roles == sorted(run_roles + ["bench_sink"] * 2 + ["bench_source"] * 6), roles
    by_role = {_role(e, audited["pids"]): e for e in audited["entries"] if _role(e, audited["pids"]) in run_roles}
    eps = audited["info"]["endpoints"]
    # the real locators are the ones each process announced, and the others connect to exactly those
    assert by_role["dynamics_server"]["locators"] == eps["dynamics_server"]
    assert by_role["servo"]["locators"] == eps["servo"]
    assert by_role["servo"]["connect/endpoints"] == eps["dynamics_server"]
    for role in ("launcher", "monitor"):
        assert sorted(by_role[role]["connect/endpoints"]) == sorted(eps["dynamics_server"] + eps["servo"])
        assert by_role[role]["listen/endpoints"] == []
    sinks = [e for e in audited["entries"] if _role(e, audited["pids"]) == "bench_sink"]
    sources = [e for e in audited["entries"] if _role(e, audited["pids"]) == "bench_source"]
    # the bench measures both: a plain pair, and a pair authenticated as the servo and the server would be
    assert sorted(str(e["transport/auth/usrpwd/user"]) for e in sinks) == ["None", "servo"]
    for sink in sinks:
        mine = [e for e in sources if e["connect/endpoints"] == sink["locators"]]
        assert len(mine) == 3, (sink["locators"], [e["connect/endpoints"] for e in sources])
        user = sink["transport/auth/usrpwd/user"]
        assert {e["transport/auth/usrpwd/user"] for e in mine} == {None if user is None else "dynamics"}
        assert all(e["access_control/enabled"] is (user is not None) for e in mine + [sink])
    assert BENCH_NAMESPACE and audited["bench"]["zenoh_one_way_plain_us"]["n"] > 0


def test_every_logged_session_is_loopback_only_without_scouting(audited):
    entries = audited["entries"]
    assert entries
    for e in entries:
        who = f"{_role(e, audited['pids'])}: {e}"
        assert e["scouting/multicast/enabled"] is False, who
        assert e["scouting/multicast/listen"] is False, who
        assert e["scouting/gossip/enabled"] is False, who
        assert e["allow_remote"] is False, who
        assert e["adminspace/permissions"] == {"read": True, "write": False}, who
        assert e["mode"] == "peer", who
        for key in ("listen/endpoints", "connect/endpoints", "locators"):
            for ep in e.get(key) or []:
                assert is_loopback_endpoint(ep), f"{key} {ep} of {who}"
        if e["listen/endpoints"]:  # a listening session reports where it really listens
            assert e["locators"] and all(ep.startswith("tcp/127.0.0.1:") for ep in e["locators"]), who
        assert policy_violations(e) == [], who
        assert e["transport/link/protocols"] is None, who  # no TLS on loopback
        role = _role(e, audited["pids"])
        if role in _USER_OF:  # the run's sessions authenticate, each as its role, under access control
            assert e["transport/auth/usrpwd/user"] == _USER_OF[role] and e["access_control/enabled"] is True, who
            assert e["transport/auth/usrpwd/password"] == "<hidden>", who


#: the zenoh user (protocol.credentials role) each process of a launch authenticates as
_USER_OF = {"dynamics_server": "dynamics", "servo": "servo", "launcher": "launcher", "monitor": "monitor"}


def test_processes_listen_on_loopback_only_in_the_kernel(audited):
    """The sockets the kernel holds for the four processes during the launch, not what the configuration says."""
    socks = audited["sockets"]
    for role in ("dynamics_server", "servo"):
        listening = [s for s in socks[role] if s["state"] == "LISTEN"]
        assert listening, f"{role}: no listening socket seen"
        for s in listening:
            assert s["local"][0] == "127.0.0.1", f"{role} listens on {s['local']}"
    ports = {role: {s["local"][1] for s in socks[role] if s["state"] == "LISTEN"}
             for role in ("dynamics_server", "servo")}
    sup = audited["launch"].get("supervisor") or {}
    full_run = sup.get("code", 0) == 0  # the servo's supervisor may end a run early on this VM's stalls
    for role in ("launcher", "monitor"):  # both linked to both processes, listening on nothing
        assert not [s for s in socks[role] if s["state"] == "LISTEN"], f"{role} listens: {socks[role]}"
        remote = {s["remote"][1] for s in socks[role] if s["state"] == "ESTABLISHED"}
        if role == "launcher" or full_run:  # a monitor starting late may find the system gone
            assert ports["dynamics_server"] & remote and ports["servo"] & remote, f"{role}: {socks[role]} {sup}"
    for role, lst in socks.items():
        for s in lst:
            assert s["proto"] == "tcp", f"{role} holds a {s['proto']} socket {s} (multicast scouting?)"
            assert is_loopback_ip(s["local"][0]), f"{role}: {s}"
            if s["state"] != "LISTEN":
                assert is_loopback_ip(s["remote"][0]), f"{role}: {s}"


def test_ss_shows_the_listening_sockets_bound_to_127_0_0_1(audited):
    out = audited["ss"]
    if out is None:
        pytest.skip("ss (iproute2) is not installed; the /proc view above covers it")
    for role in ("dynamics_server", "servo"):
        pid = audited["pids"][role]
        mine = [line for line in out.splitlines() if f"pid={pid}," in line]
        assert mine, f"ss -ltnp shows no listening socket of the {role} (pid {pid}):\n{out}"
        for line in mine:
            local = line.split()[3]
            assert local.rsplit(":", 1)[0] == "127.0.0.1", line


# --------------------------------------------------------------------------------------------- source


def _project_python_files():
    skip = {".venv", ".git", "build", "runs", ".pytest_cache", ".hypothesis", "__pycache__"}
    for p in sorted(ROOT.rglob("*.py")):
        rel = p.relative_to(ROOT)
        if not (set(rel.parts) & skip) and not rel.parts[0].endswith(".egg-info"):
            yield rel, p


def _zenoh_open_calls(tree: ast.AST) -> list[int]:
    """Line numbers of ``zenoh.open(...)`` calls under any alias, and of ``from zenoh import open``."""
    mod_aliases, fn_aliases = {"zenoh"}, set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mod_aliases |= {a.asname or a.name for a in node.names if a.name == "zenoh"}
        elif isinstance(node, ast.ImportFrom) and node.module == "zenoh":
            fn_aliases |= {a.asname or a.name for a in node.names if a.name == "open"}
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "zenoh" and any(a.name == "open" for a in node.names):
            lines.append(node.lineno)
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Attribute) and f.attr == "open" and isinstance(f.value, ast.Name) \
                and f.value.id in mod_aliases:
            lines.append(node.lineno)
        elif isinstance(f, ast.Name) and f.id in fn_aliases:
            lines.append(node.lineno)
        elif isinstance(f, ast.Name) and f.id == "getattr" and len(node.args) >= 2 \
                and isinstance(node.args[1], ast.Constant) and node.args[1].value == "open" \
                and isinstance(node.args[0], ast.Name) and node.args[0].id in mod_aliases:
            lines.append(node.lineno)
    return lines


#: The one deliberate exception: that test opens a raw (loopback-only, multicast-off) session to
#: show that ``effective_config`` refuses sessions ``open_session`` did not open.
ALLOWED_RAW_OPENS = {Path("tests/unit/test_protocol_zenoh.py"): 1}


def test_the_ast_check_finds_zenoh_open_under_any_spelling():
    src = "import zenoh\nimport zenoh as z\nfrom zenoh import open as o\nzenoh.open(c)\nz.open(c)\no(c)\n" \
          "getattr(zenoh, 'open')(c)\ns = 'zenoh.open(' \n"
    assert sorted(_zenoh_open_calls(ast.parse(src))) == [3, 4, 5, 6, 7]


def test_no_session_bypasses_open_session():
    found = {}
    for rel, p in _project_python_files():
        if rel == Path("protocol/zenoh_config.py"):
            continue
        lines = _zenoh_open_calls(ast.parse(p.read_text(), str(rel)))
        if lines:
            found[rel] = lines
    assert {k: len(v) for k, v in found.items()} == ALLOWED_RAW_OPENS, found
    n = sum(1 for _, p in _project_python_files() if "open_session(" in p.read_text())
    assert n >= 6  # the processes, the launcher, the monitor, the bench and the tests do use it


_ENDPOINT_RE = re.compile(r"\b(?:tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):\d+")
_IPV4_RE = re.compile(r"(?<![\w.])(\d{1,3}(?:\.\d{1,3}){3})(?![\w.])")


def _addresses_in(text: str) -> list[str]:
    out = [m.group(1).strip("[]") for m in _ENDPOINT_RE.finditer(text)]
    for m in _IPV4_RE.finditer(text):
        try:
            ipaddress.IPv4Address(m.group(1))
        except ValueError:
            continue
        out.append(m.group(1))
    return out


def _string_constants(tree: ast.AST):
    """String constants that are not docstrings (docstrings may show examples of what is refused)."""
    docs = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body \
                and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant):
            docs.add(id(node.body[0].value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            yield node


def test_no_hard_coded_non_loopback_address_in_the_sources():
    """Every address written into the project's code (tests aside) is loopback; the one exception is
    zenoh's multicast scouting group, used only when multicast scouting is switched on, which needs
    ``allow_remote=True``."""
    from servo_loop.fieldbus.transport import DEFAULT_GROUP, MULTICAST_ROUTE

    allowed = {DEFAULT_MULTICAST_ADDRESS.rsplit(":", 1)[0]}
    # the CAN-over-UDP group and its route, in the transport only: its sockets are only ever made inside the
    # project's own network namespace, holding nothing but lo (transport.confinement_problem; checked by
    # tests/unit/test_fieldbus_transport.py and tests/system/test_can_transport.py), so the frames cannot leave it
    can_transport = (Path("servo_loop/fieldbus/transport.py"), {DEFAULT_GROUP, MULTICAST_ROUTE.split("/")[0]})
    bad, seen = [], 0
    for rel, p in _project_python_files():
        if rel.parts[0] == "tests":
            continue
        for node in _string_constants(ast.parse(p.read_text(), str(rel))):
            for host in _addresses_in(node.value):
                seen += 1
                if host in allowed or host == "localhost" or (rel == can_transport[0] and host in can_transport[1]):
                    continue
                try:
                    ok = ipaddress.ip_address(host).is_loopback
                except ValueError:
                    ok = False
                if not ok:
                    bad.append(f"{rel}:{node.lineno}: {node.value!r}")
    assert seen >= 4, "the scan found no address at all: the patterns are broken"
    assert bad == []


def test_the_address_scan_notices_a_remote_default():
    assert _addresses_in('listen = ("tcp/0.0.0.0:7447",)') == ["0.0.0.0", "0.0.0.0"]
    assert _addresses_in("connect tcp/robot.lab:7447 and [::]") == ["robot.lab"]


def test_every_default_configuration_is_loopback_only():
    from dynamics_server.process import ServerConfig, build_parser, config_from_args
    from experiments.launch import LaunchOptions
    from servo_loop.process import ServoProcessConfig

    assert DEFAULT_LISTEN == ("tcp/127.0.0.1:0",)
    # no process runs unauthenticated unless told so in so many words
    for make in (ServerConfig, ServoProcessConfig, lambda: config_from_args(build_parser().parse_args([]))):
        with pytest.raises(OptionError, match="auth"):
            make()
    server = config_from_args(build_parser().parse_args(["--no-auth"]))
    servo = ServoProcessConfig(no_auth=True)
    for name, listen, connect in (("ServerConfig()", ServerConfig(no_auth=True).listen,
                                   ServerConfig(no_auth=True).connect),
                                  ("dynamics_server CLI", server.listen, server.connect),
                                  ("ServoProcessConfig()", servo.listen, servo.connect)):
        assert all(is_loopback_endpoint(e) for e in listen + connect), name
        settings = ZenohSettings(listen=tuple(listen), connect=tuple(connect))
        eff = effective_config(build_config(settings))
        assert policy_violations(eff) == [] and eff["scouting/multicast/enabled"] is False, name
    assert server.allow_remote is False and servo.allow_remote is False  # the configuration a bare CLI gives
    assert servo.auth_file is None and LaunchOptions().auth_file is None  # launch: fresh credentials per run
    eff = effective_config(build_config())  # what open_session() with no settings opens (the bench sink)
    assert eff["listen/endpoints"] == ["tcp/127.0.0.1:0"] and eff["connect/endpoints"] == []
    assert eff["scouting/multicast/enabled"] is False and eff["scouting/gossip/enabled"] is False
    assert eff["adminspace/permissions"] == {"read": True, "write": False}
