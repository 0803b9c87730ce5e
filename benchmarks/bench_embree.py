"""Embree (jaxpt.kernels.embree) against the XLA BVH on the CPU, per triangle count: the Cornell box of
bench_mesh.py with one icosphere of 80 ... 1.31 M triangles (subdivisions 1..8).

For each size: the build (numpy BVH + device layout, against the Embree scene), the ray rate
of a batch of ``--rays`` random rays into the bare icosphere (half from inside, half from
outside aimed at it; nearest and any hit; Embree through jaxpt.kernels.embree.query, embreex's own
``EmbreeScene.run`` for comparison, and the XLA BVH's traversal unless ``--no-xla-rays``), the
rate of Embree's query inside a jitted program on each path (``ffi_*``: the FFI handler,
single rays and 16-wide packets; ``callback_*``: the host callback; timed alternately, best of
``--repeat``), and the render's samples/s with each intersector (the XLA BVH, Embree through
the FFI handler, Embree through the host callback; best of ``--repeat`` after compiling).
Writes JSON to benchmarks/results/embree_cpu.json (``--out``).

    PYTHONPATH=. python benchmarks/bench_embree.py [--subdivs 1,3,5,7,8] [--resolution 64] [--spp 4]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_mesh import SCENE  # noqa: E402

from jaxpt.kernels import embree  # noqa: E402
from jaxpt.build import build_scene  # noqa: E402
from jaxpt.io.bvh_build import build_bvh  # noqa: E402
from jaxpt.io.obj import icosphere, write_obj  # noqa: E402
from jaxpt.integrator.passes import device_kind  # noqa: E402
from jaxpt.render import RenderSession  # noqa: E402
from jaxpt.io.scene_file import parse_scene  # noqa: E402


def probe_rays(n, seed=0):
    """``n`` unit rays at the unit icosphere: half from inside, half from outside aimed at it."""
    rng = np.random.default_rng(seed)
    o = np.concatenate([rng.uniform(-0.25, 0.25, (n // 2, 3)), rng.normal(size=(n - n // 2, 3)) * 1.5])
    d = rng.uniform(-0.45, 0.45, (n, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)


def _best(fn, repeat):
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def ray_rates(tv, n_rays, repeat, xla_rays):
    """Rays/s of nearest and any hit on the triangles ``tv`` (F, 3, 3) float32."""
    o, d = probe_rays(n_rays)
    tmin = np.zeros(n_rays, np.float32)
    tmax = np.full(n_rays, np.inf, np.float32)
    out = {}
    t0 = time.perf_counter()
    nodes = embree.build(tv)
    out["embree_build_s"] = time.perf_counter() - t0
    h = int(nodes.handle)
    embree.query(h, o[:64], d[:64], tmin[:64], tmax[:64])
    for th in sorted({1, embree._threads()}):
        embree.THREADS = th
        out[f"embree_nearest_rays_per_s_threads{th}"] = n_rays / _best(
            lambda: embree.query(h, o, d, tmin, tmax), repeat)
        out[f"embree_any_rays_per_s_threads{th}"] = n_rays / _best(
            lambda: embree.query(h, o, d, tmin, tmax, any_hit=True), repeat)
    embree.THREADS = None
    t, prim, _, _ = embree.query(h, o, d, tmin, tmax)
    out["hit_fraction"] = float(np.mean(prim >= 0))
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        t0 = time.perf_counter()
        es = rtcore_scene.EmbreeScene()
        TriangleMesh(es, tv)
        es.run(o[:1], d[:1])  # commits the scene
        out["embreex_build_s"] = time.perf_counter() - t0
        out["embreex_run_nearest_rays_per_s"] = n_rays / _best(lambda: es.run(o, d, output=1), repeat)
        out["embreex_run_any_rays_per_s"] = n_rays / _best(lambda: es.run(o, d, query="OCCLUDED"), repeat)
    except ImportError:
        pass
    if xla_rays:
        import jax
        import jax.numpy as jnp

        from jaxpt.kernels.bvh import device_bvh, intersect_triangles_bvh

        t0 = time.perf_counter()
        bvh = build_bvh(tv)
        bn, btris = device_bvh(bvh, tv)
        out["xla_bvh_build_s"] = time.perf_counter() - t0
        args = (jnp.asarray(o), jnp.asarray(d), jnp.asarray(tmax), jnp.asarray(tmin))
        for any_hit in (False, True):
            f = jax.jit(jax.vmap(lambda o_, d_, x_, m_, a=any_hit: intersect_triangles_bvh(
                bn, btris, o_, d_, x_, m_, any_hit=a)))
            jax.block_until_ready(f(*args))
            key = "xla_bvh_any_rays_per_s" if any_hit else "xla_bvh_nearest_rays_per_s"
            out[key] = n_rays / _best(lambda f=f: jax.block_until_ready(f(*args)), repeat)
    embree._release(h)
    return out


def jit_ray_rates(tv, n_rays, repeat):
    """Rays/s of Embree's query (its raw answer, before the watertight recompute) inside a jitted
    program: the host callback against the FFI handler with single rays (``WIDTH = 1``) and
    16-wide packets, on one thread and on all, timed alternately (best of ``repeat``)."""
    import jax
    import jax.numpy as jnp

    o, d = probe_rays(n_rays)
    nodes = embree.build(tv)
    args = (nodes.handle, jnp.asarray(o), jnp.asarray(d), jnp.full(n_rays, jnp.inf, jnp.float32),
            jnp.zeros(n_rays, jnp.float32))
    paths = [("callback", False, embree.PACKET)]
    if nodes.ffi:
        paths += [("ffi_single", True, 1), ("ffi_packet16", True, 16)]
    out = {}
    width = embree.WIDTH
    try:
        for th in sorted({1, embree._threads()}):
            embree.THREADS = th  # read by the callback when it runs, by the handler when traced
            for any_hit in (False, True):
                fns, answers = {}, {}
                for name, ffi, w in paths:
                    embree.WIDTH = w
                    f = jax.jit(lambda *a, ffi=ffi, any_hit=any_hit: embree._callback(*a, any_hit, ffi))
                    answers[name] = [np.asarray(x) for x in f(*args)]  # traced here
                    fns[name] = f
                ref = answers["callback"]
                for name, ans in answers.items():
                    if name != "callback":
                        out[f"{name}_same_prim_fraction"] = float(np.mean(ans[1] == ref[1]))
                best = {name: np.inf for name in fns}
                for _ in range(repeat):
                    for name, f in fns.items():
                        t0 = time.perf_counter()
                        jax.block_until_ready(f(*args))
                        best[name] = min(best[name], time.perf_counter() - t0)
                for name, sec in best.items():
                    out[f"{name}_{'any' if any_hit else 'nearest'}_rays_per_s_threads{th}"] = n_rays / sec
    finally:
        embree.THREADS, embree.WIDTH = None, width
    embree._release(int(nodes.handle))
    return out


def render_rate(sc, spp, repeat):
    """The best of ``repeat`` renders of ``sc`` (one compile): (rates and seconds, its image)."""
    best = None
    for _ in range(max(1, repeat)):
        s = RenderSession(sc, spp=spp, key=1)
        if best is not None:
            s._compiled, s.compile_seconds = best._compiled, best.compile_seconds
        s.compile()
        for _ in s.passes():
            pass
        if best is None or s.render_seconds < best.render_seconds:
            best = s
    cam = sc.camera
    return dict(samples_per_s=cam.width * cam.height * best.spp_done / best.render_seconds,
                compile_s=best.compile_seconds, render_s=best.render_seconds,
                segments=int(best.segments)), best.image()


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--subdivs", default="1,3,5,7,8")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--rays", type=int, default=262144)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-xla-rays", action="store_true", help="skip the XLA BVH's ray rate")
    ap.add_argument("--no-render", action="store_true")
    ap.add_argument("--no-xla-render", action="store_true", help="render with Embree only")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "embree_cpu.json"))
    a = ap.parse_args(argv)
    if not embree.available():
        print("bench_embree: Embree is not available (pip install 'jaxpt[embree]')", file=sys.stderr)
        return 2
    rows = []
    meta = dict(device=device_kind(), machine=platform.machine(), cpus=embree._threads(),
                load_avg=os.getloadavg() if hasattr(os, "getloadavg") else None,
                resolution=a.resolution, spp=a.spp, rays=a.rays, packet=embree.PACKET, ffi_width=embree.WIDTH)
    print(json.dumps(meta), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for sub in (int(x) for x in a.subdivs.split(",")):
            mesh = icosphere(sub, radius=0.5)
            tv = np.asarray(mesh.triangles, np.float32)
            row = dict(subdiv=sub, triangles=len(tv))
            row.update(ray_rates(tv, a.rays, a.repeat, not a.no_xla_rays))
            row.update(jit_ray_rates(tv, a.rays, max(a.repeat, 3)))
            if not a.no_render:
                write_obj(Path(tmp) / "ico.obj", mesh)
                desc = parse_scene(SCENE.format(res=a.resolution, spp=a.spp), base_dir=tmp)
                runs = [("xla", "off", "auto"), ("embree", "on", "auto"), ("embree_callback", "on", "off")]
                if a.no_xla_render:
                    runs = runs[1:]
                for tag, mode, ffi in runs:
                    embree.MODE, embree.FFI = mode, ffi
                    t0 = time.perf_counter()
                    sc = build_scene(desc)
                    row[f"build_scene_s_{tag}"] = time.perf_counter() - t0
                    if tag == "embree":
                        row["embree_ffi"] = bool(sc.meshes.nodes.ffi)
                    r, _ = render_rate(sc, a.spp, a.repeat)
                    row.update({f"{k}_{tag}": v for k, v in r.items()})
                    del sc
                embree.MODE, embree.FFI = "auto", "auto"
                if not a.no_xla_render:
                    row["render_speedup"] = row["samples_per_s_embree"] / row["samples_per_s_xla"]
                row["render_speedup_ffi_over_callback"] = (row["samples_per_s_embree"]
                                                           / row["samples_per_s_embree_callback"])
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}),
                  flush=True)
    meta["load_avg_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
