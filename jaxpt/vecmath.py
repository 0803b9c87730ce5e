"""Small vector helpers for single-lane kernels (vectors are (3,) arrays)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def dot(a, b):
    """Dot product over the last axis (of size 3), unrolled into multiply-adds: a reduction
    ends an XLA CPU loop fusion, so a ``jnp.sum`` here split every kernel into many small
    loops that each wrote their operands to memory (docs/PERF.md, session 3)."""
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
    tiny = jnp.asarray(1e-30, b.dtype)
    return a / jnp.where(jnp.abs(b) < tiny, jnp.where(b < 0, -tiny, tiny), b)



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
