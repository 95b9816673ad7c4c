"""The CAN transport: a typed, validated bus specification, the project's own network namespace, the python-can bus.

Four python-can interfaces are supported:

* ``udp_multicast`` (the default on a machine without ``vcan``): CAN frames as UDP multicast
  datagrams. Its sockets are only ever created inside a network namespace the project made
  itself, whose only interface is ``lo`` (up, multicast on, ``224.0.0.0/4`` routed to it), so
  the traffic cannot leave the machine. The namespace is entered by the creating *thread* only
  (``setns``) for the time it takes to open the socket, then left again: the processes stay in
  the root namespace (zenoh keeps its loopback there) while their CAN sockets live in the
  namespace. Needs root (``CAP_SYS_ADMIN``).
* ``socketcan``: Linux SocketCAN, a real ``can0`` or a ``vcan`` where the kernel has it.
* ``remote``: python-can-remote, a relay server on loopback (``ws://127.0.0.1:PORT/``).
* ``virtual``: python-can's in-process bus (one process only: unit tests).

``TransportSpec.from_options`` parses the drive's ``--drive-option`` strings; bad values raise
``spm_model.OptionError`` (named by the option's key) before anything starts, and a transport that cannot be set up
(not root, ``ip`` failing, a namespace that is not confined) raises :class:`TransportSetupError`
with a one-line message.
"""

from __future__ import annotations

import contextlib
import ctypes
import ipaddress
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from typing import Mapping
from urllib.parse import urlsplit

from spm_model import OptionError, SetupError

INTERFACES = ("udp_multicast", "socketcan", "remote", "virtual")
BITRATES_BPS = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)  # CiA 301 bit timing table
DEFAULT_INTERFACE = "udp_multicast"
DEFAULT_GROUP = "239.74.163.2"  # an administratively scoped IPv4 group (python-can's default)
DEFAULT_UDP_PORT = 43113
DEFAULT_NETNS = "spm-can"
#: The prefix of the namespaces a run or a conformance rig creates for itself: ``spmcan-<pid>-<hex>``
RUN_NS_PREFIX = "spmcan-"
DEFAULT_CHANNELS = {"udp_multicast": DEFAULT_GROUP, "socketcan": "can0", "remote": "ws://127.0.0.1:54701/",
                    "virtual": "spm"}
MULTICAST_ROUTE = "224.0.0.0/4"
_NETNS_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,39}$")
_IFNAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,14}$")
_CLONE_NEWNET = 0x40000000
_IP_TIMEOUT_S = 10.0


class TransportSetupError(SetupError):
    """The transport cannot be set up here (not root, ``ip`` failed, a namespace not confined); one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


# ====================================================================== the specification
@dataclass(frozen=True)
class TransportSpec:
    """Where the CAN frames go: interface, channel, bit rate and (udp_multicast) the namespace.

    Parameters
    ----------
    interface : str
        One of :data:`INTERFACES`.
    channel : str
        ``udp_multicast``: an IPv4 multicast group; ``socketcan``: an interface name (``can0``);
        ``remote``: ``ws://HOST:PORT/`` with a loopback HOST; ``virtual``: any short name.
    bitrate_bps : int
        The bus bit rate (bit/s), one of the CiA 301 rates; the emulated buses do not enforce it,
        but the bus budget and a real ``socketcan`` interface do.
    netns : str or None
        The project's network namespace (``udp_multicast`` requires one; ``socketcan`` may use one,
        for a ``vcan`` moved into it); None elsewhere.
    port : int
        The UDP port (``udp_multicast`` only).
    """

    interface: str = DEFAULT_INTERFACE
    channel: str = DEFAULT_GROUP
    bitrate_bps: int = 1_000_000
    netns: str | None = DEFAULT_NETNS
    port: int = DEFAULT_UDP_PORT

    def __post_init__(self):
        if self.interface not in INTERFACES:
            raise OptionError("interface", self.interface, f"must be one of {', '.join(INTERFACES)}")
        if isinstance(self.bitrate_bps, bool) or self.bitrate_bps not in BITRATES_BPS:
            raise OptionError("bitrate", self.bitrate_bps,
                                 f"must be a CiA 301 bit rate in bit/s: {', '.join(map(str, BITRATES_BPS))}")
        if not isinstance(self.channel, str) or not self.channel:
            raise OptionError("channel", self.channel, "must be a non-empty string")
        if self.netns is not None and not (isinstance(self.netns, str) and _NETNS_RE.match(self.netns)):
            raise OptionError("netns", self.netns, "must be a namespace name of letters, digits, '_', '.', '-' "
                                                      "(at most 40 characters)")
        getattr(self, f"_check_{self.interface}")()

    def _check_udp_multicast(self):
        try:
            addr = ipaddress.ip_address(self.channel)
        except ValueError:
            raise OptionError("channel", self.channel, "must be an IPv4 multicast group for udp_multicast "
                                                          f"(e.g. {DEFAULT_GROUP})") from None
        if addr.version != 4 or not addr.is_multicast:
            raise OptionError("channel", self.channel, "must be an IPv4 multicast group (224.0.0.0/4) for "
                                                          f"udp_multicast (e.g. {DEFAULT_GROUP})")
        if self.netns is None:
            raise OptionError("netns", "none", "udp_multicast needs the project's own network namespace "
                                                      f"(e.g. {DEFAULT_NETNS}): its traffic never leaves it")
        if isinstance(self.port, bool) or not (isinstance(self.port, int) and 1024 <= self.port <= 65534):
            raise OptionError("port", self.port, "must be a UDP port in [1024, 65534] (the node answers on port + 1)")

    def _check_socketcan(self):
        if not _IFNAME_RE.match(self.channel):
            raise OptionError("channel", self.channel, "must be a SocketCAN interface name (e.g. can0, vcan0)")

    def _check_remote(self):
        parts = urlsplit(self.channel)
        try:
            port = parts.port
        except ValueError:
            port = None
        if parts.scheme != "ws" or not parts.hostname or port is None:
            raise OptionError("channel", self.channel, "must be ws://127.0.0.1:PORT/ for remote")
        if not _is_loopback_host(parts.hostname):
            raise OptionError("channel", self.channel, "must name a loopback host (127.0.0.1, ::1, localhost): "
                                                          "CAN-over-IP traffic never leaves the machine")
        if self.netns is not None:
            raise OptionError("netns", self.netns, "is only for udp_multicast and socketcan")

    def _check_virtual(self):
        if len(self.channel) > 40:
            raise OptionError("channel", self.channel, "must be a short name (at most 40 characters)")
        if self.netns is not None:
            raise OptionError("netns", self.netns, "is only for udp_multicast and socketcan")

    # ------------------------------------------------------------ from strings
    @classmethod
    def from_options(cls, options: Mapping[str, str]) -> "TransportSpec":
        """Parse ``interface``, ``channel``, ``bitrate`` (bit/s), ``netns`` (``none`` for none), ``port``.

        Missing keys take the interface's defaults (the channel of :data:`DEFAULT_CHANNELS`; the
        namespace :data:`DEFAULT_NETNS` for udp_multicast only).
        """
        interface = str(options.get("interface", DEFAULT_INTERFACE))
        if interface not in INTERFACES:
            raise OptionError("interface", interface, f"must be one of {', '.join(INTERFACES)}")
        channel = str(options.get("channel", DEFAULT_CHANNELS[interface]))
        bitrate = _int_option("bitrate", options.get("bitrate", "1000000"))
        port = _int_option("port", options.get("port", str(DEFAULT_UDP_PORT)))
        raw_ns = options.get("netns", DEFAULT_NETNS if interface == "udp_multicast" else "none")
        netns = None if str(raw_ns).lower() in ("", "none") else str(raw_ns)
        return cls(interface=interface, channel=channel, bitrate_bps=bitrate, netns=netns, port=port)

    def to_options(self) -> dict[str, str]:
        """The inverse of :meth:`from_options` (for a child process's command line)."""
        return {"interface": self.interface, "channel": self.channel, "bitrate": str(self.bitrate_bps),
                "netns": self.netns or "none", "port": str(self.port)}

    def describe(self) -> str:
        where = f" in netns {self.netns}" if self.netns else ""
        return f"{self.interface} {self.channel}{where} at {self.bitrate_bps} bit/s"


def _int_option(name: str, text) -> int:
    try:
        return int(str(text), 0)
    except ValueError:
        raise OptionError(name, text, "must be an integer") from None


def _is_loopback_host(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ====================================================================== the project's namespace
def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    if shutil.which("ip") is None:
        raise TransportSetupError("cannot set up the CAN namespace: the 'ip' command (iproute2) is not installed")
    try:
        r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=_IP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise TransportSetupError(f"cannot set up the CAN namespace: 'ip {' '.join(args)}' timed out") from None
    if check and r.returncode != 0:
        msg = (r.stderr or r.stdout).strip().splitlines()
        raise TransportSetupError(f"cannot set up the CAN namespace: 'ip {' '.join(args)}' failed: "
                                  f"{msg[0] if msg else 'exit ' + str(r.returncode)}")
    return r


def _require_root(what: str) -> None:
    if os.geteuid() != 0:
        raise TransportSetupError(f"cannot {what}: not root (network namespaces need CAP_SYS_ADMIN); run as root, "
                                  "or use interface=socketcan or interface=remote")


def require_namespace_tools(what: str) -> None:
    """Root and ``ip``, or a one-line :class:`TransportSetupError` saying which is missing (checked before a run)."""
    _require_root(what)
    if shutil.which("ip") is None:
        raise TransportSetupError(f"cannot {what}: the 'ip' command (iproute2) is not installed")


def namespace_exists(name: str) -> bool:
    return os.path.exists(f"/run/netns/{name}")


def create_namespace(name: str) -> bool:
    """Create the project's CAN namespace ``name`` (``lo`` up, multicast on, the multicast route); idempotent.

    Returns True when this call created it (so the caller removes it), False when it was
    already there and confined (:func:`confinement_problem` is None). Raises
    :class:`TransportSetupError` otherwise.
    """
    TransportSpec(netns=name)  # validates the name
    _require_root(f"create network namespace {name}")
    created = False
    if not namespace_exists(name):
        _ip("netns", "add", name)
        created = True
    try:
        _ip("-n", name, "link", "set", "lo", "up")
        _ip("-n", name, "link", "set", "lo", "multicast", "on")
        routes = _ip("-n", name, "-4", "route", "show", MULTICAST_ROUTE).stdout
        if "dev lo" not in routes:
            _ip("-n", name, "route", "add", MULTICAST_ROUTE, "dev", "lo")
        problem = confinement_problem(namespace_interfaces(name), _ns_inode(f"/run/netns/{name}"), _home_inode())
        if problem:
            raise TransportSetupError(f"network namespace {name} cannot carry CAN over UDP: {problem}")
    except BaseException:
        if created:
            remove_namespace(name)
        raise
    return created


def remove_namespace(name: str) -> None:
    """Remove the namespace ``name`` (a no-op when it is not there). Processes inside are the caller's to end."""
    if namespace_exists(name):
        _ip("netns", "del", name, check=False)


def remove_stale_namespaces() -> None:
    """Namespaces ``spmcan-<pid>-<hex>`` whose creating process is gone (killed before it could remove them)."""
    if not os.path.isdir("/run/netns"):
        return
    for name in os.listdir("/run/netns"):
        parts = name[len(RUN_NS_PREFIX):].split("-")
        if name.startswith(RUN_NS_PREFIX) and len(parts) == 2 and parts[0].isdigit() \
                and not os.path.exists(f"/proc/{parts[0]}"):
            remove_namespace(name)


def stop_process_group(p: subprocess.Popen, wait_s: float = 3.0) -> None:
    """Wait up to ``wait_s`` for a process (a node, a bench side) to end, then SIGTERM its group, then SIGKILL it."""
    import signal

    try:
        p.wait(wait_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(3.0)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def namespace_interfaces(name: str) -> list[str]:
    """The network interfaces inside namespace ``name`` (``ip -n NAME -o link show``)."""
    out = _ip("-n", name, "-o", "link", "show").stdout
    names = []
    for line in out.splitlines():
        parts = line.split(":", 2)
        if len(parts) >= 2:
            names.append(parts[1].strip().split("@")[0])
    return names


def namespace_pids(name: str) -> list[int]:
    """The processes inside namespace ``name`` (``ip netns pids``); [] when it does not exist."""
    if not namespace_exists(name):
        return []
    return [int(p) for p in _ip("netns", "pids", name, check=False).stdout.split() if p.isdigit()]


def confinement_problem(interfaces: list[str], ns_inode: int, home_inode: int) -> str | None:
    """Why a namespace could let CAN-over-IP traffic out (None when it cannot): pure, tested.

    Confined means: not the namespace the process works in (``home_inode``, where the machine's
    interfaces are), and ``lo`` its only interface.
    """
    if ns_inode == home_inode:
        return "it is the process's own network namespace, not a separate one"
    others = [i for i in interfaces if i != "lo"]
    if others:
        return f"it has interfaces other than lo ({', '.join(others)}), so traffic could leave it"
    if "lo" not in interfaces:
        return "it has no loopback interface"
    return None


def _ns_inode(path: str) -> int:
    return os.stat(path).st_ino


def _home_inode() -> int:
    """The network namespace this thread is in now (before any ``setns``): the one traffic must not reach."""
    return _ns_inode("/proc/thread-self/ns/net")


_libc = None


def _setns(fd: int) -> None:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
    if _libc.setns(fd, _CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


@contextlib.contextmanager
def inside_namespace(name: str):
    """Run the body with *this thread* in network namespace ``name``; sockets made there stay there."""
    _require_root(f"enter network namespace {name}")
    if not namespace_exists(name):
        raise TransportSetupError(f"cannot enter network namespace {name}: it does not exist "
                                  f"(create it first: create_namespace)")
    here = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        target = os.open(f"/run/netns/{name}", os.O_RDONLY)
        try:
            try:
                _setns(target)
            except OSError as e:
                raise TransportSetupError(f"cannot enter network namespace {name}: {e.strerror}") from None
            try:
                yield
            finally:
                _setns(here)
        finally:
            os.close(target)
    finally:
        os.close(here)


# ====================================================================== the bus
SIDES = ("master", "node")
_DUPLEX = None


def _duplex_bus_class():
    """``DuplexBus``: two python-can udp_multicast buses, one to send on and one to receive from (made once)."""
    global _DUPLEX
    if _DUPLEX is None:
        import can

        class DuplexBus(can.BusABC):
            """Sends on one udp_multicast port and receives on the other; python-can frames both.

            On one multicast port every socket of the group gets every frame, its own too: the
            master's receive thread took each of its own SYNCs and RPDOs back, under the GIL, at
            ~50 us a frame (measured 2026-12-16). With the directions on two ports each side hears
            only the other's frames, as a CAN controller does not report its own.
            """

            def __init__(self, tx, rx, channel):
                self._tx, self._rx = tx, rx
                self.channel_info = f"udp_multicast duplex {channel}"
                self.sent_frames: dict[tuple[int, int], int] = {}  # (COB-ID, DLC) -> frames sent: the other half
                super().__init__(channel=channel)

            def send(self, msg, timeout=None):
                self._tx.send(msg, timeout)
                key = (msg.arbitration_id, msg.dlc)
                self.sent_frames[key] = self.sent_frames.get(key, 0) + 1

            def _recv_internal(self, timeout):
                return self._rx._recv_internal(timeout)

            def fileno(self):
                return self._rx.fileno()

            def shutdown(self):
                super().shutdown()
                self._tx.shutdown()
                self._rx.shutdown()

        _DUPLEX = DuplexBus
    return _DUPLEX


def open_bus(spec: TransportSpec, side: str | None = None, **kwargs):
    """A python-can bus for ``spec`` (``can`` imported here, so ``servo_loop`` needs no extra).

    ``udp_multicast``: the socket is created inside ``spec.netns``, which must exist and be
    confined (:func:`confinement_problem`), and this is checked from inside it as well. With a
    ``side`` (``master`` or ``node``) the two directions use two ports: the master sends on
    ``port`` and receives on ``port + 1``, the node the other way round (:func:`_duplex_bus_class`);
    without one (a bus monitor, a benchmark) one socket sends and receives on ``port``. Raises
    :class:`TransportSetupError` when it cannot be set up.
    """
    if side is not None and side not in SIDES:
        raise OptionError("side", side, f"must be one of {', '.join(SIDES)} or None")
    try:
        import can
    except ImportError:
        raise TransportSetupError("cannot open a CAN bus: python-can is not installed "
                                  "(pip install 'stewart-rt[fieldbus]')") from None
    if spec.interface == "udp_multicast":
        name = spec.netns
        _require_root(f"open udp_multicast in network namespace {name}")
        if not namespace_exists(name):
            raise TransportSetupError(f"cannot open udp_multicast: network namespace {name} does not exist "
                                      f"(create it first: create_namespace)")
        home = _home_inode()
        interfaces = namespace_interfaces(name)
        with inside_namespace(name):
            problem = confinement_problem(interfaces, _ns_inode("/proc/thread-self/ns/net"), home)
            if problem:
                raise TransportSetupError(f"refusing udp_multicast in network namespace {name}: {problem}")
            try:
                if side is None:
                    return can.Bus(interface="udp_multicast", channel=spec.channel, port=spec.port, fd=False,
                                   **kwargs)
                ports = (spec.port, spec.port + 1) if side == "master" else (spec.port + 1, spec.port)
                tx = can.Bus(interface="udp_multicast", channel=spec.channel, port=ports[0], fd=False, **kwargs)
                try:
                    rx = can.Bus(interface="udp_multicast", channel=spec.channel, port=ports[1], fd=False, **kwargs)
                except BaseException:
                    tx.shutdown()
                    raise
                return _duplex_bus_class()(tx, rx, spec.channel)
            except (OSError, can.CanError) as e:
                raise TransportSetupError(f"cannot open udp_multicast {spec.channel} in {name}: {e}") from None
    try:
        if spec.interface == "socketcan":
            if spec.netns:
                with inside_namespace(spec.netns):
                    return can.Bus(interface="socketcan", channel=spec.channel, **kwargs)
            return can.Bus(interface="socketcan", channel=spec.channel, **kwargs)
        if spec.interface == "remote":
            return can.Bus(interface="remote", channel=spec.channel, bitrate=spec.bitrate_bps, **kwargs)
        return can.Bus(interface="virtual", channel=spec.channel, **kwargs)
    except (OSError, can.CanError, ImportError) as e:
        raise TransportSetupError(f"cannot open CAN bus {spec.describe()}: {e}") from None


def remote_server_argv(spec: TransportSpec, python: str) -> list[str]:
    """The command line of a python-can-remote relay for ``spec`` (loopback only; a virtual bus inside)."""
    if spec.interface != "remote":
        raise OptionError("interface", spec.interface, "a relay server is only for interface=remote")
    parts = urlsplit(spec.channel)
    return [python, "-m", "can_remote", "-i", "virtual", "-c", "spm-relay", "-H", parts.hostname, "-p",
            str(parts.port)]
