"""Fusion fences (jaxpt.kernels.fusion) and the CPU compile options: exact values, the same images with
fences on and off, and the defaults."""

from __future__ import annotations

import importlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import box_scene

from jaxpt.build import build_scene
from jaxpt.kernels.fusion import fence, fences, traced_one
from jaxpt.integrator.passes import compiler_options
from jaxpt.render import RenderSession, render
from jaxpt.io.scene_file import parse_scene

passes_mod = importlib.import_module("jaxpt.integrator.passes")
ROOT = Path(__file__).resolve().parent.parent


def _fenced(tree, k=3):
    def f(t, kk):
        with fences(traced_one(kk, jnp.float32)):
            return fence(t)
    return jax.jit(f)(tree, np.int32(k))


def test_fence_is_the_identity_outside_fences():
    x = jnp.arange(4.0)
    assert fence(x) is x
    with fences(None):
        assert fence(x) is x


def test_fence_keeps_every_value_bit_for_bit():
    """Floats (signed zeros, subnormals, infinities, NaN, the largest finite), int32 and uint32
    over their whole range, booleans: the same bits back (nothing is computed on them)."""
    rng = np.random.default_rng(0)
    normal = np.array([0.0, -0.0, 1.17549435e-38, -2.5e-30, 1.5, -7.0, 3.4028235e38, np.inf, -np.inf,
                       np.nan, 1e-45, -1e-40], np.float32)
    i32 = np.concatenate([np.array([np.iinfo(np.int32).min, -65537, -65536, -1, 0, 1, 65535, 65536,
                                    np.iinfo(np.int32).max], np.int32),
                          rng.integers(np.iinfo(np.int32).min, np.iinfo(np.int32).max, 4096, dtype=np.int32)])
    u32 = np.concatenate([np.array([0, 1, 65535, 65536, 2**31, 2**32 - 1], np.uint32),
                          rng.integers(0, 2**32, 4096, dtype=np.uint32)])
    flags = rng.random(64) < 0.5
    out = _fenced({"f": normal, "i": i32, "u": u32, "b": flags, "f64": normal.astype(np.float64)})
    assert np.array_equal(np.asarray(out["f"]).view(np.uint32), normal.view(np.uint32))
    assert np.asarray(out["i"]).dtype == np.int32 and np.array_equal(np.asarray(out["i"]), i32)
    assert np.asarray(out["u"]).dtype == np.uint32 and np.array_equal(np.asarray(out["u"]), u32)
    assert np.asarray(out["b"]).dtype == np.bool_ and np.array_equal(np.asarray(out["b"]), flags)
    # (float64 arrays are float32 unless x64 is on; either way the values survive)
    assert np.array_equal(np.asarray(out["f64"]).astype(np.float32).view(np.uint32), normal.view(np.uint32))


def test_traced_one_is_not_a_constant():
    """The fence's predicate must stay a runtime value: a folded one would let XLA drop the
    conditional, and with it the fence."""
    def f(a, k):
        with fences(traced_one(k, jnp.float32)):
            return fence(a) * 2.0
    hlo = jax.jit(f).lower(jnp.ones(8), np.int32(1)).compile().as_text()
    assert " conditional(" in hlo


_SPHERES = ("\nMATERIAL 2\nREFR 1\nREFRIOR 1.5\n\nMATERIAL 3\nREFL 1\nRGB 0.9 0.9 0.9\n",
            "\nOBJECT 7\nsphere\nmaterial 2\nframe 0\nTRANS -1.5 2 0\nROTAT 0 0 0\nSCALE 2 2 2\n"
            "\nOBJECT 8\nsphere\nmaterial 3\nframe 0\nTRANS 1.5 2 0\nROTAT 0 0 0\nSCALE 2 2 2\n")


def _same_up_to_rounding(a, b):
    """Fences move fusion boundaries, and with them where XLA contracts multiply-adds: the
    images agree to float rounding (bit for bit in most configurations measured; a few pixels
    differ by an ulp with rng="hash" and solid-angle sampling). A fence that lost a value
    (an index, a flag) would change paths and show as large differences."""
    np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-7)
    assert a.mean() > 0


@pytest.mark.parametrize("kw", [dict(), dict(rng="hash", light_sampling="solid_angle", variant="sort")],
                         ids=["default", "hash-solid_angle-sort"])
def test_fences_keep_the_image(kw):
    sc = build_scene(parse_scene(box_scene(res=(12, 10), spp=3, extra_materials=_SPHERES[0],
                                           extra_objects=_SPHERES[1])))
    _same_up_to_rounding(render(sc, spp=3, key=5, fences=True, **kw),
                         render(sc, spp=3, key=5, fences=False, **kw))


@pytest.mark.parametrize("name", ["mesh.txt", "medium.txt"])
def test_fences_keep_mesh_and_medium_images(name):
    from jaxpt import load_scene

    sc = build_scene(load_scene(ROOT / "scenes" / name).with_camera(width=10, height=8))
    _same_up_to_rounding(render(sc, spp=2, key=1, fences=True), render(sc, spp=2, key=1, fences=False))


def test_fences_default_on_the_cpu():
    sc = build_scene(parse_scene(box_scene(res=(4, 4), spp=1)))
    assert jax.devices()[0].platform == "cpu"
    assert RenderSession(sc, spp=1).cfg.fences is True
    assert RenderSession(sc, spp=1, fences=False).cfg.fences is False


def test_compiler_options(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert compiler_options("gpu") is None and compiler_options("tpu") is None
    monkeypatch.setattr(passes_mod, "_cpu_has_avx512", lambda: True)
    assert compiler_options("cpu") == {"xla_cpu_prefer_vector_width": 512}
    monkeypatch.setattr(passes_mod, "_cpu_has_avx512", lambda: False)
    assert compiler_options("cpu") is None
    monkeypatch.setattr(passes_mod, "_cpu_has_avx512", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_prefer_vector_width=256")
    assert compiler_options("cpu") is None  # the user's choice stands


def test_fences_survive_in_the_pass_program():
    """Each fence is a conditional XLA could drop only by folding its predicate; in the
    seed-like pass program they stay (23 with fences, none without). A future XLA
    that folded them would make fences a no-op: this test says so."""
    import re

    sc = build_scene(parse_scene(box_scene(res=(8, 8), spp=1, extra_materials=_SPHERES[0],
                                           extra_objects=_SPHERES[1])))
    counts = []
    for on in (False, True):
        s = RenderSession(sc, spp=1, fences=on)
        s.compile()  # with the session's compiler options, as a render compiles it
        txt = s._compiled.as_text()
        counts.append(len(re.findall(r" conditional\(", txt)))
    assert counts[0] == 0 and counts[1] >= 20, counts
