"""Meshes in the renderer: a mesh cube equals the cube primitive, a fine mesh sphere is close
to the sphere primitive, emissive meshes under NEE, bad meshes as scene errors, and scenes
without meshes compile no mesh code.

The statistical tests render with a pool of ``PLAIN_POOL`` lanes, under ``bvh._COMPACT_FROM``:
the plain traversal loop, one loop body to compile (9 s against 23 s for the compacted one on
the test machine). The compacted traversal, the CPU renders' default, is checked against the
plain one bit for bit in ``test_mesh_scene_idle_lanes_and_pool_size_keep_the_bits`` (and ray by
ray in test_bvh.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from conftest import box_scene
from jaxpt.kernels import embree
from jaxpt.kernels import bvh
from jaxpt.build import build_scene
from jaxpt.errors import SceneError
from jaxpt.metrics import block_means
from jaxpt.io.obj import box_mesh, icosphere, write_obj
from jaxpt.render import render as jaxpt_render
from jaxpt.io.scene_file import parse_scene

OBJ_MAT = "\nMATERIAL 2\nRGB 0.8 0.7 0.2\n"
XFORM = "TRANS 0.5 2.5 -1\nROTAT 20 35 10\nSCALE 3 2 2.5\n"
PLAIN_POOL = 4096
assert PLAIN_POOL < bvh._COMPACT_FROM


def render(scene, **kw):
    """``jaxpt.render`` on the plain traversal (a pool of PLAIN_POOL lanes) unless told."""
    kw.setdefault("pool_size", PLAIN_POOL)
    return jaxpt_render(scene, **kw)


def _scene(tmp_path, shape_line, mats=OBJ_MAT, res=(24, 24), material=2, xform=XFORM):
    obj = f"\nOBJECT 7\n{shape_line}\nmaterial {material}\nframe 0\n{xform}"
    text = box_scene(res=res, spp=8, extra_materials=mats, extra_objects=obj)
    return build_scene(parse_scene(text, base_dir=tmp_path))


def _same_image_stat(make_a, make_b, b=4):
    """Ratio of squared block differences between two estimators to their two-seed noise
    estimate: ~1 when both estimate the same image (F-distributed)."""
    a1, a2, b1, b2 = make_a(1), make_a(2), make_b(1), make_b(2)
    d = block_means((a1 + a2) / 2 - (b1 + b2) / 2, b)
    noise = (block_means(a1 - a2, b) ** 2 + block_means(b1 - b2, b) ** 2) / 4
    return float(np.sum(d**2) / np.sum(noise)), d.size


def test_mesh_cube_matches_cube_primitive(tmp_path):
    """The 12-triangle unit box under a rotated, non-uniformly scaled transform renders as the
    cube primitive: block statistic below the F(n, n) 99.9% quantile."""
    write_obj(tmp_path / "box.obj", box_mesh())
    prim = _scene(tmp_path, "cube")
    mesh = _scene(tmp_path, "mesh box.obj")
    assert "mesh" in mesh.features.kinds and mesh.features.kinds.count("cube") == 1
    t, n = _same_image_stat(lambda s: render(prim, spp=16, key=s), lambda s: render(mesh, spp=16, key=s))
    assert t < stats.f.ppf(0.999, n, n), t


def test_legacy_bare_obj_line(tmp_path):
    write_obj(tmp_path / "box.obj", box_mesh())
    sc = _scene(tmp_path, "box.obj")
    assert "mesh" in sc.features.kinds


def test_fine_mesh_sphere_close_to_sphere_primitive(tmp_path):
    """A 5120-triangle icosphere with vertex normals (radius 0.5) against the sphere primitive:
    block means (6x6 px) agree within 4% plus 4 noise standard errors; the faceted silhouette
    is the only systematic difference (about 0.1% of the radius)."""
    write_obj(tmp_path / "ico.obj", icosphere(4, radius=0.5))
    xf = "TRANS 0 3 0\nROTAT 0 0 0\nSCALE 5 5 5\n"
    prim = _scene(tmp_path, "sphere", xform=xf)
    mesh = _scene(tmp_path, "mesh ico.obj", xform=xf)
    assert mesh.meshes.normals is not None
    a = [render(prim, spp=16, key=s) for s in (1, 2)]
    b = [render(mesh, spp=16, key=s) for s in (1, 2)]
    d = block_means((a[0] + a[1]) / 2 - (b[0] + b[1]) / 2, 6)
    se = np.sqrt((block_means(a[0] - a[1], 6) ** 2 + block_means(b[0] - b[1], 6) ** 2) / 4)
    ref = block_means((a[0] + a[1]) / 2, 6)
    assert np.all(np.abs(d) < 0.04 * np.abs(ref) + 4 * se.mean()), np.abs(d).max()


@pytest.mark.parametrize("material", ["glass", "mirror"])
def test_every_material_works_on_meshes(tmp_path, material):
    """A mesh box of glass or mirror renders like the same cube primitive (block statistic)."""
    mats = {"glass": "\nMATERIAL 2\nREFR 1\nREFRIOR 1.5\n", "mirror": "\nMATERIAL 2\nREFL 1\n"}[material]
    write_obj(tmp_path / "box.obj", box_mesh())
    prim = _scene(tmp_path, "cube", mats=mats, res=(16, 16))
    mesh = _scene(tmp_path, "mesh box.obj", mats=mats, res=(16, 16))
    t, n = _same_image_stat(lambda s: render(prim, spp=16, key=s), lambda s: render(mesh, spp=16, key=s))
    assert t < stats.f.ppf(0.999, n, n), t


def test_emissive_mesh_nee_on_and_off_agree(tmp_path):
    """An emissive icosphere (the only light) is sampled by triangle area under NEE; NEE on
    and off estimate the same image (block statistic) and NEE is less noisy."""
    write_obj(tmp_path / "ico.obj", icosphere(2, radius=0.5))
    mats = "\nMATERIAL 2\nRGB 1 0.9 0.8\nEMITTANCE 8\n"
    text = box_scene(res=(16, 16), spp=8, light=False, extra_materials=mats,
                     extra_objects="\nOBJECT 6\nmesh ico.obj\nmaterial 2\nframe 0\nTRANS 1 6 -1\n"
                                   "ROTAT 0 0 0\nSCALE 2 2 2\n")
    sc = build_scene(parse_scene(text, base_dir=tmp_path))
    assert sc.features.emitters == ("mesh",)
    t, n = _same_image_stat(lambda s: render(sc, spp=32, key=s, nee=True),
                            lambda s: render(sc, spp=32, key=s, nee=False))
    assert t < stats.f.ppf(0.999, n, n), t
    a, b = render(sc, spp=32, key=1, nee=True), render(sc, spp=32, key=2, nee=True)
    c, d = render(sc, spp=32, key=1, nee=False), render(sc, spp=32, key=2, nee=False)
    assert np.mean((a - b) ** 2) < np.mean((c - d) ** 2)


def test_bad_mesh_is_scene_error(tmp_path):
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    text = box_scene(res=(4, 4), extra_materials=OBJ_MAT,
                     extra_objects="\nOBJECT 7\nmesh empty.obj\nmaterial 2\nframe 0\n")
    desc = parse_scene(text, base_dir=tmp_path, source="s.txt")
    with pytest.raises(SceneError) as e:
        build_scene(desc)
    msg = str(e.value)
    line = text.splitlines().index("mesh empty.obj") + 1
    assert msg.startswith(f"s.txt:{line}:") and "empty.obj" in msg


def test_mesh_scene_idle_lanes_and_pool_size_keep_the_bits(tmp_path, monkeypatch):
    """A pass with fewer samples than the pool has idle lanes (they skip the BVH, see
    ``jaxpt.kernels.bvh._start``), and paths that ended skip their shadow rays: the image is the
    same, bit for bit, as with a pool smaller than the pass, and with the mask variant. The
    small pool runs the compacted traversal (the CPU default from 8192 lanes, here from 64
    with two shrinks, which compiles in less time; test_bvh.py checks every stage ray by
    ray), so the compacted and the plain traversal render the same image too. (The XLA BVH's
    traversal: Embree's, the CPU default where it is installed, is tests/test_embree.py's.)"""
    monkeypatch.setattr(embree, "MODE", "off")
    write_obj(tmp_path / "ball.obj", icosphere(2, radius=1.0))
    sc = _scene(tmp_path, "mesh ball.obj", res=(12, 10),
                xform="TRANS 0 2.5 0\nROTAT 0 0 0\nSCALE 1.5 1.5 1.5\n")
    a = render(sc, spp=2, key=3, pool_size=4096, spp_per_pass=8)  # 240 samples, 960 lanes
    c = render(sc, spp=2, key=3, pool_size=4096, spp_per_pass=8, variant="mask")
    monkeypatch.setattr(bvh, "_COMPACT_FROM", 64)
    monkeypatch.setattr(bvh, "_MAX_STAGES", 2)
    batched, traced = bvh._nearest_batched, []
    monkeypatch.setattr(bvh, "_nearest_batched",
                        lambda *a, **k: traced.append(a[2].shape) or batched(*a, **k))
    b = render(sc, spp=2, key=3, pool_size=97, spp_per_pass=8)  # 128 lanes: 128, 32
    assert traced and all(shape == (128, 3) for shape in traced)  # primary and shadow rays
    assert np.array_equal(a, b) and np.array_equal(a, c)
    assert np.all(np.isfinite(a)) and a.mean() > 0


def test_four_wide_layout_renders_the_same_image(tmp_path, monkeypatch):
    """The 4-wide BVH layout (the default on a GPU) renders what the binary one does: the same
    nearest hits, so the same paths, up to float rounding in t. (The binary layout's render has
    the configuration of the idle-lanes test's first one, 8 spp per pass on the plain
    traversal: one program for both tests.)"""
    write_obj(tmp_path / "ball.obj", icosphere(2, radius=1.0))
    monkeypatch.setattr(embree, "MODE", "off")  # the XLA BVH's layouts
    imgs = []
    for width in (2, 4):
        monkeypatch.setattr(bvh, "WIDTH", width)
        sc = _scene(tmp_path, "mesh ball.obj", res=(12, 10))
        assert sc.meshes.nodes.width == width
        imgs.append(render(sc, spp=4, key=5, pool_size=4096, spp_per_pass=8))
    np.testing.assert_allclose(imgs[0], imgs[1], rtol=1e-4, atol=1e-5)
