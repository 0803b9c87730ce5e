"""Ray intersection with transformed unit primitives, nearest hit, robust spawn offsets.

Single-ray kernels (one ray against one primitive, in object space) are vmapped over the
primitives of each kind present; absent kinds are never traced. Rays are ``(o, d)`` with
``d`` unit length in world space; a primitive's object-space ray has direction ``L^-1 d``
(not unit), so ``t`` is the world distance.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .fusion import fence, on_cpu
from .vecmath import apply_affine, apply_linear, dot, finite_tangent, matvec, normalize, safe_div

KIND_CUBE, KIND_SPHERE, KIND_MESH = 0, 1, 2
_NAMES = {KIND_CUBE: "cube", KIND_SPHERE: "sphere"}
_GAMMA_SCALE = 32.0  # error-bound multiplier: float32 eps times a safety factor


class Hit(NamedTuple):
    """Nearest-hit record of one ray. kind -1 means a miss (t = inf); b1, b2 are the
    barycentrics of a triangle hit (0 otherwise)."""

    t: jax.Array
    kind: jax.Array
    prim: jax.Array
    b1: jax.Array
    b2: jax.Array


# The kernels below work on the three components of a vector as separate arrays (``o[..., 0]``
# ...), never on (3,) vectors, and loop over the primitives in Python: under ``vmap`` every
# operation is then a flat (P,) loop that XLA fuses into a few large kernels. The (3,)-vector
# form with a vmap over primitives made (P, N, 3) temporaries and reductions over their
# short last axis, each of which ended a fusion; on the CPU it was 2x slower.
_UNROLL = 64  # primitives of one kind unrolled in Python; more go through a vmap


def _xyz(v):
    return v[..., 0], v[..., 1], v[..., 2]


def _affine3(m, p):
    """(3,4) affine times a point given as components (a tuple of 3 arrays)."""
    return tuple(m[i, 0] * p[0] + m[i, 1] * p[1] + m[i, 2] * p[2] + m[i, 3] for i in range(3))


def _linear3(m, v):
    return tuple(m[i, 0] * v[0] + m[i, 1] * v[1] + m[i, 2] * v[2] for i in range(3))


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def ray_sphere(o, d, tmin):
    """Nearest t > tmin of the object-space ray (component tuples) against the radius-0.5
    sphere (inf if none)."""
    return _sphere_t(o, d, _dot3(d, d), 0.25, tmin)


def _sphere_t(o, d, a, r2, tmin):
    """Nearest t > tmin of the ray ``o + t d`` (component tuples, ``a`` = |d|^2) against the
    sphere of squared radius ``r2`` about the origin (inf if none)."""
    b = _dot3(o, d)
    # Discriminant in the numerically stable form of Hearn & Baker (Ray Tracing Gems ch. 7).
    ba = b / a
    f = tuple(o[i] - ba * d[i] for i in range(3))
    disc = r2 - _dot3(f, f)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0) * a)
    q = -(b + jnp.where(b >= 0, sq, -sq))
    c = _dot3(o, o) - r2
    t0 = q / a
    t1 = safe_div(c, q)
    lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
    t = jnp.where(lo > tmin, lo, jnp.where(hi > tmin, hi, jnp.inf))
    return jnp.where(disc >= 0, t, jnp.inf)


def ray_cube(o, d, tmin):
    """Nearest t > tmin of the object-space ray (component tuples) against the unit cube
    [-0.5, 0.5]^3 (slab test; inf if none)."""
    return ray_box((-0.5,) * 3, (0.5,) * 3, o, *_slab_dirs(d), tmin)


def _slab_dirs(d):
    """``(1/d, d == 0)`` per component, for :func:`ray_box`: +-inf for a zero component, which
    ``ray_box`` masks instead of forming 0*inf."""
    return tuple(1.0 / c for c in d), tuple(c == 0 for c in d)


def ray_box(lo, hi, o, inv_d, zero, tmin):
    """Nearest t > tmin of a ray against the box [lo, hi] (slab test; component tuples;
    ``inv_d`` = 1/d and ``zero`` = (d == 0) per component, shared by every box of a world-space
    test; inf if none)."""
    t_near = t_far = None
    for i in range(3):
        t_a = (lo[i] - o[i]) * inv_d[i]
        t_b = (hi[i] - o[i]) * inv_d[i]
        # A zero component with the origin between the slabs spans all t; outside, no hit.
        inside = (o[i] >= lo[i]) & (o[i] <= hi[i])
        t_a = jnp.where(zero[i], jnp.where(inside, -jnp.inf, jnp.inf), t_a)
        t_b = jnp.where(zero[i], jnp.inf, t_b)  # outside the slab both bounds are +inf: a miss
        lo_t, hi_t = jnp.minimum(t_a, t_b), jnp.maximum(t_a, t_b)
        t_near = lo_t if t_near is None else jnp.maximum(t_near, lo_t)
        t_far = hi_t if t_far is None else jnp.minimum(t_far, hi_t)
    t = jnp.where(t_near > tmin, t_near, jnp.where(t_far > tmin, t_far, jnp.inf))
    return jnp.where(t_near <= t_far, t, jnp.inf)


def ray_world_sphere(c, r, o, d, tmin):
    """Nearest t > tmin of the world ray (component tuples, ``d`` unit) against the sphere of
    centre ``c`` (a tuple) and radius ``r``: ``ray_sphere``'s test without the map to object
    space, for spheres scaled uniformly (|d|^2 = 1: the divisions by it fold away)."""
    return _sphere_t(tuple(o[i] - c[i] for i in range(3)), d, 1.0, r * r, tmin)


def _ray_prim(m, kind, o, d, tmin):
    """t of the world ray (component tuples) against the primitive with to-object map ``m``."""
    fn = ray_cube if kind == KIND_CUBE else ray_sphere
    return fn(_affine3(m, o), _linear3(m, d), tmin)


def prim_t(kind: int, aligned: bool, w, o3, d3, inv_d, zero, tmin):
    """t of the world rays (component tuples) against one primitive: in world space when it is
    ``aligned`` (``w``: its world row, a cube's box ``[lo, hi]`` with the rays' ``inv_d``,
    ``zero`` of ``_slab_dirs``, or a sphere's ``[c, r]``), else through its to-object map
    (``w``: the (3, 4) map)."""
    if not aligned:
        return _ray_prim(w, kind, o3, d3, tmin)
    if kind == KIND_CUBE:
        return ray_box((w[0], w[1], w[2]), (w[3], w[4], w[5]), o3, inv_d, zero, tmin)
    return ray_world_sphere((w[0], w[1], w[2]), w[3], o3, d3, tmin)


def intersect_kind(shapes, kind: int, o, d, tmin=0.0):
    """t of one world ray (o, d: (3,)) against every primitive of one kind: (N,).
    Axis-aligned cubes and uniformly scaled spheres (static ``shapes.axis_aligned``) are
    tested in world space, as long as the kind's primitives are unrolled (up to ``_UNROLL``);
    the vmapped path beyond maps every ray to object space."""
    o3, d3 = _xyz(o), _xyz(d)
    n = shapes.material.shape[0]
    if n <= _UNROLL:
        aligned = shapes.axis_aligned
        if kind == KIND_CUBE and any(aligned):
            inv_d, zero = _slab_dirs(d3)  # one 1/d per ray, shared by every box
        else:
            inv_d = zero = None
        ts = []
        for j in range(n):
            al = j < len(aligned) and aligned[j]
            w = shapes.world[j] if al else shapes.to_object[j]
            ts.append(prim_t(kind, al, w, o3, d3, inv_d, zero, tmin))
        return jnp.stack(ts)
    return jax.vmap(lambda m: _ray_prim(m, kind, o3, d3, tmin))(shapes.to_object)


def _candidates(scene, o, d, tmin, mesh_tmax, mesh_any_hit):
    """One ray's distances to the primitives of each kind the scene has, as ((kind, t (N,)), ...)
    in the order cubes, spheres, and the mesh's (t, prim, b1, b2) (or () without meshes)."""
    per_kind = []
    for kind, shapes in ((KIND_CUBE, scene.cubes), (KIND_SPHERE, scene.spheres)):
        if shapes is None:
            continue
        with jax.named_scope(f"shape_{_NAMES[kind]}"):
            per_kind.append((kind, intersect_kind(shapes, kind, o, d, tmin)))
    mesh = ()
    if scene.meshes is not None:
        with jax.named_scope("shape_mesh"):
            from .embree import intersect_triangles  # the XLA BVH or Embree, as m.nodes is

            m = scene.meshes
            tmax = jnp.inf if mesh_tmax is None else jnp.asarray(mesh_tmax, jnp.float32)
            mesh = intersect_triangles(m.nodes, m.tris, o.astype(jnp.float32), d.astype(jnp.float32),
                                           tmax=tmax, tmin=tmin, any_hit=mesh_any_hit)
    return per_kind, mesh


def nearest_hit(scene, o, d, tmin=0.0, mesh_tmax=None, mesh_any_hit: bool = False) -> Hit:
    """Nearest hit of one world ray over every primitive kind the scene has.

    ``mesh_tmax``: mesh hits at ``t >= mesh_tmax`` are not looked for (the BVH skips boxes
    beyond it) and the mesh counts as missed there; shadow rays pass the distance beyond which
    any hit counts as the light anyway, so visibility is unchanged. ``mesh_any_hit`` (static):
    the BVH stops at the first triangle it finds before ``mesh_tmax`` instead of the nearest
    (an occlusion query: which occluder blocks a shadow ray does not matter)."""
    per_kind, mesh = _candidates(scene, o, d, tmin, mesh_tmax, mesh_any_hit)
    ts = [t for _, t in per_kind]
    kinds = [jnp.full(t.shape, kind, jnp.int32) for kind, t in per_kind]
    prims = [jnp.arange(t.shape[0], dtype=jnp.int32) for _, t in per_kind]
    b1 = b2 = jnp.zeros((), d.dtype)
    if not ts and not mesh:  # an empty scene: every ray escapes
        z = jnp.zeros((), d.dtype)
        return Hit(t=jnp.asarray(jnp.inf, d.dtype), kind=jnp.int32(-1), prim=jnp.int32(-1), b1=z, b2=z)
    if mesh:
        tm, pm, b1, b2 = mesh
        ts.append(tm.astype(d.dtype)[None])
        kinds.append(jnp.full((1,), KIND_MESH, jnp.int32))
        prims.append(pm[None])
        b1, b2 = b1.astype(d.dtype), b2.astype(d.dtype)
    t_all = jnp.concatenate(ts)
    # The nearest by argmin over the stacked distances. (A variadic (min, argmin) lax.reduce
    # measured within noise on the CPU and has no JVP rule for the integer operand, which
    # forward-mode camera derivatives need. A chain of selects, one per primitive, was 10x
    # slower in the wavefront loop: XLA duplicated the chain into each of its consumers.)
    i = jnp.argmin(t_all).astype(jnp.int32)
    t = finite_tangent(t_all[i])
    miss = ~jnp.isfinite(t)
    kind = jnp.where(miss, -1, jnp.concatenate(kinds)[i])
    is_mesh = kind == KIND_MESH
    return Hit(t=t, kind=kind, prim=jnp.where(miss, -1, jnp.concatenate(prims)[i]),
               b1=jnp.where(is_mesh, b1, 0.0), b2=jnp.where(is_mesh, b2, 0.0))


def nearest_hit_lanes(scene, o, d, tmin=0.0, mesh_tmax=None, mesh_any_hit: bool = False) -> Hit:
    """``nearest_hit`` of a batch of rays (o, d: (P, 3); ``mesh_tmax`` scalar or (P,)), with
    the same result bit for bit, for the wavefront's hot loop.

    The per-primitive distances come out of the vmap as separate (P,) rows, are stacked into
    one (N, P) array behind an optimization barrier, and the nearest is a min over rows plus a
    chain of row compares for its index. Reducing along the lanes' axis vectorizes on the
    CPU; the per-lane form's (P, N) concatenate and argmin over the minor axis did not, and
    without the barrier XLA recomputes every primitive test inside each consumer. Seed
    scene, 8 192 rays on the 2-core CPU: 589 -> 152 us."""
    def lane(o1, d1, tmax1):
        per_kind, mesh = _candidates(scene, o1, d1, tmin, tmax1, mesh_any_hit)
        # one (P,) row per unrolled primitive; a vmapped kind stays one (P, N) block
        rows = [r for _, t in per_kind for r in ([t[j] for j in range(t.shape[0])]
                                                  if t.shape[0] <= _UNROLL else [t])]
        return rows, mesh

    tmax = jnp.full(o.shape[:1], jnp.inf, jnp.float32) if mesh_tmax is None else \
        jnp.broadcast_to(jnp.asarray(mesh_tmax, jnp.float32), o.shape[:1])
    counts = kind_counts(scene)
    rows, mesh = jax.vmap(lane)(o, d, tmax)
    rows = [r[None] if r.ndim == 1 else r.T for r in rows]
    b1 = b2 = jnp.zeros(o.shape[:1], d.dtype)
    if mesh:
        tm, pm, b1, b2 = mesh
        rows.append(tm.astype(d.dtype)[None])
        b1, b2 = b1.astype(d.dtype), b2.astype(d.dtype)
    if not rows:  # an empty scene: every ray escapes
        z = jnp.zeros(o.shape[:1], d.dtype)
        return Hit(t=jnp.full(o.shape[:1], jnp.inf, d.dtype), kind=jnp.full(o.shape[:1], -1, jnp.int32),
                   prim=jnp.full(o.shape[:1], -1, jnp.int32), b1=z, b2=z)
    T = fence(jax.lax.optimization_barrier(jnp.concatenate(rows, axis=0)))
    n = T.shape[0]
    if n <= _UNROLL and on_cpu():
        # a chain of minimums over the rows: elementwise, it joins the fusion that reads it
        # (a reduce over the rows was a separate, slow library call on the CPU)
        t = T[0]
        for j in range(1, n):
            t = jnp.minimum(t, T[j])
        t = finite_tangent(t)
    else:
        t = finite_tangent(jnp.min(T, axis=0))
    if n <= _UNROLL:  # the first row holding the minimum, as argmin picks it
        i = jnp.full(t.shape, n - 1, jnp.int32)
        for j in range(n - 2, -1, -1):
            i = jnp.where(T[j] == t, j, i)
    else:
        i = jnp.argmin(T, axis=0).astype(jnp.int32)
    return hit_of_rows(t, i, counts, pm if mesh else None, b1, b2)


def kind_counts(scene) -> list[tuple[int, int]]:
    """((kind, number of primitives), ...) of the scene's cubes and spheres, in row order."""
    return [(k, sh.material.shape[0]) for k, sh in ((KIND_CUBE, scene.cubes), (KIND_SPHERE, scene.spheres))
            if sh is not None]


def hit_of_rows(t, i, counts, pm=None, b1=None, b2=None) -> Hit:
    """The Hit of lanes whose nearest is row ``i`` at distance ``t`` (P,), rows numbered as
    ``nearest_hit_lanes`` stacks them: ``counts`` = ((kind, n), ...) of the cubes and spheres,
    then the mesh's row, whose triangle and barycentrics are ``pm``, ``b1``, ``b2``."""
    miss = ~jnp.isfinite(t)
    kind = jnp.full(t.shape, KIND_MESH, jnp.int32)
    prim = jnp.zeros(t.shape, jnp.int32) if pm is None else pm
    start = sum(c for _, c in counts)
    for k, c in reversed(counts):
        start -= c
        mine = (i >= start) & (i < start + c)
        kind = jnp.where(mine, k, kind)
        prim = jnp.where(mine, i - start, prim)
    is_mesh = kind == KIND_MESH
    z = jnp.zeros(t.shape, t.dtype)
    b1, b2 = (z if b is None else b for b in (b1, b2))
    return Hit(t=t, kind=jnp.where(miss, -1, kind), prim=jnp.where(miss, -1, prim),
               b1=jnp.where(is_mesh, b1, 0.0), b2=jnp.where(is_mesh, b2, 0.0))


class SurfacePoint(NamedTuple):
    """Where a ray hit: world point, outward unit geometric normal, error bound (>= 0, world
    units) for spawning, material id, unit shading normal (= n except on meshes with vertex
    normals)."""

    p: jax.Array
    n: jax.Array
    err: jax.Array
    material: jax.Array
    ns: jax.Array


def _surface_of_prims(kinds, shapes_list, hit: Hit, o, d):
    """Surface point on the cube or sphere ``hit`` names: the primitives of both kinds are
    one table here (concatenated per trace, a few dozen rows), so each lane gathers its
    transforms once and maps the hit point once; only the kind's projection onto its surface
    differs (both are computed and selected: a few multiply-adds)."""
    def cat(field):
        xs = [getattr(sh, field) for sh in shapes_list]
        return xs[0] if len(xs) == 1 else jnp.concatenate(xs)

    g = jnp.clip(hit.prim, 0, shapes_list[0].material.shape[0] - 1)
    if len(kinds) == 2:  # cubes first, then spheres
        n0, n1 = (sh.material.shape[0] for sh in shapes_list)
        g = jnp.where(hit.kind == kinds[1], n0 + jnp.clip(hit.prim, 0, n1 - 1), g)
    t = jnp.where(jnp.isfinite(hit.t), hit.t, 0.0)
    m_obj = cat("to_object")[g]
    m_world = cat("to_world")[g]
    po = apply_affine(m_obj, o) + t * apply_linear(m_obj, d)
    cands = []
    for kind in kinds:
        if kind == KIND_SPHERE:
            # Re-project onto the surface: the object-space point is then exact to a few ulps.
            ps = po * (0.5 / jnp.maximum(jnp.sqrt(dot(po, po)), 1e-30))
            cands.append((ps, ps))
        else:
            ax = jnp.argmax(jnp.abs(po)).astype(jnp.int32)
            onehot = jnp.arange(3, dtype=jnp.int32) == ax
            pc = jnp.where(onehot, jnp.where(po[ax] >= 0, 0.5, -0.5), jnp.clip(po, -0.5, 0.5))
            cands.append((pc, jnp.where(onehot, jnp.sign(pc), 0.0)))
    po, n_obj = cands[0]
    if len(kinds) == 2:
        is1 = hit.kind == kinds[1]
        po, n_obj = jnp.where(is1, cands[1][0], po), jnp.where(is1, cands[1][1], n_obj)
    p = apply_affine(m_world, po)
    n = normalize(matvec(cat("normal_mat")[g], n_obj))
    # Forward error bound of the affine map (pbrt-v4 Transform::ApplyPoint error).
    eps = jnp.asarray(jnp.finfo(p.dtype).eps, p.dtype) * _GAMMA_SCALE
    err = eps * (matvec(jnp.abs(m_world), jnp.abs(po)) + jnp.abs(m_world[:, 3]))
    return SurfacePoint(p=p, n=n, err=err, material=cat("material")[g], ns=n)


@jax.named_scope("shape_mesh")
def _surface_of_mesh(meshes, hit: Hit, dt):
    prim = jnp.clip(hit.prim, 0, meshes.material.shape[0] - 1)
    v0 = meshes.tris.v0[prim].astype(dt)
    v1 = meshes.tris.v1[prim].astype(dt)
    v2 = meshes.tris.v2[prim].astype(dt)
    b0 = 1.0 - hit.b1 - hit.b2
    # The barycentric point, with pbrt-v4's bound gamma(7) * sum |b_i v_i|.
    p = b0 * v0 + hit.b1 * v1 + hit.b2 * v2
    eps = jnp.asarray(jnp.finfo(jnp.float32).eps, dt) * _GAMMA_SCALE
    err = eps * (jnp.abs(b0 * v0) + jnp.abs(hit.b1 * v1) + jnp.abs(hit.b2 * v2))
    n = normalize(jnp.cross(v1 - v0, v2 - v0))
    ns = n
    if meshes.normals is not None:
        c = meshes.normals[prim].astype(dt)
        ns = normalize(b0 * c[0] + hit.b1 * c[1] + hit.b2 * c[2])
        ns = jnp.where(dot(ns, ns) > 0, ns, n)
    return SurfacePoint(p=p, n=n, err=err, material=meshes.material[prim], ns=ns)


def surface_point(scene, hit: Hit, o, d) -> SurfacePoint:
    """Surface data at a hit (garbage but finite for a miss; callers mask)."""
    present = [(k, sh) for k, sh in ((KIND_CUBE, scene.cubes), (KIND_SPHERE, scene.spheres))
               if sh is not None]
    outs = []
    if present:
        kinds, shapes_list = zip(*present, strict=True)
        outs.append((kinds[0], _surface_of_prims(kinds, shapes_list, hit, o, d)))
    if scene.meshes is not None:
        outs.append((KIND_MESH, _surface_of_mesh(scene.meshes, hit, d.dtype)))
    sp = outs[0][1]
    for kind, other in outs[1:]:
        sel = hit.kind == kind
        sp = jax.tree_util.tree_map(partial(_select, sel), other, sp)
    return sp


def _select(cond, a, b):
    return jnp.where(cond, a, b)


def offset_origin(p, n, err, w):
    """Spawn point for direction ``w`` from a surface point: pushed along the normal, to
    ``w``'s side, by the error bound projected on the normal (scale-invariant, no epsilon)."""
    off = dot(jnp.abs(n), err) * n
    return p + jnp.where(dot(w, n) >= 0, off, -off)
