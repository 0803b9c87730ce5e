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


def generate_ray(cam, x, y, u_lens, thin_lens: bool, rim: bool = False):
    """World ray (origin, unit direction) for film pixel coordinates (x, y).

    Args:
      cam: Camera; x, y: film position in pixels (x right, y down); u_lens: (2,) uniforms.
      thin_lens: static; when False no lens code is traced.
      rim: static; the lens point uniform on the lens's rim instead of its disk (the
        aperture derivative's boundary term, ``jaxpt.render``).
    """
    sx = -1.0 + 2.0 * x / cam.width
    sy = 1.0 - 2.0 * y / cam.height
    d = pinhole_direction(cam, sx, sy)
    if not thin_lens:
        return cam.eye, normalize(d)
    return _thin_lens(cam, d, u_lens, rim)


@jax.named_scope("thin_lens")
def _thin_lens(cam, d, u_lens, rim=False):
    """Modify ray for depth of field: start on the lens, pass through the focal-plane point."""
    lens = sampling.concentric_disk(u_lens).astype(d.dtype)
    if rim:  # uniform points of the disk have uniform angles: project them to the circle
        r = jnp.sqrt(jnp.sum(lens * lens))
        lens = jnp.where(r > 0, lens / jnp.where(r > 0, r, 1.0), jnp.array([1.0, 0.0], d.dtype))
    lens = lens * cam.aperture
    o = cam.eye + lens[0] * cam.right + lens[1] * cam.up
    focus = cam.eye + cam.focus_distance * d
    return o, normalize(focus - o)


def exact_film_positions(cam, layout, cell, jitter, u_lens, thin_lens: bool):
    """Film offsets of a sample, written so that focus distance and field of view move the
    film point instead of the ray (the reparametrisation of docs/GRADIENTS.md).

    For lens point l and film point s, the thin-lens ray equals the ray from the lens point
    along ``forward + q`` with ``q = s * tan - a l / f`` (per axis): it depends on q alone.
    Holding q fixed, ``s(f, fovy) = (q + a l / f) / tan(fovy)``; the density of s then changes
    by the Jacobian ``tan0^2 / tan^2``. Returns (jitter (2,), weight): at the primal values
    the jitter equals ``jitter`` and the weight 1 exactly; their derivatives are exact.
    """
    from jax import lax

    from .film import film_point

    w, h = cam.width, cam.height
    x0, y0 = film_point(layout, cell, jitter)
    sx0 = -1.0 + 2.0 * x0 / w
    sy0 = 1.0 - 2.0 * y0 / h
    ty = jnp.tan(jnp.deg2rad(cam.fovy))
    ty0 = lax.stop_gradient(ty)
    tx, tx0 = ty * (w / h), ty0 * (w / h)
    qx, qy = sx0 * tx0, sy0 * ty0
    if thin_lens:
        lens = sampling.concentric_disk(u_lens).astype(jitter.dtype) * lax.stop_gradient(cam.aperture)
        f = cam.focus_distance
        f0 = lax.stop_gradient(f)
        sx = (qx - lens[0] / f0 + lens[0] / f) / tx
        sy = (qy - lens[1] / f0 + lens[1] / f) / ty
    else:
        sx, sy = qx / tx, qy / ty
    x = (sx + 1.0) * (w / 2.0)
    y = (1.0 - sy) * (h / 2.0)
    moved = jnp.stack([x - lax.stop_gradient(x), y - lax.stop_gradient(y)])
    jac = (tx0 * ty0) / (tx * ty)
    return jitter + moved, 1.0 + (jac - lax.stop_gradient(jac))
