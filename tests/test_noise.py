"""The error estimated from a render's own passes (jaxpt.metrics.PassNoise, RenderSession(noise=True),
``jaxpt render --target-relmse``): the batch-means formulas, and the estimate against the true
relMSE of the seed scene (a reference of 16x the samples, its own noise taken out)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.metrics import PassNoise, relmse
from jaxpt.render import RenderSession, render
from jaxpt.io.scene_file import load_scene, parse_scene

SEED_SCENE = Path(__file__).resolve().parents[1] / "scenes" / "cornell.txt"


def test_pass_noise_is_the_batch_means_formula():
    """Unequal passes: the image is the samples' mean, the variance sum k_p (m_p - m)^2 /
    (P - 1) / n, and relmse the even/odd cross estimate, against numpy written out; None
    before the minimum number of passes."""
    rng = np.random.default_rng(4)
    ks = [3, 1, 4, 1, 5, 9, 2, 6]
    means = [rng.gamma(2.0, 0.3, size=(5, 4, 3)) for _ in ks]
    pn = PassNoise()
    for i, (k, m) in enumerate(zip(ks, means, strict=True)):
        pn.add(m * k, k)
        assert (pn.relmse() is None) == (i < 3)  # from the fourth pass on (two in each half)
    assert pn.variance() is not None and PassNoise().variance() is None
    k = np.array(ks, float)[:, None, None, None]
    mp = np.stack(means)
    n = k.sum()
    m = (k * mp).sum(0) / n
    np.testing.assert_allclose(pn.mean(), m, rtol=1e-12)
    np.testing.assert_allclose(pn.variance(), (k * (mp - m) ** 2).sum(0) / (len(ks) - 1) / n, rtol=1e-10)

    def half(sel):
        kh, mh = k[sel], mp[sel]
        mean = (kh * mh).sum(0) / kh.sum()
        return mean, (kh * (mh - mean) ** 2).sum(0) / (len(kh) - 1)

    (ma, sa), (mb, sb) = half(slice(0, None, 2)), half(slice(1, None, 2))
    want = 0.5 * (np.mean(sa / n / (mb ** 2 + 1e-2)) + np.mean(sb / n / (ma ** 2 + 1e-2)))
    assert pn.relmse() == pytest.approx(want, rel=1e-10)
    assert pn.passes == 8 and pn.samples == sum(ks)
    with pytest.raises(ValueError, match="at least one sample"):
        pn.add(means[0], 0)
    flat = PassNoise()  # a noiseless image: zero
    for _ in range(4):
        flat.add(np.full((2, 2, 3), 2.0), 2)
    assert flat.relmse() == 0.0


@pytest.fixture(scope="module")
def seed_scene_24():
    sc = build_scene(load_scene(SEED_SCENE).with_camera(width=24, height=24))
    return sc, render(sc, spp=16384, key=99, rng="hash").astype(np.float64)


@pytest.mark.parametrize("rng,low,high", [("hash", 0.9, 1.3), ("sobol", 0.95, 1.45)])
def test_estimated_relmse_errs_high_but_close(seed_scene_24, rng, low, high):
    """Seed scene, 24x24, 1 024 spp in 64 passes: the estimate from the passes against the
    relMSE to a 16 384-spp reference (independent samples, another seed), less the reference's
    own share (its variance is 1/16 of the image's). Measured over three seeds: 1.03-1.10x
    with independent samples, 1.14-1.22x with Sobol's (its passes are more alike than
    independent batches). Dividing by the pixel's own mean instead gave 0.88-0.94x: too low.
    The render's image is the one without the estimate, bit for bit."""
    sc, ref = seed_scene_24
    s = RenderSession(sc, spp=1024, key=1, spp_per_pass=16, rng=rng, noise=True)
    for _ in s.passes():
        pass
    img = s.image()
    np.testing.assert_allclose(s.noise.mean(), img, rtol=1e-5, atol=1e-6)
    assert np.array_equal(img, render(sc, spp=1024, key=1, spp_per_pass=16, rng=rng))
    v = s.noise.variance()
    true = relmse(img, ref) - float(np.mean(v * s.noise.samples / 16384 / (ref ** 2 + 1e-2)))
    ratio = s.noise.relmse() / true
    assert low < ratio < high, (ratio, true)
    assert 0.005 < true < 0.02  # the regime the figures are for


def test_noise_sessions_run_passes_enough_to_estimate_from():
    """With noise=True and no spp_per_pass, a pass holds at most spp // 32 samples per cell, and
    at most 16 (a small image would render its spp in a few long passes otherwise, and meet a
    target only after 8 of them); a given spp_per_pass is kept."""
    sc = build_scene(parse_scene(box_scene(res=(16, 16), spp=64)))
    assert RenderSession(sc, spp=64).cfg.spp_per_pass == 64
    assert RenderSession(sc, spp=64, noise=True).cfg.spp_per_pass == 2
    assert RenderSession(sc, spp=16, noise=True).cfg.spp_per_pass == 1
    assert RenderSession(sc, spp=100000, noise=True).cfg.spp_per_pass == 16
    assert RenderSession(sc, spp=64, noise=True, spp_per_pass=16).cfg.spp_per_pass == 16
