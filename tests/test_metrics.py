"""Tests for jaxpt.metrics against hand-computed values and direct colour-science computations."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

try:
    from jaxpt import metrics as M
except ImportError:  # running `pytest` without the repository root on sys.path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from jaxpt import metrics as M
from jaxpt.io.image import import_colour  # noqa: E402  (colour-science without its matplotlib warning)

colour = import_colour()

REF = np.array([[[1.0, 0.0, 2.0], [0.5, 0.5, 0.5]]])
IMG = np.array([[[2.0, 0.0, 2.0], [0.5, 1.5, 0.0]]])
# differences: [1, 0, 0], [0, 1, -0.5]; ref^2 + 0.01: [1.01, 0.01, 4.01], [0.26, 0.26, 0.26]


def test_relmse_hand_values():
    expected = (1.0 / 1.01 + 1.0 / 0.26 + 0.25 / 0.26) / 6.0
    assert M.relmse(IMG, REF) == pytest.approx(expected, rel=1e-12)
    # eps = 1: (1/2 + 1/1.25 + 0.25/1.25) / 6
    assert M.relmse(IMG, REF, eps=1.0) == pytest.approx((0.5 + 0.8 + 0.2) / 6.0, rel=1e-12)
    assert M.relmse(REF, REF) == 0.0
    assert isinstance(M.relmse(IMG, REF), float)


def test_rmse_hand_values():
    assert M.rmse(IMG, REF) == pytest.approx(np.sqrt((1.0 + 1.0 + 0.25) / 6.0), rel=1e-12)
    assert M.rmse(REF, REF) == 0.0
    assert M.rmse(np.zeros((2, 2, 3)), np.full((2, 2, 3), 3.0)) == pytest.approx(3.0)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        M.rmse(np.zeros((2, 2, 3)), np.zeros((2, 3, 3)))


def test_block_means_hand_values():
    img = np.stack([np.arange(20.0).reshape(4, 5), np.ones((4, 5)), -np.arange(20.0).reshape(4, 5)], -1)
    bm = M.block_means(img, 2)  # the last column is cropped
    assert bm.shape == (2, 2, 3)
    np.testing.assert_allclose(bm[..., 0], [[3.0, 5.0], [13.0, 15.0]])
    np.testing.assert_allclose(bm[..., 1], 1.0)
    np.testing.assert_allclose(bm[..., 2], -bm[..., 0])
    np.testing.assert_allclose(M.block_means(img, 1), img)
    np.testing.assert_allclose(M.block_means(img, 4)[..., 0], [[(0 + 1 + 2 + 3) / 4 + 7.5]])
    with pytest.raises(ValueError):
        M.block_means(img, 5)


def test_block_mean_error_hand_values():
    ref = np.full((4, 4, 3), 2.0)
    img = np.full((4, 4, 3), 2.5)
    err = M.block_mean_error(img, ref, 2)
    assert err.shape == (2, 2, 3)
    np.testing.assert_allclose(err, 0.5 / 2.001, rtol=1e-12)
    # per-tile: only the top-left tile is off, by -1 on average in channel 0 of a zero reference
    img = np.zeros((4, 4, 3))
    img[0, 0, 0] = -4.0
    err = M.block_mean_error(img, np.zeros((4, 4, 3)), 2)
    expected = np.zeros((2, 2, 3))
    expected[0, 0, 0] = -1.0 / 1e-3
    np.testing.assert_allclose(err, expected, rtol=1e-12)
    # negative reference: relative to |ref|
    err = M.block_mean_error(np.full((2, 2, 1), -1.0), np.full((2, 2, 1), -2.0), 2)
    np.testing.assert_allclose(err, [[[1.0 / 2.001]]], rtol=1e-12)


def test_delta_e_identical_is_zero():
    rng = np.random.default_rng(0)
    img = rng.random((5, 7, 3)) * 1.5
    assert M.mean_delta_e(img, img) == 0.0
    # clipping: everything above 1 (below 0) is the same colour as 1 (0)
    assert M.mean_delta_e(np.full((2, 2, 3), 3.0), np.ones((2, 2, 3))) == pytest.approx(0.0, abs=1e-9)
    assert M.mean_delta_e(np.full((2, 2, 3), -1.0), np.zeros((2, 2, 3))) == pytest.approx(0.0, abs=1e-9)


def test_delta_e_white_black_is_100():
    # L* 100 vs 0 with a* = b* = 0: S_L = 1 at mean L* = 50, so CIEDE2000 = 100
    assert M.mean_delta_e(np.ones((1, 1, 3)), np.zeros((1, 1, 3))) == pytest.approx(100.0, abs=1e-3)


def _direct_lab(linear_rgb):
    encoded = colour.cctf_encoding(np.clip(linear_rgb, 0.0, 1.0), function="sRGB")
    xyz = colour.sRGB_to_XYZ(encoded, apply_cctf_decoding=True)
    return colour.XYZ_to_Lab(xyz, colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"])


def test_delta_e_known_pairs_match_colour():
    a = np.array([[[0.2, 0.4, 0.6], [0.9, 0.1, 0.1]], [[0.05, 0.05, 0.05], [0.3, 0.8, 0.2]]])
    b = np.array([[[0.25, 0.35, 0.6], [0.8, 0.15, 0.1]], [[0.06, 0.04, 0.05], [0.3, 0.8, 0.25]]])
    per_pixel = colour.delta_E(_direct_lab(a), _direct_lab(b), method="CIE 2000")
    assert per_pixel.shape == (2, 2) and np.all(per_pixel > 0.1)
    assert M.mean_delta_e(a, b) == pytest.approx(float(per_pixel.mean()), rel=1e-6)
    assert M.mean_delta_e(a, b) == pytest.approx(M.mean_delta_e(b, a), rel=1e-9)  # symmetric
    # a single pair on its own
    assert M.mean_delta_e(a[:1, :1], b[:1, :1]) == pytest.approx(float(per_pixel[0, 0]), rel=1e-6)
