"""The servo <-> dynamics-server protocol: typed messages, strict msgpack codec, keys, gate, Zenoh configs.

Modules: ``messages`` (the dataclasses), ``codec`` (``encode`` and the strict decoders,
``DecodeError``), ``keys`` (key expressions under a namespace), ``gate`` (``SnapshotGate``,
the servo's acceptance filter) and ``zenoh_config`` (the only place that builds Zenoh
configurations and opens sessions). ``docs/protocol.md`` is the specification. Imports only
``spm_model`` of the project's packages. ``link`` declares the servo's side of the contract
(``DynamicsLink``).

The names below load on first use (PEP 562): importing ``protocol.keys`` does not import zenoh.
"""

from __future__ import annotations

from spm_model.lazy import lazy_exports

_NAMES = {
    "codec": ("DECODE_REASONS", "MAX_PAYLOAD_BYTES", "SPD_REL_TOL", "CodecError", "DecodeError", "EncodeError", "decode",
              "decode_any", "decode_control", "decode_servo_state", "decode_snapshot", "decode_snapshot_into",
              "decode_telemetry", "encode", "warm_up"),
    "gate": ("GATE_REASONS", "REJECTION_REASONS", "SnapshotGate"),
    "keys": ("DEFAULT_NAMESPACE", "Keys", "validate_namespace"),
    "link": ("DynamicsLink", "NullLink"),
    "messages": ("COMMANDS", "DYNAMICS_STATUSES", "MESSAGE_TYPES", "DynamicsSnapshot", "RunControl", "ServoState",
                 "Telemetry", "new_run_id"),
    "zenoh_config": ("EndpointDiscoveryError", "TlsSettings", "UserPassword", "ZenohSettings", "build_config",
                     "effective_config", "is_loopback_endpoint", "listening_endpoints", "open_session",
                     "parse_endpoint", "policy_violations", "write_usrpwd_dictionary"),
}
_WHERE = {name: mod for mod, names in _NAMES.items() for name in names}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _WHERE)
