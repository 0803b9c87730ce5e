"""Helpers for unbiased derivatives of Monte Carlo estimators (detached sampling).

A sample drawn with probability ``p`` contributes ``f / p``. When ``p`` depends on a scene
parameter, the derivative of the estimator must be ``df / p`` (the sample's choice is a
discrete or reparametrised event, not a function of the parameter), so every sampling
probability is detached; where the estimator's value was simplified (``f / p`` cancelled to
a constant weight), the derivative of the cancelled factor comes back through ``score``.
``score`` is exactly 1 in the primal, so images do not change by a bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


# Written with stop_gradient arithmetic rather than jax.custom_jvp: a custom_jvp rule inside a
# vmapped lax.while_loop body fails to differentiate in JAX 0.10 (rank mismatch in the JVP of
# the product that uses it). ``p - stop_gradient(p)`` is exactly 0 for finite p, so the value
# is exactly 1.


def score(p):
    """Exactly 1, with the derivative of ``p / stop_gradient(p)`` (``dp / p``; 0 where ``p``
    is 0 or not finite): the factor a weight ``f / p`` keeps of a selection probability ``p``
    that also appears in ``f``, once ``p`` is detached."""
    p = jnp.asarray(p)
    p0 = jax.lax.stop_gradient(p)
    ok = (p0 != 0) & jnp.isfinite(p0)
    return 1.0 + jnp.where(ok, (p - p0) / jnp.where(ok, p0, 1.0), 0.0)


def linear_map(forward, transpose, residuals, linear):
    """``forward(residuals, linear)``, a function linear in ``linear``, whose transpose (in
    reverse mode) is ``transpose(residuals, cotangent)`` instead of JAX's: path replay is the
    transpose of forward-mode columns. ``jax.custom_derivatives.linear_call``, with a batching
    rule for it where JAX has none (``jax.vmap``, ``jax.jacfwd``, ``jax.jacrev``): the batched
    call is the map traced under ``vmap``."""
    from jax.custom_derivatives import linear_call

    _register_linear_call_batching()
    return linear_call(forward, transpose, residuals, linear)


_BATCHING_REGISTERED = False


def _register_linear_call_batching():
    global _BATCHING_REGISTERED
    if _BATCHING_REGISTERED:
        return
    _BATCHING_REGISTERED = True
    try:  # JAX internals: present from 0.4.36 on; without them vmap of a linear_map fails
        from jax._src import core
        from jax._src.custom_derivatives import linear_call_p
        from jax._src.interpreters import batching
    except ImportError:
        return
    table = getattr(batching, "fancy_primitive_batchers", None)
    if table is None or linear_call_p in table:
        return

    def rule(axis_data, vals, dims, *, callee, transpose_thunk, num_callee_consts, num_res):
        del transpose_thunk, num_callee_consts, num_res

        def call(*args):
            return core.eval_jaxpr(callee.jaxpr, callee.consts, *args)

        in_axes = [d if isinstance(d, int) else None for d in dims]
        out = jax.vmap(call, in_axes=in_axes, axis_size=axis_data.size)(*vals)
        return out, [0] * len(out)

    table[linear_call_p] = rule


# Tables of at most this many rows are read by ``SelectRows`` in path replay.
SELECT_ROWS_MAX = 64


class SelectRows:
    """A per-material table (M, ...) read by selection: ``t[idx]`` is the sum over the rows of
    ``where(idx == m, t[m], 0)`` (the same value as a gather; indices wrap and clamp as
    ``jnp`` indexing does). Its transpose is a reduction over the lanes instead of a
    scatter-add, which a GPU runs with atomics that every lane sends to the same few rows:
    path replay reads the tables it differentiates this way. Has the ``shape``, ``dtype`` and
    indexing of the array, which is all the kernels use of a material or medium table."""

    def __init__(self, table):
        self.table = table
        self.shape = table.shape
        self.dtype = table.dtype
        self.ndim = table.ndim

    def __getitem__(self, idx):
        t = self.table
        n = t.shape[0]
        idx = jnp.asarray(idx)
        idx = jnp.clip(jnp.where(idx < 0, idx + n, idx), 0, n - 1)
        lead = (1,) * idx.ndim
        rows = jnp.arange(n, dtype=idx.dtype).reshape(lead + (n,))
        hit = (idx[..., None] == rows).reshape(idx.shape + (n,) + (1,) * (t.ndim - 1))
        return jnp.sum(jnp.where(hit, t.reshape(lead + t.shape), jnp.zeros((), t.dtype)), axis=idx.ndim)


def select_rows(table):
    """``table`` as a :class:`SelectRows` where it has at most SELECT_ROWS_MAX rows (the
    selection costs a lane that many reads), else as it is."""
    if getattr(table, "ndim", 0) >= 1 and table.shape[0] <= SELECT_ROWS_MAX:
        return SelectRows(table)
    return table
