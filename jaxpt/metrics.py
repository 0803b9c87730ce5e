"""Image error metrics (numpy; images are linear-RGB arrays of shape (H, W, 3)).

All metrics compute in float64 and return Python floats (or float64 arrays for
per-tile results). ``img`` is the estimate, ``ref`` the reference.
"""

from __future__ import annotations

import numpy as np

__all__ = ["relmse", "rmse", "mean_delta_e", "block_means", "block_mean_error", "PassNoise"]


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
    from .io.image import import_colour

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
    from .io.image import import_colour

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


def _welford(mean, m2, m_p, w, k):
    """One weighted Welford step: a batch mean ``m_p`` of ``k`` samples, ``w = k / (n + k)``."""
    delta = m_p - mean
    mean = mean + delta * w
    return mean, m2 + k * delta * (m_p - mean)


def _cross_relmse(ma, sa, mb, sb, n, eps):
    """Each half's variance of the image over the other half's mean squared, averaged."""
    return 0.5 * ((sa / n / (mb * mb + eps)).mean() + (sb / n / (ma * ma + eps)).mean())


_JITTED: dict = {}


def _on_device(name, fn):
    """``fn`` jitted (lazily: this module needs JAX only for device arrays)."""
    if name not in _JITTED:
        import jax

        _JITTED[name] = jax.jit(fn)
    return _JITTED[name]


class _Batches:
    """Weighted Welford over batches: n samples, P batches, mean, M2 = sum k_p (m_p - mean)^2.
    The arrays stay where the batches come from: numpy (float64) or a JAX device."""

    def __init__(self):
        self.n, self.passes, self.mean, self.m2 = 0, 0, None, None

    def add(self, m_p, k, device: bool):
        if self.mean is None:
            self.mean, self.m2 = m_p, m_p * 0
        else:
            step = _on_device("welford", _welford) if device else _welford
            self.mean, self.m2 = step(self.mean, self.m2, m_p, k / (self.n + k), float(k))
        self.n += k
        self.passes += 1

    def sigma2(self):
        """The per-sample variance: M2 / (P - 1)."""
        return self.m2 / (self.passes - 1)


class PassNoise:
    """The error of a progressive render estimated from its passes, with no reference.

    Each pass p adds ``k_p`` samples per pixel, whose mean ``m_p = pass_sum / k_p`` is an
    independent estimate of the pixel with variance ``sigma^2 / k_p`` (independent samples).
    The passes are batches (batch means): over ``P`` passes and ``n = sum k_p`` samples, the
    image is ``m = sum k_p m_p / n`` and ``M2 = sum k_p (m_p - m)^2`` (weighted Welford
    updates: in float64 for numpy arrays, on the device for JAX ones), so
    ``sigma^2 ~ M2 / (P - 1)`` and ``variance() = sigma^2 / n`` per pixel and channel
    (unbiased for P >= 2 passes of any sizes).

    ``relmse(eps)`` estimates :func:`relmse` against the true image, whose ``ref^2`` it
    cannot know. Dividing each pixel's variance by its own ``m^2`` is biased low: a rare bright
    sample raises a pixel's variance and its mean together (measured 0.37-0.43 of the true
    relMSE at 64 spp on the seed scene, 0.88-0.94 at 1 024). So the passes are split in two,
    even and odd, which share no samples, and each half's variance is divided by the other
    half's mean:

        relmse ~ 1/2 sum over h of mean( sigma_h^2 / n / (m_other(h)^2 + eps) ).

    That is nearly unbiased where the error is small, and errs high where it is large (a noisy
    mean in the denominator): on the seed scene, 1.03-1.12x the true relMSE at relMSE 1e-3 to
    1e-2, 1.2-1.3x at 0.05, 1.5-2x at 0.2 (docs/CONVERGENCE.md). So as a stopping
    rule it stops late rather than early.

    With independent samples (``rng="hash"``) the batches are what the formula assumes. With the
    stratified Sobol sampler (the default) the passes' means are more alike than independent
    ones, and the estimate is higher still (1.04-1.09x at 1e-3, 1.14-1.22x at 1e-2, 1.4-1.55x at
    0.04). A bias (a clamp, a missing light path) does not show: this is the noise only.
    ``relmse`` returns None before ``min_passes`` passes (at least 4: two in each half).
    """

    def __init__(self, min_passes: int = 4):
        self.min_passes = max(4, int(min_passes))
        self._half = (_Batches(), _Batches())
        self._device = False
        self._last_sum = 0  # the running sum that add_running_sum saw last

    @property
    def passes(self) -> int:
        return self._half[0].passes + self._half[1].passes

    @property
    def samples(self) -> int:
        return self._half[0].n + self._half[1].n

    def add(self, pass_sum, k: int) -> None:
        """Add one pass: ``pass_sum`` (H, W, C), the sum of its ``k`` samples per pixel. A numpy
        array is kept in float64 on the host; a JAX array stays on its device, in its dtype (a
        render's passes: no copy to the host, which cost 4x the render's time on an H200)."""
        k = int(k)
        if k < 1:
            raise ValueError(f"a pass has at least one sample per pixel, got k={k}")
        if self.passes == 0:
            self._device = not isinstance(pass_sum, (np.ndarray, np.generic, float, int))
        if self._device:
            m_p = pass_sum / float(k)
        else:
            m_p = np.asarray(pass_sum, dtype=np.float64) / k
        self._half[self.passes % 2].add(m_p, k, self._device)

    def add_running_sum(self, running_sum, spp_done: int) -> None:
        """Add the pass that brought a render's running sum (H, W, C) to ``running_sum`` and its
        samples per pixel to ``spp_done``: the pass is the increment since the last call. A
        JAX array must not be donated afterwards (``RenderSession.device_sum`` is a copy)."""
        self.add(running_sum - self._last_sum, int(spp_done) - self.samples)
        self._last_sum = running_sum

    def mean(self):
        """The image: the mean of every sample added, (H, W, C) float64 (None before a pass)."""
        a, b = self._half
        if a.mean is None:
            return None
        if b.mean is None:
            return np.asarray(a.mean, np.float64)
        return (a.n * np.asarray(a.mean, np.float64) + b.n * np.asarray(b.mean, np.float64)) / (a.n + b.n)

    def variance(self):
        """Per-pixel variance of the image's estimate, (H, W, C) float64 (None below 2 passes)."""
        if self.passes < 2:
            return None
        a, b = self._half
        ma, m2a, mb, m2b = (np.asarray(x, np.float64) for x in (a.mean, a.m2, b.mean, b.m2))
        n = a.n + b.n
        m2 = m2a + m2b + (a.n * b.n / n) * (ma - mb) ** 2  # the halves combined
        return m2 / (self.passes - 1) / n

    def relmse(self, eps: float = 1e-2) -> float | None:
        """Estimated relMSE of the image (:func:`relmse`'s formula), or None below ``min_passes``."""
        if self.passes < self.min_passes:
            return None
        a, b = self._half
        fn = _on_device("cross", _cross_relmse) if self._device else _cross_relmse
        return float(fn(a.mean, a.sigma2(), b.mean, b.sigma2(), float(self.samples), float(eps)))
