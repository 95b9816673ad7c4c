"""The CAN transport (``servo_loop.fieldbus.transport``): the validated spec and the confinement rule (pure).

The real namespaces (created, used, refused with a veth in them) are tested in
``tests/system/test_can_transport.py``. CAN-over-IP traffic must never leave loopback or the
project's namespace: a ``udp_multicast`` bus is refused without a namespace, and in a
namespace with any interface besides ``lo``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from servo_loop.fieldbus import transport as T
from spm_model import OptionError, SetupError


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
    with pytest.raises(OptionError) as e:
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


def test_a_transport_that_cannot_be_set_up_is_a_setup_error():
    # spm prints a SetupError as one line and exits 2, before anything starts
    assert issubclass(T.TransportSetupError, SetupError)
    assert str(T.TransportSetupError("a\n b")) == "a b"


def test_not_root_is_one_clear_line(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    for call in (lambda: T.create_namespace("spm-can"),
                 lambda: T.open_bus(T.TransportSpec(netns="spm-can"))):
        with pytest.raises(T.TransportSetupError) as e:
            call()
        assert "not root" in str(e.value) and "\n" not in str(e.value)


def test_remote_relay_is_loopback_only():
    spec = T.TransportSpec.from_options({"interface": "remote", "channel": "ws://127.0.0.1:5555/"})
    argv = T.remote_server_argv(spec, "python")
    assert argv[argv.index("-H") + 1] == "127.0.0.1" and argv[argv.index("-p") + 1] == "5555"
    with pytest.raises(OptionError):
        T.remote_server_argv(T.TransportSpec(), "python")


def test_the_module_imports_without_python_can():
    # servo_loop must import without the fieldbus extra: no top-level ``import can`` / ``import canopen``
    src = Path(T.__file__).read_text()
    assert "\nimport can" not in src and "\nfrom can" not in src and "\nimport canopen" not in src
