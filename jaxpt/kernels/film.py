"""The film: sample cells, reconstruction filters and the per-pass resolve.

A pass draws ``k`` samples in every *cell*; cells tile the image grown by the filter's radius
``m`` (0 box, 1 tent, 2 gaussian), so film points just outside the image reach the border
pixels. Each sample's radiance is stored in its own slot of a pass buffer (no float
scatter-add, hence no order dependence), and ``resolve`` sums the slots into pixels with the
filter weights in a fixed order: the image is bit-for-bit independent of pool size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp

from .. import options

GAUSS_SIGMA = 0.5
GAUSS_RADIUS = 2.0
_GAUSS_Z = GAUSS_SIGMA * math.sqrt(2 * math.pi) * math.erf(GAUSS_RADIUS / (GAUSS_SIGMA * math.sqrt(2)))


@dataclass(frozen=True)
class FilmLayout:
    """Static film geometry: image size, filter and the cell grid."""

    width: int
    height: int
    filter: options.Filter

    def __post_init__(self):
        options.check("filter", self.filter)

    @property
    def margin(self) -> int:
        return {"box": 0, "tent": 1, "gaussian": 2}[self.filter]

    @property
    def cells_w(self) -> int:
        return self.width + 2 * self.margin

    @property
    def cells_h(self) -> int:
        return self.height + 2 * self.margin

    @property
    def n_cells(self) -> int:
        return self.cells_w * self.cells_h


def filter_1d(name: str, x):
    """Normalised 1-D filter profile; the 2-D filter is the separable product."""
    if name == "box":
        return jnp.where((x >= -0.5) & (x < 0.5), 1.0, 0.0)
    if name == "tent":
        return jnp.maximum(1.0 - jnp.abs(x), 0.0)
    g = jnp.exp(-0.5 * (x / GAUSS_SIGMA) ** 2) / _GAUSS_Z
    return jnp.where(jnp.abs(x) < GAUSS_RADIUS, g, 0.0)


def film_point(layout: FilmLayout, cell, jitter):
    """Film coordinates (x, y) in pixels (x right, y down, image spans [0,W)x[0,H)) of a
    sample jittered by ``jitter`` (2,) in cell ``cell``."""
    cy = cell // layout.cells_w
    cx = cell % layout.cells_w
    x = (cx - layout.margin).astype(jitter.dtype) + jitter[0]
    y = (cy - layout.margin).astype(jitter.dtype) + jitter[1]
    return x, y


def resolve(layout: FilmLayout, values, jitter, k_valid):
    """Filter-weighted sum of one pass's samples into pixels.

    Args:
      values: (k, cells_h, cells_w, 3) radiance per sample slot.
      jitter: (k, cells_h, cells_w, 2) the samples' in-cell offsets.
      k_valid: samples per cell actually drawn in this pass (<= k), traced int.
    Returns:
      (height, width, 3) sum over the pass's samples of filter weight times radiance.
    """
    m, h, w = layout.margin, layout.height, layout.width
    k = values.shape[0]
    keep = (jnp.arange(k, dtype=jnp.int32) < k_valid)[:, None, None, None]
    values = jnp.where(keep, values, 0.0)
    if m == 0:
        return jnp.sum(values, axis=0)
    out = jnp.zeros((h, w, 3), values.dtype)
    for dy in range(-m, m + 1):
        for dx in range(-m, m + 1):
            # Pixel p receives the sample of the cell at image position p - d.
            sl = (slice(None), slice(m - dy, m - dy + h), slice(m - dx, m - dx + w))
            jx = jitter[sl + (0,)]
            jy = jitter[sl + (1,)]
            wgt = filter_1d(layout.filter, jx - 0.5 - dx) * filter_1d(layout.filter, jy - 0.5 - dy)
            out = out + jnp.sum(wgt[..., None] * values[sl], axis=0)
    return out
