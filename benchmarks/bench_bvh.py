"""Print BVH build times for icospheres and traversal rays/s (not a test).

    python benchmarks/bench_bvh.py [--rays 65536] [--max-subdiv 8]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxpt.kernels.bvh import device_bvh, intersect_triangles_bvh
from jaxpt.io.bvh_build import build_bvh
from jaxpt.io.obj import icosphere


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rays", type=int, default=65536)
    ap.add_argument("--max-subdiv", type=int, default=8)
    args = ap.parse_args()
    trace = jax.jit(jax.vmap(intersect_triangles_bvh, in_axes=(None, None, 0, 0)))
    rng = np.random.default_rng(0)
    o = jnp.asarray(rng.normal(size=(args.rays, 3)) * 0.3, jnp.float32)
    d = jnp.asarray(rng.normal(size=(args.rays, 3)), jnp.float32)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; {args.rays} rays from inside the sphere")
    for s in [k for k in (1, 3, 5, 7, 8) if k <= args.max_subdiv]:  # 80 ... 1.3M triangles
        tv = icosphere(s).triangles
        t0 = time.perf_counter()
        bvh = build_bvh(tv)
        t_build = time.perf_counter() - t0
        nodes, tris = device_bvh(bvh, tv)
        t0 = time.perf_counter()
        jax.block_until_ready(trace(nodes, tris, o, d))
        t_first = time.perf_counter() - t0
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            t, prim, _, _ = trace(nodes, tris, o, d)
            jax.block_until_ready(t)
            best = min(best, time.perf_counter() - t0)
        miss = int(np.sum(np.asarray(prim) < 0))
        print(
            f"{len(tv):>8} tris: build {t_build:7.3f} s, {bvh.n_nodes:>7} nodes, depth {bvh.max_depth:2d} | "
            f"trace {best * 1e3:8.1f} ms = {args.rays / best / 1e6:6.2f} Mrays/s "
            f"(first call {t_first:5.2f} s, {miss} misses)"
        )


if __name__ == "__main__":
    main()
