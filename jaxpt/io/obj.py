"""Wavefront OBJ meshes on the host (numpy only, no JAX here).

``load_obj`` uses its own small parser rather than trimesh.  With ``process=False,
maintain_order=True`` trimesh still (a) drops vertices no face references, and (b) when a
face corner's ``vn`` index differs from its ``v`` index it neither splits the vertex nor
keeps per-corner normals (a vertex whose corners disagree gets one of them, or a zero
vector).  Both break "vertices stay as written" and "vn normals used", so the parser below
keeps every ``v`` line in file order and records normals per face corner.

Normal representation (``MeshData``):

* ``corner_normals (F, 3, 3)`` float64: the unit shading normal of every face corner, set
  whenever the file has ``vn`` lines referenced by faces.  This is always correct, also for
  files whose faces reference different ``vn`` than ``v`` indices (hard edges, UV seams).
  Corners whose face gives no ``vn`` get the face's geometric (unit) normal.
* ``normals (V, 3)`` float64: per-vertex normals aligned with ``vertices``; set only when
  every face corner has a ``vn`` and each vertex is always paired with the same normal
  (so ``normals[faces] == corner_normals``).  Otherwise ``None``; unreferenced vertices get
  a zero normal.

Supported statements: ``v x y z [w]`` (w ignored), ``vn``, ``vt`` (ignored), ``f`` with
``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn`` corners, negative (relative) indices, polygons
(fan-triangulated around their first corner), ``#`` comments and ``\\`` line continuation.
Other statements (``o g s usemtl mtllib l p`` ...) are ignored.

Two parsers read them: the vectorised one of :mod:`jaxpt.io.obj_bulk` (whole-array numpy over
slices of the file, on a few threads) reads the file first and gives the arrays; where it meets
anything it leaves alone, an error among them, the line-by-line parser below reads the file
instead and gives the same arrays or the error with its FILE:LINE. A 1.31 M-triangle icosphere
(142 MB as ``write_obj`` writes it) loads in about 2.4 s on a 2-core machine, against 14-16 s
line by line.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .obj_bulk import parse_bulk as _parse_bulk


class MeshError(ValueError):
    """A mesh file (or array) that cannot be used: unreadable, empty, bad indices, NaNs."""


@dataclass(frozen=True)
class MeshData:
    """An indexed triangle mesh.

    vertices (V, 3) float64, faces (F, 3) int64 (counter-clockwise = front),
    normals (V, 3) float64 or None, corner_normals (F, 3, 3) float64 or None,
    dropped_degenerate: number of zero-area triangles removed by the loader.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    dropped_degenerate: int = 0
    corner_normals: np.ndarray | None = None

    @property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64 corner positions."""
        return self.vertices[self.faces]

    @property
    def shading_normals(self) -> np.ndarray | None:
        """(F, 3, 3) per-corner shading normals, or None when the mesh has none."""
        if self.corner_normals is not None:
            return self.corner_normals
        if self.normals is not None:
            return self.normals[self.faces]
        return None


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = n[..., 0] > 0
    return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0), ok


def _resolve(idx: int, n: int, what: str, where: str) -> int:
    if idx > 0:
        r = idx - 1
    elif idx < 0:
        r = n + idx
    else:
        raise MeshError(f"{where}: {what} index 0 is not valid (OBJ indices start at 1)")
    if not 0 <= r < n:
        raise MeshError(f"{where}: {what} index {idx} out of range (have {n})")
    return r


def _parse_floats(parts: list[str], count: int, where: str) -> list[float]:
    if len(parts) < count:
        raise MeshError(f"{where}: expected {count} numbers, got {len(parts)}")
    try:
        vals = [float(p) for p in parts[:count]]
    except ValueError as e:
        raise MeshError(f"{where}: bad number ({e})") from None
    if not all(math.isfinite(x) for x in vals):
        raise MeshError(f"{where}: non-finite coordinate")
    return vals


def _logical_lines(text: str):
    buf, start = "", None
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].rstrip()
        if start is None:
            start = lineno
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        yield start, buf + line
        buf, start = "", None
    if buf:
        yield start, buf


def load_obj(path: str | Path) -> MeshData:
    """Read a Wavefront OBJ file into a :class:`MeshData` (see the module docstring).

    Raises MeshError for a missing/unreadable file, no faces, out-of-range indices or
    non-finite numbers.  Zero-area triangles are dropped with a warning naming the file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MeshError(f"{path}: cannot read mesh file ({e.strerror or e})") from None
    arrays = _parse_bulk(data)
    if arrays is None:  # something the bulk parser leaves to this one: it also names errors
        arrays = _parse_lines(_decode(data), str(path))
    return _finish(*arrays, str(path))


def _decode(data: bytes) -> str:
    """The text ``Path.read_text(encoding="utf-8", errors="replace")`` gives (universal newlines)."""
    return data.decode("utf-8", errors="replace").replace("\r\n", "\n").replace("\r", "\n")


def _parse_lines(text: str, name: str):
    """The line-by-line parser: (vertices (V, 3), faces (F, 3), vn (N, 3), face_n (F, 3)) of
    ``text``, errors naming ``name``:LINE."""
    verts: list[list[float]] = []
    vnorms: list[list[float]] = []
    n_vt = 0
    face_v: list[tuple[int, int, int]] = []
    face_n: list[tuple[int, int, int]] = []  # -1 where the corner has no vn
    for lineno, line in _logical_lines(text):
        parts = line.split()
        if not parts:
            continue
        key, args = parts[0], parts[1:]
        where = f"{name}:{lineno}"
        if key == "v":
            verts.append(_parse_floats(args, 3, where))
        elif key == "vn":
            vnorms.append(_parse_floats(args, 3, where))
        elif key == "vt":
            n_vt += 1
        elif key == "f":
            if len(args) < 3:
                raise MeshError(f"{where}: a face needs at least 3 corners, got {len(args)}")
            cv, cn = [], []
            for corner in args:
                fields = corner.split("/")
                try:
                    vi = int(fields[0])
                    ti = int(fields[1]) if len(fields) > 1 and fields[1] else None
                    ni = int(fields[2]) if len(fields) > 2 and fields[2] else None
                except ValueError:
                    raise MeshError(f"{where}: bad face corner {corner!r}") from None
                cv.append(_resolve(vi, len(verts), "vertex", where))
                if ti is not None:
                    _resolve(ti, n_vt, "texture coordinate", where)
                cn.append(-1 if ni is None else _resolve(ni, len(vnorms), "normal", where))
            for k in range(1, len(cv) - 1):
                face_v.append((cv[0], cv[k], cv[k + 1]))
                face_n.append((cn[0], cn[k], cn[k + 1]))
    if not face_v:
        raise MeshError(f"{name}: mesh has no faces")
    return (np.asarray(verts, np.float64).reshape(-1, 3), np.asarray(face_v, np.int64),
            np.asarray(vnorms, np.float64).reshape(-1, 3), np.asarray(face_n, np.int64))


def _finish(vertices, faces, vn, face_n, name: str) -> MeshData:
    v0 = np.take(vertices, faces[:, 0], axis=0)
    cross = np.cross(np.take(vertices, faces[:, 1], axis=0) - v0, np.take(vertices, faces[:, 2], axis=0) - v0)
    del v0
    keep = np.any(cross != 0.0, axis=1) & np.all(np.isfinite(cross), axis=1)
    dropped = int(np.count_nonzero(~keep))
    if dropped:
        warnings.warn(f"{name}: dropped {dropped} zero-area triangle(s)", stacklevel=3)
        faces, face_n, cross = faces[keep], face_n[keep], cross[keep]
    if len(faces) == 0:
        raise MeshError(f"{name}: mesh has no faces (all {dropped} triangles have zero area)")

    normals = corner = None
    has = face_n >= 0
    if len(vn) and np.any(has):
        unit_vn, ok_vn = _unit(vn)
        every = bool(has.all())
        idx = face_n if every else np.maximum(face_n, 0)
        corner = np.take(unit_vn, idx, axis=0)
        bad = ~np.take(ok_vn, idx)  # zero-length vn: use the geometric normal
        if not every:
            bad |= ~has
        if bad.any():
            geo, _ = _unit(cross)
            corner = np.where(bad[..., None], geo[:, None, :], corner)
        if every and not bad.any():
            v_to_n = np.full(len(vertices), -1, np.int64)
            v_to_n[faces.ravel()] = face_n.ravel()
            if np.array_equal(np.take(v_to_n, faces), face_n):  # each vertex always meets one vn
                normals = np.zeros_like(vertices)
                used = v_to_n >= 0
                normals[used] = unit_vn[v_to_n[used]]
    return MeshData(vertices, faces, normals, dropped, corner)


def mesh_from_arrays(vertices, faces, normals=None, name: str = "<arrays>") -> MeshData:
    """Validate arrays into a MeshData (same rules as ``load_obj``)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (V, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise MeshError(f"{name}: non-finite vertex coordinate")
    if f.size == 0:
        raise MeshError(f"{name}: mesh has no faces")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise MeshError(f"{name}: faces must be integer (F, 3), got {f.dtype} {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"{name}: face index out of range (have {len(v)} vertices)")
    if normals is None:
        return _finish(v, f, np.zeros((0, 3)), np.full(f.shape, -1, np.int64), name)
    n = np.asarray(normals, np.float64)
    if n.shape != v.shape or not np.all(np.isfinite(n)):
        raise MeshError(f"{name}: normals must be finite with the vertices' shape {v.shape}")
    return _finish(v, f, n, f.copy(), name)


def write_obj(path: str | Path, mesh: MeshData) -> None:
    """Write ``mesh`` as OBJ (1-based indices; ``v//vn`` corners when it has normals)."""
    lines = ["# written by jaxpt.io.obj.write_obj"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    faces = mesh.faces + 1
    if mesh.normals is not None:
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in mesh.normals.tolist()]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in faces.tolist()]
    elif mesh.corner_normals is not None:
        lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in mesh.corner_normals.reshape(-1, 3).tolist()]
        for i, (a, b, c) in enumerate(faces.tolist()):
            k = 3 * i + 1
            lines.append(f"f {a}//{k} {b}//{k + 1} {c}//{k + 2}")
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in faces.tolist()]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def icosphere(subdivisions: int = 2, radius: float = 1.0) -> MeshData:
    """Closed unit icosphere with 20 * 4**subdivisions triangles, outward winding.

    Shared vertices (watertight index structure); normals = vertex directions.
    """
    if subdivisions < 0:
        raise ValueError("subdivisions must be >= 0")
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        np.float64,
    )
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        np.int64,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        edges.sort(axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + len(v)  # midpoints of edges (01, 12, 20)
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate([
            np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
            np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1),
        ])
    return MeshData(v * radius, f, v.copy(), 0, None)


def box_mesh() -> MeshData:
    """Unit cube [-0.5, 0.5]^3: 8 vertices, 12 triangles, outward (counter-clockwise) winding."""
    v = np.array(
        [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)], np.float64
    )  # index = 4*ix + 2*iy + iz
    f = np.array(
        [[0, 1, 3], [0, 3, 2],  # -x
         [4, 6, 7], [4, 7, 5],  # +x
         [0, 4, 5], [0, 5, 1],  # -y
         [2, 3, 7], [2, 7, 6],  # +y
         [0, 2, 6], [0, 6, 4],  # -z
         [1, 5, 7], [1, 7, 3]],  # +z
        np.int64,
    )
    return MeshData(v, f, None, 0, None)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of an indexed mesh (zero where no face meets)."""
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * unit normal
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, faces[:, k], cross)
    return _unit(n)[0]


def triangle_areas(mesh: MeshData) -> np.ndarray:
    """(F,) areas of ``mesh``'s triangles."""
    t = mesh.triangles
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=-1)


def displaced_icosphere(subdivisions: int = 7, radius: float = 1.0, *, pole_ratio: float = 3000.0,
                        amplitude: float = 0.15, octaves: int = 5, waves: int = 6,
                        seed: int = 0) -> MeshData:
    """A closed mesh shaped like a scan: very uneven triangle sizes over a bumpy surface.

    The icosphere of ``subdivisions`` (its faces unchanged, so the mesh stays watertight and
    outward-wound) has its vertices slid over the sphere by a conformal map (a Moebius boost
    along z) that crowds them toward the -z pole, so triangle areas near the two poles differ
    by ``pole_ratio``; then each vertex moves inward along its direction by ``amplitude *
    radius * u``, ``u`` in [0, 1] a sum of ``octaves`` octaves of ``waves`` random plane waves
    (seeded by ``seed``). Every vertex stays within ``radius`` of the origin and beyond
    ``(1 - amplitude) * radius``; the surface is star-shaped, so it does not intersect itself.
    Normals: area-weighted vertex normals.
    """
    if not 0.0 <= amplitude < 1.0:
        raise ValueError("amplitude must lie in [0, 1)")
    if pole_ratio < 1.0:
        raise ValueError("pole_ratio must be at least 1")
    ico = icosphere(subdivisions)
    p = ico.vertices
    # the boost z' = (z - b) / (1 - b z) magnifies areas by ((1 + b) / (1 - b))^2 from pole to pole
    s = math.sqrt(pole_ratio)
    b = (s - 1.0) / (s + 1.0)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    den = 1.0 - b * z
    k = math.sqrt(1.0 - b * b) / den
    q = np.stack([x * k, y * k, (z - b) / den], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    u = np.zeros(len(q))
    total = 0.0
    for o in range(octaves):
        d = rng.normal(size=(waves, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        phase = rng.uniform(0.0, 2.0 * math.pi, waves)
        w = 0.5**o
        u += w * np.abs(np.sin((2.0 ** (o + 1)) * (q @ d.T) + phase)).sum(axis=1) / waves
        total += w
    u /= total
    v = q * (radius * (1.0 - amplitude * u))[:, None]
    return MeshData(v, ico.faces, vertex_normals(v, ico.faces), 0, None)
