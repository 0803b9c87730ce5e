"""Camera rays: pinhole and thin lens (concentric disk), as the format's camera frame says."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import sampling
from .vecmath import normalize


def pinhole_direction(cam, sx, sy):
    """Unnormalised pinhole direction through film point (sx, sy) in [-1,1]^2; its component
    along VIEW is exactly 1."""
    tan_y = jnp.tan(jnp.deg2rad(cam.fovy))
    tan_x = tan_y * (cam.width / cam.height)
    return cam.forward + (sx * tan_x) * cam.right + (sy * tan_y) * cam.up


def generate_ray(cam, x, y, u_lens, thin_lens: bool):
    """World ray (origin, unit direction) for film pixel coordinates (x, y).

    Args:
      cam: Camera; x, y: film position in pixels (x right, y down); u_lens: (2,) uniforms.
      thin_lens: static; when False no lens code is traced.
    """
    sx = -1.0 + 2.0 * x / cam.width
    sy = 1.0 - 2.0 * y / cam.height
    d = pinhole_direction(cam, sx, sy)
    if not thin_lens:
        return cam.eye, normalize(d)
    return _thin_lens(cam, d, u_lens)


@jax.named_scope("thin_lens")
def _thin_lens(cam, d, u_lens):
    """Modify ray for depth of field: start on the lens, pass through the focal-plane point."""
    lens = sampling.concentric_disk(u_lens).astype(d.dtype) * cam.aperture
    o = cam.eye + lens[0] * cam.right + lens[1] * cam.up
    focus = cam.eye + cam.focus_distance * d
    return o, normalize(focus - o)
