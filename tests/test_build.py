"""The build step: transforms put the unit primitives where the format says, normals follow
the inverse transpose, frames share one compilation, and Features name what is used."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import parse_scene
from jaxpt.kernels.shapes import nearest_hit, surface_point


def _rot(axis, deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return {0: np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            1: np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            2: np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def _one_object(kind, trans, rotat, scale):
    obj = f"\nOBJECT 7\n{kind}\nmaterial 0\nframe 0\nTRANS {trans}\nROTAT {rotat}\nSCALE {scale}\n"
    return build_scene(parse_scene(box_scene(res=(4, 4), extra_objects=obj)))


def test_cube_corners_follow_T_Rx_Ry_Rz_S():
    """The unit cube's corners (+-0.5) land at T * Rx * Ry * Rz * S applied to them."""
    sc = _one_object("cube", "1 2 3", "10 20 30", "2 3 4")
    m = np.asarray(sc.cubes.to_world[-1], np.float64)
    expect = _rot(0, 10) @ _rot(1, 20) @ _rot(2, 30) @ np.diag([2.0, 3.0, 4.0])
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    np.testing.assert_allclose(corners @ m[:, :3].T + m[:, 3], corners @ expect.T + [1, 2, 3], atol=1e-5)
    inv = np.asarray(sc.cubes.to_object[-1], np.float64)
    np.testing.assert_allclose(inv[:, :3] @ m[:, :3], np.eye(3), atol=1e-5)


def test_normals_under_non_uniform_scale_are_the_ellipsoid_gradient():
    """A sphere scaled (1, 2, 3) is the ellipsoid x^2/0.25 + y^2/1 + z^2/2.25 = 1 (shifted):
    at ray hits the renderer's unit normal equals the normalised gradient of that quadric."""
    sc = _one_object("sphere", "0 5 0", "0 0 0", "1 2 3")
    rng = np.random.default_rng(0)
    o = jnp.asarray(np.tile([0.0, 5.0, 0.0], (256, 1)), jnp.float32)  # from the centre, outwards
    d = rng.normal(size=(256, 3))
    d = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), jnp.float32)
    hit = jax.vmap(lambda a, b: nearest_hit(sc, a, b))(o, d)
    sp = jax.vmap(lambda h, a, b: surface_point(sc, h, a, b))(hit, o, d)
    assert np.all(np.asarray(hit.kind) == 1)
    p = np.asarray(sp.p, np.float64) - [0, 5, 0]
    semi = np.array([0.5, 1.0, 1.5])
    np.testing.assert_allclose(np.sum((p / semi) ** 2, axis=1), 1.0, rtol=1e-4)
    g = p / semi**2
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(sp.n, np.float64), g, atol=1e-4)


def test_frames_share_one_compilation_and_differ():
    """Frames of an animated object are array leaves: one traced program for all frames, and
    the arrays follow each frame's TRANS."""
    obj = ("\nOBJECT 7\nsphere\nmaterial 0\nframe 0\nTRANS -2 2 0\nROTAT 0 0 0\nSCALE 2 2 2\n"
           "frame 1\nTRANS 2 2 0\nROTAT 0 0 0\nSCALE 2 2 2\n")
    desc = parse_scene(box_scene(res=(16, 16), extra_objects=obj))
    f0, f1 = build_scene(desc, 0), build_scene(desc, 1)
    assert jax.tree_util.tree_structure(f0) == jax.tree_util.tree_structure(f1)
    assert float(f0.spheres.to_world[0, 0, 3]) == -2.0 and float(f1.spheres.to_world[0, 0, 3]) == 2.0
    s0, s1 = RenderSession(f0, spp=1, key=3), RenderSession(f1, spp=1, key=3)
    assert s0.cfg == s1.cfg
    s0.compile()
    # Frame 0's compiled executable accepts frame 1's arrays (same shapes, same statics) ...
    img1, _, _ = s0._compiled(*s1._args(1))
    # ... and gives frame 1's image, not frame 0's (the running sum is donated: fresh sessions).
    s1 = RenderSession(f1, spp=1, key=3)
    s1.step()
    np.testing.assert_array_equal(np.asarray(img1), s1.running_sum())
    s0 = RenderSession(f0, spp=1, key=3)
    s0.step()
    assert not np.array_equal(s0.running_sum(), s1.running_sum())


def test_features_name_what_the_scene_uses():
    mats = "\nMATERIAL 2\nREFR 1\nREFRIOR 1.5\n\nMATERIAL 3\nREFL 1\nSPECX 10\n"
    objs = ("\nOBJECT 7\nsphere\nmaterial 2\nframe 0\nTRANS 0 2 0\n"
            "\nOBJECT 8\nsphere\nmaterial 3\nframe 0\nTRANS 2 2 0\n")
    sc = build_scene(parse_scene(box_scene(res=(4, 4), extra_materials=mats, extra_objects=objs,
                                           camera_extra="FOCAL 5\nAPERTURE 0.1\n")))
    f = sc.features
    assert f.kinds == ("cube", "sphere") and f.emitters == ("cube",) and f.thin_lens
    assert set(f.lobes) == {"diffuse", "glass", "glossy"}
    plain = build_scene(parse_scene(box_scene(res=(4, 4)))).features
    assert plain.lobes == ("diffuse",) and not plain.thin_lens and plain.kinds == ("cube",)


def test_many_primitives_take_the_vmapped_path_with_the_same_hits(monkeypatch):
    """Past ``shapes._UNROLL`` primitives of a kind the tests run under a vmap over primitives
    instead of unrolled: the same nearest hits (t, kind, prim) either way, and every sphere hit
    lies on the sphere it names."""
    import jaxpt.kernels.shapes as shapes

    rng = np.random.default_rng(3)
    centres = rng.uniform(-3, 3, size=(70, 3)) + [0, 5, 0]
    radii = rng.uniform(0.1, 0.4, size=70)
    obj = "".join(f"\nOBJECT {7 + i}\nsphere\nmaterial 0\nframe 0\nTRANS {c[0]} {c[1]} {c[2]}\n"
                  f"ROTAT 0 0 0\nSCALE {2 * r} {2 * r} {2 * r}\n"
                  for i, (c, r) in enumerate(zip(centres, radii, strict=True)))
    sc = build_scene(parse_scene(box_scene(res=(4, 4), extra_objects=obj)))
    o = jnp.asarray(np.tile([0.0, 5.0, 9.0], (512, 1)), jnp.float32)
    d = rng.normal(size=(512, 3)) * [0.3, 0.3, 1.0] - [0, 0, 1]
    d = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), jnp.float32)

    def hits():
        return jax.jit(jax.vmap(lambda a, b: nearest_hit(sc, a, b)))(o, d)

    unrolled = hits()
    monkeypatch.setattr(shapes, "_UNROLL", 8)
    vmapped = hits()
    for a, b in zip(unrolled, vmapped, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    sph = np.asarray(unrolled.kind) == 1
    assert 50 < sph.sum() < 512  # most rays meet a sphere, some the box
    first = int(np.asarray(sc.spheres.material).shape[0]) - 70  # spheres of box_scene come first
    i = np.asarray(unrolled.prim)[sph] - first
    p = np.asarray(o)[sph] + np.asarray(unrolled.t)[sph, None] * np.asarray(d)[sph]
    np.testing.assert_allclose(np.linalg.norm(p - centres[i], axis=1), radii[i], rtol=2e-4, atol=2e-5)


def test_axis_aligned_cubes_are_world_boxes_with_the_same_hits():
    """Cubes rotated by multiples of 90 degrees in every frame are marked axis-aligned and
    tested as world boxes (no map to object space); a cube rotated otherwise in any frame is
    not. Both tests give the same nearest hits (t to float32 rounding, the same primitive),
    also for rays with zero direction components and origins on a box face's plane."""
    import dataclasses

    obj = ("\nOBJECT 7\ncube\nmaterial 0\nframe 0\nTRANS 1 2 -1\nROTAT 90 0 270\nSCALE 1 2 3\n"
           "\nOBJECT 8\ncube\nmaterial 0\nframe 0\nTRANS -1 3 1\nROTAT 0 0 0\nSCALE 1 1 1\n"
           "frame 1\nTRANS -1 3 1\nROTAT 0 30 0\nSCALE 1 1 1\n")
    desc = parse_scene(box_scene(res=(4, 4), extra_objects=obj))
    sc = build_scene(desc)
    aligned = sc.cubes.axis_aligned
    assert len(aligned) >= 3 and aligned[-2] and not aligned[-1] and all(aligned[:-1])
    lo, hi = np.asarray(sc.cubes.world[-2, :3]), np.asarray(sc.cubes.world[-2, 3:])
    # ROTAT 90 0 270 of SCALE 1 2 3: x <- -y extent 2, y <- z extent 3... (the image's box)
    np.testing.assert_allclose(hi - lo, np.abs(np.asarray(sc.cubes.to_world[-2, :, :3])).sum(1), rtol=1e-6)
    general = dataclasses.replace(sc, cubes=dataclasses.replace(sc.cubes,
                                                                axis_aligned=(False,) * len(aligned)))

    rng = np.random.default_rng(5)
    n = 2048
    o = rng.uniform(-4, 4, size=(n, 3)) + [0, 5, 0]
    d = rng.normal(size=(n, 3))
    d[: n // 4, 0] = 0.0  # parallel to the x slabs
    d[n // 4: n // 2, 1] = 0.0
    o[n // 8: n // 4, 0] = float(lo[0])  # ... with the origin on a face plane
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)

    def hits(s):
        return jax.jit(jax.vmap(lambda a, b: nearest_hit(s, a, b, 1e-4)))(o, d)

    a, b = hits(sc), hits(general)
    # A ray parallel to a face and running in its plane is inside the closed slab for the
    # world box; in object space the plane's coordinate rounds to either side of -0.5, so
    # there the general test may miss: the world box only ever finds nearer hits.
    on_plane = np.zeros(n, bool)
    on_plane[n // 8: n // 4] = True
    assert np.all(np.asarray(a.t)[on_plane] <= np.asarray(b.t)[on_plane] * (1 + 1e-5))
    same = (np.asarray(a.prim) == np.asarray(b.prim)) & ~on_plane
    assert same.sum() > 0.999 * (~on_plane).sum()  # a ray grazing an edge may pick the neighbour
    np.testing.assert_array_equal(np.asarray(a.kind)[same], np.asarray(b.kind)[same])
    ta, tb = np.asarray(a.t)[same], np.asarray(b.t)[same]
    assert np.array_equal(np.isfinite(ta), np.isfinite(tb))
    fin = np.isfinite(ta)
    np.testing.assert_allclose(ta[fin], tb[fin], rtol=1e-5, atol=1e-5)
    assert fin.mean() > 0.9


def test_uniform_spheres_are_world_spheres_with_the_same_hits():
    """A sphere scaled uniformly (any rotation) is tested in world space from its centre and
    radius; a non-uniform one (an ellipsoid) in object space. Same nearest hits either way,
    also for a tiny sphere far from the origin (the centre and radius are stored as such,
    never as a difference of large numbers)."""
    import dataclasses

    obj = ("\nOBJECT 7\nsphere\nmaterial 0\nframe 0\nTRANS 1 2 -1\nROTAT 30 40 50\nSCALE 2 2 2\n"
           "\nOBJECT 8\nsphere\nmaterial 0\nframe 0\nTRANS -1 3 1\nROTAT 0 0 0\nSCALE 1 2 1\n"
           "\nOBJECT 9\nsphere\nmaterial 0\nframe 0\nTRANS 2000 3 1\nROTAT 0 0 0\nSCALE .002 .002 .002\n")
    sc = build_scene(parse_scene(box_scene(res=(4, 4), extra_objects=obj)))
    aligned = sc.spheres.axis_aligned
    assert aligned[-3] and not aligned[-2] and aligned[-1]
    np.testing.assert_allclose(np.asarray(sc.spheres.world[-1]), [2000, 3, 1, 1e-3, 1e-3, 1e-3], rtol=1e-6)
    general = dataclasses.replace(sc, spheres=dataclasses.replace(sc.spheres,
                                                                  axis_aligned=(False,) * len(aligned)))
    rng = np.random.default_rng(6)
    n = 1024
    o = np.concatenate([rng.uniform(-4, 4, size=(n, 3)) + [0, 5, 0],
                        np.tile([2000.0, 3.0, 5.0], (n // 4, 1))])
    d = np.concatenate([rng.normal(size=(n, 3)),
                        np.stack([rng.uniform(-3e-4, 3e-4, n // 4), rng.uniform(-3e-4, 3e-4, n // 4),
                                  -np.ones(n // 4)], 1)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)

    def hits(s):
        return jax.jit(jax.vmap(lambda a, b: nearest_hit(s, a, b, 1e-4)))(o, d)

    a, b = hits(sc), hits(general)
    same = np.asarray(a.prim) == np.asarray(b.prim)
    assert same.mean() > 0.995  # rays grazing a silhouette may differ
    ta, tb = np.asarray(a.t)[same], np.asarray(b.t)[same]
    fin = np.isfinite(ta)
    np.testing.assert_allclose(ta[fin], tb[fin], rtol=2e-5, atol=1e-5)
    tiny = np.asarray(a.prim)[n:] == len(aligned) - 1
    assert 0.3 < tiny.mean() < 0.95  # the far tiny sphere is hit by some of the rays at it
    assert np.array_equal(tiny, np.asarray(b.prim)[n:] == len(aligned) - 1)


@pytest.mark.parametrize("case", ["box", "many_spheres_vmapped", "mesh", "mesh_any_hit"])
def test_batched_nearest_hit_matches_the_per_lane_one_bit_for_bit(case, monkeypatch):
    """``nearest_hit_lanes`` (the wavefront's: per-primitive rows stacked lane-major, min over
    rows) returns the per-lane ``nearest_hit``'s (t, kind, prim, b1, b2) exactly: unrolled and
    vmapped primitive tests, meshes with per-ray ``mesh_tmax`` (0 for some rays) and any-hit
    queries, rays from inside the box in every direction (some miss through zero-size gaps,
    none here: the box is closed) and rays with a zero or NaN direction."""
    import jaxpt.kernels.shapes as shapes
    from jaxpt.kernels.shapes import nearest_hit_lanes

    rng = np.random.default_rng(11)
    n = 700
    if case == "box":
        objs = ("\nOBJECT 7\nsphere\nmaterial 0\nframe 0\nTRANS 1 3 0\nROTAT 0 0 0\nSCALE 2 2 2\n"
                "\nOBJECT 8\ncube\nmaterial 0\nframe 0\nTRANS -2 2 1\nROTAT 10 20 30\nSCALE 1 2 1\n")
        sc = build_scene(parse_scene(box_scene(res=(4, 4), extra_objects=objs)))
    elif case == "many_spheres_vmapped":
        c = rng.uniform(-3, 3, size=(70, 3)) + [0, 5, 0]
        objs = "".join(f"\nOBJECT {7 + i}\nsphere\nmaterial 0\nframe 0\nTRANS {x} {y} {z}\n"
                       "ROTAT 0 0 0\nSCALE 0.5 0.5 0.5\n" for i, (x, y, z) in enumerate(c))
        sc = build_scene(parse_scene(box_scene(res=(4, 4), extra_objects=objs)))
        monkeypatch.setattr(shapes, "_UNROLL", 8)
    else:
        from jaxpt.io.scene_file import load_scene

        sc = build_scene(load_scene(Path(__file__).resolve().parents[1] / "scenes" / "mesh.txt"))
    o = jnp.asarray(rng.uniform([-4, 0.5, -4], [4, 9.5, 4], (n, 3)), jnp.float32)
    d = rng.normal(size=(n, 3))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d[:3] = 0.0
    d[3] = np.nan
    d = jnp.asarray(d, jnp.float32)
    tmax = None
    any_hit = case == "mesh_any_hit"
    if case.startswith("mesh"):
        tmax = jnp.asarray(np.where(rng.random(n) < 0.2, 0.0, rng.uniform(0.5, 20, n)), jnp.float32)
    ref = jax.jit(jax.vmap(lambda a, b, m: nearest_hit(sc, a, b, mesh_tmax=m, mesh_any_hit=any_hit)))(
        o, d, jnp.full(n, jnp.inf) if tmax is None else tmax)
    got = jax.jit(lambda a, b, m: nearest_hit_lanes(sc, a, b, mesh_tmax=m, mesh_any_hit=any_hit))(
        o, d, tmax)
    for name, a, b in zip(ref._fields, ref, got, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    assert (np.asarray(got.kind) >= 0).mean() > 0.5
