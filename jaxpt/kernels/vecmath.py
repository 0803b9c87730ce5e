"""Small vector helpers for single-lane kernels (vectors are (3,) arrays)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def round_up(n: int, multiple: int) -> int:
    """The smallest multiple of ``multiple`` that is at least ``n`` (host integers: static sizes)."""
    return -(-int(n) // multiple) * multiple


def dot(a, b):
    """Dot product over the last axis (of size 3), unrolled into multiply-adds: a reduction
    ends an XLA CPU loop fusion, so a ``jnp.sum`` here split every kernel into many small
    loops that each wrote their operands to memory."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def length(v):
    return jnp.sqrt(dot(v, v))


def normalize(v):
    """Unit vector; a zero vector stays zero (no NaN, and a finite gradient)."""
    n2 = dot(v, v)
    safe = jnp.where(n2 > 0, n2, 1.0)
    return jnp.where(n2 > 0, v / jnp.sqrt(safe), 0.0)


def reflect(d, n):
    """Mirror direction of an incoming direction ``d`` about the normal ``n``."""
    return d - 2.0 * dot(d, n) * n


def matvec(m, v):
    """(3,3+) matrix times (3,) vector, written as multiply-adds, never as a dot_general:
    XLA on NVIDIA GPUs runs float32 dots in TF32 (10-bit mantissa) by default, which put
    hit points ~1e-3 off and broke the image on an H100 (docs/PERF.md)."""
    return m[:, 0] * v[0] + m[:, 1] * v[1] + m[:, 2] * v[2]


def apply_affine(m, p):
    """(3,4) affine times point."""
    return matvec(m, p) + m[:, 3]


def apply_linear(m, v):
    return matvec(m, v)


def safe_div(a, b):
    """a / b with b == 0 giving a large finite value of a's sign, not inf/NaN."""
    # Python scalars (weakly typed: the result keeps b's dtype).
    return a / jnp.where(jnp.abs(b) < 1e-30, jnp.where(b < 0, -1e-30, 1e-30), b)



@jax.custom_jvp
def finite_tangent(x):
    """Identity whose derivative drops non-finite tangents (to 0).

    The hit distance of a ray tangent to a sphere has an unbounded derivative with respect to
    the ray (the naive camera derivative at silhouettes); left alone it turns into inf - inf
    downstream. The exact camera derivative never differentiates rays, so it is unaffected."""
    return x


@finite_tangent.defjvp
def _finite_tangent_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return x, jnp.where(jnp.isfinite(t), t, jnp.zeros_like(t))


def sincos_quarter(t):
    """sin and cos of ``t`` in [-pi/4, pi/4] by their Taylor polynomials (to t^9 and t^10:
    truncation below 2e-9, so float32 rounding is the error). XLA's CPU sine and cosine take
    ~8 ns an element, unvectorized; these are ten multiply-adds."""
    t2 = t * t
    s = t * (1.0 + t2 * (-1.0 / 6 + t2 * (1.0 / 120 + t2 * (-1.0 / 5040 + t2 * (1.0 / 362880)))))
    c = 1.0 + t2 * (-0.5 + t2 * (1.0 / 24 + t2 * (-1.0 / 720 + t2 * (1.0 / 40320 + t2 * (-1.0 / 3628800)))))
    return s, c


def sincos_turns(v):
    """sin and cos of 2 pi ``v`` for ``v`` in [0, 1], from ``sincos_quarter`` on the eighth of a
    turn around the middle of v's quarter, rotated by whole quarters with selects."""
    q = jnp.clip(jnp.floor(4.0 * v), 0.0, 3.0)
    t = (4.0 * v - q - 0.5) * (math.pi / 2)  # in [-pi/4, pi/4]
    s, c = sincos_quarter(t)
    r = math.sqrt(0.5)
    sin_a, cos_a = (c + s) * r, (c - s) * r  # the angle pi/4 + t
    sin_q = jnp.where(q == 0, sin_a, jnp.where(q == 1, cos_a, jnp.where(q == 2, -sin_a, -cos_a)))
    cos_q = jnp.where(q == 0, cos_a, jnp.where(q == 1, -sin_a, jnp.where(q == 2, -cos_a, sin_a)))
    return sin_q, cos_q


def atan2_fast(y, x):
    """atan2 within 1e-6 rad by a minimax polynomial of atan on [0, 1] and octant selects
    (XLA's CPU atan2 takes ~17 ns an element, unvectorized). float64
    inputs get ``jnp.arctan2`` (the reference path)."""
    if jnp.result_type(y, x) == jnp.float64:
        return jnp.arctan2(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = lo / jnp.where(hi > 0, hi, 1.0)
    s = a * a
    r = a + a * s * (-0.3332985605 + s * (0.1994653599 + s * (-0.1390853351 + s * (
        0.0964200441 + s * (-0.0559098861 + s * (0.0218612288 + s * -0.0040540580))))))
    r = jnp.where(ay > ax, math.pi / 2 - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)
