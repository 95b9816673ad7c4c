"""The CAN transport (``servo_loop.fieldbus.transport``): the validated spec, the namespace, the confinement check.

The pure parts (the spec, ``confinement_problem``) run everywhere. The namespace tests need
root and ``ip``; they make namespaces of their own (``spmcantest-<pid>-<hex>``) and remove them
whatever happens. CAN-over-IP traffic must never leave loopback or such a namespace: a
``udp_multicast`` bus is refused without a namespace, and in a namespace with any interface
besides ``lo``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from pathlib import Path

import pytest

from servo_loop.fieldbus import transport as T
from spm_model import ParameterError


# ---------------------------------------------------------------------------------------------- the spec
def test_defaults_are_udp_multicast_in_the_project_namespace_at_1_mbit():
    s = T.TransportSpec()
    assert (s.interface, s.channel, s.bitrate_bps, s.netns) == ("udp_multicast", "239.74.163.2", 1_000_000, "spm-can")
    assert T.TransportSpec.from_options({}) == s
    assert T.TransportSpec.from_options(s.to_options()) == s


@pytest.mark.parametrize("opts, name", [
    ({"interface": "vcan"}, "interface"),
    ({"bitrate": "999"}, "bitrate"),
    ({"bitrate": "fast"}, "bitrate"),
    ({"channel": "10.0.0.1"}, "channel"),            # not a multicast group
    ({"channel": "ff15::1"}, "channel"),             # IPv6: no route is made for it
    ({"channel": "not-an-address"}, "channel"),
    ({"netns": "none"}, "netns"),                    # udp_multicast outside a namespace
    ({"netns": "a/b"}, "netns"),
    ({"port": "80"}, "port"),
    ({"interface": "remote", "channel": "ws://10.1.2.3:5000/"}, "channel"),  # not loopback
    ({"interface": "remote", "channel": "http://127.0.0.1:5000/"}, "channel"),
    ({"interface": "remote", "channel": "ws://127.0.0.1/"}, "channel"),     # no port
    ({"interface": "remote", "netns": "x"}, "netns"),
    ({"interface": "socketcan", "channel": "can 0"}, "channel"),
    ({"interface": "virtual", "netns": "x"}, "netns"),
])
def test_bad_options_raise_a_parameter_error_naming_the_option(opts, name):
    with pytest.raises(ParameterError) as e:
        T.TransportSpec.from_options(opts)
    assert e.value.name == name
    assert "\n" not in str(e.value)


def test_the_other_interfaces_take_their_own_defaults():
    assert T.TransportSpec.from_options({"interface": "socketcan"}) == T.TransportSpec("socketcan", "can0", netns=None)
    r = T.TransportSpec.from_options({"interface": "remote", "channel": "ws://localhost:5000/"})
    assert r.netns is None
    assert T.TransportSpec.from_options({"interface": "virtual"}).channel == "spm"


# ---------------------------------------------------------------------------------------------- confinement
def test_confinement_is_a_separate_namespace_with_lo_only():
    assert T.confinement_problem(["lo"], 2, 1) is None
    assert "own network namespace" in T.confinement_problem(["lo"], 1, 1)
    assert "eth0" in T.confinement_problem(["lo", "eth0"], 2, 1)
    assert "loopback" in T.confinement_problem([], 2, 1)


def test_not_root_is_one_clear_line(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    for call in (lambda: T.create_namespace("spm-can"),
                 lambda: T.open_bus(T.TransportSpec(netns="spm-can"))):
        with pytest.raises(T.TransportSetupError) as e:
            call()
        assert "not root" in str(e.value) and "\n" not in str(e.value)


# ---------------------------------------------------------------------------------------------- real namespaces
def _needs_root():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 to create network namespaces")


@pytest.fixture
def netns():
    _needs_root()
    name = f"spmcantest-{os.getpid()}-{secrets.token_hex(2)}"
    try:
        yield name
    finally:
        T.remove_namespace(name)
        assert not T.namespace_exists(name)


def test_a_udp_multicast_bus_needs_its_namespace_to_exist(netns):
    with pytest.raises(T.TransportSetupError, match="does not exist"):
        T.open_bus(T.TransportSpec(netns=netns))


@pytest.mark.slow
def test_frames_flow_inside_the_namespace_and_the_process_stays_outside(netns):
    import can

    home = os.readlink("/proc/thread-self/ns/net")
    assert T.create_namespace(netns) is True
    assert T.create_namespace(netns) is False  # already there and confined: reused
    assert T.namespace_interfaces(netns) == ["lo"]
    spec = T.TransportSpec(netns=netns, port=43000 + secrets.randbelow(1000))
    a, b = T.open_bus(spec), T.open_bus(spec)
    try:
        assert os.readlink("/proc/thread-self/ns/net") == home  # the thread came back
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        m = b.recv(2.0)
        assert m is not None and m.arbitration_id == 0x080
        # the socket is in the namespace: its inode differs from this process's namespace
        ns_ino = os.stat(f"/run/netns/{netns}").st_ino
        sock_ns = subprocess.run(["ip", "netns", "identify", str(os.getpid())], capture_output=True, text=True)
        assert sock_ns.stdout.strip() != netns  # the process itself is not inside it
        assert ns_ino != os.stat("/proc/thread-self/ns/net").st_ino
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.slow
def test_a_namespace_with_another_interface_is_refused(netns):
    T.create_namespace(netns)
    veth = f"spv{secrets.token_hex(3)}"
    r = subprocess.run(["ip", "link", "add", veth, "type", "veth", "peer", "name", veth + "b", "netns", netns],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot make a veth pair here: {r.stderr.strip()}")
    try:
        with pytest.raises(T.TransportSetupError) as e:
            T.open_bus(T.TransportSpec(netns=netns))
        assert "refusing udp_multicast" in str(e.value) and veth + "b" in str(e.value)
        with pytest.raises(T.TransportSetupError, match="interfaces other than lo"):
            T.create_namespace(netns)
    finally:
        subprocess.run(["ip", "link", "del", veth], capture_output=True)  # removes both ends
    assert T.namespace_exists(netns)  # create_namespace did not make it, so it did not remove it


def test_remote_relay_is_loopback_only():
    spec = T.TransportSpec.from_options({"interface": "remote", "channel": "ws://127.0.0.1:5555/"})
    argv = T.remote_server_argv(spec, "python")
    assert argv[argv.index("-H") + 1] == "127.0.0.1" and argv[argv.index("-p") + 1] == "5555"
    with pytest.raises(ParameterError):
        T.remote_server_argv(T.TransportSpec(), "python")


def test_the_module_imports_without_python_can():
    # servo_loop must import without the fieldbus extra: no top-level ``import can`` / ``import canopen``
    src = Path(T.__file__).read_text()
    assert "\nimport can" not in src and "\nfrom can" not in src and "\nimport canopen" not in src
