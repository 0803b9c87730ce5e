"""Homogeneous participating media (``SCATTER 1``): Beer-Lambert transmittance, nesting and a
camera inside a medium, energy conservation in a furnace, the optically thin limit, NEE
against plain path tracing, stiff media, and that scenes without media compile no medium code.

The furnaces here are "black mirror" boxes: walls that emit radiance 1 and reflect nothing
(``REFL 1`` with ``SPECRGB 0 0 0``), so the radiance arriving at any object is exactly 1 from
every direction and nothing the object does feeds back into the walls."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from scipy import stats

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.render import RenderSession, render
from jaxpt.io.scene_file import load_scene, parse_scene

BLACK_MIRROR = "1 1 1\nREFL 1\nSPECRGB 0 0 0"  # injected after the walls' RGB
EYE = np.array([0.0, 5.0, 7.5])


def scene_of(text):
    return build_scene(parse_scene(text))


def sphere_obj(i, mat, centre, radius):
    d = 2 * radius
    return (f"\nOBJECT {i}\nsphere\nmaterial {mat}\nframe 0\nTRANS {centre}\nROTAT 0 0 0\n"
            f"SCALE {d} {d} {d}\n")


def medium_mat(i, absorb="0 0 0", scatter=0.0, refr=0.0, ior=1.0):
    return (f"\nMATERIAL {i}\nRGB 0 0 0\nREFR {refr}\nREFRIOR {ior}\nSCATTER 1\nABSCOEFF {absorb}\n"
            f"RSCTCOEFF {scatter}\n")


def black_furnace(mats, objs, res=12, spp=16, depth=64):
    return box_scene(res=(res, res), spp=spp, depth=depth, wall_rgb=BLACK_MIRROR, wall_emit=1.0,
                     light=False, extra_materials=mats, extra_objects=objs, eye="0 5 7.5")


def pixel_rays(res, fovy=30.0, sub=8):
    """Unit directions (res, res, sub*sub, 3) of a stratified grid in every pixel of the box
    camera (VIEW -z, UP +y, square image), following the contract's film mapping."""
    t = math.tan(math.radians(fovy))
    g = (np.arange(sub) + 0.5) / sub
    px = (np.arange(res)[:, None] + g[None, :]).ravel()  # film coordinate in pixels
    sx = -1 + 2 * px / res
    sy = 1 - 2 * px / res
    X, Y = np.meshgrid(sx, sy)  # rows: y (top first), columns: x
    d = np.stack([X * t, Y * t, -np.ones_like(X)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d = d.reshape(res, sub, res, sub, 3).transpose(0, 2, 1, 3, 4).reshape(res, res, sub * sub, 3)
    return d


def sphere_span(o, d, c, r):
    """(t_near, t_far) of rays (o, d) against the sphere (c, r); (0, 0) on a miss; t >= 0."""
    oc = o - c
    b = np.einsum("...i,i->...", d, oc)
    disc = b * b - (oc @ oc - r * r)
    sq = np.sqrt(np.maximum(disc, 0))
    t0, t1 = np.maximum(-b - sq, 0), np.maximum(-b + sq, 0)
    hit = disc > 0
    return np.where(hit, t0, 0.0), np.where(hit, t1, 0.0)


# ---------------------------------------------------------------------------- Beer-Lambert

SLAB = """
MATERIAL 0
RGB 1 1 1
EMITTANCE 1

MATERIAL 1
SCATTER 1
ABSCOEFF {absorb}

CAMERA
RES 8 8
FOVY 1
ITERATIONS 4
FILE s.exr
DEPTH 8
frame 0
EYE 0 0 10
VIEW 0 0 -1
UP 0 1 0

OBJECT 0
cube
material 0
frame 0
TRANS 0 0 -1
ROTAT 0 0 0
SCALE 100 100 0.1

OBJECT 1
cube
material 1
frame 0
TRANS 0 0 2
ROTAT 0 0 0
SCALE 10 10 {thickness}
"""


@pytest.mark.parametrize("nee", [True, False])
def test_beer_lambert_slab(nee):
    """A purely absorbing index-matched slab of thickness 0.5 in front of an emitter of
    radiance 1: every pixel is exp(-sigma_a * 0.5 / cos(theta)) per channel (sigma_a =
    0, 0.7, 4: T = 1, 0.70, 0.135), to rtol 5e-4 (the ray angle varies by < 2e-4 in the
    exponent across a pixel). A pure absorber is integrated exactly: there is no noise."""
    sigma = np.array([0.0, 0.7, 4.0])
    sc = scene_of(SLAB.format(absorb="0 0.7 4", thickness=0.5))
    img = render(sc, spp=4, key=1, nee=nee)
    d = pixel_rays(8, fovy=1.0, sub=1)[:, :, 0]
    expected = np.exp(-sigma * 0.5 / -d[..., 2:3])
    np.testing.assert_allclose(img, expected, rtol=5e-4, atol=1e-6)


def test_nested_media_and_camera_inside():
    """The eye inside an absorbing index-matched sphere A (radius 3) that holds a second one B
    (radius 1, concentric): a camera ray travels in A, enters B, returns to A (B's outer
    medium), then leaves A and meets a wall of radiance 1. Each pixel is the mean over the
    pixel of exp(-sigma_A (l_A - l_B) - sigma_B l_B), with chromatic coefficients including
    a zero channel; tolerance per pixel: 5 standard errors of the jitter noise + 2e-3."""
    s_a, s_b = np.array([0.1, 0.2, 0.3]), np.array([0.5, 0.1, 0.0])
    c = np.array([0.0, 5.0, 5.0])
    mats = medium_mat(2, "0.1 0.2 0.3") + medium_mat(3, "0.5 0.1 0")
    objs = sphere_obj(6, 2, "0 5 5", 3.0) + sphere_obj(7, 3, "0 5 5", 1.0)
    sc = scene_of(black_furnace(mats, objs))
    assert int(sc.media.camera) == 2  # the eye is in A
    assert list(np.asarray(sc.media.outer_sphere)) == [-1, 2]  # leaving B returns to A
    spp = 64
    img = render(sc, spp=spp, key=2)
    d = pixel_rays(12)
    _, far_a = sphere_span(EYE, d, c, 3.0)
    n_b, f_b = sphere_span(EYE, d, c, 1.0)
    l_b = f_b - n_b
    vals = np.exp(-s_a * (far_a - l_b)[..., None] - s_b * l_b[..., None])
    expected, sd = vals.mean(axis=2), vals.std(axis=2)
    err = np.abs(img - expected)
    assert np.all(err < 5 * sd / math.sqrt(spp) + 2e-3), err.max()
    # The same image with the camera-medium rule broken (eye in no medium) would be brighter.
    assert np.mean(img) < np.mean(np.exp(-s_b * l_b[..., None]).mean(axis=2)) - 0.1


# ---------------------------------------------------------------------------- energy


@pytest.mark.parametrize("boundary,nee", [("matched", True), ("matched", False), ("glass", True)])
def test_albedo_one_medium_is_invisible(boundary, nee):
    """A non-absorbing medium (sigma_s = 1, optical diameter 3) in an index-matched or a glass
    (IOR 1.5) sphere inside a black-mirror furnace of radiance 1 is invisible: the mean of the
    pixels is 1 within 1% and within 4 standard errors (from the pixels) + 1e-3. DEPTH 64
    (segments include scattering events and boundary crossings) truncates nothing visible."""
    refr, ior = (0.0, 1.0) if boundary == "matched" else (1.0, 1.5)
    mats = medium_mat(2, "0 0 0", 1.0, refr, ior)
    sc = scene_of(black_furnace(mats, sphere_obj(6, 2, "0 5 5", 1.5)))
    img = render(sc, spp=32, key=3, nee=nee)
    assert np.all(np.isfinite(img))
    centre = img[3:9, 3:9]  # inside the sphere's disk
    se = centre.std() / math.sqrt(centre.size)
    assert abs(centre.mean() - 1) < 0.01, centre.mean()
    assert abs(centre.mean() - 1) < 4 * se + 1e-3, (centre.mean(), se)


def test_thin_medium_darkens_by_absorption():
    """Optically thin limit: in a uniform isotropic field of radiance 1, in-scattering
    replaces out-scattering to first order, so a ray through a thin medium loses
    sigma_a * chord per channel (single scattering; corrections are O(sigma_t * chord) ~ 7%
    here). Sphere radius 1, sigma_a = 0.01, 0.02, 0.04 (chromatic), sigma_s = 0.03: the summed
    darkening of the image per channel is sigma_a * (sum of pixel-mean chords) within 12% + 4
    standard errors (from two seeds). Counting only absorption as a loss is what is tested:
    sigma_t * chord (no in-scattering) is 1.75x to 4x larger and fails."""
    s_a, s_s = np.array([0.01, 0.02, 0.04]), 0.03
    sc = scene_of(black_furnace(medium_mat(2, "0.01 0.02 0.04", s_s), sphere_obj(6, 2, "0 5 5", 1.0),
                                res=12))
    a, b = (render(sc, spp=192, key=k) for k in (1, 2))
    dark = (1 - (a + b) / 2).sum(axis=(0, 1))
    se = np.sqrt(((a - b) ** 2).sum(axis=(0, 1)) / 4)
    n, f = sphere_span(EYE, pixel_rays(12), np.array([0.0, 5.0, 5.0]), 1.0)
    chords = (f - n).mean(axis=2).sum()
    pred = s_a * chords
    assert np.all(np.abs(dark - pred) < 0.12 * pred + 4 * se), (dark, pred, se)
    assert np.all(dark < 0.8 * (s_a + s_s) * chords), dark


# ---------------------------------------------------------------------------- NEE vs PT


def _block_stat(a1, a2, b1, b2, blk):
    def bm(x):
        h = x.shape[0] // blk * blk
        return x[:h, :h].reshape(h // blk, blk, h // blk, blk, 3).mean(axis=(1, 3))

    d = bm((a1 + a2) / 2 - (b1 + b2) / 2)
    noise = (bm(a1 - a2) ** 2 + bm(b1 - b2) ** 2) / 4
    return float(np.sum(d**2) / np.sum(noise)), d.size


def _smoke_box():
    cube = ("\nOBJECT 7\ncube\nmaterial 2\nframe 0\nTRANS 0 4 0\nROTAT 0 20 0\nSCALE 5 5 5\n")
    return scene_of(box_scene(res=(12, 12), spp=4, depth=8, extra_materials=medium_mat(2, "0.1 0.2 0.3", 0.6),
                              extra_objects=cube))


def _medium_txt():
    desc = load_scene(__import__("pathlib").Path(__file__).resolve().parents[1] / "scenes" / "medium.txt")
    return build_scene(dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=12, height=12,
                                                                              depth=8)))


@pytest.mark.parametrize("make", [_smoke_box, _medium_txt], ids=["smoke_box", "medium_txt"])
def test_nee_and_plain_pt_agree_in_medium_scene(make):
    """NEE on and off converge to the same image, DEPTH 8, 12x12: a lit box holding a large
    chromatic smoky index-matched cube (optical size ~3.5; shadow rays from scattering points
    and from the floor pass its boundary with their transmittance), and scenes/medium.txt
    (milky glass sphere, smoky block). Block statistic over 3x3-pixel blocks (48
    block-channels): below the 99.9% quantile of F(48, 48) (~2.5). (Dropping the shadow-ray
    transmittance makes the smoke box fail.)"""
    sc = make()
    nee = [render(sc, spp=96, key=s, nee=True) for s in (1, 2)]
    pt = [render(sc, spp=96, key=s, nee=False) for s in (3, 4)]
    for x in nee + pt:
        assert np.all(np.isfinite(x))
    t, n = _block_stat(*nee, *pt, 3)
    assert t < stats.f.ppf(0.999, n, n), t


# ---------------------------------------------------------------------------- stiff media

STIFF = {
    "dense_scatter_matched": medium_mat(2, "1 1 1", 999.0),  # sigma_t * size = 2e3, albedo 0.999
    "dense_scatter_glass": medium_mat(2, "1 1 1", 999.0, 1.0, 1.5),
    "dense_absorber": medium_mat(2, "1e4 1e4 1e4", 0.0),
    "dense_chromatic": medium_mat(2, "1e4 0 1", 1.0),
}


@pytest.mark.parametrize("kind", sorted(STIFF))
def test_stiff_media_are_finite_and_bounded(kind):
    """Stiff media (behaviour: free paths are ~1e-3 of the object; DEPTH caps the random walk,
    so a dense scatterer renders as a dim translucent object at small DEPTH; a dense absorber
    is black; an absorption of 1e4 on one channel only takes that channel out): a lit box at
    DEPTH 8 gives a finite image with no dropped samples, every path ends within DEPTH
    segments (segments traced <= samples * DEPTH), and the dense absorber's disk is exactly 0."""
    sc = scene_of(box_scene(res=(10, 10), spp=4, depth=8, extra_materials=STIFF[kind],
                            extra_objects=sphere_obj(7, 2, "0 5 2", 1.5)))
    s = RenderSession(sc, spp=8, key=1)
    t0 = time.perf_counter()
    for _ in s.passes():
        pass
    assert time.perf_counter() - t0 < 60
    img = np.asarray(s.image())
    assert np.all(np.isfinite(img)) and s.nonfinite_samples == 0
    assert s.segments <= 8 * 100 * 8, s.segments
    assert img.mean() > 0
    if kind == "dense_absorber":
        assert np.all(img[4:6, 4:6] == 0), img[4:6, 4:6]


# ---------------------------------------------------------------------------- specialisation


def _lowered_text(sc):
    from jaxpt.integrator.passes import pass_step

    s = RenderSession(sc, spp=1)
    return pass_step.lower(*s._args(1), cfg=s.cfg).as_text(debug_info=True)


def test_medium_code_only_in_medium_scenes():
    """A scene without SCATTER 1 (including one whose material sets ABSCOEFF and RSCTCOEFF with
    SCATTER 0) compiles no medium code; a medium scene does."""
    off = "\nMATERIAL 2\nRGB 0.5 0.5 0.5\nSCATTER 0\nABSCOEFF 1 1 1\nRSCTCOEFF 1\n"
    plain = scene_of(box_scene(res=(8, 8), extra_materials=off, extra_objects=sphere_obj(7, 2, "0 4 2", 1)))
    assert plain.media is None and not plain.features.media
    assert "/medium/" not in _lowered_text(plain)  # the scope, not a test name
    smoke = scene_of(box_scene(res=(8, 8), extra_materials=medium_mat(2, "0.1 0.1 0.1", 0.5),
                               extra_objects=sphere_obj(7, 2, "0 4 2", 1)))
    assert smoke.features.media and "media" in smoke.features.names()
    assert "/medium/" in _lowered_text(smoke)


def _two_smoke_cubes():
    cubes = ("\nOBJECT 7\ncube\nmaterial 2\nframe 0\nTRANS -2 4 0\nROTAT 0 20 0\nSCALE 3 3 3\n"
             "\nOBJECT 8\ncube\nmaterial 2\nframe 0\nTRANS 2.5 3 1\nROTAT 10 0 0\nSCALE 2 4 2\n")
    return scene_of(box_scene(res=(8, 8), spp=1, depth=8, extra_materials=medium_mat(2, "0.1 0.2 0.3", 0.6),
                              extra_objects=cubes))


@pytest.mark.parametrize("make, light_y, lanes", [
    (_medium_txt, 9.9, 4096), (_two_smoke_cubes, 9.55, 4096), (_two_smoke_cubes, 9.55, 1000),
    (_two_smoke_cubes, 9.55, 999)])
def test_compacted_shadow_steps_give_the_per_lane_bits(make, light_y, lanes):
    """The pass's shadow transmittance (the steps past the first boundary on the gathered lanes
    only, a group of lanes at a time) equals the one-lane kernel on every lane: random points
    inside and outside the smoke towards random points of the light, in each lane's own
    medium; pool sizes that split into 16 groups, 8 groups and one group. Lanes that need no
    shadow ray get 1. (The same arithmetic in another program: with XLA's CPU code generators
    of today the bits agree, but how a compiler rounds a multiply-add may differ between the
    two, so the check allows a few ulps; a step missed or taken twice is a factor, or 0.)"""
    import jax
    import jax.numpy as jnp

    from jaxpt.kernels import media as medium_k

    sc = make()
    rng = np.random.default_rng(lanes)
    o = rng.uniform([-4.8, 0.2, -4.8], [4.8, 9.5, 4.8], (lanes, 3)).astype(np.float32)
    light = int(sc.emitters.prim[0])
    tgt = np.c_[rng.uniform(-1.4, 1.4, lanes), np.full(lanes, light_y), rng.uniform(-1.4, 1.4, lanes)]
    d = tgt - o
    dist = np.linalg.norm(d, axis=1).astype(np.float32)
    w = (d / dist[:, None]).astype(np.float32)
    kind = np.zeros(lanes, np.int32)
    prim = np.full(lanes, light, np.int32)
    smoke = int(np.nonzero(np.asarray(sc.media.is_medium))[0][-1])
    m0 = rng.choice([-1, smoke], lanes).astype(np.int32)
    need = rng.uniform(size=lanes) < 0.8
    args = tuple(jnp.asarray(a) for a in (o, w, dist, kind, prim, m0))
    one = np.asarray(jax.jit(jax.vmap(lambda *a: medium_k.shadow_transmittance(sc, *a)))(*args))
    pool = jax.jit(lambda *a: medium_k.shadow_transmittance_lanes(sc, *a))(*args, jnp.asarray(need))
    pool = np.asarray(pool)
    np.testing.assert_allclose(pool[need], one[need], rtol=1e-5, atol=1e-30)
    assert np.all(pool[~need] == 1.0)
    through = np.mean((one[need] > 0).any(axis=1) & (one[need] < 1).any(axis=1))
    assert 0.05 < through < 0.95, through  # the rays do cross smoke, and not all of them
