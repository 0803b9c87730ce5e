"""Fusion fences: values that XLA's CPU backend should compute once and keep.

XLA fuses a cheap elementwise producer into every consumer, recomputing it there. In the
wavefront that is costly: a per-lane scalar chain (a Sobol hash, the face pick of a cube
light, the compare chain of a nearest hit) that feeds a vector op of shape (P, 3) is
evaluated once per component, and again in every fusion that reads it. On this project's
2-core CPU that was a third of a pass (docs/PERF.md).

``fence(x)`` passes its values through a conditional on a traced predicate that is always
true (``one > 0``; the false branch returns zeros and never runs). XLA cannot fuse across a
conditional, and cannot fold it (the predicate is not a constant), so the values are computed
once, in fusions that end at the fence, and stored; consumers read them back. Every dtype comes
back bit for bit (nothing is computed on them). Fences also keep XLA's CPU loops vectorized: a
fusion that had pulled in a per-lane chain with gathers, scalar loads or index arithmetic was
often left scalar by LLVM (most of the pass's time in the seed scene), and fenced stages are
small loops that vectorize. An earlier form divided by a traced 1.0, which XLA still fused into a
single consumer; the conditional measured 1.1-1.25x the samples/s of that on the 2-core CPU
(docs/PERF.md). Moving fusion boundaries moves where LLVM contracts multiply-adds, so images
agree with fences off to float rounding (bit for bit in most configurations measured).

Outside ``fences(one)``, or inside ``fences(None)``, ``fence`` is the identity: kernels can
call it unconditionally, and only the integrator's loop (on the CPU) turns fences on.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp

_ONE: contextvars.ContextVar = contextvars.ContextVar("jaxpt_fence_one", default=None)


@contextlib.contextmanager
def fences(one):
    """Within this context, ``fence`` stores its values behind a conditional on ``one > 0``
    (``one``: a traced floating 1.0; ``None``: fences off)."""
    token = _ONE.set(one)
    try:
        yield
    finally:
        _ONE.reset(token)


def on_cpu() -> bool:
    """Whether programs are traced for XLA's CPU backend, where the layouts chosen for its loop
    vectorizer (fences, per-lane copies of scalars, the integrator's prefix count, the nearest
    hit's chain of minimums) are used; on a GPU they only lengthen the compile."""
    return jax.default_backend() == "cpu"


def traced_one(x, dtype):
    """A floating 1.0 XLA cannot see through, from any traced integer ``x`` (1.0 for x >= 0,
    2.0 otherwise: callers pass a count); ``fence`` branches on ``one > 0``."""
    # (Through an optimization barrier: where ``x`` is a constant of an enclosing jax.jit,
    # XLA would otherwise fold the predicate and with it every fence.)
    x = jax.lax.optimization_barrier(jnp.asarray(x))
    return jnp.where(x >= 0, 1.0, 2.0).astype(dtype)


def fence(tree):
    """``tree`` (any pytree of arrays), each leaf computed once and stored (see the module
    docstring); the identity when fences are off."""
    one = _ONE.get()
    if one is None:
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    if not leaves:
        return tree
    leaves = [jnp.asarray(a) for a in leaves]
    out = jax.lax.cond(one > 0, lambda *a: list(a), lambda *a: [jnp.zeros_like(x) for x in a], *leaves)
    return jax.tree_util.tree_unflatten(treedef, out)
