"""Compiled JSON number kernels for body lines: a strict template parser and a fixed-point writer.

Reading: `parse_body_line` walks a line's bytes once in the layout the body writer writes (the
literals in LINE_KEYS, then brackets and commas), so every key, bracket and comma is checked
byte for byte, and parses each number with the strict JSON number grammar
`-?(0|[1-9][0-9]*)(\\.[0-9]+)?([eE][+-]?[0-9]+)?` straight into the output arrays. Floats are
only taken on the exact fast path (decimal mantissa of at most 18 digits and at most 2^53,
decimal exponent within +-22: the mantissa and the power of ten are exact doubles, so one
multiplication or division is correctly rounded, i.e. bit-identical to orjson); integers only
with at most 18 digits. Anything else returns a nonzero code and the caller takes its general
path.

Writing: `format_bodies` (through `bodies_text`) writes bodies' ids and rounded joint arrays as
JSON text: k = rint(x * 10^d) (the same operations as np.round(x, d)) printed as the exact
decimal k / 10^d, which a JSON reader turns into the double nearest k / 10^d, i.e. np.round's
own result (it divides the exact integer k by 10^d in one correctly rounded step). Non-finite or
huge values return a nonzero code (the callers then let orjson write the frame, NaN as null).

Helpers are called per body, never per number: numba's calls between kernels are not inlined
and cost more than the work on one number.
"""

from __future__ import annotations

import math

import numpy as np

from kinfuse.jit import kernel

OK = 0
NOT_TAKEN = 1  # a byte differs from the layout, or a number this path does not take

# The literal parts of a body line, in order (compiled in as constants: a tuple argument
# would cost more to dispatch than a short line takes to parse).
LINE_KEYS = (b'{"timestamp_usec":', b',"frame_id":', b',"bodies":[', b'{"body_id":',
             b',"joint_positions":[', b'],"joint_orientations":[', b'],"joint_confidences":[',
             b"]}", b"]}\n")
(_K_TS, _K_FID, _K_BODIES, _K_ID, _K_POS, _K_QUAT, _K_CONF, _K_END, _K_TAIL) = (
    np.frombuffer(k, np.uint8) for k in LINE_KEYS)

_POW10 = np.array([float(10**i) for i in range(23)])  # all exact doubles
_MAX_EXACT = 2**53
_MAX_DIGITS = 18  # a decimal mantissa of at most 18 digits fits int64


@kernel
def _literal(line, i, key):
    """The index after `key` at line[i], or -1 if the bytes differ."""
    for b in key:
        if line[i] != b:
            return -1
        i += 1
    return i


@kernel
def _integer(line, i):
    """-?(0|[1-9][0-9]*) of at most 18 digits at line[i]: (index after it, value), or index -1."""
    neg = line[i] == 45
    i += neg
    c = line[i]
    if c == 48:
        return i + 1, 0
    if not 49 <= c <= 57:
        return -1, 0
    start = i
    m = 0
    while 48 <= c <= 57:
        m = m * 10 + (c - 48)
        i += 1
        c = line[i]
    if i - start > _MAX_DIGITS:
        return -1, 0
    return i, -m if neg else m


@kernel
def parse_body_line(line, n_joints):
    """One body line in the writer's layout (the literals LINE_KEYS, J = n_joints joints of 3 and 4 values and J confidences per body): (code, timestamp,
    frame_id, ids (N,), positions (N, J, 3), orientations (N, J, 4), confidences (N, J) uint8);
    code OK or the reason the line is not taken.

    The line must end with its newline: not a number character, so every scan stops there
    and no read needs a bounds check. Only the tail literal holds a newline, and nothing is
    read after it."""
    opens = 0  # every '{' of a matching line is a literal's: the head's and one per body
    for c in line:
        if c == 123:
            opens += 1
    n = max(opens - 1, 0)
    J = n_joints
    ids = np.empty(n, np.int64)
    pos = np.empty(n * J * 3)
    quat = np.empty(n * J * 4)
    conf = np.empty(n * J, np.uint8)
    fail = (NOT_TAKEN, 0, 0, ids, pos.reshape((n, J, 3)), quat.reshape((n, J, 4)),
            conf.reshape((n, J)))
    if len(line) == 0 or line[len(line) - 1] != 10:
        return fail
    i = _literal(line, 0, _K_TS)
    if i < 0:
        return fail
    i, ts = _integer(line, i)
    if i < 0:
        return fail
    i = _literal(line, i, _K_FID)
    if i < 0:
        return fail
    i, fid = _integer(line, i)
    if i < 0:
        return fail
    i = _literal(line, i, _K_BODIES)
    if i < 0:
        return fail
    k = 0
    if line[i] != 93:  # not `[]`: bodies
        while True:
            if k >= n:
                return fail
            i = _literal(line, i, _K_ID)
            if i < 0:
                return fail
            i, body_id = _integer(line, i)
            if i < 0:
                return fail
            ids[k] = body_id
            i = _literal(line, i, _K_POS)
            if i < 0:
                return fail
            for a in range(2):  # positions, then orientations
                out = pos if a == 0 else quat
                width = 3 if a == 0 else 4
                if a:
                    i = _literal(line, i, _K_QUAT)
                    if i < 0:
                        return fail
                at = k * J * width
                for j in range(J):
                    if j:
                        if line[i] != 44:
                            return fail
                        i += 1
                    if line[i] != 91:
                        return fail
                    i += 1
                    for c in range(width):
                        if c:
                            if line[i] != 44:
                                return fail
                            i += 1
                        # -?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?: mantissa m of nd
                        # digits, exponent e10
                        neg = line[i] == 45
                        i += neg  # no branch: signs are random, mispredictions cost more
                        ch = line[i]
                        m = 0
                        nd = 0
                        if ch == 48:  # no leading zeros
                            i += 1
                        elif 49 <= ch <= 57:
                            start = i
                            while 48 <= ch <= 57:
                                m = m * 10 + (ch - 48)
                                i += 1
                                ch = line[i]
                            nd = i - start
                        else:
                            return fail
                        integer = True
                        e10 = 0
                        ch = line[i]
                        if ch == 46:  # '.'
                            integer = False
                            i += 1
                            ch = line[i]
                            if not 48 <= ch <= 57:
                                return fail
                            start = i
                            while 48 <= ch <= 57:
                                m = m * 10 + (ch - 48)
                                i += 1
                                ch = line[i]
                            nd += i - start
                            e10 = start - i
                        if ch == 101 or ch == 69:  # 'e' 'E'
                            integer = False
                            i += 1
                            ch = line[i]
                            eneg = ch == 45
                            if eneg or ch == 43:
                                i += 1
                                ch = line[i]
                            if not 48 <= ch <= 57:
                                return fail
                            e = 0
                            while 48 <= ch <= 57:
                                if e < 100_000:  # far outside the fast path; stop growing
                                    e = e * 10 + (ch - 48)
                                i += 1
                                ch = line[i]
                            e10 += -e if eneg else e
                        if nd > _MAX_DIGITS:  # m wrapped around: the general path's number
                            return fail
                        if m == 0:
                            v = 0.0
                            neg = neg and not integer  # "-0" is the integer 0, "-0.0" is -0.0
                        elif m > _MAX_EXACT:
                            return fail
                        elif e10 >= 0:
                            if e10 > 22:
                                return fail
                            v = m * _POW10[e10]
                        else:
                            if e10 < -22:
                                return fail
                            v = m / _POW10[-e10]
                        out[at] = v * (1.0 - 2.0 * neg)  # exact, and no branch
                        at += 1
                    if line[i] != 93:
                        return fail
                    i += 1
            i = _literal(line, i, _K_CONF)
            if i < 0:
                return fail
            at = k * J
            for j in range(J):  # each an integer 0..3: one digit
                if j:
                    if line[i] != 44:
                        return fail
                    i += 1
                ch = line[i]
                if not 48 <= ch <= 51:
                    return fail
                conf[at + j] = ch - 48
                i += 1
            i = _literal(line, i, _K_END)
            if i < 0:
                return fail
            k += 1
            if line[i] != 44:  # ','
                break
            i += 1
    if k != n:
        return fail
    i = _literal(line, i, _K_TAIL)
    if i != len(line):
        return fail
    return (OK, ts, fid, ids, pos.reshape((n, J, 3)), quat.reshape((n, J, 4)),
            conf.reshape((n, J)))


# --- writing ---------------------------------------------------------------------------------

_MAX_SCALED = 1e15  # |k| below this: an exact int64 of at most 15 digits
_INT64_MIN = -(2**63)
_POW10_INT = np.array([10**i for i in range(19)], np.int64)
_POW10_UINT = _POW10_INT.astype(np.uint64)
_U10, _U100 = np.uint64(10), np.uint64(100)
_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), np.uint8)
_INT64_MIN_TEXT = np.frombuffer(str(-(2**63)).encode(), np.uint8)


@kernel
def _n_digits(v):
    """Decimal digits of v >= 0 (1 for 0)."""
    n = 1
    while n < 19 and v >= _POW10_INT[n]:
        n += 1
    return n


@kernel
def _put_digits(buf, end, v, count):
    """Write the last `count` decimal digits of v >= 0 ending before buf[end], two at a time;
    v without them."""
    while count >= 2:
        r = v % 100
        v //= 100
        end -= 2
        buf[end] = _PAIRS[2 * r]
        buf[end + 1] = _PAIRS[2 * r + 1]
        count -= 2
    if count:
        buf[end - 1] = 48 + v % 10
        v //= 10
    return v


@kernel
def _put_int(buf, o, v):
    if v < 0:
        if v == _INT64_MIN:
            return _put(buf, o, _INT64_MIN_TEXT)
        buf[o] = 45
        o += 1
        v = -v
    end = o + _n_digits(v)
    _put_digits(buf, end, v, end - o)
    return end


@kernel
def _put(buf, o, text):
    for b in text:
        buf[o] = b
        o += 1
    return o


@kernel
def _put_key(buf, o, keys, key_ends, k):
    """Write key k of the concatenated `keys` (key k ends at key_ends[k])."""
    for t in range(key_ends[k - 1] if k else 0, key_ends[k]):
        buf[o] = keys[t]
        o += 1
    return o


@kernel
def format_bodies(ids, pos, quat, conf, pos_decimals, quat_decimals, keys, key_ends):
    """Bodies as JSON text, back to back: per body i, `key0 id key1 [[x,y,z],...]
    key2 [[w,x,y,z],...] key3 [c,...] key4`, then key5 between bodies (the six keys, quotes,
    colons and commas included, concatenated in `keys`, key k ending at key_ends[k]; one array,
    not a tuple of six, which would cost more to dispatch), values rounded as
    np.round(a, decimals) (1 <= decimals <= 9), ids and confidences as integers: (code, text,
    ends) with body i in text[ends[i - 1]:ends[i]] (ends[-1] = 0; from body 1 on, led by the
    separator); code nonzero when a value is not finite or too large (|rounded| >= 1e15 /
    10^decimals).

    Each value x is written as the decimal k / 10^d of k = rint(x * 10^d): a sign (also of
    -0.0), at least one digit on each side of the point, trailing zeros of the fraction
    dropped. (The digit writing is inline: numba calls per value cost more than the work.)"""
    n, J = conf.shape
    key_bytes = len(keys)
    per_value = 20  # sign, 16 digits, point, comma, slack
    size = n * (key_bytes + 24 + J * (7 * per_value + 3 * 4))
    buf = np.empty(size + 16, np.uint8)
    ends = np.zeros(n, np.int64)
    o = 0
    for i in range(n):
        if i:
            o = _put_key(buf, o, keys, key_ends, 5)
        o = _put_key(buf, o, keys, key_ends, 0)
        o = _put_int(buf, o, ids[i])
        for a in range(2):  # positions, then orientations
            values = pos if a == 0 else quat
            width = 3 if a == 0 else 4
            decimals = pos_decimals if a == 0 else quat_decimals
            scale = _POW10[decimals]
            o = _put_key(buf, o, keys, key_ends, 1 + a)
            buf[o] = 91
            o += 1
            for j in range(J):
                buf[o] = 91
                o += 1
                for c in range(width):
                    k = np.rint(values[i, j, c] * scale)
                    if not abs(k) < _MAX_SCALED:  # NaN too
                        return 1, buf[:0], ends
                    buf[o] = 45  # the sign without a branch (signs are random)
                    o += math.copysign(1.0, k) < 0
                    v = np.uint64(abs(k))  # unsigned: no floor-division fix-ups
                    nd = decimals + 1  # digits: the fraction's and at least one whole
                    while nd < 16 and v >= _POW10_UINT[nd]:
                        nd += 1
                    end = o + nd + 1
                    p = end  # digits last first, two at a time: fraction, point, whole
                    for _ in range(decimals // 2):
                        r = (v % _U100) * 2
                        v //= _U100
                        p -= 2
                        buf[p] = _PAIRS[r]
                        buf[p + 1] = _PAIRS[r + 1]
                    if decimals % 2:
                        p -= 1
                        buf[p] = 48 + v % _U10
                        v //= _U10
                    p -= 1
                    buf[p] = 46
                    while v >= _U10:
                        r = (v % _U100) * 2
                        v //= _U100
                        p -= 2
                        buf[p] = _PAIRS[r]
                        buf[p + 1] = _PAIRS[r + 1]
                    if p > o:
                        buf[o] = 48 + v
                    point = end - 1 - decimals
                    while end > point + 2 and buf[end - 1] == 48:  # trailing zeros, keep one
                        end -= 1
                    o = end
                    buf[o] = 44
                    o += 1
                buf[o - 1] = 93
                buf[o] = 44
                o += 1
            buf[o - 1] = 93
        o = _put_key(buf, o, keys, key_ends, 3)
        buf[o] = 91
        o += 1
        for j in range(J):
            c = conf[i, j]
            if c >= 100:
                buf[o] = 48 + c // 100
                o += 1
            if c >= 10:
                buf[o] = 48 + (c // 10) % 10
                o += 1
            buf[o] = 48 + c % 10
            buf[o + 1] = 44
            o += 2
        buf[o - 1] = 93
        o = _put_key(buf, o, keys, key_ends, 4)
        ends[i] = o
    return 0, buf[:o], ends


def body_keys(*keys: bytes) -> tuple[np.ndarray, np.ndarray]:
    """The six key texts of format_bodies as the arrays it takes (keys, key_ends)."""
    assert len(keys) == 6
    return (np.frombuffer(b"".join(keys), np.uint8),
            np.cumsum([len(k) for k in keys]).astype(np.int64))


def bodies_text(ids, pos, quat, conf, pos_decimals: int, quat_decimals: int, keys):
    """format_bodies for arrays it can take exactly: (text as a memoryview, ends), or None when
    the caller must take its general writer (other dtypes or shapes, non-finite or huge
    values)."""
    if not (pos.dtype == np.float64 and quat.dtype == np.float64 and conf.dtype == np.uint8
            and ids.dtype.kind == "i" and conf.ndim == 2 and 1 <= pos_decimals <= 9
            and 1 <= quat_decimals <= 9):
        return None
    n, J = conf.shape
    if ids.shape != (n,) or pos.shape != (n, J, 3) or quat.shape != (n, J, 4) or not J:
        return None
    code, text, ends = format_bodies(
        np.ascontiguousarray(ids, np.int64), np.ascontiguousarray(pos),
        np.ascontiguousarray(quat), np.ascontiguousarray(conf), pos_decimals, quat_decimals,
        *keys)
    if code:
        return None
    return memoryview(text), ends.tolist()  # slices of a memoryview copy nothing
