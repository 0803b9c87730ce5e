"""The Pallas BVH kernel (jaxpt.kernels.pallas_bvh) against the XLA traversal (jaxpt.kernels.bvh)
on the GPU, per triangle count: icospheres of 80 ... 1.31 M triangles (subdivisions 1..8).

For each size: the host build (numpy BVH, XLA layout, threaded layout), then for ``--rays``
random rays into the bare icosphere (half from inside, half from outside aimed at it, as
bench_embree.py) the nearest-hit and any-hit rays/s of the XLA traversal (its default width on
this backend) and of the kernel (one per ``--blocks`` block size), compile seconds, and the
count of rays whose answers differ (nearest: hit/miss, or t beyond 1e-5 relative where the
triangles differ; any hit: occluded or not); then (``--render-subdivs``) the Cornell box of
bench_mesh.py with that icosphere rendered at ``--resolution`` and ``--spp`` with each, samples/s,
compile seconds and how far the two images differ. Every case is caught: a failure (a Triton
lowering error, say) is reported with its message and the rest goes on. ``--budget`` seconds
bounds the whole run (the cases left are reported as skipped). JSON to ``--out`` (default
$OUT/bench_pallas_bvh.json where $OUT is set, else none), a JSON line per size and a table on
stdout.

    PYTHONPATH=. python benchmarks/bench_pallas_bvh.py --smoke      # compile + check once: OK or the error
    PYTHONPATH=. python benchmarks/bench_pallas_bvh.py              # the full run (~5 min on an H100)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

T0 = time.perf_counter()


def _err(e):
    tb = traceback.format_exc().strip().splitlines()
    return dict(error=f"{type(e).__name__}: {str(e)[:3000]}", traceback_tail=tb[-12:])


def _timed(fn, repeat):
    """(first call seconds: compile + run, best of ``repeat`` further calls)."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def _mismatches(a, b, any_hit):
    ta, pa = np.asarray(a[0]), np.asarray(a[1])
    tb, pb = np.asarray(b[0]), np.asarray(b[1])
    if any_hit:
        return int(np.sum((pa >= 0) != (pb >= 0)))
    bad = np.isfinite(ta) != np.isfinite(tb)
    fin = np.isfinite(ta) & np.isfinite(tb)
    bad |= fin & (pa != pb) & ~np.isclose(ta, tb, rtol=1e-5, atol=0)
    return int(bad.sum())


def ray_cases(tv, a, row):
    import jax
    import jax.numpy as jnp

    from jaxpt.kernels import pallas_bvh as PB
    from jaxpt.kernels.bvh import default_width, device_bvh, intersect_triangles_bvh
    from jaxpt.io.bvh_build import build_bvh

    t0 = time.perf_counter()
    bvh = build_bvh(tv)
    row["bvh_build_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    bn, tris = device_bvh(bvh, tv)
    jax.block_until_ready(bn.rows)
    row["xla_layout_s"] = time.perf_counter() - t0
    row["xla_width"] = bn.width or default_width()
    t0 = time.perf_counter()
    pns = {b: PB.device_nodes(bvh, tv, block=b)[0] for b in a.blocks}
    jax.block_until_ready([p.f for p in pns.values()])
    row["pallas_layout_s"] = (time.perf_counter() - t0) / len(pns)
    n = a.rays
    from bench_embree import probe_rays  # the same rays as bench_embree.py

    o, d = probe_rays(n)
    args = (jnp.asarray(o), jnp.asarray(d), jnp.full((n,), jnp.inf, jnp.float32),
            jnp.zeros((n,), jnp.float32))
    for any_hit in (False, True):
        kind = "any" if any_hit else "nearest"
        if time.perf_counter() - T0 > a.budget:
            row[f"{kind}_skipped"] = "budget"
            continue
        ref = None
        try:
            f = jax.jit(jax.vmap(lambda o_, d_, x_, m_, ah=any_hit: intersect_triangles_bvh(
                bn, tris, o_, d_, x_, m_, any_hit=ah)))
            ref, first, best = _timed(lambda f=f: f(*args), a.repeat)
            row[f"xla_{kind}_first_call_s"] = first
            row[f"xla_{kind}_rays_per_s"] = n / best
            row["hit_fraction"] = float(np.mean(np.asarray(ref[1]) >= 0))
        except Exception as e:  # noqa: BLE001
            row[f"xla_{kind}"] = _err(e)
        for b, pn in pns.items():
            try:
                g = jax.jit(lambda o_, d_, x_, m_, ah=any_hit, pn=pn: PB.query(
                    pn, o_, d_, x_, m_, any_hit=ah))
                out, first, best = _timed(lambda g=g: g(*args), a.repeat)
                row[f"pallas{b}_{kind}_first_call_s"] = first
                row[f"pallas{b}_{kind}_rays_per_s"] = n / best
                if ref is not None:
                    row[f"pallas{b}_{kind}_mismatches"] = _mismatches(out, ref, any_hit)
                    row[f"pallas{b}_{kind}_speedup"] = row[f"pallas{b}_{kind}_rays_per_s"] / row[
                        f"xla_{kind}_rays_per_s"]
            except Exception as e:  # noqa: BLE001
                row[f"pallas{b}_{kind}"] = _err(e)
        if not a.no_vmap_path and any_hit is False:  # the renderer's path: vmap -> custom_vmap
            try:
                pn = pns[a.blocks[0]]
                h = jax.jit(jax.vmap(lambda o_, d_, x_, m_, pn=pn: PB.intersect_triangles_pallas(
                    pn, tris, o_, d_, x_, m_)))
                out, first, best = _timed(lambda h=h: h(*args), a.repeat)
                row["pallas_vmap_nearest_rays_per_s"] = n / best
                if ref is not None:
                    row["pallas_vmap_nearest_mismatches"] = _mismatches(out, ref, False)
            except Exception as e:  # noqa: BLE001
                row["pallas_vmap_nearest"] = _err(e)


def render_cases(sub, a, row, tmp):
    from bench_embree import render_rate  # the best of a few renders, one compile
    from bench_mesh import SCENE

    from jaxpt.kernels import embree
    from jaxpt.kernels import pallas_bvh as PB
    from jaxpt.build import build_scene
    from jaxpt.io.obj import icosphere, write_obj
    from jaxpt.io.scene_file import parse_scene

    write_obj(Path(tmp) / "ico.obj", icosphere(sub, radius=0.5))
    desc = parse_scene(SCENE.format(res=a.resolution, spp=a.spp), base_dir=tmp)
    imgs = {}
    embree.MODE = "off"  # (the CPU's default for meshes; never the GPU's)
    for mode in ("off", "on"):
        name = "pallas" if mode == "on" else "xla"
        if time.perf_counter() - T0 > a.budget:
            row[f"render_{name}_skipped"] = "budget"
            continue
        PB.MODE = mode
        try:
            t0 = time.perf_counter()
            sc = build_scene(desc)
            row[f"build_scene_s_{name}"] = time.perf_counter() - t0
            row[f"nodes_{name}"] = type(sc.meshes.nodes).__name__
            r, img = render_rate(sc, a.spp, a.render_repeat)
            row.update({f"render_{k}_{name}": v for k, v in r.items()})
            imgs[name] = np.asarray(img)
            del sc
        except Exception as e:  # noqa: BLE001
            row[f"render_{name}"] = _err(e)
        finally:
            PB.MODE = "auto"
    if len(imgs) == 2:
        diff = np.abs(imgs["xla"] - imgs["pallas"])
        row["render_image_max_abs_diff"] = float(diff.max())
        row["render_image_pixels_differing"] = float(np.mean(diff.max(-1) > 0))
        row["render_speedup"] = row["render_samples_per_s_pallas"] / row["render_samples_per_s_xla"]


def smoke() -> int:
    import jax

    from jaxpt.kernels import pallas_bvh as PB

    print(f"jax {jax.__version__} backend {jax.default_backend()} devices {jax.devices()}", flush=True)
    ok = True
    for sub, n in ((1, 1024), (3, 65536)):
        try:
            t0 = time.perf_counter()
            bad = PB.self_check(n_rays=n, subdivisions=sub, interpret=False)
            print(f"self_check {20 * 4 ** sub} triangles, {n} rays: {bad} mismatches "
                  f"({time.perf_counter() - t0:.1f} s with compiles)", flush=True)
            ok &= bad == 0
        except Exception as e:  # noqa: BLE001
            print(f"self_check {20 * 4 ** sub} triangles FAILED: {type(e).__name__}: {e}", flush=True)
            traceback.print_exc()
            ok = False
    try:
        print(f"use_pallas (auto) = {PB.use_pallas()} ({PB._PROBE[0][1] if PB._PROBE else ''})")
    except Exception as e:  # noqa: BLE001
        print(f"use_pallas FAILED: {type(e).__name__}: {e}")
        ok = False
    print("OK" if ok else "FAILED", flush=True)
    return 0 if ok else 1


def _table(rows, blocks):
    cols = ["tris", "xla_near", *[f"p{b}_near" for b in blocks], "xla_any", *[f"p{b}_any" for b in blocks],
            "mism", "spp_xla", "spp_pal", "cmp_xla", "cmp_pal"]
    print(" ".join(f"{c:>10}" for c in cols))

    def g(r, k, scale=1e6):
        v = r.get(k)
        return f"{v / scale:10.2f}" if isinstance(v, (int, float)) else f"{'-':>10}"

    for r in rows:
        mism = sum(v for k, v in r.items() if k.endswith("_mismatches"))
        print(" ".join([f"{r['triangles']:>10}", g(r, "xla_nearest_rays_per_s"),
                        *[g(r, f"pallas{b}_nearest_rays_per_s") for b in blocks], g(r, "xla_any_rays_per_s"),
                        *[g(r, f"pallas{b}_any_rays_per_s") for b in blocks], f"{mism:>10}",
                        g(r, "render_samples_per_s_xla"), g(r, "render_samples_per_s_pallas"),
                        g(r, "render_compile_s_xla", 1), g(r, "render_compile_s_pallas", 1)]))
    print("(rays/s and samples/s in millions; compile in seconds; mism: mismatching rays, all cases; "
          "'-': not run or failed, see the JSON)")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--smoke", action="store_true",
                    help="compile and check the kernel once; print OK or the error")
    ap.add_argument("--subdivs", default="1,3,5,7,8")
    ap.add_argument("--render-subdivs", default="1,5,8")
    ap.add_argument("--rays", type=int, default=1 << 20)
    ap.add_argument("--blocks", default="32,64,128", help="rays per Pallas program, comma-separated")
    ap.add_argument("--resolution", type=int, default=400)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--render-repeat", type=int, default=2)
    ap.add_argument("--budget", type=float, default=280.0, help="seconds; cases after it are skipped")
    ap.add_argument("--no-vmap-path", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.smoke:
        return smoke()
    import jax

    from jaxpt.io.obj import icosphere

    a.blocks = [int(b) for b in a.blocks.split(",")]
    out = a.out or (str(Path(os.environ["OUT"]) / "bench_pallas_bvh.json") if os.environ.get("OUT") else None)
    meta = dict(jax=jax.__version__, backend=jax.default_backend(), devices=[str(x) for x in jax.devices()],
                machine=platform.machine(), rays=a.rays, blocks=a.blocks, resolution=a.resolution, spp=a.spp)
    try:
        meta["device_kind"] = jax.devices()[0].device_kind
    except Exception:  # noqa: BLE001
        pass
    print(json.dumps(meta), flush=True)
    rows = []
    render_subs = {int(x) for x in a.render_subdivs.split(",") if x}
    with tempfile.TemporaryDirectory() as tmp:
        for sub in (int(x) for x in a.subdivs.split(",")):
            tv = np.asarray(icosphere(sub, radius=0.5).triangles, np.float32)
            row = dict(subdiv=sub, triangles=len(tv))
            if time.perf_counter() - T0 > a.budget:
                row["skipped"] = "budget"
            else:
                try:
                    ray_cases(tv, a, row)
                except Exception as e:  # noqa: BLE001
                    row["rays"] = _err(e)
                if sub in render_subs:
                    try:
                        render_cases(sub, a, row, tmp)
                    except Exception as e:  # noqa: BLE001
                        row["render"] = _err(e)
            row["elapsed_s"] = time.perf_counter() - T0
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}),
                  flush=True)
            if out:
                Path(out).parent.mkdir(parents=True, exist_ok=True)
                Path(out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    ok = [r for r in rows if "xla_nearest_rays_per_s" in r]
    if len(ok) >= 2:
        for b in a.blocks:
            k = f"pallas{b}_nearest_rays_per_s"
            if k in ok[0] and k in ok[-1]:
                meta[f"pallas{b}_nearest_cost_growth"] = ok[0][k] / ok[-1][k]
        meta["xla_nearest_cost_growth"] = ok[0]["xla_nearest_rays_per_s"] / ok[-1]["xla_nearest_rays_per_s"]
    if out:
        Path(out).write_text(json.dumps(dict(meta=meta, rows=rows), indent=1) + "\n")
    _table(rows, a.blocks)
    print({k: round(v, 3) for k, v in meta.items() if k.endswith("growth")})
    where = f"wrote {out}" if out else "no --out or $OUT: the JSON rows above only"
    print(f"{where} ({time.perf_counter() - T0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
