"""The Owen-scrambled Sobol sampler (rng "sobol", the default): the points, their
stratification, their uniformity under scrambling, and the renderer with them. (Determinism
across pool sizes, variants and pass splits is tests/test_render.py's, on the default sampler.)

Every statistical check states its tolerance; seeds are fixed."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from conftest import box_scene
from jaxpt.kernels import sampling
from jaxpt.build import build_scene
from jaxpt.render import render
from jaxpt.io.scene_file import parse_scene
from jaxpt.integrator.wavefront import sobol_draw


def _sobol_dim1_reference(i: int) -> int:
    """Dimension 1 of Sobol from its direction numbers v_k = v_{k-1} ^ (v_{k-1} >> 1)."""
    v, r = 1 << 31, 0
    for k in range(32):
        if (i >> k) & 1:
            r ^= v
        v ^= v >> 1
    return r


def test_unscrambled_points_are_sobol():
    """Dimension 0 is the bit reversal (van der Corput), dimension 1 matches the direction
    numbers, on 4096 indices and on a few large ones."""
    i = np.r_[np.arange(4096), [2**20 + 5, 2**31 - 1, 2**32 - 1]].astype(np.uint32)
    d0, d1 = (np.asarray(x) for x in sampling.sobol2_u32(jnp.asarray(i)))
    rev = np.array([int(f"{int(x):032b}"[::-1], 2) for x in i], np.uint64)
    assert np.array_equal(d0.astype(np.uint64), rev)
    ref = np.array([_sobol_dim1_reference(int(x)) for x in i], np.uint64)
    assert np.array_equal(d1.astype(np.uint64), ref)
    assert np.array_equal(np.asarray(sampling.reverse_bits(sampling.reverse_bits(jnp.asarray(i)))), i)


def _is_net(u, m):
    """Whether 2^m points of [0,1)^2 have one point in every elementary interval of area 2^-m."""
    for k in range(m + 1):
        cx = np.floor(u[:, 0] * 2**k).astype(np.int64)
        cell = cx * 2 ** (m - k) + np.floor(u[:, 1] * 2 ** (m - k)).astype(np.int64)
        if not np.array_equal(np.bincount(cell, minlength=2**m), np.ones(2**m, np.int64)):
            return False
    return True


@pytest.mark.parametrize("key", [0, 1, 0xDEADBEEF])
def test_scrambled_prefixes_and_blocks_are_nets(key):
    """The first 2^m samples of a pixel (m = 2..10), and any aligned block of 2^m, are a
    (0, m, 2)-net: the progressive render is stratified at every power of two. 24-bit floats
    (what the renderer uses) keep it for m <= 12."""
    u = np.asarray(sampling.uniform_from_u32(sampling.sobol_u32(jnp.arange(4096, dtype=jnp.uint32), key, 2)),
                   np.float64)
    for m in range(2, 11):
        assert _is_net(u[: 2**m], m), m
    assert _is_net(u[512:768], 8) and _is_net(u[1024:2048], 10)
    # Not a net when the prefix is not a whole block: 3 * 2^6 points cannot fill 2^8 cells.
    assert not _is_net(u[:192], 7)


def test_each_point_is_uniform_over_scrambles():
    """For a fixed sample index, the point over 40 000 scramble keys is uniform on [0,1)^2:
    chi-square on a 16x16 grid (255 dof) above p = 1e-3, for indices 0, 1, 7 and 1000; and
    the two axes, and two dimension pairs of one pixel, are uncorrelated (|r| < 4.5/sqrt(N))."""
    n = 40_000
    keys = np.asarray(sampling.hash_u32(jnp.arange(n, dtype=jnp.uint32), 77))
    for s in (0, 1, 7, 1000):
        u = np.asarray(sampling.uniform_from_u32(sampling.sobol_u32(jnp.uint32(s), jnp.asarray(keys), 2)),
                       np.float64)
        h = np.histogram2d(u[:, 0], u[:, 1], bins=16, range=[[0, 1], [0, 1]])[0].ravel()
        p = stats.chisquare(h).pvalue
        assert p > 1e-3, (s, p)
        assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 4.5 / np.sqrt(n)
    # Two purposes of one vertex, over samples 0..N-1 of one pixel: decorrelated dimensions.
    a = np.asarray(sobol_draw(jnp.uint32(12345), jnp.arange(n, dtype=jnp.uint32), 1, 7, 2), np.float64)
    b = np.asarray(sobol_draw(jnp.uint32(12345), jnp.arange(n, dtype=jnp.uint32), 1, 4, 2), np.float64)
    c = np.corrcoef(np.c_[a, b].T)
    assert np.all(np.abs(c[:2, 2:]) < 4.5 / np.sqrt(n)), c


def test_paired_one_dimensional_purposes_share_a_point():
    """Light pick and face (and lobe and Fresnel) are the two axes of one stratified point."""
    from jaxpt.integrator.wavefront import P_FACE, P_PICK

    s = jnp.arange(256, dtype=jnp.uint32)
    pick = np.asarray(sobol_draw(jnp.uint32(9), s, 2, P_PICK, 1))[:, 0]
    face = np.asarray(sobol_draw(jnp.uint32(9), s, 2, P_FACE, 1))[:, 0]
    assert _is_net(np.c_[pick, face].astype(np.float64), 8)


def test_sobol_renders_converge_to_the_same_image_as_independent_sampling():
    """A lit box, 24x24 at 256 spp: the sobol and hash images agree in mean within 4 standard
    errors of the per-pixel difference, and the sobol image is less noisy: its squared
    difference from a 4096-spp hash reference is at most 0.8 of the hash image's (measured
    0.49, 0.51 and 0.55 for seeds 1, 2 and 3; the reference's own noise is about 0.06 of it)."""
    sc = build_scene(parse_scene(box_scene(res=(24, 24), spp=1)))
    ref = render(sc, spp=4096, key=100, rng="hash").astype(np.float64)
    sob = render(sc, spp=256, key=1, rng="sobol").astype(np.float64)
    hsh = render(sc, spp=256, key=1, rng="hash").astype(np.float64)
    d = (sob - hsh).mean(axis=-1)
    assert abs(d.mean()) < 4 * d.std() / np.sqrt(d.size), (d.mean(), d.std())
    e_sob = np.mean((sob - ref) ** 2)
    e_hash = np.mean((hsh - ref) ** 2)
    assert e_sob < 0.8 * e_hash, (e_sob, e_hash)


def test_sobol_u32_is_the_textbook_composition():
    """``sobol_u32`` folds the bit reversals together; it must equal Burley's composition:
    owen(sobol_d(owen(index, key)), hash_combine(key, d)) for d = 0, 1."""
    i = jnp.asarray(np.r_[np.arange(2048), [2**31 + 3, 2**32 - 1]].astype(np.uint32))
    for key in (0, 77, 0xFFFFFFFF):
        k = jnp.uint32(key)
        shuffled = sampling.owen_scramble(i, k)
        d0, d1 = sampling.sobol2_u32(shuffled)
        want = np.stack([np.asarray(sampling.owen_scramble(d0, sampling._hash_combine(k, 0))),
                         np.asarray(sampling.owen_scramble(d1, sampling._hash_combine(k, 1)))], axis=-1)
        assert np.array_equal(np.asarray(sampling.sobol_u32(i, k, 2)), want), key
