"""Compiled JSON number kernels for body lines: a strict template parser and a fixed-point writer.

Reading: `parse_body_line` walks a line's bytes once against a template (literal bytes, plus
one control byte per number slot, see SLOT_*), so every key, bracket and comma is checked byte
for byte, and parses each slot with the strict JSON number grammar
`-?(0|[1-9][0-9]*)(\\.[0-9]+)?([eE][+-]?[0-9]+)?` straight into the output arrays. Floats are
only taken on the exact fast path (decimal mantissa <= 2^53, decimal exponent within +-22: the
mantissa and the power of ten are exact doubles, so one multiplication or division is correctly
rounded, i.e. bit-identical to orjson); anything else returns a nonzero code and the caller takes
its general path.

Writing: `format_joints` writes rounded joint arrays as JSON text: k = rint(x * 10^d) (the same
operations as np.round(x, d)) printed as the exact decimal k / 10^d, which a JSON reader turns
into the double nearest k / 10^d, i.e. np.round's own result (it divides the exact integer k by
10^d in one correctly rounded step). Non-finite or huge values return a nonzero code.
"""

from __future__ import annotations

import math

import numpy as np

from kinfuse.jit import kernel

# Template control bytes (JSON text outside strings has no bytes below 0x09).
SLOT_HEAD_INT = 1  # timestamp_usec, then frame_id: int64
SLOT_ID = 2  # body_id: int64
SLOT_POSITION = 3  # float64
SLOT_ORIENTATION = 4  # float64
SLOT_CONFIDENCE = 5  # an integer 0..3

OK = 0
BAD_STRUCTURE = 1  # a byte differs from the template (or the line ends early or late)
BAD_NUMBER = 2  # not a JSON number, or not one this path takes (type, range, precision)

_POW10 = np.array([float(10**i) for i in range(23)])  # all exact doubles
_MAX_EXACT = 2**53
_MAX_DIGITS = 18  # a decimal mantissa of at most 18 digits fits int64


@kernel
def _walk(line, i, tpl, heads, ids, pos, quat, conf, at):
    """Match template `tpl` from line[i], filling the slots; the next index, or -1 - code.
    `at` holds the next index into heads, ids, pos, quat, conf. The line must end with its
    newline: no number character, so every scan stops there without a bounds check."""
    a_head, a_id, a_pos, a_quat, a_conf = at[0], at[1], at[2], at[3], at[4]
    for t in range(len(tpl)):
        slot = tpl[t]
        if slot > SLOT_CONFIDENCE:  # a literal byte
            if line[i] != slot:
                return -1 - BAD_STRUCTURE
            i += 1
            continue
        # -?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)? as mantissa m (nd digits), exponent
        neg = line[i] == 45
        if neg:
            i += 1
        c = line[i]
        m = 0
        nd = 0
        if c == 48:  # no leading zeros
            i += 1
        elif 49 <= c <= 57:
            while 48 <= c <= 57:
                m = m * 10 + (c - 48)
                nd += 1
                i += 1
                c = line[i]
        else:
            return -1 - BAD_NUMBER
        integer = True
        e10 = 0
        c = line[i]
        if c == 46:  # '.'
            integer = False
            i += 1
            c = line[i]
            if not 48 <= c <= 57:
                return -1 - BAD_NUMBER
            while 48 <= c <= 57:
                m = m * 10 + (c - 48)
                nd += 1
                e10 -= 1
                i += 1
                c = line[i]
        if c == 101 or c == 69:  # 'e' 'E'
            integer = False
            i += 1
            c = line[i]
            eneg = c == 45
            if eneg or c == 43:
                i += 1
                c = line[i]
            if not 48 <= c <= 57:
                return -1 - BAD_NUMBER
            e = 0
            while 48 <= c <= 57:
                if e < 100_000:  # far outside the fast path already; stop growing
                    e = e * 10 + (c - 48)
                i += 1
                c = line[i]
            e10 += -e if eneg else e
        if nd > _MAX_DIGITS:  # m wrapped around: only the general path can read this number
            return -1 - BAD_NUMBER
        if slot == SLOT_POSITION or slot == SLOT_ORIENTATION:
            if m == 0:
                v = 0.0
                neg = neg and not integer  # "-0" is the integer 0, "-0.0" the float -0.0
            elif m > _MAX_EXACT:
                return -1 - BAD_NUMBER
            elif e10 >= 0:
                if e10 > 22:
                    return -1 - BAD_NUMBER
                v = m * _POW10[e10]
            else:
                if e10 < -22:
                    return -1 - BAD_NUMBER
                v = m / _POW10[-e10]
            if neg:
                v = -v
            if slot == SLOT_POSITION:
                pos[a_pos] = v
                a_pos += 1
            else:
                quat[a_quat] = v
                a_quat += 1
            continue
        if not integer:
            return -1 - BAD_NUMBER
        if slot == SLOT_CONFIDENCE:
            if neg or m > 3:
                return -1 - BAD_NUMBER
            conf[a_conf] = m
            a_conf += 1
        elif slot == SLOT_ID:
            ids[a_id] = -m if neg else m
            a_id += 1
        else:
            heads[a_head] = -m if neg else m
            a_head += 1
    at[0], at[1], at[2], at[3], at[4] = a_head, a_id, a_pos, a_quat, a_conf
    return i


@kernel
def parse_body_line(line, head, body, tail, n_joints):
    """One body line against the templates head, body (repeated, comma separated) and tail:
    (code, timestamp, frame_id, ids (N,), positions (N, J, 3), orientations (N, J, 4),
    confidences (N, J) uint8); code OK or the reason the line is not taken."""
    opens = 0  # every '{' of a matching line is a template's: the head's and one per body
    for c in line:
        if c == 123:
            opens += 1
    n = max(opens - 1, 0)
    J = n_joints
    heads = np.zeros(2, np.int64)
    ids = np.empty(n, np.int64)
    pos = np.empty(n * J * 3)
    quat = np.empty(n * J * 4)
    conf = np.empty(n * J, np.uint8)
    at = np.zeros(5, np.int64)
    code = OK
    if len(line) == 0 or line[len(line) - 1] != 10:
        return (BAD_STRUCTURE, 0, 0, ids, pos.reshape((n, J, 3)), quat.reshape((n, J, 4)),
                conf.reshape((n, J)))
    i = _walk(line, 0, head, heads, ids, pos, quat, conf, at)
    k = 0
    if i >= 0 and i < len(line) and line[i] != 93:  # not `[]`: bodies
        while True:
            if k >= n:
                i = -1 - BAD_STRUCTURE
                break
            i = _walk(line, i, body, heads, ids, pos, quat, conf, at)
            if i < 0:
                break
            k += 1
            if i < len(line) and line[i] == 44:  # ','
                i += 1
            else:
                break
    if i >= 0 and k != n:
        i = -1 - BAD_STRUCTURE
    if i >= 0:
        i = _walk(line, i, tail, heads, ids, pos, quat, conf, at)
    if i >= 0 and i != len(line):
        i = -1 - BAD_STRUCTURE
    if i < 0:
        code = -1 - i
    return (code, heads[0], heads[1], ids, pos.reshape((n, J, 3)), quat.reshape((n, J, 4)),
            conf.reshape((n, J)))


# --- writing ---------------------------------------------------------------------------------

_MAX_SCALED = 1e15  # |k| below this: an exact int64 with at most 15 digits


@kernel
def _put_fixed(buf, o, k, decimals):
    """Write the integer-valued double k as the decimal k / 10^decimals at buf[o]: the sign
    (also of -0.0), at least one digit before and one after the point, trailing zeros of the
    fraction dropped; the index after it."""
    if math.copysign(1.0, k) < 0:
        buf[o] = 45
        o += 1
        k = -k
    v = np.int64(k)
    digits = np.empty(24, np.uint8)  # reversed digits, at least decimals + 1 of them
    nd = 0
    while v > 0 or nd <= decimals:
        digits[nd] = 48 + v % 10
        v //= 10
        nd += 1
    lo = 0  # fraction digits worth writing: drop trailing zeros, keep one
    while lo < decimals - 1 and digits[lo] == 48:
        lo += 1
    for d in range(nd - 1, decimals - 1, -1):
        buf[o] = digits[d]
        o += 1
    if decimals > 0:
        buf[o] = 46
        o += 1
        for d in range(decimals - 1, lo - 1, -1):
            buf[o] = digits[d]
            o += 1
    return o


@kernel
def _put_int(buf, o, v):
    if v < 0:
        buf[o] = 45
        o += 1
    digits = np.empty(24, np.uint8)
    nd = 0
    while True:
        r = v % 10
        digits[nd] = 48 + (r if v >= 0 else (10 - r) % 10)
        v = v // 10 if v >= 0 else -((-v) // 10)
        nd += 1
        if v == 0:
            break
    for d in range(nd - 1, -1, -1):
        buf[o] = digits[d]
        o += 1
    return o


@kernel
def _put(buf, o, text):
    for b in text:
        buf[o] = b
        o += 1
    return o


@kernel
def format_joints(pos, quat, conf, pos_decimals, quat_decimals, pos_key, quat_key, conf_key):
    """Per body i, the text `<pos_key>[[x,y,z],...]<quat_key>[[w,x,y,z],...]<conf_key>[c,...]`
    (keys given with their quotes, colon and leading comma as wanted), values rounded as
    np.round(a, decimals) and confidences as integers: (code, text, ends) with body i's text
    in text[ends[i - 1]:ends[i]] (ends[-1] = 0); code nonzero for a non-finite or huge value."""
    n, J = conf.shape
    ps = _POW10[pos_decimals]
    qs = _POW10[quat_decimals]
    per_value = 20  # sign, 15 digits, point, comma, bracket
    size = n * (len(pos_key) + len(quat_key) + len(conf_key) + J * (7 * per_value + 4 * 4))
    buf = np.empty(size + 16, np.uint8)
    ends = np.zeros(n, np.int64)
    o = 0
    for i in range(n):
        o = _put(buf, o, pos_key)
        buf[o] = 91
        o += 1
        for j in range(J):
            buf[o] = 91
            o += 1
            for c in range(3):
                k = np.rint(pos[i, j, c] * ps)
                if not abs(k) < _MAX_SCALED:  # NaN too
                    return 1, buf[:0], ends
                if c:
                    buf[o] = 44
                    o += 1
                o = _put_fixed(buf, o, k, pos_decimals)
            buf[o] = 93
            buf[o + 1] = 44
            o += 2
        buf[o - 1] = 93
        o = _put(buf, o, quat_key)
        buf[o] = 91
        o += 1
        for j in range(J):
            buf[o] = 91
            o += 1
            for c in range(4):
                k = np.rint(quat[i, j, c] * qs)
                if not abs(k) < _MAX_SCALED:
                    return 1, buf[:0], ends
                if c:
                    buf[o] = 44
                    o += 1
                o = _put_fixed(buf, o, k, quat_decimals)
            buf[o] = 93
            buf[o + 1] = 44
            o += 2
        buf[o - 1] = 93
        o = _put(buf, o, conf_key)
        buf[o] = 91
        o += 1
        for j in range(J):
            if j:
                buf[o] = 44
                o += 1
            o = _put_int(buf, o, np.int64(conf[i, j]))
        buf[o] = 93
        o += 1
        ends[i] = o
    return 0, buf[:o], ends
