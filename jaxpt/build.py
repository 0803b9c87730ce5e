"""The bridge: SceneDesc + frame -> Scene (arrays) + Features (static)."""

from __future__ import annotations

import math

import numpy as np

from .io.description import SceneDesc, TransformDesc
from .errors import SceneError
from .scene import Camera, Emitters, Features, Materials, Media, Meshes, Scene, Shapes

_CUBE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                         dtype=np.float64)


def _rot(axis: int, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def object_to_world(t: TransformDesc) -> np.ndarray:
    """The (3,4) affine ``T * Rx * Ry * Rz * S`` of the format, in float64."""
    lin = _rot(0, t.rotat[0]) @ _rot(1, t.rotat[1]) @ _rot(2, t.rotat[2]) @ np.diag(t.scale)
    return np.concatenate([lin, np.asarray(t.trans, np.float64)[:, None]], axis=1)


def _axis_aligned(lin: np.ndarray) -> bool:
    """Whether ``lin`` maps the coordinate axes onto the coordinate axes (a permutation times
    a diagonal, up to the ~1e-16 that cos(90 degrees) leaves in float64)."""
    big = np.abs(lin) > 1e-12 * np.abs(lin).max()
    return bool(np.all(big.sum(axis=0) == 1) and np.all(big.sum(axis=1) == 1))


def _uniform(lin: np.ndarray) -> bool:
    """Whether ``lin`` is a rotation times a uniform scale (maps the unit sphere to a sphere)."""
    sv = np.linalg.svd(lin, compute_uv=False)
    return bool(sv.max() - sv.min() <= 1e-12 * sv.max())


def _world_box(m: np.ndarray) -> np.ndarray:
    """``[lo, hi]`` of the image of the unit cube [-0.5, 0.5]^3 under the affine ``m``."""
    h = 0.5 * np.abs(m[:, :3]).sum(axis=1)
    return np.concatenate([m[:, 3] - h, m[:, 3] + h])


def _sphere_world(m: np.ndarray) -> np.ndarray:
    """``[c, r, r, r]``: centre and radius of the image of the radius-0.5 sphere under a
    uniform-scale ``m`` (r = half the largest singular value: the bounding sphere of an
    ellipsoid otherwise)."""
    r = 0.5 * np.linalg.svd(m[:, :3], compute_uv=False).max()
    return np.concatenate([m[:, 3], [r, r, r]])


def _invert(m: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(m[:, :3])
    return np.concatenate([inv, -inv @ m[:, 3:]], axis=1)


def _cube_face_areas(lin: np.ndarray) -> np.ndarray:
    """World areas of the six unit faces: |det L| * |L^-T n|."""
    nm = np.linalg.inv(lin).T
    return abs(np.linalg.det(lin)) * np.linalg.norm(_CUBE_NORMALS @ nm.T, axis=1)


def _sphere_area(lin: np.ndarray) -> float:
    """Surface area of the image of the radius-0.5 sphere (ellipsoid, Knud Thomsen's formula
    is not exact; use the exact value for uniform scale and quadrature otherwise)."""
    sv = np.linalg.svd(lin, compute_uv=False) * 0.5
    if np.allclose(sv, sv[0], rtol=1e-6):
        return 4 * math.pi * sv[0] ** 2
    # Quadrature of |det L| |L^-T n| over the unit-sphere directions (exact in the limit).
    n_th, n_ph = 256, 512
    th = (np.arange(n_th) + 0.5) * math.pi / n_th
    ph = (np.arange(n_ph) + 0.5) * 2 * math.pi / n_ph
    th, ph = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    nm = np.linalg.inv(lin).T
    j = abs(np.linalg.det(lin)) * np.linalg.norm(n @ nm.T, axis=-1)
    return float(np.sum(j * np.sin(th)) * (math.pi / n_th) * (2 * math.pi / n_ph) * 0.25)


def luminance(rgb):
    """Rec. 709 luminance of RGB: a tuple of three, or a numpy or JAX array of shape (..., 3).
    Emitters are picked for light sampling by EMITTANCE x luminance(RGB) x area."""
    r, g, b = (rgb[..., i] for i in range(3)) if hasattr(rgb, "shape") else rgb
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


def build_scene(desc: SceneDesc, frame: int = 0, *, dtype=np.float32) -> Scene:
    """Build frame ``frame`` of ``desc`` into a :class:`Scene` pytree.

    Args:
      desc: a validated (or validatable) scene description.
      frame: which frame; objects and the camera with fewer frames keep their last one.
      dtype: float dtype of the arrays (float64 for reference checks under jax_enable_x64).
    Returns:
      Scene with float/int32 array leaves and static Features.
    """
    import jax.numpy as jnp

    desc.validate()
    if not 0 <= frame < desc.num_frames:
        raise SceneError(f"frame {frame} does not exist; the scene has frames 0..{desc.num_frames - 1}",
                         desc.source)
    fdt = np.dtype(dtype)

    def arr(x, dt=fdt):
        return jnp.asarray(np.asarray(x, dtype=dt))

    mats = desc.materials
    # An index-matched medium boundary (SCATTER 1, REFR 0) has no lobes: rays pass straight.
    w = np.array([(0.0, 0.0, 0.0) if _matched(m) else m.lobe_weights for m in mats],
                 np.float64).reshape(-1, 3)
    specex = np.array([m.specex for m in mats], np.float64)
    materials = Materials(
        rgb=arr([m.rgb for m in mats]), specex=arr(specex), specrgb=arr([m.specrgb for m in mats]),
        w_diffuse=arr(w[:, 0]), w_mirror=arr(w[:, 1]), w_glass=arr(w[:, 2]),
        ior=arr([m.ior if m.ior > 0 else 1.0 for m in mats]),
        emittance=arr([m.emittance if m.is_emitter else 0.0 for m in mats]),
        refl=arr([m.refl for m in mats]), refr=arr([m.refr for m in mats]),
    )

    # Transforms and emitter power per object, grouped by kind.
    groups: dict[str, list] = {"cube": [], "sphere": []}
    mesh_parts = []
    has_media = any(mats[o.material].scatter == 1.0 for o in desc.objects)
    solids = []  # with media: every object as a closed solid, for medium containment
    for i, o in enumerate(desc.objects):
        if o.kind == "mesh":
            mp = _mesh_part(desc, i, o, frame)
            mesh_parts.append(mp)
            if has_media:
                solids.append(_mesh_solid(i, o, _part_tris(mp)))
            continue
        m = object_to_world(o.frame(frame))
        lin = m[:, :3]
        if abs(np.linalg.det(lin)) < 1e-300:
            raise SceneError(f"OBJECT {i}: transform is singular", desc.source, o.frame(frame).line)
        mat = mats[o.material]
        if has_media:
            solids.append(_prim_solid(i, o, m))
        if o.kind == "cube":
            faces = _cube_face_areas(lin)
            area = float(faces.sum())
        else:
            faces = np.zeros(6)
            area = _sphere_area(lin)
            sv = np.linalg.svd(lin, compute_uv=False)
            if mat.is_emitter and not np.allclose(sv, sv[0], rtol=1e-5):
                raise SceneError(f"OBJECT {i}: an emissive sphere must be scaled uniformly "
                                 "(light sampling of ellipsoids is not implemented)",
                                 desc.source, o.frame(frame).line)
        power = mat.emittance * luminance(mat.rgb) * area if mat.is_emitter else 0.0
        # World-space test in every frame (so every frame compiles to the same program): a cube
        # rotated by multiples of 90 degrees, a sphere scaled uniformly.
        test = _axis_aligned if o.kind == "cube" else _uniform
        aligned = all(test(object_to_world(o.frame(f))[:, :3]) for f in range(desc.num_frames))
        groups[o.kind].append(dict(index=i, m=m, mat=o.material, faces=faces, area=area, power=power,
                                   aligned=aligned))

    total_power = sum(g["power"] for k in groups for g in groups[k])
    total_power += sum(float(mp["power"].sum()) for mp in mesh_parts)
    shapes = {}
    for kind, items in groups.items():
        if not items:
            shapes[kind] = None
            continue
        ms = np.stack([g["m"] for g in items])
        inv = np.stack([_invert(x) for x in ms])
        shapes[kind] = Shapes(
            to_world=arr(ms), to_object=arr(inv),
            normal_mat=arr(np.transpose(inv[:, :, :3], (0, 2, 1))),
            material=arr([g["mat"] for g in items], np.int32),
            emit_pmf=arr([g["power"] / total_power if total_power > 0 else 0.0 for g in items]),
            inv_area=arr([1.0 / g["area"] for g in items]),
            face_area=arr(np.stack([g["faces"] for g in items])),
            world=arr(np.stack([(_world_box if kind == "cube" else _sphere_world)(x) for x in ms])),
            axis_aligned=tuple(g["aligned"] for g in items),
        )

    outer = _outer_media(desc, solids) if has_media else {}
    for mp in mesh_parts:
        mp["outer"] = outer.get(mp["index"], -1)
    meshes, mesh_rows, mesh_outer = _build_meshes(mesh_parts, total_power, arr, fdt)
    emitters = None
    emit_kinds = []
    rows = []
    for kind_id, kind in enumerate(("cube", "sphere")):
        for p, g in enumerate(groups[kind]):
            if g["power"] > 0:
                rows.append((kind_id, p, g))
                if kind not in emit_kinds:
                    emit_kinds.append(kind)
    if mesh_rows is not None:
        emit_kinds.append("mesh")
    if rows or mesh_rows is not None:
        n_prim = len(rows)
        n_tri = 0 if mesh_rows is None else len(mesh_rows[0])
        power = np.concatenate([np.array([g["power"] for _, _, g in rows], np.float64),
                                np.zeros(0) if mesh_rows is None else mesh_rows[1]])
        cdf = np.cumsum(power / total_power)
        cdf[-1] = 1.0
        center = np.zeros((n_prim + n_tri, 3))
        radius = np.zeros(n_prim + n_tri)
        for r, (_, _, g) in enumerate(rows):
            center[r] = g["m"][:, 3]
            radius[r] = 0.5 * abs(np.linalg.det(g["m"][:, :3])) ** (1 / 3)
        kind = np.concatenate([np.array([r[0] for r in rows], np.int32), np.full(n_tri, 2, np.int32)])
        prim = np.concatenate([np.array([r[1] for r in rows], np.int32),
                               np.zeros(0, np.int32) if mesh_rows is None else mesh_rows[0]])
        emitters = Emitters(kind=arr(kind, np.int32), prim=arr(prim, np.int32), cdf=arr(cdf),
                            center=arr(center), radius=arr(radius),
                            single=(int(kind[0]), int(prim[0])) if len(kind) == 1 else None)

    # Lobes actually used by some object's material.
    used = {o.material for o in desc.objects}
    lobes = set()
    for i in used:
        wd, wm, wg = w[i]
        if wd > 0:
            lobes.add("diffuse")
        if wm > 0:
            lobes.add("mirror" if mats[i].specex == 0 else "glossy")
        if wg > 0:
            lobes.add("glass")

    cam = desc.camera
    cf = cam.frame(frame)
    view = np.asarray(cf.view, np.float64)
    fwd = view / np.linalg.norm(view)
    right = np.cross(view, cf.up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    camera = Camera(eye=arr(cf.eye), forward=arr(fwd), right=arr(right), up=arr(up),
                    fovy=arr(cam.fovy), focus_distance=arr(cam.focus_distance), aperture=arr(cam.aperture),
                    width=cam.width, height=cam.height)
    kinds = [k for k in ("cube", "sphere") if shapes[k] is not None]
    if meshes is not None:
        kinds.append("mesh")
    features = Features(
        kinds=tuple(kinds),
        lobes=tuple(sorted(lobes)), emitters=tuple(emit_kinds),
        thin_lens=cam.aperture > 0 and cam.focus_distance > 0, media=has_media,
    )
    media = None
    if has_media:
        by_kind = {k: [outer.get(g["index"], -1) for g in groups[k]] for k in groups}
        n_matched = sum(1 for o in desc.objects if _matched(mats[o.material]))
        media = Media(
            sigma_a=arr([m.abscoeff if m.scatter == 1.0 else (0.0, 0.0, 0.0) for m in mats]),
            sigma_s=arr([m.rsctcoeff if m.scatter == 1.0 else 0.0 for m in mats]),
            is_medium=arr([m.scatter == 1.0 for m in mats], bool),
            matched=arr([_matched(m) for m in mats], bool),
            camera=arr(_innermost(solids, np.asarray(cf.eye, np.float64), mats), np.int32),
            outer_cube=arr(by_kind["cube"], np.int32) if groups["cube"] else None,
            outer_sphere=arr(by_kind["sphere"], np.int32) if groups["sphere"] else None,
            outer_mesh=arr(mesh_outer, np.int32) if meshes is not None else None,
            # A convex boundary is crossed at most twice; meshes may need more (capped).
            shadow_steps=min(2 * n_matched, 16) + 1,
            medium_ids=tuple(i for i, m in enumerate(mats) if m.scatter == 1.0))
    return Scene(camera=camera, materials=materials, cubes=shapes["cube"], spheres=shapes["sphere"],
                 meshes=meshes, emitters=emitters, features=features, depth=cam.depth, media=media)


def _matched(m) -> bool:
    """SCATTER 1 with REFR 0: an index-matched medium boundary."""
    return m.scatter == 1.0 and m.refr == 0.0


def _contains(solid, p) -> bool:
    """Whether world point ``p`` is inside the closed solid (unit shape in object space; a
    mesh by the parity of its crossings along a fixed ray)."""
    if solid["kind"] != "mesh":
        po = _invert(solid["m"]) @ np.append(p, 1.0)
        return bool(np.all(np.abs(po) < 0.5)) if solid["kind"] == "cube" else bool(po @ po < 0.25)
    t = solid["tris"]
    d = np.array([0.5773, 0.5774, 0.5776])
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    pv = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-300
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p - t[:, 0]
    u = np.einsum("ij,ij->i", s, pv) * inv
    qv = np.cross(s, e1)
    v = (qv @ d) * inv
    tt = np.einsum("ij,ij->i", e2, qv) * inv
    hits = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > 0)
    return bool(hits.sum() % 2 == 1)


def _innermost(solids, p, mats, exclude=None, min_volume=0.0) -> int:
    """Material id of the smallest SCATTER 1 solid containing ``p`` (other than ``exclude``,
    larger than ``min_volume``), or -1."""
    best, vol = -1, math.inf
    for s in solids:
        if s["index"] == exclude or mats[s["material"]].scatter != 1.0 or s["volume"] <= min_volume:
            continue
        if s["volume"] < vol and _contains(s, p):
            best, vol = s["material"], s["volume"]
    return best


def _mesh_solid(index: int, o, tris) -> dict:
    """A mesh object as a closed solid (world-space triangles), for medium containment."""
    vol = abs(float(np.sum(np.einsum("ij,ij->i", tris[:, 0], np.cross(tris[:, 1], tris[:, 2]))))) / 6
    return dict(index=index, kind="mesh", tris=tris, material=o.material, volume=vol,
                centre=tris.reshape(-1, 3).mean(axis=0))


def _prim_solid(index: int, o, m) -> dict:
    """A cube or sphere (object-to-world ``m``) as a closed solid, for medium containment."""
    vol = abs(np.linalg.det(m[:, :3])) * (1.0 if o.kind == "cube" else math.pi / 6)
    return dict(index=index, kind=o.kind, m=m, material=o.material, volume=vol)


def medium_layout(desc: SceneDesc, frame: int = 0) -> tuple[dict, int]:
    """Where the media are, as the renderer sees them: (object index -> material id of the medium
    outside the object (-1: none), material id of the medium the camera starts in (-1: none)).
    Used by translations to other renderers (``jaxpt.tools.peer_mitsuba``); ``build_scene`` computes
    the same from the same solids."""
    solids = []
    for i, o in enumerate(desc.objects):
        if o.kind == "mesh":
            solids.append(_mesh_solid(i, o, _part_tris(_mesh_part(desc, i, o, frame))))
        else:
            solids.append(_prim_solid(i, o, object_to_world(o.frame(frame))))
    eye = np.asarray(desc.camera.frame(frame).eye, np.float64)
    return _outer_media(desc, solids), _innermost(solids, eye, desc.materials)


def _outer_media(desc, solids) -> dict:
    """Object index -> the medium outside it: the innermost larger SCATTER 1 solid that
    contains the object's centre (its translation; a mesh's mean vertex)."""
    mats = desc.materials
    out = {}
    for s in solids:
        c = s["centre"] if s["kind"] == "mesh" else s["m"][:, 3]
        out[s["index"]] = _innermost(solids, c, mats, exclude=s["index"], min_volume=s["volume"])
    return out


_MESH_CACHE: dict = {}


def _load_mesh(desc: SceneDesc, index: int, o):
    """Load (and cache by path and mtime) the .obj of OBJECT ``index``; errors name the
    scene's FILE:LINE and the .obj. Returns (MeshData, whether its shading normals are its
    vertex normals at the faces' corners, bit for bit)."""
    import os

    from .io.obj import MeshError, load_obj

    path = o.mesh
    try:
        key = (str(path), os.stat(path).st_mtime_ns)
    except OSError as e:
        raise SceneError(f"OBJECT {index}: cannot read mesh {path}: {e.strerror}", desc.source,
                         o.mesh_line or o.line) from None
    if key not in _MESH_CACHE:
        try:
            mesh = load_obj(path)
        except MeshError as e:
            raise SceneError(f"OBJECT {index}: bad mesh {path}: {e}", desc.source,
                             o.mesh_line or o.line) from None
        per_vertex = mesh.normals is not None and (
            mesh.corner_normals is None
            or np.array_equal(mesh.corner_normals.view(np.uint64),
                                                   np.take(mesh.normals, mesh.faces, axis=0).view(np.uint64)))
        _MESH_CACHE[key] = mesh, per_vertex
    return _MESH_CACHE[key]


def _mesh_part(desc: SceneDesc, index: int, o, frame: int) -> dict:
    """One mesh object in world space: its vertices ``wv`` (V, 3) float64 and the vertex indices
    of its triangles' corners ``corners`` (F, 3) (:func:`_part_tris` gathers the two), unit
    shading normals per vertex ``vn`` (V, 3) or per corner ``cn`` (F, 3, 3) (or neither),
    material, area, power. Vertices and vertex normals are transformed before they are gathered
    into corners: the numbers of transforming every corner, at a fraction of the work."""
    mesh, per_vertex = _load_mesh(desc, index, o)
    m = object_to_world(o.frame(frame))
    lin, tr = m[:, :3], m[:, 3]
    flip = np.linalg.det(lin) < 0  # a mirroring transform flips the winding: keep fronts outside
    corners = mesh.faces[:, [0, 2, 1]] if flip else mesh.faces
    wv = mesh.vertices @ lin.T + tr
    normals = mesh.normals if per_vertex else mesh.shading_normals
    if normals is not None:
        nm = np.linalg.inv(lin).T  # normals transform by L^-T
        normals = normals @ nm.T
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-300)
        if flip and not per_vertex:
            normals = normals[:, [0, 2, 1]]
    v0 = np.take(wv, corners[:, 0], axis=0)
    cross = np.cross(np.take(wv, corners[:, 1], axis=0) - v0, np.take(wv, corners[:, 2], axis=0) - v0)
    area = 0.5 * np.linalg.norm(cross, axis=-1)
    mat = desc.materials[o.material]
    lum = mat.emittance * luminance(mat.rgb) if mat.is_emitter else 0.0
    return dict(index=index, wv=wv, corners=corners, vn=normals if per_vertex else None,
                cn=None if per_vertex else normals, material=o.material, area=area, power=lum * area)


def _part_tris(part, dtype=np.float64) -> np.ndarray:
    """(F, 3, 3) world-space corners of a :func:`_mesh_part` (in ``dtype``)."""
    return np.take(part["wv"].astype(dtype, copy=False), part["corners"], axis=0)


def _part_normals(part, dtype):
    """(F, 3, 3) shading normals of a :func:`_mesh_part` in ``dtype``, or None."""
    if part["vn"] is not None:
        return np.take(part["vn"].astype(dtype), part["corners"], axis=0)
    return None if part["cn"] is None else part["cn"].astype(dtype)


def _build_meshes(parts, total_power, arr, fdt):
    """One BVH over every mesh triangle of the frame. Returns (Meshes | None, emitter rows
    (triangle index in BVH order, power) | None, outer medium per triangle in BVH order)."""
    if not parts:
        return None, None, None
    keep = np.concatenate([p["area"] for p in parts]) > 0
    if not keep.all():  # triangles that collapse in world space can never be hit
        import warnings

        warnings.warn(f"{int((~keep).sum())} mesh triangles have zero area after transforming; dropped",
                      stacklevel=3)
        parts = [dict(p, corners=p["corners"][p["area"] > 0], area=p["area"][p["area"] > 0],
                      power=p["power"][p["area"] > 0], outer=p.get("outer", -1),
                      cn=None if p["cn"] is None else p["cn"][p["area"] > 0])
                 for p in parts]
    tris = np.concatenate([_part_tris(p, np.float32) for p in parts])
    material = np.concatenate([np.full(len(p["area"]), p["material"], np.int32) for p in parts])
    area = np.concatenate([p["area"] for p in parts])
    power = np.concatenate([p["power"] for p in parts])
    normals = [_part_normals(p, fdt) for p in parts]
    has_normals = any(n is not None for n in normals)
    if has_normals:  # parts without shading normals get their geometric normals
        normals = np.concatenate([
            np.repeat(_unit_normals(_part_tris(p))[:, None, :], 3, axis=1).astype(fdt) if n is None else n
            for p, n in zip(parts, normals, strict=True)])
    else:
        normals = None
    nodes, dtris, order = mesh_accelerator(tris)
    del tris
    outer = np.concatenate([np.full(len(p["area"]), p.get("outer", -1), np.int32) for p in parts])
    if not np.array_equal(order, np.arange(len(order))):  # the BVH's order (Embree keeps the input's)
        material, area, power, outer = material[order], area[order], power[order], outer[order]
        normals = normals[order] if has_normals else None
    pmf = power / total_power if total_power > 0 else np.zeros(len(order))
    meshes = Meshes(nodes=nodes, tris=dtris, normals=None if normals is None else arr(normals),
                    material=arr(material, np.int32), emit_pmf=arr(pmf), inv_area=arr(1.0 / area))
    emissive = np.nonzero(power > 0)[0]
    rows = (emissive.astype(np.int32), power[emissive]) if len(emissive) else None
    return meshes, rows, outer


def mesh_accelerator(tris):
    """What ``build_scene`` traces a frame's world-space (F, 3, 3) mesh triangles with: Embree's
    scene on a CPU where Embree loads (the triangles in their own order), else the binned-SAH BVH,
    laid out for the Pallas kernel where it is used (a GPU) or for the XLA traversal. Returns
    (nodes, device triangles, order: the input index of each device triangle)."""
    from .kernels import embree

    if embree.use_embree():
        return embree.device_meshes(tris)
    from .io.bvh_build import build_bvh
    from .kernels import pallas_bvh
    from .kernels.bvh import device_bvh

    bvh = build_bvh(np.asarray(tris, np.float32))
    nodes, dtris = (pallas_bvh.device_nodes if pallas_bvh.use_pallas() else device_bvh)(bvh, tris)
    return nodes, dtris, np.asarray(bvh.prim_order)


def _unit_normals(tris):
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
