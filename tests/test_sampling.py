"""Tests for jaxpt.kernels.sampling: chi-square goodness of fit (Mitsuba style), domains, pdfs, RNG."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

try:
    from jaxpt.kernels import sampling as S
except ImportError:  # running `pytest` without the repository root on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from jaxpt.kernels import sampling as S

# --------------------------------------------------------------------------- chi2 harness

N_SAMPLES = 200_000
# Bonferroni: the number of chi-square tests that must pass in this file.
N_CHI2_TESTS = 13
ALPHA = 0.01 / N_CHI2_TESTS
MIN_EXPECTED = 5.0


def chi2_pvalue(observed, expected, min_expected=MIN_EXPECTED):
    """Pearson chi-square p-value, pooling low-expectation cells as Mitsuba's ChiSquareTest does.

    Cells are visited in order of increasing expected count; cells with expected < min_expected
    go into one pooled cell, and while that pool's expectation is below min_expected it keeps
    absorbing the next cells. A sample in a cell of zero expectation fails outright (p = 0).
    """
    obs = np.asarray(observed, dtype=np.float64).ravel()
    exp = np.asarray(expected, dtype=np.float64).ravel()
    assert obs.shape == exp.shape
    if np.any((exp <= 0.0) & (obs > 0.0)):
        return 0.0
    keep = exp > 0.0
    obs, exp = obs[keep], exp[keep]
    order = np.argsort(exp, kind="stable")
    stat = 0.0
    cells = 0
    pool_o = pool_e = 0.0
    for i in order:
        if exp[i] < min_expected or (0.0 < pool_e < min_expected):
            pool_o += obs[i]
            pool_e += exp[i]
        else:
            stat += (obs[i] - exp[i]) ** 2 / exp[i]
            cells += 1
    if pool_e > 0.0:
        stat += (pool_o - pool_e) ** 2 / pool_e
        cells += 1
    dof = cells - 1
    assert dof > 10, "too few cells for a meaningful test"
    return float(stats.chi2.sf(stat, dof))


def uniforms(seed, n=N_SAMPLES, d=2):
    """Reference uniforms from numpy (independent of the RNG under test), float32 in [0, 1)."""
    return np.random.default_rng(seed).random((n, d), dtype=np.float32)


def run_sampler(fn, u):
    return np.asarray(jax.jit(jax.vmap(fn))(jnp.asarray(u)))


def ring_expected(pdf_of_cos, s_edges, n_phi, n, n_gauss=24):
    """Expected counts on an (s = sin^2 theta, phi) grid of the +z hemisphere for a radial pdf.

    The mass of ring [s0, s1] is 2 pi * int_{c1}^{c0} pdf(c) dc with c = sqrt(1 - s); the
    cosine interval length c0 - c1 = (s1 - s0) / (c0 + c1) is computed without cancellation,
    and the integral by Gauss-Legendre quadrature of the library's pdf function.
    """
    s_edges = np.asarray(s_edges, dtype=np.float64)
    c_edges = np.sqrt(np.maximum(1.0 - s_edges, 0.0))
    dc = np.diff(s_edges) / (c_edges[:-1] + c_edges[1:])
    x, w = np.polynomial.legendre.leggauss(n_gauss)
    c = c_edges[1:, None] + dc[:, None] * (x[None, :] + 1.0) / 2.0
    vals = np.asarray(pdf_of_cos(jnp.asarray(c, dtype=jnp.float32)), dtype=np.float64)
    ring = 2.0 * np.pi * (vals * w[None, :]).sum(axis=1) * dc / 2.0
    return np.repeat(ring[:, None] / n_phi, n_phi, axis=1) * n


def gauss_integral(f, edges, n_gauss=16):
    """Composite Gauss-Legendre integral of the float32 function ``f`` over the panels ``edges``."""
    x, w = np.polynomial.legendre.leggauss(n_gauss)
    a, b = edges[:-1, None], edges[1:, None]
    nodes = a + (b - a) * (x[None, :] + 1.0) / 2.0
    vals = np.asarray(f(jnp.asarray(nodes, dtype=jnp.float32)), dtype=np.float64)
    return float(((vals * w[None, :]) * (b - a) / 2.0).sum())


def ring_observed(dirs, s_edges, n_phi):
    d = dirs.astype(np.float64)
    s = np.clip(d[:, 0] ** 2 + d[:, 1] ** 2, s_edges[0], s_edges[-1])
    phi = np.arctan2(d[:, 1], d[:, 0])
    h, _, _ = np.histogram2d(s, phi, bins=[s_edges, np.linspace(-np.pi, np.pi, n_phi + 1)])
    return h


def check_unit(dirs, tol=2e-6):
    assert np.all(np.isfinite(dirs))
    norm = np.linalg.norm(dirs.astype(np.float64), axis=1)
    assert np.max(np.abs(norm - 1.0)) < tol


def radial_pvalue(dirs, pdf_of_cos, s_max, n_s=40, n_phi=40, tail=True):
    """p-value on an (s, phi) grid over s in [0, s_max], plus a ring [s_max, 1] if ``tail``."""
    s_edges = np.linspace(0.0, s_max, n_s + 1)
    if tail and s_max < 1.0:
        s_edges = np.append(s_edges, 1.0)
    obs = ring_observed(dirs, s_edges, n_phi)
    exp = ring_expected(pdf_of_cos, s_edges, n_phi, len(dirs))
    assert abs(exp.sum() / len(dirs) - 1.0) < 1e-4  # the pdf integrates to 1 over the grid
    return chi2_pvalue(obs, exp)


# --------------------------------------------------------------------------- chi2 tests


def test_concentric_disk_chi2():
    u = uniforms(1)
    p = run_sampler(S.concentric_disk, u).astype(np.float64)
    assert np.all(np.isfinite(p))
    assert np.max(p[:, 0] ** 2 + p[:, 1] ** 2) <= 1.0 + 1e-6
    n = 40
    edges = np.linspace(-1.0, 1.0, n + 1)
    obs, _, _ = np.histogram2d(np.clip(p[:, 0], -1, 1), np.clip(p[:, 1], -1, 1), bins=[edges, edges])
    # area of (cell intersect disk) by fine midpoint quadrature in x of the clipped chord
    m = 400
    xs = (edges[:-1, None] + (np.arange(m)[None, :] + 0.5) / m * (2.0 / n)).ravel()
    half = np.sqrt(np.maximum(1.0 - xs**2, 0.0))
    lo = np.maximum(edges[None, :-1], -half[:, None])
    hi = np.minimum(edges[None, 1:], half[:, None])
    cover = np.maximum(hi - lo, 0.0).reshape(n, m, n).sum(axis=1) * (2.0 / n / m)
    pdf = float(S.concentric_disk_pdf())
    exp = cover * pdf * len(p)
    assert abs(exp.sum() / len(p) - 1.0) < 1e-4
    assert chi2_pvalue(obs, exp) > ALPHA


def test_cosine_hemisphere_chi2():
    d = run_sampler(S.cosine_hemisphere, uniforms(2))
    check_unit(d)
    assert np.all(d[:, 2] >= 0.0)
    assert radial_pvalue(d, S.cosine_hemisphere_pdf, 1.0) > ALPHA


def _phong_s_max(e):
    # P(1 - cos > t) ~ exp(-(e+1) t); beyond s = 2t = 24/(e+1) lies ~1e-5 of the mass
    return min(1.0, 24.0 / (e + 1.0))


@pytest.mark.parametrize("e", [1.0, 20.0, 1000.0])
def test_phong_lobe_chi2(e):
    d = run_sampler(lambda u: S.phong_lobe(u, e), uniforms(3 + int(e)))
    check_unit(d)
    assert np.all(d[:, 2] >= 0.0)
    p = radial_pvalue(d, lambda c: S.phong_lobe_pdf(c, e), _phong_s_max(e))
    assert p > ALPHA


def test_chi2_rejects_wrong_sampler():
    """Negative control: Phong sampled with exponent e but tested against e + 1."""
    e = 20.0
    d = run_sampler(lambda u: S.phong_lobe(u, e), uniforms(77))
    p = radial_pvalue(d, lambda c: S.phong_lobe_pdf(c, e + 1.0), _phong_s_max(e))
    assert p < 1e-6
    # and a cosine sampler is not a uniform-cone(hemisphere) sampler
    d = run_sampler(S.cosine_hemisphere, uniforms(78))
    p = radial_pvalue(d, lambda c: jnp.full_like(c, S.uniform_cone_pdf(0.0)), 1.0)
    assert p < 1e-6


@pytest.mark.parametrize("cos_max", [0.5, 0.99, 0.999999])
def test_uniform_cone_chi2(cos_max):
    c32 = np.float32(cos_max)
    d = run_sampler(lambda u: S.uniform_cone(u, c32), uniforms(10 + int(1000 * cos_max)))
    check_unit(d)
    c = float(c32)
    s_max = (1.0 - c) * (1.0 + c)  # sin^2 of the float32 cap actually passed
    s = d[:, 0].astype(np.float64) ** 2 + d[:, 1].astype(np.float64) ** 2
    assert np.all(s <= s_max * (1.0 + 1e-5))
    assert np.all(d[:, 2] >= c - 1e-7)
    pdf = S.uniform_cone_pdf(c32)
    assert radial_pvalue(d, lambda x: jnp.full_like(x, pdf), s_max, tail=False) > ALPHA


@pytest.mark.parametrize("sin2", [0.25, 1e-12])
def test_uniform_cone_from_sin2_chi2(sin2):
    s2 = np.float32(sin2)
    d = run_sampler(lambda u: S.uniform_cone_from_sin2(u, s2), uniforms(20 + int(100 * sin2)))
    check_unit(d)
    s = d[:, 0].astype(np.float64) ** 2 + d[:, 1].astype(np.float64) ** 2
    assert np.all(s <= float(s2) * (1.0 + 1e-5))
    pdf = S.uniform_cone_pdf_from_sin2(s2)
    assert radial_pvalue(d, lambda x: jnp.full_like(x, pdf), float(s2), tail=False) > ALPHA


def test_uniform_sphere_chi2():
    d = run_sampler(S.uniform_sphere, uniforms(30))
    check_unit(d)
    n_z, n_phi = 40, 40
    z_edges = np.linspace(-1.0, 1.0, n_z + 1)
    phi_edges = np.linspace(-np.pi, np.pi, n_phi + 1)
    obs, _, _ = np.histogram2d(
        np.clip(d[:, 2].astype(np.float64), -1, 1), np.arctan2(d[:, 1], d[:, 0]), bins=[z_edges, phi_edges]
    )
    area = np.outer(np.diff(z_edges), np.diff(phi_edges))  # solid angle of each cell
    exp = area * float(S.uniform_sphere_pdf()) * len(d)
    assert abs(exp.sum() / len(d) - 1.0) < 1e-6
    assert chi2_pvalue(obs, exp) > ALPHA


def test_uniform_triangle_chi2():
    b0, b1 = jax.jit(jax.vmap(S.uniform_triangle))(jnp.asarray(uniforms(40)))
    b0 = np.asarray(b0, dtype=np.float64)
    b1 = np.asarray(b1, dtype=np.float64)
    assert np.all(b0 >= 0) and np.all(b1 >= 0) and np.all(b0 + b1 <= 1.0 + 1e-6)
    n = 40
    edges = np.linspace(0.0, 1.0, n + 1)
    obs, _, _ = np.histogram2d(b0, b1, bins=[edges, edges])
    # area of each cell inside {b0 + b1 <= 1}, by midpoint quadrature of the clipped column
    m = 64
    xs = (edges[:-1, None] + (np.arange(m)[None, :] + 0.5) / m / n).ravel()
    top = np.minimum(edges[None, 1:], 1.0 - xs[:, None])
    cover = np.maximum(top - edges[None, :-1], 0.0).reshape(n, m, n).sum(axis=1) / (n * m)
    exp = cover * float(S.uniform_triangle_pdf(0.5)) * len(b0)
    assert abs(exp.sum() / len(b0) - 1.0) < 1e-6
    assert chi2_pvalue(obs, exp) > ALPHA


# --------------------------------------------------------------------------- pdfs, domains, edges


@pytest.mark.parametrize("e", [1e-3, 1.0, 20.0, 1000.0])
def test_phong_pdf_integrates_to_one(e):
    f = jax.jit(lambda c: S.phong_lobe_pdf(c, e))
    knee = min(1.0, 30.0 / (e + 1.0))
    edges = np.unique(np.concatenate([np.linspace(0.0, 1.0 - knee, 101), np.linspace(1.0 - knee, 1.0, 401)]))
    total = 2.0 * np.pi * gauss_integral(f, edges)
    assert abs(total - 1.0) < 1e-3
    assert float(f(np.float32(-0.5))) == 0.0


def test_other_pdfs_integrate_to_one():
    total = 2 * np.pi * gauss_integral(S.cosine_hemisphere_pdf, np.array([-1.0, 0.0, 1.0]))
    assert abs(total - 1.0) < 1e-5
    for c in [-1.0, 0.0, 0.5, 0.99, 0.999999]:
        c32 = np.float32(c)
        assert abs(float(S.uniform_cone_pdf(c32)) * 2 * np.pi * (1.0 - float(c32)) - 1.0) < 1e-5
    for s2 in [1.0, 0.25, 1e-6, 1e-12, 1e-30]:
        s2 = np.float32(s2)
        omc = float(s2) / (1.0 + np.sqrt(1.0 - float(s2)))
        assert abs(float(S.uniform_cone_pdf_from_sin2(s2)) * 2 * np.pi * omc - 1.0) < 1e-5
    assert abs(float(S.uniform_sphere_pdf()) * 4 * np.pi - 1.0) < 1e-6
    assert abs(float(S.concentric_disk_pdf()) * np.pi - 1.0) < 1e-6
    assert float(S.concentric_disk_pdf(jnp.array([0.9, 0.9]))) == 0.0
    assert abs(float(S.uniform_triangle_pdf(0.5)) - 2.0) < 1e-6


EDGE_U = np.array(
    [[0, 0], [0, 1 - 2**-24], [1 - 2**-24, 0], [1 - 2**-24, 1 - 2**-24], [0.5, 0.5], [1, 1], [2**-24, 0.5]],
    dtype=np.float32,
)


@pytest.mark.parametrize(
    "fn",
    [
        S.cosine_hemisphere,
        S.uniform_sphere,
        lambda u: S.phong_lobe(u, 1e-3),
        lambda u: S.phong_lobe(u, 1e6),
        lambda u: S.uniform_cone(u, 1.0),
        lambda u: S.uniform_cone(u, -1.0),
        lambda u: S.uniform_cone_from_sin2(u, 0.0),
        lambda u: S.uniform_cone_from_sin2(u, 1.0),
    ],
)
def test_edge_inputs_finite_unit(fn):
    d = run_sampler(fn, EDGE_U)
    check_unit(d)
    uu = uniforms(5, 10_000)
    check_unit(run_sampler(fn, uu))


def test_disk_triangle_edges():
    p = run_sampler(S.concentric_disk, EDGE_U)
    assert np.all(np.isfinite(p)) and np.all(np.sum(p.astype(np.float64) ** 2, axis=1) <= 1 + 1e-6)
    b0, b1 = jax.vmap(S.uniform_triangle)(jnp.asarray(EDGE_U))
    assert np.all(np.isfinite(b0)) and np.all(np.asarray(b0) >= 0) and np.all(np.asarray(b1) >= 0)


def test_phong_extreme_exponents():
    # E[1 - cos] = 1/(e+2) for pdf ~ cos^e; 1 - cos recovered as sin^2/(1+cos) (float32-safe)
    for e, seed in [(1e3, 50), (1e5, 51), (1e6, 52)]:
        d = run_sampler(lambda u, e=e: S.phong_lobe(u, e), uniforms(seed)).astype(np.float64)
        check_unit(d)
        s = d[:, 0] ** 2 + d[:, 1] ** 2
        omc = s / (1.0 + d[:, 2])
        assert abs(omc.mean() * (e + 2.0) - 1.0) < 0.02
    c = jnp.array([0.0, 1e-30, 0.5, 1.0, -1.0], dtype=jnp.float32)
    for e in [1e-3, 1.0, 1e6]:
        v = np.asarray(S.phong_lobe_pdf(c, e))
        assert np.all(np.isfinite(v)) and np.all(v >= 0)
        assert abs(v[3] - (e + 1) / (2 * np.pi)) < 1e-5 * (e + 1)


def test_cone_tiny_cap_precision():
    # sin^2 = 1e-12: 1 - cos rounds to 0 in float32, the sin2 form keeps the cap
    d = run_sampler(lambda u: S.uniform_cone_from_sin2(u, np.float32(1e-12)), uniforms(60, 50_000))
    s = d[:, 0].astype(np.float64) ** 2 + d[:, 1].astype(np.float64) ** 2
    # sin^2 theta is uniform on [0, sin2max] for a tiny cap: mean ~ sin2max / 2
    assert abs(s.mean() / 0.5e-12 - 1.0) < 0.02
    assert np.isfinite(float(S.uniform_cone_pdf_from_sin2(0.0)))
    assert np.isfinite(float(S.uniform_cone_pdf(1.0)))


def test_coordinate_system_and_to_world():
    rng = np.random.default_rng(70)
    n = rng.normal(size=(2000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    special = np.array(
        [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [0, 0, -1 + 1e-7], [1e-4, 0, -1], [1, 0, -0.0]],
        dtype=np.float64,
    )
    special[4:6] /= np.linalg.norm(special[4:6], axis=1, keepdims=True)
    n = np.concatenate([n, special]).astype(np.float32)
    t, b = jax.vmap(S.coordinate_system)(jnp.asarray(n))
    t, b, n64 = np.asarray(t, np.float64), np.asarray(b, np.float64), n.astype(np.float64)
    for v in (t, b):
        assert np.max(np.abs(np.linalg.norm(v, axis=1) - 1)) < 1e-5
        assert np.max(np.abs(np.sum(v * n64, axis=1))) < 1e-5
    assert np.max(np.abs(np.sum(t * b, axis=1))) < 1e-5
    assert np.max(np.abs(np.cross(t, b) - n64)) < 1e-5  # right-handed
    # to_world: local z -> n, preserves length and the angle to n
    w = np.asarray(jax.vmap(S.to_world)(jnp.tile(jnp.array([0.0, 0.0, 1.0]), (len(n), 1)), jnp.asarray(n)))
    assert np.max(np.abs(w - n)) < 1e-6
    loc = run_sampler(S.cosine_hemisphere, uniforms(71, len(n)))
    w = np.asarray(jax.vmap(S.to_world)(jnp.asarray(loc), jnp.asarray(n)), np.float64)
    assert np.max(np.abs(np.linalg.norm(w, axis=1) - 1)) < 1e-5
    assert np.max(np.abs(np.sum(w * n64, axis=1) - loc[:, 2])) < 1e-5
    # zero normal: finite
    t0, b0 = S.coordinate_system(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(t0))) and np.all(np.isfinite(np.asarray(b0)))


# --------------------------------------------------------------------------- RNG

N_RNG = 1_000_000


def _rng_block(seed=0, pixel_offset=0, sample=0, bounce=0, purpose=0, n=2):
    pix = jnp.arange(N_RNG, dtype=jnp.uint32) + jnp.uint32(pixel_offset)
    f = jax.jit(jax.vmap(lambda p: S.rand(seed, p, sample, bounce, purpose, n)))
    return np.asarray(f(pix), dtype=np.float64)


def _corr(a, b):
    return abs(float(np.corrcoef(a, b)[0, 1]))


def test_rng_range_moments_histogram():
    u = _rng_block(seed=123, n=4)
    assert u.shape == (N_RNG, 4)
    assert u.min() >= 0.0 and u.max() < 1.0
    x = u.ravel()
    sigma = np.sqrt(1.0 / 12.0 / x.size)
    assert abs(x.mean() - 0.5) < 5 * sigma
    assert abs(x.var() - 1.0 / 12.0) < 5 * np.sqrt(1.0 / 180.0 / x.size)
    h = np.bincount(np.minimum((x * 256).astype(np.int64), 255), minlength=256)
    assert chi2_pvalue(h, np.full(256, x.size / 256.0)) > ALPHA
    # components of one call are uncorrelated
    for i in range(3):
        assert _corr(u[:, i], u[:, i + 1]) < 0.01


def test_rng_no_correlation_between_neighbours():
    base = _rng_block(seed=5, sample=3, bounce=2, purpose=1)[:, 0]
    neighbours = {
        "pixel+1": _rng_block(seed=5, pixel_offset=1, sample=3, bounce=2, purpose=1)[:, 0],
        "sample+1": _rng_block(seed=5, sample=4, bounce=2, purpose=1)[:, 0],
        "bounce+1": _rng_block(seed=5, sample=3, bounce=3, purpose=1)[:, 0],
        "purpose+1": _rng_block(seed=5, sample=3, bounce=2, purpose=2)[:, 0],
        "seed+1": _rng_block(seed=6, sample=3, bounce=2, purpose=1)[:, 0],
    }
    for name, other in neighbours.items():
        assert _corr(base, other) < 0.01, name
        assert np.mean(base == other) < 1e-3, name
    # within one block: pixel p vs p + 1
    assert _corr(base[:-1], base[1:]) < 0.01


def test_rng_deterministic_and_vmappable():
    a = S.rand(1, 2, 3, 4, 5, 6)
    b = jax.jit(S.rand, static_argnums=5)(1, 2, 3, 4, 5, 6)
    c = jax.vmap(lambda p: S.rand(1, p, 3, 4, 5, 6))(jnp.array([2, 7]))[0]
    assert a.shape == (6,) and a.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    # rand element i is exactly uniform_from_u32(hash_u32(seed, pixel, sample, bounce*64+purpose, i))
    h = S.hash_u32(1, 2, 3, 4 * 64 + 5, 2)
    assert float(a[2]) == float(S.uniform_from_u32(h))


def test_uniform_from_u32_edges():
    h = jnp.array([0, 255, 256, 0xFFFFFFFF], dtype=jnp.uint32)
    u = np.asarray(S.uniform_from_u32(h))
    assert u.dtype == np.float32
    assert u[0] == 0.0 and u[1] == 0.0 and u[2] == 2.0**-24
    assert u[3] == np.float32(1.0 - 2.0**-24) and u[3] < 1.0


def test_hash_avalanche():
    rng = np.random.default_rng(80)
    x = jnp.asarray(rng.integers(0, 2**32, size=20_000, dtype=np.uint64).astype(np.uint32))
    h0 = np.asarray(S.hash_u32(np.uint32(9), x))
    assert h0.dtype == np.uint32
    for bit in [0, 7, 16, 31]:
        h1 = np.asarray(S.hash_u32(np.uint32(9), x ^ jnp.uint32(1 << bit)))
        flips = np.unpackbits((h0 ^ h1).view(np.uint8)).reshape(-1, 32).mean(axis=0)
        assert np.all(np.abs(flips - 0.5) < 0.03), (bit, flips)


def test_rng_x64_mode_same_values():
    """Under jax_enable_x64 the dtypes stay uint32/float32 and the numbers are identical."""
    code = textwrap.dedent(
        """
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp, numpy as np
        from jaxpt.kernels import sampling as S
        u = S.rand(1, 2, 3, 4, 5, 6)
        h = S.hash_u32(np.uint32(0xFFFFFFFF), jnp.arange(3), 7)
        d = jax.vmap(S.phong_lobe, in_axes=(0, None))(jnp.full((2, 2), 0.3, jnp.float32), 20.0)
        assert u.dtype == jnp.float32 and h.dtype == jnp.uint32 and d.dtype == jnp.float32, (u.dtype, h.dtype)
        print(repr(np.asarray(u).tolist()), repr(np.asarray(h).tolist()))
        """
    )
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    u = S.rand(1, 2, 3, 4, 5, 6)
    h = S.hash_u32(np.uint32(0xFFFFFFFF), jnp.arange(3), 7)
    assert out.stdout.strip() == f"{np.asarray(u).tolist()!r} {np.asarray(h).tolist()!r}"


def test_threefry_chain_uniform_and_keyed_like_the_hash():
    """The benchmark's comparison generator (``rng="threefry"``): uniform, deterministic,
    different for neighbouring keys, and broadcasting like ``hash_u32``."""
    cells = jnp.arange(1 << 14, dtype=jnp.uint32)
    x = np.asarray(S.uniform_from_u32(S.threefry_chain(7, cells, 3, 2)), np.float64)
    assert x.min() >= 0.0 and x.max() < 1.0
    h = np.bincount(np.minimum((x * 128).astype(np.int64), 127), minlength=128)
    assert chi2_pvalue(h, np.full(128, x.size / 128.0)) > ALPHA
    y = np.asarray(S.uniform_from_u32(S.threefry_chain(7, cells, 3, 3)), np.float64)
    assert _corr(x, y) < 0.03 and np.mean(x == y) < 1e-3
    again = S.threefry_chain(7, cells[:5], 3, 2)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(S.threefry_chain(7, cells, 3, 2))[:5])
    assert S.threefry_chain(jnp.zeros((4, 1), jnp.uint32), jnp.arange(3, dtype=jnp.uint32)).shape == (4, 3)
