"""The vectorised OBJ parser behind ``obj.load_obj`` (numpy only).

:func:`parse_bulk` reads the statements ``obj._parse_lines`` (the line-by-line parser) reads and
gives the same arrays, bit for bit, in whole-array numpy operations over slices of the file (8 MB
of whole lines each, on a few threads: numpy's loops release the GIL): tokens are runs of
non-blank bytes, a line's first token is its keyword, numbers and face indices are read from
their digits. It returns None for anything it does not judge itself: every error (a bad number
or corner, an index out of range, a line with too few numbers or corners, no faces), a ``\\``
line continuation, control characters, non-ASCII bytes outside comments, a corner of more than
three fields, an underscore in a number; ``load_obj`` then runs the line-by-line parser, which
gives the result or the error with its FILE:LINE.

Digits are read eight at a time: the bytes of a digit string, right-aligned in a row of 8, 16 or
24, are 64-bit words whose digits a multiply and a shift pair up (twice more for fours and eights).
Numbers: a token ``[+-]digits[.digits][(e|E)[+-]digits]`` of at most 18 digits from its first
non-zero one and a decimal exponent within 22 is ``m * 10**e10``: exact products or quotients of
doubles where m < 2**53 (one rounding, as ``float`` rounds), and for larger m double-double
arithmetic rounded to the nearest double wherever the estimate lies clear of a midpoint between
two doubles; the rest (more digits, larger exponents, near-midpoints) go through ``float`` one by
one.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

_OK = bytes(range(32, 128)) + b"\t\n"  # bytes the tokenizer takes as they are
_HIGH = bytes(range(128, 256))
_POW10U = 10 ** np.arange(20, dtype=np.uint64)
# line breaks of str.splitlines beyond \n (and \r, translated on reading) in UTF-8
_UNICODE_BREAKS = (b"\xc2\x85", b"\xe2\x80\xa8", b"\xe2\x80\xa9")
_POW10 = np.array([float(10**k) for k in range(23)])  # exact doubles
_W = 24  # window of a number's mantissa (its digits and dot, the sign left of it)
_WF = 16  # characters of a face index: a sign and 15 digits
_SIG = 18  # columns from a mantissa's first non-zero digit converted here (m < 1e18)
_PAD = 32  # blanks either side of a slice, for the rows read at its ends
_COLS = np.arange(_PAD, dtype=np.uint8)
_CHUNK = 1 << 23  # bytes per slice of the file (bounds the temporaries)
_V, _VN, _VT, _F = 1, 2, 3, 4
THREADS: int | None = None  # threads over the slices (None: the CPUs this process may use, 8 at most)
_ABSENT = -(2**62)


_FIELD = np.zeros(256, np.uint8)  # face corner bytes: 1 digit, 2 sign, 3 slash, 0 other
_FIELD[ord("0"):ord("9") + 1] = 1
_FIELD[[ord("+"), ord("-")]] = 2
_FIELD[ord("/")] = 3


class _Slow(Exception):
    """Something :func:`parse_bulk` leaves to the line-by-line parser."""


def parse_bulk(data: bytes):
    """(vertices (V, 3) float64, faces (F, 3) int64, vn (N, 3) float64, face_n (F, 3) int64,
    -1 where a corner has no vn) of the OBJ file's bytes, as the line-by-line parser gives them,
    or None where the file holds something left to that parser (see the module docstring)."""
    if b"\r" in data:  # universal newlines, as reading the text does
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if not data.endswith(b"\n"):
        data += b"\n"
    odd = data.translate(None, _OK)  # control characters, non-ASCII
    if odd.translate(None, _HIGH) or (odd and any(x in data for x in _UNICODE_BREAKS)):
        return None  # some are line breaks or blanks of the text parser
    check = bool(odd) or b"\\" in data  # non-ASCII and '\' are only allowed in comments
    spans, lo = [], 0
    while lo < len(data):
        hi = data.rfind(b"\n", lo, lo + _CHUNK) + 1
        if hi <= lo:  # a line longer than a chunk
            hi = data.index(b"\n", lo) + 1
        spans.append((lo, hi))
        lo = hi
    out: dict[str, list] = {"v": [], "vn": [], "f": [], "fn": []}
    counts = np.zeros(3, np.int64)  # v, vn and vt lines before the slice
    try:
        for part in _map(lambda span: _chunk(data, *span, check), spans):
            v, vn, faces, n = part
            out["v"].append(v)
            out["vn"].append(vn)
            if faces is not None:  # indices relative to the counts before the slice
                vi, ti, ni, nv, nvn, nvt, tri = faces
                vi = _resolve(vi, nv + counts[0])
                _resolve(ti, nvt + counts[2])
                ni = _resolve(ni, nvn + counts[1])
                out["f"].append(vi.reshape(-1, 3) if tri is None else np.take(vi, tri))
                out["fn"].append(ni.reshape(-1, 3) if tri is None else np.take(ni, tri))
            counts += n
    except (_Slow, ValueError, IndexError):  # the line-by-line parser has the last word
        return None
    if not sum(len(f) for f in out["f"]):
        return None  # no faces: the error is the line-by-line parser's

    def cat(parts, dtype):
        return np.concatenate(parts).reshape(-1, 3) if parts else np.zeros((0, 3), dtype)

    return (cat(out["v"], np.float64), cat(out["f"], np.int64), cat(out["vn"], np.float64),
            cat(out["fn"], np.int64))


def _map(f, items):
    """``map`` over the slices, on a few threads where there are several (numpy's loops
    release the GIL)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    workers = min(len(items), THREADS or min(cpus, 8))
    if workers <= 1:
        return map(f, items)
    with ThreadPoolExecutor(workers) as ex:
        return list(ex.map(f, items))


def _chunk(data: bytes, lo: int, hi: int, check: bool):
    """Parse the whole lines data[lo:hi] (ending with a newline): (v values, vn values, faces or
    None, (v, vn, vt) lines in it); faces = (v, vt, vn indices of the corners as written, the v,
    vn and vt lines before each corner's line within the slice, (T, 3) corners of the
    triangles or None where every face is a triangle)."""
    n = hi - lo
    bp = np.full(n + 2 * _PAD, 32, np.uint8)  # the chunk between blanks, for the windows
    bp[_PAD:_PAD + n] = np.frombuffer(data, np.uint8, count=n, offset=lo)
    b = bp[_PAD:_PAD + n]
    if data.find(b"#", lo, hi) >= 0:  # comments: from '#' to the end of its line is blank
        hp = np.flatnonzero(b == ord("#"))
        nl = np.flatnonzero(b == ord("\n"))
        le = nl[np.searchsorted(nl, hp)]
        first = np.ones(len(hp), bool)
        first[1:] = le[1:] != le[:-1]
        hp, le = hp[first], le[first]
        if len(hp) < 256:
            for a, z in zip(hp.tolist(), le.tolist(), strict=True):
                b[a:z] = 32
        else:
            d = np.zeros(n + 1, np.int8)
            d[hp] = 1
            d[le] = -1
            b[np.cumsum(d[:-1], dtype=np.int8) > 0] = 32
    if check and np.any((b >= 128) | (b == ord("\\"))):
        raise _Slow  # non-ASCII outside comments, or a line continuation

    # tokens: runs of non-blank bytes; a line's first token is its keyword
    solid = b > 32
    cut = np.flatnonzero(solid[1:] != solid[:-1]) + 1
    if solid[0]:
        cut = np.concatenate([[0], cut])
    s, e = cut[0::2], cut[1::2]  # the chunk ends with a newline, so every run ends
    if not len(s):
        return np.zeros(0), np.zeros(0), None, np.zeros(3, np.int64)
    first = np.zeros(len(s) + 1, bool)
    first[np.searchsorted(s, np.flatnonzero(b == ord("\n")))] = True
    first[0] = True
    first = first[:-1]
    fi = np.flatnonzero(first)
    n_tok = np.diff(np.append(fi, len(s)))  # tokens per (non-blank) line
    ks, kl = s[fi], e[fi] - s[fi]
    c0, c1 = b[ks], b[ks + 1]
    key = np.zeros(len(fi), np.int8)
    key[(kl == 1) & (c0 == ord("v"))] = _V
    key[(kl == 2) & (c0 == ord("v")) & (c1 == ord("n"))] = _VN
    key[(kl == 2) & (c0 == ord("v")) & (c1 == ord("t"))] = _VT
    key[(kl == 1) & (c0 == ord("f"))] = _F
    if np.any((key != 0) & (key != _VT) & (n_tok < 4)):  # v, vn need 3 numbers, f 3 corners
        raise _Slow
    li = np.cumsum(first) - 1  # line (index into fi) of each token
    at = np.arange(len(s)) - fi[li]  # place in its line, keyword 0
    tok_key = key[li]

    # v and vn: their first three numbers
    num = ((tok_key == _V) | (tok_key == _VN)) & (at >= 1) & (at <= 3)
    v = vn = np.zeros(0)
    if np.any(num):
        vals = _floats(data, lo, bp, s[num], e[num])
        is_v = tok_key[num] == _V
        v, vn = vals[is_v], vals[~is_v]

    # faces
    before = np.stack([np.cumsum(key == k) for k in (_V, _VN, _VT)])
    corner = (tok_key == _F) & (at >= 1)
    faces = None
    if np.any(corner):
        fl = np.flatnonzero(key == _F)
        per = n_tok[fl] - 1  # corners per face line
        vi, ti, ni = _corners(bp, s[corner], e[corner])
        nv, nvn, nvt = (np.repeat(c, per) for c in before[:, fl])
        # fan of each polygon around its first corner
        tri = None  # triangles only: the corners in order
        if not np.all(per == 3):
            start = np.cumsum(per) - per
            n_tri = per - 2
            base = np.repeat(start, n_tri)
            k = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
            tri = np.stack([base, base + k, base + k + 1], axis=1)
        faces = (vi, ti, ni, nv, nvn, nvt, tri)
    return v, vn, faces, before[:, -1]


def _resolve(idx, n):
    """0-based indices of the OBJ indices ``idx`` (1-based, or negative: from the end of the
    ``n`` so far); -1 where ``idx`` is absent (_ABSENT). Raises _Slow on a bad one."""
    absent = idx == _ABSENT
    r = np.where(idx > 0, idx - 1, n + idx)
    if np.any(~absent & ((idx == 0) | (r < 0) | (r >= n))):
        raise _Slow
    return np.where(absent, -1, r)


def _rows(bp, at, width):
    """(len(at), width) uint8: the bytes of the padded chunk ``bp`` from chunk positions ``at``."""
    return sliding_window_view(bp, width)[at + _PAD]


def _digit_rows(bp, fs, fe, width):
    """Values (uint64) of the digit strings [fs, fe) (checked by the caller, at most ``width``
    long, ``width`` a multiple of 8): their right-aligned rows, read eight digits at a time."""
    r = _rows(bp, fe - width, width) - np.uint8(48)
    r *= _COLS[:width] >= (width - (fe - fs)).astype(np.uint8)[:, None]
    return _swar(r)


def _swar(d):
    """sum_k d[:, -1 - k] 10**k (uint64) of rows of digit values (n, 8 j): each 8 bytes as one
    little-endian word, its digits paired, the pairs paired and the fours paired by a multiply
    and a shift (the classic eight-digit parse), then the words joined."""
    x = np.ascontiguousarray(d).view("<u8")
    x = (x * np.uint64(2561)) >> np.uint64(8)
    x &= np.uint64(0x00FF00FF00FF00FF)
    x = (x * np.uint64(6553601)) >> np.uint64(16)
    x &= np.uint64(0x0000FFFF0000FFFF)
    x = (x * np.uint64(42949672960001)) >> np.uint64(32)
    t = x[:, 0].copy()
    for j in range(1, x.shape[1]):
        t = t * np.uint64(10**8) + x[:, j]
    return t


def _corners(bp, s, e):
    """The v, vt and vn indices (int64, _ABSENT where a corner has none) of the face corners
    [s, e): ``v``, ``v/vt``, ``v//vn``, ``v/vt/vn`` (``v/vt/``, ``v//`` leave fields empty)."""
    n = len(s)
    lo, hi = int(s[0]), int(e[-1])
    b = bp[_PAD + lo:_PAD + hi]
    # the corners' bytes: fields (runs of digits and signs) between slashes
    mark = np.zeros(hi - lo + 1, np.int8)
    mark[s - lo] = 1
    mark[e - lo] -= 1
    inside = np.cumsum(mark[:-1], dtype=np.int8).view(bool)
    cls = _FIELD[b]  # 1 digit, 2 sign, 3 slash, 0 other
    if np.any(inside & (cls == 0)):
        raise _Slow
    num = (cls == 1) | (cls == 2)
    num &= inside
    edge = np.flatnonzero(num[1:] != num[:-1]) + 1
    if num[0]:
        edge = np.concatenate([[0], edge])
    if num[-1]:
        edge = np.append(edge, len(num))
    fs, fe = edge[0::2], edge[1::2]
    # each field's corner and slot (the slashes before it in its corner): a corner opens with
    # its vertex field, and only slashes lie between the fields of a corner
    if np.any(cls[s - lo] == 3):
        raise _Slow  # an empty vertex field
    opens = np.ones(len(fs), bool)
    opens[1:] = cls[fs[1:] - 1] != 3
    if np.count_nonzero(opens) != n:
        raise _Slow
    first = np.flatnonzero(opens)
    cid = np.cumsum(opens) - 1
    gap = np.zeros(len(fs), np.int64)
    gap[1:] = fs[1:] - fe[:-1]
    gap[first] = 0
    run = np.cumsum(gap)
    slot = run - run[first][cid]
    last = np.append(first[1:], len(fs)) - 1
    if np.max(slot[last] + (e - lo - fe[last])) > 2:
        raise _Slow  # more than two slashes
    # a field: [+-]digits, at most _WF - 1 digits
    sign = cls[fs] == 2
    fl = fe - fs
    if np.any(fl - sign < 1) or np.any(fl - sign > _WF - 1):
        raise _Slow
    if np.count_nonzero(num & (cls == 2)) != np.count_nonzero(sign):
        raise _Slow  # a sign inside a field
    w = 8 if np.max(fl - sign) <= 8 else 16
    v = _digit_rows(bp, lo + fs + sign, lo + fe, w).astype(np.int64)
    v = np.where(sign & (b[fs] == ord("-")), -v, v)
    out = np.full((3, n), _ABSENT, np.int64)
    out[slot, cid] = v
    return out[0], out[1], out[2]


def _floats(data, lo, bp, s, e):
    """float64 values of the number tokens [s, e) (positions in the padded chunk ``bp`` of
    ``data[lo:]``), as ``float`` gives them; raises _Slow for a token ``float`` would reject
    or a non-finite value."""
    n = len(s)
    b = bp[_PAD:-_PAD]
    # the exponent mark, if any: the mantissa is [s, ep), the exponent [ep + 1, e)
    ep = e.copy()
    if (data.find(b"e", lo, lo + len(b)) >= 0) or (data.find(b"E", lo, lo + len(b)) >= 0):
        pe = np.flatnonzero((b == ord("e")) | (b == ord("E")))
        t = np.searchsorted(s, pe, side="right") - 1
        keep = (t >= 0) & (pe < e[np.maximum(t, 0)])
        pe, t = pe[keep], t[keep]
        if len(t) and np.any(t[1:] == t[:-1]):
            raise _Slow  # two exponent marks
        ep[t] = pe
    has_e = ep < e
    c = b[s]
    lead = (c == ord("-")) | (c == ord("+"))
    neg = c == ord("-")
    ln = ep - s - lead  # the mantissa's digits and dot
    if ln.min() < 1:
        raise _Slow
    long = ln > _W
    r = _rows(bp, ep - _W, _W)
    inside = _COLS[:_W] >= (_W - np.minimum(ln, _W)).astype(np.uint8)[:, None]
    d = r - np.uint8(48)
    good = (d < 10) & inside
    dot = (r == ord(".")) & inside
    has_d = np.any(dot, axis=1)
    # inside the mantissa: digits and at most one dot, at least one digit
    n_dig = np.count_nonzero(good, axis=1)
    if np.any(~long & ((n_dig + has_d != ln) | (n_dig < 1))):
        raise _Slow
    d *= good
    nz = d > 0
    fz = np.argmax(nz, axis=1)  # the first non-zero digit
    long |= nz[np.arange(n), fz] & (_W - fz > _SIG)
    d[long] = 0
    t = _swar(d)  # the digits as one integer, the dot as a 0 digit
    q = np.where(has_d, _W - 1 - np.argmax(dot, axis=1), 0)  # digits after the dot
    right = t % _POW10U[np.minimum(q, 19)]
    m = ((t - right) // np.where(has_d, 10, 1).astype(np.uint64) + right).astype(np.int64)
    # the exponent: [+-] digits
    x = np.zeros(n, np.int64)
    if np.any(has_e):
        at = np.flatnonzero(has_e)
        a, z = ep[at] + 1, e[at]
        cx = bp[a + _PAD]
        xl = (cx == ord("-")) | (cx == ord("+"))
        a = a + xl
        xn = z - a
        if xn.min() < 1:
            raise _Slow
        long[at] |= xn > 7
        xr = _rows(bp, z - 8, 8) - np.uint8(48)
        if np.any((np.arange(8) >= (8 - np.minimum(xn, 7))[:, None]) & (xr >= 10)):
            raise _Slow
        xv = _digit_rows(bp, np.maximum(a, z - 7), z, 8).astype(np.int64)
        x[at] = np.where(cx == ord("-"), -xv, xv)
    e10 = x - q
    slow = long | (np.abs(e10) > 22)
    m, e10 = np.where(slow, 0, m), np.where(slow, 0, e10)
    exact = (m < 2**53)
    vals = np.where(e10 >= 0, m * _POW10[np.abs(e10)], m / _POW10[np.abs(e10)])
    hard = np.flatnonzero(~exact)
    if len(hard):
        hv, unsure = _decimal_to_double(m[hard], e10[hard])
        vals[hard] = hv
        slow[hard[unsure]] = True
    vals = np.where(neg, -vals, vals)
    for i in np.flatnonzero(slow).tolist():
        try:
            vals[i] = float(data[lo + int(s[i]):lo + int(e[i])])
        except ValueError:
            raise _Slow from None
    if not np.all(np.isfinite(vals)):
        raise _Slow
    return vals


def _two_prod(a, b):
    """(p, err) with p + err = a * b exactly (Dekker's product over Veltkamp's split)."""
    p = a * b
    t = 134217729.0 * a
    ah = t - (t - a)
    al = a - ah
    t = 134217729.0 * b
    bh = t - (t - b)
    bl = b - bh
    return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl


def _decimal_to_double(m, e10):
    """The doubles nearest ``m * 10**e10`` (m int64 in [0, 1e18), |e10| <= 22), and a mask of
    those too near a midpoint between two doubles to be sure of (to be converted otherwise).

    m = mh + ml exactly (mh its nearest double); q1 = mh * p or mh / p (p = 10**|e10|, exact)
    is corrected by q2 from the exact residual, and s = q1 + q2 rounded; s is the answer when
    the rounding error of that sum (exact, by TwoSum) keeps clear of half the spacing of the
    doubles by far more than the few 2**-53 relative errors in q2."""
    mh = m.astype(np.float64)
    ml = (m - mh.astype(np.int64)).astype(np.float64)
    p = _POW10[np.abs(e10)]
    up = e10 >= 0
    with np.errstate(all="ignore"):
        q1 = np.where(up, mh * p, mh / p)
        _, lo = _two_prod(mh, p)  # mh * p = q1 + lo where up
        ph, pl = _two_prod(q1, p)  # q1 * p = ph + pl where not
        q2 = np.where(up, lo + ml * p, (((mh - ph) - pl) + ml) / p)
        s = q1 + q2
        bb = s - q1
        err = (q1 - (s - bb)) + (q2 - bb)
        below = 0.5 * (s - np.nextafter(s, -np.inf))
        above = 0.5 * (np.nextafter(s, np.inf) - s)
        tight = 1.0 - 2.0**-20
        unsure = ~((err > -below * tight) & (err < above * tight)) & (m != 0)
    return s, unsure
