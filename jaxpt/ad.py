"""Helpers for unbiased derivatives of Monte Carlo estimators (detached sampling).

A sample drawn with probability ``p`` contributes ``f / p``. When ``p`` depends on a scene
parameter, the derivative of the estimator must be ``df / p`` (the sample's choice is a
discrete or reparametrised event, not a function of the parameter), so every sampling
probability is detached; where the estimator's value was simplified (``f / p`` cancelled to
a constant weight), the derivative of the cancelled factor comes back through ``score``.
Both helpers return exactly 1 in the primal, so images do not change by a bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.custom_jvp
def one_with_tangent(x):
    """Exactly 1 (shape of ``x``), with the derivative of ``x``: ``1 + x - stop_gradient(x)``
    without the rounding of that sum."""
    return jnp.ones_like(x)


@one_with_tangent.defjvp
def _one_with_tangent_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return jnp.ones_like(x), dx


@jax.custom_jvp
def score(p):
    """Exactly 1, with the derivative of ``p / stop_gradient(p)`` (``dp / p``; 0 where ``p``
    is 0): the factor a weight ``f / p`` keeps of a selection probability ``p`` that also
    appears in ``f``, once ``p`` is detached."""
    return jnp.ones_like(p)


@score.defjvp
def _score_jvp(primals, tangents):
    (p,), (dp,) = primals, tangents
    safe = jnp.where(p != 0, p, 1.0)
    return jnp.ones_like(p), jnp.where(p != 0, dp / safe, 0.0)
