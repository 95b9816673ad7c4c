"""Helpers shared by the ``test_security_*`` files: real processes, their sockets, certificates, intruders.

Every child process runs in its own process group (``start_new_session``); ``Procs`` kills
the groups it started at teardown (SIGTERM, then SIGKILL), so no test leaves one behind.
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import ipaddress
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from experiments.launch import Child

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
CONFIG_LOG_ENV = "SPM_ZENOH_CONFIG_LOG"


# --------------------------------------------------------------------------------------------- processes


def _die_with_parent(sig: int) -> None:
    """In the child before exec: get ``sig`` when the test process dies, even by SIGKILL (Linux ``PR_SET_PDEATHSIG``).

    The children run in process groups of their own (so that they can be killed as a group),
    which also takes them out of reach of whatever kills the test run; this takes them down with it.
    """
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(sig), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


class Proc(Child):
    """A child process in its own process group, its stdout JSON lines collected by a thread
    (``experiments.launch.Child``), that dies with the test process and fails the test loudly."""

    def __init__(self, argv: list[str], log_dir: Path, name: str, env: dict | None = None,
                 death_signal: int = signal.SIGKILL):
        super().__init__(name, argv, log_dir, env, stdin=subprocess.DEVNULL, cwd=ROOT,
                         preexec_fn=lambda: _die_with_parent(death_signal))
        self.argv = argv
        self.pid = self.p.pid

    def wait_event(self, event: str, timeout_s: float) -> dict:
        """The first ``{"event": event}`` line; fails the test (with the stderr tail) on timeout or exit."""
        d = super().wait_event(event, timeout_s)
        if d is None:
            raise AssertionError(f"{self.name}: no {event!r} line (exit code {self.p.poll()}); "
                                 f"stderr:\n{self.stderr()}")
        return d

    def stderr(self, tail: int = 3000) -> str:
        try:
            return self.err_path.read_text(errors="replace")[-tail:]
        except OSError:
            return ""

    def signal_group(self, sig) -> None:
        try:
            os.killpg(self.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def wait(self, timeout_s: float) -> int:
        return self.p.wait(timeout_s)

    def stop(self, grace_s: float = 10.0) -> int:
        """SIGTERM the group, wait, SIGKILL if needed; the exit code of the main process."""
        if self.p.poll() is None:
            self.signal_group(signal.SIGTERM)
        try:
            rc = self.p.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.signal_group(signal.SIGKILL)
            rc = self.p.wait(5.0)
        self.signal_group(signal.SIGKILL)  # stragglers of the group, if any
        self.err.close()
        return rc


class Procs:
    """Starts ``Proc``s and kills every one of their process groups at ``close()``."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.started: list[Proc] = []

    def start(self, argv, name, env=None, death_signal: int = signal.SIGKILL) -> Proc:
        """``death_signal``: what the child gets if the test process dies; SIGTERM for a launcher, so that
        it can stop its own children."""
        p = Proc(argv, self.log_dir, name, env, death_signal)
        self.started.append(p)
        return p

    def close(self):
        for p in self.started:
            try:
                p.stop(5.0)
            except Exception:  # noqa: BLE001 - keep killing the others
                p.signal_group(signal.SIGKILL)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def env_with(**extra) -> dict:
    env = dict(os.environ)
    env.update({k: str(v) for k, v in extra.items()})
    env.pop("ZENOH_CONFIG", None)
    return env


def server_argv(namespace: str, run_dir: Path, *, auth_file=None, listen=(), allow_remote=False,
                server_id="dynamics-server", run_id=None) -> list[str]:
    """A dynamics server's command line; without ``auth_file``, explicitly without credentials (``--no-auth``)."""
    argv = [PY, "-m", "dynamics_server", "--namespace", namespace, "--run-dir", str(run_dir),
            "--server-id", server_id]
    for ep in listen:
        argv += ["--listen", ep]
    argv += ["--auth-file", str(auth_file)] if auth_file else ["--no-auth"]
    if run_id is not None:
        argv += ["--run-id", str(run_id)]
    if allow_remote:
        argv += ["--allow-remote"]
    return argv


def write_servo_config(run_dir: Path, namespace: str, connect, *, duration_s: float, auth_file=None,
                       allow_remote=False, run_id=None) -> Path:
    """The servo's configuration (autostart); without ``auth_file``, explicitly without credentials."""
    from servo_loop.process import CONFIG_NAME, ServoProcessConfig
    from servo_loop.run_setup import RunConfig

    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = ServoProcessConfig(run=dataclasses.asdict(RunConfig(duration_s=duration_s)), autostart=True,
                             namespace=namespace, connect=tuple(connect),
                             auth_file=None if auth_file is None else str(auth_file), no_auth=auth_file is None,
                             allow_remote=allow_remote, start_timeout_s=60.0, run_id=run_id)
    (run_dir / CONFIG_NAME).write_text(cfg.to_json() + "\n")
    return run_dir


def servo_argv(run_dir: Path) -> list[str]:
    return [PY, "-m", "servo_loop", "--run-dir", str(run_dir)]


def read_config_log(path: Path) -> list[dict]:
    if not Path(path).exists():
        return []
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


# --------------------------------------------------------------------------------------------- sockets


def _hex_addr(s: str) -> tuple[str, int]:
    """``/proc/net/tcp`` address ``0100007F:1F90`` -> ``("127.0.0.1", 8080)`` (v4 and v6)."""
    h, port = s.split(":")
    raw = bytes.fromhex(h)
    if len(raw) == 4:
        ip = ipaddress.IPv4Address(raw[::-1])
    else:  # four little-endian 32-bit words
        ip = ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
        if ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
    return str(ip), int(port, 16)


_TCP_STATES = {"01": "ESTABLISHED", "02": "SYN_SENT", "03": "SYN_RECV", "04": "FIN_WAIT1", "05": "FIN_WAIT2",
               "06": "TIME_WAIT", "07": "CLOSE", "08": "CLOSE_WAIT", "09": "LAST_ACK", "0A": "LISTEN",
               "0B": "CLOSING"}


def process_sockets(pid: int) -> list[dict]:
    """Every TCP/UDP socket (v4, v6) the process holds open, read from ``/proc``.

    ``/proc/<pid>/net/*`` is the table of the process's own network namespace, so this also
    works for a process inside a test namespace. Each entry: ``proto``, ``state``, ``local``
    ``(ip, port)``, ``remote`` ``(ip, port)``.
    """
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) < 10 or f[9] not in inodes:
                continue
            out.append({"proto": proto.rstrip("6"), "state": _TCP_STATES.get(f[3], f[3]) if proto.startswith("tcp")
                        else "UDP", "local": _hex_addr(f[1]), "remote": _hex_addr(f[2])})
    return out


def is_loopback_ip(ip: str) -> bool:
    return ipaddress.ip_address(ip).is_loopback


# --------------------------------------------------------------------------------------------- credentials


def make_credentials(d: Path, tls=None) -> Path:
    """A run's credentials (``protocol.credentials``) in ``d``, with ``tls`` (a ``TlsSettings``) if given."""
    from protocol.credentials import create_credentials

    spec = None
    if tls is not None:
        spec = {"root_ca_certificate": tls.root_ca_certificate, "certificate": tls.certificate,
                "private_key": tls.private_key, "mutual": tls.mutual,
                "verify_name_on_connect": tls.verify_name_on_connect}
    return create_credentials(d, tls=spec)


def role_settings(creds: Path, role: str, endpoints, namespace: str | None = None, **fields):
    """A client session's settings for ``role`` of the run whose credentials are ``creds`` (a leaked file)."""
    from protocol.zenoh_config import secure_settings

    return secure_settings(creds, role=role, namespace=namespace, listen=(), connect=tuple(endpoints), **fields)


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def make_pki(d: Path, name: str = "ca", ips=("127.0.0.1",)):
    """A CA and one node certificate signed by it (IP SANs ``ips``, serverAuth+clientAuth), PEM files in ``d``."""
    from protocol.zenoh_config import TlsSettings

    d.mkdir(parents=True, exist_ok=True)
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", f"/CN={name}", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr", "-subj", "/CN=node",
             cwd=d)
    san = ",".join([f"IP:{ip}" for ip in ips] + ["DNS:localhost"])
    (d / "node.ext").write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                                "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
             "node.pem", "-days", "2", "-extfile", "node.ext", cwd=d)
    return TlsSettings(str(d / "ca.pem"), str(d / "node.pem"), str(d / "node.key"))


# --------------------------------------------------------------------------------------------- intruders


@functools.lru_cache(maxsize=1)
def _model():
    from spm_model import PlatformModel

    return PlatformModel()


def forged_snapshot(run_id: int, seq: int, server_id: str) -> bytes:
    """A well-formed snapshot for ``run_id`` that the servo's gate would accept if it ever arrived."""
    from protocol.codec import encode
    from protocol.messages import DynamicsSnapshot
    s = DynamicsSnapshot.empty()
    now = time.monotonic_ns()
    s.run_id, s.seq, s.state_seq, s.state_sample_time_ns = run_id, seq, 0, now
    s.compute_start_ns = s.compute_end_ns = s.publish_time_ns = now
    s.pose[:] = _model().home
    s.M = np.diag([80.0, 80, 80, 9, 9, 12])
    s.fk_converged, s.server_id = True, server_id
    return encode(s)


class Publisher(threading.Thread):
    """Publishes ``make(k)`` on ``key`` from ``session`` every ``period_s`` until ``stop()``."""

    def __init__(self, session, key, make, period_s=0.005):
        super().__init__(daemon=True)
        import zenoh

        self.pub = session.declare_publisher(key, express=True, priority=zenoh.Priority.REAL_TIME,
                                             congestion_control=zenoh.CongestionControl.DROP)
        self.make, self.period_s = make, period_s
        self._halt = threading.Event()
        self.sent = 0
        self.errors = 0

    def run(self):
        k = 0
        while not self._halt.is_set():
            payload = self.make(k)
            if payload is not None:
                try:
                    self.pub.put(payload)
                    self.sent += 1
                except Exception:  # noqa: BLE001
                    self.errors += 1
                k += 1
            self._halt.wait(self.period_s)

    def stop(self):
        """Never raises (it runs in clean-ups)."""
        self._halt.set()
        try:
            if self.is_alive() or self.ident is not None:
                self.join(5.0)
            self.pub.undeclare()
        except Exception:  # noqa: BLE001
            pass


def forged_state(run_id: int, seq: int) -> bytes:
    """A well-formed servo state (the platform at home, at rest) that the dynamics server would serve."""
    from protocol.codec import encode
    from protocol.messages import ServoState
    m = _model()
    return encode(ServoState(run_id, seq, time.monotonic_ns(), np.array(m.ik(m.home).lengths_m, float), np.zeros(6),
                             8, 0x27))

