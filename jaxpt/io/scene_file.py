"""The scene-file parser: text -> :class:`~jaxpt.io.description.SceneDesc` (plain Python, no JAX).

The format is described in ``docs/scene-format.md`` (contract: ``shared/SCENE_FORMAT.md``).
Every malformed input raises :class:`~jaxpt.errors.SceneError` whose message starts with
``FILE:LINE:`` and says what was expected and what was found.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from .description import (
    MAX_SPP,
    CameraDesc,
    CameraFrame,
    MaterialDesc,
    ObjectDesc,
    SceneDesc,
    TransformDesc,
)
from ..errors import SceneError

__all__ = ["load_scene", "parse_scene"]

_FLOAT_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_INT_RE = re.compile(r"[+-]?\d+")
_NONFINITE_RE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)

# keyword -> (number of values, kind of values, what the values are)
_MATERIAL_KEYS: dict[str, tuple[int, str, str]] = {
    "RGB": (3, "float", "r g b"),
    "SPECX": (1, "float", "exponent"),
    "SPECRGB": (3, "float", "r g b"),
    "REFL": (1, "float", "weight"),
    "REFR": (1, "float", "weight"),
    "REFRIOR": (1, "float", "index of refraction"),
    "SCATTER": (1, "float", "0 or 1"),
    "ABSCOEFF": (3, "float", "r g b"),
    "RSCTCOEFF": (1, "float", "coefficient"),
    "EMITTANCE": (1, "float", "emittance"),
}
_KEY_ALIASES = {"SPECEX": "SPECX"}

# The renderer computes in float32: every number must fit in one, and the keywords below are
# held further from its limits, where products and sums formed while rendering overflow it or
# the scene degenerates. keyword -> (largest magnitude, why); the smallest non-zero one after it.
FLOAT32_MAX = 3.4028234663852886e38
_INT_MAX = 2**63 - 1
_LIMITS: dict[str, tuple[float, str]] = {
    "EMITTANCE": (1e30, "brighter overflows float32 when samples are summed"),
    "SPECRGB": (1e30, "larger overflows float32 throughput"),
    "ABSCOEFF": (1e30, "larger overflows float32 extinction"),
    "RSCTCOEFF": (1e30, "larger overflows float32 extinction"),
    "SPECX": (1e9, "sharper overflows the lobe's float32 density: SPECX 0 is a perfect mirror"),
    "REFRIOR": (1e6, "larger overflows float32 Fresnel terms"),
    "FOCAL": (1e15, "farther overflows float32 ray directions"),
    "APERTURE": (1e15, "wider overflows float32 ray directions"),
    "EYE": (1e15, "farther overflows float32 distances"),
    "VIEW": (1e15, "larger overflows float32 when normalised"),
    "UP": (1e15, "larger overflows float32 when normalised"),
    "TRANS": (1e15, "farther overflows float32 distances"),
    "SCALE": (1e15, "larger overflows float32 distances"),
}
_SMALLEST: dict[str, tuple[float, str]] = {
    "SCALE": (1e-10, "smaller makes the inverse transform overflow float32"),
}
_NON_NEGATIVE = ("EMITTANCE", "SPECRGB", "ABSCOEFF", "RSCTCOEFF", "SPECX", "FOCAL", "APERTURE")

_CAMERA_STATIC: dict[str, tuple[int, str, str]] = {
    "RES": (2, "int", "width height"),
    "FOVY": (1, "float", "half-angle in degrees"),
    "ITERATIONS": (1, "int", "samples per pixel"),
    "FILE": (1, "name", "file name"),
    "DEPTH": (1, "int", "path length"),
    "FOCAL": (1, "float", "focus distance"),
    "APERTURE": (1, "float", "lens radius"),
}
_CAMERA_REQUIRED = ("RES", "FOVY", "ITERATIONS", "FILE")
_CAMERA_FRAME: dict[str, tuple[int, str, str]] = {
    "EYE": (3, "float", "x y z"),
    "VIEW": (3, "float", "x y z"),
    "UP": (3, "float", "x y z"),
}
_OBJECT_FRAME: dict[str, tuple[int, str, str]] = {
    "TRANS": (3, "float", "x y z"),
    "ROTAT": (3, "float", "x y z degrees"),
    "SCALE": (3, "float", "x y z"),
}
_OBJECT_TYPES = ("sphere", "cube", "mesh")
_HEADERS = ("MATERIAL", "CAMERA", "OBJECT")
_ALL_KEYWORDS = (
    tuple(_MATERIAL_KEYS) + tuple(_KEY_ALIASES) + tuple(_CAMERA_STATIC) + tuple(_CAMERA_FRAME)
    + tuple(_OBJECT_FRAME) + _OBJECT_TYPES + _HEADERS + ("material", "frame")
)


# ---------------------------------------------------------------------------------------------
# Lines and values
# ---------------------------------------------------------------------------------------------


@dataclass
class _Line:
    """One significant line: its number (1-based), its tokens and the text after the keyword."""

    no: int
    tokens: list[str]
    rest: str

    @property
    def key(self) -> str:
        return self.tokens[0]

    @property
    def values(self) -> list[str]:
        return self.tokens[1:]


class _Parser:
    def __init__(self, text: str, base_dir: Path, source: str):
        self.text = text
        self.base_dir = base_dir
        self.source = source

    # -- errors ------------------------------------------------------------------------------

    def fail(self, message: str, line: int | None) -> SceneError:
        return SceneError(message, self.source, line)

    # -- values ------------------------------------------------------------------------------

    def _number(self, tok: str, kind: str, what: str, ln: _Line) -> float | int:
        if kind == "int":
            if _INT_RE.fullmatch(tok):
                return int(tok)
            if _FLOAT_RE.fullmatch(tok) or _NONFINITE_RE.fullmatch(tok):
                raise self.fail(f"{what}: expected an integer, found {tok!r}", ln.no)
            raise self.fail(f"{what}: expected an integer, found {tok!r} (not a number)", ln.no)
        if _FLOAT_RE.fullmatch(tok):
            v = float(tok)
            if not math.isfinite(v):  # e.g. 1e999 overflows
                raise self.fail(f"{what}: expected a finite number, found {tok!r}", ln.no)
            return v
        if _NONFINITE_RE.fullmatch(tok):
            raise self.fail(f"{what}: expected a finite number, found {tok!r}", ln.no)
        raise self.fail(f"{what}: expected a number, found {tok!r}", ln.no)

    def values(self, ln: _Line, spec: tuple[int, str, str], where: str, key: str | None = None):
        """The values of ``ln`` checked against ``spec``: a tuple of numbers, or a name."""
        count, kind, meaning = spec
        key = f"{where}: {key or ln.key}"
        if kind == "name":
            if not ln.rest:
                raise self.fail(f"{key}: expected a {meaning}, found nothing", ln.no)
            return ln.rest
        vals = ln.values
        if len(vals) != count:
            plural = "value" if count == 1 else "values"
            found = " ".join(vals) if vals else "nothing"
            raise self.fail(
                f"{key}: expected {count} {plural} ({meaning}), found {len(vals)}: {found}", ln.no)
        out = tuple(self._number(t, kind, key, ln) for t in vals)
        self._check_range(ln, key, kind, out)
        return out

    def _check_range(self, ln: _Line, where: str, kind: str, vals: tuple) -> None:
        """Numbers that parse but that float32 (or the keyword's use) cannot hold."""
        name = _KEY_ALIASES.get(ln.key, ln.key)
        found = " ".join(ln.values)
        each = " values each" if len(vals) > 1 else ""
        if kind == "int":
            if any(abs(v) > _INT_MAX for v in vals):
                raise self.fail(f"{where}{each} must lie in [{-_INT_MAX}, {_INT_MAX}], found {found}", ln.no)
            return
        lim, why = _LIMITS.get(name, (FLOAT32_MAX, "float32's range"))
        if any(abs(v) > lim for v in vals):
            lo = 0 if name in _NON_NEGATIVE else -lim
            raise self.fail(f"{where}{each} must lie in [{lo:g}, {lim:g}] ({why}), found {found}", ln.no)
        if name in _SMALLEST:
            small, why = _SMALLEST[name]
            if any(v != 0 and abs(v) < small for v in vals):
                raise self.fail(f"{where}{each} must be at least {small:g} in magnitude ({why}), "
                                f"found {found}", ln.no)

    # -- lexing ------------------------------------------------------------------------------

    def lines(self) -> list[_Line | None]:
        """Significant lines, with ``None`` for each blank line (a block separator).

        A line holding only a comment is neither: it is skipped and does not end a block.
        """
        text = self.text
        if text.startswith("\ufeff"):
            text = text[1:]
        nul = text.find("\x00")
        if nul >= 0:
            raise self.fail("expected a text scene file, found a binary file (NUL byte)",
                            text.count("\n", 0, nul) + 1)
        raw = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
        out: list[_Line | None] = []
        for i, s in enumerate(raw, start=1):
            cut = s.find("//")
            body = s if cut < 0 else s[:cut]
            body = body.replace("\t", " ").strip()
            if not body:
                if cut < 0:
                    out.append(None)
                continue
            tokens = body.split()
            rest = body[len(tokens[0]):].strip()
            out.append(_Line(i, tokens, rest))
        return out

    # -- the file ----------------------------------------------------------------------------

    def parse(self) -> SceneDesc:
        lines = self.lines()
        if not any(ln is not None for ln in lines):
            raise self.fail("empty scene file: expected MATERIAL, CAMERA and OBJECT blocks", 1)
        last_line = max(1, len(self.text.replace("\r\n", "\n").replace("\r", "\n").rstrip("\n").split("\n")))

        blocks: list[list[_Line]] = []
        current: list[_Line] | None = None
        for ln in lines:
            if ln is None:
                current = None
                continue
            if ln.key in _HEADERS:
                current = [ln]
                blocks.append(current)
            elif current is None:
                raise self.fail(
                    f"expected a block header (MATERIAL id, CAMERA or OBJECT id), found "
                    f"{ln.key!r}{self._hint(ln.key, _HEADERS)}"
                    f"{' (a blank line ends a block)' if blocks else ''}", ln.no)
            else:
                current.append(ln)

        materials: list[MaterialDesc] = []
        objects: list[tuple[ObjectDesc, int]] = []
        camera: CameraDesc | None = None
        for block in blocks:
            head = block[0]
            if head.key == "MATERIAL":
                self._header_id(head, len(materials))
                materials.append(self._material(block))
            elif head.key == "OBJECT":
                self._header_id(head, len(objects))
                objects.append(self._object(block, len(objects)))
            else:
                if head.values:
                    raise self.fail(f"CAMERA: expected no values after CAMERA, found "
                                    f"{' '.join(head.values)!r}", head.no)
                if camera is not None:
                    raise self.fail(f"a second CAMERA block; the scene has one camera, "
                                    f"the first CAMERA is at line {camera.line}", head.no)
                camera = self._camera(block)

        if camera is None:
            raise self.fail("expected a CAMERA block, found none in the whole file", last_line)
        n_mat = len(materials)
        for i, (obj, mat_line) in enumerate(objects):
            if not 0 <= obj.material < n_mat:
                rng = f"only 0..{n_mat - 1} exist" if n_mat else "the file has no MATERIAL block"
                raise self.fail(f"OBJECT {i} refers to MATERIAL {obj.material}, but {rng}", mat_line)

        desc = SceneDesc(
            materials=tuple(materials),
            camera=camera,
            objects=tuple(o for o, _ in objects),
            source=self.source,
            base_dir=self.base_dir,
        )
        return desc.validate()

    @staticmethod
    def _hint(key: str, known) -> str:
        for k in known:
            if k.lower() == key.lower() and k != key:
                return f" (keywords are case-sensitive: did you mean {k!r}?)"
        return ""

    def _header_id(self, head: _Line, expected: int) -> None:
        name = head.key
        if len(head.values) != 1:
            found = " ".join(head.values) if head.values else "nothing"
            raise self.fail(f"{name}: expected one id after {name} ({name} {expected}), found {found}",
                            head.no)
        tok = head.values[0]
        if not _INT_RE.fullmatch(tok):
            raise self.fail(f"{name}: expected an integer id ({name} {expected}), found {tok!r}", head.no)
        got = int(tok)
        if got != expected:
            raise self.fail(f"{name} {got}: ids must count 0, 1, 2, ... in file order; expected "
                            f"{name} {expected}", head.no)

    def _unknown(self, block: str, ln: _Line, known) -> SceneError:
        expected = ", ".join(known)
        hint = self._hint(ln.key, known) or self._hint(ln.key, _ALL_KEYWORDS)
        return self.fail(f"{block}: unknown keyword {ln.key!r}{hint}; "
                         f"expected one of {expected}", ln.no)

    @staticmethod
    def _split_frames(block: list[_Line]):
        """(static lines, [(frame line, frame body lines)])."""
        static: list[_Line] = []
        frames: list[tuple[_Line, list[_Line]]] = []
        for ln in block[1:]:
            if ln.key == "frame":
                frames.append((ln, []))
            elif frames:
                frames[-1][1].append(ln)
            else:
                static.append(ln)
        return static, frames

    def _frame_number(self, ln: _Line, block: str, expected: int) -> None:
        if len(ln.values) != 1 or not _INT_RE.fullmatch(ln.values[0]):
            found = " ".join(ln.values) if ln.values else "nothing"
            raise self.fail(f"{block}: expected 'frame {expected}', found 'frame {found}'", ln.no)
        got = int(ln.values[0])
        if got != expected:
            raise self.fail(f"{block}: frames must count 0, 1, 2, ...; expected 'frame {expected}', "
                            f"found 'frame {got}'", ln.no)

    def _once(self, seen: dict[str, int], key: str, ln: _Line, where: str) -> None:
        if key in seen:
            raise self.fail(f"{where}: {key} given twice (first at line {seen[key]})", ln.no)
        seen[key] = ln.no

    # -- MATERIAL ----------------------------------------------------------------------------

    def _material(self, block: list[_Line]) -> MaterialDesc:
        head = block[0]
        name = f"MATERIAL {head.values[0]}"
        seen: dict[str, int] = {}
        vals: dict[str, tuple] = {}
        for ln in block[1:]:
            key = _KEY_ALIASES.get(ln.key, ln.key)
            if key not in _MATERIAL_KEYS:
                if ln.key == "frame":
                    raise self.fail(f"{name}: materials have no frames; found 'frame'", ln.no)
                raise self._unknown(name, ln, list(_MATERIAL_KEYS) + ["SPECEX"])
            self._once(seen, "SPECX/SPECEX" if key == "SPECX" else key, ln, name)
            v = self.values(ln, _MATERIAL_KEYS[key], name)
            self._check_material_value(name, key, ln, v)
            vals[key] = v

        def one(key, default):
            return vals[key][0] if key in vals else default

        m = MaterialDesc(
            rgb=vals.get("RGB", (0.0, 0.0, 0.0)),
            specex=one("SPECX", 0.0),
            specrgb=vals.get("SPECRGB", (1.0, 1.0, 1.0)),
            refl=one("REFL", 0.0),
            refr=one("REFR", 0.0),
            ior=one("REFRIOR", 1.0),
            scatter=one("SCATTER", 0.0),
            abscoeff=vals.get("ABSCOEFF", (0.0, 0.0, 0.0)),
            rsctcoeff=one("RSCTCOEFF", 0.0),
            emittance=one("EMITTANCE", 0.0),
            line=head.no,
        )
        if m.refr > 0 and m.ior <= 0:
            where = seen.get("REFRIOR", seen.get("REFR"))
            raise self.fail(f"{name}: REFRIOR must be > 0 for a refractive material (REFR {m.refr}), "
                            f"found {m.ior}", where)
        return m

    def _check_material_value(self, name: str, key: str, ln: _Line, v: tuple) -> None:
        def bad(rule):
            found = " ".join(ln.values)
            return self.fail(f"{name}: {ln.key} {rule}, found {found}", ln.no)

        if key == "RGB" and any(c < 0 or c > 1 for c in v):
            raise bad("values must lie in [0, 1]")
        if key in ("REFL", "REFR") and not 0 <= v[0] <= 1:
            raise bad("must lie in [0, 1]")
        if key == "SCATTER" and v[0] not in (0.0, 1.0):
            raise bad("must be 0 or 1")
        if key in ("SPECX", "SPECRGB", "ABSCOEFF", "RSCTCOEFF", "EMITTANCE") and any(c < 0 for c in v):
            raise bad("must be >= 0")

    # -- CAMERA ------------------------------------------------------------------------------

    def _camera(self, block: list[_Line]) -> CameraDesc:
        head = block[0]
        static, frames = self._split_frames(block)
        seen: dict[str, int] = {}
        vals: dict[str, object] = {}
        for ln in static:
            if ln.key in _CAMERA_FRAME:
                raise self.fail(f"CAMERA: {ln.key} is a per-frame line; expected a 'frame 0' line "
                                f"before it", ln.no)
            if ln.key not in _CAMERA_STATIC:
                raise self._unknown("CAMERA", ln, list(_CAMERA_STATIC) + ["frame"])
            self._once(seen, ln.key, ln, "CAMERA")
            v = self.values(ln, _CAMERA_STATIC[ln.key], "CAMERA")
            self._check_camera_value(ln, v)
            vals[ln.key] = v

        for key in _CAMERA_REQUIRED:
            if key not in vals:
                raise self.fail(f"CAMERA: missing {key} line (a camera needs RES, FOVY, ITERATIONS "
                                f"and FILE)", head.no)
        if not frames:
            raise self.fail("CAMERA: expected a 'frame 0' line followed by EYE, VIEW and UP, found none",
                            head.no)

        cam_frames: list[CameraFrame] = []
        for n, (fln, body) in enumerate(frames):
            self._frame_number(fln, "CAMERA", n)
            where = f"CAMERA frame {n}"
            fseen: dict[str, int] = {}
            fvals: dict[str, tuple] = {}
            for ln in body:
                if ln.key in _CAMERA_STATIC:
                    raise self.fail(f"{where}: {ln.key} belongs before the first 'frame' line, "
                                    f"found it inside frame {n}", ln.no)
                if ln.key not in _CAMERA_FRAME:
                    raise self._unknown(where, ln, list(_CAMERA_FRAME) + ["frame"])
                self._once(fseen, ln.key, ln, where)
                fvals[ln.key] = self.values(ln, _CAMERA_FRAME[ln.key], where)
            for key in _CAMERA_FRAME:
                if key not in fvals:
                    raise self.fail(f"{where}: missing {key} (every camera frame needs EYE, VIEW "
                                    f"and UP)", fln.no)
            self._check_view_up(where, fvals, fseen)
            cam_frames.append(CameraFrame(eye=fvals["EYE"], view=fvals["VIEW"], up=fvals["UP"],
                                          line=fln.no))

        w, h = vals["RES"]
        return CameraDesc(
            width=w,
            height=h,
            fovy=vals["FOVY"][0],
            spp=vals["ITERATIONS"][0],
            output=vals["FILE"],
            frames=tuple(cam_frames),
            depth=vals["DEPTH"][0] if "DEPTH" in vals else 8,
            focus_distance=vals["FOCAL"][0] if "FOCAL" in vals else 0.0,
            aperture=vals["APERTURE"][0] if "APERTURE" in vals else 0.0,
            line=head.no,
        )

    def _check_camera_value(self, ln: _Line, v) -> None:
        key = ln.key
        found = " ".join(ln.values)
        if key == "RES" and (v[0] <= 0 or v[1] <= 0):
            raise self.fail(f"CAMERA: RES expects two positive integers (width height), found {found}",
                            ln.no)
        if key == "FOVY" and not 0 < v[0] < 90:
            raise self.fail(f"CAMERA: FOVY (a half-angle in degrees) must lie in (0, 90), found {found}",
                            ln.no)
        if key == "ITERATIONS" and not 1 <= v[0] <= MAX_SPP:
            raise self.fail(f"CAMERA: ITERATIONS must be an integer in [1, {MAX_SPP}] (a pixel's sample "
                            f"index is a 32-bit integer), found {found}", ln.no)
        if key in ("DEPTH", "FOCAL", "APERTURE") and v[0] < 0:
            raise self.fail(f"CAMERA: {key} must be >= 0, found {found}", ln.no)

    def _check_view_up(self, where: str, fvals: dict, fseen: dict) -> None:
        vx, vy, vz = fvals["VIEW"]
        ux, uy, uz = fvals["UP"]
        vn = math.sqrt(vx * vx + vy * vy + vz * vz)
        if vn == 0:
            raise self.fail(f"{where}: VIEW must not be the zero vector", fseen["VIEW"])
        cx, cy, cz = vy * uz - vz * uy, vz * ux - vx * uz, vx * uy - vy * ux
        un = math.sqrt(ux * ux + uy * uy + uz * uz)
        if math.sqrt(cx * cx + cy * cy + cz * cz) <= 1e-12 * vn * max(un, 1e-300):
            raise self.fail(f"{where}: UP must be non-zero and not parallel to VIEW, found UP "
                            f"{ux:g} {uy:g} {uz:g} with VIEW {vx:g} {vy:g} {vz:g}", fseen["UP"])

    # -- OBJECT ------------------------------------------------------------------------------

    def _object(self, block: list[_Line], index: int) -> tuple[ObjectDesc, int]:
        head = block[0]
        name = f"OBJECT {index}"
        static, frames = self._split_frames(block)
        kind: str | None = None
        kind_line: int | None = None
        mesh: Path | None = None
        material: int | None = None
        material_line: int | None = None
        types = "sphere, cube, mesh PATH or NAME.obj"
        for ln in static:
            key = ln.key
            bare_obj = len(ln.tokens) == 1 and key.lower().endswith(".obj")
            if key in _OBJECT_TYPES or bare_obj:
                if kind == "mesh" and mesh is None and bare_obj:
                    # legacy: 'mesh' on its own line followed by 'NAME.obj'
                    mesh = self._mesh_path(name, key, ln)
                    kind_line = ln.no
                    continue
                if kind is not None:
                    raise self.fail(f"{name}: a second type line {ln.tokens[0]!r}; the type was already "
                                    f"given at line {kind_line}", ln.no)
                kind_line = ln.no
                if bare_obj:
                    kind, mesh = "mesh", self._mesh_path(name, key, ln)
                elif key == "mesh":
                    kind = "mesh"
                    if ln.rest:
                        mesh = self._mesh_path(name, ln.rest, ln)
                else:
                    if ln.values:
                        raise self.fail(f"{name}: expected no values after {key!r}, found "
                                        f"{ln.rest!r}", ln.no)
                    kind = key
            elif key == "material":
                if material_line is not None:
                    raise self.fail(f"{name}: material given twice (first at line {material_line})",
                                    ln.no)
                if len(ln.values) != 1:
                    found = ln.rest or "nothing"
                    raise self.fail(f"{name}: expected 'material id' with one integer id, found "
                                    f"{found!r}", ln.no)
                tok = ln.values[0]
                if not _INT_RE.fullmatch(tok):
                    raise self.fail(f"{name}: expected an integer MATERIAL id, found {tok!r}", ln.no)
                material, material_line = int(tok), ln.no
            elif key in _OBJECT_FRAME:
                raise self.fail(f"{name}: {key} is a per-frame line; expected a 'frame 0' line "
                                f"before it", ln.no)
            elif kind is None and key[:1].islower() and key not in _ALL_KEYWORDS:
                raise self.fail(f"{name}: unknown object type {key!r}; expected {types}", ln.no)
            else:
                raise self._unknown(name, ln, ["sphere", "cube", "mesh", "material", "frame"])

        if kind is None:
            raise self.fail(f"{name}: missing the type line (expected {types})", head.no)
        if kind == "mesh" and mesh is None:
            raise self.fail(f"{name}: 'mesh' needs a path to a .obj file: expected 'mesh PATH'",
                            kind_line)
        if material is None:
            raise self.fail(f"{name}: missing the 'material id' line", head.no)
        if not frames:
            raise self.fail(f"{name}: expected a 'frame 0' line followed by TRANS, ROTAT and SCALE, "
                            f"found none", head.no)

        transforms: list[TransformDesc] = []
        for n, (fln, body) in enumerate(frames):
            self._frame_number(fln, name, n)
            where = f"{name} frame {n}"
            fseen: dict[str, int] = {}
            fvals: dict[str, tuple] = {}
            for ln in body:
                if ln.key not in _OBJECT_FRAME:
                    if ln.key in _OBJECT_TYPES or ln.key == "material":
                        raise self.fail(f"{where}: {ln.key!r} belongs before the first 'frame' line, "
                                        f"found it inside frame {n}", ln.no)
                    raise self._unknown(where, ln, list(_OBJECT_FRAME) + ["frame"])
                self._once(fseen, ln.key, ln, where)
                v = self.values(ln, _OBJECT_FRAME[ln.key], where)
                if ln.key == "SCALE" and any(s == 0 for s in v):
                    raise self.fail(f"{where}: SCALE has a zero component ({' '.join(ln.values)}); the "
                                    f"transform cannot be inverted", ln.no)
                fvals[ln.key] = v
            transforms.append(TransformDesc(
                trans=fvals.get("TRANS", (0.0, 0.0, 0.0)),
                rotat=fvals.get("ROTAT", (0.0, 0.0, 0.0)),
                scale=fvals.get("SCALE", (1.0, 1.0, 1.0)),
                line=fln.no,
            ))

        obj = ObjectDesc(kind=kind, material=material, frames=tuple(transforms), mesh=mesh,
                         line=head.no, mesh_line=kind_line if kind == "mesh" else None)
        return obj, material_line

    def _mesh_path(self, name: str, text: str, ln: _Line) -> Path:
        p = Path(text).expanduser()
        full = p if p.is_absolute() else self.base_dir / p
        if not full.exists():
            raise self.fail(f"{name}: mesh file {text!r} not found (looked for {full})", ln.no)
        if full.is_dir():
            raise self.fail(f"{name}: mesh path {text!r} is a directory, expected a .obj file", ln.no)
        try:
            with open(full, "rb") as fh:
                fh.read(1)
        except OSError as e:
            raise self.fail(f"{name}: cannot read mesh file {text!r}: {e.strerror or e}", ln.no) from None
        return full


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------


def parse_scene(text: str, base_dir: str | os.PathLike = ".", source: str = "<string>") -> SceneDesc:
    """Parse scene text into a validated :class:`SceneDesc`.

    Args:
        text: the whole file as a string (any of LF, CRLF or CR line ends).
        base_dir: directory that relative ``mesh`` paths are resolved against.
        source: the name used in error messages and stored in ``SceneDesc.source``.

    Returns:
        The scene, with every frame, already checked by ``SceneDesc.validate()``.

    Raises:
        SceneError: the text breaks the format; ``str(err)`` starts with ``source:LINE:``.
    """
    return _Parser(text, Path(base_dir), source).parse()


def load_scene(path: str | os.PathLike) -> SceneDesc:
    """Read and parse the scene file at ``path``; mesh paths are relative to its directory.

    Raises:
        SceneError: the file cannot be read (missing, a directory, binary, not UTF-8) or breaks
            the format. Problems with the file as a whole read ``PATH: ...`` (there is no line);
            everything else reads ``PATH:LINE: ...``.
    """
    p = Path(path)
    source = str(path)
    if not p.exists():
        raise SceneError("no such scene file", source, None)
    if p.is_dir():
        raise SceneError("expected a scene file, found a directory", source, None)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SceneError(f"cannot read the scene file: {e.strerror or e}", source, None) from None
    nul = data.find(b"\x00")
    if nul >= 0:
        raise SceneError("expected a text scene file, found a binary file (NUL byte)", source,
                         data.count(b"\n", 0, nul) + 1)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"expected UTF-8 text, found byte 0x{data[e.start]:02x} that is not "
                         f"(a binary file?)", source, data.count(b"\n", 0, e.start) + 1) from None
    return parse_scene(text, base_dir=p.parent, source=source)
