"""The nearest hit of a batch of rays against a scene's cubes and spheres as one Pallas kernel:
for scenes where XLA's fused nearest hit falls short.

An option of the renderer, off by default (``RenderSession(intersect="pallas")``, ``jaxpt bench
--intersect xla,pallas``): ``nearest_hit_pallas`` returns what
:func:`jaxpt.kernels.shapes.nearest_hit_lanes` returns for a scene without meshes, computed by the
same per-primitive functions (``shapes.ray_box``, ``shapes.ray_world_sphere``,
``shapes._ray_prim``) inside one kernel, each ray's lane walking every primitive with its
running minimum in registers: no (N, P) table of distances in memory, which is what XLA's
version stores behind its optimization barrier. The primitives are baked into the kernel as
constants (one kernel per scene, as XLA would fold a scene closed over by ``jit``).

``benchmarks/bench_pallas.py`` times it against XLA's version on the device present (the GPU's
Triton backend; on a CPU, Pallas runs in interpret mode, which checks the values only).
``tests/test_pallas.py`` checks it against ``nearest_hit_lanes`` in interpret mode."""

from __future__ import annotations

import numpy as np

from . import shapes as S
from .vecmath import round_up


def _rows(prims, o3, d3, tmin):
    """Each primitive's t for the rays (component tuples), as ``shapes.intersect_kind``."""
    inv_d, zero = S._slab_dirs(d3)
    return [S.prim_t(kind, aligned, w, o3, d3, inv_d, zero, tmin) for kind, aligned, w in prims]


def baked_primitives(scene) -> tuple:
    """The scene's cubes and spheres as a hashable tuple ``((kind, aligned, values), ...)``, to
    bake into the kernel (``RenderSession(intersect="pallas")`` keeps it in the pass's static
    configuration: one program per set of scene values)."""
    if scene.meshes is not None:
        raise ValueError("the Pallas nearest hit does not support scenes with meshes")
    prims = []  # every cube, then every sphere: an aligned one's world row, else its to-object map
    for kind, sh in ((S.KIND_CUBE, scene.cubes), (S.KIND_SPHERE, scene.spheres)):
        if sh is None:
            continue
        world, to_obj = np.asarray(sh.world, np.float32), np.asarray(sh.to_object, np.float32)
        for j in range(sh.material.shape[0]):
            aligned = j < len(sh.axis_aligned) and bool(sh.axis_aligned[j])
            row = world[j] if aligned else to_obj[j]
            prims.append((kind, aligned, tuple(float(x) for x in np.ravel(row))))
    prims = tuple(prims)
    if not prims:
        raise ValueError("the Pallas nearest hit needs a scene with cubes or spheres")
    return prims


def nearest_hit_pallas(scene, o, d, *, tmin: float = 0.0, block: int = 512, interpret: bool | None = None):
    """``shapes.nearest_hit_lanes(scene, o, d, tmin)`` (o, d: (P, 3) float32; no meshes) as one
    Pallas kernel over blocks of ``block`` rays (P padded to a whole block). ``interpret``:
    Pallas's interpreter (default: on a CPU, where Pallas has no compiler of its own)."""
    return nearest_hit_baked(baked_primitives(scene), S.kind_counts(scene), o, d, tmin=tmin, block=block,
                             interpret=interpret)


def nearest_hit_baked(baked, counts, o, d, *, tmin: float = 0.0, block: int = 512,
                      interpret: bool | None = None):
    """:func:`nearest_hit_pallas` of primitives already baked (:func:`baked_primitives`, with
    ``shapes.kind_counts``): usable inside a traced pass, where the scene's arrays are tracers."""
    import jax
    import jax.numpy as jnp
    from jax.experimental import pallas as pl

    prims = [(kind, aligned, list(v) if aligned else np.asarray(v, np.float32).reshape(3, 4))
             for kind, aligned, v in baked]
    n = len(prims)
    if interpret is None:
        interpret = jax.devices()[0].platform == "cpu"
    P = o.shape[0]
    padded = round_up(P, block)

    def comps(x):
        x = jnp.pad(x.astype(jnp.float32), ((0, padded - P), (0, 0)))
        return [x[:, k] for k in range(3)]

    def kernel(ox, oy, oz, dx, dy, dz, t_ref, i_ref):
        rows = _rows(prims, (ox[...], oy[...], oz[...]), (dx[...], dy[...], dz[...]), tmin)
        t = rows[0]
        for r in rows[1:]:
            t = jnp.minimum(t, r)
        i = jnp.full(t.shape, n - 1, jnp.int32)  # the first row holding the minimum
        for j in range(n - 2, -1, -1):
            i = jnp.where(rows[j] == t, j, i)
        t_ref[...] = t
        i_ref[...] = i

    spec = pl.BlockSpec(block_shape=(block,), index_map=lambda g: (g,))
    t, i = pl.pallas_call(
        kernel, grid=(padded // block,), in_specs=[spec] * 6, out_specs=[spec, spec],
        out_shape=[jax.ShapeDtypeStruct((padded,), jnp.float32),
                   jax.ShapeDtypeStruct((padded,), jnp.int32)],
        interpret=interpret)(*comps(o), *comps(d))
    return S.hit_of_rows(S.finite_tangent(t[:P].astype(d.dtype)), i[:P], counts)
