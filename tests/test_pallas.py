"""The Pallas nearest-hit kernel (jaxpt.kernels.pallas_hit, ``intersect="pallas"``) in Pallas's
interpreter on the CPU: the same nearest hits as ``shapes.nearest_hit_lanes``, on the seed
scene (axis-aligned cubes, a uniformly scaled sphere: the world-space tests) and on a scene of
rotated and stretched primitives (the object-space tests), for rays from inside and outside,
with zero direction components among them."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import box_scene
from jaxpt.kernels import shapes
from jaxpt.build import build_scene
from jaxpt.kernels.pallas_hit import nearest_hit_pallas
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import load_scene, parse_scene

TILTED = """
MATERIAL 2
RGB 0.5 0.5 0.5
""", """
OBJECT 7
cube
material 2
frame 0
TRANS 1 3 -1
ROTAT 20 35 10
SCALE 2 1 3
OBJECT 8
sphere
material 2
frame 0
TRANS -2 6 1
ROTAT 0 0 30
SCALE 1 2.5 1.5
"""


def _rays(n, seed):
    rng = np.random.default_rng(seed)
    o = rng.uniform([-6, -1, -6], [6, 11, 11], (n, 3))
    d = rng.normal(size=(n, 3))
    d[: n // 8, rng.integers(0, 3)] = 0.0  # a zero component (the slab test's special case)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)


@pytest.mark.parametrize("which", ["seed", "tilted"])
def test_pallas_kernel_finds_the_nearest_hits_of_nearest_hit_lanes(seed_scene_path, which):
    if which == "seed":
        sc = build_scene(load_scene(seed_scene_path))
        assert all(sc.cubes.axis_aligned) and all(sc.spheres.axis_aligned)
    else:
        sc = build_scene(parse_scene(box_scene(extra_materials=TILTED[0], extra_objects=TILTED[1])))
        assert not sc.cubes.axis_aligned[-1] and not sc.spheres.axis_aligned[-1]
    o, d = _rays(1000, seed=1)  # not a whole number of blocks: padded
    ref = jax.jit(lambda a, b: shapes.nearest_hit_lanes(sc, a, b))(o, d)
    got = nearest_hit_pallas(sc, o, d, block=256, interpret=True)
    np.testing.assert_array_equal(np.asarray(got.kind), np.asarray(ref.kind))
    np.testing.assert_array_equal(np.asarray(got.prim), np.asarray(ref.prim))
    np.testing.assert_allclose(np.asarray(got.t), np.asarray(ref.t), rtol=1e-6)
    hit = np.asarray(ref.kind) >= 0
    assert 0.3 < hit.mean() <= 1.0 and len(set(np.asarray(ref.prim)[hit].tolist())) >= 5


def test_pallas_kernel_refuses_meshes(tmp_path):
    from jaxpt.io.obj import icosphere, write_obj

    write_obj(tmp_path / "ball.obj", icosphere(1))
    obj = "\nOBJECT 7\nmesh ball.obj\nmaterial 0\nframe 0\nTRANS 0 3 0\nROTAT 0 0 0\nSCALE 1 1 1\n"
    sc = build_scene(parse_scene(box_scene(extra_objects=obj), base_dir=tmp_path))
    o, d = _rays(8, seed=2)
    with pytest.raises(ValueError, match="meshes"):
        nearest_hit_pallas(sc, o, d, interpret=True)


def test_render_with_the_pallas_nearest_hit_is_the_xla_render():
    """``RenderSession(intersect="pallas")``: the kernel (in the interpreter here) serves the
    camera rays and NEE's shadow rays inside the pass; the image is the XLA render's bit for
    bit, on the box scene with rotated and stretched primitives (object-space tests) and NEE."""
    text = box_scene(res=(12, 12), extra_materials=TILTED[0], extra_objects=TILTED[1])
    sc = build_scene(parse_scene(text))
    imgs = {}
    for inter in ("xla", "pallas"):
        s = RenderSession(sc, spp=4, key=5, intersect=inter)
        on = inter == "pallas"
        assert (s.cfg.pallas is not None) == on and s.cfg.pallas_interpret == on
        for _ in s.passes():
            pass
        imgs[inter] = np.asarray(s.image())
    assert imgs["xla"].mean() > 0.05
    np.testing.assert_array_equal(imgs["pallas"], imgs["xla"])
    # a scene value changed: a new program, with the new value baked in
    assert RenderSession(sc, spp=4, intersect="pallas").cfg == s.cfg
    spheres = dataclasses.replace(sc.spheres, to_object=sc.spheres.to_object + 0.5)
    moved = dataclasses.replace(sc, spheres=spheres)
    assert RenderSession(moved, spp=4, intersect="pallas").cfg != s.cfg


def test_pallas_intersect_refusals(tmp_path):
    with pytest.raises(ValueError, match="unknown intersect"):
        RenderSession(build_scene(parse_scene(box_scene())), spp=1, intersect="cuda")
    with jax.enable_x64(True):
        f64 = build_scene(parse_scene(box_scene()), dtype=np.float64)
        assert f64.camera.eye.dtype == np.float64
        with pytest.raises(ValueError, match="float32"):
            RenderSession(f64, spp=1, intersect="pallas")
