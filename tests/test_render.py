"""Correctness of the path tracer: analytic furnaces, the independent reference, NEE vs
plain path tracing, determinism, thin lens, and specialisation by features.

All renders are small and seeded; every statistical check states its tolerance."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy import stats

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.metrics import block_means
from jaxpt.render import RenderSession, render
from jaxpt.io.scene_file import load_scene, parse_scene

# The independent Mitsuba 3 reference (../shared/refs/sampleScene.ref.exr, 800x800, 4096 spp),
# box-averaged 8x8 (exact for a box-filtered image) and committed so the tests need no
# checkout beside this one.
REF_100 = Path(__file__).resolve().parent / "data" / "sampleScene.ref.100x100.npy"


def scene_of(text, **replace_cam):
    desc = parse_scene(text)
    if replace_cam:
        desc = dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, **replace_cam))
    return build_scene(desc)


def furnace_text(a, k, depth, extra_materials="", extra_objects=""):
    return box_scene(res=(12, 12), spp=8, depth=depth, wall_rgb=f"{a} {a} {a}", wall_emit=k,
                     light=False, extra_materials=extra_materials, extra_objects=extra_objects,
                     eye="0 5 8")


@pytest.mark.parametrize("nee", [True, False])
@pytest.mark.parametrize("a,depth", [(0.5, 1), (0.5, 5), (0.8, 12)])
def test_furnace_analytic(a, depth, nee):
    """Closed box, albedo a, radiance k*a: pixel = k a (1-a^D)/(1-a). Every pixel has that
    expectation, so the pixels are i.i.d. estimates: the image mean must lie within 4 standard
    errors (estimated from the pixels, and required to be below 1%) of the analytic value."""
    k = 1.0
    img = render(scene_of(furnace_text(a, k, depth)), spp=64, key=3, nee=nee)[..., 0]
    expected = k * a * (1 - a**depth) / (1 - a)
    assert np.all(np.isfinite(img))
    sigma = img.std() / np.sqrt(img.size)
    assert sigma < 0.01 * expected
    assert abs(img.mean() - expected) < 4 * sigma + 1e-5 * expected, (img.mean(), expected, sigma)
    if not nee and depth <= 3:  # no roulette before segment 3: zero variance
        np.testing.assert_allclose(img, expected, rtol=1e-5)


SPHERES = {
    "mirror": "RGB 0 0 0\nREFL 1\nSPECRGB 1 1 1",
    "glass": "RGB 0 0 0\nREFR 1\nREFRIOR 1.7\nSPECRGB 1 1 1",
    "glass_high_ior": "RGB 0 0 0\nREFR 1\nREFRIOR 3.5\nSPECRGB 1 1 1",
    "diffuse": "RGB 0.5 0.5 0.5\nEMITTANCE 1",
}


@pytest.mark.parametrize("nee", [True, False])
@pytest.mark.parametrize("kind", sorted(SPHERES))
def test_furnace_invisible_sphere(kind, nee):
    """In a furnace of radiance 1 at large DEPTH (albedo 0.5, emittance 1, D=40: 1 - 2^-40),
    an SPECRGB-1 mirror, a glass sphere of any IOR, or a diffuse sphere of the
    same albedo and emission is invisible: every pixel is 1 (tolerance: 3% on the mean of the
    pixels covering the sphere, and within 4 standard errors estimated from those pixels)."""
    mat = f"\nMATERIAL 2\n{SPHERES[kind]}\n"
    obj = "\nOBJECT 6\nsphere\nmaterial 2\nframe 0\nTRANS 0 5 0\nROTAT 0 0 0\nSCALE 4 4 4\n"
    img = render(scene_of(furnace_text(0.5, 1.0, 40, mat, obj)), spp=32, key=5, nee=nee)
    centre = img[3:9, 3:9]
    assert np.all(np.isfinite(img))
    assert abs(centre.mean() - 1) < 0.03, centre.mean()
    se = centre[..., 0].std() / np.sqrt(centre[..., 0].size)
    assert abs(centre.mean() - 1) < 4 * se + 1e-3, (centre.mean(), se)


def _two_seed_stat(make, ref_blocks, b):
    """Bias statistic: sum of squared block deviations from the reference over the sum of
    squared half-differences of two independent renders (noise); ~1 when unbiased."""
    a, c = make(1), make(2)
    m = block_means((a + c) / 2, b)
    noise = block_means(a - c, b) ** 2 / 4
    return float(np.sum((m - ref_blocks) ** 2) / np.sum(noise)), m, a, c


def seed_desc(res):
    desc = load_scene(Path(__file__).resolve().parents[1] / "scenes" / "cornell.txt")
    return dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=res, height=res))


@pytest.fixture(scope="module")
def reference_100():
    return np.load(REF_100)


@pytest.mark.parametrize("light_sampling", ["area", "solid_angle"])
def test_seed_scene_matches_independent_reference(reference_100, light_sampling):
    """The seed scene at 100x100 (the 800x800 Mitsuba reference, 8x8-averaged), 2x32 spp,
    10x10-pixel blocks (300 block-channels): the ratio T of squared block errors to the
    two-seed noise estimate follows roughly F(300, 300) when unbiased; we require T below its
    99.9% quantile (~1.45), and the image mean within 1% per channel. Both ways of sampling
    the cube light (its faces that the point sees by area; near faces by solid angle)."""
    sc = build_scene(seed_desc(100))
    ref_b = block_means(reference_100, 10)
    t, m, a, c = _two_seed_stat(lambda s: render(sc, spp=32, key=s, light_sampling=light_sampling), ref_b, 10)
    limit = stats.f.ppf(0.999, ref_b.size, ref_b.size)
    assert t < limit, (t, limit)
    mean = (a + c).mean(axis=(0, 1)) / 2
    np.testing.assert_allclose(mean, reference_100.mean(axis=(0, 1)), rtol=0.01)
    if light_sampling == "area":
        # The same test must catch a biased estimator: truncating paths at depth 4.
        t_bad, *_ = _two_seed_stat(lambda s: render(sc, spp=32, key=s, depth=4), ref_b, 10)
        assert t_bad > 3 * limit, t_bad


def test_nee_and_plain_pt_agree_and_nee_wins(reference_100):
    """NEE on and off converge to the same image (block statistic as above, 5x5 blocks of a
    50x50 render) and NEE has the lower relMSE against the reference at equal spp."""
    sc = build_scene(seed_desc(50))
    ref50 = reference_100.reshape(50, 2, 50, 2, 3).mean(axis=(1, 3))
    nee = [render(sc, spp=32, key=s, nee=True) for s in (1, 2)]
    pt = [render(sc, spp=32, key=s, nee=False) for s in (1, 2)]
    d = block_means((nee[0] + nee[1]) / 2 - (pt[0] + pt[1]) / 2, 5)
    noise = (block_means(nee[0] - nee[1], 5) ** 2 + block_means(pt[0] - pt[1], 5) ** 2) / 4
    t = float(np.sum(d**2) / np.sum(noise))
    assert t < stats.f.ppf(0.999, d.size, d.size), t

    def relmse(x):
        return float(np.mean((x - ref50) ** 2 / (ref50**2 + 1e-2)))

    assert relmse(nee[0]) < 0.8 * relmse(pt[0]), (relmse(nee[0]), relmse(pt[0]))


def test_determinism_pool_size_and_variant():
    """Same seed: same bits, whatever the pool size or compaction variant. (Pool sizes are
    rounded up to whole blocks of lanes: before that, 333 and 328 lanes gave pixels one ulp off
    on an AMD EPYC with 512-bit vectors, from the samples the loops' scalar remainder traced.)"""
    sc = scene_of(box_scene(res=(16, 12), spp=6))
    pools = [RenderSession(sc, spp=6, pool_size=n).cfg.pool_size for n in (1, 32, 33, 333)]
    assert pools == [32, 32, 64, 352]
    assert RenderSession(sc, spp=6, pool_size=4096, spp_per_pass=1).cfg.pool_size == 192  # 16x12 cells
    a = render(sc, spp=6, key=7, pool_size=4096)
    b = render(sc, spp=6, key=7, pool_size=333)
    assert np.array_equal(a, render(sc, spp=6, key=7, pool_size=328))
    c = render(sc, spp=6, key=7, pool_size=4096, variant="mask")
    d = render(sc, spp=6, key=8, pool_size=4096)
    assert np.array_equal(a, b) and np.array_equal(a, c)
    for variant in ("compact", "sort"):
        assert np.array_equal(a, render(sc, spp=6, key=7, pool_size=1000, variant=variant)), variant
    assert not np.array_equal(a, d)
    # A different pass split only reorders float sums.
    e = render(sc, spp=6, key=7, spp_per_pass=4)
    np.testing.assert_allclose(a, e, rtol=1e-5, atol=1e-6)


def test_progressive_session_matches_render():
    sc = scene_of(box_scene(res=(8, 8), spp=4))
    s = RenderSession(sc, spp=4, key=2, spp_per_pass=1)
    seen = [p.spp_done for p in s.passes()]
    assert seen == [1, 2, 3, 4]
    np.testing.assert_allclose(s.image(), render(sc, spp=4, key=2, spp_per_pass=1))


def test_aperture_zero_is_pinhole():
    """APERTURE 0 renders the pinhole's bits (8x8, 2 spp: the program of the float32 render in
    test_float64_mode_matches_float32)."""
    base = box_scene(res=(8, 8), spp=2)
    pin = render(scene_of(base), spp=2, key=1)
    lens0 = render(scene_of(base.replace("DEPTH 8\n", "DEPTH 8\nFOCAL 6\nAPERTURE 0\n")), spp=2, key=1)
    assert np.array_equal(pin, lens0)


def _edge_scene(focal, aperture):
    """An emissive square (x < 0 half of the view) at distance 10, nothing else: DEPTH 1."""
    return f"""
MATERIAL 0
RGB 1 1 1
EMITTANCE 1

CAMERA
RES 40 4
FOVY 5
ITERATIONS 1
FILE e.exr
DEPTH 1
FOCAL {focal}
APERTURE {aperture}
frame 0
EYE 0 0 10
VIEW 0 0 -1
UP 0 1 0

OBJECT 0
cube
material 0
frame 0
TRANS -5 0 0
ROTAT 0 0 0
SCALE 10 10 0.01
"""


def test_focal_plane_stays_sharp():
    """A thin lens focused on the emitter's edge keeps it as sharp as the pinhole (edge
    width <= 2 pixels); focused far from it, the edge blurs over many pixels."""
    def edge_width(img):
        prof = img[:, :, 0].mean(axis=0)
        return int(np.sum((prof > 0.05) & (prof < 0.95)))

    pin = render(scene_of(_edge_scene(0, 0)), spp=64, key=1)
    sharp = render(scene_of(_edge_scene(10.0, 1.0)), spp=64, key=1)
    blur = render(scene_of(_edge_scene(3.0, 1.0)), spp=64, key=1)
    assert edge_width(pin) <= 2 and edge_width(sharp) <= 2, (edge_width(pin), edge_width(sharp))
    assert edge_width(blur) >= 8, edge_width(blur)


def test_depth_zero_and_one():
    """DEPTH 1 shows only emitters seen directly; DEPTH 0 is black."""
    txt = box_scene(res=(12, 12), spp=2, depth=1)
    img = render(scene_of(txt), spp=2, key=0)
    assert img.max() == 15.0 and img.min() == 0.0 and np.all(img <= 15.0)
    assert np.mean(img == 0.0) > 0.5  # the walls are black: nothing is reflected
    assert render(scene_of(txt), spp=1, key=0, depth=0).max() == 0.0


def test_filters_preserve_flat_field():
    """tent and gaussian filters are normalised and the film is grown by their radius: in a
    uniform field of radiance 0.5 the image mean, and the mean of the border ring of pixels,
    are 0.5 within 4 standard errors (splatting independent samples adds noise, not bias)."""
    sc = scene_of(furnace_text(0.5, 1.0, 1))
    for f in ("tent", "gaussian"):
        img = render(sc, spp=16, key=1, filter=f)[..., 0]
        ring = np.concatenate([img[0], img[-1], img[1:-1, 0], img[1:-1, -1]])
        for part in (img.ravel(), ring):
            se = part.std() / np.sqrt(part.size)
            assert abs(part.mean() - 0.5) < 4 * se + 1e-6, (f, part.mean(), se)


def _lowered_text(sc, rng="sobol"):
    from jaxpt.integrator.passes import pass_step

    s = RenderSession(sc, spp=1, rng=rng)
    return pass_step.lower(*s._args(1), cfg=s.cfg).as_text(debug_info=True)


@pytest.mark.parametrize("rng,ratio", [("sobol", 1.2), ("hash", 1.3)])
def test_program_leaves_out_unused_features(rng, ratio):
    """The diffuse-only program lacks glass, mirror, glossy and thin-lens code and is
    clearly smaller than one with all of them: by more than ``ratio`` in lowered text (measured
    1.25 with the Sobol sampler, whose draws are a larger share of both programs, and 1.38 with
    the counter hash)."""
    diffuse = _lowered_text(scene_of(box_scene(res=(8, 8))), rng)
    mats = ("\nMATERIAL 2\nREFR 1\nREFRIOR 1.5\n\nMATERIAL 3\nREFL 1\n\n"
            "MATERIAL 4\nREFL 1\nSPECX 50\n")
    objs = "".join(f"\nOBJECT {7 + i}\nsphere\nmaterial {2 + i}\nframe 0\nTRANS {2 * i - 2} 2 0\n"
                   "ROTAT 0 0 0\nSCALE 1 1 1\n" for i in range(3))
    full = _lowered_text(scene_of(box_scene(res=(8, 8), extra_materials=mats, extra_objects=objs,
                                            camera_extra="FOCAL 8\nAPERTURE 0.2\n")), rng)
    for scope in ("lobe_glass", "lobe_mirror", "lobe_glossy", "thin_lens", "shape_sphere"):
        assert scope not in diffuse, scope
        assert scope in full, scope
    assert "shape_mesh" not in diffuse and "emitter_mesh" not in diffuse
    assert len(full) > ratio * len(diffuse), (len(full), len(diffuse))


@pytest.mark.parametrize("light_sampling", ["area", "solid_angle"])
def test_float64_mode_matches_float32(light_sampling):
    """A float64 build renders the same estimator (same random numbers) within 2e-3 (float64
    takes XLA's atan2 where float32 takes the polynomial one)."""
    with jax.enable_x64(True):
        sc64 = build_scene(parse_scene(box_scene(res=(8, 8), spp=2)), dtype=np.float64)
        img64 = render(sc64, spp=2, key=4, light_sampling=light_sampling)
    img32 = render(scene_of(box_scene(res=(8, 8), spp=2)), spp=2, key=4, light_sampling=light_sampling)
    assert img64.dtype == np.float32  # images are returned as float32
    np.testing.assert_allclose(img32, img64, rtol=2e-3, atol=2e-3)


def test_threefry_rng_renders_the_same_image_within_noise():
    """rng="threefry" (the generator the counter hash is measured against in docs/PERF.md)
    draws other numbers, so the image differs, but only by noise: the two means agree within
    4 standard errors of the per-pixel difference (the image's structure cancels in it)."""
    from jaxpt.render import RenderSession

    scene = build_scene(parse_scene(box_scene(res=(16, 16), spp=1)))
    imgs = {}
    for rng in ("hash", "threefry"):
        s = RenderSession(scene, spp=64, key=3, rng=rng)
        for _ in s.passes():
            pass
        imgs[rng] = s.image().astype(np.float64)
    d = (imgs["hash"] - imgs["threefry"]).mean(axis=-1)
    assert np.abs(d).max() > 0
    se = d.std() / np.sqrt(d.size)
    assert abs(d.mean()) < 4 * se, (d.mean(), se)
    with pytest.raises(ValueError, match="unknown rng"):
        RenderSession(scene, spp=1, rng="mt19937")


def test_a_bad_option_gives_one_message_at_every_entry_point():
    """Every string option is checked by ``jaxpt.options.check``, before anything compiles:
    the message names the option, the bad value and the allowed values, whichever entry point
    it came through (``reduction`` too without ``devices``, where it used to pass unchecked)."""
    import re

    from jaxpt import options
    from jaxpt.converge import convergence
    from jaxpt.grad import camera_gradient
    from jaxpt.integrator.wavefront import PassConfig
    from jaxpt.kernels.film import FilmLayout

    desc = parse_scene(box_scene(res=(4, 4), spp=1))
    scene = build_scene(desc)

    def message(name, value):
        allowed = ", ".join(repr(v) for v in options.CHOICES[name])
        return re.escape(f"unknown {name} {value!r}; expected one of {allowed}")

    for name in ("filter", "variant", "reduction", "rng", "light_sampling"):
        for call in (RenderSession, render):
            with pytest.raises(ValueError, match=message(name, "nope")):
                call(scene, spp=1, **{name: "nope"})
    for name in ("gradient", "loop"):
        with pytest.raises(ValueError, match=message(name, "nope")):
            render(scene, spp=1, **{name: "nope"})
    with pytest.raises(ValueError, match=message("gradient", "nope")):
        camera_gradient(scene, "fovy", spp=1, gradient="nope")
    with pytest.raises(ValueError, match=message("wrt", "zoom")):
        camera_gradient(scene, "zoom", spp=1)
    for name in ("filter", "variant", "rng"):
        with pytest.raises(ValueError, match=message(name, "nope")):
            convergence(desc, spp_points=[1], **{name: "nope"})
    with pytest.raises(ValueError, match=message("filter", "nope")):
        FilmLayout(4, 4, "nope")
    layout = FilmLayout(4, 4, "box")
    for name in ("variant", "loop", "rng", "light_sampling", "dropped", "lens"):
        with pytest.raises(ValueError, match=message(name, "nope")):
            PassConfig(layout=layout, spp_per_pass=1, depth=1, nee=True, pool_size=32, **{name: "nope"})
    with pytest.raises(ValueError, match=re.escape("unknown gradient 'nope'; expected one of 'none'")):
        PassConfig(layout=layout, spp_per_pass=1, depth=1, nee=True, pool_size=32, gradient="nope")
    with pytest.raises(ValueError, match=message("rng", None)):
        RenderSession(scene, spp=1, rng=None)


def test_execution_groups_how_a_render_runs():
    """``jaxpt.Execution`` and its fields given as keywords configure the same session, the
    keywords replacing the Execution's fields; a keyword that is no option is a TypeError; the
    image is the same either way."""
    from jaxpt import Execution

    sc = scene_of(box_scene(res=(8, 8), spp=2))
    ex = Execution(pool_size=64, spp_per_pass=1, variant="mask")
    a = RenderSession(sc, spp=2, execution=ex)
    b = RenderSession(sc, spp=2, pool_size=64, spp_per_pass=1, variant="mask")
    assert a.cfg == b.cfg and a.execution == b.execution == ex
    assert RenderSession(sc, spp=2, execution=ex, pool_size=32).cfg.pool_size == 32  # (64 at most here)
    for call in (RenderSession, render):
        with pytest.raises(TypeError, match="unexpected keyword argument 'pool'"):
            call(sc, spp=2, pool=64)
    with pytest.raises(ValueError, match="unknown variant 'nope'"):
        Execution(variant="nope")
    np.testing.assert_array_equal(render(sc, spp=2, key=1, execution=ex),
                                  render(sc, spp=2, key=1, **dataclasses.asdict(ex)))
