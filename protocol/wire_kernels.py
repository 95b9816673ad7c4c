"""Compiled fast paths of the codec: the snapshot decoder and the servo-state encoder, as numba kernels.

They apply ``protocol.codec``'s one rule table (``_SPECS``, turned into arrays by
``codec._FastTable``), not rules of their own. The decoder is a *recogniser*: it accepts a
payload only when it is the canonical msgpack form of a message that passes every rule of the
table, and otherwise declines (returns ``DECLINED``) without deciding anything; the codec
then runs its general decoder on the same payload, which accepts or rejects it with the
reason it always gave. So the fast path can only be faster, never more lenient:
``tests/unit/test_protocol_codec.py`` checks that it never accepts what the general decoder
rejects and that what it accepts decodes to the very same message.

What it recognises (what ``msgpack.packb`` of the codec's own encoder emits, in any key
order): a map (fixmap, map16 or map32) whose keys are short ASCII strings (fixstr or str8);
non-negative integers as positive fixint or uint8/16/32/64; float64 (``0xcb``); bools; ASCII
strings (fixstr, str8, str16); bin8/bin16/bin32 arrays of raw little-endian float64 (on a
little-endian host only); no duplicate key, no trailing byte. Anything else (float32, signed
integer formats, non-ASCII strings, a big-endian host) is left to the general decoder.

Nothing here allocates: outputs go to preallocated arrays, floats are taken from their bits
with an LLVM bitcast.
"""

from __future__ import annotations

import sys

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from spm_model.linalg import is_symmetric_positive_definite

#: The decoder's answer when it leaves a payload to the general decoder.
DECLINED = 1
#: Field kinds, as ``protocol.codec`` numbers them, plus the two header entries of every map.
K_INT, K_F64, K_BOOL, K_STR, K_ENUM, K_ARR, K_COUNTS, K_SCHEMA, K_VERSION = range(9)
#: Columns of a row of the fast table: kind, key offset and length in the key bytes, then per kind
#: a (STR: max characters; ARR: byte length; SCHEMA: offset of the schema name; VERSION: the version),
#: b (SCHEMA: length of the schema name), and the bounds: INT lo, hi (uint64 bits), F64 lo (float64 bits).
R_KIND, R_KEY, R_KEYLEN, R_A, R_B, R_LO, R_HI = range(7)
ROW_WIDTH = 7
#: The table's two rows after the fields' (``n`` of them): the snapshot's cross-field rules (the three
#: ordered timestamps, M, and the bits of the SPD tolerance) and the rows of its arrays in order.
P_CS, P_CE, P_PT, P_M, P_TOL = range(5)
#: The decoder's work area (float64): two 6x6 matrices, then one float per row.
WORK_FLOATS0 = 72

LITTLE_ENDIAN_HOST = sys.byteorder == "little"

# The entry points have explicit signatures: no compilation can happen at a call, and a target of
# another type (read-only, not contiguous, not float64) is a TypeError the codec answers by
# taking its general path, which says what was wrong.
_PAYLOAD = types.Bytes(types.uint8, 1, "C", readonly=True)
_V, _M = types.float64[::1], types.float64[:, ::1]
_DECODE_SIG = types.int64(_PAYLOAD, types.int64[:, ::1], types.uint8[::1], types.uint64[::1], _V, _V, _V, _M, _V, _V,
                          _M)
_ENCODE_SIG = types.int64(types.uint8[::1], types.int64, types.uint8[::1], types.int64[:, ::1], types.int64,
                          types.int64, _V, _V, types.int64, types.int64)


@intrinsic
def _f64_from_bits(typingctx, x):
    """The float64 whose IEEE 754 bits are the uint64 ``x`` (no arithmetic, no memory)."""
    if x != types.uint64:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.uint64), codegen


@intrinsic
def _bits_of_f64(typingctx, x):
    """The IEEE 754 bits of the float64 ``x`` as a uint64."""
    if x != types.float64:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.uint64(types.float64), codegen


@njit(cache=True, nogil=True)
def _be(data, p, nbytes):
    """The big-endian unsigned integer of ``nbytes`` bytes at ``data[p]``, as uint64."""
    x = np.uint64(0)
    for i in range(nbytes):
        x = (x << np.uint64(8)) | np.uint64(data[p + i])
    return x


@intrinsic
def _load_u64(typingctx, buf, p):
    """The 8 bytes at ``buf[p]`` as one native uint64 (an unaligned load; the caller checks ``p + 8 <= len``)."""
    if not isinstance(buf, types.Buffer) or buf.dtype != types.uint8:
        return None

    def codegen(context, builder, sig, args):
        arr = context.make_array(sig.args[0])(context, builder, args[0])
        ptr = builder.bitcast(builder.gep(arr.data, [args[1]]), ir.IntType(64).as_pointer())
        return builder.load(ptr, align=1)

    return types.uint64(buf, types.intp), codegen


@njit(cache=True, nogil=True)
def _le_u64(data, p):
    """The little-endian uint64 at ``data[p]``: one load on a little-endian host, byte by byte otherwise."""
    if LITTLE_ENDIAN_HOST:
        return _load_u64(data, p)
    x = np.uint64(0)
    for i in range(7, -1, -1):
        x = (x << np.uint64(8)) | np.uint64(data[p + i])
    return x


@njit(cache=True, nogil=True)
def _le_f64(data, p):
    """The little-endian float64 at ``data[p]``."""
    return _f64_from_bits(_le_u64(data, p))


@njit(cache=True, nogil=True)
def _finite_le(data, p, n):
    """Every one of the ``n`` little-endian float64 at ``data[p]`` is finite (its exponent is not all ones)."""
    for i in range(n):
        if (_le_u64(data, p + 8 * i) >> np.uint64(52)) & np.uint64(0x7FF) == np.uint64(0x7FF):
            return False
    return True


@njit(cache=True, nogil=True)
def _str_header(data, p, n):
    """``(start, length)`` of a fixstr/str8/str16 at ``p``, or ``(-1, 0)`` if there is none within ``n``."""
    if p >= n:
        return -1, 0
    b = data[p]
    if 0xA0 <= b <= 0xBF:
        ln, s = np.int64(b) - 0xA0, p + 1
    elif b == 0xD9 and p + 2 <= n:
        ln, s = np.int64(data[p + 1]), p + 2
    elif b == 0xDA and p + 3 <= n:
        ln, s = np.int64(_be(data, p + 1, 2)), p + 3
    else:
        return -1, 0
    if s + ln > n:
        return -1, 0
    return s, ln


@njit(cache=True, nogil=True)
def _same_bytes(data, s, ln, ref, r0, rn):
    if ln != rn:
        return False
    for i in range(ln):
        if data[s + i] != ref[r0 + i]:
            return False
    return True


@njit(cache=True, nogil=True)
def parse_canonical(data, tab, nr, keys, ival, work):
    """Recognise a canonical payload of the table's schema that passes every per-field rule.

    Parameters
    ----------
    data : bytes
        The payload (its size already checked against the schema's limit by the caller).
    tab : (nr + 2, ROW_WIDTH) int64
        The fast table: one row per field plus the ``schema`` and ``v`` entries (``R_*``
        columns), then the cross-field row and the array row (unused here).
    nr : int
        The number of rows of entries (fields, ``schema`` and ``v``): the map's size.
    keys : (k,) uint8
        The key bytes and the schema name the rows point into.
    ival : (3 nr,) uint64
        Out: integer and bool values, then ``start`` and ``length`` in ``data`` of strings and
        arrays (``ival[nr + i] == 0``: entry ``i`` not seen; no entry starts at byte 0).
    work : (WORK_FLOATS0 + nr,) float64
        Out: float values from ``WORK_FLOATS0`` on.

    Returns
    -------
    int
        0 if recognised and valid, ``DECLINED`` otherwise (the general decoder decides).
    """
    n = len(data)
    for i in range(nr):
        ival[nr + i] = 0
    if n < 1:
        return DECLINED
    b = data[0]
    if 0x80 <= b <= 0x8F:
        count, p = np.int64(b) - 0x80, 1
    elif b == 0xDE and n >= 3:
        count, p = np.int64(_be(data, 1, 2)), 3
    elif b == 0xDF and n >= 5:
        count, p = np.int64(_be(data, 1, 4)), 5
    else:
        return DECLINED
    if count != nr:
        return DECLINED
    guess = nr - 2  # the canonical order: schema, v, then the fields in the table's order
    for _ in range(count):
        ks, kn = _str_header(data, p, n)
        if ks < 0:
            return DECLINED
        r = -1
        if _same_bytes(data, ks, kn, keys, tab[guess, R_KEY], tab[guess, R_KEYLEN]):
            r = guess
        else:
            for i in range(nr):
                if _same_bytes(data, ks, kn, keys, tab[i, R_KEY], tab[i, R_KEYLEN]):
                    r = i
                    break
        if r < 0 or ival[nr + r] != 0:
            return DECLINED  # an unknown or a repeated key
        guess = r + 1 if r + 1 < nr else 0
        p = ks + kn
        if p >= n:
            return DECLINED
        t = data[p]
        ival[nr + r] = p  # seen (a value never starts at byte 0); strings and arrays overwrite it
        kind = tab[r, R_KIND]
        if kind == K_INT or kind == K_VERSION:
            if t <= 0x7F:
                x, p = np.uint64(t), p + 1
            elif 0xCC <= t <= 0xCF:
                w = np.int64(1) << (np.int64(t) - 0xCC)
                if p + 1 + w > n:
                    return DECLINED
                x, p = _be(data, p + 1, w), p + 1 + w
            else:
                return DECLINED
            if kind == K_VERSION:
                if x != np.uint64(tab[r, R_A]):
                    return DECLINED
            elif x < np.uint64(tab[r, R_LO]) or x > np.uint64(tab[r, R_HI]):
                return DECLINED
            ival[r] = x
        elif kind == K_F64:
            if t != 0xCB or p + 9 > n:
                return DECLINED
            v = _f64_from_bits(_be(data, p + 1, 8))
            if not (abs(v) < np.inf) or v < _f64_from_bits(np.uint64(tab[r, R_LO])):
                return DECLINED
            work[WORK_FLOATS0 + r] = v
            p += 9
        elif kind == K_BOOL:
            if t == 0xC2:
                ival[r] = 0
            elif t == 0xC3:
                ival[r] = 1
            else:
                return DECLINED
            p += 1
        elif kind == K_STR or kind == K_SCHEMA:
            s, ln = _str_header(data, p, n)
            if s < 0:
                return DECLINED
            for i in range(ln):
                if data[s + i] >= 0x80:
                    return DECLINED  # not ASCII: characters are not bytes; the general decoder counts them
            if kind == K_SCHEMA:
                if not _same_bytes(data, s, ln, keys, tab[r, R_A], tab[r, R_B]):
                    return DECLINED
            elif ln > tab[r, R_A]:
                return DECLINED
            ival[nr + r] = s
            ival[2 * nr + r] = ln
            p = s + ln
        elif kind == K_ARR:
            if not LITTLE_ENDIAN_HOST:
                return DECLINED
            if t == 0xC4 and p + 2 <= n:
                ln, s = np.int64(data[p + 1]), p + 2
            elif t == 0xC5 and p + 3 <= n:
                ln, s = np.int64(_be(data, p + 1, 2)), p + 3
            elif t == 0xC6 and p + 5 <= n:
                ln, s = np.int64(_be(data, p + 1, 4)), p + 5
            else:
                return DECLINED
            if ln != tab[r, R_A] or s + ln > n or not _finite_le(data, s, ln // 8):
                return DECLINED
            ival[nr + r] = s
            ival[2 * nr + r] = ln
            p = s + ln
        else:
            return DECLINED  # enums and count maps: the general decoder's
    if p != n:
        return DECLINED  # trailing bytes
    return 0


@njit(cache=True, nogil=True)
def _fill1(data, s, out):
    for i in range(out.shape[0]):
        out[i] = _le_f64(data, s + 8 * i)


@njit(cache=True, nogil=True)
def _fill2(data, s, out):
    m = out.shape[1]
    for i in range(out.shape[0]):
        for j in range(m):
            out[i, j] = _le_f64(data, s + 8 * (i * m + j))


@njit(_DECODE_SIG, cache=True, nogil=True)
def decode_snapshot_fast(data, tab, keys, ival, work, pose, twist, M, V, G, J):
    """The snapshot's fast decoder: ``parse_canonical``, the cross-field rules, then the arrays into the targets.

    ``tab``'s row ``nr`` holds the cross-field rules (``P_*``: the rows of the ordered timestamps
    and of M, and the bits of M's relative asymmetry tolerance), row ``nr + 1`` the rows of pose,
    twist, M, V, G, J. ``work[0:72]`` is scratch for the SPD check. The targets are written only
    once everything has passed (on ``DECLINED`` they are unchanged); a target of the wrong shape
    declines too, and the caller's general path raises its ``TypeError``.
    """
    if pose.shape[0] != 6 or twist.shape[0] != 6 or V.shape[0] != 6 or G.shape[0] != 6 or M.shape[0] != 6 \
            or M.shape[1] != 6 or J.shape[0] != 6 or J.shape[1] != 6:
        return DECLINED
    nr = tab.shape[0] - 2
    if parse_canonical(data, tab, nr, keys, ival, work) != 0:
        return DECLINED
    post = tab[nr]
    if not (ival[post[P_CS]] <= ival[post[P_CE]] <= ival[post[P_PT]]):
        return DECLINED
    cand = work[0:36].reshape(6, 6)
    _fill2(data, np.int64(ival[nr + post[P_M]]), cand)
    if not is_symmetric_positive_definite(cand, work[36:72].reshape(6, 6), _f64_from_bits(np.uint64(post[P_TOL]))):
        return DECLINED
    arr = tab[nr + 1]
    _fill1(data, np.int64(ival[nr + arr[0]]), pose)
    _fill1(data, np.int64(ival[nr + arr[1]]), twist)
    for i in range(6):
        for j in range(6):
            M[i, j] = cand[i, j]
    _fill1(data, np.int64(ival[nr + arr[3]]), V)
    _fill1(data, np.int64(ival[nr + arr[4]]), G)
    _fill2(data, np.int64(ival[nr + arr[5]]), J)
    return 0


@njit(cache=True, nogil=True)
def _put_uint(buf, p, x):
    """msgpack's shortest form of the non-negative int ``x`` at ``buf[p]`` (as ``msgpack.packb``); returns the end."""
    if x < 0x80:
        buf[p] = x
        return p + 1
    if x < 0x100:
        buf[p] = 0xCC
        w = 1
    elif x < 0x10000:
        buf[p] = 0xCD
        w = 2
    elif x < 0x100000000:
        buf[p] = 0xCE
        w = 4
    else:
        buf[p] = 0xCF
        w = 8
    for i in range(w):
        buf[p + w - i] = (x >> (8 * i)) & 0xFF
    return p + 1 + w


@njit(cache=True, nogil=True)
def _put_bytes(buf, p, src, s, n):
    for i in range(n):
        buf[p + i] = src[s + i]
    return p + n


@njit(cache=True, nogil=True)
def _put_f64_bin(buf, p, a):
    """bin8 of the six float64 of ``a`` as raw little-endian bytes; returns the end."""
    buf[p] = 0xC4
    buf[p + 1] = 48
    p += 2
    for j in range(6):
        x = _bits_of_f64(a[j])
        for i in range(8):
            buf[p + i] = (x >> np.uint64(8 * i)) & np.uint64(0xFF)
        p += 8
    return p


@njit(_ENCODE_SIG, cache=True, nogil=True)
def encode_servo_state_fast(buf, start, keys, key_spans, seq, t_ns, legs, rates, drive_state, drive_status):
    """The servo state's fields after the cached header (map, schema, version, run id) at ``buf[start]``.

    ``keys``/``key_spans`` (6, 2): the packed keys ``seq, t, l, ld, ds, dw`` (the table's). Integers
    are non-negative int64 (checked by the caller against the table's bounds). Returns the
    payload's length, or -1 if an array is not six finite values (the general encoder then
    raises its ``EncodeError``).
    """
    if legs.shape[0] != 6 or rates.shape[0] != 6:
        return -1
    for j in range(6):
        if not (abs(legs[j]) < np.inf and abs(rates[j]) < np.inf):
            return -1
    p = _put_bytes(buf, start, keys, key_spans[0, 0], key_spans[0, 1])
    p = _put_uint(buf, p, seq)
    p = _put_bytes(buf, p, keys, key_spans[1, 0], key_spans[1, 1])
    p = _put_uint(buf, p, t_ns)
    p = _put_bytes(buf, p, keys, key_spans[2, 0], key_spans[2, 1])
    p = _put_f64_bin(buf, p, legs)
    p = _put_bytes(buf, p, keys, key_spans[3, 0], key_spans[3, 1])
    p = _put_f64_bin(buf, p, rates)
    p = _put_bytes(buf, p, keys, key_spans[4, 0], key_spans[4, 1])
    p = _put_uint(buf, p, drive_state)
    p = _put_bytes(buf, p, keys, key_spans[5, 0], key_spans[5, 1])
    p = _put_uint(buf, p, drive_status)
    return p
