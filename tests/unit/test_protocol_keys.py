"""Key expressions: one validated namespace, canonical zenoh key expressions, no wildcards."""

from __future__ import annotations

import pytest
import zenoh

from protocol.keys import Keys, validate_namespace
from spm_model import OptionError

NAMES = ("servo_state", "snapshot", "telemetry", "control", "alive_servo", "alive_dynamics")


def test_default_namespace_keys():
    k = Keys()
    assert k.namespace == "spm"
    assert k.servo_state == "spm/servo/state"
    assert k.snapshot == "spm/dynamics/snapshot"
    assert k.telemetry == "spm/servo/telemetry"
    assert k.control == "spm/control"
    assert k.alive_servo == "spm/alive/servo"
    assert k.alive_dynamics == "spm/alive/dynamics"


@pytest.mark.parametrize("ns", ["spm", "lab2/rig-1", "a.b_c/D9", "x" * 100])
def test_keys_are_distinct_canonical_key_expressions(ns):
    k = Keys(ns)
    keys = [getattr(k, n) for n in NAMES]
    assert len(set(keys)) == len(keys)
    for key in keys:
        assert key.startswith(ns + "/")
        assert str(zenoh.KeyExpr(key)) == key
        assert not any(c in key for c in "*$?#@")
        assert zenoh.KeyExpr(k.everything).includes(zenoh.KeyExpr(key))
    assert zenoh.KeyExpr(k.alive_any).includes(zenoh.KeyExpr(k.alive_servo))
    assert zenoh.KeyExpr(k.alive_any).includes(zenoh.KeyExpr(k.alive_dynamics))


def test_namespaces_do_not_overlap():
    a, b = Keys("spm"), Keys("spm2")
    assert not zenoh.KeyExpr(a.everything).intersects(zenoh.KeyExpr(b.snapshot))


@pytest.mark.parametrize("ns", ["", "*", "spm/*", "spm/**", "a$*b", "spm/", "/spm", "a//b", "spm?x", "spm#x",
                                "@/spm", "sp m", "spé", "x" * 101, None, 3, b"spm"])
def test_invalid_namespace_raises_an_option_error_naming_namespace(ns):
    with pytest.raises(OptionError) as ei:
        Keys(ns)
    assert ei.value.name == "namespace"
    assert "namespace" in str(ei.value)
    with pytest.raises(OptionError):
        validate_namespace(ns)
