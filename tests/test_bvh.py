"""BVH build + traversal against brute force, watertightness, and OBJ loading."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpt.kernels.bvh import (
    MAX_LEAF,
    Triangles,
    device_bvh,
    intersect_triangles_brute,
    intersect_triangles_bvh,
    triangles_from_array,
)
from jaxpt.io.bvh_build import build_bvh, check_bvh
from jaxpt.io.obj import MeshData, MeshError, box_mesh, icosphere, load_obj, write_obj

@pytest.fixture(params=[2, 4], ids=["bvh2", "bvh4"])
def width(request, monkeypatch):
    """The traversal tests run on both device layouts (2 and 4 children per node), and so do
    the replayed derivatives; the machinery around the step (compaction, any-hit) is shared,
    and ``test_traversal_knobs_keep_the_hits`` runs it on both."""
    from jaxpt.kernels import bvh as B

    monkeypatch.setattr(B, "WIDTH", request.param)
    return request.param


_bvh = jax.jit(jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0, None)))
_brute = jax.jit(jax.vmap(intersect_triangles_brute, in_axes=(None, 0, 0, None)))
_single = jax.jit(jax.vmap(intersect_triangles_brute, in_axes=(0, 0, 0, None)))


def _trace(tv, o, d, tmax=np.inf):
    tv = np.asarray(tv, np.float32)
    bvh = build_bvh(tv)
    check_bvh(bvh, tv)
    assert bvh.max_depth < 64 and bvh.max_leaf_size <= MAX_LEAF
    nodes, tris = device_bvh(bvh, tv)
    o = jnp.asarray(o, jnp.float32)
    d = jnp.asarray(d, jnp.float32)
    t, prim, b1, b2 = (np.asarray(x) for x in _bvh(nodes, tris, o, d, jnp.float32(tmax)))
    orig = np.where(prim >= 0, bvh.prim_order[np.maximum(prim, 0)], -1)
    return t, orig, b1, b2


def _t_bound(tri, o, d):
    """Rounding bound on the watertight test's float32 ``t`` (pbrt-v3, section 3.9.6: Woop et
    al.'s test with the errors of the shear, the edge functions and the division), evaluated
    in float64 for triangles ``tri`` (N, 3, 3) and rays ``o``, ``d`` (N, 3). Two programs that
    compute the same formula each land within it of the exact value, however their compiler
    contracts or orders the operations."""
    tri, o, d = (np.asarray(x, np.float32).astype(np.float64) for x in (tri, o, d))
    n = np.arange(len(d))
    kz = np.argmax(np.abs(d), axis=1)
    kx, ky = (kz + 1) % 3, (kz + 2) % 3
    dz = d[n, kz]
    sx, sy, sz = d[n, kx] / dz, d[n, ky] / dz, 1.0 / dz

    def shear(c):
        a = c - o
        return a[n, kx] - sx * a[n, kz], a[n, ky] - sy * a[n, kz], sz * a[n, kz]

    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = (shear(tri[:, i]) for i in range(3))

    def gamma(k):
        return k * 2.0**-24 / (1 - k * 2.0**-24)

    max_x, max_y, max_z = (np.max(np.abs(v), axis=0) for v in ((ax, bx, cx), (ay, by, cy), (az, bz, cz)))
    dx, dy, dz_err = gamma(5) * (max_x + max_z), gamma(5) * (max_y + max_z), gamma(3) * max_z
    de = 2 * (gamma(2) * max_x * max_y + dy * max_x + dx * max_y)
    e = np.array([bx * cy - by * cx, cx * ay - cy * ax, ax * by - ay * bx])
    max_e = np.max(np.abs(e), axis=0)
    return 3 * (gamma(3) * max_e * max_z + de * max_z + dz_err * max_e) / np.abs(e.sum(axis=0))


def _compare(tv, o, d, tmax=np.inf):
    """BVH nearest hit == brute-force nearest hit, up to exact ties; the distances agree within
    twice the rounding bound of the intersection formula (both evaluate it in float32)."""
    tv = np.asarray(tv, np.float32)
    t, prim, b1, b2 = _trace(tv, o, d, tmax)
    tb, pb, _, _ = (np.asarray(x) for x in _brute(triangles_from_array(tv), jnp.asarray(o, jnp.float32),
                                                  jnp.asarray(d, jnp.float32), jnp.float32(tmax)))
    assert np.array_equal(np.isfinite(t), np.isfinite(tb))
    assert np.array_equal(prim < 0, pb < 0)
    hit = pb >= 0
    bound = 2 * _t_bound(tv[pb[hit]], o[hit], d[hit])
    assert np.all(np.abs(t[hit] - tb[hit]) <= bound), np.max(np.abs(t[hit] - tb[hit]) / bound)
    diff = np.flatnonzero(hit & (prim != pb))
    if len(diff):  # ties: the BVH's triangle must be hit at the same distance
        one = tv[prim[diff]]
        ts, ps, _, _ = _single(Triangles(*(jnp.asarray(one[:, k, None, :]) for k in range(3))),
                               jnp.asarray(o[diff], jnp.float32), jnp.asarray(d[diff], jnp.float32),
                               jnp.float32(tmax))
        assert np.all(np.abs(np.asarray(ts) - tb[diff]) <= 2 * _t_bound(one, o[diff], d[diff]))
    assert np.all((b1[hit] >= -1e-5) & (b2[hit] >= -1e-5) & (b1[hit] + b2[hit] <= 1 + 1e-5))
    return t, prim, int(hit.sum()), len(diff)


def _rays_at(tv, n, rng, spread=0.5, origin_scale=3.0):
    """Rays from random origins aimed at random points on random triangles (plus noise)."""
    i = rng.integers(0, len(tv), n)
    w = rng.dirichlet([1, 1, 1], n)
    target = np.einsum("nk,nkj->nj", w, tv[i])
    o = rng.normal(size=(n, 3)) * origin_scale
    d = target - o + rng.normal(size=(n, 3)) * spread
    return o, d


def test_random_soup_matches_brute(width):
    rng = np.random.default_rng(0)
    tv = rng.random((600, 3)) [:, None, :] + rng.normal(size=(600, 3, 3)) * 0.08
    o, d = _rays_at(tv, 3000, rng, spread=0.1)
    _, _, nhit, _ = _compare(tv, o, d)
    assert nhit > 1500
    # finite tmax clips hits
    t, _, _, _ = _compare(tv, o, d, tmax=2.0)
    assert np.all(t[np.isfinite(t)] < 2.0)


def test_icosphere_matches_brute(width):
    rng = np.random.default_rng(1)
    tv = icosphere(4).triangles  # 5120 triangles
    o = rng.normal(size=(2000, 3)) * 0.4  # mostly inside
    d = rng.normal(size=(2000, 3))
    _compare(tv, o, d)
    o2, d2 = _rays_at(tv, 2000, rng, spread=0.3)
    _, _, nhit, _ = _compare(tv, o2, d2)
    assert nhit > 1000


def test_axis_parallel_rays(width):
    rng = np.random.default_rng(2)
    tv = box_mesh().triangles
    o = rng.uniform(-0.45, 0.45, (600, 3))
    d = np.zeros((600, 3))
    d[np.arange(600), rng.integers(0, 3, 600)] = rng.choice([-1.0, 1.0], 600)
    t, _, _, _ = _compare(tv, o, d)
    assert np.all(np.isfinite(t))
    # origins exactly on a slab plane, ray parallel to it
    o2 = np.array([[0.5, 0.0, 0.0], [0.0, -0.5, 0.2], [0.1, 0.2, 0.5]])
    d2 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    _compare(tv, o2, d2)


def test_degenerate_meshes_match_brute(width):
    rng = np.random.default_rng(3)
    # many overlapping coplanar triangles in z = 0.25
    n = 800
    base = rng.random((n, 1, 3)) * [4, 4, 0] + [0, 0, 0.25]
    cop = base + rng.normal(size=(n, 3, 3)) * [0.3, 0.3, 0.0]
    o = rng.random((2000, 3)) * [4, 4, 0] + [0, 0, 2.0]
    d = rng.normal(size=(2000, 3)) * [0.3, 0.3, 0] + [0, 0, -1]
    _, _, nhit, ties = _compare(cop, o, d)
    assert nhit > 1000
    # duplicated triangles (identical centroids: median split fallback)
    dup = np.concatenate([np.repeat(rng.random((1, 3, 3)), 300, axis=0), rng.random((100, 3, 3))])
    o2, d2 = _rays_at(dup, 1500, rng, spread=0.05)
    _compare(dup, o2, d2)
    # slivers 1e7 long and 1e-3 wide, parallel to x, stacked in y and z
    m = 400
    y = rng.random(m) * 10
    z = rng.random(m) * 10
    x0 = rng.uniform(-1e7, 0, m)
    sl = np.stack([
        np.stack([x0, y, z], 1),
        np.stack([x0 + 1e7, y, z], 1),
        np.stack([x0 + 1e7 * rng.random(m), y + 1e-3, z + rng.normal(size=m) * 1e-3], 1),
    ], 1)
    k = rng.integers(0, m, 2000)
    xs = rng.uniform(-1e7, 1e7, 2000)
    target = np.stack([xs, y[k] + 5e-4 * rng.random(2000), z[k]], 1)
    o3 = target + np.stack([rng.normal(size=2000), -20 + rng.normal(size=2000), rng.normal(size=2000) * 3], 1)
    _, _, nhit3, _ = _compare(sl, o3, target - o3)
    assert nhit3 > 100


def test_zero_area_triangles_removed_by_load(tmp_path):
    rng = np.random.default_rng(4)
    v = rng.random((60, 3))
    faces = np.array([rng.choice(60, 3, replace=False) for _ in range(100)])
    faces[:10, 2] = faces[:10, 1]  # repeated index
    v[0], v[1], v[59] = [0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5]  # exactly collinear
    faces[10] = [0, 1, 59]
    faces[11] = [0, 0, 0]
    lines = [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    p = tmp_path / "degen.obj"
    p.write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="degen.obj.*12"):
        mesh = load_obj(p)
    assert mesh.dropped_degenerate == 12 and len(mesh.faces) == 88
    tv = mesh.triangles
    o, d = _rays_at(tv, 1000, rng, spread=0.05)
    _compare(tv, o, d)


def _edge_and_vertex_targets(mesh: MeshData):
    f = mesh.faces
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    mids = 0.5 * (mesh.vertices[e[:, 0]] + mesh.vertices[e[:, 1]])
    rng = np.random.default_rng(5)
    s = rng.random((len(e), 1))
    along = mesh.vertices[e[:, 0]] + s * (mesh.vertices[e[:, 1]] - mesh.vertices[e[:, 0]])
    return np.concatenate([mids, along, mesh.vertices])


@pytest.mark.parametrize("name", ["icosphere", "box"])
def test_watertight_edges_and_vertices(name, width):
    mesh = icosphere(3) if name == "icosphere" else box_mesh()
    targets = _edge_and_vertex_targets(mesh)
    origins = [np.zeros(3), np.array([0.1, -0.2, 0.05]), np.array([0.31, 0.17, -0.23]),
               np.array([-0.05, 0.4, 0.4])]
    tv = mesh.triangles.astype(np.float32)
    tris = triangles_from_array(tv)
    for o in origins:
        oo = np.broadcast_to(o, targets.shape)
        d = targets - oo
        t, prim, _, _ = _trace(tv, oo, d)
        assert np.all(np.isfinite(t)) and np.all(prim >= 0), f"{np.sum(~np.isfinite(t))} misses from {o}"
        np.testing.assert_allclose(t, 1.0, atol=2e-4)
        tb = np.asarray(_brute(tris, jnp.asarray(oo, jnp.float32), jnp.asarray(d, jnp.float32), jnp.inf)[0])
        assert np.all(np.isfinite(tb))


def test_tmin_excludes_origin_surface(width):
    tv = box_mesh().triangles
    o = np.array([[0.0, 0.0, 0.5], [0.2, 0.1, -0.5]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    nodes, tris = device_bvh(build_bvh(tv), tv)
    f = jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0, None, None))
    t, prim, _, _ = f(nodes, tris, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.inf, 1e-4)
    np.testing.assert_allclose(np.asarray(t), 1.0, rtol=1e-6)
    t, prim, _, _ = f(nodes, tris, jnp.asarray(o, jnp.float32), jnp.asarray(-d, jnp.float32), jnp.inf, 1e-4)
    assert np.all(np.isinf(np.asarray(t))) and np.all(np.asarray(prim) == -1)


def test_build_invariants_and_depth_fallback():
    rng = np.random.default_rng(6)
    tv = rng.random((3000, 3, 3))
    b = build_bvh(tv, max_depth=14)
    check_bvh(b, tv)
    assert b.max_depth <= 13
    b1 = build_bvh(tv[:1])
    assert b1.n_nodes == 1 and b1.count[0] == 1 and b1.max_depth == 0
    with pytest.raises(ValueError):
        build_bvh(np.zeros((0, 3, 3)))
    with pytest.raises(ValueError):
        build_bvh(np.full((2, 3, 3), np.nan))


def test_single_triangle_and_two_triangle_meshes(width):
    """A root that is a leaf (one triangle) and a root with two leaves trace as brute force."""
    rng = np.random.default_rng(12)
    for n in (1, 2, 3):
        tv = rng.random((n, 3, 3)).astype(np.float32)
        o, d = _rays_at(tv, 500, rng, spread=0.05)
        _, _, nhit, _ = _compare(tv, o, d)
        assert nhit > 150


def test_bvh4_layout_references_every_triangle_once():
    """The 4-wide layout: every triangle row is some node's child exactly once, every node
    but the root is a child exactly once, and each child's box contains what it stands for."""
    from jaxpt.kernels import bvh as B

    tv = icosphere(3).triangles.astype(np.float32)
    b = build_bvh(tv)
    nodes, _ = B.device_bvh(b, tv, width=4)
    rows = np.asarray(nodes.rows)
    n4, F = nodes.n_inner, len(tv)
    assert rows.shape == (n4 + F, 32) and nodes.width == 4
    links = rows[:n4, 24:28].view(np.int32)
    ref = np.bincount(links[links >= 0], minlength=n4 + F)
    assert ref[0] == 0 and np.all(ref[1:] == 1)
    tri = b.reorder(tv)
    np.testing.assert_array_equal(rows[n4:, :9], tri.reshape(F, 9))
    for slot in range(4):
        lk = links[:, slot]
        lo = rows[:n4, [slot, 4 + slot, 8 + slot]]
        hi = rows[:n4, [12 + slot, 16 + slot, 20 + slot]]
        t = lk >= n4
        assert np.all(tri[lk[t] - n4].min(1) >= lo[t]) and np.all(tri[lk[t] - n4].max(1) <= hi[t])
        inner = (lk >= 0) & (lk < n4)
        child = rows[lk[inner]]
        for k in range(4):  # the child node's own children lie in this slot's box
            used = child[:, 24 + k].view(np.int32) >= 0
            assert np.all(child[used][:, [k, 4 + k, 8 + k]] >= lo[inner][used])
            assert np.all(child[used][:, [12 + k, 16 + k, 20 + k]] <= hi[inner][used])
    assert nodes.stack_size == 3 * ((b.max_depth + 2) // 2) + 3


# ---------------------------------------------------------------- OBJ loading


def test_obj_vertices_as_written_quads_and_normals(tmp_path):
    p = tmp_path / "quad.obj"
    p.write_text(
        "# a quad and an unused vertex\n"
        "o thing\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 9 9 9\n"
        "vt 0 0\nvn 0 0 2\nvn 0 1 0\n"
        "s off\nf 1/1/1 2/1/1 3/1/1 4/1/1\n"
        "f -5//2 -2//2 \\\n -3//2\n"
    )
    m = load_obj(p)
    np.testing.assert_array_equal(m.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [9, 9, 9]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 2]])
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    # vertex 0 is used with vn 1 and vn 2: per-corner normals only
    assert m.normals is None and m.corner_normals.shape == (3, 3, 3)
    np.testing.assert_allclose(m.corner_normals[0], [[0, 0, 1]] * 3)
    np.testing.assert_allclose(m.corner_normals[2], [[0, 1, 0]] * 3)
    assert m.dropped_degenerate == 0


def test_obj_consistent_vn_gives_vertex_normals_and_roundtrip(tmp_path):
    ico = icosphere(1)
    p = tmp_path / "ico.obj"
    write_obj(p, ico)
    m = load_obj(p)
    np.testing.assert_array_equal(m.vertices, ico.vertices)
    np.testing.assert_array_equal(m.faces, ico.faces)
    assert m.normals is not None and m.normals.shape == m.vertices.shape
    np.testing.assert_allclose(m.normals, ico.vertices / np.linalg.norm(ico.vertices, axis=1, keepdims=True))
    np.testing.assert_allclose(m.corner_normals, m.normals[m.faces])
    box = box_mesh()
    write_obj(tmp_path / "box.obj", box)
    b = load_obj(tmp_path / "box.obj")
    assert b.normals is None and b.corner_normals is None and len(b.faces) == 12


@pytest.mark.parametrize(
    "text, match",
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
        ("", "no faces"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", "out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//2 3//1\n", "out of range"),
        ("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        ("v 0 0 inf\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "non-finite"),
        ("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "no faces"),
        ("v 0 0 x\nf 1 1 1\n", "bad number"),
    ],
)
def test_obj_errors(tmp_path, text, match):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(MeshError, match=match) as ei:
            load_obj(p)
    assert isinstance(ei.value, ValueError)


def test_obj_missing_file(tmp_path):
    with pytest.raises(MeshError, match="cannot read"):
        load_obj(tmp_path / "nope.obj")
    with pytest.raises(MeshError, match="cannot read"):
        load_obj(tmp_path)  # a directory


def _sphere_rays(n, seed=0):
    rng = np.random.default_rng(seed)
    tv = icosphere(3, radius=1.0).triangles.astype(np.float32)
    o = rng.normal(size=(n, 3)) * 3
    d = -o + rng.normal(size=(n, 3))
    return tv, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)


# The compacted traversal of a ray batch with per-ray tmax, traced with ``_COMPACT_FROM = 2`` and
# the other knobs at their defaults: the two tests that run exactly that program (on the same
# 3000 rays) share one compile. Only call it under that setting: a jit's cache does not see the
# module's knobs.
_compacted = jax.jit(jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0, 0)))


def test_compacted_batch_equals_per_ray_loop(monkeypatch):
    """The vmap rule (lane compaction) gives bit-identical results to the plain per-ray
    loop, for batched and unbatched tmax, and falls back to a plain vmap over BVHs."""
    from jaxpt.kernels import bvh as B

    monkeypatch.setattr(B, "_COMPACT_FROM", 2)  # compact these 3000-ray batches too
    tv, o, d = _sphere_rays(3000)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    tmax = jnp.asarray(np.random.default_rng(1).uniform(1, 6, len(o)), jnp.float32)
    plain = jax.jit(jax.vmap(B._nearest_one, in_axes=(None, None, 0, 0, 0, None)))
    fast = _compacted
    ref = plain(nodes, tris, o, d, tmax, jnp.float32(0))
    for a, b in zip(ref, fast(nodes, tris, o, d, tmax), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    # nested vmap (rays x tmax values) and a vmap over two copies of the BVH
    nested = jax.jit(jax.vmap(jax.vmap(lambda a, b, x: intersect_triangles_bvh(nodes, tris, a, b, x)[1],
                                       in_axes=(0, 0, None)), in_axes=(None, None, 0)))
    prims = np.asarray(nested(o, d, jnp.asarray([2.0, np.inf], jnp.float32)))
    assert prims.shape == (2, len(o))
    assert np.array_equal(prims[1], np.asarray(fast(nodes, tris, o, d, jnp.full(len(o), np.inf))[1]))
    two = jax.tree.map(lambda x: jnp.stack([x, x]), (nodes, tris))
    over_bvh = jax.jit(jax.vmap(lambda n_, t_: intersect_triangles_bvh(n_, t_, o[0], d[0])[1]))
    assert np.all(np.asarray(over_bvh(*two)) == prims[1][0])


def test_traversal_knobs_keep_the_hits(monkeypatch, width):
    """Two steps per loop iteration in the small stages, on rays traced in Morton order (the
    two experiment knobs, both off by default, in one program: each alone cost a program per
    layout), find the same triangles as the per-ray loop, and the same t (to float32 rounding:
    the unrolled program may fuse the division differently)."""
    from jaxpt.kernels import bvh as B

    monkeypatch.setattr(B, "_COMPACT_FROM", 2)
    monkeypatch.setattr(B, "_MAX_STAGES", 2)  # two shrinks: compaction tested, less to compile
    monkeypatch.setattr(B, "_TAIL_UNROLL", 2)
    monkeypatch.setattr(B, "_SORT_NODES", 0)
    tv, o, d = _sphere_rays(2000, seed=3)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    plain = jax.jit(jax.vmap(B._nearest_one, in_axes=(None, None, 0, 0, None, None)))
    t_ref, p_ref, _, _ = plain(nodes, tris, o, d, jnp.float32(np.inf), jnp.float32(0))
    for any_hit in (False, True):
        fast = jax.jit(jax.vmap(lambda a, b, ah=any_hit: intersect_triangles_bvh(nodes, tris, a, b,
                                                                                 any_hit=ah)))
        t, p, _, _ = fast(o, d)
        if any_hit:  # a hit exactly where the nearest hit exists
            assert np.array_equal(np.asarray(p) >= 0, np.asarray(p_ref) >= 0)
        else:
            assert np.array_equal(np.asarray(p), np.asarray(p_ref))
            np.testing.assert_allclose(np.asarray(t), np.asarray(t_ref), rtol=1e-6)


def test_hit_derivatives(width):
    """d t / d origin from the replayed hit triangle: finite differences agree, and jvp
    works both outside and inside vmap (same shapes, and values to float32 rounding: the two
    are different programs, which XLA may fuse and round differently; 7% of them differed by
    up to 1.2e-5 relative with XLA's legacy CPU emitters). On both layouts: the 4-wide one is
    the GPU's default, where the focus-derivative experiments run."""
    tv, o, d = _sphere_rays(500, seed=2)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    rng = np.random.default_rng(3)
    do = jnp.asarray(rng.normal(size=o.shape), jnp.float32)

    @jax.jit  # one program for both finite-difference evaluations (eager vmap retraces the loop)
    def t_of(o_):
        return jax.vmap(lambda a, b: intersect_triangles_bvh(nodes, tris, a, b)[0])(o_, d)

    t, dt = jax.jit(lambda x, v: jax.jvp(t_of, (x,), (v,)))(o, do)
    inner = jax.jit(jax.vmap(lambda a, b, v: jax.jvp(
        lambda a_: intersect_triangles_bvh(nodes, tris, a_, b)[0], (a,), (v,))[1]))(o, d, do)
    assert inner.shape == dt.shape
    np.testing.assert_allclose(np.asarray(inner), np.asarray(dt), rtol=1e-4, atol=1e-6)
    h = 1e-3
    with np.errstate(invalid="ignore"):  # inf - inf for misses
        fd = (np.asarray(t_of(o + h * do), np.float64) - np.asarray(t_of(o - h * do), np.float64)) / (2 * h)
    t = np.asarray(t)
    both = np.isfinite(t) & np.isfinite(fd)
    # away from silhouettes (the hit triangle unchanged) central differences match closely
    close = np.abs(fd - np.asarray(dt)) <= 1e-2 * (1 + np.abs(fd))
    assert both.sum() > 200 and close[both].mean() > 0.97
    assert np.all(np.asarray(dt)[~np.isfinite(t)] == 0)
    g = jax.jit(jax.grad(lambda x: jnp.sum(jnp.where(jnp.isfinite(t_of(x)), t_of(x), 0.0))))(o)
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("compact", [False, True])
def test_any_hit_finds_an_occluder_exactly_when_the_nearest_hit_exists(monkeypatch, compact):
    """Occlusion queries (``any_hit``, shadow rays): a hit is reported for exactly the rays
    whose nearest hit lies before tmax, never nearer than the nearest, and on a triangle the
    ray really crosses there (the brute-force test on that one triangle agrees)."""
    from jaxpt.kernels import bvh as B

    if compact:
        monkeypatch.setattr(B, "_COMPACT_FROM", 2)
    tv, o, d = _sphere_rays(3000)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    tmax = jnp.asarray(np.random.default_rng(2).uniform(0.5, 6, len(o)), jnp.float32)
    nearest = _compacted  # traced here under compaction, or a fresh jit of the same function without
    if not compact:
        nearest = jax.jit(jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0, 0)))
    near = nearest(nodes, tris, o, d, tmax)
    anyh = jax.jit(jax.vmap(lambda n_, t_, a, b, x: intersect_triangles_bvh(n_, t_, a, b, x, any_hit=True),
                            in_axes=(None, None, 0, 0, 0)))(nodes, tris, o, d, tmax)
    t_n, p_n = np.asarray(near[0]), np.asarray(near[1])
    t_a, p_a = np.asarray(anyh[0]), np.asarray(anyh[1])
    assert np.array_equal(p_n >= 0, p_a >= 0)
    assert 0.2 < np.mean(p_n >= 0) < 0.95  # both outcomes occur
    hit = p_a >= 0
    assert np.all(t_a[hit] >= t_n[hit]) and np.all(t_a[hit] < np.asarray(tmax)[hit])
    assert np.any(p_a[hit] != p_n[hit])  # it stopped before the nearest on some rays (~0.6%)
    one = jax.vmap(lambda i, a, b: intersect_triangles_brute(
        jax.tree.map(lambda x: x[i][None], tris), a, b)[0])(jnp.asarray(p_a[hit]), o[hit], d[hit])
    np.testing.assert_allclose(np.asarray(one), t_a[hit], rtol=1e-6)


def test_rays_that_cannot_hit_start_done(width):
    """A zero or non-finite direction, a non-finite origin, or an empty interval (tmax <= tmin:
    what the wavefront passes for lanes without a path) visit no node at all: with a zero
    direction every slab test reads inf <= inf, and such a ray used to walk a large part of the
    tree (thousands of steps on the bundled mesh scene's 7 679 nodes, on every idle lane of a
    pool larger than its pass)."""
    from jaxpt.kernels.bvh import _start

    tv = icosphere(2, radius=1.0).triangles.astype(np.float32)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    nan, inf = np.nan, np.inf
    o = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [nan, 0, 0], [inf, 0, 0], [0, 0, -3], [0, 0, -3]],
                 np.float32)
    d = np.array([[0, 0, 0], [nan, 0, 1], [0, inf, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1]],
                 np.float32)
    tmax = np.array([inf, inf, inf, inf, inf, 0.0, 1e-4], np.float32)
    start = jax.vmap(lambda a, b, c: _start(nodes, a, b, c, jnp.float32(1e-4))[2].node)
    assert np.all(np.asarray(start(jnp.asarray(o), jnp.asarray(d), jnp.asarray(tmax))) == -1)
    f = jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0, 0, None))
    t, prim, _, _ = f(nodes, tris, jnp.asarray(o), jnp.asarray(d), jnp.asarray(tmax), 1e-4)
    assert np.all(np.asarray(prim) == -1) and np.all(np.isinf(np.asarray(t)))
    # the same ray with a proper interval still hits (the unit sphere from z = -3: t ~ 2)
    t, prim, _, _ = f(nodes, tris, jnp.asarray(o[5:]), jnp.asarray(d[5:]), jnp.full(2, inf, jnp.float32),
                      1e-4)
    assert np.all(np.asarray(prim) >= 0) and np.allclose(np.asarray(t), 2.0, atol=0.02)


def test_layout_width_default_and_bad_width():
    """The default layout is per platform (2 on this CPU backend, 4 on a GPU); other widths
    are refused."""
    from jaxpt.kernels import bvh as B

    tv = box_mesh().triangles.astype(np.float32)
    b = build_bvh(tv)
    assert B.WIDTH is None and B.default_width() == (4 if jax.default_backend() == "gpu" else 2)
    assert device_bvh(b, tv)[0].width == B.default_width()
    with pytest.raises(ValueError, match="width must be 2 or 4"):
        device_bvh(b, tv, 3)
