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
