"""Reverse mode by path replay (Vicini, Speierer and Jakob 2021, "Path Replay Backpropagation").

With sampling detached (``jaxpt.kernels.ad``), a path's radiance is ``L = sum_j beta_j c_j(theta)``
with ``beta_{j+1} = beta_j w_j(theta)``: every vertex's contribution ``c_j`` (emission,
next-event estimation) and throughput factor ``w_j`` (BSDF weight, free-flight weight) is a
function of the parameters and of that vertex's detached state only. So

    dL/dtheta = sum_j [ beta_j dc_j/dtheta + (dw_j/dtheta / w_j) * L_after_j ],

where ``L_after_j`` is the radiance the path gathers after vertex j, ``L - L_<=j``. Given each
sample's total ``L`` (the image's own pass buffers where they fit ``BUFFER_BYTES``, else a first
pass renders them again), a second pass traces the same paths
again (the same random numbers: they are keyed by sample, never by lane) and adds, at every
vertex, the vector-Jacobian product of that vertex's stages alone, with cotangents (dI for L,
dI times ``L_after / beta`` for beta). Memory is that of the pool (no tape) plus, at most,
those buffers, whatever DEPTH and spp; the cost is the image's render plus one re-trace with a
vertex-local backward sweep, whatever the number of parameters.

The values covered are those that weight paths without moving them (``LOCAL_LEAVES``):
colours, specular exponents, lobe weights, emission, medium coefficients. The camera values
move rays and an IOR bends them; their derivatives come from forward mode or, for an IOR, a
central difference (``jaxpt.render``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..kernels.ad import select_rows
from ..kernels.film import resolve
from ..kernels.fusion import fences, traced_one
from .wavefront import PassConfig, camera_uniforms, cell_sample_index, pass_program, run_pass

# Reverse mode keeps the image's sample radiances for the replay (which otherwise renders them
# again) while they fit in this many bytes (12 a sample in float32); past that, memory stays
# bounded and the replay renders each pass's again. Read when a derivative is traced.
BUFFER_BYTES = 1 << 28

# Scene leaves (as jax.tree_util.keystr names them) whose derivatives path replay computes.
LOCAL_LEAVES = (
    ".materials.rgb", ".materials.specex", ".materials.specrgb", ".materials.w_diffuse",
    ".materials.w_mirror", ".materials.w_glass", ".materials.emittance",
    ".materials.refl", ".materials.refr", ".media.sigma_a", ".media.sigma_s")


def with_leaves(scene, names: tuple, values: tuple):
    """``scene`` with the leaves named ``names`` (keystr paths) replaced by ``values``."""
    where = dict(zip(names, values, strict=True))
    leaves, treedef = jax.tree_util.tree_flatten_with_path(scene)
    new = [where[jax.tree_util.keystr(p)] if jax.tree_util.keystr(p) in where else v for p, v in leaves]
    return jax.tree_util.tree_unflatten(treedef, new)


def replay_config(cfg: PassConfig) -> PassConfig:
    """The configuration both passes of a replay run: the image's samples and paths (keys follow
    samples, so every lane-order variant traces the same paths), with regeneration in working
    precision; dropped samples marked; shadow rays in media stepped on every lane (the
    compacted steps are a while loop, which the replay's vector-Jacobian products cannot
    transpose; the values are the same)."""
    return dataclasses.replace(cfg, variant="regen", loop="while", gradient="none",
                               dropped="nan", compact_shadows=False)


def _sample_cotangents(scene, cfg: PassConfig, seed, pass_index, k_valid, ct_image):
    """(k * n_cells, 3): the cotangent of each sample slot's radiance, from the pass's filter."""
    lay = cfg.layout
    dt = scene.camera.eye.dtype
    sid = jnp.arange(cfg.spp_per_pass * lay.n_cells, dtype=jnp.int32)
    cell, s = cell_sample_index(cfg, sid, pass_index)
    jit, _ = jax.vmap(lambda c, ss: camera_uniforms(seed, c, ss, cfg.rng))(cell, s)
    jit = jit.astype(dt).reshape(cfg.spp_per_pass, lay.cells_h, lay.cells_w, 2)
    zero = jnp.zeros((cfg.spp_per_pass, lay.cells_h, lay.cells_w, 3), dt)
    _, vjp = jax.vjp(lambda b: resolve(lay, b, jit, k_valid), zero)
    return vjp(ct_image)[0].reshape(-1, 3)


def replay_pass(scene, names: tuple, cfg: PassConfig, seed, pass_index, k_valid, ct_image, radiance=None):
    """The cotangents of the leaves ``names`` of ``scene`` for one pass, given the cotangent
    ``ct_image`` (H, W, 3) of the pass's resolved sum. ``cfg``: a ``replay_config``.
    ``radiance``: the pass's sample radiances (k, cells_h, cells_w, 3), dropped samples NaN, as
    the image's pass wrote them; without it, the replay's first pass renders them."""
    seed = jnp.asarray(seed, jnp.uint32)
    if radiance is None:
        radiance, _, _ = run_pass(scene, cfg, seed, pass_index, k_valid)
    radiance = radiance.reshape(-1, 3)
    ct_sample = _sample_cotangents(scene, cfg, seed, pass_index, k_valid, ct_image)
    values = tuple(with_leaves_values(scene, names))
    prog = pass_program(scene, cfg, seed, pass_index, k_valid)

    def vertex_of(vals, st, active):
        # The differentiated tables read by selection: their cotangents are then sums over
        # the lanes, not scatter-adds into a few rows (kernels.ad.SelectRows).
        vals = tuple(select_rows(v) for v in vals)
        prog_v = pass_program(with_leaves(scene, names, vals), cfg, seed, pass_index, k_valid)
        return prog_v.vertex(st, active)

    def body(carry):
        st, grads = carry
        st, active = prog.regenerate(st)
        i = jnp.maximum(st.sid, 0)
        total, ct = radiance[i], ct_sample[i]
        keep = active & jnp.all(jnp.isfinite(total), axis=-1)  # dropped samples: no derivative
        ct = jnp.where(keep[:, None], ct, 0.0)
        # A dropped sample's path is not followed (its beta 0 ends it): no infinities reach
        # the products below.
        st = st._replace(beta=jnp.where((active & ~keep)[:, None], 0.0, st.beta))
        st = jax.lax.stop_gradient(st)
        (rad, beta), pullback, st = jax.vjp(
            lambda v: _radiance_beta(vertex_of(v, st, active)), values, has_aux=True)
        ended = st.sid < 0
        go = keep & ~ended
        after = jnp.where(go[:, None], total - rad, 0.0)  # what the path gathers after this vertex
        ratio = jnp.where(go[:, None] & (beta != 0), after / jnp.where(beta != 0, beta, 1.0), 0.0)
        (g,) = pullback((ct, ct * ratio))
        return st, jax.tree_util.tree_map(jnp.add, grads, g)

    def cond(carry):
        return prog.cond(carry[0])

    zeros = jax.tree_util.tree_map(jnp.zeros_like, values)
    if cfg.depth <= 0:
        return zeros
    # The fusion fences of the first pass, so that both passes round alike.
    with fences(traced_one(k_valid, scene.camera.eye.dtype) if cfg.fences else None):
        _, grads = jax.lax.while_loop(cond, body, (prog.init, zeros))
    return grads


def _radiance_beta(st):
    return (st.L, st.beta), st


def with_leaves_values(scene, names: tuple):
    """The values of the leaves ``names`` of ``scene``, in that order."""
    found = {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(scene)[0]}
    return [found[n] for n in names]
