"""Derivatives with respect to scene parameters (jaxpt.parameters): forward mode against central
finite differences with common random numbers at DEPTH 16 with Russian roulette active, reverse
mode against forward mode (every family, same key), reverse mode's peak memory, and the
parameter API's names, shapes and errors.

The finite-difference checks are statistical. For each of K independent keys, a parameter's
forward-mode derivative of five block means (the image and its 3 x 3 blocks) and the
central difference on the same key give a difference D_k; under an unbiased derivative the
D_k have mean 0 up to the difference quotient's O(h^2) bias, and the t statistic of their
mean over the keys is Student-t with K - 1 degrees of freedom. Each block fails at a
two-sided level of 1e-4, so a correct derivative fails a family's ten blocks with
probability below 1e-3 (Bonferroni) and the module's families together below 2e-2. Each
family also asserts that its derivative is resolved: the sum over the blocks of
(mean / standard error)^2 exceeds 60, which ten blocks of a zero-mean derivative (t with 7
degrees of freedom each) exceed with probability about 3e-3 (simulated); so a derivative
that is lost (exactly 0, as the IOR's was) cannot pass by being small.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from conftest import box_scene, scene_object
from jaxpt.build import build_scene
from jaxpt.params import parameters, replace_parameters
from jaxpt.render import render
from jaxpt.io.scene_file import parse_scene

K = 8  # independent keys per check
LEVEL = 1e-4  # two-sided level of each block's t test
RESOLVED = 60.0  # the sum over blocks of (mean / standard error)^2 a derivative must exceed

GLOSSY_2 = """
MATERIAL 2
RGB 0.6 0.3 0.2
SPECX 30
SPECRGB 0.9 0.8 0.7
REFL 0.5
"""
SPHERES = GLOSSY_2 + """
MATERIAL 3
RGB 0 0 0
SPECRGB 1 1 1
REFR 1
REFRIOR 1.5

MATERIAL 4
RGB 0.5 0.6 0.7
REFR 0.7
"""
SPHERE_OBJECTS = """
OBJECT 7
sphere
material 2
frame 0
TRANS -2.5 2.5 0
ROTAT 0 0 0
SCALE 3 3 3

OBJECT 8
cube
material 3
frame 0
TRANS 1.5 4 4
ROTAT 20 35 0
SCALE 3 3 3

OBJECT 9
sphere
material 4
frame 0
TRANS -2 7 1
ROTAT 0 0 0
SCALE 3 3 3
"""
MEDIUM = """
MATERIAL 2
RGB 1 1 1
REFR 0
SCATTER 1
ABSCOEFF 0.05 0.1 0.2
RSCTCOEFF 0.3
"""
MEDIUM_OBJECT = """
OBJECT 7
cube
material 2
frame 0
TRANS 0 4 0
ROTAT 0 30 0
SCALE 5 5 5
"""


def surface_scene():
    """The closed box (walls RGB 0.7) with a diffuse+glossy sphere, a glass block near the
    camera and a diffuse sphere that lets 70% through (REFR 0.7, index-matched): every surface
    family in one scene."""
    return build_scene(parse_scene(box_scene(res=(12, 12), depth=16, wall_rgb="0.7 0.7 0.7",
                                             extra_materials=SPHERES, extra_objects=SPHERE_OBJECTS)))


def medium_scene():
    """The closed box with a scattering, absorbing fog cube behind an index-matched boundary."""
    return build_scene(parse_scene(box_scene(res=(12, 12), depth=16, wall_rgb="0.7 0.7 0.7",
                                             extra_materials=MEDIUM, extra_objects=MEDIUM_OBJECT)))


def camera_scene():
    """The closed box with a sphere, seen through a thin lens out of focus (silhouettes move
    with every camera value)."""
    mats = "\nMATERIAL 2\nRGB 0.9 0.9 0.9\n"
    objs = "\nOBJECT 7\nsphere\nmaterial 2\nframe 0\nTRANS -1 4 2\nROTAT 0 0 0\nSCALE 3 3 3\n"
    return build_scene(parse_scene(box_scene(res=(12, 12), depth=16, wall_rgb="0.7 0.7 0.7",
                                             extra_materials=mats, extra_objects=objs,
                                             camera_extra="FOCAL 3\nAPERTURE 1.2\n")))


def block_means(img):
    """The image mean and the means of its 3 x 3 blocks."""
    h, w = img.shape[0] // 3, img.shape[1] // 3
    blocks = img[:3 * h, :3 * w].reshape(3, h, 3, w, 3).mean(axis=(1, 3, 4)).ravel()
    return jnp.concatenate([img.mean()[None], blocks])


def _render_fn(scene, spp, filter, gradient="exact"):
    def f(values, key):
        return block_means(render(replace_parameters(scene, values), spp=spp, key=key, filter=filter,
                                  gradient=gradient))
    return f


def directional(jac, shape):
    """The derivative along all-ones (a colour's three channels moved together)."""
    return jac.reshape(jac.shape[0], -1).sum(axis=1) if shape else jac


def check_against_fd(scene, steps, *, spp, filter="box", seed0=0, gradient="exact"):
    """Forward-mode derivatives of every parameter in ``steps`` (name -> h) against central
    differences on the same keys; returns {name: (mean AD, mean FD)} after asserting."""
    p0 = parameters(scene)
    values = {n: p0[n] for n in steps}
    f = _render_fn(scene, spp, filter, gradient)
    ad = {n: [] for n in steps}
    fd = {n: [] for n in steps}
    for k in range(K):
        key = seed0 + 1000 * k
        jac = jax.jacfwd(f)(values, key)
        for n, h in steps.items():
            ad[n].append(np.asarray(directional(jac[n], values[n].shape)))
            up = dict(values, **{n: values[n] + h})
            dn = dict(values, **{n: values[n] - h})
            fd[n].append((np.asarray(f(up, key)) - np.asarray(f(dn, key))) / (2 * h))
        if k == 0:  # reverse mode on the same key: the same derivative columns
            weights = jnp.linspace(1.0, 2.0, 10)
            grad = jax.grad(lambda v, w=weights, kk=key: jnp.dot(w, f(v, kk)))(values)
            for n in steps:
                fwd = jnp.tensordot(weights, jac[n], axes=1)
                # (path replay's L - L_so_far differences round to about 1e-5 relative)
                np.testing.assert_allclose(np.asarray(grad[n]), np.asarray(fwd), rtol=1e-4, atol=1e-7,
                                           err_msg=n)
    q = stats.t.ppf(1 - LEVEL / 2, K - 1)
    out = {}
    for n in steps:
        a, b = np.array(ad[n]), np.array(fd[n])
        d = a - b
        se = d.std(axis=0, ddof=1) / np.sqrt(K)
        t = np.abs(d.mean(axis=0)) / np.maximum(se, 1e-12)
        assert np.all(t < q), (n, t, q, a.mean(0), b.mean(0))
        z = np.abs(a.mean(axis=0)) / np.maximum(a.std(axis=0, ddof=1) / np.sqrt(K), 1e-12)
        assert np.sum(z**2) > RESOLVED, (n, z)
        out[n] = (a[:, 0].mean(), b[:, 0].mean())
    return out


def test_surface_parameter_derivatives_match_finite_differences():
    """RGB, SPECRGB, REFL, REFR and EMITTANCE at DEPTH 16 (roulette from 3). The wall colour's
    forward derivative was 1.44 against 3.26 by differences before the roulette probability
    was detached."""
    check_against_fd(surface_scene(), {
        "material.0.rgb": 0.02, "material.2.specrgb": 0.05, "material.2.refl": 0.05,
        "material.1.emittance": 0.5, "material.4.refr": 0.05}, spp=64)


def test_per_ray_ior_derivative_matches_finite_differences():
    """REFRIOR of the glass block by the per-ray derivative (gradient="naive"), where what the
    glass shows is continuous: Fresnel's split and the refracted direction (the derivative was
    exactly 0 before the Fresnel choice was detached). Its per-sample derivatives are
    heavy-tailed, hence 128 spp."""
    check_against_fd(surface_scene(), {"material.3.ior": 0.1}, spp=128, seed0=3, gradient="naive")


def glass_edge_scene():
    """The closed box with a tilted glass slab in front of a light on the back wall: the light's
    edges are seen through the slab and move with its IOR."""
    mats = ("\nMATERIAL 2\nRGB 0 0 0\nSPECRGB 1 1 1\nREFR 1\nREFRIOR 1.5\n"
            "\nMATERIAL 3\nRGB 1 1 1\nEMITTANCE 4\n")
    objs = (scene_object(7, "cube", 2, "0 5 3", "5 5 2.5", rotat="0 40 0")
            + scene_object(8, "cube", 3, "0.5 5.5 -4.9", "2.5 2.5 0.1"))
    return build_scene(parse_scene(box_scene(res=(12, 12), depth=16, wall_rgb="0.7 0.7 0.7",
                                             extra_materials=mats, extra_objects=objs)))


def test_ior_derivative_includes_the_edges_seen_through_the_glass():
    """REFRIOR's exact derivative (the default) where the glass shows a light's edges: a central
    difference of step IOR_STEP (of jaxpt.render) on the same key, in forward and reverse mode,
    against a central difference of twice that step. (The per-ray derivative, which misses the
    edges' motion, gives -0.11 +- 0.02 for the image mean here against -0.33 +- 0.03.)"""
    from jaxpt.render import IOR_STEP

    check_against_fd(glass_edge_scene(), {"material.2.ior": 2 * IOR_STEP}, spp=64, seed0=7)


def test_ior_derivative_is_zero_for_materials_that_do_not_refract():
    """The IOR of a material that does not refract is never read: its exact derivative is 0
    (no difference is rendered for it), the glass's is not."""
    sc = glass_edge_scene()
    p = parameters(sc)

    def f(v):
        return render(replace_parameters(sc, v), spp=1, key=0).mean()

    g = jax.grad(f)({"material.0.ior": p["material.0.ior"], "material.2.ior": p["material.2.ior"]})
    assert float(g["material.0.ior"]) == 0.0 and float(g["material.2.ior"]) != 0.0


MEMORY_SCRIPT = r"""
import resource, sys
sys.path.insert(0, sys.argv[1])
import jax, jax.numpy as jnp
from conftest import box_scene
from jaxpt import build_scene, parse_scene, parameters, render, replace_parameters
sc = build_scene(parse_scene(box_scene(res=(256, 256), depth=16)))
img = render(sc, spp=16, key=1)
primal = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
e = parameters(sc)["material.1.emittance"]
g = jax.grad(lambda x: render(replace_parameters(sc, {"material.1.emittance": x}), spp=16, key=1).mean())(e)
rev = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(primal, rev, float(g), float(img.mean()))
"""


def test_reverse_mode_peak_memory_is_bounded():
    """jax.grad at 256x256, 16 spp, DEPTH 16 (Russian roulette active): the process's peak
    resident memory stays within 2.5x of the primal render's (a taped while_loop or a scan over
    DEPTH would hold every segment's pool state)."""
    import subprocess
    import sys
    from pathlib import Path

    tests = str(Path(__file__).resolve().parent)
    out = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, tests], capture_output=True, text=True,
                         timeout=600, check=True).stdout.split()
    primal, rev, g = int(out[0]), int(out[1]), float(out[2])
    assert rev < 2.5 * primal, (primal, rev)
    assert g > 0  # the light's emittance brightens the image


def test_parameter_names_shapes_and_values():
    sc = surface_scene()
    p = parameters(sc)
    assert p["material.0.rgb"].shape == (3,) and p["material.2.specx"].shape == ()
    np.testing.assert_allclose(p["material.2.refl"], 0.5)
    np.testing.assert_allclose(p["material.3.ior"], 1.5)
    np.testing.assert_allclose(p["material.1.emittance"], 15.0)
    np.testing.assert_allclose(p["camera.fovy"], 30.0)
    assert "material.0.abscoeff" not in p  # not a medium
    pm = parameters(medium_scene())
    np.testing.assert_allclose(pm["material.2.abscoeff"], [0.05, 0.1, 0.2])
    np.testing.assert_allclose(pm["material.2.rsctcoeff"], 0.3)


@pytest.mark.parametrize("values, match", [
    ({"material.9.rgb": jnp.ones(3)}, "material.9.rgb"),
    ({"material.0.colour": 1.0}, "material.0.colour"),
    ({"camera.eye": jnp.zeros(3)}, "camera.eye"),
    ({"material.0.rgb": 1.0}, "expected shape \\(3,\\)"),
    ({"material.0.refl": jnp.ones(3)}, "material.0.refl"),
    ({"material.0.abscoeff": jnp.ones(3)}, "not a medium"),
    ({"material.2.refl": 1.5}, "outside \\[0, 1\\]"),
    ({"material.2.specx": 0.0}, "different lobes"),
    ({"camera.aperture": 0.5}, "pinhole"),
])
def test_bad_parameters_are_rejected_by_name(values, match):
    with pytest.raises(ValueError, match=match):
        replace_parameters(surface_scene(), values)


def test_replaced_values_render_as_the_edited_file():
    """REFL, REFR and EMITTANCE replaced in a built scene render (same key) as the scene built
    from the edited text: the lobe weights and light-selection probabilities follow, and a lobe
    the built scene lacked (the mirror of material 4, REFL 0 in the file) is compiled in."""
    text = box_scene(res=(8, 8), depth=6, extra_materials=SPHERES, extra_objects=SPHERE_OBJECTS)
    edited = text.replace("REFL 0.5", "REFL 0.25").replace("REFR 0.7", "REFR 0.6\nREFL 0.5").replace(
        "EMITTANCE 15", "EMITTANCE 40")
    built = build_scene(parse_scene(text))
    assert "mirror" not in built.features.lobes
    sc = replace_parameters(built, {
        "material.2.refl": 0.25, "material.4.refr": 0.6, "material.4.refl": 0.5,
        "material.1.emittance": 40.0})
    ref = build_scene(parse_scene(edited))
    assert sc.features == ref.features
    np.testing.assert_allclose(sc.materials.w_diffuse, ref.materials.w_diffuse, rtol=1e-6)
    np.testing.assert_allclose(sc.emitters.cdf, ref.emitters.cdf, rtol=1e-6)
    np.testing.assert_allclose(render(sc, spp=4, key=2), render(ref, spp=4, key=2), rtol=1e-4, atol=1e-5)


def test_geometry_derivatives_raise_instead_of_returning_zero():
    import dataclasses

    sc = surface_scene()

    def f(to_world):
        return render(dataclasses.replace(sc, spheres=dataclasses.replace(sc.spheres, to_world=to_world)),
                      spp=1, key=0).mean()

    with pytest.raises(ValueError, match="spheres.to_world"):
        jax.grad(f)(sc.spheres.to_world)


def test_render_under_jit():
    """jax.jit around render, as a user writes it, needs no derivative and raises nothing."""
    sc = camera_scene()
    img = jax.jit(lambda s: render(s, spp=1, key=0))(sc)
    np.testing.assert_allclose(np.asarray(img), render(sc, spp=1, key=0), rtol=1e-5, atol=1e-6)
    by_key = jax.jit(lambda k: render(sc, spp=1, key=k))  # a traced integer key: one program
    np.testing.assert_allclose(np.asarray(by_key(jnp.int32(7))), render(sc, spp=1, key=7),
                               rtol=1e-4, atol=1e-5)
