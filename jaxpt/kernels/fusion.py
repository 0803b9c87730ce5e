"""Fusion fences: values that XLA's CPU backend should compute once and keep.

XLA fuses a cheap elementwise producer into every consumer, recomputing it there. In the
wavefront that is costly: a per-lane scalar chain (a Sobol hash, the face pick of a cube
light, the compare chain of a nearest hit) that feeds a vector op of shape (P, 3) is
evaluated once per component, and again in every fusion that reads it. On this project's
2-core CPU that was a third of a pass (docs/PERF.md).

``fence(x)`` divides floating values by a traced 1.0. That is exact (x / 1 == x for every
float, infinities and NaNs included; subnormals flush to zero, as in every XLA CPU
arithmetic op), XLA cannot fold it (the 1.0 is not a constant), and XLA's fusion counts a
division as expensive, so it neither duplicates it into several consumers nor into one that
broadcasts it: the value is stored once. It is a heuristic, not a guarantee: XLA's
simplifier sometimes turns a division by a broadcast scalar into a multiply by the
reciprocal, and that fence is then gone (in the seed scene's pass, most stay divisions:
``tests/test_fusion.py`` counts them). Integers pass through float as two 16-bit halves,
booleans as 0.0 / 1.0, so they come back bit for bit. Images agree to float rounding: moving
fusion boundaries moves where LLVM contracts multiply-adds (bit for bit in most
configurations measured, an ulp apart in a few pixels in others).

Outside ``fences(one)``, or inside ``fences(None)``, ``fence`` is the identity: kernels can
call it unconditionally, and only the integrator's loop (on the CPU) turns fences on.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import numpy as np

_ONE: contextvars.ContextVar = contextvars.ContextVar("jaxpt_fence_one", default=None)


@contextlib.contextmanager
def fences(one):
    """Within this context, ``fence`` divides by ``one`` (a traced floating 1.0; ``None``:
    fences off)."""
    token = _ONE.set(one)
    try:
        yield
    finally:
        _ONE.reset(token)


def traced_one(x, dtype):
    """A floating 1.0 XLA cannot see through, from any traced integer ``x`` (1.0 for x >= 0,
    2.0 otherwise: callers pass a count)."""
    return jnp.where(jnp.asarray(x) >= 0, 1.0, 2.0).astype(dtype)


def _fence1(one, a):
    a = jnp.asarray(a)
    if jnp.issubdtype(a.dtype, jnp.floating):
        return a / one.astype(a.dtype)
    if a.dtype == jnp.bool_:
        return (a.astype(one.dtype) / one) > 0
    if jnp.issubdtype(a.dtype, jnp.integer) and a.dtype.itemsize <= 4:
        sh = np.array(16, a.dtype)
        hi = ((a >> sh).astype(one.dtype) / one).astype(a.dtype)
        lo = ((a & np.array(0xFFFF, a.dtype)).astype(one.dtype) / one).astype(a.dtype)
        return (hi << sh) | lo
    return a


def fence(tree):
    """``tree`` (any pytree of arrays), each leaf computed once and stored (see the module
    docstring); the identity when fences are off."""
    one = _ONE.get()
    if one is None:
        return tree
    return jax.tree_util.tree_map(lambda a: _fence1(one, a), tree)
