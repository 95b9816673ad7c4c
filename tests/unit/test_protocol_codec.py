"""Codec round trips per message type, strict rejections, and hypothesis fuzzing of every decoder."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.codec import (DECODE_REASONS, MAX_PAYLOAD_BYTES, DecodeError, EncodeError, decode, decode_any,
                            decode_control, decode_servo_state, decode_snapshot, decode_snapshot_into,
                            decode_telemetry, encode, warm_up)
from protocol.messages import (COMMANDS, DYNAMICS_STATUSES, MESSAGE_TYPES, REJECTED_KEY_MAX_CHARS,
                               REJECTED_MAX_ENTRIES, DynamicsSnapshot, RunControl, ServoState, Telemetry,
                               new_run_id)

warm_up()

U64 = 2**64 - 1
I64 = 2**63 - 1
DECODERS = {ServoState: decode_servo_state, DynamicsSnapshot: decode_snapshot, Telemetry: decode_telemetry,
            RunControl: decode_control}


# --------------------------------------------------------------------------------------------- helpers


def spd_matrix(rng: np.random.Generator, scale: float = 10.0) -> np.ndarray:
    a = rng.normal(size=(6, 6))
    m = scale * (a @ a.T + 6.0 * np.eye(6))
    return 0.5 * (m + m.T)


def sample(cls, seed: int = 0):
    """A valid, non-trivial message of class ``cls``."""
    rng = np.random.default_rng(seed)
    if cls is ServoState:
        return ServoState(new_run_id(), 12345, 10**15 + 7, rng.uniform(0.5, 0.9, 6), rng.normal(size=6), 8, 0x1237)
    if cls is DynamicsSnapshot:
        t = 10**15
        return DynamicsSnapshot(new_run_id(), 77, 76, t, t + 10, t + 900_000, t + 910_000, rng.normal(size=6),
                                rng.normal(size=6), 3, 1.5e-12, True, spd_matrix(rng), rng.normal(size=6),
                                rng.normal(size=6), rng.normal(size=(6, 6)), "dyn-host-1")
    if cls is Telemetry:
        return Telemetry(new_run_id(), 9, 10**15, 12.5, "esmc", 39, "stale", 2.5, np.array([1000.0, 1100.0, 5000.0]),
                         np.array([20.0, 90.0, 300.0]), 3, 12_500, rng.normal(size=6), rng.normal(size=6), 0.05,
                         rng.normal(size=6) * 100, {"replayed": 2, "not_spd": 1}, "ok")
    return RunControl(new_run_id(), "start", 10**15, "operator request")


def assert_same(a, b):
    assert type(a) is type(b)
    for name in type(a).__dataclass_fields__:
        if name in ("SCHEMA", "VERSION"):
            continue
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and y.dtype == np.float64 and y.shape == x.shape, name
            assert np.array_equal(x, y), name
        else:
            assert type(x) is type(y) and x == y, name


def raw(msg) -> dict:
    """The wire map of a valid message, for tampering."""
    return msgpack.unpackb(encode(msg), raw=False)


def pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def reject(cls, data, reason: str | None = None) -> DecodeError:
    with pytest.raises(DecodeError) as ei:
        DECODERS[cls](data)
    e = ei.value
    assert e.reason in DECODE_REASONS
    if reason is not None:
        assert e.reason == reason, str(e)
    assert cls.SCHEMA in str(e)
    return e


ARRAY_KEYS = {
    ServoState: {"l": "legs_m", "ld": "leg_rates_mps"},
    DynamicsSnapshot: {"pose": "pose", "tw": "twist", "M": "M", "V": "V", "G": "G", "J": "J"},
    Telemetry: {"per": "period_us", "wake": "wake_latency_us", "perr": "pose_error", "s": "s", "u": "u"},
    RunControl: {},
}
FLOAT_KEYS = {ServoState: [], DynamicsSnapshot: ["res"], Telemetry: ["ts", "stale", "s0"], RunControl: []}


# --------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_round_trip(cls):
    msg = sample(cls)
    data = encode(msg)
    assert isinstance(data, bytes) and len(data) <= MAX_PAYLOAD_BYTES[cls.SCHEMA]
    back = DECODERS[cls](data)
    assert_same(msg, back)
    assert_same(msg, decode(data, cls))
    assert_same(msg, decode_any(data))
    assert encode(back) == data
    for arr in (getattr(back, k) for k in ARRAY_KEYS[cls].values()):
        assert arr.flags.writeable and arr.flags.c_contiguous and arr.flags.owndata or arr.base is not None


def test_wire_map_has_schema_and_version_and_raw_little_endian_arrays():
    msg = sample(DynamicsSnapshot)
    d = raw(msg)
    assert d["schema"] == "spm.dynamics_snapshot" and d["v"] == 1
    assert d["M"] == msg.M.astype("<f8").tobytes() and len(d["M"]) == 288
    assert set(raw(sample(ServoState))) == {"schema", "v", "run", "seq", "t", "l", "ld", "ds", "dw"}


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_empty_messages_encode(cls):
    msg = cls.empty() if hasattr(cls, "empty") else RunControl(0, "stop", 0)
    assert_same(msg, DECODERS[cls](encode(msg)))


def test_decode_snapshot_into_fills_preallocated_arrays_and_leaves_out_unchanged_on_error():
    msg = sample(DynamicsSnapshot)
    out = DynamicsSnapshot.empty()
    arrays = [out.pose, out.twist, out.M, out.V, out.G, out.J]
    assert decode_snapshot_into(encode(msg), out) is out
    assert_same(msg, out)
    assert all(a is b for a, b in zip(arrays, [out.pose, out.twist, out.M, out.V, out.G, out.J]))
    before = encode(out)
    bad = raw(sample(DynamicsSnapshot, seed=3))
    bad["V"] = np.array([1.0, 2, 3, 4, 5, np.nan]).tobytes()
    with pytest.raises(DecodeError) as ei:
        decode_snapshot_into(pack(bad), out)
    assert ei.value.reason == "non_finite" and ei.value.field == "V"
    assert encode(out) == before
    wrong = DynamicsSnapshot.empty()
    wrong.M = np.zeros(36)
    with pytest.raises(TypeError):
        decode_snapshot_into(encode(msg), wrong)
    ro = DynamicsSnapshot.empty()
    ro.J.flags.writeable = False
    with pytest.raises(TypeError):
        decode_snapshot_into(encode(msg), ro)


def test_encoder_accepts_numpy_scalars_and_array_likes():
    msg = sample(ServoState)
    msg.seq = np.uint64(5)
    msg.drive_state = np.int16(8)
    msg.legs_m = [0.6] * 6
    back = decode_servo_state(encode(msg))
    assert back.seq == 5 and type(back.seq) is int and back.legs_m.tolist() == [0.6] * 6
    t = sample(Telemetry)
    t.s0 = 1  # an int for a float field is converted on encode
    assert type(decode_telemetry(encode(t)).s0) is float


@pytest.mark.parametrize("field,value,reason", [
    ("seq", -1, "bad_value"), ("seq", 2**64, "bad_value"), ("seq", True, "wrong_type"), ("seq", 1.0, "wrong_type"),
    ("legs_m", np.zeros(5), "wrong_shape"), ("legs_m", np.array([0, 0, 0, 0, 0, np.inf]), "non_finite"),
    ("legs_m", "abc", "wrong_type"), ("legs_m", np.zeros(6, complex), "wrong_type"),
    ("legs_m", [None] * 6, "wrong_type"),
    ("drive_state", 256, "bad_value"), ("drive_status", 2**32, "bad_value"),
])
def test_encoder_refuses_what_the_decoder_would_reject(field, value, reason):
    msg = sample(ServoState)
    setattr(msg, field, value)
    with pytest.raises(EncodeError) as ei:
        encode(msg)
    assert ei.value.reason == reason and ei.value.field == field


def test_encoder_refuses_bad_snapshot_and_telemetry_values():
    snap = sample(DynamicsSnapshot)
    snap.M = -np.eye(6)
    with pytest.raises(EncodeError, match="not_spd"):
        encode(snap)
    snap = sample(DynamicsSnapshot)
    snap.fk_residual_m = float("nan")
    with pytest.raises(EncodeError, match="non_finite"):
        encode(snap)
    snap = sample(DynamicsSnapshot)
    snap.server_id = "x" * 65
    with pytest.raises(EncodeError, match="bad_value"):
        encode(snap)
    tel = sample(Telemetry)
    tel.dynamics_status = "great"
    with pytest.raises(EncodeError, match="bad_value"):
        encode(tel)
    tel = sample(Telemetry)
    tel.rejected = {"x": -1}
    with pytest.raises(EncodeError, match="bad_value"):
        encode(tel)
    with pytest.raises(TypeError):
        encode({"schema": "spm.servo_state"})


def test_largest_valid_messages_fit_their_limits():
    """Worst-case strings (4-byte UTF-8 characters) and a full rejected-counts map stay under the limits."""
    wide = "\U0001F600"
    snap = sample(DynamicsSnapshot)
    snap.server_id = wide * 64
    snap.run_id = snap.seq = snap.state_seq = U64
    tel = sample(Telemetry)
    tel.controller = wide * 64
    tel.supervisor = wide * 128
    tel.rejected = {f"{i:02d}" + wide * (REJECTED_KEY_MAX_CHARS - 2): U64 for i in range(REJECTED_MAX_ENTRIES)}
    ctl = RunControl(U64, "shutdown", I64, wide * 200)
    srv = sample(ServoState)
    srv.run_id = srv.seq = U64
    for msg in (snap, tel, ctl, srv):
        data = encode(msg)
        assert len(data) <= MAX_PAYLOAD_BYTES[msg.SCHEMA]
        assert_same(msg, DECODERS[type(msg)](data))


# --------------------------------------------------------------------------------------------- specific rejections


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_specific_rejections(cls):
    d = raw(sample(cls))
    reject(cls, b"", "malformed")
    reject(cls, b"\xc1", "malformed")  # a reserved msgpack byte
    reject(cls, pack(d) + b"\x00", "malformed")  # trailing data
    reject(cls, pack([1, 2, 3]), "malformed")
    reject(cls, "not bytes", "malformed")
    reject(cls, b"\x00" * (MAX_PAYLOAD_BYTES[cls.SCHEMA] + 1), "too_large")
    reject(cls, pack({**d, "schema": "spm.other"}), "wrong_schema")
    reject(cls, pack({k: v for k, v in d.items() if k != "schema"}), "wrong_schema")
    reject(cls, pack({**d, "v": 2}), "wrong_version")
    reject(cls, pack({**d, "v": True}), "wrong_version")  # True == 1 in Python, but it is not an int
    reject(cls, pack({**d, "v": 1.0}), "wrong_version")
    reject(cls, pack({**d, "extra": 1}), "unknown_field")
    reject(cls, pack({**d, b"run": 1}), "unknown_field")  # a bin key is not the str key
    key = next(k for k in d if k not in ("schema", "v"))
    e = reject(cls, pack({k: v for k, v in d.items() if k != key}), "missing_field")
    assert e.field is not None and e.field in str(e)
    reject(cls, pack({**d, "run": True}), "wrong_type")
    reject(cls, pack({**d, "run": -1}), "bad_value")
    reject(cls, pack({**d, "run": 1.5}), "wrong_type")
    reject(cls, pack({**d, "run": None}), "wrong_type")
    for k, name in ARRAY_KEYS[cls].items():
        reject(cls, pack({**d, k: d[k][:-8]}), "wrong_shape")
        reject(cls, pack({**d, k: d[k] + b"\0" * 8}), "wrong_shape")
        reject(cls, pack({**d, k: list(np.frombuffer(d[k]))}), "wrong_type")
        for bad in (np.nan, np.inf, -np.inf):
            a = np.frombuffer(d[k]).copy()
            a[len(a) // 2] = bad
            assert reject(cls, pack({**d, k: a.tobytes()}), "non_finite").field == name
    for k in FLOAT_KEYS[cls]:
        for bad in (math.nan, math.inf, -math.inf):
            reject(cls, pack({**d, k: bad}), "non_finite")
        reject(cls, pack({**d, k: 1}), "wrong_type")


def test_snapshot_specific_rejections():
    d = raw(sample(DynamicsSnapshot))
    M = np.frombuffer(d["M"]).reshape(6, 6).copy()
    asym = M.copy()
    asym[0, 5] += 1e-6 * np.abs(M).max()
    e = reject(DynamicsSnapshot, pack({**d, "M": asym.tobytes()}), "not_spd")
    assert e.field == "M"
    indefinite = M.copy()
    indefinite[2, 2] = -indefinite[2, 2]
    reject(DynamicsSnapshot, pack({**d, "M": indefinite.tobytes()}), "not_spd")
    reject(DynamicsSnapshot, pack({**d, "M": np.zeros(36).tobytes()}), "not_spd")
    # a tiny asymmetry (well inside 1e-9 relative) is accepted
    ok = M.copy()
    ok[1, 4] += 1e-13 * np.abs(M).max()
    assert decode_snapshot(pack({**d, "M": ok.tobytes()})).M[1, 4] == ok[1, 4]
    reject(DynamicsSnapshot, pack({**d, "ok": 1}), "wrong_type")
    reject(DynamicsSnapshot, pack({**d, "res": -1e-9}), "bad_value")
    reject(DynamicsSnapshot, pack({**d, "it": -1}), "bad_value")
    reject(DynamicsSnapshot, pack({**d, "sid": "x" * 65}), "bad_value")
    reject(DynamicsSnapshot, pack({**d, "sid": b"dyn"}), "wrong_type")
    reject(DynamicsSnapshot, pack({**d, "ce": d["cs"] - 1}), "bad_value")
    reject(DynamicsSnapshot, pack({**d, "pt": d["ce"] - 1}), "bad_value")
    reject(DynamicsSnapshot, pack({**d, "st": 2**63}), "bad_value")
    reject(DynamicsSnapshot, d["M"] * 10, "too_large")


def test_enum_and_string_rejections():
    t = raw(sample(Telemetry))
    reject(Telemetry, pack({**t, "dyn": "great"}), "bad_value")
    reject(Telemetry, pack({**t, "rej": {"x": -1}}), "bad_value")
    reject(Telemetry, pack({**t, "rej": {"x": True}}), "wrong_type")
    reject(Telemetry, pack({**t, "rej": {"x" * 33: 1}}), "bad_value")
    reject(Telemetry, pack({**t, "rej": {str(i): 1 for i in range(REJECTED_MAX_ENTRIES + 1)}}), "bad_value")
    reject(Telemetry, pack({**t, "rej": [1]}), "wrong_type")
    reject(Telemetry, pack({**t, "sup": "s" * 129}), "bad_value")
    for status in DYNAMICS_STATUSES:
        assert decode_telemetry(pack({**t, "dyn": status})).dynamics_status == status
    c = raw(sample(RunControl))
    reject(RunControl, pack({**c, "cmd": "reboot"}), "bad_value")
    reject(RunControl, pack({**c, "why": "r" * 201}), "bad_value")
    for cmd in COMMANDS:
        assert decode_control(pack({**c, "cmd": cmd})).command == cmd
    # invalid UTF-8 in a str is malformed msgpack
    reject(RunControl, pack({**c, "why": "é"}).replace("é".encode(), b"\xff\xfe"), "malformed")


def test_decode_any_and_generic_decode():
    assert isinstance(decode_any(encode(sample(Telemetry))), Telemetry)
    with pytest.raises(DecodeError) as ei:
        decode_any(pack({"schema": "spm.nope", "v": 1}))
    assert ei.value.reason == "wrong_schema"
    with pytest.raises(DecodeError) as ei:
        decode(encode(sample(ServoState)), DynamicsSnapshot)
    assert ei.value.reason == "wrong_schema"
    with pytest.raises(TypeError):
        decode(b"", dict)


# --------------------------------------------------------------------------------------------- fuzzing

WIRE_INT = st.integers(-2**63, 2**64 - 1)  # what msgpack can carry
JUNK = st.one_of(st.none(), st.booleans(), WIRE_INT, st.floats(allow_nan=True), st.text(max_size=8),
                 st.binary(max_size=16), st.lists(WIRE_INT, max_size=3),
                 st.dictionaries(st.text(max_size=3), WIRE_INT, max_size=2))


def expect_decode_error(cls, data) -> DecodeError:
    try:
        DECODERS[cls](data)
    except DecodeError as e:
        assert e.reason in DECODE_REASONS, e.reason
        return e
    except Exception as e:  # pragma: no cover - the failure being tested for
        pytest.fail(f"{type(e).__name__} escaped the decoder: {e}")
    pytest.fail("payload was accepted")


def decodes_or_rejects(cls, data):
    """The decoder returns a message or raises DecodeError, nothing else."""
    try:
        return DECODERS[cls](data)
    except DecodeError as e:
        assert e.reason in DECODE_REASONS
        return None
    except Exception as e:  # pragma: no cover
        pytest.fail(f"{type(e).__name__} escaped the decoder: {e}")


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(data=st.binary(max_size=600))
def test_fuzz_random_bytes(cls, data):
    decodes_or_rejects(cls, data)


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(seed=st.integers(0, 2**16), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_fuzz_truncation(cls, seed, cut):
    data = encode(sample(cls, seed))
    expect_decode_error(cls, data[: int(cut * len(data))])


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(pos=st.integers(0, 10_000), byte=st.integers(0, 255))
def test_fuzz_byte_flip(cls, pos, byte):
    data = bytearray(encode(sample(cls)))
    data[pos % len(data)] = byte
    decodes_or_rejects(cls, bytes(data))


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(v=JUNK, schema=st.one_of(st.just(None), JUNK))
def test_fuzz_wrong_version_or_schema(cls, v, schema):
    d = raw(sample(cls))
    if schema is None:
        if type(v) is int and v == 1:
            return
        d["v"] = v
        assert expect_decode_error(cls, pack(d)).reason == "wrong_version"
    else:
        d["schema"] = schema
        assert expect_decode_error(cls, pack(d)).reason == "wrong_schema"


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(idx=st.integers(0, 100), value=JUNK)
def test_fuzz_wrong_types(cls, idx, value):
    d = raw(sample(cls))
    keys = [k for k in d if k not in ("schema", "v")]
    key = keys[idx % len(keys)]
    d[key] = value
    msg = decodes_or_rejects(cls, pack(d))
    if msg is not None:  # the junk happened to be valid for that field
        assert type(value) in (int, float, str, bool, dict)


@pytest.mark.parametrize("cls", [c for c in MESSAGE_TYPES if ARRAY_KEYS[c]])
@given(idx=st.integers(0, 100), nbytes=st.integers(0, 400))
def test_fuzz_wrong_shapes(cls, idx, nbytes):
    d = raw(sample(cls))
    keys = list(ARRAY_KEYS[cls])
    key = keys[idx % len(keys)]
    if nbytes == len(d[key]):
        nbytes += 8
    d[key] = bytes(nbytes)
    e = expect_decode_error(cls, pack(d))
    assert e.reason in ("wrong_shape", "too_large")


@pytest.mark.parametrize("cls", [c for c in MESSAGE_TYPES if ARRAY_KEYS[c] or FLOAT_KEYS[c]])
@given(idx=st.integers(0, 1000), elem=st.integers(0, 35), bad=st.sampled_from([math.nan, math.inf, -math.inf]),
       seed=st.integers(0, 1000))
def test_fuzz_non_finite(cls, idx, elem, bad, seed):
    d = raw(sample(cls, seed))
    targets = list(ARRAY_KEYS[cls]) + FLOAT_KEYS[cls]
    key = targets[idx % len(targets)]
    if key in ARRAY_KEYS[cls]:
        a = np.frombuffer(d[key]).copy()
        a[elem % a.size] = bad
        d[key] = a.tobytes()
    else:
        d[key] = bad
    assert expect_decode_error(cls, pack(d)).reason == "non_finite"


@given(seed=st.integers(0, 2**16), i=st.integers(0, 5), j=st.integers(0, 5), rel=st.floats(1e-7, 10.0))
def test_fuzz_non_symmetric_M(seed, i, j, rel):
    if i == j:
        j = (i + 1) % 6
    d = raw(sample(DynamicsSnapshot, seed))
    M = np.frombuffer(d["M"]).reshape(6, 6).copy()
    M[i, j] += rel * np.abs(M).max()
    d["M"] = M.tobytes()
    assert expect_decode_error(DynamicsSnapshot, pack(d)).reason == "not_spd"


@given(seed=st.integers(0, 2**16), k=st.integers(0, 5), neg=st.floats(1e-6, 1e3))
def test_fuzz_indefinite_M(seed, k, neg):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    ev = rng.uniform(1.0, 100.0, 6)
    ev[k] = -neg  # a negative eigenvalue (an exactly zero one may round either way)
    M = (q * ev) @ q.T
    M = 0.5 * (M + M.T)
    d = raw(sample(DynamicsSnapshot, seed))
    d["M"] = M.tobytes()
    assert expect_decode_error(DynamicsSnapshot, pack(d)).reason == "not_spd"


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(extra=st.integers(1, 20_000), how=st.sampled_from(["pad", "field", "string"]))
def test_fuzz_oversized(cls, extra, how):
    d = raw(sample(cls))
    limit = MAX_PAYLOAD_BYTES[cls.SCHEMA]
    if how == "pad":
        data = pack(d) + bytes(limit + extra)
    elif how == "field":
        d["zz"] = bytes(limit + extra)
        data = pack(d)
    else:
        d["run"] = "x" * (limit + extra)
        data = pack(d)
    assert expect_decode_error(cls, data).reason == "too_large"


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(extra=st.dictionaries(st.one_of(st.text(min_size=1, max_size=6), st.binary(min_size=1, max_size=4)), JUNK,
                             min_size=1, max_size=3))
def test_fuzz_extra_keys(cls, extra):
    d = raw(sample(cls))
    added = {k: v for k, v in extra.items() if k not in d}
    if not added:
        return
    d.update(added)
    assert expect_decode_error(cls, pack(d)).reason in ("unknown_field", "too_large")


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
@given(drop=st.sets(st.integers(0, 30), min_size=1, max_size=4))
def test_fuzz_missing_keys(cls, drop):
    d = raw(sample(cls))
    keys = [k for k in d if k not in ("schema", "v")]
    for i in drop:
        d.pop(keys[i % len(keys)], None)
    assert expect_decode_error(cls, pack(d)).reason == "missing_field"


def finite_arrays(shape):
    n = math.prod(shape)
    return st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=n, max_size=n).map(
        lambda v: np.array(v, dtype=np.float64).reshape(shape))


@given(run=st.integers(0, U64), seq=st.integers(0, U64), t=st.integers(0, I64), legs=finite_arrays((6,)),
       rates=finite_arrays((6,)), ds=st.integers(0, 255), dw=st.integers(0, 2**32 - 1))
def test_fuzz_servo_state_round_trip(run, seq, t, legs, rates, ds, dw):
    msg = ServoState(run, seq, t, legs, rates, ds, dw)
    assert_same(msg, decode_servo_state(encode(msg)))


@given(seed=st.integers(0, 2**32 - 1), sid=st.text(max_size=64), conv=st.booleans(), it=st.integers(0, 2**31 - 1),
       res=st.floats(0.0, 1e3), scale=st.floats(1e-3, 1e4))
def test_fuzz_snapshot_round_trip(seed, sid, conv, it, res, scale):
    msg = sample(DynamicsSnapshot, seed)
    msg.M = spd_matrix(np.random.default_rng(seed), scale)
    msg.server_id, msg.fk_converged, msg.fk_iterations, msg.fk_residual_m = sid, conv, it, res
    data = encode(msg)
    assert_same(msg, decode_snapshot(data))
    assert_same(msg, decode_snapshot_into(data, DynamicsSnapshot.empty()))


@given(status=st.sampled_from(DYNAMICS_STATUSES), ctl=st.text(max_size=64), sup=st.text(max_size=128),
       rej=st.dictionaries(st.text(max_size=32), st.integers(0, U64), max_size=REJECTED_MAX_ENTRIES),
       t_s=st.floats(-1e9, 1e9), per=finite_arrays((3,)))
def test_fuzz_telemetry_round_trip(status, ctl, sup, rej, t_s, per):
    msg = sample(Telemetry)
    msg.dynamics_status, msg.controller, msg.supervisor, msg.rejected, msg.t_s, msg.period_us = \
        status, ctl, sup, rej, t_s, per
    assert_same(msg, decode_telemetry(encode(msg)))


@given(cmd=st.sampled_from(COMMANDS), reason=st.text(max_size=200), run=st.integers(0, U64), t=st.integers(0, I64))
def test_fuzz_control_round_trip(cmd, reason, run, t):
    msg = RunControl(run, cmd, t, reason)
    assert_same(msg, decode_control(encode(msg)))


# --------------------------------------------------------------------------------------------- the compiled fast paths
# decode_snapshot_into tries protocol.wire_kernels' recogniser first and falls back to the general decoder; the
# recogniser may decline anything, but what it takes must be exactly what the general decoder makes of it.

from protocol import codec as _codec  # noqa: E402
from protocol.codec import ServoStateEncoder  # noqa: E402


def both_paths(data):
    """(whether the fast path took ``data``, the general decoder's snapshot or DecodeError reason)."""
    fast = DynamicsSnapshot.empty()
    untouched = encode(fast)
    took = type(data) is bytes and _codec._decode_snapshot_fast(data, fast)
    try:
        general = _codec._decode_snapshot_into_general(data, DynamicsSnapshot.empty())
    except DecodeError as e:
        general = e.reason
    if took:
        assert isinstance(general, DynamicsSnapshot), f"the fast path took what the general decoder rejects: {general}"
        assert_same(general, fast)
    else:
        assert encode(fast) == untouched, "the fast path declined but changed its target"
    return took, general


def pack_entries(entries, header=None) -> bytes:
    """A msgpack map from ``(key, packed value bytes)`` pairs, with an optional explicit map header."""
    out = header if header is not None else msgpack.Packer().pack_map_header(len(entries))
    return out + b"".join(msgpack.packb(k) + v for k, v in entries)


def canonical_entries(msg):
    return [(k, msgpack.packb(v, use_bin_type=True)) for k, v in raw(msg).items()]


@given(seed=st.integers(0, 2**32 - 1), sid=st.text(alphabet=st.characters(max_codepoint=127), max_size=64),
       conv=st.booleans(), it=st.integers(0, 2**31 - 1), res=st.floats(0.0, 1e3), scale=st.floats(1e-3, 1e4),
       run=st.integers(0, U64), seq=st.integers(0, U64), t=st.integers(0, I64 - 10**6))
def test_fast_path_takes_every_encoded_snapshot_with_an_ascii_server_id(seed, sid, conv, it, res, scale, run, seq, t):
    msg = sample(DynamicsSnapshot, seed)
    msg.M = spd_matrix(np.random.default_rng(seed), scale)
    msg.server_id, msg.fk_converged, msg.fk_iterations, msg.fk_residual_m = sid, conv, it, res
    msg.run_id, msg.seq, msg.state_sample_time_ns = run, seq, t
    msg.compute_start_ns, msg.compute_end_ns, msg.publish_time_ns = t, t + 5, t + 10**6
    took, general = both_paths(encode(msg))
    assert took
    assert_same(msg, general)


@given(pos=st.integers(0, 10_000), byte=st.integers(0, 255), seed=st.integers(0, 50))
def test_fuzz_fast_path_byte_flip(pos, byte, seed):
    data = bytearray(encode(sample(DynamicsSnapshot, seed)))
    data[pos % len(data)] = byte
    both_paths(bytes(data))


@given(seed=st.integers(0, 2**16), cut=st.floats(0.0, 1.0, exclude_max=True), tail=st.binary(max_size=4))
def test_fuzz_fast_path_truncated_or_extended(seed, cut, tail):
    data = encode(sample(DynamicsSnapshot, seed))
    took, _ = both_paths(data[: int(cut * len(data))])
    assert not took
    if tail:
        assert both_paths(data + tail) == (False, "malformed")


@given(idx=st.integers(0, 100), value=JUNK, seed=st.integers(0, 50))
def test_fuzz_fast_path_wrong_values(idx, value, seed):
    d = raw(sample(DynamicsSnapshot, seed))
    key = list(d)[idx % len(d)]
    d[key] = value
    both_paths(pack(d))


@given(seed=st.integers(0, 2**16), which=st.sampled_from(["cs>ce", "ce>pt", "asym", "indef", "nan", "sid", "it"]))
def test_fuzz_fast_path_cross_field_and_bound_rules(seed, which):
    d = raw(sample(DynamicsSnapshot, seed))
    if which == "cs>ce":
        d["cs"] = d["ce"] + 1
    elif which == "ce>pt":
        d["ce"] = d["pt"] + 1
    elif which in ("asym", "indef"):
        M = np.frombuffer(d["M"]).reshape(6, 6).copy()
        if which == "asym":
            M[0, 1] += 1e-6 * np.abs(M).max()
        else:
            M[3, 3] = -1.0
        d["M"] = M.tobytes()
    elif which == "nan":
        a = np.frombuffer(d["J"]).copy()
        a[seed % 36] = np.nan
        d["J"] = a.tobytes()
    elif which == "sid":
        d["sid"] = "x" * 65
    else:
        d["it"] = 2**31
    assert both_paths(pack(d)) == (False, "bad_value" if which in ("cs>ce", "ce>pt", "sid", "it")
                                   else ("non_finite" if which == "nan" else "not_spd"))


def test_fast_path_declines_valid_non_canonical_payloads_and_the_general_decoder_takes_them():
    msg = sample(DynamicsSnapshot, 5)
    entries = canonical_entries(msg)
    variants = {
        "float32 residual": [(k, b"\xca" + np.array(1.5, ">f4").tobytes()) if k == "res" else (k, v)
                             for k, v in entries],
        "int64 format": [(k, b"\xd3" + np.array(msg.seq, ">i8").tobytes()) if k == "seq" else (k, v)
                         for k, v in entries],
        "non-ASCII server id": [(k, msgpack.packb("dyn-é")) if k == "sid" else (k, v) for k, v in entries],
    }
    for name, ent in variants.items():
        took, general = both_paths(pack_entries(ent))
        assert not took and isinstance(general, DynamicsSnapshot), name
    # non-canonical but recognised: another key order, a map32 header, a wider integer than needed
    shuffled = entries[::-1]
    wide = [(k, b"\xcf" + np.array(msg.seq, ">u8").tobytes()) if k == "seq" else (k, v) for k, v in entries]
    for ent, header in ((shuffled, None), (entries, b"\xdf" + np.array(len(entries), ">u4").tobytes()), (wide, None)):
        took, general = both_paths(pack_entries(ent, header))
        assert took
        assert_same(msg, general)


def test_fast_path_declines_duplicate_and_unknown_keys():
    entries = canonical_entries(sample(DynamicsSnapshot, 2))
    dup = entries[:-1] + [entries[2]]  # as many entries as the schema's, one key twice
    assert both_paths(pack_entries(dup))[0] is False
    unknown = entries[:-1] + [("zz", msgpack.packb(1))]
    assert both_paths(pack_entries(unknown)) == (False, "unknown_field")


def test_decode_snapshot_into_targets_the_fast_path_cannot_take_get_the_general_errors():
    data = encode(sample(DynamicsSnapshot))
    for attr, bad in (("M", np.asfortranarray(np.eye(6) + np.ones((6, 6)))), ("pose", np.zeros(12)[::2]),
                      ("V", np.zeros(6, dtype=np.float32)), ("G", np.zeros(5))):
        out = DynamicsSnapshot.empty()
        setattr(out, attr, bad)
        with pytest.raises(TypeError, match=f"out.{attr}"):
            decode_snapshot_into(data, out)


@given(run=st.integers(0, U64), seq=st.integers(0, U64), t=st.integers(0, I64), legs=finite_arrays((6,)),
       rates=finite_arrays((6,)), ds=st.integers(0, 255), dw=st.integers(0, 2**32 - 1))
def test_fuzz_servo_state_encoder_gives_the_general_encoders_bytes(run, seq, t, legs, rates, ds, dw):
    enc = ServoStateEncoder()
    msg = ServoState(run, seq, t, legs, rates, ds, dw)
    assert enc(msg) == encode(msg)
    msg.seq, msg.run_id = seq // 3, run // 7  # a second state, and another run id, through the same encoder
    assert enc(msg) == encode(msg)


def test_servo_state_encoder_falls_back_for_what_it_cannot_take():
    enc = ServoStateEncoder()
    base = sample(ServoState)
    cases = {"numpy int": dict(seq=np.int64(5)), "float32 legs": dict(legs_m=base.legs_m.astype(np.float32)),
             "strided rates": dict(leg_rates_mps=np.arange(12.0)[::2]), "list legs": dict(legs_m=list(base.legs_m))}
    for name, change in cases.items():
        msg = sample(ServoState)
        for k, v in change.items():
            setattr(msg, k, v)
        assert enc(msg) == encode(msg), name
    ro = sample(ServoState)
    ro.legs_m.flags.writeable = False
    assert enc(ro) == encode(ro)
    for bad, reason in ((dict(legs_m=np.full(6, np.inf)), "non_finite"), (dict(drive_state=256), "bad_value"),
                        (dict(seq=-1), "bad_value"), (dict(leg_rates_mps=np.zeros(5)), "wrong_shape")):
        msg = sample(ServoState)
        for k, v in bad.items():
            setattr(msg, k, v)
        with pytest.raises(EncodeError) as ei:
            enc(msg)
        assert ei.value.reason == reason
