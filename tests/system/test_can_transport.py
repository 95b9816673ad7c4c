"""The project's CAN namespace for real (``servo_loop.fieldbus.transport``): created, carrying frames, confined.

These need root and ``ip``; each test makes a namespace of its own (``spmcantest-<pid>-<hex>``)
and removes it whatever happens. The processes stay in the root namespace; only the socket is
created inside (``setns`` by the opening thread), and a namespace with any interface besides
``lo`` is refused.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess

import pytest

from servo_loop.fieldbus import transport as T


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


def test_the_master_and_the_node_each_hear_only_the_other(netns):
    import can

    T.create_namespace(netns)
    spec = T.TransportSpec(netns=netns, port=43000 + secrets.randbelow(1000))
    master, node = T.open_bus(spec, side="master"), T.open_bus(spec, side="node")
    try:
        master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        m = node.recv(2.0)
        assert m is not None and m.arbitration_id == 0x080
        assert master.recv(0.05) is None  # a CAN controller does not report its own frames
        node.send(can.Message(arbitration_id=0x182, data=bytes(8), is_extended_id=False))
        m = master.recv(2.0)
        assert m is not None and m.arbitration_id == 0x182 and node.recv(0.05) is None
        assert master.sent_frames == {(0x080, 0): 1} and node.sent_frames == {(0x182, 8): 1}
    finally:
        master.shutdown()
        node.shutdown()
