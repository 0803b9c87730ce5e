"""Image error metrics (numpy; images are linear-RGB arrays of shape (H, W, 3)).

All metrics compute in float64 and return Python floats (or float64 arrays for
per-tile results). ``img`` is the estimate, ``ref`` the reference.
"""

from __future__ import annotations

import numpy as np

__all__ = ["relmse", "rmse", "mean_delta_e", "block_means", "block_mean_error"]


def _pair(img, ref):
    a = np.asarray(img, dtype=np.float64)
    b = np.asarray(ref, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {a.shape} vs {b.shape}")
    return a, b


def relmse(img, ref, eps: float = 1e-2) -> float:
    """Relative mean squared error.

    ``relmse = mean over all pixels and channels of (img - ref)^2 / (ref^2 + eps)``.
    ``eps`` keeps dark reference pixels from dominating (and avoids division by zero).
    """
    a, b = _pair(img, ref)
    return float(np.mean((a - b) ** 2 / (b * b + eps)))


def rmse(img, ref) -> float:
    """Root mean squared error: ``sqrt(mean over pixels and channels of (img - ref)^2)``."""
    a, b = _pair(img, ref)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def _linear_to_lab(rgb):
    from .image import import_colour

    colour = import_colour()

    cs = colour.RGB_COLOURSPACES["sRGB"]
    encoded = cs.cctf_encoding(np.clip(rgb, 0.0, 1.0))  # sRGB-encoded, in [0, 1]
    xyz = colour.RGB_to_XYZ(encoded, cs, illuminant=cs.whitepoint, apply_cctf_decoding=True)
    return colour.XYZ_to_Lab(xyz, illuminant=cs.whitepoint)


def mean_delta_e(img, ref) -> float:
    """Mean CIEDE2000 colour difference between two linear-RGB images.

    Per image: clip linear RGB to [0, 1], encode with the sRGB transfer function
    (``colour.RGB_COLOURSPACES["sRGB"].cctf_encoding``), convert the encoded values
    to XYZ with ``colour.RGB_to_XYZ(..., "sRGB", apply_cctf_decoding=True)`` and to
    CIE L*a*b* with ``colour.XYZ_to_Lab`` (D65, the sRGB white point; L in [0, 100]).
    Result: ``mean over pixels of colour.delta_E(Lab_img, Lab_ref, method="CIE 2000")``.
    """
    a, b = _pair(img, ref)
    if a.shape[-1] != 3:
        raise ValueError(f"mean_delta_e needs (..., 3) RGB images, got {a.shape}")
    from .image import import_colour

    de = import_colour().delta_E(_linear_to_lab(a), _linear_to_lab(b), method="CIE 2000")
    return float(np.mean(de))


def block_means(img, block: int):
    """Means over non-overlapping ``block x block`` tiles, cropping remainders.

    For an (H, W, ...) image returns shape (H // block, W // block, ...) with
    ``out[i, j] = mean(img[i*block:(i+1)*block, j*block:(j+1)*block])`` per channel;
    the last ``H % block`` rows and ``W % block`` columns are dropped.
    """
    a = np.asarray(img, dtype=np.float64)
    block = int(block)
    if block < 1:
        raise ValueError("block must be >= 1")
    h, w = a.shape[0] // block, a.shape[1] // block
    if h == 0 or w == 0:
        raise ValueError(f"block {block} is larger than the image {a.shape[:2]}")
    a = a[: h * block, : w * block]
    return a.reshape(h, block, w, block, *a.shape[2:]).mean(axis=(1, 3))


def block_mean_error(img, ref, block: int):
    """Relative error of block-averaged images, per tile and channel.

    ``(block_means(img, block) - block_means(ref, block)) / (|block_means(ref, block)| + 1e-3)``,
    shape (H // block, W // block, C). Signed: positive where ``img`` is too bright.
    Large ``block`` averages out noise, so this exposes bias (systematic error).
    """
    a, b = _pair(img, ref)
    bm_img = block_means(a, block)
    bm_ref = block_means(b, block)
    return (bm_img - bm_ref) / (np.abs(bm_ref) + 1e-3)
