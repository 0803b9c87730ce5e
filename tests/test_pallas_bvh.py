"""The Pallas BVH kernel (jaxpt.kernels.pallas_bvh, Pallas's interpreter on the CPU) against the XLA
traversal of jaxpt.kernels.bvh: nearest and any hit, grazing rays, shared edges and vertices, tmin/tmax,
degenerate rays, derivatives, a render, and the kernel's lowering for CUDA (Triton IR)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpt.kernels import pallas_bvh as PB
from jaxpt.kernels.bvh import device_bvh, intersect_triangles_bvh
from jaxpt.io.bvh_build import build_bvh
from jaxpt.io.obj import box_mesh, icosphere


@pytest.fixture(autouse=True)
def _interpret(monkeypatch):
    monkeypatch.setattr(PB, "INTERPRET", True)


_CACHE: dict = {}


def _scene(name):
    """(tv, pallas nodes, xla nodes, tris) of a small test mesh, cached."""
    if name not in _CACHE:
        if name == "ico":
            tv = icosphere(3).triangles  # 1280 triangles
        elif name == "box":
            tv = box_mesh().triangles
        elif name == "soup":
            rng = np.random.default_rng(0)
            tv = rng.random((300, 3))[:, None, :] + rng.normal(size=(300, 3, 3)) * 0.08
        tv = np.asarray(tv, np.float32)
        bvh = build_bvh(tv)
        pn, tris = PB.device_nodes(bvh, tv, block=32)
        bn, _ = device_bvh(bvh, tv, width=2)
        _CACHE[name] = (tv, pn, bn, tris)
    return _CACHE[name]


_N = 512  # rays per compiled query (every test's rays are padded / chunked to it: one compile each)
_FNS: dict = {}


def _fns(name, any_hit):
    if (name, any_hit) not in _FNS:
        _, pn, bn, tris = _scene(name)
        _FNS[name, any_hit] = (
            jax.jit(jax.vmap(lambda *r: PB.intersect_triangles_pallas(pn, tris, *r, any_hit=any_hit))),
            jax.jit(jax.vmap(lambda *r: intersect_triangles_bvh(bn, tris, *r, any_hit=any_hit))))
    return _FNS[name, any_hit]


def _both(name, o, d, tmax=np.inf, tmin=0.0, any_hit=False):
    """(kernel, XLA) results of the rays, each a list (t, prim, b1, b2) of numpy arrays."""
    n = len(o)
    m = -(-n // _N) * _N
    cols = [np.asarray(o, np.float32), np.asarray(d, np.float32),
            np.broadcast_to(np.asarray(tmax, np.float32), (n,)),
            np.broadcast_to(np.asarray(tmin, np.float32), (n,))]
    cols = [np.concatenate([c, np.zeros((m - n,) + c.shape[1:], np.float32)]) for c in cols]  # tmax 0: done
    res = []
    for fn in _fns(name, any_hit):
        parts = [fn(*(jnp.asarray(c[k:k + _N]) for c in cols)) for k in range(0, m, _N)]
        res.append([np.concatenate([np.asarray(p[j]) for p in parts])[:n] for j in range(4)])
    return res


def _same_nearest(a, b, tv=None):
    """The same nearest hits: t equal (bit for bit on the CPU: the same test on the same
    triangle), the same triangle except at ties (equal t), barycentrics equal on equal prims."""
    ta, pa, a1, a2 = a
    tb, pb, b1, b2 = b
    np.testing.assert_array_equal(np.isfinite(ta), np.isfinite(tb))
    np.testing.assert_array_equal(ta, tb)
    same = pa == pb
    assert np.all(same | (ta == tb))
    np.testing.assert_array_equal(a1[same], b1[same])
    np.testing.assert_array_equal(a2[same], b2[same])
    assert np.all((pa >= 0) == np.isfinite(ta))
    return int(np.sum(pa >= 0)), int(np.sum(~same))


def _rays_at(tv, n, rng, spread=0.3, origin_scale=2.0):
    i = rng.integers(0, len(tv), n)
    w = rng.dirichlet([1, 1, 1], n)
    target = np.einsum("nk,nkj->nj", w, tv[i])
    o = rng.normal(size=(n, 3)) * origin_scale
    return o, target - o + rng.normal(size=(n, 3)) * spread


def test_layout_threads_every_node_once_per_octant():
    """Following near-child links on every box (a ray that hits everything) visits each node
    exactly once, in every octant's order, and ends at -1; a skip link leads to the node after
    the subtree in that order."""
    tv, pn, _, _ = _scene("ico")
    i = np.asarray(pn.i).reshape(-1, PB.ROW)
    n = len(i)
    leaves = np.flatnonzero(i[:, 0] < 0)
    assert np.all(i[leaves, 0::2] == i[leaves, :1])
    assert len(leaves) == len(tv) and n == 2 * len(tv) - 1
    assert sorted(-1 - i[leaves, 0]) == list(range(len(tv)))
    bvh = build_bvh(tv)  # the same build as the scene's: node sizes of the subtrees
    size = np.ones(n, np.int64)
    for k in range(n - 1, -1, -1):  # children after parents in the depth-first order
        if bvh.count[k] == 0:
            size[k] = 1 + size[k + 1] + size[bvh.offset[k]]
    for o in range(8):
        seen, node = [], 0
        while node >= 0:
            seen.append(node)
            node = i[node, 2 * o + 1] if i[node, 2 * o] < 0 else i[node, 2 * o]
            assert len(seen) <= n
        assert sorted(seen) == list(range(n))
        pos = np.empty(n, np.int64)
        pos[seen] = np.arange(n)
        after = np.append(np.asarray(seen), -1)[pos + size]  # the node after each subtree
        np.testing.assert_array_equal(i[:, 2 * o + 1], after)
        assert i[0, 2 * o + 1] == -1  # missing the root ends the walk


@pytest.mark.parametrize("name", ["ico", "soup"])
def test_nearest_matches_xla_on_random_rays(name):
    tv = _scene(name)[0]
    rng = np.random.default_rng(1)
    o1, d1 = _rays_at(tv, 300, rng)
    c = tv.reshape(-1, 3).mean(0)
    o2 = c + rng.normal(size=(200, 3)) * 0.2  # from inside / among the triangles
    d2 = rng.normal(size=(200, 3))
    nhit, _ = _same_nearest(*_both(name, np.concatenate([o1, o2]), np.concatenate([d1, d2])))
    assert nhit > 250


def test_grazing_and_axis_parallel_rays():
    """Rays tangent to the sphere, skimming the box's faces, along axes (zero direction
    components, origins on slab planes: the slab test's NaN case)."""
    tv = _scene("ico")[0]
    rng = np.random.default_rng(2)
    p = tv[rng.integers(0, len(tv), 200)].mean(1)  # face centres
    nrm = p / np.linalg.norm(p, axis=1, keepdims=True)
    tan = np.cross(nrm, rng.normal(size=(200, 3)))
    o = p - 2 * tan
    _same_nearest(*_both("ico", o, tan))
    tvb = _scene("box")[0]
    lo, hi = tvb.reshape(-1, 3).min(0), tvb.reshape(-1, 3).max(0)
    ob, db = [], []
    for ax in range(3):
        for s in (lo[ax], hi[ax], 0.0):  # on the face planes and through the middle
            o_ = np.zeros(3)
            o_[ax] = s
            o_[(ax + 1) % 3] = -2.0
            for t in (lo[(ax + 2) % 3], 0.1, hi[(ax + 2) % 3]):
                o2 = o_.copy()
                o2[(ax + 2) % 3] = t
                d_ = np.zeros(3)
                d_[(ax + 1) % 3] = 1.0
                ob.append(o2)
                db.append(d_)
    nhit, _ = _same_nearest(*_both("box", np.array(ob), np.array(db)))
    assert nhit > 0


def test_shared_edges_and_vertices_are_watertight():
    mesh = icosphere(3)  # the "ico" scene's mesh
    f = mesh.faces
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    v = mesh.vertices
    targets = np.concatenate([0.5 * (v[e[:, 0]] + v[e[:, 1]]), v])
    for o in (np.zeros(3), np.array([0.1, -0.2, 0.05])):
        oo = np.broadcast_to(o, targets.shape)
        a, b = _both("ico", oo, targets - oo)
        assert np.all(a[1] >= 0), f"{np.sum(a[1] < 0)} misses through edges/vertices from {o}"
        np.testing.assert_allclose(a[0], 1.0, atol=2e-4)
        _same_nearest(a, b)


def test_tmin_tmax_limits():
    tv = _scene("ico")[0]
    rng = np.random.default_rng(3)
    o, d = _rays_at(tv, 256, rng)
    tmin = rng.uniform(0, 1.0, 256)
    tmax = tmin + rng.uniform(0, 3.0, 256)
    a, b = _both("ico", o, d, tmax=tmax, tmin=tmin)
    _same_nearest(a, b)
    hit = a[1] >= 0
    assert np.all((a[0][hit] > tmin[hit]) & (a[0][hit] < tmax[hit]))
    # the box's surface at the origin's own face: tmin excludes it
    ob = np.array([[0.0, 0.0, 0.5], [0.2, 0.1, -0.5]])
    db = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    a, _ = _both("box", ob, db, tmin=1e-4)
    np.testing.assert_allclose(a[0], 1.0, rtol=1e-6)
    a, _ = _both("box", ob, -db, tmin=1e-4)
    assert np.all(np.isinf(a[0])) and np.all(a[1] == -1)


def test_degenerate_rays_miss():
    nan, inf = np.nan, np.inf
    o = np.array([[0, 0, 0], [0, 0, 0], [nan, 0, 0], [0, 0, 0], [0, 0, inf], [0.2, 0.2, -1]], np.float32)
    d = np.array([[0, 0, 0], [0, 0, nan], [0, 0, 1], [0, 0, inf], [0, 0, 1], [0, 0, 1]], np.float32)
    tmax = np.array([inf, inf, inf, inf, inf, 0.5], np.float32)  # the last: hit beyond tmax
    a, b = _both("box", o, d, tmax=tmax)
    assert np.all(a[1] == -1) and np.all(np.isinf(a[0]))
    _same_nearest(a, b)
    a, _ = _both("box", o[-1:], d[-1:])
    assert a[1][0] >= 0 and a[0][0] == pytest.approx(0.5)


@pytest.mark.parametrize("name", ["ico", "soup"])
def test_any_hit_agrees_with_nearest_on_occlusion(name):
    tv = _scene(name)[0]
    rng = np.random.default_rng(4)
    o, d = _rays_at(tv, 256, rng)
    tmax = rng.uniform(0.2, 3.0, 256)
    near, _ = _both(name, o, d, tmax=tmax)
    a, b = _both(name, o, d, tmax=tmax, any_hit=True)
    occluded = near[1] >= 0
    np.testing.assert_array_equal(a[1] >= 0, occluded)
    np.testing.assert_array_equal(b[1] >= 0, occluded)
    h = a[1] >= 0
    assert np.all((a[0][h] > 0) & (a[0][h] < tmax[h]) & (a[0][h] >= near[0][h]))


def test_single_ray_and_nested_vmap():
    """One ray unbatched, and rays under two vmaps, give the batch's hits."""
    tv, pn, bn, tris = _scene("ico")
    rng = np.random.default_rng(5)
    o, d = _rays_at(tv, _N, rng)
    ref = _both("ico", o, d)[1]
    one = jax.jit(lambda o_, d_: PB.intersect_triangles_pallas(pn, tris, o_, d_))(o[0], d[0])
    assert int(one[1]) == ref[1][0] and float(one[0]) == ref[0][0]
    f = jax.jit(jax.vmap(jax.vmap(lambda o_, d_: PB.intersect_triangles_pallas(pn, tris, o_, d_))))
    a = f(jnp.asarray(o.reshape(2, -1, 3), jnp.float32), jnp.asarray(d.reshape(2, -1, 3), jnp.float32))
    _same_nearest([np.asarray(x).ravel() for x in a], ref)


def test_hit_derivatives_match_xla():
    tv, pn, bn, tris = _scene("ico")
    rng = np.random.default_rng(6)
    o = jnp.asarray(rng.normal(size=(64, 3)) * 0.1, jnp.float32)
    d = jnp.asarray(rng.normal(size=(64, 3)), jnp.float32)

    def loss(fn, nodes):
        def f(o_, tris_):
            t, _, b1, b2 = jax.vmap(lambda a, b: fn(nodes, tris_, a, b))(o_, d)
            return jnp.sum(t) + jnp.sum(b1 * b2)
        return jax.grad(f, argnums=(0, 1))(o, tris)

    ga = loss(PB.intersect_triangles_pallas, pn)
    gb = loss(intersect_triangles_bvh, bn)
    for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)


def test_self_check_and_cuda_lowering():
    """The probe's check passes in the interpreter, and the kernel lowers to Triton IR for CUDA
    (Pallas's Triton lowering runs on the CPU; Triton's own compile is the GPU's)."""
    assert PB.self_check(n_rays=64, subdivisions=1, interpret=True) == 0
    assert PB.self_check(n_rays=64, subdivisions=1, interpret=True, reference="brute") == 0
    _, pn, _, _ = _scene("box")
    args = (jnp.zeros((40, 3)), jnp.ones((40, 3)), jnp.full((40,), jnp.inf), jnp.zeros((40,)))
    for any_hit in (False, True):
        f = jax.jit(lambda *r, a=any_hit: PB.query(pn, *r, any_hit=a, interpret=False))
        try:
            text = f.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
        except (ImportError, NotImplementedError) as e:  # a jaxlib without the Triton dialect
            pytest.skip(f"no Triton lowering here: {e}")
        assert "__gpu$xla.gpu.triton" in text or "triton" in text.lower()


def test_use_pallas_is_off_on_the_cpu(monkeypatch):
    monkeypatch.setattr(PB, "MODE", "auto")
    assert not PB.use_pallas()
    monkeypatch.setattr(PB, "MODE", "off")
    assert not PB.use_pallas()
    monkeypatch.setattr(PB, "MODE", "on")
    with pytest.raises(RuntimeError, match="Pallas BVH"):
        PB.use_pallas()
    monkeypatch.setattr(PB, "MODE", "sometimes")  # a misspelt JAXPT_PALLAS_BVH is refused, not "auto"
    with pytest.raises(ValueError, match="unknown JAXPT_PALLAS_BVH 'sometimes'; expected one of 'auto'"):
        PB.use_pallas()


def test_render_matches_the_xla_bvh():
    """A small mesh scene rendered with the kernel (interpreted) is the XLA BVH's image bit for bit."""
    from jaxpt.build import build_scene
    from jaxpt.render import RenderSession
    from jaxpt.io.scene_file import parse_scene

    text = """
MATERIAL 0
RGB 0.7 0.7 0.7
MATERIAL 1
RGB 1 1 1
EMITTANCE 10
CAMERA
RES 8 8
FOVY 40
ITERATIONS 1
FILE m.exr
frame 0
EYE 0 0 4
VIEW 0 0 -1
UP 0 1 0

OBJECT 0
cube
material 1
frame 0
TRANS 0 3 0
ROTAT 0 0 0
SCALE 2 0.1 2

OBJECT 1
sphere_mesh
material 0
frame 0
TRANS 0 0 0
ROTAT 0 0 0
SCALE 1 1 1
"""
    import tempfile
    from pathlib import Path

    from jaxpt.io.obj import write_obj

    with tempfile.TemporaryDirectory() as tmp:
        write_obj(Path(tmp) / "s.obj", icosphere(1))
        desc = parse_scene(text.replace("sphere_mesh", "mesh s.obj"), base_dir=tmp)
        sc = build_scene(desc)
    assert sc.meshes is not None and not isinstance(sc.meshes.nodes, PB.PallasNodes)
    sp = PB.with_pallas(sc, block=32)
    imgs = []
    for s in (sc, sp):
        r = RenderSession(s, spp=1, key=3)
        for _ in r.passes():
            pass
        imgs.append(np.asarray(r.image()))
    assert np.isfinite(imgs[0]).all() and imgs[0].max() > 0
    np.testing.assert_array_equal(imgs[0], imgs[1])
