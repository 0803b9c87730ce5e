"""Work on a subset of the lanes: gather the lanes of a mask to the front (a cumsum gather) and
run a batched function on them a fixed-size group at a time, in a while loop over as many groups
as hold such lanes. Every lane's arithmetic is what the function does on the whole batch (the
same bits wherever XLA rounds it alike in both programs, as its CPU backend does at its default
optimisation level); lanes outside the mask keep their values.

The loop's length is traced, so what runs through it can be differentiated in forward mode
only; callers whose stages are transposed (path replay) run the function on every lane instead.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

GROUPS = 16  # a pool's lanes are taken this many groups at a time at most (fewer when P is odd)


def group_size(P: int, groups: int = GROUPS) -> int:
    """Lanes per group: ``P / groups`` for the largest power-of-two ``groups`` dividing ``P``
    (groups of equal size, so that a group never overlaps the one before)."""
    while P % groups:
        groups //= 2
    return P // groups


def on_lanes(fn, mask, carry, args=(), groups: int = GROUPS):
    """``carry`` after ``fn(carry, *args)`` on the lanes where ``mask`` (leading lane axis on
    every leaf); ``fn`` maps a batch of lanes to the same batch."""
    P = mask.shape[0]
    size = group_size(P, groups)
    n = jnp.sum(mask, dtype=jnp.int32)
    pos = jnp.where(mask, jnp.cumsum(mask, dtype=jnp.int32) - 1, n + jnp.cumsum(~mask, dtype=jnp.int32) - 1)
    order = jnp.zeros((P,), jnp.int32).at[pos].set(jnp.arange(P, dtype=jnp.int32))
    n_groups = (n + size - 1) // size
    tree = jax.tree_util.tree_map

    def group(gc):
        g, c = gc
        sel = jax.lax.dynamic_slice(order, (g * size,), (size,))
        sub = fn(tree(lambda a: a[sel], c), *tree(lambda a: a[sel], args))
        return g + 1, tree(lambda a, b: a.at[sel].set(b), c, sub)

    return jax.lax.while_loop(lambda gc: gc[0] < n_groups, group, (jnp.zeros((), jnp.int32), carry))[1]
