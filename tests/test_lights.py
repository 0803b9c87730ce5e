"""Light and BSDF sampling through the renderer's own kernels: cube emitters are sampled
uniformly by area over the faces the shading point can see (chi-square over faces and over a
grid on each face), sphere emitters over
the visible cap (chi-square in the cap's (cos, phi) cells), the reported pdfs match the
sampling densities, and BSDF sample weights equal eval/pdf."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.kernels.lights import light_pdf, sample_light
from jaxpt.kernels.materials import eval_bsdf, sample_bsdf
from jaxpt.io.scene_file import parse_scene
from jaxpt.kernels.shapes import KIND_CUBE, nearest_hit, surface_point

N = 200_000
ALPHA = 1e-3


def _uniforms(seed, n, k):
    return jnp.asarray(np.random.default_rng(seed).random((n, k)), jnp.float32)


def _chi2_p(counts, expected):
    keep = expected >= 5
    obs = np.append(counts[keep], counts[~keep].sum())
    exp = np.append(expected[keep], expected[~keep].sum())
    if exp[-1] == 0:
        obs, exp = obs[:-1], exp[:-1]
    return stats.chisquare(obs, exp * obs.sum() / exp.sum()).pvalue


def _light_scene(light_obj):
    mats = "\nMATERIAL 2\nRGB 1 1 1\nEMITTANCE 5\n"
    text = box_scene(res=(4, 4), light=False, extra_materials=mats, extra_objects=light_obj)
    return build_scene(parse_scene(text))


@pytest.mark.parametrize("p", [(0.0, 5.0, 4.0), (2.5, 3.0, 0.6), (3.13, 5.77, -0.41), (0.05, 5.05, 0.0)])
def test_cube_emitter_area_sampling_is_uniform(p):
    """A rotated, non-uniformly scaled emissive cube: the face picked is proportional to its
    world area among the faces whose outer side the shading point is on (one to three of
    them, found here in float64 from the point's object coordinates; none from inside), and
    points are uniform on the face (8x8 grid per face in object space)."""
    sc = _light_scene("\nOBJECT 6\ncube\nmaterial 2\nframe 0\nTRANS 0 5 0\nROTAT 20 30 40\n"
                      "SCALE 3 1 0.5\n")
    p = jnp.array(p)
    u = _uniforms(0, N, 4)
    ls = jax.vmap(lambda a: sample_light(sc, p, a[0], a[1], a[2:]))(u)
    x = np.asarray(p)[None, :] + np.asarray(ls.wi, np.float64) * np.asarray(ls.dist, np.float64)[:, None]
    m_inv = np.asarray(sc.cubes.to_object[int(sc.emitters.prim[0])], np.float64)
    po = x @ m_inv[:, :3].T + m_inv[:, 3]
    axis = np.argmax(np.abs(po), axis=1)
    face = 2 * axis + (po[np.arange(N), axis] < 0)
    s = np.array([3.0, 1.0, 0.5])
    areas = np.array([s[1] * s[2], s[1] * s[2], s[0] * s[2], s[0] * s[2], s[0] * s[1], s[0] * s[1]])
    q = m_inv[:, :3] @ np.asarray(p, np.float64) + m_inv[:, 3]
    areas = areas * np.array([q[0] > 0.5, q[0] < -0.5, q[1] > 0.5, q[1] < -0.5, q[2] > 0.5, q[2] < -0.5])
    if areas.sum() == 0:  # inside: nothing can be sampled
        assert not np.any(np.asarray(ls.valid))
        return
    ok = np.asarray(ls.valid)
    assert ok.mean() > 0.999  # every sample lands on a face p can see
    face = face[ok]
    counts = np.bincount(face, minlength=6)
    assert _chi2_p(counts, areas / areas.sum() * N) > ALPHA
    po = po[ok]
    for f in np.flatnonzero(areas):
        sel = face == f
        a = f // 2
        uv = po[sel][:, [(a + 1) % 3, (a + 2) % 3]] + 0.5
        h, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=8, range=[[0, 1], [0, 1]])
        assert _chi2_p(h.ravel(), np.full(64, sel.sum() / 64)) > ALPHA / 6


def test_sphere_emitter_samples_the_visible_cap_uniformly():
    """Directions to a spherical emitter are uniform over its cap: chi-square in 20 bins of
    cos(theta) over [cos theta_max, 1] times 16 bins of phi; every direction hits the sphere;
    the reported pdf is 1 / (2 pi (1 - cos theta_max))."""
    sc = _light_scene("\nOBJECT 6\nsphere\nmaterial 2\nframe 0\nTRANS 1 6 -1\nROTAT 0 0 0\n"
                      "SCALE 2 2 2\n")
    p = jnp.array([0.0, 2.0, 3.0])
    u = _uniforms(1, N, 4)
    ls = jax.vmap(lambda a: sample_light(sc, p, a[0], a[1], a[2:]))(u)
    c = np.array([1.0, 6.0, -1.0])
    axis = (c - np.asarray(p)) / np.linalg.norm(c - np.asarray(p))
    sin2max = 1.0 / np.sum((c - np.asarray(p)) ** 2)
    cmax = np.sqrt(1 - sin2max)
    w = np.asarray(ls.wi, np.float64)
    cos_t = w @ axis
    t1 = np.cross(axis, [0.0, 0.0, 1.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(axis, t1)
    phi = np.arctan2(w @ t2, w @ t1)
    h, _, _ = np.histogram2d(cos_t, phi, bins=[20, 16], range=[[cmax, 1.0], [-np.pi, np.pi]])
    assert _chi2_p(h.ravel(), np.full(h.size, N / h.size)) > ALPHA
    assert np.all(np.asarray(ls.valid))
    x = np.asarray(p) + w * np.asarray(ls.dist)[:, None]
    np.testing.assert_allclose(np.linalg.norm(x - c, axis=1), 1.0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(ls.pdf), 1 / (2 * np.pi * (1 - cmax)), rtol=1e-4)


def test_light_pdf_at_bsdf_hits_equals_sampling_pdf():
    """light_pdf (used for MIS at BSDF hits) returns the density sample_light reports for the
    same point, for a cube emitter."""
    sc = _light_scene("\nOBJECT 6\ncube\nmaterial 2\nframe 0\nTRANS 0 7 0\nROTAT 10 0 0\n"
                      "SCALE 2 0.5 2\n")
    p = jnp.array([0.3, 2.0, 0.5])
    u = _uniforms(2, 2000, 4)
    ls = jax.vmap(lambda a: sample_light(sc, p, a[0], a[1], a[2:]))(u)
    hit = jax.vmap(lambda w: nearest_hit(sc, p, w))(ls.wi)
    sp = jax.vmap(lambda h, w: surface_point(sc, h, p, w))(hit, ls.wi)
    ok = np.asarray(ls.valid & (hit.kind == KIND_CUBE) & (hit.prim == ls.prim))
    assert ok.mean() > 0.3
    pdf = jax.vmap(lambda k, pr, w, t, n: light_pdf(sc, k, pr, p, w, t, n))(
        hit.kind, hit.prim, ls.wi, hit.t, sp.n)
    np.testing.assert_allclose(np.asarray(pdf)[ok], np.asarray(ls.pdf)[ok], rtol=2e-3)


MIXED = {"diffuse+glossy": "RGB 0.6 0.4 0.2\nREFL 0.4\nSPECX 25\nSPECRGB 0.9 0.9 0.9",
         "glossy": "RGB 0 0 0\nREFL 1\nSPECX 300\nSPECRGB 1 0.8 0.6",
         "diffuse": "RGB 0.3 0.6 0.9"}


@pytest.mark.parametrize("name", sorted(MIXED))
def test_bsdf_weight_is_eval_over_pdf_and_integrates(name):
    """For a mixed diffuse/Phong material: every sampled weight equals eval_bsdf/pdf at the
    sampled direction; the mean weight (the albedo estimate) equals a quadrature of
    f cos over the hemisphere within 4 standard errors."""
    text = box_scene(res=(2, 2), extra_materials=f"\nMATERIAL 2\n{MIXED[name]}\n",
                     extra_objects="\nOBJECT 7\nsphere\nmaterial 2\nframe 0\nTRANS 0 2 0\n")
    sc = build_scene(parse_scene(text))
    mats, feats = sc.materials, sc.features
    n = jnp.array([0.0, 0.0, 1.0])
    wo = jnp.array([0.5, 0.0, np.sqrt(0.75)], jnp.float32)
    u = _uniforms(3, N, 4)
    bs = jax.vmap(lambda a: sample_bsdf(feats, mats, jnp.int32(2), wo, n, a[0], a[1:3], a[3]))(u)
    f_cos, pdf = jax.vmap(lambda w: eval_bsdf(feats, mats, jnp.int32(2), wo, w, n))(bs.wi)
    ok = np.asarray(bs.valid)
    np.testing.assert_allclose(np.asarray(bs.weight)[ok], (np.asarray(f_cos) / np.asarray(pdf)[:, None])[ok],
                               rtol=1e-4, atol=1e-6)
    w = np.where(ok[:, None], np.asarray(bs.weight), 0.0)
    mc, se = w.mean(0), w.std(0) / np.sqrt(N)
    # Quadrature of f cos over the upper hemisphere (fine grid in cos theta, phi).
    ct = (np.arange(400) + 0.5) / 400
    ph = (np.arange(400) + 0.5) / 400 * 2 * np.pi
    ct, ph = np.meshgrid(ct, ph, indexing="ij")
    st = np.sqrt(1 - ct**2)
    dirs = jnp.asarray(np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3), jnp.float32)
    fq, _ = jax.vmap(lambda x: eval_bsdf(feats, mats, jnp.int32(2), wo, x, n))(dirs)
    quad = np.asarray(fq, np.float64).sum(0) * (1 / 400) * (2 * np.pi / 400)
    assert np.all(np.abs(mc - quad) < 4 * se + 2e-3 * quad + 1e-6), (mc, quad, se)


def _rect_cell_solid_angles(p, corner, ex, ey, cells, fine=64):
    """float64 solid angle of each of cells x cells parts of the rectangle seen from p
    (midpoint quadrature of cos / d^2 on a fine grid inside each cell)."""
    n = np.cross(ex, ey)
    area = np.linalg.norm(n)
    n = n / area
    k = cells * fine
    g = (np.arange(k) + 0.5) / k
    x = corner + g[:, None, None] * ex + g[None, :, None] * ey
    v = x - p
    d2 = np.sum(v * v, -1)
    w = np.abs(v @ n) / np.sqrt(d2) / d2 * area / k**2
    return w.reshape(cells, fine, cells, fine).sum((1, 3))


@pytest.mark.parametrize("where", ["near", "grazing", "above a corner"])
def test_spherical_rectangle_sampling_is_uniform_in_solid_angle(where):
    """Solid-angle sampling of a rectangle (near light faces): every point lies on the
    rectangle, the solid angle matches a float64 quadrature, and the points fall into an 8x8
    grid of the rectangle in proportion to each cell's solid angle (chi-square)."""
    from jaxpt.kernels.lights import sample_spherical_rect, spherical_rect

    corner = np.array([-1.5, 9.35, -1.5])
    ex, ey = np.array([3.0, 0.0, 0.0]), np.array([0.0, 0.0, 3.0])
    p = {"near": np.array([0.4, 9.0, -0.2]), "grazing": np.array([2.5, 9.3, 0.7]),
         "above a corner": np.array([-1.6, 8.9, 1.7])}[where]
    cells = _rect_cell_solid_angles(p, corner, ex, ey, 8)
    f32 = [jnp.asarray(x, jnp.float32) for x in (p, corner, ex, ey)]
    omega, rect = spherical_rect(*f32)
    np.testing.assert_allclose(float(omega), cells.sum(), rtol=2e-4)
    u = _uniforms(7, N, 2)
    x = np.asarray(jax.vmap(lambda a: sample_spherical_rect(f32[0], omega, rect, a))(u), np.float64)
    np.testing.assert_allclose(x[:, 1], 9.35, atol=1e-5)
    st = (x - corner) @ np.stack([ex, ey], 1) / 9.0
    assert st.min() > -1e-5 and st.max() < 1 + 1e-5
    h, _, _ = np.histogram2d(st[:, 0], st[:, 1], bins=8, range=[[0, 1], [0, 1]])
    assert _chi2_p(h.ravel(), (cells / cells.sum() * N).ravel()) > ALPHA


@pytest.mark.parametrize("solid_angle", [False, True], ids=["area", "solid_angle"])
@pytest.mark.parametrize("near", [True, False], ids=["near", "far"])
def test_cube_light_pdf_matches_sampling_pdf(near, solid_angle):
    """The cube's light pdf at BSDF hits equals the density sample_light reports, with faces
    sampled by area or (``solid_angle``, near: above RECT_MIN_SOLID_ANGLE) in solid angle, and
    the mean of 1/pdf, an estimate of the solid angle of the faces the point can see, matches
    a float64 quadrature of it."""
    from jaxpt.kernels import lights

    scale, p = ("2 0.5 2", np.array([0.3, 6.2, 0.5])) if near else ("0.4 0.1 0.4", np.array([0.3, 1.0, 0.5]))
    sc = _light_scene("\nOBJECT 6\ncube\nmaterial 2\nframe 0\nTRANS 0 7 0\nROTAT 10 20 0\n"
                      f"SCALE {scale}\n")
    m = np.asarray(sc.cubes.to_world[int(sc.emitters.prim[0])], np.float64)
    pj = jnp.asarray(p, jnp.float32)
    u = _uniforms(2, 20000, 4)
    ls = jax.vmap(lambda a: sample_light(sc, pj, a[0], a[1], a[2:], solid_angle))(u)
    hit = jax.vmap(lambda w: nearest_hit(sc, pj, w))(ls.wi)
    sp = jax.vmap(lambda h, w: surface_point(sc, h, pj, w))(hit, ls.wi)
    ok = np.asarray(ls.valid & (hit.kind == KIND_CUBE) & (hit.prim == ls.prim))
    assert ok.mean() > 0.99
    pdf = jax.vmap(lambda k, pr, w, t, n: light_pdf(sc, k, pr, pj, w, t, n, solid_angle))(
        hit.kind, hit.prim, ls.wi, hit.t, sp.n)
    # A sample on an edge may be hit on the neighbouring face (another cosine): rare.
    close = np.isclose(np.asarray(pdf), np.asarray(ls.pdf), rtol=2e-3)
    assert close[ok].mean() > 0.999
    q = np.linalg.solve(m[:, :3], p - m[:, 3])
    total = 0.0
    for f in range(6):
        a, sgn = f // 2, (0.5 if f % 2 == 0 else -0.5)
        if not (q[a] > 0.5 if sgn > 0 else q[a] < -0.5):
            continue
        po = np.full(3, -0.5)
        po[a] = sgn
        corner = m[:, :3] @ po + m[:, 3]
        total += _rect_cell_solid_angles(p, corner, m[:, (a + 1) % 3], m[:, (a + 2) % 3], 4).sum()
    inv = np.where(ok, np.asarray(ls.inv_pdf, np.float64), 0.0)
    assert abs(inv.mean() - total) < 4 * inv.std() / np.sqrt(inv.size) + 1e-4 * total
    assert (total > 4 * lights.RECT_MIN_SOLID_ANGLE) if near else (total < lights.RECT_MIN_SOLID_ANGLE)
    if near and solid_angle:  # per face 1/pdf is constant: the spread is only between faces
        assert inv[ok].std() < inv[ok].mean()
