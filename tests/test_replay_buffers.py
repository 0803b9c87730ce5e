"""Path replay from the image's own sample radiances and without them.

Reverse mode hands the image's pass buffers to path replay while they fit
``jaxpt.integrator.replay.BUFFER_BYTES``; past that cap the replay renders each pass's radiances
again. Both start the same paths from the same totals, so the gradients agree to float
rounding, and a sample the film guard drops (non-finite) gets no derivative in either.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jaxpt.integrator.replay as replay_module
from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.io.scene_file import parse_scene
from jaxpt.params import parameters, replace_parameters
from jaxpt.render import render


def test_replay_with_and_without_the_image_buffers_agree(monkeypatch):
    """Two passes (2 spp of 1 per pass), DEPTH 16: buffers kept (default) and the cap at 0."""
    scene = build_scene(parse_scene(box_scene(res=(6, 6), depth=16)))
    p0 = {n: parameters(scene)[n] for n in ("material.0.rgb", "material.1.emittance")}
    weights = jnp.linspace(0.5, 1.5, 6 * 6 * 3).reshape(6, 6, 3)

    def loss(values):
        return jnp.sum(weights * render(replace_parameters(scene, values), spp=2, key=9, spp_per_pass=1))

    rendered = []  # the replay's own renders of the radiances, as traced

    def counting_run_pass(*args):
        rendered.append(1)
        return run_pass(*args)

    run_pass = replay_module.run_pass
    monkeypatch.setattr(replay_module, "run_pass", counting_run_pass)
    kept = jax.grad(loss)(p0)
    assert not rendered
    monkeypatch.setattr(replay_module, "BUFFER_BYTES", 0)
    again = jax.grad(loss)(p0)
    assert rendered
    for n in p0:
        assert float(jnp.max(jnp.abs(kept[n]))) > 0, n
        np.testing.assert_allclose(np.asarray(kept[n]), np.asarray(again[n]), rtol=1e-5, err_msg=n)
