"""The contract's lobe mixture: Lambertian, mirror / normalized Phong, smooth dielectric.

Single-lane kernels. Directions point away from the surface (``wo`` towards the previous
vertex, ``wi`` towards the next); ``n`` is the outward geometric normal. Only the lobes named
in ``Features.lobes`` are traced.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import sampling
from .ad import score
from .fusion import fence
from .vecmath import dot, normalize, reflect

INV_PI = 1.0 / math.pi
INV_2PI = 0.5 / math.pi


class BSDFSample(NamedTuple):
    """wi: sampled direction; weight: f*|cos|/pdf including the lobe choice; pdf: density of
    the continuous part at wi (for MIS; 0 for a delta event); delta: a delta lobe was chosen;
    valid: False when the path must end (sample below the surface); eta2: the factor
    (n_t / n_i)^2 that undoes the radiance scaling of a refraction (1 otherwise), so that
    Russian roulette can look at the throughput without it (as pbrt's etaScale)."""

    wi: jax.Array
    weight: jax.Array
    pdf: jax.Array
    delta: jax.Array
    valid: jax.Array
    eta2: jax.Array


def fresnel_dielectric(cos_i, eta):
    """Unpolarized Fresnel reflectance for cos_i >= 0 and relative IOR eta = n_t / n_i.

    Returns (F, cos_t); F = 1 under total internal reflection."""
    # cos_t^2 = 1 - (1 - cos_i^2) / eta^2, written without cancellation: exact at eta = 1.
    cos2_t = (cos_i * cos_i + (eta - 1.0) * (eta + 1.0)) / (eta * eta)
    tir = cos2_t < 0.0
    cos_t = jnp.sqrt(jnp.maximum(cos2_t, 0.0))
    rs = (cos_i - eta * cos_t) / jnp.maximum(cos_i + eta * cos_t, 1e-30)
    rp = (eta * cos_i - cos_t) / jnp.maximum(eta * cos_i + cos_t, 1e-30)
    f = 0.5 * (rs * rs + rp * rp)
    return jnp.where(tir, 1.0, jnp.clip(f, 0.0, 1.0)), cos_t


def phong_cos_pow(cos_a, e):
    """cos^e for cos in (0, 1], 0 elsewhere; stable for e in [1e-3, 1e6]."""
    c = jnp.clip(cos_a, 1e-30, 1.0)
    return jnp.where(cos_a > 0, jnp.exp(e * jnp.log(c)), 0.0)


def _continuous_weights(features, mats, mid):
    """(w_diffuse, w_glossy) of the non-delta part of material ``mid``."""
    zero = jnp.zeros((), mats.w_diffuse.dtype)
    w_d = mats.w_diffuse[mid] if "diffuse" in features.lobes else zero
    if "glossy" in features.lobes:
        w_g = jnp.where(mats.specex[mid] > 0, mats.w_mirror[mid], 0.0)
    else:
        w_g = zero
    return w_d, w_g


def _frames(wo, n, ns):
    """Geometric normal facing wo, and the shading normal turned to the same side."""
    nf = jnp.where(dot(wo, n) >= 0, n, -n)
    nsf = jnp.where(dot(ns, nf) >= 0, ns, -ns)
    return nf, nsf


def eval_bsdf(features, mats, mid, wo, wi, n, ns=None):
    """Non-delta part of the BSDF times |cos| at wi, and its sampling density.

    ``n`` is the geometric normal (decides the side: no light leaks through the surface),
    ``ns`` the shading normal (defaults to ``n``). Returns (f_cos (3,), pdf)."""
    w_d, w_g = _continuous_weights(features, mats, mid)
    ngf, nf = _frames(wo, n, n if ns is None else ns)
    cos_i = dot(wi, nf)
    above = (cos_i > 0) & (dot(wi, ngf) > 0)
    f = jnp.zeros(3, wi.dtype)
    pdf = jnp.zeros((), wi.dtype)
    if "diffuse" in features.lobes:
        f = f + w_d * mats.rgb[mid] * INV_PI
        pdf = pdf + w_d * jnp.maximum(cos_i, 0.0) * INV_PI
    if "glossy" in features.lobes:
        e = mats.specex[mid]
        lobe = phong_cos_pow(dot(wi, reflect(-wo, nf)), e)
        f = f + w_g * mats.specrgb[mid] * (e + 2.0) * INV_2PI * lobe
        pdf = pdf + w_g * (e + 1.0) * INV_2PI * lobe
    f_cos = jnp.where(above, f * cos_i, 0.0)
    return f_cos, jnp.where(above, pdf, 0.0)


def has_continuous(features, mats, mid):
    """Whether material ``mid`` has a non-delta lobe (where NEE can contribute)."""
    w_d, w_g = _continuous_weights(features, mats, mid)
    return (w_d + w_g) > 0


def sample_bsdf(features, mats, mid, wo, n, u_lobe, u_dir, u_fresnel, ns=None) -> BSDFSample:
    """Pick a lobe by its weight, then sample it.

    Derivatives (see :mod:`jaxpt.kernels.ad`): the lobe and Fresnel choices and the continuous lobes'
    directions and densities are detached, so the weight's derivative is ``df / p``; a delta
    lobe's direction stays attached (a refraction moves with the IOR).

    Args:
      mid: material id; wo: unit direction to the previous vertex; n: outward geometric
      normal; ns: shading normal (default n); u_lobe, u_fresnel: uniforms; u_dir: (2,).
    """
    dt = wo.dtype
    ns = n if ns is None else ns
    ngf, nf = _frames(wo, n, ns)
    w_d = mats.w_diffuse[mid]
    w_m = mats.w_mirror[mid]
    # Defaults (a lobe the scene lacks is never picked: its weight is 0 everywhere).
    wi, weight = nf, jnp.zeros(3, dt)
    pdf, delta, valid = jnp.zeros((), dt), jnp.zeros((), bool), jnp.zeros((), bool)
    eta2 = jnp.ones((), dt)
    cont = ("diffuse" in features.lobes) or ("glossy" in features.lobes)

    u = u_lobe * (w_d + w_m + mats.w_glass[mid])  # weights sum to 1 up to rounding
    pick_reflect = (u >= w_d) & (u < w_d + w_m)
    pick_glass = u >= w_d + w_m
    is_glossy = mats.specex[mid] > 0
    pick_reflect, pick_glass, is_glossy = fence((pick_reflect, pick_glass, is_glossy))

    if cont:
        take = ~pick_glass & ~(pick_reflect & ~is_glossy)
        wi_c, w_c, p, ok = _sample_continuous(features, mats, mid, wo, n, ns, nf, u_dir,
                                              pick_reflect & is_glossy)
        wi = jnp.where(take, wi_c, wi)
        weight = jnp.where(take, w_c, weight)
        pdf = jnp.where(take, p, pdf)
        valid = jnp.where(take, ok, valid)
    if "mirror" in features.lobes:
        take = pick_reflect & ~is_glossy
        wi_m, w_m3 = _sample_mirror(mats, mid, wo, nf)
        w_m3 = w_m3 * score(w_m)  # the pick probability cancelled out of the weight
        wi = jnp.where(take, wi_m, wi)
        weight = jnp.where(take, w_m3, weight)
        delta = delta | take
        valid = valid | (take & (dot(wi_m, ngf) > 0))
    if "glass" in features.lobes:
        wi_g, w_g3, e2 = _sample_glass(mats, mid, wo, n, nf, u_fresnel)
        w_g3 = w_g3 * score(mats.w_glass[mid])
        eta2 = jnp.where(pick_glass, e2, eta2)
        wi = jnp.where(pick_glass, wi_g, wi)
        weight = jnp.where(pick_glass, w_g3, weight)
        delta = delta | pick_glass
        valid = valid | pick_glass
    return BSDFSample(wi=wi, weight=weight, pdf=pdf, delta=delta, valid=valid, eta2=eta2)


def _sample_continuous(features, mats, mid, wo, n, ns, nf, u_dir, use_glossy):
    """Sample the diffuse or the Phong lobe; weight by the whole continuous mixture."""
    wi = nf
    if "diffuse" in features.lobes:
        with jax.named_scope("lobe_diffuse"):
            wi = sampling.to_world(sampling.cosine_hemisphere(u_dir), nf).astype(nf.dtype)
    if "glossy" in features.lobes:
        with jax.named_scope("lobe_glossy"):
            r = reflect(-wo, nf)
            wi_g = sampling.to_world(sampling.phong_lobe(u_dir, mats.specex[mid]), r).astype(nf.dtype)
            wi = jnp.where(use_glossy, wi_g, wi)
    # Detached sampling: the direction and its density are those of the primal parameters.
    wi = jax.lax.stop_gradient(normalize(wi))
    f_cos, p = fence(eval_bsdf(features, mats, mid, wo, wi, n, ns))
    ok = p > 0
    p0 = jax.lax.stop_gradient(p)
    # (The density goes on as the next vertex's MIS density detached too: MIS weights that do
    # not move with the parameters still sum to one, so the derivative stays unbiased, and a
    # path's derivative is then a sum of per-vertex terms, as path replay needs.)
    return wi, jnp.where(ok, f_cos / jnp.where(ok, p0, 1.0), 0.0), p0, ok


@jax.named_scope("lobe_mirror")
def _sample_mirror(mats, mid, wo, nf):
    return reflect(-wo, nf), mats.specrgb[mid]


@jax.named_scope("lobe_glass")
def _sample_glass(mats, mid, wo, n, nf, u_fresnel):
    """Smooth dielectric: reflect with the Fresnel probability, else refract. ``n`` is the
    outward geometric normal (it decides entering), ``nf`` the shading normal facing wo."""
    entering = dot(wo, n) >= 0
    ior = mats.ior[mid]
    eta = jnp.where(entering, ior, 1.0 / ior)  # n_t / n_i
    cos_i = jnp.abs(dot(wo, nf))
    fr, cos_t = fresnel_dielectric(cos_i, eta)
    refl = u_fresnel < fr
    wt = -wo / eta + (cos_i / eta - cos_t) * nf
    wi = jnp.where(refl, reflect(-wo, nf), normalize(wt))
    # Radiance is scaled by (n_i / n_t)^2 across a refraction. The Fresnel choice's probability
    # cancels its factor of the BSDF; its derivative comes back through the score.
    eta2 = jnp.where(refl, 1.0, eta * eta)
    return wi, mats.specrgb[mid] / eta2 * score(jnp.where(refl, fr, 1.0 - fr)), eta2
