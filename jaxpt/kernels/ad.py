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
