"""Derivatives of images with respect to camera parameters, by forward-mode AD (every other
scene parameter: :func:`jaxpt.parameters` and ``jax.jvp`` / ``jax.grad`` through
:func:`jaxpt.render`).

``focus_gradient`` and ``fovy_gradient`` return (image, d image / d parameter) from one
``jax.jvp`` through :func:`jaxpt.render`. With ``gradient="exact"`` (the default, render's
``gradient=``) the parameter moves film positions, not rays, so the derivative includes the
visibility changes at silhouettes; ``gradient="naive"`` differentiates each camera ray, as a
plain autodiff renderer would, and misses them (``method=`` is the former name of
``gradient=``). See docs/GRADIENTS.md.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import options
from .render import render
from .scene import Scene



def with_camera(scene: Scene, **values) -> Scene:
    """A copy of ``scene`` whose camera fields (``focus_distance``, ``fovy``, ...) are replaced."""
    cam = scene.camera
    vals = {k: jnp.asarray(v, getattr(cam, k).dtype) for k, v in values.items()}
    return dataclasses.replace(scene, camera=dataclasses.replace(cam, **vals))


def camera_gradient(scene: Scene, wrt: options.Wrt, *, spp: int, key=0, filter: options.Filter = "tent",
                    gradient: options.Gradient = "exact", **render_kw):
    """(image, d image / d wrt) as float32 numpy arrays (H, W, 3).

    Args:
      wrt: 'focus_distance' or 'fovy' (degrees); 'focal' (the file's FOCAL) is a deprecated
        name of 'focus_distance'.
      gradient: as render's: 'exact' (film reparametrisation; needs filter 'tent' or
        'gaussian') or 'naive'; ``method=`` is its deprecated former name.
      render_kw: passed to :func:`jaxpt.render` (depth, nee, ...).
    """
    if "method" in render_kw:  # the former name of gradient=
        gradient = options.renamed(render_kw, ("method",), "camera_gradient").pop("gradient")
    options.check("wrt", wrt)
    options.check("gradient", gradient)
    if wrt == "focal":
        warnings.warn("camera_gradient: wrt='focal' is deprecated; use wrt='focus_distance'",
                      DeprecationWarning, stacklevel=2)
    field = "focus_distance" if wrt == "focal" else wrt
    if field == "focus_distance" and not scene.features.thin_lens:
        warnings.warn("the scene is a pinhole camera (APERTURE 0 or FOCAL 0): the image does not depend "
                      "on the focus distance, so its derivative is exactly 0", stacklevel=3)
    x0 = getattr(scene.camera, field)

    def f(x):
        return render(with_camera(scene, **{field: x}), spp=spp, key=key, filter=filter,
                      gradient=gradient, **render_kw)

    img, d_img = jax.jvp(f, (x0,), (jnp.ones_like(x0),))
    return np.asarray(img, np.float32), np.asarray(d_img, np.float32)


def focus_gradient(scene: Scene, *, spp: int, key=0, filter: options.Filter = "tent",
                   gradient: options.Gradient = "exact", **render_kw):
    """(image, d image / d focus_distance); see :func:`camera_gradient`."""
    return camera_gradient(scene, "focus_distance", spp=spp, key=key, filter=filter, gradient=gradient,
                           **render_kw)


def fovy_gradient(scene: Scene, *, spp: int, key=0, filter: options.Filter = "tent",
                  gradient: options.Gradient = "exact", **render_kw):
    """(image, d image / d fovy in degrees); see :func:`camera_gradient`."""
    return camera_gradient(scene, "fovy", spp=spp, key=key, filter=filter, gradient=gradient, **render_kw)
