"""BVH traversal and watertight ray/triangle intersection on the device (pure JAX).

Every function here handles ONE ray; callers ``jax.vmap`` them over a batch (a vmapped
``lax.while_loop`` runs until the last lane is done, the others idle under a mask).

Triangle test: Woop, Benthin & Wald, "Watertight Ray/Triangle Intersection", JCGT 2(1)
2013, without backface culling.  Per ray: ``kz`` = axis of largest ``|d|``, ``kx, ky`` the
next two (swapped when ``d[kz] < 0`` to keep the winding), shear constants
``Sx = d[kx]/d[kz], Sy = d[ky]/d[kz], Sz = 1/d[kz]``.  Per triangle: translate the vertices
to the ray origin, permute and shear them, evaluate the three 2D edge functions, reject if
they have mixed signs or sum to 0, then ``t = (U*Az + V*Bz + W*Cz) / det``.

How edges stay watertight in float32 (the paper's double-precision fallback is replaced):

* Vertices are transformed per vertex with the same operations whatever triangle or corner
  they belong to, so a vertex shared by two triangles gets bit-identical 2D coordinates.
* Each edge function ``e(P, Q) = Qx*Py - Qy*Px`` is evaluated in a *canonical order*: with
  ``(P, Q)`` sorted lexicographically by their sheared 2D coordinates, both triangles that
  share the edge compute the very same expression on the same operands and one of them
  negates it.  Their values are therefore exact negatives of each other even if the
  compiler contracts ``a*b - c*d`` into a fused multiply-add (XLA:GPU may), so a ray
  crossing the shared edge is accepted by at least one of the two triangles.
* A value of exactly 0 counts as inside for both triangles (the test only rejects *mixed*
  strict signs), so rays exactly through an edge or vertex hit (possibly both) neighbours.
  Without FMA contraction, ``fl(a*b) - fl(c*d)`` has the exact sign or is 0 (rounding is
  monotonic), which also makes vertices watertight; a ray through a vertex exactly gives 0
  for the two edges at that vertex under any contraction.

Boxes: slab test with ``inv_d = 1/d``.  For a direction component of 0 the slab times are
``+-inf`` (ray parallel to the slab: inside for all t, or never), except ``0 * inf = NaN``
when the origin lies exactly on a slab plane; that NaN is caught and treated as "inside for
all t" (the closed slab contains the ray), so no NaN ever reaches the min/max.  The exit
time is scaled by ``1 + 2*gamma(3)`` as in pbrt-v4 so float32 rounding never culls a box
that a ray grazes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

STACK_SIZE = 64
MAX_LEAF = 4
_EPS32 = float(np.finfo(np.float32).eps) / 2.0
_GAMMA3 = 3 * _EPS32 / (1 - 3 * _EPS32)
_BOX_PAD = float(np.float32(1 + 2 * _GAMMA3))


class BVHNodes(NamedTuple):
    """Device BVH (pbrt-v4 ``LinearBVHNode`` layout, see ``jaxpt.bvh_build``).

    bounds_min, bounds_max (N, 3) float32; offset, count, axis (N,) int32.
    """

    bounds_min: jax.Array
    bounds_max: jax.Array
    offset: jax.Array
    count: jax.Array
    axis: jax.Array


class Triangles(NamedTuple):
    """Triangle corners v0, v1, v2, each (F, 3) float32 (in the BVH's reordered order)."""

    v0: jax.Array
    v1: jax.Array
    v2: jax.Array


def device_bvh(bvh, tri_vertices) -> tuple[BVHNodes, Triangles]:
    """(BVHNodes, Triangles) on the device from a host ``bvh_build.BVH`` and the ORIGINAL
    (F, 3, 3) triangles (they are reordered here with ``bvh.prim_order``)."""
    if bvh.max_leaf_size > MAX_LEAF:
        raise ValueError(f"BVH leaves hold up to {bvh.max_leaf_size} triangles; traversal handles {MAX_LEAF}")
    if bvh.max_depth >= STACK_SIZE:
        raise ValueError(f"BVH depth {bvh.max_depth} needs a stack deeper than {STACK_SIZE}")
    tv = np.asarray(tri_vertices, np.float32)[np.asarray(bvh.prim_order)]
    arrays = (bvh.bounds_min, bvh.bounds_max, bvh.offset, bvh.count, bvh.axis)
    nodes = BVHNodes(*(jnp.asarray(a) for a in arrays))
    return nodes, triangles_from_array(tv)


def triangles_from_array(tri_vertices) -> Triangles:
    """Triangles from an (F, 3, 3) array (no reordering)."""
    tv = jnp.asarray(tri_vertices, jnp.float32)
    return Triangles(tv[:, 0], tv[:, 1], tv[:, 2])


class _Ray(NamedTuple):
    o: jax.Array  # (3,)
    d: jax.Array  # (3,)
    inv_d: jax.Array  # (3,) 1/d, +-inf for zero components
    kx: jax.Array
    ky: jax.Array
    kz: jax.Array
    sx: jax.Array
    sy: jax.Array
    sz: jax.Array


def _pick(v, k):
    """v[..., k] for a scalar int k, by exact selects (no gather)."""
    return _pick3(v[..., 0], v[..., 1], v[..., 2], k)


def _pick3(x, y, z, k):
    return jnp.where(k == 0, x, jnp.where(k == 1, y, z))


def _prepare_ray(o, d) -> _Ray:
    o = jnp.asarray(o, jnp.float32)
    d = jnp.asarray(d, jnp.float32)
    ad = jnp.abs(d)
    kz = jnp.where(ad[0] >= ad[1], jnp.where(ad[0] >= ad[2], 0, 2), jnp.where(ad[1] >= ad[2], 1, 2))
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dz = _pick(d, kz)
    kx, ky = jnp.where(dz < 0, ky, kx), jnp.where(dz < 0, kx, ky)
    sx = _pick(d, kx) / dz
    sy = _pick(d, ky) / dz
    sz = 1.0 / dz
    inv_d = 1.0 / d  # +-inf where d == 0 (sign of the zero): handled in the slab test
    return _Ray(o, d, inv_d, kx, ky, kz, sx, sy, sz)


def _watertight(ray: _Ray, corners, tmin, tmax):
    """Watertight test of one ray against triangles given as ``corners``: three (x, y, z)
    tuples (v0, v1, v2), every component an array of one common shape S.

    Returns (hit bool, t, b1, b2), each of shape S.  Component-wise arrays (rather than a
    trailing axis of 3) keep XLA's loops contiguous and vectorised.
    """

    def shear(c):  # the same operations for every corner: shared vertices agree bitwise
        ax, ay, az = c[0] - ray.o[0], c[1] - ray.o[1], c[2] - ray.o[2]
        z = _pick3(ax, ay, az, ray.kz)
        return (
            _pick3(ax, ay, az, ray.kx) - ray.sx * z,
            _pick3(ax, ay, az, ray.ky) - ray.sy * z,
            ray.sz * z,
        )

    A, B, C = (shear(c) for c in corners)

    def edge(P, Q):  # e(P, Q) = Qx*Py - Qy*Px, evaluated in canonical (sorted) vertex order
        swap = (Q[0] < P[0]) | ((Q[0] == P[0]) & (Q[1] < P[1]))
        px, py = jnp.where(swap, Q[0], P[0]), jnp.where(swap, Q[1], P[1])
        qx, qy = jnp.where(swap, P[0], Q[0]), jnp.where(swap, P[1], Q[1])
        val = qx * py - qy * px
        return jnp.where(swap, -val, val)

    u, v, w = edge(B, C), edge(C, A), edge(A, B)
    mixed = ((u < 0) | (v < 0) | (w < 0)) & ((u > 0) | (v > 0) | (w > 0))
    det = u + v + w
    T = u * A[2] + v * B[2] + w * C[2]
    ok = ~mixed & (det != 0)
    inv_det = 1.0 / jnp.where(ok, det, 1.0)
    t = T * inv_det
    hit = ok & (t > tmin) & (t < tmax)
    return hit, t, v * inv_det, w * inv_det


def _components(tris: Triangles):
    return tuple(tuple(v[:, j] for j in range(3)) for v in (tris.v0, tris.v1, tris.v2))


def intersect_triangles_bvh(nodes: BVHNodes, tris: Triangles, o, d, tmax=jnp.inf, tmin=0.0):
    """Nearest hit of ONE ray ``o + t d`` (o, d: (3,)) with t in (tmin, tmax).

    Returns ``(t, prim, b1, b2)``: float32 t (inf on a miss), int32 ``prim`` = index into
    the REORDERED triangles ``tris`` (-1 on a miss; map with ``prim_order``), float32
    barycentrics of v1 and v2 (hit point = (1-b1-b2) v0 + b1 v1 + b2 v2).
    """
    ray = _prepare_ray(o, d)
    tmin = jnp.asarray(tmin, jnp.float32)
    tmax = jnp.asarray(tmax, jnp.float32)
    n_tris = tris.v0.shape[0]
    lanes = jnp.arange(MAX_LEAF, dtype=jnp.int32)
    # One row per node / triangle so that each loop step does one gather of each (these
    # concatenations do not depend on the ray and are hoisted out of vmap by XLA).
    lo = tuple(nodes.bounds_min[:, j] for j in range(3))
    hi = tuple(nodes.bounds_max[:, j] for j in range(3))
    comps = _components(tris)  # 3 corners x 3 components, each (F,)

    def cond(s):
        return s[0] >= 0

    def body(s):
        node, sp, stack, t_best, prim, b1, b2 = s
        off, cnt, ax = nodes.offset[node], nodes.count[node], nodes.axis[node]
        t0 = [(lo[j][node] - ray.o[j]) * ray.inv_d[j] for j in range(3)]
        t1 = [(hi[j][node] - ray.o[j]) * ray.inv_d[j] for j in range(3)]
        # d[j] == 0 gives +-inf, or NaN (0 * inf) when the origin lies on that slab plane:
        # the ray then runs inside the closed slab for all t.
        nan = [jnp.isnan(a) | jnp.isnan(b) for a, b in zip(t0, t1, strict=True)]
        tn = [jnp.where(n, -jnp.inf, jnp.minimum(a, b)) for a, b, n in zip(t0, t1, nan, strict=True)]
        tf = [jnp.where(n, jnp.inf, jnp.maximum(a, b)) for a, b, n in zip(t0, t1, nan, strict=True)]
        t_near = jnp.maximum(jnp.maximum(tn[0], tn[1]), tn[2])
        t_far = jnp.minimum(jnp.minimum(tf[0], tf[1]), tf[2]) * _BOX_PAD
        hit_box = jnp.maximum(t_near, tmin) <= jnp.minimum(t_far, t_best)
        is_leaf = cnt > 0

        # Leaf: test up to MAX_LEAF triangles at once.
        idx = jnp.minimum(off + lanes, n_tris - 1)
        corners = tuple(tuple(c[idx] for c in corner) for corner in comps)
        h, th, hb1, hb2 = _watertight(ray, corners, tmin, t_best)
        h = h & (lanes < cnt) & hit_box & is_leaf
        th = jnp.where(h, th, jnp.inf)
        k = jnp.argmin(th)
        better = th[k] < t_best
        t_best = jnp.where(better, th[k], t_best)
        prim = jnp.where(better, idx[k], prim)
        b1 = jnp.where(better, hb1[k], b1)
        b2 = jnp.where(better, hb2[k], b2)

        # Interior: go to the near child, push the far one; otherwise pop.  The stack is
        # read and written with one-hot selects (cheaper than batched scatters under vmap).
        descend = hit_box & ~is_leaf
        neg = _pick(ray.d, ax) < 0
        near = jnp.where(neg, off, node + 1)
        far = jnp.where(neg, node + 1, off)
        top = stack[jnp.maximum(sp - 1, 0)]
        stack = lax.dynamic_update_index_in_dim(stack, jnp.where(descend, far, top * 0 + stack[sp]), sp, 0)
        new_node = jnp.where(descend, near, jnp.where(sp > 0, top, -1))
        sp = jnp.where(descend, sp + 1, jnp.maximum(sp - 1, 0))
        return new_node, sp, stack, t_best, prim, b1, b2

    init = (
        jnp.int32(0),
        jnp.int32(0),
        jnp.zeros(STACK_SIZE, jnp.int32),
        tmax,
        jnp.int32(-1),
        jnp.float32(0),
        jnp.float32(0),
    )
    _, _, _, t, prim, b1, b2 = lax.while_loop(cond, body, init)
    t = jnp.where(prim >= 0, t, jnp.inf)
    return t, prim, b1, b2


def intersect_triangles_brute(tris: Triangles, o, d, tmax=jnp.inf, tmin=0.0):
    """Reference: nearest hit of ONE ray against every triangle (same test and outputs as
    ``intersect_triangles_bvh``; ``prim`` indexes ``tris``; ties go to the lowest index)."""
    ray = _prepare_ray(o, d)
    h, t, b1, b2 = _watertight(ray, _components(tris), jnp.float32(tmin), jnp.float32(tmax))
    t = jnp.where(h, t, jnp.inf)
    k = jnp.argmin(t)
    found = h[k]
    return (
        jnp.where(found, t[k], jnp.inf),
        jnp.where(found, k, -1).astype(jnp.int32),
        jnp.where(found, b1[k], 0.0),
        jnp.where(found, b2[k], 0.0),
    )
