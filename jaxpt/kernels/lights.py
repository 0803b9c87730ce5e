"""Next-event estimation: pick an emitter by power, sample a point on it, and the density of
that strategy for MIS. Cubes are sampled over the faces the shading point can see (face by
area, then uniformly: the affine map keeps a face's density uniform; or, optionally, near
faces uniformly in solid angle); uniformly scaled spheres by the solid angle of the visible
cap. Only the emitter kinds in ``Features.emitters`` are traced; a scene with one emitter
uses constant indices."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import sampling
from .fusion import fence
from .shapes import KIND_CUBE, KIND_MESH, KIND_SPHERE
from .vecmath import apply_affine, atan2_fast, dot, length, normalize, sincos_turns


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


def facing_faces(cubes, cp, p):
    """World areas of the faces of cube ``cp`` whose outer side ``p`` is on (+x, -x, +y, -y,
    +z, -z; 0 for the others), and their sum. Only those faces can light ``p`` (emission is
    one-sided and a face is planar), so light sampling picks among them by area: from below a
    flat ceiling light, about half of the samples of plain area sampling land on its top face
    and count nothing. The sides are tested in the cube's unit frame: an affine map keeps
    half-spaces."""
    q = apply_affine(cubes.to_object[cp], p)
    area = cubes.face_area[cp]
    seen = [jnp.where(q[i // 2] > 0.5 if i % 2 == 0 else q[i // 2] < -0.5, area[i], 0.0)
            for i in range(6)]
    return seen, sum(seen[1:], seen[0])  # a chain of adds, not a reduction (which ends a fusion)


# Below this solid angle (sr) a face is sampled by area: the spherical rectangle's solid angle is
# a sum of four angles less 2 pi, and in float32 its rounding (~1e-6 sr) must stay a small
# fraction of it; a face that small or far is nearly constant over its area anyway.
RECT_MIN_SOLID_ANGLE = 0.02


def _pick3(i, a, b, c):
    """a, b or c by the traced index i (selects, not a gather)."""
    return jnp.where(i == 0, a, jnp.where(i == 1, b, c))


def face_rect(cubes, cp, f):
    """Face ``f`` (+x, -x, +y, -y, +z, -z) of cube ``cp`` as a world rectangle: a corner, its
    two edge vectors and the outward unit normal. The format's transforms are ``T R S``, so
    faces stay rectangles. Written with compares and selects (no integer division: XLA's
    floor division and remainder are long select chains)."""
    m = cubes.to_world[cp]
    axis = (f >= 2).astype(jnp.int32) + (f >= 4).astype(jnp.int32)
    plus = (f == 0) | (f == 2) | (f == 4)
    cols = (m[:, 0], m[:, 1], m[:, 2])
    e0 = _pick3(axis, *cols)
    ex = _pick3(axis, cols[1], cols[2], cols[0])
    ey = _pick3(axis, cols[2], cols[0], cols[1])
    centre = m[:, 3] + jnp.where(plus, 0.5, -0.5) * e0
    corner = centre - 0.5 * (ex + ey)
    nm = cubes.normal_mat[cp]
    n = normalize(jnp.where(plus, 1.0, -1.0) * _pick3(axis, nm[:, 0], nm[:, 1], nm[:, 2]))
    return corner, ex, ey, n


def spherical_rect(p, corner, ex, ey):
    """The spherical rectangle of the rectangle (corner, ex, ey) seen from ``p`` (Urena, Fajardo
    and King 2013; pbrt-v4's ``SampleSphericalRectangle``): its solid angle and the quantities
    ``sample_spherical_rect`` needs.

    In the rectangle's frame (corners (x_i, y_j, z0), z0 <= 0) the interior angle at each
    corner is atan2(|z0| |v_ij|, +-x_i y_j) in closed form, and the solid angle, their sum less
    2 pi, is the argument of the product of those four complex numbers: one atan2 instead of
    four, and a polynomial one (XLA's CPU transcendentals cost ~8-17 ns a lane each)."""
    exl, eyl = length(ex), length(ey)
    X = ex / jnp.maximum(exl, 1e-30)
    Y = ey / jnp.maximum(eyl, 1e-30)
    Z = jnp.cross(X, Y)
    dv = corner - p
    x0, y0, z0 = dot(dv, X), dot(dv, Y), dot(dv, Z)
    Z = jnp.where(z0 > 0, -Z, Z)
    z0 = -jnp.abs(z0)
    x1, y1 = x0 + exl, y0 + eyl
    zz = z0 * z0
    rx0, rx1 = jnp.sqrt(zz + x0 * x0), jnp.sqrt(zz + x1 * x1)
    ry0, ry1 = jnp.sqrt(zz + y0 * y0), jnp.sqrt(zz + y1 * y1)

    def corner_angle(x, y, sign):  # (cos, sin) of the interior angle at (x, y), unnormalized
        return sign * x * y, -z0 * jnp.sqrt(zz + x * x + y * y)

    def times(a, b, scale):
        return (a[0] * b[0] - a[1] * b[1]) * scale, (a[0] * b[1] + a[1] * b[0]) * scale

    tiny = 1e-30
    g01 = times(corner_angle(x1, y0, 1.0), corner_angle(x1, y1, -1.0),
                1.0 / jnp.maximum(ry0 * rx1 * rx1 * ry1, tiny))
    g23 = times(corner_angle(x0, y1, 1.0), corner_angle(x0, y0, -1.0),
                1.0 / jnp.maximum(ry1 * rx0 * rx0 * ry0, tiny))
    re, im = times(g01, g23, 1.0)
    omega = atan2_fast(im, re)
    omega = jnp.where(omega < 0, omega + 2.0 * math.pi, omega)
    b0 = -y0 / jnp.maximum(ry0, tiny)
    b1 = y1 / jnp.maximum(ry1, tiny)
    return omega, (X, Y, Z, x0, x1, y0, y1, z0, b0, b1, g23[0], g23[1])


def sample_spherical_rect(p, omega, rect, u):
    """A point of the rectangle with uniform density 1/omega in solid angle from ``p``."""
    X, Y, Z, x0, x1, y0, y1, z0, b0, b1, cos23, sin23 = rect
    one = 1.0 - 1e-6
    # au = u0 omega - (g2 + g3), by the angle-sum formulas: one sine and one cosine.
    sa, ca = sincos_turns(u[0] * omega * (0.5 / math.pi))
    cos_au = ca * cos23 + sa * sin23
    sin_au = sa * cos23 - ca * sin23
    fu = (cos_au * b0 - b1) / jnp.where(sin_au == 0, 1e-30, sin_au)
    cu = jnp.where(fu >= 0, 1.0, -1.0) * jax.lax.rsqrt(jnp.maximum(fu * fu + b0 * b0, 1e-30))
    cu = jnp.clip(cu, -one, one)
    xu = jnp.clip(-(cu * z0) / jnp.sqrt(jnp.maximum(1.0 - cu * cu, 1e-30)), x0, x1)
    dd = jnp.sqrt(xu * xu + z0 * z0)
    h0 = y0 / jnp.sqrt(jnp.maximum(dd * dd + y0 * y0, 1e-30))
    h1 = y1 / jnp.sqrt(jnp.maximum(dd * dd + y1 * y1, 1e-30))
    hv = h0 + u[1] * (h1 - h0)
    hv2 = hv * hv
    yv = jnp.where(hv2 < one, hv * dd / jnp.sqrt(jnp.maximum(1.0 - hv2, 1e-30)), y1)
    return p + xu * X + jnp.clip(yv, y0, y1) * Y + z0 * Z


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


def _index(em, prim, table):
    """The row of ``table`` (a Shapes or Meshes) for emitter primitive ``prim``: a constant when
    the scene has one emitter (a slice instead of a per-lane gather), else the clipped index."""
    if em.single is not None:
        return em.single[1]
    return jnp.clip(prim, 0, table.material.shape[0] - 1)


def sample_light(scene, p, u_pick, u_face, u2, solid_angle: bool = False) -> LightSample:
    """Sample an emitter point as seen from world point ``p``. ``solid_angle`` (static): cube
    faces near ``p`` (solid angle >= RECT_MIN_SOLID_ANGLE) are sampled uniformly in solid
    angle (spherical rectangles) instead of by area."""
    em = scene.emitters
    feats = scene.features
    dt = p.dtype
    if em.single is not None:  # one emitter: its pick, kind and index are constants
        e, pmf = 0, jnp.ones((), dt)
        kind, prim = (jnp.int32(x) for x in em.single)
    else:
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
        cp = _index(em, prim, cubes)
        seen, total = facing_faces(cubes, cp, p)
        # The face, among those p can see, by area: u_face * total against the running sums.
        f, run, seen_f, v = jnp.zeros((), jnp.int32), 0.0, seen[0], u_face * total
        for i in range(1, 6):
            run = run + seen[i - 1]
            past = v >= run
            f = f + past.astype(jnp.int32)
            seen_f = jnp.where(past, seen[i], seen_f)
        safe_total = jnp.where(total > 0, total, 1.0)
        f, seen_f, safe_total = fence((f, seen_f, safe_total))  # once, not per coordinate
        # Uniform in area on the face; with ``solid_angle``, near the face (solid angle >=
        # RECT_MIN_SOLID_ANGLE) uniform in solid angle over its spherical rectangle instead, so
        # 1/d^2 and the emitter's cosine cancel out of the estimate.
        corner, ex, ey, n_l = face_rect(cubes, cp, f)
        x = corner + u2[0] * ex + u2[1] * ey
        if solid_angle:
            omega, rect = spherical_rect(p, corner, ex, ey)
            by_angle = omega >= RECT_MIN_SOLID_ANGLE
            x = jnp.where(by_angle, sample_spherical_rect(p, jnp.where(by_angle, omega, 1.0), rect, u2), x)
        w, d, cos_l, pdf_c, inv_c = fence(_area_terms(x, n_l, p, pmf / safe_total))
        if solid_angle:
            face_pick = pmf * seen_f / safe_total
            pdf_c = jnp.where(by_angle, face_pick / jnp.where(by_angle, omega, 1.0), pdf_c)
            inv_c = jnp.where(by_angle, omega / jnp.where(face_pick > 0, face_pick, 1.0), inv_c)
        le_c = mats.emission(cubes.material[cp])
        ok = (cos_l > 0) & (d > 0) & (seen_f > 0)
        sel = kind == KIND_CUBE
        wi, dist = jnp.where(sel, w, wi), jnp.where(sel, d, dist)
        le, pdf = jnp.where(sel, le_c, le), jnp.where(sel, pdf_c, pdf)
        inv_pdf = jnp.where(sel, inv_c, inv_pdf)
        valid = jnp.where(sel, ok, valid)

    if "sphere" in feats.emitters:
        sph = scene.spheres
        sp = _index(em, prim, sph)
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
            tp = _index(em, prim, ms)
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


def light_pdf(scene, kind, prim, o, d, t, n_hit, solid_angle: bool = False):
    """Solid-angle density with which NEE from ``o`` would have chosen the point the ray
    (o, d) hit at distance ``t`` on primitive (kind, prim) with outward normal ``n_hit``
    (``solid_angle`` as for ``sample_light``)."""
    feats = scene.features
    em = scene.emitters
    dt = o.dtype
    pdf = jnp.zeros((), dt)
    if "cube" in feats.emitters:
        cubes = scene.cubes
        cp = _index(em, prim, cubes)
        seen, total = facing_faces(cubes, cp, o)
        safe_total = jnp.where(total > 0, total, 1.0)
        p_c = _area_pdf(cubes.emit_pmf[cp] / safe_total, t, jnp.abs(dot(n_hit, d)))
        if solid_angle:
            # The face hit: the axis of the largest object coordinate of the hit point.
            q = apply_affine(cubes.to_object[cp], o + t * d)
            aq = jnp.abs(q)
            axis = jnp.where((aq[0] >= aq[1]) & (aq[0] >= aq[2]), 0, jnp.where(aq[1] >= aq[2], 1, 2))
            f = 2 * axis + (_pick3(axis, q[0], q[1], q[2]) < 0).astype(jnp.int32)
            seen_f = seen[5]
            for i in range(4, -1, -1):
                seen_f = jnp.where(f == i, seen[i], seen_f)
            omega, _ = spherical_rect(o, *face_rect(cubes, cp, f)[:3])
            by_angle = omega >= RECT_MIN_SOLID_ANGLE
            p_angle = cubes.emit_pmf[cp] * seen_f / safe_total / jnp.where(by_angle, omega, 1.0)
            p_c = jnp.where(by_angle, p_angle, p_c)
        pdf = jnp.where(kind == KIND_CUBE, p_c, pdf)
    if "sphere" in feats.emitters:
        sph = scene.spheres
        sp = _index(em, prim, sph)
        m = sph.to_world[sp]
        c = m[:, 3]
        r = 0.5 * length(m[:, 0])
        p_s = sph.emit_pmf[sp] * sampling.uniform_cone_pdf_from_sin2(cap_sin2(o, c, r)).astype(dt)
        pdf = jnp.where(kind == KIND_SPHERE, p_s, pdf)
    if "mesh" in feats.emitters:
        ms = scene.meshes
        tp = _index(em, prim, ms)
        p_m = _area_pdf(ms.emit_pmf[tp] * ms.inv_area[tp], t, jnp.abs(dot(n_hit, d)))
        pdf = jnp.where(kind == KIND_MESH, p_m, pdf)
    if em.single is not None:  # the pdfs above are the one emitter's: 0 on any other primitive
        pdf = jnp.where((kind == em.single[0]) & (prim == em.single[1]), pdf, 0.0)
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


