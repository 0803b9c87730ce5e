"""Where the BVH traversal's time goes: steps per ray, loop iterations and lane-steps
of the staged traversal, and its time for a batch of rays, for icospheres of several sizes and
several settings of the traversal's knobs (``jaxpt.kernels.bvh``: stages, shrink factor, steps per loop
iteration in the small stages). Then, optionally, the mesh scene of ``bench_mesh.py`` rendered
with each setting.

    PYTHONPATH=. python benchmarks/bench_traversal.py [--rays 1048576] [--subdivs 1,5,8]
        [--configs base,u2,u4,u8] [--render 400x64]

Rays are a mix of the kinds a render traces at the mesh (an icosphere of radius 2.5): camera
rays from (0, 4.5, 12) at random points of the sphere's box, rays leaving the surface into the
outer hemisphere (bounces), and rays from random points of the walls aimed at the box.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from jaxpt.kernels import bvh  # noqa: E402
from jaxpt.io.bvh_build import build_bvh  # noqa: E402
from jaxpt.io.obj import icosphere  # noqa: E402

CONFIGS = {  # name: (stages, shrink, tail unroll, unroll lanes)
    "base": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=1, _UNROLL_LANES=65536, _SORT_NODES=1 << 62),
    "stack24": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=1, _UNROLL_LANES=65536, _SORT_NODES=1 << 62,
                    stack=24),
    "stack64": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=1, _UNROLL_LANES=65536, _SORT_NODES=1 << 62,
                    stack=64),
    "w2": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=1, _UNROLL_LANES=65536, _SORT_NODES=1 << 62, width=2),
    "w4": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=1, _UNROLL_LANES=65536, _SORT_NODES=1 << 62, width=4),
    "w4u8": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=8, _UNROLL_LANES=65536, _SORT_NODES=1 << 62, width=4),
    "sort": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=1, _UNROLL_LANES=65536, _SORT_NODES=0),
    "sortu4": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=4, _UNROLL_LANES=65536, _SORT_NODES=0),
    "u2": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=2, _UNROLL_LANES=65536),
    "u4": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=4, _UNROLL_LANES=65536),
    "u8": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=8, _UNROLL_LANES=65536),
    "u4all": dict(_MAX_STAGES=4, _SHRINK=4, _TAIL_UNROLL=4, _UNROLL_LANES=1 << 30),
    "s2": dict(_MAX_STAGES=2, _SHRINK=16, _TAIL_UNROLL=1, _UNROLL_LANES=65536),
    "s2u4": dict(_MAX_STAGES=2, _SHRINK=16, _TAIL_UNROLL=4, _UNROLL_LANES=65536),
}


def rays(n, rng, radius=2.5):
    center = np.array([0, 3, 0.0])
    k = n // 3
    # camera rays at the sphere's box
    tgt = center + rng.uniform(-radius, radius, (k, 3))
    o1 = np.broadcast_to(np.array([0, 4.5, 12.0]), (k, 3))
    d1 = tgt - o1
    # bounces off the surface, into the outer hemisphere
    nrm = rng.normal(size=(k, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    o2 = center + nrm * radius * 1.0005
    d2 = rng.normal(size=(k, 3))
    d2 = np.where(np.sum(d2 * nrm, 1, keepdims=True) < 0, -d2, d2)
    # from the walls (floor, back, sides) at the box
    m = n - 2 * k
    o3 = rng.uniform([-5, 0, -5], [5, 10, 5], (m, 3))
    ax = rng.integers(0, 3, m)
    o3[ax == 0, 1] = 0.0
    o3[ax == 1, 2] = -5.0
    o3[ax == 2, 0] = np.where(rng.random((ax == 2).sum()) < 0.5, -5.0, 5.0)
    d3 = center + rng.uniform(-radius, radius, (m, 3)) - o3
    o = np.concatenate([o1, o2, o3]).astype(np.float32)
    d = np.concatenate([d1, d2, d3])
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    return jnp.asarray(o), jnp.asarray(d)


def step_counts(nodes, tris, o, d, any_hit=False):
    def one(o, d):
        ray, tmin, st = bvh._start(nodes, o, d, jnp.float32(jnp.inf), jnp.float32(1e-4))

        def body(c):
            s, n, nl = c
            if nodes.width == 4:
                leaf = s.node >= nodes.n_inner
            else:
                leaf = lax.bitcast_convert_type(nodes.rows[jnp.maximum(s.node, 0), 12], jnp.int32) < 0
            return bvh._step(nodes, tris, ray, tmin, s, any_hit), n + 1, nl + leaf

        _, n, nl = lax.while_loop(lambda c: c[0].node >= 0, body, (st, jnp.int32(0), jnp.int32(0)))
        return n, nl

    n, nl = jax.jit(jax.vmap(one))(o, d)
    return np.asarray(n), np.asarray(nl)


def stage_model(steps, cfg):
    """(loop iterations, lane-steps) of the staged traversal for these per-ray step counts."""
    P = len(steps)
    s = np.sort(steps)[::-1]
    size, it, work, stages = P, 0, 0, 0
    while True:
        stages += 1
        nxt = size // cfg["_SHRINK"] if size > bvh._MIN_POOL and stages <= cfg["_MAX_STAGES"] else 0
        k = cfg["_TAIL_UNROLL"] if size <= cfg["_UNROLL_LANES"] else 1
        # iterate until at most nxt lanes have steps > it
        end = s[nxt] if nxt < P else 0  # lanes with steps > end number <= nxt
        n_it = max(0, -(-(int(end) - it) // k)) if nxt else -(-(int(s[0]) - it) // k)
        it += n_it * k
        work += n_it * k * size
        if nxt == 0:
            break
        size = nxt
    return it, work


def time_trace(nodes, tris, o, d, any_hit, repeat=3):
    f = jax.jit(jax.vmap(lambda o_, d_: bvh.intersect_triangles_bvh(nodes, tris, o_, d_, jnp.inf, 1e-4,
                                                                    any_hit=any_hit)))
    t0 = time.perf_counter()
    jax.block_until_ready(f(o, d))
    comp = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f(o, d)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t0)
    return best, comp, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rays", type=int, default=1 << 20)
    ap.add_argument("--width", type=int, default=None,
                    help="BVH width, 2 or 4 (default: jaxpt.kernels.bvh.default_width())")
    ap.add_argument("--subdivs", default="1,5,8")
    ap.add_argument("--configs", default="base,u2,u4,u8")
    ap.add_argument("--render", default=None, help="RESxSPP, e.g. 400x64: also render the mesh scene")
    ap.add_argument("--render-subdivs", default="1,8")
    ap.add_argument("--render-configs", default="base,u4,u8")
    ap.add_argument("--hlo", default=None, help="write the optimized program of the first traversal here")
    a = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0]}; {a.rays} rays", flush=True)
    o, d = rays(a.rays, np.random.default_rng(0))
    base = {k: getattr(bvh, k) for k in CONFIGS["base"]}
    for sub in (int(x) for x in a.subdivs.split(",")):
        tv = icosphere(sub, radius=2.5).triangles + np.array([0, 3, 0], np.float32)
        b = build_bvh(tv.astype(np.float32))
        layouts = {}  # width: (nodes, tris, steps per ray), built once per layout

        def layout(width, b=b, tv=tv, layouts=layouts):
            w = width or bvh.WIDTH or bvh.default_width()
            if w not in layouts:
                nd, tr = bvh.device_bvh(b, tv, w)
                layouts[w] = (nd, tr, step_counts(nd, tr, o, d))
            return layouts[w]

        _, _, (steps, leaf) = layout(a.width)
        top = steps >= np.percentile(steps, 99.9)
        print(f"  leaf steps: {leaf.sum() / steps.sum():.1%} of all, "
              f"{leaf[top].sum() / steps[top].sum():.1%} in the rays of the top 0.1% of step counts",
              flush=True)
        print(f"tris={len(tv)} depth={b.max_depth} steps: mean {steps.mean():.1f} "
              f"p50 {np.median(steps):.0f} "
              f"p99 {np.percentile(steps, 99):.0f} p99.99 {np.percentile(steps, 99.99):.0f} "
              f"max {steps.max()}",
              flush=True)
        ref = None
        for name in a.configs.split(","):
            cfg = dict(CONFIGS[name])
            stack = cfg.pop("stack", None)
            width = cfg.pop("width", a.width)
            for k, v in cfg.items():
                setattr(bvh, k, v)
            nodes, tris, (st_n, _) = layout(width)
            if stack:
                nodes = bvh.BVHNodes(nodes.rows, nodes.root_box, stack, nodes.width, nodes.n_inner)
            jax.clear_caches()
            it, work = stage_model(st_n, cfg)
            sec, comp, out = time_trace(nodes, tris, o, d, False)
            if a.hlo and ref is None:
                f = jax.jit(jax.vmap(bvh.intersect_triangles_bvh, in_axes=(None, None, 0, 0)))
                Path(a.hlo).write_text(f.lower(nodes, tris, o, d).compile().as_text())
            if ref is None:
                ref = out
            # same hits; t may differ in the last bit (the unrolled program fuses differently)
            same = bool(jnp.array_equal(out[1], ref[1])) and bool(jnp.allclose(out[0], ref[0], rtol=1e-6))
            sec_s, _, _ = time_trace(nodes, tris, o, d, True)
            print(f"  {name:6s} iterations {it:5d} lane-steps/ray {work / a.rays:6.1f} | nearest "
                  f"{sec * 1e3:8.2f} ms ({a.rays / sec / 1e6:7.1f} Mrays/s, compile {comp:5.2f} s, "
                  f"same={same}) "
                  f"| any-hit {sec_s * 1e3:8.2f} ms", flush=True)
    for k, v in base.items():
        setattr(bvh, k, v)
    width0 = bvh.WIDTH
    if a.render:
        res, spp = (int(x) for x in a.render.split("x"))
        import bench_mesh  # noqa: PLC0415

        for name in a.render_configs.split(","):
            for k, v in CONFIGS[name].items():
                if k == "width":
                    bvh.WIDTH = v
                elif k != "stack":
                    setattr(bvh, k, v)
            jax.clear_caches()
            print(f"# render, config {name}", flush=True)
            bench_mesh.main(["--resolution", str(res), "--spp", str(spp), "--subdivs", a.render_subdivs])
            bvh.WIDTH = width0
        for k, v in base.items():
            setattr(bvh, k, v)


if __name__ == "__main__":
    main()
