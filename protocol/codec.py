"""Strict msgpack encoding and decoding of the protocol messages, with one typed decode error.

Wire format (``docs/protocol.md`` has the field tables): one msgpack map per message with
short string keys, plus ``"schema"`` (the message's schema name) and ``"v"`` (its integer
version). Arrays travel as msgpack ``bin`` holding raw little-endian float64 values in C
order; their shapes are implied by the schema.

Decoding is strict and total: every problem with a payload raises ``DecodeError`` (a
``ValueError``) whose ``reason`` is one of ``DECODE_REASONS`` and whose message names the
field; no other exception escapes a decoder. The size limit is checked before any unpacking.
Encoding converts each field to its wire form and then applies the very same rules
(``_check_wire`` over the one table ``_SPECS``), raising ``EncodeError`` (also a
``ValueError``, with the same reason codes), so that a sender never emits what a receiver
would reject. ``decode_snapshot_into`` fills a preallocated snapshot without allocating any
numpy array (the servo's gate uses it for every received snapshot).

The two calls of the servo's every tick have compiled fast paths over the same table
(``protocol.wire_kernels``): ``decode_snapshot_into`` first offers the payload to a numba
recogniser of canonical, valid snapshots, and whatever it declines (anything not in the form
this encoder emits, and every invalid payload) goes through the general decoder, which
accepts or rejects it exactly as before; ``ServoStateEncoder`` writes the servo state's bytes
in one compiled call. The tests check that the fast path takes only what the general decoder
accepts, decoded to the same message, and that the encoder's bytes are ``encode``'s.

Call ``warm_up()`` once at start-up, before any real-time loop: it compiles (or loads from
numba's cache) the finiteness and SPD checks so the first real decode does not pay for it.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import sys
import threading
from typing import Any, TypeVar

import msgpack
import numpy as np
from numba import njit

from spm_model.errors import SpmError
from spm_model.linalg import is_symmetric_positive_definite

from . import wire_kernels as _wk

from .messages import (COMMANDS, CONTROLLER_MAX_CHARS, DRIVE_STATE_MAX, DRIVE_STATUS_MAX, DYNAMICS_STATUSES,
                       REASON_MAX_CHARS, REJECTED_KEY_MAX_CHARS, REJECTED_MAX_ENTRIES, SERVER_ID_MAX_CHARS,
                       SUPERVISOR_MAX_CHARS, DynamicsSnapshot, RunControl, ServoState, Telemetry)

__all__ = [
    "DECODE_REASONS", "CodecError", "DecodeError", "EncodeError", "MAX_PAYLOAD_BYTES", "SPD_REL_TOL", "decode",
    "decode_any", "decode_control", "decode_servo_state", "decode_snapshot", "decode_snapshot_into",
    "decode_telemetry", "encode", "warm_up",
]

#: The closed set of ``DecodeError.reason`` / ``EncodeError.reason`` codes.
DECODE_REASONS = frozenset({
    "too_large",      # payload longer than the schema's limit (checked before unpacking)
    "malformed",      # not bytes, not msgpack, trailing bytes, or not a map at the top level
    "wrong_schema",   # "schema" missing, not a string, or not the expected schema name
    "wrong_version",  # "v" missing, not an int, or not the version this code speaks
    "missing_field",  # a field of the schema is absent
    "unknown_field",  # a key the schema does not define
    "wrong_type",     # a field has the wrong msgpack type (bool is not an int, int is not a float)
    "wrong_shape",    # an array's byte length does not match its shape
    "non_finite",     # NaN or +-inf in an array or a float field
    "not_spd",        # M is not symmetric (relative tolerance SPD_REL_TOL) positive definite
    "bad_value",      # out of range, too long, unknown enum value, inconsistent timestamps
})

#: Relative asymmetry tolerance for M: ``|M_ij - M_ji| <= SPD_REL_TOL * max|M|``, then Cholesky.
SPD_REL_TOL = 1e-9

_U64_MAX = 2**64 - 1
_I64_MAX = 2**63 - 1
_I32_MAX = 2**31 - 1
_LITTLE = sys.byteorder == "little"
_F8LE = np.dtype("<f8")
_F8 = np.dtype(np.float64)

# field kinds
_INT, _F64, _BOOL, _STR, _ENUM, _ARR, _COUNTS = range(7)


class CodecError(SpmError, ValueError):
    """A message broke the schema: the reason (a counter key), the schema, the field, and what was wrong."""

    def __init__(self, reason: str, schema: str, field: str | None, detail: str):
        self.reason = reason
        self.schema = schema
        self.field = field
        where = f"{schema}.{field}" if field else schema
        super().__init__(f"{where}: {detail} [{reason}]")


class DecodeError(CodecError):
    """A payload was rejected.

    Attributes
    ----------
    reason : str
        One of ``DECODE_REASONS``; stable, suitable as a counter key.
    field : str or None
        The message field concerned (attribute name), if any.
    schema : str
        The schema the decoder expected.
    """


class EncodeError(CodecError):
    """A message could not be encoded because it breaks the schema; same attributes as ``DecodeError``."""


class _Spec:
    """The wire layout of one message class: ordered fields ``(attr, key, kind, a, b)``.

    kind/a/b: ``_INT`` lo/hi, ``_F64`` lower bound or None, ``_BOOL``, ``_STR`` max chars,
    ``_ENUM`` allowed values, ``_ARR`` shape/byte length, ``_COUNTS`` (a ``dict[str, int]``).
    """

    __slots__ = ("cls", "schema", "version", "max_bytes", "fields", "keys", "key_to_attr", "arrays", "post")

    def __init__(self, cls, max_bytes: int, fields: list[tuple], post=None):
        self.cls = cls
        self.schema = cls.SCHEMA
        self.version = cls.VERSION
        self.max_bytes = max_bytes
        self.fields = tuple(fields)
        self.keys = frozenset(["schema", "v"] + [f[1] for f in fields])
        self.key_to_attr = {f[1]: f[0] for f in fields}
        self.arrays = tuple((f[0], f[1], f[3]) for f in fields if f[2] == _ARR)
        self.post = post
        if [f[0] for f in fields] != [f.name for f in dataclasses.fields(cls)]:
            raise RuntimeError(f"wire layout of {cls.__name__} does not list its fields in order")


def _u64(attr, key):
    return (attr, key, _INT, 0, _U64_MAX)


def _time(attr, key):
    return (attr, key, _INT, 0, _I64_MAX)


def _arr(attr, key, *shape):
    return (attr, key, _ARR, shape, 8 * math.prod(shape))


def _as_f8(b: bytes) -> np.ndarray:
    """Read-only native float64 view of little-endian bytes (a converted copy on big-endian hosts)."""
    a = np.frombuffer(b, _F8LE)
    return a if _LITTLE else a.astype(_F8)


_LOCAL = threading.local()


def _fast_work() -> "_FastWork":
    """This thread's work area of the compiled snapshot decoder."""
    w = getattr(_LOCAL, "fast", None)
    if w is None:
        w = _LOCAL.fast = _FastWork(_SNAPSHOT_FAST.n)
    return w


def _scratch_6x6() -> np.ndarray:
    """This thread's (6, 6) work matrix for the SPD check, allocated once per thread."""
    w = getattr(_LOCAL, "w6", None)
    if w is None:
        w = _LOCAL.w6 = np.empty((6, 6))
    return w


def _snapshot_post(values: dict, fail) -> None:
    """Cross-field checks of a snapshot: server timestamps ordered, M symmetric positive definite.

    ``values`` maps attributes to validated values, arrays as raw little-endian bytes.
    """
    if not values["compute_start_ns"] <= values["compute_end_ns"] <= values["publish_time_ns"]:
        fail("bad_value", "compute_start_ns", "need compute_start_ns <= compute_end_ns <= publish_time_ns")
    M = _as_f8(values["M"]).reshape(6, 6)
    if not is_symmetric_positive_definite(M, _scratch_6x6(), SPD_REL_TOL):
        fail("not_spd", "M", f"M is not symmetric positive definite (relative asymmetry tol {SPD_REL_TOL:g})")


_SPECS: dict[type, _Spec] = {
    ServoState: _Spec(ServoState, 512, [
        _u64("run_id", "run"), _u64("seq", "seq"), _time("sample_time_ns", "t"),
        _arr("legs_m", "l", 6), _arr("leg_rates_mps", "ld", 6),
        ("drive_state", "ds", _INT, 0, DRIVE_STATE_MAX), ("drive_status", "dw", _INT, 0, DRIVE_STATUS_MAX),
    ]),
    DynamicsSnapshot: _Spec(DynamicsSnapshot, 2048, [
        _u64("run_id", "run"), _u64("seq", "seq"), _u64("state_seq", "sseq"),
        _time("state_sample_time_ns", "st"), _time("compute_start_ns", "cs"), _time("compute_end_ns", "ce"),
        _time("publish_time_ns", "pt"), _arr("pose", "pose", 6), _arr("twist", "tw", 6),
        ("fk_iterations", "it", _INT, 0, _I32_MAX), ("fk_residual_m", "res", _F64, 0.0, None),
        ("fk_converged", "ok", _BOOL, None, None), _arr("M", "M", 6, 6), _arr("V", "V", 6), _arr("G", "G", 6),
        _arr("J", "J", 6, 6), ("server_id", "sid", _STR, SERVER_ID_MAX_CHARS, None),
    ], post=_snapshot_post),
    Telemetry: _Spec(Telemetry, 8192, [
        _u64("run_id", "run"), _u64("seq", "seq"), _time("time_ns", "t"), ("t_s", "ts", _F64, None, None),
        ("controller", "ctl", _STR, CONTROLLER_MAX_CHARS, None), ("drive_state", "ds", _INT, 0, DRIVE_STATE_MAX),
        ("dynamics_status", "dyn", _ENUM, frozenset(DYNAMICS_STATUSES), None),
        ("staleness_ms", "stale", _F64, 0.0, None), _arr("period_us", "per", 3), _arr("wake_latency_us", "wake", 3),
        _u64("deadline_misses", "miss"), _u64("ticks", "ticks"), _arr("pose_error", "perr", 6), _arr("s", "s", 6),
        ("s0", "s0", _F64, 0.0, None), _arr("u", "u", 6), ("rejected", "rej", _COUNTS, None, None),
        ("supervisor", "sup", _STR, SUPERVISOR_MAX_CHARS, None),
    ]),
    RunControl: _Spec(RunControl, 1024, [
        _u64("run_id", "run"), ("command", "cmd", _ENUM, frozenset(COMMANDS), None), _time("time_ns", "t"),
        ("reason", "why", _STR, REASON_MAX_CHARS, None),
    ]),
}

#: Maximum accepted payload size (bytes) per schema name; every valid message fits well inside.
MAX_PAYLOAD_BYTES = {s.schema: s.max_bytes for s in _SPECS.values()}
_BY_SCHEMA = {s.schema: s for s in _SPECS.values()}
_ANY_MAX_BYTES = max(MAX_PAYLOAD_BYTES.values())
_SNAPSHOT_SPEC = _SPECS[DynamicsSnapshot]
_SNAPSHOT_ARRAY_LAYOUT = tuple((attr, key, shape, np.empty(shape).strides)
                               for attr, key, shape in _SNAPSHOT_SPEC.arrays)
_ND = np.ndarray


class _FastTable:
    """One schema's rules (its ``_Spec``) as the arrays ``protocol.wire_kernels`` reads: the same table, compiled.

    ``tab`` (int64) has a row per field, then the ``schema`` and ``v`` entries (columns ``R_*``:
    kind, key, per-kind bound, integer bounds as uint64 bits, a float's lower bound as float64
    bits), then the snapshot's cross-field row (``P_*``) and its array row; ``keys`` holds the
    key bytes and the schema name the rows point into.
    """

    def __init__(self, spec: _Spec, post: tuple[str, ...] = (), spd_rel_tol: float = 0.0):
        keys = bytearray()
        rows = []

        def key(k: str) -> tuple[int, int]:
            kb = k.encode("ascii")
            keys.extend(kb)
            return len(keys) - len(kb), len(kb)

        def bits(x: float) -> int:
            return int(np.array(x, dtype=np.float64).view(np.int64))

        def as_i64(u: int) -> int:  # the uint64 u's bits as an int64
            return u - 2**64 if u >= 2**63 else u

        for attr, k, kind, a, b in spec.fields:
            if kind in (_ENUM, _COUNTS):
                raise ValueError(f"{spec.schema}.{attr}: the compiled decoder takes no enums or count maps")
            per = a if kind == _STR else (b if kind == _ARR else 0)
            lo = as_i64(a) if kind == _INT else (bits(-math.inf if a is None else a) if kind == _F64 else 0)
            hi = as_i64(b) if kind == _INT else 0
            rows.append([kind, *key(k), per, 0, lo, hi])
        name_at = len(keys)
        keys.extend(spec.schema.encode("ascii"))
        rows.append([_wk.K_SCHEMA, *key("schema"), name_at, len(spec.schema), 0, 0])
        rows.append([_wk.K_VERSION, *key("v"), spec.version, 0, 0, 0])
        self.index = {f[0]: i for i, f in enumerate(spec.fields)}
        cross = [self.index[a] for a in post] + [bits(spd_rel_tol)]
        arrays = [self.index[attr] for attr, _, _ in spec.arrays]
        for extra in (cross, arrays):
            rows.append((extra + [0] * _wk.ROW_WIDTH)[:_wk.ROW_WIDTH])
        self.tab = np.array(rows, dtype=np.int64)
        self.keys = np.frombuffer(bytes(keys), dtype=np.uint8).copy()
        self.n = len(spec.fields) + 2  # the map's entries


assert (_INT, _F64, _BOOL, _STR, _ENUM, _ARR, _COUNTS) == (_wk.K_INT, _wk.K_F64, _wk.K_BOOL, _wk.K_STR, _wk.K_ENUM,
                                                          _wk.K_ARR, _wk.K_COUNTS), "one numbering of field kinds"
# the cross-field rules of _snapshot_post, for the compiled decoder: the ordered timestamps, then M (SPD)
_SNAPSHOT_FAST = _FastTable(_SNAPSHOT_SPEC, ("compute_start_ns", "compute_end_ns", "publish_time_ns", "M"),
                            SPD_REL_TOL)
# decode_snapshot_into reads the fast decoder's outputs by these positions: they must be the spec's
assert [a for a, *_ in _SNAPSHOT_SPEC.fields] == [
    "run_id", "seq", "state_seq", "state_sample_time_ns", "compute_start_ns", "compute_end_ns", "publish_time_ns",
    "pose", "twist", "fk_iterations", "fk_residual_m", "fk_converged", "M", "V", "G", "J", "server_id"]
assert [a for a, _, _ in _SNAPSHOT_SPEC.arrays] == ["pose", "twist", "M", "V", "G", "J"]
_SID_START, _SID_LEN = _SNAPSHOT_FAST.n + 16, 2 * _SNAPSHOT_FAST.n + 16
_RES_AT = _wk.WORK_FLOATS0 + 10


def _state_keys():
    """The packed keys of the servo state's fields after the run id, for the compiled encoder, and their spans."""
    spec = _SPECS[ServoState]
    kinds = [(f[0], f[2], f[3]) for f in spec.fields]
    assert kinds == [("run_id", _INT, 0), ("seq", _INT, 0), ("sample_time_ns", _INT, 0), ("legs_m", _ARR, (6,)),
                     ("leg_rates_mps", _ARR, (6,)), ("drive_state", _INT, 0), ("drive_status", _INT, 0)], \
        "encode_servo_state_fast writes this layout"
    assert [f[4] for f in spec.fields if f[0] in ("drive_state", "drive_status")] == [DRIVE_STATE_MAX,
                                                                                       DRIVE_STATUS_MAX]
    packed, spans = b"", []
    for f in spec.fields[1:]:
        kb = msgpack.packb(f[1])
        spans.append((len(packed), len(kb)))
        packed += kb
    return np.frombuffer(packed, dtype=np.uint8).copy(), np.array(spans, dtype=np.int64)


_STATE_KEYS, _STATE_KEY_SPANS = _state_keys()


class _FastWork:
    """One thread's outputs and scratch for the compiled decoder (allocated once per thread)."""

    __slots__ = ("ival", "work")

    def __init__(self, n: int):
        self.ival = np.zeros(3 * n, dtype=np.uint64)
        self.work = np.zeros(_wk.WORK_FLOATS0 + n)


# ---------------------------------------------------------------------------------------------
# the rules: one table (``_SPECS``) applied by ``_check_wire`` to the wire values of either direction


@njit(cache=True, nogil=True)
def _all_finite(a) -> bool:
    """Every element finite (no NaN, no inf); allocation-free, for the decoder's arrays."""
    for i in range(a.size):
        if not (abs(a[i]) < np.inf):
            return False
    return True


def _check_wire(spec: _Spec, values: dict, fail) -> None:
    """Check wire values (``attr -> value`` as msgpack carries it: arrays as ``bytes``) against ``spec``.

    The one place the field rules live: the decoder calls it on what it unpacked, the encoder
    on what it is about to pack, so a sender never emits what a receiver would reject.
    """
    for attr, key, kind, a, b in spec.fields:
        x = values[attr]
        t = type(x)
        if kind == _ARR:
            if t is not bytes:
                fail("wrong_type", attr, f"expected bin (float64 array), got {t.__name__}")
            if len(x) != b:
                fail("wrong_shape", attr, f"{len(x)} bytes, expected {b} for shape {a}")
        elif kind == _INT:
            if t is not int:
                fail("wrong_type", attr, f"expected int, got {t.__name__}")
            if not a <= x <= b:
                fail("bad_value", attr, f"{x} outside [{a}, {b}]")
        elif kind == _F64:
            if t is not float:
                fail("wrong_type", attr, f"expected float, got {t.__name__}")
            if not math.isfinite(x):
                fail("non_finite", attr, f"{x!r} is not finite")
            if a is not None and x < a:
                fail("bad_value", attr, f"{x!r} < {a}")
        elif kind == _STR or kind == _ENUM:
            if t is not str:
                fail("wrong_type", attr, f"expected str, got {t.__name__}")
            if kind == _STR:
                if len(x) > a:
                    fail("bad_value", attr, f"{len(x)} characters, at most {a} allowed")
            elif x not in a:
                fail("bad_value", attr, f"{x[:40]!r} is not one of {sorted(a)}")
        elif kind == _BOOL:
            if t is not bool:
                fail("wrong_type", attr, f"expected bool, got {t.__name__}")
        else:  # _COUNTS
            if t is not dict:
                fail("wrong_type", attr, f"expected map str -> int, got {t.__name__}")
            if len(x) > REJECTED_MAX_ENTRIES:
                fail("bad_value", attr, f"{len(x)} entries, at most {REJECTED_MAX_ENTRIES} allowed")
            for k, c in x.items():
                if type(k) is not str or type(c) is not int:
                    fail("wrong_type", attr, "keys must be str and values int")
                if len(k) > REJECTED_KEY_MAX_CHARS or not 0 <= c <= _U64_MAX:
                    fail("bad_value", attr, f"entry {k[:40]!r}: key too long or count outside uint64")
    for attr, _, _ in spec.arrays:
        if not _all_finite(_as_f8(values[attr])):
            fail("non_finite", attr, "contains NaN or infinity")
    if spec.post is not None:
        spec.post(values, fail)


# ---------------------------------------------------------------------------------------------
# decoding


def _unpack(data, max_bytes: int, schema: str) -> dict:
    """Size check, msgpack unpack, top-level map check."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError("malformed", schema, None, f"payload must be bytes, got {type(data).__name__}")
    n = data.nbytes if isinstance(data, memoryview) else len(data)
    if n > max_bytes:
        raise DecodeError("too_large", schema, None, f"payload of {n} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # noqa: BLE001 - msgpack raises many types for bad input; all mean "malformed"
        raise DecodeError("malformed", schema, None, f"not a valid msgpack message ({type(e).__name__})") from None
    if type(obj) is not dict:
        raise DecodeError("malformed", schema, None, f"top level must be a map, got {type(obj).__name__}")
    return obj


def _parse(data, spec: _Spec) -> dict:
    """Validate a payload against ``spec``; returns attr -> value in field order, arrays still as raw bytes."""
    schema = spec.schema
    obj = _unpack(data, spec.max_bytes, schema)

    def fail(reason, field, detail):
        raise DecodeError(reason, schema, field, detail)

    s = obj.get("schema")
    if s != schema or type(s) is not str:
        fail("wrong_schema", None, f"schema is {s!r}, expected {schema!r}")
    v = obj.get("v")
    if type(v) is not int or v != spec.version:
        fail("wrong_version", None, f"version is {v!r}, this decoder speaks {spec.version}")
    keys = spec.keys
    if len(obj) != len(keys) or obj.keys() != keys:
        extra = [k for k in obj if k not in keys]
        if extra:
            fail("unknown_field", None, f"unknown key {extra[0]!r}")
        missing = sorted(spec.key_to_attr[k] for k in keys - obj.keys())
        fail("missing_field", missing[0], "missing")
    values = {attr: obj[key] for attr, key, _, _, _ in spec.fields}
    _check_wire(spec, values, fail)
    return values


_C = TypeVar("_C")


def decode(data: bytes, expected_cls: type[_C]) -> _C:
    """Decode a payload into a new message of class ``expected_cls``.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        The payload (from Zenoh: ``sample.payload.to_bytes()``).
    expected_cls : type
        One of ``ServoState``, ``DynamicsSnapshot``, ``Telemetry``, ``RunControl``.

    Returns
    -------
    message : expected_cls
        With freshly allocated, writable float64 arrays.

    Raises
    ------
    DecodeError
        For any problem with ``data``; ``reason`` is in ``DECODE_REASONS``.
    TypeError
        If ``expected_cls`` is not a protocol message class (a programming error).
    """
    spec = _SPECS.get(expected_cls)
    if spec is None:
        raise TypeError(f"not a protocol message class: {expected_cls!r}")
    if spec is _SNAPSHOT_SPEC:
        return decode_snapshot_into(data, DynamicsSnapshot.empty())
    values = _parse(data, spec)
    for attr, _, shape in spec.arrays:
        a = np.frombuffer(values[attr], _F8LE)
        a = a.copy() if _LITTLE else a.astype(_F8)
        values[attr] = a.reshape(shape) if len(shape) > 1 else a
    return spec.cls(*values.values())  # values is in field order


def decode_servo_state(data: bytes) -> ServoState:
    """Decode a ``ServoState`` (see ``decode``)."""
    return decode(data, ServoState)


def decode_snapshot(data: bytes) -> DynamicsSnapshot:
    """Decode a ``DynamicsSnapshot`` (see ``decode``); M is checked symmetric positive definite."""
    return decode(data, DynamicsSnapshot)


def decode_telemetry(data: bytes) -> Telemetry:
    """Decode a ``Telemetry`` record (see ``decode``)."""
    return decode(data, Telemetry)


def decode_control(data: bytes) -> RunControl:
    """Decode a ``RunControl`` command (see ``decode``)."""
    return decode(data, RunControl)


def decode_any(data: bytes):
    """Decode a payload of any protocol schema, chosen by its ``"schema"`` key (for monitors and tools).

    Raises
    ------
    DecodeError
        As ``decode``; ``wrong_schema`` when the schema is not one of the protocol's. The size
        limit applied before unpacking is the largest of all schemas', then the schema's own.
    """
    obj = _unpack(data, _ANY_MAX_BYTES, "spm.*")
    spec = _BY_SCHEMA.get(obj.get("schema")) if type(obj.get("schema")) is str else None
    if spec is None:
        raise DecodeError("wrong_schema", "spm.*", None, f"unknown schema {obj.get('schema')!r}")
    return decode(data, spec.cls)


def decode_snapshot_into(data: bytes, out: DynamicsSnapshot) -> DynamicsSnapshot:
    """Decode a ``DynamicsSnapshot`` into an existing one, copying into its preallocated arrays.

    The payload is validated completely before ``out`` is touched: on ``DecodeError`` ``out``
    is unchanged.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        The payload.
    out : DynamicsSnapshot
        Target whose arrays are writable C-contiguous float64 of the schema's shapes (e.g.
        from ``DynamicsSnapshot.empty()``); scalars are replaced, arrays filled in place.

    Returns
    -------
    DynamicsSnapshot
        ``out``.

    Raises
    ------
    DecodeError
        For any problem with ``data``.
    TypeError
        If an array of ``out`` has the wrong type, dtype, shape or layout, or is read-only.
    """
    if type(data) is bytes and len(data) <= _SNAPSHOT_SPEC.max_bytes and _decode_snapshot_fast(data, out):
        return out
    return _decode_snapshot_into_general(data, out)


def _decode_snapshot_fast(data: bytes, out: DynamicsSnapshot) -> bool:
    """The compiled decoder (``protocol.wire_kernels``): True if it took ``data`` (then ``out`` holds it).

    False leaves ``out`` untouched and the decision to the general decoder: the payload is not
    in canonical form, breaks a rule, or ``out``'s arrays are not what the kernel takes.
    """
    pose, twist, M, V, G, J = out.pose, out.twist, out.M, out.V, out.G, out.J
    if type(pose) is _ND and type(twist) is _ND and type(M) is _ND and type(V) is _ND and type(G) is _ND \
            and type(J) is _ND:
        f = _SNAPSHOT_FAST
        w = _fast_work()
        try:
            code = _wk.decode_snapshot_fast(data, f.tab, f.keys, w.ival, w.work, pose, twist, M, V, G, J)
        except TypeError:  # a read-only or non-contiguous target, or not float64: the general path says so
            code = _wk.DECLINED
        if code == 0:
            iv = w.ival.tolist()
            out.run_id, out.seq, out.state_seq, out.state_sample_time_ns = iv[0], iv[1], iv[2], iv[3]
            out.compute_start_ns, out.compute_end_ns, out.publish_time_ns = iv[4], iv[5], iv[6]
            out.fk_iterations, out.fk_residual_m, out.fk_converged = iv[9], w.work.item(_RES_AT), iv[11] == 1
            s0 = iv[_SID_START]
            out.server_id = data[s0:s0 + iv[_SID_LEN]].decode("ascii")
            return True
    return False


def _decode_snapshot_into_general(data, out: DynamicsSnapshot) -> DynamicsSnapshot:
    """``decode_snapshot_into`` by the general decoder (msgpack, then ``_check_wire``): every payload, every error."""
    spec = _SNAPSHOT_SPEC
    values = _parse(data, spec)
    targets = []
    for attr, _, shape, strides in _SNAPSHOT_ARRAY_LAYOUT:
        dst = getattr(out, attr)
        if type(dst) is not np.ndarray or dst.shape != shape or dst.dtype != _F8 or dst.strides != strides:
            raise TypeError(f"out.{attr} must be a C-contiguous float64 array of shape {shape}")
        if not dst.flags.writeable:
            raise TypeError(f"out.{attr} is read-only")
        targets.append(dst)
    i = 0
    for attr, v in values.items():
        if type(v) is bytes:
            dst = targets[i]
            i += 1
            if _LITTLE:
                dst.data.cast("B")[:] = v
            else:
                dst[...] = np.frombuffer(v, _F8LE).reshape(dst.shape)
        else:
            setattr(out, attr, v)
    return out


# ---------------------------------------------------------------------------------------------
# encoding


def _to_wire(x, attr, kind, a, fail):
    """A message attribute in its wire form (int, float, bytes, ...); the rules are checked afterwards.

    Accepts what callers naturally hold: numpy integers and floats, array-likes of real numbers
    (converted to little-endian float64 of the schema's shape), an int for a float field.
    """
    if kind == _ARR:
        if type(x) is np.ndarray and x.dtype == _F8LE and x.shape == a and x.flags.c_contiguous:
            return x.tobytes()
        try:
            src = np.asarray(x)
        except (TypeError, ValueError) as e:
            fail("wrong_type", attr, f"not convertible to a float64 array ({e})")
        if src.dtype.kind not in "iuf":
            fail("wrong_type", attr, f"expected real numbers, got dtype {src.dtype}")
        arr = np.ascontiguousarray(src, dtype=_F8LE)
        if arr.shape != a:
            fail("wrong_shape", attr, f"shape {arr.shape}, expected {a}")
        return arr.tobytes()
    if kind == _INT:
        if type(x) is int:
            return x
        if isinstance(x, (bool, np.bool_)):
            fail("wrong_type", attr, "expected int, got bool")
        try:
            return operator.index(x)
        except TypeError:
            fail("wrong_type", attr, f"expected int, got {type(x).__name__}")
    if kind == _F64:
        if type(x) is float:
            return x
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
            fail("wrong_type", attr, f"expected a real number, got {type(x).__name__}")
        return float(x)
    if kind == _BOOL:
        if not isinstance(x, (bool, np.bool_)):
            fail("wrong_type", attr, f"expected bool, got {type(x).__name__}")
        return bool(x)
    if kind == _COUNTS and isinstance(x, dict):
        d = {}
        for k, c in x.items():
            if isinstance(c, (bool, np.bool_)):
                fail("wrong_type", attr, "keys must be str and values int")
            try:
                d[k] = operator.index(c)
            except TypeError:
                fail("wrong_type", attr, "keys must be str and values int")
        return d
    return x  # strings, enums and anything else: the rules judge them as they are


def encode(msg) -> bytes:
    """Encode a protocol message as a msgpack map (see the module docstring).

    Parameters
    ----------
    msg : ServoState, DynamicsSnapshot, Telemetry or RunControl
        Integer fields accept Python or numpy integers, float fields any real number, arrays
        anything ``numpy`` converts to float64 of the schema's shape.

    Returns
    -------
    bytes
        The payload; always decodable by the matching decoder.

    Raises
    ------
    EncodeError
        If the message breaks the schema (same rules and reason codes as ``DecodeError``).
    TypeError
        If ``msg`` is not a protocol message.
    """
    spec = _SPECS.get(type(msg))
    if spec is None:
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    schema = spec.schema

    def fail(reason, field, detail):
        raise EncodeError(reason, schema, field, detail)

    values = {attr: _to_wire(getattr(msg, attr), attr, kind, a, fail) for attr, key, kind, a, b in spec.fields}
    _check_wire(spec, values, fail)
    d: dict[str, Any] = {"schema": schema, "v": spec.version}
    for attr, key, _, _, _ in spec.fields:
        d[key] = values[attr]
    payload = msgpack.packb(d, use_bin_type=True)
    if len(payload) > spec.max_bytes:  # unreachable with the string bounds above; kept as a guard
        fail("too_large", None, f"{len(payload)} bytes exceed the limit of {spec.max_bytes}")
    return payload


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels the decoders and encoders use; call before a real-time loop.

    Both ways of each are run: the compiled fast path and, through payloads it leaves to it,
    the general decoder and encoder.
    """
    snap = DynamicsSnapshot.empty()
    data = encode(snap)
    decode_snapshot(data)
    decode_snapshot_into(data, DynamicsSnapshot.empty())
    _parse(data, _SNAPSHOT_SPEC)  # the general decoder, whatever the fast path decided
    ServoStateEncoder()(ServoState.empty())


class ServoStateEncoder:
    """The servo's per-tick encoder of its own ``ServoState``: the bytes of ``encode``, in one compiled call.

    The fields after the header are written by ``protocol.wire_kernels.encode_servo_state_fast``
    into a preallocated buffer, with the keys and bounds of the one rule table; the header
    (map, schema, version, run id) is packed once per run id. A state the fast path cannot
    take as it is (numpy integers, other array types, an integer above 2**63 - 1, a non-finite
    value, a big-endian host) goes through ``encode``, which converts it or raises its
    ``EncodeError``. ``tests/unit/test_protocol_codec.py`` checks byte equality with ``encode``.
    """

    __slots__ = ("_buf", "_mv", "_run", "_start")

    def __init__(self):
        self._buf = np.zeros(_SPECS[ServoState].max_bytes, dtype=np.uint8)
        self._mv = memoryview(self._buf)
        self._run = None  # the run id whose header is in the buffer
        self._start = 0  # where the fields after the run id begin

    def _header(self, run_id: int) -> None:
        spec = _SPECS[ServoState]
        p = msgpack.Packer(use_bin_type=True)
        head = (p.pack_map_header(len(spec.keys)) + p.pack("schema") + p.pack(spec.schema) + p.pack("v")
                + p.pack(spec.version) + p.pack("run") + p.pack(run_id))
        self._buf[:len(head)] = np.frombuffer(head, np.uint8)
        self._start = len(head)
        self._run = run_id

    def __call__(self, s: ServoState) -> bytes:
        run, seq, t, ds, dw = s.run_id, s.seq, s.sample_time_ns, s.drive_state, s.drive_status
        if _LITTLE and type(run) is int and type(seq) is int and type(t) is int and type(ds) is int \
                and type(dw) is int and 0 <= seq <= _I64_MAX and 0 <= t <= _I64_MAX \
                and 0 <= ds <= DRIVE_STATE_MAX and 0 <= dw <= DRIVE_STATUS_MAX:
            if run != self._run:
                if not 0 <= run <= _U64_MAX:
                    return encode(s)
                self._header(run)
            legs, rates = s.legs_m, s.leg_rates_mps
            if type(legs) is _ND and type(rates) is _ND:
                try:
                    n = _wk.encode_servo_state_fast(self._buf, self._start, _STATE_KEYS, _STATE_KEY_SPANS, seq, t,
                                                    legs, rates, ds, dw)
                except TypeError:  # not float64, or not contiguous: encode converts it
                    n = -1
                if n > 0:
                    return self._mv[:n].tobytes()
        return encode(s)
