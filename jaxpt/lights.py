"""Next-event estimation: pick an emitter by power, sample a point on it, and the density of
that strategy for MIS. Cubes are sampled by area (face by area, then uniformly: the affine
map keeps a face's density uniform); uniformly scaled spheres by the solid angle of the
visible cap. Only the emitter kinds in ``Features.emitters`` are traced."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import sampling
from .shapes import KIND_CUBE, KIND_MESH, KIND_SPHERE
from .vecmath import apply_affine, dot, length, matvec, normalize


class LightSample(NamedTuple):
    """wi: unit direction to the light point; dist: distance to it; le: emitted radiance
    towards the shading point; pdf: solid-angle density including the emitter pick;
    inv_pdf: its reciprocal, formed without dividing by the emitter's cosine (a grazing sample
    has a huge pdf whose derivative overflows; 1/pdf stays smooth and goes to 0);
    valid: the sample can contribute; kind/prim: the emitter's primitive."""

    wi: jax.Array
    dist: jax.Array
    le: jax.Array
    pdf: jax.Array
    inv_pdf: jax.Array
    valid: jax.Array
    kind: jax.Array
    prim: jax.Array


def _sphere_world(p, c, r, wi):
    """Nearest t of the world ray (p, wi) against the sphere (c, r), clamped for tangents."""
    oc = p - c
    b = dot(oc, wi)
    f = oc - b * wi
    disc = jnp.maximum(r * r - dot(f, f), 0.0)
    sq = jnp.sqrt(disc)
    q = -(b + jnp.where(b >= 0, sq, -sq))
    cc = dot(oc, oc) - r * r
    t0 = q
    t1 = cc / jnp.where(q == 0, 1e-30, q)
    return jnp.maximum(jnp.minimum(t0, t1), 0.0)


def cap_sin2(p, c, r):
    """sin^2 of the cap half-angle of sphere (c, r) seen from p (1 inside)."""
    d2 = dot(c - p, c - p)
    return jnp.where(d2 > r * r, (r * r) / jnp.maximum(d2, 1e-30), 1.0)


def _area_terms(x, n_l, p, area_density):
    """Direction, distance, emitter cosine, solid-angle pdf and 1/pdf of an emitter point x
    (normal n_l) sampled with ``area_density`` (pick probability / area) from p. 1/pdf is
    formed without dividing by the cosine, so grazing samples keep finite derivatives."""
    v = x - p
    d = length(v)
    w = v / jnp.maximum(d, 1e-30)
    cos_l = -dot(n_l, w)
    g = area_density * d * d
    inv_pdf = jnp.maximum(cos_l, 0.0) / jnp.where(g > 0, g, 1.0)
    return w, d, cos_l, _area_pdf(area_density, d, cos_l), inv_pdf


def _area_pdf(area_density, dist, cos_l):
    """Solid-angle density of a point sampled with ``area_density`` at distance ``dist``
    whose normal makes cosine ``cos_l`` with the direction."""
    return area_density * dist * dist / jnp.maximum(cos_l, 1e-30)


def sample_light(scene, p, u_pick, u_face, u2) -> LightSample:
    """Sample an emitter point as seen from world point ``p``."""
    em = scene.emitters
    feats = scene.features
    dt = p.dtype
    e = jnp.clip(jnp.searchsorted(em.cdf, u_pick, side="right").astype(jnp.int32), 0, em.cdf.shape[0] - 1)
    pmf = em.cdf[e] - jnp.where(e > 0, em.cdf[jnp.maximum(e - 1, 0)], 0.0)
    kind = em.kind[e]
    prim = em.prim[e]
    wi = jnp.zeros(3, dt)
    dist = jnp.ones((), dt)
    le = jnp.zeros(3, dt)
    pdf = jnp.zeros((), dt)
    inv_pdf = jnp.zeros((), dt)
    valid = jnp.zeros((), bool)
    mats = scene.materials

    if "cube" in feats.emitters:
        cubes = scene.cubes
        cp = jnp.clip(prim, 0, cubes.material.shape[0] - 1)
        f = jnp.clip(jnp.searchsorted(em.face_cdf[e], u_face, side="right").astype(jnp.int32), 0, 5)
        axis = f // 2
        sign = jnp.where(f % 2 == 0, 0.5, -0.5)
        ax = jnp.arange(3, dtype=jnp.int32)
        other = jnp.where(ax == (axis + 1) % 3, u2[0] - 0.5, u2[1] - 0.5)
        po = jnp.where(ax == axis, sign, other)
        x = apply_affine(cubes.to_world[cp], po)
        n_l = normalize(matvec(cubes.normal_mat[cp], jnp.where(ax == axis, jnp.sign(sign), 0.0)))
        w, d, cos_l, pdf_c, inv_c = _area_terms(x, n_l, p, pmf * cubes.inv_area[cp])
        le_c = mats.emission(cubes.material[cp])
        ok = (cos_l > 0) & (d > 0)
        sel = kind == KIND_CUBE
        wi, dist = jnp.where(sel, w, wi), jnp.where(sel, d, dist)
        le, pdf = jnp.where(sel, le_c, le), jnp.where(sel, pdf_c, pdf)
        inv_pdf = jnp.where(sel, inv_c, inv_pdf)
        valid = jnp.where(sel, ok, valid)

    if "sphere" in feats.emitters:
        sph = scene.spheres
        sp = jnp.clip(prim, 0, sph.material.shape[0] - 1)
        c = em.center[e]
        r = em.radius[e]
        sin2 = cap_sin2(p, c, r)
        axis_w = normalize(c - p)
        w = sampling.to_world(sampling.uniform_cone_from_sin2(u2, sin2), axis_w).astype(dt)
        w = normalize(w)
        t = _sphere_world(p, c, r, w)
        pdf_s = pmf * sampling.uniform_cone_pdf_from_sin2(sin2).astype(dt)
        le_s = mats.emission(sph.material[sp])
        ok = sin2 < 1.0
        sel = kind == KIND_SPHERE
        wi, dist = jnp.where(sel, w, wi), jnp.where(sel, t, dist)
        le, pdf = jnp.where(sel, le_s, le), jnp.where(sel, pdf_s, pdf)
        inv_pdf = jnp.where(sel, 1.0 / jnp.where(pdf_s > 0, pdf_s, 1.0), inv_pdf)
        valid = jnp.where(sel, ok, valid)

    if "mesh" in feats.emitters:
        with jax.named_scope("emitter_mesh"):
            ms = scene.meshes
            tp = jnp.clip(prim, 0, ms.material.shape[0] - 1)
            v0, v1, v2 = (x[tp].astype(dt) for x in (ms.tris.v0, ms.tris.v1, ms.tris.v2))
            b0, b1 = sampling.uniform_triangle(u2)
            b0, b1 = b0.astype(dt), b1.astype(dt)
            x = b0 * v0 + b1 * v1 + (1.0 - b0 - b1) * v2
            n_l = normalize(jnp.cross(v1 - v0, v2 - v0))
            w, d, cos_l, pdf_m, inv_m = _area_terms(x, n_l, p, pmf * ms.inv_area[tp])
            sel = kind == KIND_MESH
            wi, dist = jnp.where(sel, w, wi), jnp.where(sel, d, dist)
            le = jnp.where(sel, mats.emission(ms.material[tp]), le)
            pdf = jnp.where(sel, pdf_m, pdf)
            inv_pdf = jnp.where(sel, inv_m, inv_pdf)
            valid = jnp.where(sel, (cos_l > 0) & (d > 0), valid)

    valid = valid & (pdf > 0) & jnp.all(jnp.isfinite(wi))
    return LightSample(wi=wi, dist=dist, le=le, pdf=jnp.where(valid, pdf, 0.0),
                       inv_pdf=jnp.where(valid, inv_pdf, 0.0), valid=valid, kind=kind, prim=prim)


def light_pdf(scene, kind, prim, o, d, t, n_hit):
    """Solid-angle density with which NEE from ``o`` would have chosen the point the ray
    (o, d) hit at distance ``t`` on primitive (kind, prim) with outward normal ``n_hit``."""
    feats = scene.features
    dt = o.dtype
    pdf = jnp.zeros((), dt)
    if "cube" in feats.emitters:
        cubes = scene.cubes
        cp = jnp.clip(prim, 0, cubes.material.shape[0] - 1)
        p_c = _area_pdf(cubes.emit_pmf[cp] * cubes.inv_area[cp], t, jnp.abs(dot(n_hit, d)))
        pdf = jnp.where(kind == KIND_CUBE, p_c, pdf)
    if "sphere" in feats.emitters:
        sph = scene.spheres
        sp = jnp.clip(prim, 0, sph.material.shape[0] - 1)
        m = sph.to_world[sp]
        c = m[:, 3]
        r = 0.5 * length(m[:, 0])
        p_s = sph.emit_pmf[sp] * sampling.uniform_cone_pdf_from_sin2(cap_sin2(o, c, r)).astype(dt)
        pdf = jnp.where(kind == KIND_SPHERE, p_s, pdf)
    if "mesh" in feats.emitters:
        ms = scene.meshes
        tp = jnp.clip(prim, 0, ms.material.shape[0] - 1)
        p_m = _area_pdf(ms.emit_pmf[tp] * ms.inv_area[tp], t, jnp.abs(dot(n_hit, d)))
        pdf = jnp.where(kind == KIND_MESH, p_m, pdf)
    return pdf


def power_heuristic_inv(inv_pa, pb):
    """Power-heuristic weight of strategy a given 1/pa (no overflow as pa grows)."""
    r = pb * inv_pa
    cap = 1e15
    r = jnp.where(r > cap, cap, r)
    return 1.0 / (1.0 + r * r)


def power_heuristic(pa, pb):
    """Power-heuristic MIS weight of strategy a (densities in the same measure)."""
    # Written as 1 / (1 + (pb/pa)^2) so that huge densities (tiny emitters) cannot overflow,
    # with the ratio capped by a select (not jnp.minimum, whose JVP multiplies an infinite
    # tangent by 0): grazing hits on emitters give densities ~1/cos that overflow in float32.
    r = pb / jnp.where(pa > 0, pa, 1.0)
    cap = 1e15
    r = jnp.where(r > cap, cap, r)
    return jnp.where(pa > 0, 1.0 / (1.0 + r * r), 0.0)


del math
