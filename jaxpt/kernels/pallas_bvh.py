"""The mesh's ray queries (nearest and any hit) as one fused Pallas kernel for the GPU: a
stackless walk of a threaded BVH, a block of rays per program, in one launch per batch.

Layout (:func:`threaded_layout`, numpy, at scene build time, from the binary BVH of
``jaxpt.bvh_build`` with one triangle per leaf): the same N = 2F - 1 nodes in pbrt-v4's
depth-first order, as two flat arrays of 16 words per node (one 64-byte row each, so a lane's
reads of one step fall in one cache line of each array):

* ``f`` (16 N,) float32: an interior node's own box ``lo, hi`` in words 0-5; a leaf's
  triangle ``v0, v1, v2`` in words 0-8 (the triangle's test stands in for the leaf's box).
* ``i`` (16 N,) int32: for each ray octant ``o`` (bit k: ``d[k] < 0``) a pair of words,
  ``2 o``: the node to go to when the ray hits an interior node's box, its child nearer along
  the node's split axis for that octant (a threaded BVH ordered per octant, pbrt-v4's
  near-child-first rule), or, for a leaf, ``-1 - j`` (reordered triangle j); ``2 o + 1``: the
  *skip link*, the node after this node's subtree in that octant's order (-1 at the end). The
  two words a step reads are adjacent: one 32-byte sector.

Traversal of one ray (no stack): start at the root; at an interior node test its box against
(tmin, t_best): on a hit go to the near child (word ``2 oct``), else follow the skip link; at a
leaf run the watertight test (``bvh._watertight``, the XLA traversal's own function, so t and
barycentrics are those numbers; on the GPU up to the compilers' contraction of a*b+c into FMAs)
and follow the skip link; any hit stops at the first hit. The box test is ``bvh._slab`` with
``t_best`` clipping, so nearest-hit traversal prunes by the hit found so far; the order is fixed
per octant (near child first along each node's split axis, not sorted by entry distance per
ray), which is what lets fixed links replace the stack. A ray that cannot hit anything (empty
interval, non-finite or zero direction) starts done, as in ``bvh._start``. Cost: a step tests
one box (or one triangle), where a step of the XLA traversal tests both children's boxes, so
rays take more, cheaper steps: on the rays of ``benchmarks/bench_pallas_bvh.py`` (nearest hit,
icospheres of 80 / 5 120 / 81 920 triangles) 30 / 43 / 53 steps a ray on average against 18 /
25 / 30 for the binary XLA traversal and 11 / 15 / 17 for its 4-wide one (CPU count).

Kernel (``pl.pallas_call``, grid over blocks of ``BLOCK`` rays, ``num_warps = BLOCK / 32``):
each program loads its block's ray components as vectors, runs one ``lax.while_loop`` until
every lane is done (``max(node) >= 0``), each lane with its own node index, and every step
gathers the node's words from the two 1-D arrays by a per-lane index vector (``ref[idx]``).
The scene's arrays are inputs, so one compiled program serves every frame and parameter value
of a scene of that size. Constructs relied on (all registered in Pallas's Triton lowering,
``jax/_src/pallas/triton/lowering.py``, and checked by ``tests/test_pallas_bvh.py`` through a
lowering for CUDA on the CPU): ``while_p`` with vector carries, ``reduce_max_p`` in its
condition, ``get_p`` with an int32 index vector (gather), ``ref[...]`` loads and stores of
whole blocks, elementwise float/int math, comparisons, ``select_n``, ``convert_element_type``.
No dynamic indexing of values, no stack, no scratch memory.

Entry point :func:`intersect_triangles_pallas` is ``bvh.intersect_triangles_bvh`` (ONE ray, the
same outputs, vmap it over rays; a ``custom_vmap`` hands the whole batch to the kernel, a
``custom_jvp`` differentiates the hit triangle's replayed test). ``prim`` indexes the BVH's
reordered triangles, as the XLA BVH's does. Any hit returns the first hit found (its t, prim
and barycentrics), like the XLA BVH's any hit.

Selection (:func:`use_pallas`): ``build.mesh_accelerator`` builds :class:`PallasNodes` instead of
the XLA BVH's nodes when ``MODE`` is "auto" (the default; env ``JAXPT_PALLAS_BVH``) and the
default backend is a CUDA GPU where the Pallas Triton backend imports and a probe kernel
compiles and agrees with the XLA traversal; "on" requires it, "off" keeps the XLA BVH (the
reference and the fallback). On the CPU, Pallas runs only in its interpreter (tests).

Importing this module imports no Pallas; the kernel is built on first use.
"""

from __future__ import annotations

import os
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .. import options
from ..scene import pytree_dataclass, static_field

MODE = os.environ.get("JAXPT_PALLAS_BVH", "auto").strip().lower()  # "auto", "on"/"1" or "off"/"0"
BLOCK = 64  # rays per program (a power of two, at least 32): num_warps = BLOCK // 32
INTERPRET: bool | None = None  # None: Pallas's interpreter exactly where the platform is the CPU
ROW = 16  # words per node in each array


@pytree_dataclass
class PallasNodes:
    """The threaded BVH of :func:`threaded_layout` on the device (see the module docstring).

    f (16 N,) float32 boxes / triangles; i (16 N,) int32 near children / skip links, per octant;
    block: static rays per program."""

    f: jax.Array
    i: jax.Array
    block: int = static_field(default=BLOCK)


# ----------------------------------------------------------------------------- layout

def _node_levels(inner, off):
    """The binary depth-first BVH's interior nodes level by level (lists of index arrays)."""
    levels = []
    frontier = np.array([0], np.int64)
    while frontier.size:
        fi = frontier[inner[frontier]]
        if fi.size:
            levels.append(fi)
        frontier = np.concatenate([fi + 1, off[fi]])
    return levels


def threaded_layout(bvh, tv, prim_ids=None) -> tuple[np.ndarray, np.ndarray]:
    """(f, i) flat arrays of the threaded layout from a host ``bvh_build.BVH`` with one
    triangle per leaf and its REORDERED (F, 3, 3) float32 triangles ``tv``. A hit on
    reordered triangle j reports ``prim_ids[j]`` (default: j)."""
    if bvh.max_leaf_size > 1:
        raise ValueError(f"BVH leaves hold up to {bvh.max_leaf_size} triangles; the kernel handles 1")
    bmin, bmax, off, cnt = bvh.node_arrays()
    n = len(off)
    inner = cnt == 0
    f = np.zeros((n, ROW), np.float32)
    i = np.full((n, ROW), -1, np.int32)
    leaf = np.flatnonzero(~inner)
    f[leaf, :9] = np.asarray(tv, np.float32)[off[leaf]].reshape(-1, 9)
    ids = off[leaf] if prim_ids is None else np.asarray(prim_ids, np.int64)[off[leaf]]
    i[leaf, 0::2] = (-1 - ids)[:, None]
    nin = np.flatnonzero(inner)
    f[nin, 0:3] = bmin[nin]
    f[nin, 3:6] = bmax[nin]
    levels = _node_levels(inner, off)
    # split axis of each interior node: that of the largest centroid separation of its children
    c0, c1 = nin + 1, off[nin]
    sep = (bmin[c1] + bmax[c1]) - (bmin[c0] + bmax[c0])  # 2 * (centroid(c1) - centroid(c0))
    axis_of = np.zeros(n, np.int64)
    axis_of[nin] = np.argmax(np.abs(sep), axis=1)
    c1_low = np.zeros(n, bool)
    c1_low[nin] = sep[np.arange(len(nin)), axis_of[nin]] < 0
    for o in range(8):
        skip = np.full(n, -1, np.int64)
        for p in levels:  # parents before children: skip[p] is known
            neg = (o >> axis_of[p]) & 1
            first_c1 = c1_low[p] ^ (neg == 1)  # +direction: the low child first
            a, b = p + 1, off[p]
            first = np.where(first_c1, b, a)
            second = np.where(first_c1, a, b)
            i[p, 2 * o] = first
            skip[first] = second
            skip[second] = skip[p]
        i[:, 2 * o + 1] = skip
    return f.reshape(-1), i.reshape(-1)


def device_nodes(bvh, tri_vertices, block: int | None = None):
    """(PallasNodes, bvh.Triangles) on the device from a host BVH and the ORIGINAL (F, 3, 3)
    triangles (reordered here with ``bvh.prim_order``), as ``bvh.device_bvh``."""
    from .bvh import triangles_from_array

    tv = np.asarray(tri_vertices, np.float32)[np.asarray(bvh.prim_order)]
    f, i = threaded_layout(bvh, tv)
    nodes = PallasNodes(f=jnp.asarray(f), i=jnp.asarray(i), block=_check_block(block))
    return nodes, triangles_from_array(tv)


def for_triangles(tris, block: int | None = None) -> PallasNodes:
    """The PallasNodes of ``bvh.Triangles`` in the order they have (a new BVH over them; a hit
    reports the index into ``tris``)."""
    from ..io.bvh_build import build_bvh

    tv = np.stack([np.asarray(tris.v0, np.float32), np.asarray(tris.v1, np.float32),
                   np.asarray(tris.v2, np.float32)], axis=1)
    bvh = build_bvh(tv)
    order = np.asarray(bvh.prim_order)
    f, i = threaded_layout(bvh, tv[order], prim_ids=order)
    return PallasNodes(f=jnp.asarray(f), i=jnp.asarray(i), block=_check_block(block))


def with_pallas(scene, block: int | None = None):
    """``scene`` with its mesh traced by the Pallas kernel, triangles in the order they have
    (so every index and table of the scene stays valid: images match the XLA BVH's scene bit
    for bit where every hit is the same)."""
    import dataclasses

    m = scene.meshes
    if m is None or isinstance(m.nodes, PallasNodes):
        return scene
    return dataclasses.replace(scene, meshes=dataclasses.replace(m, nodes=for_triangles(m.tris, block)))


def _check_block(block):
    block = int(block or BLOCK)
    if block < 32 or block & (block - 1):
        raise ValueError(f"block must be a power of two >= 32, got {block}")
    return block


# ----------------------------------------------------------------------------- kernel

def _ray_of(o, d):
    """``bvh._prepare_ray`` of a block of rays given as component tuples (o, d: 3 vectors)."""
    from .bvh import _pick3, _Ray

    dx, dy, dz = d
    ax, ay, az = jnp.abs(dx), jnp.abs(dy), jnp.abs(dz)
    kz = jnp.where(ax >= ay, jnp.where(ax >= az, 0, 2), jnp.where(ay >= az, 1, 2)).astype(jnp.int32)
    kx = jnp.where(kz == 2, 0, kz + 1)
    ky = jnp.where(kx == 2, 0, kx + 1)
    d_z = _pick3(dx, dy, dz, kz)
    neg = d_z < 0
    kx, ky = jnp.where(neg, ky, kx), jnp.where(neg, kx, ky)
    sx = _pick3(dx, dy, dz, kx) / d_z
    sy = _pick3(dx, dy, dz, ky) / d_z
    sz = 1.0 / d_z
    inv_d = (1.0 / dx, 1.0 / dy, 1.0 / dz)
    return _Ray(o, d, inv_d, kx, ky, kz, sx, sy, sz)


def _kernel(ox_r, oy_r, oz_r, dx_r, dy_r, dz_r, tmin_r, tmax_r, f_r, i_r, t_r, p_r, b1_r, b2_r, *,
            any_hit: bool):
    from .bvh import _slab, _watertight

    o = (ox_r[...], oy_r[...], oz_r[...])
    d = (dx_r[...], dy_r[...], dz_r[...])
    tmin, tmax = tmin_r[...], tmax_r[...]
    ray = _ray_of(o, d)
    inf = jnp.float32(jnp.inf)
    finite = (jnp.abs(o[0]) < inf) & (jnp.abs(o[1]) < inf) & (jnp.abs(o[2]) < inf)
    finite = finite & (jnp.abs(d[0]) < inf) & (jnp.abs(d[1]) < inf) & (jnp.abs(d[2]) < inf)
    live = finite & ((d[0] != 0) | (d[1] != 0) | (d[2] != 0)) & (tmax > tmin)
    octant = ((d[0] < 0).astype(jnp.int32) + 2 * (d[1] < 0).astype(jnp.int32)
              + 4 * (d[2] < 0).astype(jnp.int32))
    node = jnp.where(live, 0, -1).astype(jnp.int32)
    prim = jnp.full(node.shape, -1, jnp.int32)
    zero = jnp.zeros(node.shape, jnp.float32)

    def body(c):
        node, t, prim, b1, b2 = c
        act = node >= 0
        base = jnp.maximum(node, 0) * ROW
        g = [f_r[base + j] for j in range(9)]  # gathers of one 64-byte row per lane
        near = i_r[base + 2 * octant]
        skip = i_r[base + 2 * octant + 1]
        leaf = near < 0
        h, th, hb1, hb2 = _watertight(ray, (tuple(g[0:3]), tuple(g[3:6]), tuple(g[6:9])), tmin, t)
        better = act & leaf & h
        _, box = _slab(g[0:3], g[3:6], ray, tmin, t)
        nxt = jnp.where(~leaf & box, near, skip)
        if any_hit:
            nxt = jnp.where(better, -1, nxt)
        return (jnp.where(act, nxt, -1), jnp.where(better, th, t), jnp.where(better, -1 - near, prim),
                jnp.where(better, hb1, b1), jnp.where(better, hb2, b2))

    node, t, prim, b1, b2 = jax.lax.while_loop(lambda c: jnp.max(c[0]) >= 0, body,
                                               (node, tmax, prim, zero, zero))
    hit = prim >= 0
    t_r[...] = jnp.where(hit, t, inf)
    p_r[...] = prim
    b1_r[...] = b1
    b2_r[...] = b2


def _interpret() -> bool:
    if INTERPRET is not None:
        return bool(INTERPRET)
    return jax.devices()[0].platform == "cpu"


def _compiler_params(block: int):
    try:
        from jax.experimental.pallas import triton as pltriton

        return pltriton.CompilerParams(num_warps=max(1, block // 32), num_stages=1)
    except (ImportError, AttributeError, TypeError):
        return None


def query(nodes: PallasNodes, o, d, tmax, tmin, any_hit: bool = False, interpret: bool | None = None):
    """(t, prim, b1, b2) of a batch of rays (o, d (P, 3); tmax, tmin (P,)) by the kernel."""
    from jax.experimental import pallas as pl

    block = nodes.block
    P = o.shape[0]
    padded = max(block, -(-P // block) * block)
    interpret = _interpret() if interpret is None else interpret

    def col(x, fill):
        return jnp.pad(x.astype(jnp.float32), (0, padded - P), constant_values=fill)

    o = o.astype(jnp.float32)
    d = d.astype(jnp.float32)
    # padding lanes: tmax 0 = tmin, an empty interval: they start done
    args = ([col(o[:, k], 0.0) for k in range(3)] + [col(d[:, k], 1.0) for k in range(3)]
            + [col(tmin, 0.0), col(tmax, 0.0)])
    spec = pl.BlockSpec(block_shape=(block,), index_map=lambda g: (g,))
    n = nodes.f.shape[0]
    whole = pl.BlockSpec(block_shape=(n,), index_map=lambda g: (0,))
    kw = {}
    if not interpret:
        cp = _compiler_params(block)
        if cp is not None:
            kw["compiler_params"] = cp
    f32, i32 = jnp.float32, jnp.int32
    t, prim, b1, b2 = pl.pallas_call(
        partial(_kernel, any_hit=bool(any_hit)), grid=(padded // block,),
        in_specs=[spec] * 8 + [whole, whole], out_specs=[spec] * 4,
        out_shape=[jax.ShapeDtypeStruct((padded,), f32), jax.ShapeDtypeStruct((padded,), i32),
                   jax.ShapeDtypeStruct((padded,), f32), jax.ShapeDtypeStruct((padded,), f32)],
        interpret=interpret, name="jaxpt_bvh_any_hit" if any_hit else "jaxpt_bvh_nearest", **kw,
    )(*args, nodes.f, nodes.i)
    return t[:P], prim[:P], b1[:P], b2[:P]


# ----------------------------------------------------------------------------- entry point

def _flat_query(nodes, o, d, tmax, tmin, any_hit):
    """:func:`query` of rays with any leading batch shape (o, d (..., 3); tmax, tmin (...))."""
    lead = o.shape[:-1]
    n = int(np.prod(lead)) if lead else 1
    out = query(nodes, o.reshape(n, 3), d.reshape(n, 3), tmax.reshape(n), tmin.reshape(n), any_hit)
    return tuple(x.reshape(lead) for x in out)


def _make_nearest(any_hit: bool):
    @jax.custom_batching.custom_vmap
    def raw(nodes, o, d, tmax, tmin):
        return _flat_query(nodes, o, d, tmax, tmin, any_hit)

    @raw.def_vmap
    def raw_vmap(axis_size, in_batched, nodes, o, d, tmax, tmin):
        nb, ob, db, xb, mb = in_batched
        if any(jax.tree.leaves(nb)):
            raise NotImplementedError("a batch of Pallas BVHs: vmap over rays only")

        def full(x, b):
            return x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)

        out = raw(nodes, full(o, ob), full(d, db), full(tmax, xb), full(tmin, mb))
        return out, (True,) * 4

    @jax.custom_jvp
    def nearest(nodes, tris, o, d, tmax, tmin):
        return raw(nodes, o, d, tmax, tmin)

    @nearest.defjvp
    def nearest_jvp(primals, tangents):
        """As ``bvh``'s: the hit triangle's watertight test replayed and differentiated."""
        from .bvh import hit_tangents

        nodes, tris, o, d, tmax, tmin = primals
        out = nearest(nodes, tris, o, d, tmax, tmin)
        return out, hit_tangents(primals, tangents, out[1])

    return nearest


_NEAREST = {flag: _make_nearest(flag) for flag in (False, True)}


def intersect_triangles_pallas(nodes: PallasNodes, tris, o, d, tmax=jnp.inf, tmin=0.0, any_hit: bool = False):
    """``bvh.intersect_triangles_bvh`` (ONE ray, the same outputs; vmap it over rays) answered
    by the Pallas kernel. ``any_hit``: the first hit found in (tmin, tmax)."""
    f32 = jnp.float32
    return _NEAREST[bool(any_hit)](nodes, tris, jnp.asarray(o, f32), jnp.asarray(d, f32),
                                   jnp.asarray(tmax, f32), jnp.asarray(tmin, f32))


# ----------------------------------------------------------------------------- selection

_PROBE: list = []  # [(ok, message)] once probed


def available() -> bool:
    """Whether the kernel can run compiled here: a CUDA GPU is the default backend, Pallas's
    Triton backend imports, and a probe on a small mesh compiles and agrees with the XLA BVH."""
    if not _PROBE:
        _PROBE.append(_probe())
    return _PROBE[0][0]


def _probe() -> tuple[bool, str]:
    if jax.default_backend() not in ("gpu", "cuda"):
        return False, f"backend {jax.default_backend()}"
    try:
        from jax.experimental import pallas  # noqa: F401
        from jax.experimental.pallas import triton  # noqa: F401
    except Exception as e:  # noqa: BLE001
        return False, f"Pallas Triton does not import: {e}"
    try:
        err = self_check(n_rays=128, subdivisions=1, reference="brute")
    except Exception as e:  # noqa: BLE001
        return False, f"{type(e).__name__}: {e}"
    return (err == 0), ("ok" if err == 0 else f"{err} mismatches against the XLA BVH")


def self_check(n_rays: int = 256, subdivisions: int = 2, interpret: bool | None = None,
               reference: str = "xla") -> int:
    """Traces ``n_rays`` random rays at an icosphere with the kernel and a reference, the XLA
    BVH (``reference="xla"``) or every triangle (``"brute"``, quicker to compile); returns the
    number of rays whose hit differs (hit or miss, or the triangle where t differs beyond 1e-4
    relative). Raises on a failure to compile or run."""
    from .bvh import device_bvh, intersect_triangles_brute, intersect_triangles_bvh
    from ..io.bvh_build import build_bvh
    from ..io.obj import icosphere

    tv = np.asarray(icosphere(subdivisions).triangles, np.float32)
    bvh = build_bvh(tv)
    pn, tris = device_nodes(bvh, tv)
    rng = np.random.default_rng(0)
    o = jnp.asarray(rng.normal(size=(n_rays, 3)) * 0.5, jnp.float32)
    d = jnp.asarray(rng.normal(size=(n_rays, 3)), jnp.float32)
    tmax = jnp.full((n_rays,), jnp.inf, jnp.float32)
    tmin = jnp.zeros((n_rays,), jnp.float32)
    a = jax.block_until_ready(jax.jit(lambda *r: query(pn, *r, interpret=interpret))(o, d, tmax, tmin))
    if reference == "brute":
        b = jax.jit(jax.vmap(lambda o_, d_, x_, m_: intersect_triangles_brute(tris, o_, d_, x_, m_)))(
            o, d, tmax, tmin)
    else:
        bn, _ = device_bvh(bvh, tv, width=2)
        b = jax.jit(jax.vmap(lambda *r: intersect_triangles_bvh(bn, tris, *r)))(o, d, tmax, tmin)
    ta, pa = np.asarray(a[0]), np.asarray(a[1])
    tb, pb = np.asarray(b[0]), np.asarray(b[1])
    far = ~np.isclose(ta, tb, rtol=1e-4)
    bad = ((pa != pb) & far) | (far & np.isfinite(tb)) | (np.isfinite(ta) != np.isfinite(tb))
    return int(bad.sum())


def use_pallas() -> bool:
    """Whether ``build_scene`` builds the Pallas kernel's BVH for meshes (see ``MODE``)."""
    mode = options.switch("JAXPT_PALLAS_BVH", MODE)
    if mode == "off":
        return False
    ok = available()
    if mode == "on":
        if not ok:
            raise RuntimeError("the Pallas BVH kernel was asked for (jaxpt.kernels.pallas_bvh.MODE / "
                               f"JAXPT_PALLAS_BVH) but cannot be used: {_PROBE[0][1]}")
        return True
    if not ok and jax.default_backend() in ("gpu", "cuda") and len(_PROBE) == 1:
        _PROBE.append("warned")
        warnings.warn(f"the Pallas BVH kernel is not used (XLA BVH instead): {_PROBE[0][1]}", stacklevel=2)
    return ok
