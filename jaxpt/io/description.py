"""Plain-Python description of a scene, mirroring the text format (no JAX here).

Every field is a Python value; ``line`` fields record where a block started in its file
(``None`` for descriptions built in Python). ``SceneDesc.validate()`` applies the format's
rules; the parser calls it, and so does ``build_scene``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import SceneError
from .. import options
from ..options import FORMER_KEYWORDS, renamed

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class MaterialDesc:
    """One ``MATERIAL`` block. Defaults are the format's."""

    rgb: Vec3 = (0.0, 0.0, 0.0)
    specex: float = 0.0
    specrgb: Vec3 = (1.0, 1.0, 1.0)
    refl: float = 0.0
    refr: float = 0.0
    ior: float = 1.0
    scatter: float = 0.0
    abscoeff: Vec3 = (0.0, 0.0, 0.0)
    rsctcoeff: float = 0.0
    emittance: float = 0.0
    line: int | None = None

    @property
    def lobe_weights(self) -> tuple[float, float, float]:
        """(diffuse, mirror/glossy, glass) mixture weights of the contract."""
        w_glass = self.refr
        w_mirror = (1.0 - self.refr) * self.refl
        w_diffuse = (1.0 - self.refr) * (1.0 - self.refl)
        return w_diffuse, w_mirror, w_glass

    @property
    def is_emitter(self) -> bool:
        return self.emittance > 0.0 and max(self.rgb) > 0.0


@dataclass(frozen=True)
class CameraFrame:
    """Per-frame camera lines."""

    eye: Vec3
    view: Vec3
    up: Vec3
    line: int | None = None


# Former names of CameraDesc fields: accepted as keywords and readable as attributes, with a
# DeprecationWarning (the file's keywords keep their names: ITERATIONS, FOCAL, FILE).
CAMERA_RENAMED = ("iterations", "focal", "file")


def _accepts_renamed(cls):
    """Let ``cls(...)`` (and so ``dataclasses.replace``) take the former field names, and read
    them as attributes."""
    init = cls.__init__

    @functools.wraps(init)
    def __init__(self, *args, **kw):
        init(self, *args, **renamed(kw, CAMERA_RENAMED, cls.__name__))

    cls.__init__ = __init__
    for old in CAMERA_RENAMED:
        new = FORMER_KEYWORDS[old]
        def former(self, old=old, new=new):
            warnings.warn(f"{cls.__name__}.{old} is deprecated; use .{new}", DeprecationWarning,
                          stacklevel=2)
            return getattr(self, new)
        setattr(cls, old, property(former, doc=f"Deprecated: ``{new}``."))
    return cls


@_accepts_renamed
@dataclass(frozen=True)
class CameraDesc:
    """The ``CAMERA`` block, in the library's names: ``spp`` is the file's ITERATIONS,
    ``focus_distance`` its FOCAL, ``width`` and ``height`` its RES, ``output`` its FILE
    (``iterations``, ``focal`` and ``file``, the former names, still work with a
    DeprecationWarning)."""

    width: int
    height: int
    fovy: float  # vertical half-angle, degrees (FOVY)
    spp: int  # samples per pixel (ITERATIONS)
    output: str  # the output image's path (FILE), as written
    frames: tuple[CameraFrame, ...]
    depth: int = 8  # longest path in segments (DEPTH)
    focus_distance: float = 0.0  # FOCAL: the thin lens's focus distance (0: a pinhole)
    aperture: float = 0.0  # APERTURE: the lens's radius (0: a pinhole)
    line: int | None = None

    def frame(self, n: int) -> CameraFrame:
        """Frame ``n``; a camera with fewer frames keeps its last one."""
        return self.frames[min(n, len(self.frames) - 1)]


@dataclass(frozen=True)
class TransformDesc:
    """Per-frame object transform ``T * Rx * Ry * Rz * S`` (degrees)."""

    trans: Vec3 = (0.0, 0.0, 0.0)
    rotat: Vec3 = (0.0, 0.0, 0.0)
    scale: Vec3 = (1.0, 1.0, 1.0)
    line: int | None = None


OBJECT_KINDS = ("sphere", "cube", "mesh")
MAX_SPP = options.MAX_SPP  # samples per pixel at most (ITERATIONS, spp=, --spp)


@dataclass(frozen=True)
class ObjectDesc:
    """One ``OBJECT`` block. ``mesh`` is the resolved .obj path for kind ``"mesh"``."""

    kind: str
    material: int
    frames: tuple[TransformDesc, ...]
    mesh: Path | None = None
    line: int | None = None
    mesh_line: int | None = None

    def frame(self, n: int) -> TransformDesc:
        """Frame ``n``; an object with fewer frames keeps its last one."""
        return self.frames[min(n, len(self.frames) - 1)]


@dataclass(frozen=True)
class SceneDesc:
    """A whole scene: materials, one camera, objects. ``source`` is the file it came from."""

    materials: tuple[MaterialDesc, ...]
    camera: CameraDesc
    objects: tuple[ObjectDesc, ...]
    source: str | None = None
    base_dir: Path = field(default_factory=Path.cwd)

    def with_camera(self, **changes) -> "SceneDesc":
        """This scene with the named camera fields replaced (``width=``, ``height=``,
        ``depth=``, ``spp=``, ...), validated; the scene itself when none are given."""
        if not changes:
            return self
        changes = renamed(dict(changes), CAMERA_RENAMED, "with_camera")
        return dataclasses.replace(self, camera=dataclasses.replace(self.camera, **changes)).validate()

    @property
    def num_frames(self) -> int:
        counts = [len(self.camera.frames)] + [len(o.frames) for o in self.objects]
        return max(counts)

    def validate(self) -> "SceneDesc":
        """Check the format's rules; raise :class:`SceneError` naming file and line."""
        src = self.source

        def err(msg, line):
            raise SceneError(msg, src, line)

        def finite(vals, what, line):
            for v in vals:
                if not math.isfinite(v):
                    err(f"{what}: expected finite numbers, found {v}", line)

        for i, m in enumerate(self.materials):
            finite((*m.rgb, m.specex, *m.specrgb, m.refl, m.refr, m.ior, m.scatter,
                    *m.abscoeff, m.rsctcoeff, m.emittance), f"MATERIAL {i}", m.line)
            if any(c < 0 or c > 1 for c in m.rgb):
                err(f"MATERIAL {i}: RGB values must lie in [0, 1], found {m.rgb}", m.line)
            if any(c < 0 for c in m.specrgb):
                err(f"MATERIAL {i}: SPECRGB values must be >= 0, found {m.specrgb}", m.line)
            if m.specex < 0:
                err(f"MATERIAL {i}: SPECX must be >= 0, found {m.specex}", m.line)
            for name, v in (("REFL", m.refl), ("REFR", m.refr)):
                if v < 0 or v > 1:
                    err(f"MATERIAL {i}: {name} must lie in [0, 1], found {v}", m.line)
            if m.refr > 0 and m.ior <= 0:
                err(f"MATERIAL {i}: REFRIOR must be > 0 for a refractive material, found {m.ior}", m.line)
            if m.emittance < 0:
                err(f"MATERIAL {i}: EMITTANCE must be >= 0, found {m.emittance}", m.line)
            if m.scatter not in (0.0, 1.0):
                err(f"MATERIAL {i}: SCATTER must be 0 or 1, found {m.scatter}", m.line)
            if any(c < 0 for c in m.abscoeff) or m.rsctcoeff < 0:
                err(f"MATERIAL {i}: ABSCOEFF and RSCTCOEFF must be >= 0", m.line)

        c = self.camera
        if not (isinstance(c.width, int) and isinstance(c.height, int)) or c.width <= 0 or c.height <= 0:
            err(f"CAMERA: RES must be two positive integers, found {c.width} {c.height}", c.line)
        finite((c.fovy, c.focus_distance, c.aperture), "CAMERA", c.line)
        if not 0 < c.fovy < 90:
            err(f"CAMERA: FOVY must lie in (0, 90) degrees, found {c.fovy}", c.line)
        if c.spp < 1:
            err(f"CAMERA: ITERATIONS must be >= 1, found {c.spp}", c.line)
        if c.depth < 0:
            err(f"CAMERA: DEPTH must be >= 0, found {c.depth}", c.line)
        if c.focus_distance < 0:
            err(f"CAMERA: FOCAL must be >= 0, found {c.focus_distance}", c.line)
        if c.aperture < 0:
            err(f"CAMERA: APERTURE must be >= 0, found {c.aperture}", c.line)
        if not c.frames:
            err("CAMERA: expected at least one 'frame 0' with EYE, VIEW and UP", c.line)
        for f in c.frames:
            finite((*f.eye, *f.view, *f.up), "CAMERA frame", f.line)
            vx, vy, vz = f.view
            ux, uy, uz = f.up
            vn = math.sqrt(vx * vx + vy * vy + vz * vz)
            cx, cy, cz = vy * uz - vz * uy, vz * ux - vx * uz, vx * uy - vy * ux
            if vn == 0:
                err("CAMERA: VIEW must not be the zero vector", f.line)
            if math.sqrt(cx * cx + cy * cy + cz * cz) <= 1e-12 * vn * max(
                    math.sqrt(ux * ux + uy * uy + uz * uz), 1e-300):
                err("CAMERA: UP must not be parallel to VIEW (or zero)", f.line)

        n_mat = len(self.materials)
        for i, o in enumerate(self.objects):
            if o.kind not in OBJECT_KINDS:
                err(f"OBJECT {i}: unknown object type {o.kind!r}, expected sphere, cube or mesh", o.line)
            if not 0 <= o.material < n_mat:
                rng = f"0..{n_mat - 1}" if n_mat else "none"
                err(f"OBJECT {i} refers to MATERIAL {o.material}, but only {rng} exist", o.line)
            if not o.frames:
                err(f"OBJECT {i}: expected at least one 'frame 0' with TRANS, ROTAT, SCALE", o.line)
            for t in o.frames:
                finite((*t.trans, *t.rotat, *t.scale), f"OBJECT {i}", t.line)
                if any(s == 0 for s in t.scale):
                    err(f"OBJECT {i}: SCALE has a zero component {t.scale}; the transform "
                        "cannot be inverted", t.line)
            if o.kind == "mesh" and o.mesh is None:
                err(f"OBJECT {i}: a mesh needs a .obj path", o.line)
        return self
