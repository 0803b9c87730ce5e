"""The vectorised OBJ parser (``jaxpt.io.obj_bulk``) against the line-by-line one: the same arrays
bit for bit on varied text (every corner form, polygons, negative indices, comments, other
statements, numbers in many spellings), a hand-back (None) for everything it leaves to the
line-by-line parser, and ``load_obj``'s errors naming FILE:LINE."""

from __future__ import annotations

import re

import numpy as np
import pytest

from jaxpt.io import obj
from jaxpt.io.obj import MeshError, load_obj
from jaxpt.io.obj_bulk import parse_bulk


def _reference(text: str):
    return obj._parse_lines(obj._decode(text.encode()), "<text>")


def _same(a, b) -> bool:
    return all(x.dtype == y.dtype and x.shape == y.shape and np.array_equal(
        x.view(np.uint64) if x.dtype == np.float64 else x, y.view(np.uint64) if y.dtype == np.float64 else y)
        for x, y in zip(a, b, strict=True))


def _number(rng) -> str:
    """A number as files spell them: repr, fixed, %g, exponents, signs, leading zeros."""
    x = float(rng.choice([rng.normal(), rng.uniform(-1e4, 1e4), rng.normal() * 10.0 ** rng.integers(-30, 30),
                          0.0, -0.0, 1.0, rng.integers(-50, 50)]))
    k = rng.integers(9)
    if k == 0:
        return repr(x)
    if k == 1:
        return f"{x:.{rng.integers(0, 12)}f}"
    if k == 2:
        return f"{x:.{rng.integers(1, 18)}g}"
    if k == 3:
        return f"{x:.{rng.integers(0, 17)}e}".replace("e", "eE"[rng.integers(2)])
    if k == 4:
        return ("+" if np.copysign(1.0, x) > 0 else "") + repr(x)
    if k == 5:  # leading zeros and a bare dot
        s = f"{abs(x):.6f}"
        return ("-" if x < 0 else "") + "0" * rng.integers(1, 4) + s
    if k == 6:
        return f"{x:.{rng.integers(17, 25)}f}"  # more digits than a double holds
    if k == 7:
        return repr(x).rstrip("0") if "." in repr(x) and "e" not in repr(x) else repr(x)  # '1.'
    return f"{x:.20e}"


def _random_obj(rng) -> str:
    def idx(n):  # an index into the n so far: 1-based, sometimes relative or with a '+'
        i = int(rng.integers(1, n + 1))
        if rng.random() < 0.3:
            return str(i - n - 1)
        return ("+" if rng.random() < 0.05 else "") + str(i)

    lines = ["# a random mesh", "mtllib thing.mtl", "o object one"]
    nv = nvn = nvt = 0
    for _ in range(rng.integers(30, 120)):
        r = rng.random()
        sp = " " if rng.random() < 0.8 else rng.choice(["  ", "\t", " \t "])
        lead = "" if rng.random() < 0.9 else rng.choice([" ", "\t"])
        tail = "" if rng.random() < 0.8 else rng.choice([" ", "  # trailing comment", "\t"])
        if r < 0.3 or nv < 3:
            extra = [_number(rng)] if rng.random() < 0.1 else []
            lines.append(lead + sp.join(["v"] + [_number(rng) for _ in range(3)] + extra) + tail)
            nv += 1
        elif r < 0.4:
            lines.append(lead + sp.join(["vn"] + [_number(rng) for _ in range(3)]) + tail)
            nvn += 1
        elif r < 0.45:
            lines.append(lead + sp.join(["vt"] + [_number(rng) for _ in range(rng.integers(1, 4))]) + tail)
            nvt += 1
        elif r < 0.5:
            lines.append(rng.choice(["", "   ", "# comment f 1 2 3", "s off", "g group", "usemtl red",
                                     "l 1 2", "vp 0.5", "o other"]))
        else:
            form = rng.integers(5) if nvn else rng.choice([0, 1])
            if form == 1 and not nvt:
                form = 0
            corners = []
            for _ in range(rng.integers(3, 7)):
                v = idx(nv)
                t = idx(nvt) if nvt and rng.random() < 0.9 else ""
                corners.append(v if form == 0 else f"{v}/{t}" if form == 1 else f"{v}//{idx(nvn)}"
                               if form == 2 else f"{v}/{t}/{idx(nvn)}" if form == 3 else f"{v}//")
            lines.append(lead + sp.join(["f"] + corners) + tail)
    eol = "\r\n" if rng.random() < 0.2 else "\n"
    return eol.join(lines) + (eol if rng.random() < 0.8 else "")


@pytest.mark.parametrize("seed", range(40))
def test_bulk_equals_line_parser_on_random_text(seed):
    rng = np.random.default_rng(seed)
    text = _random_obj(rng)
    try:
        ref = _reference(text)
    except MeshError:  # a face that is all one point, say: the bulk parser must hand it back
        assert parse_bulk(text.encode()) is None
        return
    got = parse_bulk(text.encode())
    assert got is not None, text
    assert _same(got, ref)


def test_bulk_is_used_for_plain_files(tmp_path, monkeypatch):
    """``load_obj`` does not fall back to the line-by-line parser for files it writes."""
    from jaxpt.io.obj import icosphere, write_obj

    p = tmp_path / "ico.obj"
    write_obj(p, icosphere(2))
    monkeypatch.setattr(obj, "_parse_lines", lambda *a: pytest.fail("fell back"))
    assert len(load_obj(p).faces) == 320


def test_bulk_chunks_agree(monkeypatch):
    """Slices of the file (here of a few hundred bytes) carry the counts for relative indices."""
    from jaxpt.io import obj_bulk

    text = "\n".join(_random_obj(np.random.default_rng(seed)).replace("\r", "") for seed in (1, 2, 3))
    whole = parse_bulk(text.encode())
    assert whole is not None
    monkeypatch.setattr(obj_bulk, "_CHUNK", 300)
    assert _same(parse_bulk(text.encode()), whole)
    assert _same(whole, _reference(text))


@pytest.mark.parametrize("number", [
    "1", "-1", "+1", "1.", ".5", "-.5", "0.0", "-0.0", "-0", "1e5", "1E+05", "-1.5e-07", "00012.5000",
    "0.1", "0.30000000000000004", "9007199254740993", "123456789012345678", "1234567890123456789",
    "0.0000000000000000000000000001", "1.7976931348623157e308", "4.9e-324", "2.2250738585072014e-308",
    "1e22", "1e23", "9.999999999999999e22", "0.000123456789012345678", "1_0", "0.5e0000001",
])
def test_bulk_numbers(number):
    text = f"v {number} 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n"
    try:
        ref = _reference(text)
    except MeshError:
        assert parse_bulk(text.encode()) is None
        return
    got = parse_bulk(text.encode())
    if got is not None:
        assert _same(got, ref)
    elif number != "1_0":  # underscores are left to the line-by-line parser
        pytest.fail(f"{number} handed back")


def test_bulk_hands_back_what_it_does_not_judge():
    base = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    for text in [base + "f 1 2 \\\n 3\n", base + "f 1/1/1/1 2 3\n", base + "f 1 2 3\x0b\n",
                 base + "g caf\u00e9\nf 1 2 3\n", base + "# \u2028 f 1 2 3\n", base]:
        assert parse_bulk(text.encode()) is None, text
    # non-ASCII inside a comment is fine
    assert _same(parse_bulk((base + "# caf\u00e9\nf 1 2 3\n").encode()), _reference(base + "f 1 2 3\n"))


BASE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nvt 0 0\n"


@pytest.mark.parametrize("body, line, match", [
    ("f 1 2 4\n", 6, "vertex index 4 out of range"),
    ("f 1 2 -4\n", 6, "vertex index -4 out of range"),
    ("f 0 1 2\n", 6, "index 0 is not valid"),
    ("f 1//1 2//2 3//1\n", 6, "normal index 2 out of range"),
    ("f 1/2 2/1 3/1\n", 6, "texture coordinate index 2 out of range"),
    ("f 1 2\n", 6, "at least 3 corners, got 2"),
    ("f 1 2 x\n", 6, "bad face corner 'x'"),
    ("f 1 2 3-\n", 6, "bad face corner '3-'"),
    ("f 1 2 /3\n", 6, "bad face corner '/3'"),
    ("# fine\nv 1 2\nf 1 2 3\n", 7, "expected 3 numbers, got 2"),
    ("v 1 2 x\nf 1 2 3\n", 6, "bad number"),
    ("v 1 2 1.2.3\nf 1 2 3\n", 6, "bad number"),
    ("v 1 2 1e999\nf 1 2 3\n", 6, "non-finite"),
    ("vn 0 0 nan\nf 1 2 3\n", 6, "non-finite"),
    ("f 1 2 3\nf 1 2 5\n", 7, "vertex index 5 out of range"),
])
def test_errors_name_file_and_line(tmp_path, body, line, match):
    p = tmp_path / "bad.obj"
    p.write_text(BASE + body)
    with pytest.raises(MeshError, match=re.escape(match)) as ei:
        load_obj(p)
    assert str(ei.value).startswith(f"{p}:{line}: ")
