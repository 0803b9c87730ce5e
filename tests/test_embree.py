"""Embree (jaxpt.kernels.embree) against the XLA BVH: the same hits ray by ray (random and grazing rays,
shared edges, degenerate, tiny and sliver triangles), any hit against nearest hit, derivatives,
renders of the mesh scene, the once-per-frame build, and
the fallback to the XLA BVH where Embree is not installed. Every Embree answer is asked of both
query paths, the FFI handler (where it builds here) and the host callback, which must agree bit
for bit; a mesh pass on the FFI path is stored by the program cache, and without a compiler
the host callback renders.

Embree picks the triangle; t and the barycentrics are the watertight test's on it (the XLA
BVH's formula), so where both pick the same triangle the numbers are equal bit for bit; where
they pick different ones (a ray through a shared edge or vertex: an exact tie), Embree's must
be hit at the XLA BVH's distance within the formula's rounding bound."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpt.kernels import embree
from jaxpt.build import build_scene
from jaxpt.kernels.bvh import device_bvh, intersect_triangles_bvh
from jaxpt.io.bvh_build import build_bvh
from jaxpt.io.obj import box_mesh, icosphere
from test_bvh import _edge_and_vertex_targets, _rays_at, _t_bound

needs_embree = pytest.mark.skipif(not embree.available(), reason="embreex (>= 4) is not installed")
SCENES = Path(__file__).resolve().parents[1] / "scenes"

_xla = jax.jit(jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0, 0, 0, None)), static_argnums=6)
_emb = jax.jit(jax.vmap(embree.intersect_triangles_embree, in_axes=(None, None, 0, 0, 0, 0, None)),
               static_argnums=6)


def _paths(en):
    """``en`` on each query path: the FFI handler's (where it builds here), the host callback's."""
    return ([dataclasses.replace(en, ffi=True)] if embree.use_ffi() else []) + [
        dataclasses.replace(en, ffi=False)]


def _bits_equal(outs):
    for other in outs[1:]:
        for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(other), strict=True):
            a, b = np.asarray(a), np.asarray(b)
            assert a.dtype == b.dtype and np.array_equal(a.view(np.uint32), b.view(np.uint32))
    return outs[0]


def _embree(en, tris, args, any_hit=False):
    """Embree's (t, prim, b1, b2) of the rays ``args``, the same bit for bit on both paths."""
    return _bits_equal([tuple(np.asarray(x) for x in _emb(n, tris, *args, any_hit)) for n in _paths(en)])


def _both(tv, o, d, tmax=np.inf, tmin=0.0, any_hit=False):
    """(XLA BVH, Embree) results of the rays on the triangles ``tv``, both indexing the BVH's order."""
    tv = np.asarray(tv, np.float32)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    en = embree.for_triangles(tris)
    n = len(o)
    args = (jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32),
            jnp.broadcast_to(jnp.float32(tmax), (n,)), jnp.broadcast_to(jnp.float32(tmin), (n,)))
    a = tuple(np.asarray(x) for x in _xla(nodes, tris, *args, any_hit))
    return tris, a, _embree(en, tris, args, any_hit)


def _agree(tv, o, d, tmax=np.inf, tmin=0.0, max_ties=0.01):
    """Same hits: the same rays hit; the same triangle gives the same t, b1, b2 bit for bit; a
    different one (ties) is hit at the same distance within twice the rounding bound."""
    o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
    tris, (t, p, b1, b2), (te, pe, b1e, b2e) = _both(tv, o, d, tmax, tmin)
    assert np.array_equal(p >= 0, pe >= 0), f"{np.sum((p >= 0) != (pe >= 0))} rays hit with one only"
    assert np.array_equal(np.isfinite(t), np.isfinite(te))
    same = (p == pe) & (p >= 0)
    np.testing.assert_array_equal(t[same], te[same])
    np.testing.assert_array_equal(b1[same], b1e[same])
    np.testing.assert_array_equal(b2[same], b2e[same])
    diff = np.flatnonzero((p != pe) & (p >= 0))
    if len(diff):  # (Embree's test may accept a ray through an edge for both triangles)
        one = np.stack([np.asarray(x) for x in tris], axis=1)[pe[diff]]
        assert np.all(np.abs(te[diff] - t[diff]) <= 2 * _t_bound(one, o[diff], d[diff]))
    assert len(diff) <= max_ties * len(o), f"{len(diff)} of {len(o)} rays picked another triangle"
    hit = pe >= 0
    assert np.all((b1e[hit] >= -1e-5) & (b2e[hit] >= -1e-5) & (b1e[hit] + b2e[hit] <= 1 + 1e-5))
    return int(hit.sum()), len(diff)


@needs_embree
def test_random_rays_on_an_icosphere_and_a_soup():
    rng = np.random.default_rng(0)
    tv = icosphere(4).triangles  # 5120 triangles sharing every edge
    nhit, _ = _agree(tv, rng.normal(size=(3000, 3)) * 0.4, rng.normal(size=(3000, 3)))  # inside
    assert nhit > 2700
    o, d = _rays_at(tv, 3000, rng, spread=0.3)
    nhit, _ = _agree(tv, o, d)
    assert nhit > 1000
    soup = rng.random((600, 3))[:, None, :] + rng.normal(size=(600, 3, 3)) * 0.08
    o, d = _rays_at(soup, 3000, rng, spread=0.1)
    _agree(soup, o, d)
    _agree(soup, o, d, tmax=2.0)  # a finite tmax clips hits in both
    _agree(soup, o, d, tmin=1.0)


@needs_embree
def test_grazing_rays_on_a_flat_grid_with_shared_edges():
    """A 40 x 40 grid of unit squares (two triangles each) in z = 0, rays at grazing angles
    down to 1e-7 rad, at grid lines and vertices, and exactly in its plane (det = 0: no hit)."""
    n = 40
    x, y = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing="ij")
    v = np.stack([x, y, np.zeros_like(x)], -1)
    a, b, c, e = v[:-1, :-1], v[1:, :-1], v[1:, 1:], v[:-1, 1:]
    tv = np.concatenate([np.stack([a, b, c], -2), np.stack([a, c, e], -2)]).reshape(-1, 3, 3)
    rng = np.random.default_rng(1)
    m = 4000
    # (inside the grid: on its outer boundary, an edge no other triangle shares, a ray may hit
    # or miss depending on rounding, and the two tests round differently)
    target = np.concatenate([rng.uniform(1, n - 1, (m, 2)), np.zeros((m, 1))], 1)
    target[: m // 4, 0] = np.round(target[: m // 4, 0])  # on grid lines (shared edges)
    target[m // 4: m // 2, :2] = np.round(target[m // 4: m // 2, :2])  # on grid vertices
    ang = 10.0 ** rng.uniform(-7, -1, m)
    phi = rng.uniform(0, 2 * np.pi, m)
    d = np.stack([np.cos(phi) * np.cos(ang), np.sin(phi) * np.cos(ang), -np.sin(ang)], 1)
    o = target - d * rng.uniform(0.5, 5.0, (m, 1))
    nhit, _ = _agree(tv, o, d, max_ties=0.5)
    assert nhit > m // 2
    o2 = np.concatenate([rng.uniform(0, n, (500, 2)), np.zeros((500, 1))], 1)  # in the plane
    d2 = np.concatenate([rng.normal(size=(500, 2)), np.zeros((500, 1))], 1)
    nhit2, _ = _agree(tv, o2, d2, max_ties=1.0)
    assert nhit2 == 0


@needs_embree
def test_degenerate_tiny_and_sliver_triangles():
    rng = np.random.default_rng(3)
    good = rng.random((300, 1, 3)) + rng.normal(size=(300, 3, 3)) * 0.05
    zero = np.repeat(rng.random((100, 1, 3)), 3, axis=1)  # all corners equal
    p, q = rng.random((100, 3)), rng.random((100, 3))
    line = np.stack([p, q, 0.5 * (p + q)], 1)  # collinear
    dup = np.repeat(good[:1], 50, axis=0)  # one triangle 50 times over
    tv = np.concatenate([good, zero, line, dup])
    o, d = _rays_at(tv, 3000, rng, spread=0.05)
    _agree(tv, o, d, max_ties=0.05)
    # tiny triangles (1e-6 wide) far from the origin (1e3): float32 spacing is 6e-5 there
    tiny = 1e3 + rng.random((400, 1, 3)) * 1e-2 + rng.normal(size=(400, 3, 3)) * 1e-6
    o, d = _rays_at(tiny, 3000, rng, spread=1e-7, origin_scale=1e-2)
    o = o + 1e3
    _agree(tiny, o, d, max_ties=0.05)
    # slivers 1e7 long and 1e-3 wide
    m = 400
    y, z, x0 = rng.random(m) * 10, rng.random(m) * 10, rng.uniform(-1e7, 0, m)
    sl = np.stack([np.stack([x0, y, z], 1), np.stack([x0 + 1e7, y, z], 1),
                   np.stack([x0 + 1e7 * rng.random(m), y + 1e-3, z + rng.normal(size=m) * 1e-3], 1)], 1)
    k = rng.integers(0, m, 2000)
    target = np.stack([rng.uniform(-1e7, 1e7, 2000), y[k] + 5e-4 * rng.random(2000), z[k]], 1)
    o3 = target + np.stack([rng.normal(size=2000), -20 + rng.normal(size=2000), rng.normal(size=2000) * 3], 1)
    nhit, _ = _agree(sl, o3, target - o3)
    assert nhit > 100


@needs_embree
@pytest.mark.parametrize("name", ["icosphere", "box"])
def test_watertight_through_edges_and_vertices(name):
    """Rays from inside a closed mesh exactly through its edges and vertices all hit."""
    mesh = icosphere(3) if name == "icosphere" else box_mesh()
    targets = _edge_and_vertex_targets(mesh)
    for o in (np.zeros(3), np.array([0.1, -0.2, 0.05]), np.array([0.31, 0.17, -0.23])):
        oo = np.broadcast_to(o, targets.shape)
        nhit, _ = _agree(mesh.triangles, oo, targets - oo, max_ties=1.0)
        assert nhit == len(targets)


@needs_embree
def test_tmin_and_tmax_are_exclusive():
    """Hits count for tmin < t < tmax, as the XLA BVH's: an origin on a surface (t = 0) does not
    hit it, nor does a surface exactly at tmax."""
    tv = box_mesh().triangles
    o = np.array([[0.0, 0.0, 0.5], [0.2, 0.1, -0.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    _, (t, p, _, _), (te, pe, _, _) = _both(tv, o, -d)  # away from the face the origin is on
    assert np.all(pe[:2] == -1) and np.array_equal(p, pe)
    _, (t, p, _, _), (te, pe, _, _) = _both(tv, o, d, tmax=0.5)  # the walls at exactly 0.5
    assert np.all(pe[2:] == -1) and np.array_equal(p, pe)
    _, _, (te, pe, _, _) = _both(tv, o, d, tmin=0.5)
    assert np.all(pe[2:] == -1)


@needs_embree
def test_any_hit_agrees_with_nearest_hit():
    rng = np.random.default_rng(4)
    tv = icosphere(3).triangles
    o, d = _rays_at(tv, 3000, rng, spread=0.4)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    tmax = rng.uniform(0.0, 6.0, 3000).astype(np.float32)
    tmax[:100] = 0.0  # no interval: never blocked
    _, near, _ = _both(tv, o, d)
    nodes, tris = device_bvh(build_bvh(np.asarray(tv, np.float32)), np.asarray(tv, np.float32))
    en = embree.for_triangles(tris)
    n = len(o)
    args = (jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), jnp.asarray(tmax), jnp.zeros(n))
    t_any, p_any, _, _ = _embree(en, tris, args, True)
    blocked = near[0] < tmax
    assert np.array_equal(t_any < tmax, blocked) and 0 < blocked.sum() < n
    assert np.all(p_any == -1) and np.all(t_any[blocked] == 0.0) and np.all(np.isinf(t_any[~blocked]))
    tx, px, _, _ = (np.asarray(x) for x in _xla(nodes, tris, *args, True))
    assert np.array_equal(px >= 0, blocked)  # the XLA BVH's any hit says the same


@needs_embree
def test_rays_that_cannot_hit():
    tv = box_mesh().triangles
    o = np.array([[0, 0, 0], [np.nan, 0, 0], [0, 0, 0], [np.inf, 0, 0], [0, 0, 0]], np.float32)
    d = np.array([[0, 0, 0], [0, 0, 1], [np.nan, 0, 1], [1, 0, 0], [0, 0, 1]], np.float32)
    _, (t, p, _, _), (te, pe, _, _) = _both(tv, o, d)
    assert np.array_equal(pe, [-1, -1, -1, -1, pe[4]]) and pe[4] >= 0 and np.array_equal(p, pe)


@needs_embree
def test_derivatives_are_the_xla_bvhs():
    """Forward-mode derivatives of (t, b1, b2) by the ray: the hit triangle's test replayed,
    as the XLA BVH's custom JVP does: equal where both hit the same triangle."""
    rng = np.random.default_rng(5)
    tv = np.asarray(icosphere(3).triangles, np.float32)
    nodes, tris = device_bvh(build_bvh(tv), tv)
    en = embree.for_triangles(tris)
    o, d = _rays_at(tv, 500, rng, spread=0.3)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)

    def jac(fn, nd):
        f = lambda o_, d_: tuple(x for i, x in enumerate(fn(nd, tris, o_, d_, jnp.inf, 0.0)) if i != 1)
        return jax.jit(jax.vmap(jax.jacfwd(f, argnums=(0, 1))))(o, d)

    ja = jac(intersect_triangles_bvh, nodes)
    jb = _bits_equal([jac(embree.intersect_triangles_embree, n) for n in _paths(en)])
    for a, b in zip(jax.tree.leaves(ja), jax.tree.leaves(jb), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.any(np.asarray(jax.tree.leaves(jb)[0]) != 0)


@needs_embree
def test_ffi_handler_under_nested_vmap_is_the_host_callback():
    """Rays batched twice over (the handler then sees the handle once per ray), nearest and any
    hit, tmin and tmax inside and around the hits, rays that cannot hit: the FFI handler's answer
    is the host callback's bit for bit, and its program holds no host callback."""
    if not embree.use_ffi():
        pytest.skip("Embree's FFI handler cannot be built here")
    rng = np.random.default_rng(6)
    tv = np.asarray(icosphere(3).triangles, np.float32)
    en = embree.build(tv)
    assert en.ffi
    from jaxpt.kernels.bvh import triangles_from_array

    tris = triangles_from_array(tv)
    o, d = _rays_at(tv, 1200, rng, spread=0.4)
    tmax = rng.uniform(0.0, 4.0, 1200)
    tmin = np.where(rng.random(1200) < 0.3, rng.uniform(0.0, 2.0, 1200), 0.0)
    o[:10] = np.nan
    d[10:20] = 0.0
    tmax[20:30] = tmin[20:30]
    args = [jnp.asarray(x, jnp.float32).reshape((4, 300) + np.shape(x)[1:]) for x in (o, d, tmax, tmin)]
    inner = jax.vmap(embree.intersect_triangles_embree, in_axes=(None, None, 0, 0, 0, 0, None))
    f = jax.jit(jax.vmap(inner, in_axes=(None, None, 0, 0, 0, 0, None)), static_argnums=6)
    for any_hit in (False, True):
        t, p, _, _ = _bits_equal([f(n, tris, *args, any_hit) for n in _paths(en)])
        assert 0 < np.sum(np.isfinite(t)) < t.size and np.all(p.reshape(-1)[:30] == -1)
        assert not np.any(np.isfinite(t.reshape(-1)[:30]))
    text = f.lower(en, tris, *args, True).as_text()
    assert "jaxpt_embree_query" in text and "callback" not in text


# ------------------------------------------------------------------------------- renders

def _mesh_desc(res=16):
    from jaxpt.tools.check import with_camera
    from jaxpt.io.scene_file import load_scene

    return with_camera(load_scene(SCENES / "mesh.txt"), width=res, height=res)


def _render(sc, **kw):
    from jaxpt.render import render

    kw.setdefault("pool_size", 4096)  # the XLA BVH's plain traversal loop: quicker to compile
    return np.asarray(render(sc, spp=4, key=3, **kw))


@needs_embree
def test_mesh_scene_renders_the_xla_bvhs_image(monkeypatch):
    """scenes/mesh.txt: Embree with the BVH's triangle order renders the XLA BVH's image bit for
    bit (every hit the same); Embree as ``build_scene`` makes it (file order, the CPU default)
    renders the same image up to ties at shared edges; the pass is compiled once for both."""
    monkeypatch.setattr(embree, "MODE", "off")
    sb = build_scene(_mesh_desc())
    assert type(sb.meshes.nodes).__name__ == "BVHNodes"
    monkeypatch.setattr(embree, "MODE", "auto")
    se = embree.with_embree(sb)
    sd = build_scene(_mesh_desc())
    assert isinstance(sd.meshes.nodes, embree.EmbreeNodes) and isinstance(se.meshes.nodes, embree.EmbreeNodes)
    a, b, c = _render(sb), _render(se), _render(sd)
    assert np.all(np.isfinite(a)) and a.mean() > 0
    np.testing.assert_array_equal(a, b)
    if se.meshes.nodes.ffi:  # the host callback's image is the FFI handler's
        cb = dataclasses.replace(se.meshes, nodes=dataclasses.replace(se.meshes.nodes, ffi=False))
        np.testing.assert_array_equal(a, _render(dataclasses.replace(se, meshes=cb)))
    assert abs(c.mean() - a.mean()) <= 1e-3 * a.mean() and np.mean(np.abs(c - a) > 1e-5 * a.max()) < 0.05


@needs_embree
def test_scene_built_once_per_frame_and_rebuilt_in_another_process(monkeypatch):
    """One Embree build per built scene (per frame), none per pass; a scene whose handle this
    process does not hold (a worker process's scene) is rebuilt by RenderSession."""
    from jaxpt.render import RenderSession

    monkeypatch.setattr(embree, "MODE", "on")
    n0 = embree.BUILDS[0]
    sc = build_scene(_mesh_desc(8))
    assert embree.BUILDS[0] == n0 + 1
    s = RenderSession(sc, spp=4, key=1, spp_per_pass=1, pool_size=4096)
    for _ in s.passes():
        pass
    img = np.asarray(s.image())
    assert s.spp_done == 4 and embree.BUILDS[0] == n0 + 1
    h = int(np.asarray(sc.meshes.nodes.handle))
    embree._release(h)  # as in a process that never built it
    moved = jax.tree.map(np.asarray, sc)
    s2 = RenderSession(moved, spp=4, key=1, spp_per_pass=1, pool_size=4096)
    assert embree.BUILDS[0] == n0 + 2
    for _ in s2.passes():
        pass
    np.testing.assert_array_equal(np.asarray(s2.image()), img)


@needs_embree
def test_ffi_mesh_pass_is_stored_in_the_program_cache(tmp_path):
    """On the FFI path a mesh pass has no host callback: the program cache stores it, and the
    next frame's scene (another Embree scene, another handle) runs the loaded program."""
    from jaxpt.integrator import program_cache as pc
    from jaxpt.render import RenderSession

    if not embree.use_ffi():
        pytest.skip("Embree's FFI handler cannot be built here")
    imgs = []
    pc._LOADED.clear()
    try:
        with pc.active(tmp_path):
            for loaded in (False, True):
                sc = build_scene(_mesh_desc(8))
                assert sc.meshes.nodes.ffi
                s = RenderSession(sc, spp=2, key=1, pool_size=4096)
                for _ in s.passes():
                    pass
                assert s.program_loaded is loaded
                imgs.append(np.asarray(s.image()))
                pc._LOADED.clear()  # as in a fresh process
                assert len(list(tmp_path.glob("pass_step-*.bin"))) == 1
    finally:
        pc._LOADED.clear()
    np.testing.assert_array_equal(imgs[0], imgs[1])
    assert imgs[0].mean() > 0


@needs_embree
def test_without_a_compiler_the_host_callback_renders(tmp_path, monkeypatch, caplog):
    """No C++ compiler (and no handler built before): Embree scenes use the host callback, the
    mesh scene renders and its pass is not stored; ``FFI = "on"`` says why it cannot be."""
    import logging

    from jaxpt.integrator import program_cache as pc
    from jaxpt.render import RenderSession

    for name in ("_FFI", "_FFI_ERROR", "_TARGET"):
        monkeypatch.setattr(embree, name, [])
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    with caplog.at_level(logging.DEBUG, logger=embree.__name__):
        sc = build_scene(_mesh_desc(8))
    assert not sc.meshes.nodes.ffi and embree._FFI == [None] and "host callback" in caplog.text
    pc._LOADED.clear()
    try:
        with pc.active(tmp_path / "programs"):
            s = RenderSession(sc, spp=2, key=1, pool_size=4096)
            for _ in s.passes():
                pass
            assert s.program_loaded is False and not list((tmp_path / "programs").glob("*.bin"))
    finally:
        pc._LOADED.clear()
    img = np.asarray(s.image())
    assert np.all(np.isfinite(img)) and img.mean() > 0
    monkeypatch.setattr(embree, "FFI", "on")
    with pytest.raises(RuntimeError, match="FileNotFoundError"):
        embree.use_ffi()
    monkeypatch.setattr(embree, "FFI", "0")
    assert not embree.use_ffi()


def test_ffi_handler_is_not_built_off_the_cpu(monkeypatch):
    """Where the default backend is not the CPU, ``use_ffi`` says no without building anything."""
    for name in ("_FFI", "_FFI_ERROR", "_TARGET"):
        monkeypatch.setattr(embree, name, [])
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert not embree.use_ffi() and embree._FFI == []


# ------------------------------------------------------------------------------- selection

def test_without_embree_the_xla_bvh_traces_meshes(monkeypatch):
    """Where the library cannot be loaded, meshes get the XLA BVH (and MODE "on" says why)."""
    monkeypatch.setattr(embree, "_LIB", [None])
    assert not embree.available() and not embree.use_embree()
    sc = build_scene(_mesh_desc(8))
    assert type(sc.meshes.nodes).__name__ == "BVHNodes"
    monkeypatch.setattr(embree, "MODE", "on")
    with pytest.raises(RuntimeError, match="embreex"):
        embree.use_embree()
    monkeypatch.setattr(embree, "MODE", "xla")  # another name of off
    assert not embree.use_embree()
    monkeypatch.setattr(embree, "MODE", "sometimes")  # a misspelt JAXPT_EMBREE is refused, not "auto"
    with pytest.raises(ValueError, match="unknown JAXPT_EMBREE 'sometimes'; expected one of 'auto'"):
        embree.use_embree()


def test_mode_off_and_the_default():
    assert embree.MODE in ("auto", "on", "off", "0", "1")
    import os

    env = dict(os.environ, JAXPT_EMBREE="0", PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    code = ("import sys, jaxpt, jaxpt.kernels.embree as e; "
            "assert 'embreex' not in sys.modules and not e._LIB and not e._FFI; assert not e.use_embree(); "
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
