"""The Pallas nearest-hit kernel: the nearest hit of a batch of rays against the seed scene's
primitives, XLA's fused version (``shapes.nearest_hit_lanes``, as the renderer runs it: the
scene's arrays passed in; and with the scene closed over, its values folded as constants)
against one Pallas kernel (``jaxpt.kernels.pallas_hit``) at several block sizes.

    python benchmarks/bench_pallas.py [--rays 1048576] [--blocks 128,256,512,1024] [--json]

Prints milliseconds per call (median of ``--repeats`` after a warm-up), rays/s, compile
seconds and the agreement with XLA's hits. On a CPU, Pallas has no compiler of its own: its
rows are skipped unless ``--interpret`` (values only, no meaningful time)."""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxpt.kernels import shapes
from jaxpt.build import build_scene
from jaxpt.bundled import bundled_scene
from jaxpt.kernels.pallas_hit import nearest_hit_pallas
from jaxpt.io.scene_file import load_scene


def rays(n, seed=0):
    """Origins inside the seed scene's box, directions uniform on the sphere."""
    rng = np.random.default_rng(seed)
    o = rng.uniform([-4.5, 0.5, -4.5], [4.5, 9.5, 4.5], (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)


def timed(fn, args, repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return out, first, statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rays", type=int, default=None, help="default: 1M on a GPU, 65536 on a CPU")
    p.add_argument("--blocks", default="128,256,512,1024")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--interpret", action="store_true", help="on a CPU: Pallas's interpreter too")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    dev = jax.devices()[0]
    on_cpu = dev.platform == "cpu"
    n = a.rays or (65536 if on_cpu else 1 << 20)
    sc = build_scene(load_scene(bundled_scene()))
    o, d = rays(n)
    out = {"device": dev.device_kind, "rays": n, "runs": []}
    print(f"device={dev.device_kind} rays={n} primitives={sum(c for _, c in shapes.kind_counts(sc))}",
          flush=True)

    def report(name, fn, args, ref=None):
        hit, first, secs = timed(fn, args, a.repeats)
        row = {"name": name, "ms": secs * 1e3, "rays_per_second": n / secs, "first_call_s": first}
        if ref is not None:
            same = np.asarray(hit.prim) == np.asarray(ref.prim)
            fin = np.isfinite(np.asarray(ref.t))
            rel = np.abs(np.asarray(hit.t)[fin] - np.asarray(ref.t)[fin]) / np.asarray(ref.t)[fin]
            row.update(same_prim=float(same.mean()), max_rel_t=float(rel.max()) if rel.size else 0.0)
        out["runs"].append(row)
        extra = "" if ref is None else f"  same prim {row['same_prim']:.6f}  max rel t {row['max_rel_t']:.2g}"
        print(f"{name:28s} {row['ms']:8.3f} ms  {row['rays_per_second'] / 1e6:8.1f} M rays/s  "
              f"first call {first:6.2f} s{extra}", flush=True)
        return hit

    ref = report("xla, scene passed", jax.jit(lambda s, x, y: shapes.nearest_hit_lanes(s, x, y)), (sc, o, d))
    report("xla, scene constant", jax.jit(lambda x, y: shapes.nearest_hit_lanes(sc, x, y)), (o, d), ref)
    if not on_cpu or a.interpret:
        for b in (int(x) for x in a.blocks.split(",")):
            try:
                report(f"pallas, block {b}", jax.jit(lambda x, y, b=b: nearest_hit_pallas(sc, x, y, block=b)),
                       (o, d), ref)
            except Exception as e:  # a lowering failure is a result too
                msg = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
                out["runs"].append({"name": f"pallas, block {b}", "error": msg})
                print(f"pallas, block {b}: {msg}", flush=True)
    if a.json:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
