"""Reverse mode by path replay (jaxpt.integrator.replay) against forward mode on the same key.

Path replay and forward mode trace the same paths with the same random numbers, so the
gradient of a weighted image sum must equal the forward-mode columns contracted with the same
weights, to float rounding (a relative 1e-4 of the largest derivative: the replay's
``L - L_so_far`` differences carry cancellation of that order). The finite-difference checks
of every family are in tests/test_param_grad.py (whose reverse-mode check runs the replay
too); here: a scene with every lobe the replay covers (diffuse, Phong, mirror, glass pick,
emission) and a medium, a tent filter (samples spread over pixels), the lane-order variants,
and the batched transforms (jax.jacrev, jax.vmap of jax.grad).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import box_scene, scene_object
from jaxpt.build import build_scene
from jaxpt.params import parameters, replace_parameters
from jaxpt.render import render
from test_param_grad import GLOSSY_2
from jaxpt.io.scene_file import parse_scene

MATERIALS = GLOSSY_2 + """
MATERIAL 3
RGB 0.2 0.2 0.2
SPECRGB 0.8 0.9 1
REFL 0.7

MATERIAL 4
RGB 0.5 0.6 0.7
REFR 0.6
REFRIOR 1

MATERIAL 5
RGB 1 1 1
REFR 0
SCATTER 1
ABSCOEFF 0.05 0.1 0.2
RSCTCOEFF 0.3
"""
OBJECTS = (scene_object(7, "sphere", 2, "-2.5 2.5 0", "3 3 3")
           + scene_object(8, "sphere", 3, "2.5 2.5 -1", "3 3 3")
           + scene_object(9, "sphere", 4, "-2 7 1", "3 3 3")
           + scene_object(10, "cube", 5, "2 6.5 1", "3 3 3", "0 30 0"))
NAMES = ("material.0.rgb", "material.1.emittance", "material.2.specx", "material.2.specrgb",
         "material.2.refl", "material.3.refl", "material.3.specrgb", "material.4.refr",
         "material.5.abscoeff", "material.5.rsctcoeff")


@pytest.fixture(scope="module")
def scene():
    return build_scene(parse_scene(box_scene(res=(10, 10), depth=16, wall_rgb="0.7 0.7 0.7",
                                             extra_materials=MATERIALS, extra_objects=OBJECTS)))


def _loss(scene, spp, **kw):
    weights = jnp.linspace(0.5, 1.5, 10 * 10 * 3).reshape(10, 10, 3)

    def f(values):
        return jnp.sum(weights * render(replace_parameters(scene, values), spp=spp, key=5, **kw))
    return f


def _assert_same(grad, jac_fwd):
    scale = max(float(jnp.max(jnp.abs(v))) for v in jac_fwd.values())
    for n in grad:
        np.testing.assert_allclose(np.asarray(grad[n]), np.asarray(jac_fwd[n]), rtol=1e-4,
                                   atol=1e-4 * scale, err_msg=n)


@pytest.fixture(scope="module")
def forward_columns(scene):
    """The forward-mode derivatives of the weighted image sum (tent filter, 8 spp) with
    respect to every covered family, and the values they are taken at."""
    p0 = parameters(scene)
    values = {n: p0[n] for n in NAMES}
    return values, jax.jacfwd(_loss(scene, 8, filter="tent"))(values)


def test_replay_equals_forward_mode_for_every_covered_family(scene, forward_columns):
    """Every family path replay covers, in one scene, tent filter (the lobes, the Fresnel-free
    glass pick of REFR, emission and the medium's coefficients); the derivatives are non-zero."""
    values, fwd = forward_columns
    grad = jax.grad(_loss(scene, 8, filter="tent"))(values)
    _assert_same(grad, fwd)
    for n in NAMES:
        assert float(jnp.max(jnp.abs(grad[n]))) > 0, n


def test_replay_follows_the_lane_order_variants(scene, forward_columns):
    """The replay traces with regeneration whatever the image's variant (here masking with a
    stable partition of the lanes): keys follow samples, so the gradient of an image rendered
    with the compacting variant is forward mode's of the same samples."""
    values, fwd = forward_columns
    _assert_same(jax.grad(_loss(scene, 8, filter="tent", variant="compact"))(values), fwd)


def test_batched_transforms_of_reverse_mode():
    """jax.jacrev (a batch of cotangents through the replay) equals jax.jacfwd, and
    jax.vmap of jax.grad over two parameter values equals two separate gradients."""
    scene = build_scene(parse_scene(box_scene(res=(4, 4), depth=16)))
    e0 = parameters(scene)["material.1.emittance"]

    def img(e):
        return render(replace_parameters(scene, {"material.1.emittance": e}), spp=2, key=3)[::2, ::2].ravel()

    np.testing.assert_allclose(np.asarray(jax.jacrev(img)(e0)), np.asarray(jax.jacfwd(img)(e0)),
                               rtol=1e-4, atol=1e-6)
    es = jnp.stack([e0, 2 * e0])
    batched = jax.vmap(jax.grad(lambda e: img(e).sum()))(es)
    one_by_one = jnp.stack([jax.grad(lambda e: img(e).sum())(x) for x in es])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(one_by_one), rtol=1e-4)
