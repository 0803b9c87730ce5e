"""BVH traversal and watertight ray/triangle intersection on the device (pure JAX).

Every public function here handles ONE ray; callers ``jax.vmap`` them over a batch.  A
plain vmapped ``lax.while_loop`` would run until the slowest lane of the whole batch is
done (the tail of grazing rays visits ~10x the mean number of nodes), so
``intersect_triangles_bvh`` carries a ``custom_vmap`` rule that steps the batch with lane
compaction (``_nearest_batched``), and a ``custom_jvp`` rule that differentiates only the
hit triangle's test, never the loop.  Traversal (pbrt-v4 order): the root box is tested
before the loop; a step at an interior node tests both children's boxes (stored together
in the parent's row), goes to the nearer one hit and pushes the other if it is hit too, so
missed boxes never cost a step; a leaf step tests its one triangle, stored in the leaf node.

``device_bvh(..., width=4)`` (or ``WIDTH = 4``) builds a 4-wide layout instead: 1.6-1.8x
fewer steps, each dearer. The default (``WIDTH = None``) is per platform, ``default_width()``:
4 on a GPU, where it traverses 1.36x faster (docs/PERF.md), 2 elsewhere, since on
the CPU the 4-wide step is 2x slower. ``_TAIL_UNROLL`` and ``_SORT_NODES`` are
traversal options (off; neither paid on the CPU or, at 80 triangles, on the GPU).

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

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..scene import pytree_dataclass, static_field
from .vecmath import round_up

STACK_SIZE = 64
MAX_LEAF = 1  # triangles per leaf of the device layout (stored in the leaf node)
_EPS32 = float(np.finfo(np.float32).eps) / 2.0
_GAMMA3 = 3 * _EPS32 / (1 - 3 * _EPS32)
_BOX_PAD = float(np.float32(1 + 2 * _GAMMA3))


@pytree_dataclass
class BVHNodes:
    """Device BVH: pbrt-v4's depth-first ``LinearBVHNode`` order (see ``jaxpt.io.bvh_build``),
    with one triangle per leaf and the leaf's triangle stored in the node itself, so that one
    traversal step reads one 64-byte row (one cache line), whatever the node.

    rows (N, 16) float32: columns 0-11 hold, for an interior node, the boxes of its two
    children ``[lo(c0), hi(c0), lo(c1), hi(c1)]`` (c0 = i + 1, c1 = link), for a leaf its
    triangle ``[v0, v1, v2]`` and three zeros; column 12 holds the int32 bits of ``link``:
    an interior node's second child (always > 0), or ``-1 - j`` for a leaf holding
    reordered triangle j; columns 13-15 are padding.
    root_box (6,) float32: ``[lo, hi]`` of node 0.
    stack_size: static traversal stack length (tree depth + 1), part of the compiled program.
    width, n_inner: static; ``width`` 4 is the 4-wide layout of ``_device_bvh4`` (rows of 32
    floats: ``n_inner`` nodes, then one row per triangle), 2 the layout above.
    """

    rows: jax.Array
    root_box: jax.Array
    stack_size: int = static_field()
    width: int = static_field(default=2)
    n_inner: int = static_field(default=0)


class Triangles(NamedTuple):
    """Triangle corners v0, v1, v2, each (F, 3) float32 (in the BVH's reordered order)."""

    v0: jax.Array
    v1: jax.Array
    v2: jax.Array


WIDTH: int | None = None  # children per node of the layout device_bvh makes (2 or 4; None: default_width())


def default_width() -> int:
    """The layout's width for the default backend: 4 on a GPU, 2 on a CPU (docs/PERF.md)."""
    return 4 if jax.default_backend() in ("gpu", "cuda", "rocm") else 2


def device_bvh(bvh, tri_vertices, width: int | None = None) -> tuple[BVHNodes, Triangles]:
    """(BVHNodes, Triangles) on the device from a host ``bvh_build.BVH`` with one triangle
    per leaf (``build_bvh(..., max_leaf=1)``, the default) and the ORIGINAL (F, 3, 3)
    triangles (they are reordered here with ``bvh.prim_order``)."""
    if bvh.max_leaf_size > MAX_LEAF:
        raise ValueError(f"BVH leaves hold up to {bvh.max_leaf_size} triangles; traversal handles {MAX_LEAF}")
    if bvh.max_depth >= STACK_SIZE:
        raise ValueError(f"BVH depth {bvh.max_depth} needs a stack deeper than {STACK_SIZE}")
    tv = np.asarray(tri_vertices, np.float32)[np.asarray(bvh.prim_order)]
    width = width or WIDTH or default_width()
    if width not in (2, 4):
        raise ValueError(f"BVH width must be 2 or 4, got {width}")
    if width == 4:
        return _device_bvh4(bvh, tv), triangles_from_array(tv)
    bmin, bmax, off, cnt = bvh.node_arrays(np.int32)
    n = len(off)
    inner = np.flatnonzero(cnt == 0)
    leaf = np.flatnonzero(cnt > 0)
    rows = np.zeros((n, 16), np.float32)
    for k, child in enumerate((inner + 1, off[inner])):
        rows[inner, 6 * k:6 * k + 3] = bmin[child]
        rows[inner, 6 * k + 3:6 * k + 6] = bmax[child]
    rows[leaf, :9] = tv[off[leaf]].reshape(-1, 9)
    rows[:, 12] = np.where(cnt > 0, -1 - off, off).astype(np.int32).view(np.float32)
    nodes = BVHNodes(
        rows=jnp.asarray(rows),
        root_box=jnp.asarray(np.concatenate([bmin[0], bmax[0]])),
        stack_size=max(1, int(bvh.max_depth) + 1),
    )
    return nodes, triangles_from_array(tv)


def _node_depths(inner, off):
    """Depth of every node of a binary depth-first BVH (root 0), level by level."""
    depth = np.zeros(len(off), np.int32)
    frontier, d = np.array([0]), 0
    while frontier.size:
        depth[frontier] = d
        fi = frontier[inner[frontier]]
        frontier = np.concatenate([fi + 1, off[fi]])
        d += 1
    return depth


def _device_bvh4(bvh, tv) -> BVHNodes:
    """The 4-wide layout: the binary interior nodes at even depth become nodes of four
    children (their grandchildren; a child that is a leaf stands for itself, with an empty
    slot beside it), and every triangle gets a row of its own after the nodes.

    rows (n_inner + F, 32) float32. A node's row: columns 0-23 the four children's boxes,
    component-major (lo x of slots 0-3, lo y, lo z, hi x, hi y, hi z), columns 24-27 the int32
    bits of the children's row indices (-1: empty slot), 28-31 padding. A triangle's row:
    columns 0-8 its corners v0, v1, v2. Row r >= n_inner is reordered triangle r - n_inner."""
    bmin, bmax, off, cnt = bvh.node_arrays()
    F = len(tv)
    inner = cnt == 0
    if not inner[0]:  # a single leaf: one node holding it
        sel = np.array([0])
        slots = np.array([[0, -1, -1, -1]])
    else:
        sel = np.flatnonzero(inner & (_node_depths(inner, off) % 2 == 0))
        c = np.stack([sel + 1, off[sel]], 1)  # (n4, 2) children
        g = np.full((len(sel), 4), -1, np.int64)
        for k in range(2):
            ck = c[:, k]
            ci = inner[ck]
            g[:, 2 * k] = np.where(ci, ck + 1, ck)
            g[:, 2 * k + 1] = np.where(ci, off[ck], -1)
        slots = g
    n4 = len(sel)
    new_id = np.full(len(off), -1, np.int64)
    new_id[sel] = np.arange(n4)
    valid = slots >= 0
    sl = np.where(valid, slots, 0)
    link = np.where(inner[sl], new_id[sl], n4 + off[sl])
    link = np.where(valid, link, -1)
    assert np.all(~valid | (link >= 0))
    rows = np.zeros((n4 + F, 32), np.float32)
    for j in range(3):
        rows[:n4, 4 * j:4 * j + 4] = np.where(valid, bmin[sl, j], 0)
        rows[:n4, 12 + 4 * j:12 + 4 * j + 4] = np.where(valid, bmax[sl, j], 0)
    rows[:n4, 24:28] = link.astype(np.int32).view(np.float32)
    rows[n4:, :9] = tv.reshape(F, 9)
    depth4 = (int(bvh.max_depth) + 2) // 2  # nodes on the longest root-to-leaf path
    return BVHNodes(rows=jnp.asarray(rows), root_box=jnp.asarray(np.concatenate([bmin[0], bmax[0]])),
                    stack_size=3 * depth4 + 3, width=4, n_inner=n4)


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


class _Trav(NamedTuple):
    """Traversal state of one ray (``node`` -1 once it is done)."""

    node: jax.Array
    sp: jax.Array
    stack: jax.Array
    t: jax.Array
    prim: jax.Array
    b1: jax.Array
    b2: jax.Array


def _slab(lo, hi, ray: _Ray, tmin, t_best):
    """(entry distance, hit) of the ray against the box [lo, hi] (3-tuples of scalars),
    clipped to (tmin, t_best)."""
    t0 = [(lo[j] - ray.o[j]) * ray.inv_d[j] for j in range(3)]
    t1 = [(hi[j] - ray.o[j]) * ray.inv_d[j] for j in range(3)]
    # d[j] == 0 gives +-inf, or NaN (0 * inf) when the origin lies on that slab plane:
    # the ray then runs inside the closed slab for all t.
    nan = [jnp.isnan(a) | jnp.isnan(b) for a, b in zip(t0, t1, strict=True)]
    tn = [jnp.where(n, -jnp.inf, jnp.minimum(a, b)) for a, b, n in zip(t0, t1, nan, strict=True)]
    tf = [jnp.where(n, jnp.inf, jnp.maximum(a, b)) for a, b, n in zip(t0, t1, nan, strict=True)]
    t_near = jnp.maximum(jnp.maximum(jnp.maximum(tn[0], tn[1]), tn[2]), tmin)
    t_far = jnp.minimum(jnp.minimum(tf[0], tf[1]), tf[2]) * _BOX_PAD
    return t_near, t_near <= jnp.minimum(t_far, t_best)


def _start(nodes: BVHNodes, o, d, tmax, tmin):
    """(ray, initial state) of one ray: the root box is tested here, so the loop only ever
    visits nodes whose box the ray hits.

    A ray that cannot hit anything starts done: an empty interval (tmax <= tmin: the
    wavefront passes tmax 0 for lanes without a path), a non-finite origin or direction, or
    a zero direction. (Without this, a zero or NaN direction makes every slab test pass,
    inf <= inf or NaN, and the ray visits a large part of the tree: 2 410 of the 7 679 nodes
    of scenes/mesh.txt for d = 0 at the origin.)"""
    ray = _prepare_ray(o, d)
    tmin = jnp.asarray(tmin, jnp.float32)
    tmax = jnp.asarray(tmax, jnp.float32)
    rb = nodes.root_box
    _, root_hit = _slab((rb[0], rb[1], rb[2]), (rb[3], rb[4], rb[5]), ray, tmin, tmax)
    root_hit = (root_hit & (tmax > tmin) & jnp.all(jnp.isfinite(ray.o)) & jnp.all(jnp.isfinite(ray.d))
                & jnp.any(ray.d != 0))
    st = _Trav(node=jnp.where(root_hit, 0, -1).astype(jnp.int32), sp=jnp.int32(0),
               stack=jnp.zeros(nodes.stack_size, jnp.int32), t=tmax, prim=jnp.int32(-1),
               b1=jnp.float32(0), b2=jnp.float32(0))
    return ray, tmin, st


def _step(nodes: BVHNodes, tris: Triangles, ray: _Ray, tmin, st: _Trav, any_hit: bool = False) -> _Trav:
    """One traversal step of one ray at ``st.node``, a node whose box the ray hits; a lane
    that is done (node -1) is left unchanged, so batched loops need no select of the state.
    ``any_hit`` (static): the first hit in (tmin, tmax) ends the traversal (shadow rays).

    The node's row is read once: as a leaf's triangle (watertight test) and as an interior
    node's two child boxes (slab tests); ``link``'s sign picks which result counts."""
    if nodes.width == 4:
        return _step4(nodes, ray, tmin, st, any_hit)
    node, sp, stack, t_best = st.node, st.sp, st.stack, st.t
    act = node >= 0
    nd = jnp.maximum(node, 0)
    r = nodes.rows[nd]  # one gather of one 64-byte row
    row = [r[j] for j in range(12)]
    lk = lax.bitcast_convert_type(r[12], jnp.int32)
    is_leaf = act & (lk < 0)
    inner = act & (lk >= 0)

    corners = (tuple(row[0:3]), tuple(row[3:6]), tuple(row[6:9]))
    h, th, hb1, hb2 = _watertight(ray, corners, tmin, t_best)
    better = h & is_leaf
    t_new = jnp.where(better, th, t_best)
    prim = jnp.where(better, -1 - lk, st.prim)
    b1 = jnp.where(better, hb1, st.b1)
    b2 = jnp.where(better, hb2, st.b2)

    # Interior: test both children's boxes; go to the nearer one hit, push the other if it
    # is hit too; pop when neither is (or after a leaf).  Missed boxes never cost a step.
    tn0, h0 = _slab(row[0:3], row[3:6], ray, tmin, t_best)
    tn1, h1 = _slab(row[6:9], row[9:12], ray, tmin, t_best)
    c0, c1 = node + 1, lk
    h0 = h0 & inner
    h1 = h1 & inner
    first0 = h0 & (~h1 | (tn0 <= tn1))
    near = jnp.where(first0, c0, c1)
    far = jnp.where(first0, c1, c0)
    push = h0 & h1
    go = h0 | h1
    # Stack read/write by dynamic index (a per-lane gather/scatter under vmap); one-hot
    # selects and a shift register measured no better resp. much worse on the CPU.  Entry
    # ``sp`` is above the top (dead) whatever this step does, so ``far`` is written there
    # unconditionally: the write does not read the stack.
    top = stack[jnp.maximum(sp - 1, 0)]
    stack = lax.dynamic_update_index_in_dim(stack, far, sp, 0)
    new_node = jnp.where(go, near, jnp.where(sp > 0, top, -1))
    if any_hit:
        new_node = jnp.where(better, -1, new_node)
    new_node = jnp.where(act, new_node, -1)
    sp = jnp.where(push, sp + 1, jnp.where(go | ~act, sp, jnp.maximum(sp - 1, 0)))
    return _Trav(new_node, sp, stack, t_new, prim, b1, b2)


def _cas(a, b):
    """Compare-and-swap of two (key, value) pairs: the smaller key first."""
    sw = b[0] < a[0]
    return ((jnp.where(sw, b[0], a[0]), jnp.where(sw, b[1], a[1])),
            (jnp.where(sw, a[0], b[0]), jnp.where(sw, a[1], b[1])))


def _step4(nodes: BVHNodes, ray: _Ray, tmin, st: _Trav, any_hit: bool) -> _Trav:
    """``_step`` on the 4-wide layout (``_device_bvh4``): a node's step tests its four
    children's boxes, goes to the nearest one hit and pushes the others hit, farthest first;
    a triangle's step tests the triangle. One row gather per step either way."""
    node, sp, stack, t_best = st.node, st.sp, st.stack, st.t
    act = node >= 0
    r = nodes.rows[jnp.maximum(node, 0)]
    is_tri = act & (node >= nodes.n_inner)
    inner = act & (node < nodes.n_inner)

    corners = (tuple(r[j] for j in range(0, 3)), tuple(r[j] for j in range(3, 6)),
               tuple(r[j] for j in range(6, 9)))
    h, th, hb1, hb2 = _watertight(ray, corners, tmin, t_best)
    better = h & is_tri
    t_new = jnp.where(better, th, t_best)
    prim = jnp.where(better, node - nodes.n_inner, st.prim)
    b1 = jnp.where(better, hb1, st.b1)
    b2 = jnp.where(better, hb2, st.b2)

    ent = []
    for k in range(4):
        lk = lax.bitcast_convert_type(r[24 + k], jnp.int32)
        tn, hk = _slab((r[k], r[4 + k], r[8 + k]), (r[12 + k], r[16 + k], r[20 + k]), ray, tmin, t_best)
        hk = hk & inner & (lk >= 0)
        ent.append((jnp.where(hk, tn, jnp.inf), lk, hk))
    nhit = sum(e[2].astype(jnp.int32) for e in ent)
    e = [(k, lk) for k, lk, _ in ent]
    for i, j in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):  # sorting network: nearest first
        e[i], e[j] = _cas(e[i], e[j])
    c = [x[1] for x in e]  # hits first (finite keys), nearest first
    go = nhit > 0
    # push the hits after the nearest, farthest deepest: stack[sp + i] = c[nhit - 1 - i]
    push = jnp.stack([jnp.where(nhit == 4, c[3], jnp.where(nhit == 3, c[2], c[1])),
                      jnp.where(nhit == 4, c[2], c[1]), c[1]])
    top = stack[jnp.maximum(sp - 1, 0)]
    stack = lax.dynamic_update_slice(stack, push, (sp,))  # entries from sp up are dead
    new_node = jnp.where(go, c[0], jnp.where(sp > 0, top, -1))
    if any_hit:
        new_node = jnp.where(better, -1, new_node)
    new_node = jnp.where(act, new_node, -1)
    sp = jnp.where(go, sp + nhit - 1, jnp.where(act, jnp.maximum(sp - 1, 0), sp))
    return _Trav(new_node, sp, stack, t_new, prim, b1, b2)


def _finish(st: _Trav):
    return jnp.where(st.prim >= 0, st.t, jnp.inf), st.prim, st.b1, st.b2


def _nearest_one(nodes, tris, o, d, tmax, tmin, any_hit=False):
    ray, tmin, st = _start(nodes, o, d, tmax, tmin)
    st = lax.while_loop(lambda s: s.node >= 0, lambda s: _step(nodes, tris, ray, tmin, s, any_hit), st)
    return _finish(st)


_MIN_POOL = 32  # the last compaction stage's lane count
_COMPACT_FROM = 8192  # smaller batches run the plain vmapped loop (one loop body to compile)
_MAX_STAGES = 4  # at most this many shrinks: each stage is one more loop body to compile
_SHRINK = 4  # each stage's pool is this many times smaller than the last
_TAIL_UNROLL = 1  # traversal steps per loop iteration in stages of at most _UNROLL_LANES lanes
_UNROLL_LANES = 65536


def _nearest_batched(nodes, tris, o, d, tmax, tmin, any_hit=False):
    """Nearest hits of a batch of rays (o, d (P, 3); tmax, tmin (P,)): the rays of
    ``_nearest_one`` stepped together, with the lanes still traversing compacted into a
    pool ``_SHRINK`` times smaller whenever they fit (P, P/4, ... down to _MIN_POOL lanes,
    at most ``_MAX_STAGES`` times), so the long tail of a few rays that visit many nodes
    (grazing rays) is stepped on a small pool rather than on all P lanes.  Every ray goes
    through the very same steps as alone.  (Halving at every stage was ~15-20% faster on
    the CPU but compiled twice as many loop bodies: 16-21 s against 12 s per mesh scene.)"""
    P = o.shape[0]
    ray, tmin, st = jax.vmap(lambda o_, d_, x_, m_: _start(nodes, o_, d_, x_, m_))(o, d, tmax, tmin)
    step = jax.vmap(lambda r, m, s: _step(nodes, tris, r, m, s, any_hit))
    lane = jnp.arange(P, dtype=jnp.int32)
    out = _finish(st)

    def masked_step(c, k=1):  # a done lane's step leaves it unchanged (see _step)
        r, m, s, ln = c
        for _ in range(k):
            s = step(r, m, s)
        return r, m, s, ln

    carry = (ray, tmin, st, lane)
    size = P
    stages = 0
    while True:  # static stages: pool sizes are Python ints
        stages += 1
        # Stage sizes in whole blocks of _MIN_POOL lanes (as the pool: render.LANE_BLOCK), so that
        # no ray is stepped by a loop's scalar remainder, whose rounding may differ on a CPU.
        last = size <= _MIN_POOL or stages > _MAX_STAGES
        nxt = 0 if last else round_up(size // _SHRINK, _MIN_POOL)
        k = _TAIL_UNROLL if size <= _UNROLL_LANES else 1
        carry = lax.while_loop(lambda c, n=nxt: jnp.sum(c[2].node >= 0) > n,
                               partial(masked_step, k=k), carry)
        ln = carry[3]
        out = tuple(x.at[ln].set(y, mode="drop") for x, y in zip(out, _finish(carry[2]), strict=True))
        if nxt == 0:
            break
        act = carry[2].node >= 0
        (idx,) = jnp.nonzero(act, size=nxt, fill_value=0)
        carry = jax.tree.map(lambda x, i=idx: x[i], carry)
        valid = jnp.arange(nxt) < jnp.sum(act)  # padding lanes: done, results dropped
        r, m, s, ln = carry
        carry = (r, m, s._replace(node=jnp.where(valid, s.node, -1)), jnp.where(valid, ln, P))
        size = nxt
    return out


_SORT_NODES = 1 << 62  # BVHs of at least this many nodes trace rays sorted by (octant, Morton code)


def _spread3(x):
    """The low 10 bits of uint32 ``x`` spread to every third bit (Morton code)."""
    x = x & 0x3FF
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    return (x | (x << 2)) & 0x09249249


def ray_order(lo, hi, o, d):
    """A permutation of the rays (o, d (P, 3)) that puts rays of one direction octant and
    nearby origins (9-bit Morton code in the box [lo, hi]) next to each other, so that
    neighbouring lanes visit the same nodes: coherent gathers on a GPU."""
    u = jnp.clip((o - lo[None]) / jnp.maximum(hi - lo, 1e-30)[None], 0.0, 1.0)
    q = jnp.minimum((u * 512.0).astype(jnp.uint32), 511)
    code = _spread3(q[:, 0]) | (_spread3(q[:, 1]) << 1) | (_spread3(q[:, 2]) << 2)
    octant = ((d[:, 0] < 0).astype(jnp.uint32) | ((d[:, 1] < 0).astype(jnp.uint32) << 1)
              | ((d[:, 2] < 0).astype(jnp.uint32) << 2))
    return jnp.argsort(code | (octant << 27))


def _sorted_nearest(nodes, tris, o, d, tmax, tmin, any_hit):
    """``_nearest_batched`` on the rays in ``ray_order``, results returned in input order."""
    rb = nodes.root_box
    perm = ray_order(rb[:3], rb[3:], o, d)
    out = _nearest_batched(nodes, tris, o[perm], d[perm], tmax[perm], tmin[perm], any_hit)
    inv = jnp.zeros_like(perm).at[perm].set(jnp.arange(perm.shape[0], dtype=perm.dtype))
    return tuple(x[inv] for x in out)


def _make_nearest(any_hit: bool):
    """The traversal entry point for one (static) ``any_hit``: a ``custom_vmap`` (lane
    compaction) inside a ``custom_jvp`` (the hit triangle replayed)."""

    @jax.custom_batching.custom_vmap
    def nearest(nodes, tris, o, d, tmax, tmin):
        return _nearest_one(nodes, tris, o, d, tmax, tmin, any_hit)

    @nearest.def_vmap
    def nearest_vmap(axis_size, in_batched, nodes, tris, o, d, tmax, tmin):
        nb, tb, ob, db, xb, mb = in_batched
        # A batch of BVHs, or a small batch (compaction would only add compile time): plain vmap.
        if any(jax.tree.leaves(nb)) or any(jax.tree.leaves(tb)) or axis_size < _COMPACT_FROM:
            axes = [jax.tree.map(lambda b: 0 if b else None, f) for f in in_batched]
            one = partial(_nearest_one, any_hit=any_hit)
            return jax.vmap(one, in_axes=tuple(axes))(nodes, tris, o, d, tmax, tmin), (True,) * 4

        def full(x, b):
            return x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)

        args = (full(o, ob), full(d, db), full(tmax, xb), full(tmin, mb))
        if nodes.rows.shape[0] >= _SORT_NODES:  # static: the BVH's size is part of the program
            return _sorted_nearest(nodes, tris, *args, any_hit=any_hit), (True,) * 4
        return _nearest_batched(nodes, tris, *args, any_hit), (True,) * 4

    @jax.custom_jvp
    def nearest_diff(nodes, tris, o, d, tmax, tmin):
        return nearest(nodes, tris, o, d, tmax, tmin)

    @nearest_diff.defjvp
    def nearest_jvp(primals, tangents):
        """Derivatives of the hit (t, b1, b2) from the one triangle that was hit: the
        watertight test replayed on it, differentiated (the traversal itself is piecewise
        constant).  The traversal loop is never differentiated, so this also serves reverse
        mode, and ``custom_vmap`` never sees a JVP tracer."""
        nodes, tris, o, d, tmax, tmin = primals
        out = nearest(nodes, tris, o, d, tmax, tmin)
        return out, hit_tangents(primals, tangents, out[1])

    return nearest_diff


def hit_tangents(primals, tangents, prim):
    """The tangents of a mesh query's (t, prim, b1, b2) for the arguments ``(nodes, tris, o, d,
    tmax, tmin)`` and their tangents: the watertight test of the hit triangle ``prim`` replayed
    and differentiated (zero on a miss; ``prim``'s tangent is float0). Any traversal of the
    same triangles (the XLA BVH's, the Pallas kernel's) shares this rule."""
    _, tris, o, d, _, tmin = primals
    i = jnp.maximum(prim, 0)

    def replay(tris, o, d, tmin):
        corners = tuple(tuple(c[i] for c in corner) for corner in _components(tris))
        _, th, hb1, hb2 = _watertight(_prepare_ray(o, d), corners, tmin, jnp.float32(jnp.inf))
        return th, hb1, hb2

    tan = (tangents[1], tangents[2], tangents[3], tangents[5])
    _, (dt, db1, db2) = jax.jvp(replay, (tris, o, d, tmin), tan)
    hit = prim >= 0
    zero = jnp.zeros_like(dt)
    return (jnp.where(hit, dt, zero), np.zeros(prim.shape, jax.dtypes.float0),
            jnp.where(hit, db1, zero), jnp.where(hit, db2, zero))


_NEAREST = {flag: _make_nearest(flag) for flag in (False, True)}


def intersect_triangles_bvh(nodes: BVHNodes, tris: Triangles, o, d, tmax=jnp.inf, tmin=0.0,
                            any_hit: bool = False):
    """Nearest hit of ONE ray ``o + t d`` (o, d: (3,)) with t in (tmin, tmax).

    ``any_hit`` (static): return the first hit found in (tmin, tmax) instead of the nearest,
    ending the traversal there (occlusion queries: shadow rays).

    Returns ``(t, prim, b1, b2)``: float32 t (inf on a miss), int32 ``prim`` = index into
    the REORDERED triangles ``tris`` (-1 on a miss; map with ``prim_order``), float32
    barycentrics of v1 and v2 (hit point = (1-b1-b2) v0 + b1 v1 + b2 v2).

    Under ``jax.vmap`` over rays (not over BVHs) the batch is traversed by
    ``_nearest_batched`` (lane compaction), with the same results per ray.
    """
    f32 = jnp.float32
    return _NEAREST[bool(any_hit)](nodes, tris, jnp.asarray(o, f32), jnp.asarray(d, f32),
                                   jnp.asarray(tmax, f32), jnp.asarray(tmin, f32))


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
