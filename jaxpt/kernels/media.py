"""Homogeneous participating media inside ``SCATTER 1`` objects (single-lane kernels).

Only traced when ``Features.media`` is set (every caller wraps these in
``jax.named_scope("medium")``).

Model (see docs and ``build._media``):

* A lane carries ``medium``: the material id of the medium its ray travels in, -1 for none.
  Camera rays start in ``Media.camera`` (the innermost, by volume, ``SCATTER 1`` object that
  contains the eye). Crossing a surface into an object sets the medium to the object's own
  (its material id if ``SCATTER 1``, else -1: a clear glass ball inside smoke is clear);
  crossing out of it sets the primitive's ``outer`` medium: the innermost ``SCATTER 1``
  object that contains the object's centre (a host-side approximation that is exact for
  disjoint or properly nested objects). Reflections keep the medium.
* Free flights: spectral MIS over the three channels (one-sample balance heuristic). The
  channel is picked with ``q_c = 1/6 + beta_c / (2 sum beta)``, the distance from
  ``sigma_t[c] exp(-sigma_t[c] t)``; the weight divides by the mixture density
  ``sum_c q_c sigma_t[c] exp(-sigma_t[c] t)`` (scatter) or probability
  ``sum_c q_c exp(-sigma_t[c] t_hit)`` (no scatter). Every exponential is taken relative to the
  smallest exponent, so the weights stay finite (at most 6) for any extinction, including
  zero channels and ``sigma_t * t`` far beyond the float range. A purely absorbing medium
  (``sigma_s = 0``) multiplies by the exact transmittance and never scatters.
* Scattering is isotropic; the phase function value and its sampling density are
  ``1 / (4 pi)``.
* Index-matched boundaries (``SCATTER 1``, ``REFR 0``) have no lobes at all (``RGB`` and
  ``REFL`` are ignored; ``EMITTANCE`` still emits): a ray passes straight on. Such a crossing
  is one loop iteration and counts as a segment toward ``DEPTH`` (as does a scattering
  event, per the contract); it is not a scattering vertex: the MIS state (last vertex,
  density, delta flag) is kept, and Russian roulette is not applied there.
* Next-event estimation from scattering points and from surfaces in scenes with media:
  shadow rays pass through index-matched boundaries (at most ``Media.shadow_steps - 1``:
  twice the number of index-matched objects, enough for convex ones; capped at 16) and
  carry the exact transmittance; any other surface (glass included) occludes, so light
  through smooth glass is found by BSDF sampling only (where the MIS weight is 1).
* Stiff media: the free path is then a tiny fraction of the object and a dense scatterer
  needs many events to exit; ``DEPTH`` caps the walk (and the run time: at most ``DEPTH``
  iterations per path), so at small ``DEPTH`` a dense albedo-0.999 medium renders darker
  than its converged look (energy lost to truncation, never NaN). A dense absorber is black:
  its transmittance underflows to exactly 0 and the path ends. Weights are at most 6 for
  any coefficients (see free flights), so no sample overflows.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .compact import on_lanes
from .shapes import KIND_CUBE, KIND_MESH, KIND_SPHERE, nearest_hit, offset_origin, surface_point
from .vecmath import dot

INV_4PI = 0.25 / math.pi
_BIG = 1e20  # stands in for an infinite free path (a ray that leaves a leaky object)


def coefficients(media, m):
    """(sigma_a (3,), sigma_s ()) of medium ``m`` (zeros for m = -1)."""
    mm = jnp.maximum(m, 0)
    on = m >= 0
    sa = jnp.where(on, media.sigma_a[mm], 0.0)
    ss = jnp.where(on, media.sigma_s[mm], 0.0)
    return sa, ss


def free_flight(media, m, beta, t_hit, u_ch, u_t):
    """Sample the free path of a ray in medium ``m`` up to the surface at ``t_hit``.

    Returns (scattered, t, weight (3,)): whether a scattering event happens before the
    surface, its distance (``t_hit`` otherwise) and the factor for the throughput
    (``sigma_s T(t) / p(t)`` or ``T(t_hit) / P(no event)``; 1 outside media)."""
    dt = beta.dtype
    sa, ss = coefficients(media, m)
    st = sa + ss
    on = m >= 0
    tmax = jnp.where(jnp.isfinite(t_hit), jnp.minimum(t_hit, _BIG), _BIG).astype(dt)
    bsum = jnp.sum(jnp.maximum(beta, 0.0))
    q = jnp.where(bsum > 0, jnp.maximum(beta, 0.0) / jnp.where(bsum > 0, bsum, 1.0), 1.0 / 3.0)
    # Detached sampling (jaxpt.kernels.ad): the channel pick, the free path and their densities are
    # those of the primal coefficients; the weights' numerators carry the derivatives.
    q = jax.lax.stop_gradient(0.5 * q + 1.0 / 6.0)
    s_c = jnp.where(u_ch < q[0], st[0], jnp.where(u_ch < q[0] + q[1], st[1], st[2]))
    t = jax.lax.stop_gradient(jnp.where(s_c > 0, -jnp.log1p(-u_t) / jnp.where(s_c > 0, s_c, 1.0), jnp.inf))
    scat = on & (ss > 0) & (t < tmax)
    tt = jnp.where(scat, t, tmax)
    x = st * tt
    # Channel exponentials relative to the largest, in (0, 1]; the shift is detached, so each
    # carries the derivative of exp(-x) itself.
    e = jnp.exp(-(x - jax.lax.stop_gradient(jnp.min(x))))
    e0 = jax.lax.stop_gradient(e)
    w_scat = ss * e / jnp.maximum(jnp.sum(q * jax.lax.stop_gradient(st) * e0), 1e-30)
    w_pass = e / jnp.sum(q * e0)
    w_absorb = jnp.exp(-sa * tmax)  # sigma_s = 0: exact transmittance, no sampling
    w = jnp.where(ss > 0, jnp.where(scat, w_scat, w_pass), w_absorb)
    return scat, tt, jnp.where(on, w, 1.0)


def outer_of(media, kind, prim):
    """Medium outside primitive (kind, prim)."""
    out = jnp.full((), -1, jnp.int32)
    for k, arr in ((KIND_CUBE, media.outer_cube), (KIND_SPHERE, media.outer_sphere),
                   (KIND_MESH, media.outer_mesh)):
        if arr is not None:
            out = jnp.where(kind == k, arr[jnp.clip(prim, 0, arr.shape[0] - 1)], out)
    return out


def crossed(media, kind, prim, material, n, w, m):
    """Medium after a ray in direction ``w`` passes through the surface with outward normal
    ``n`` (entering: the object's own medium or none; leaving: its outer medium)."""
    inside = jnp.where(media.is_medium[material], material, -1).astype(jnp.int32)
    return jnp.where(dot(w, n) < 0, inside, outer_of(media, kind, prim)).astype(m.dtype)


def _shadow_init(o, m0):
    """A shadow ray's state: (origin, medium, distance covered, transmittance (3,), done)."""
    return o, m0, jnp.zeros((), o.dtype), jnp.ones(3, o.dtype), jnp.zeros((), bool)


def _shadow_step(scene, w, dist, kind_l, prim_l, c):
    """One step of a shadow ray (one lane): to the next surface, and through it if it is an
    index-matched boundary (a done lane is left as it is)."""
    media = scene.media
    o, m, acc, tr, done = c
    rem = dist - acc
    far = rem * (1 - 1e-4)  # a hit this far or farther counts as the light
    # the BVH need not look beyond far; finished lanes skip it (tmax 0)
    h = nearest_hit(scene, o, w, mesh_tmax=jnp.where(done, 0.0, far))
    sp = surface_point(scene, h, o, w)
    reached = ((h.kind == kind_l) & (h.prim == prim_l)) | (h.t >= far)
    seg = jnp.maximum(jnp.where(reached, rem, h.t), 0.0)
    sa, ss = coefficients(media, m)
    tr_seg = jnp.where(m >= 0, jnp.exp(-(sa + ss) * seg), 1.0)
    matched = media.matched[sp.material] & (h.kind >= 0)
    live = ~done
    tr = jnp.where(live, tr * tr_seg, tr)
    tr = jnp.where(live & ~reached & ~matched, 0.0, tr)
    through = live & ~reached & matched
    o2 = offset_origin(sp.p, sp.n, sp.err, w)
    m = jnp.where(through, crossed(media, h.kind, h.prim, sp.material, sp.n, w, m), m)
    acc = jnp.where(through, acc + dot(o2 - o, w), acc)
    o = jnp.where(through, o2, o)
    return o, m, acc, tr, done | ~through


def shadow_transmittance(scene, o, w, dist, kind_l, prim_l, m0):
    """Transmittance (3,) from ``o`` along ``w`` to the light point at ``dist`` on primitive
    (kind_l, prim_l), starting in medium ``m0``: passes through index-matched boundaries
    (updating the medium), 0 when any other surface is in the way or when more than
    ``shadow_steps - 1`` boundaries would have to be passed."""
    _, _, _, tr, done = jax.lax.fori_loop(
        0, scene.media.shadow_steps,
        lambda _, c: _shadow_step(scene, w, dist, kind_l, prim_l, c), _shadow_init(o, m0))
    return jnp.where(done, tr, 0.0)


def shadow_transmittance_lanes(scene, o, w, dist, kind_l, prim_l, m0, need):
    """``shadow_transmittance`` of every lane (arrays with a leading lane axis) where ``need``
    (1 elsewhere: no shadow ray is traced), the same values, with less work: the first step
    on every lane, the later ones only on the lanes still passing through boundaries (most
    lanes are done after one: :func:`jaxpt.kernels.compact.on_lanes`). (The first step on the
    gathered lanes too would round a few origins differently with XLA's newer CPU emitters.)
    Forward-differentiable only: path replay uses ``shadow_transmittance``."""
    step = jax.vmap(lambda c, w_, d_, k_, p_: _shadow_step(scene, w_, d_, k_, p_, c))
    o0, m0, acc0, tr0, _ = jax.vmap(_shadow_init)(o, m0)
    args = (w, dist, kind_l, prim_l)
    c = step((o0, m0, acc0, tr0, ~need), *args)
    n_steps = scene.media.shadow_steps
    if n_steps > 1:
        c = on_lanes(lambda c_, *a: jax.lax.fori_loop(1, n_steps, lambda _, s: step(s, *a), c_),
                     ~c[4], c, args)
    _, _, _, tr, done = c
    return jnp.where(done[:, None], tr, 0.0)
