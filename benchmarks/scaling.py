"""Multi-device scaling of one render: the seed scene (800x800, depth 8, 4096 spp by default) on
1, 2, 4 (and 8) devices of this machine, in one call.

For each device count: seconds of the render (compile excluded), samples/s (from the passes
after the first, which pays allocation), speedup and parallel efficiency against one device,
and the time spent in the image reduction (one all-reduce of the (H, W, 3) image per pass,
timed on its own on the same devices, times the number of passes). Every count uses the same
``spp_per_pass`` per device, so a device's pass is the same work whatever the count.

    python benchmarks/scaling.py                      # GPUs: 800x800, depth 8, 4096 spp, 1,2,4,8
    python benchmarks/scaling.py --json > scaling.json
    # CPU smoke test (forced host devices share the cores: expect no speedup):
    XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
        python benchmarks/scaling.py --resolution 16x16 --spp 16 --depth 3 --devices 1,2,4

See docs/DISTRIBUTED.md for the scaling model.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source tree

import jax  # noqa: E402

from jaxpt import options  # noqa: E402
from jaxpt.parallel import distributed as dist  # noqa: E402
from jaxpt.build import build_scene  # noqa: E402
from jaxpt.bundled import bundled_scene  # noqa: E402
from jaxpt.integrator.passes import device_kind  # noqa: E402
from jaxpt.render import RenderSession  # noqa: E402
from jaxpt.io.scene_file import load_scene  # noqa: E402


def run_one(scene, *, spp: int, k: int, n: int, key: int, reduction: str, reduction_repeats: int):
    devices = jax.devices()[:n]
    s = RenderSession(scene, spp=spp, key=key, spp_per_pass=k, devices=devices, reduction=reduction)
    compile_s = s.compile()
    pass_s = [info.seconds for info in s.passes()]
    cam = scene.camera
    pixels = cam.width * cam.height
    first_spp = sum(kv for _, kv in s._sharded.plan[0])
    timed = sum(pass_s[1:]) if len(pass_s) > 1 else pass_s[0]
    timed_spp = s.spp_done - first_spp if len(pass_s) > 1 else s.spp_done
    t_red = dist.time_reduction(devices, (cam.height, cam.width, 3), reduction=reduction,
                                repeats=reduction_repeats) if n > 1 else 0.0
    idle = len(pass_s) * n * k / spp - 1  # device slots left idle by the last pass
    return {
        "devices": n, "spp": s.spp_done, "spp_per_pass": k, "passes": len(pass_s),
        "compile_seconds": compile_s, "seconds": s.render_seconds,
        "samples_per_second": pixels * timed_spp / timed,
        "seconds_per_pass_median": sorted(pass_s)[len(pass_s) // 2],
        "reduction_seconds_per_pass": t_red, "reduction_seconds": t_red * len(pass_s),
        "idle_fraction_last_pass": idle, "spp_per_device": s.device_spp,
        "image_mean": [float(x) for x in s.image().mean(axis=(0, 1))],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default=None, help="scene file (default: the seed scene, cornell.txt)")
    p.add_argument("--resolution", default="800x800")
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--spp", type=int, default=4096)
    p.add_argument("--devices", default=None, help="comma list of device counts (default 1,2,4,8 "
                   "up to the devices present)")
    p.add_argument("--spp-per-pass", type=int, default=None,
                   help="per device (default: balanced for the largest count)")
    p.add_argument("--reduction", choices=options.CHOICES["reduction"], default=options.DEFAULT_REDUCTION)
    p.add_argument("--reduction-repeats", type=int, default=20)
    p.add_argument("--key", "--seed", dest="key", type=int, default=0,
                   help="random seed, RenderSession's key= (default 0; also written --seed)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    a = p.parse_args(argv)

    avail = len(jax.devices())
    counts = [int(x) for x in a.devices.split(",")] if a.devices else [n for n in (1, 2, 4, 8) if n <= avail]
    if max(counts) > avail:
        p.error(f"--devices {a.devices}: only {avail} device(s) here")
    w, h = (int(x) for x in a.resolution.lower().split("x"))
    desc = load_scene(a.scene or bundled_scene())
    desc = dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=w, height=h,
                                                                depth=a.depth))
    scene = build_scene(desc)
    k = a.spp_per_pass or dist.balanced_spp_per_pass(w * h, a.spp, max(counts))
    t0 = time.perf_counter()
    runs = []
    for n in counts:
        r = run_one(scene, spp=a.spp, k=k, n=n, key=a.key, reduction=a.reduction,
                    reduction_repeats=a.reduction_repeats)
        runs.append(r)
        print(f"  {n} device(s): {r['seconds']:.2f} s, {r['samples_per_second']:.4g} samples/s",
              file=sys.stderr, flush=True)
    base = next((r for r in runs if r["devices"] == 1), None)
    for r in runs:
        if base is not None:
            r["speedup"] = r["samples_per_second"] / base["samples_per_second"]
            r["speedup_wall"] = base["seconds"] / r["seconds"]
            r["efficiency"] = r["speedup"] / r["devices"]
    out = {"device": device_kind(), "device_count": avail, "processes": jax.process_count(),
           "jax": jax.__version__, "scene": str(a.scene or bundled_scene()), "width": w, "height": h,
           "depth": a.depth, "spp": a.spp, "spp_per_pass": k, "reduction": a.reduction,
           "total_seconds": time.perf_counter() - t0, "runs": runs}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{out['device']} x{avail}, jax {jax.__version__}: {w}x{h}, depth {a.depth}, {a.spp} spp, "
          f"{k} spp per pass per device, reduction {a.reduction}")
    print(f"{'devices':>7} {'seconds':>9} {'samples/s':>11} {'speedup':>8} {'effic.':>7} "
          f"{'passes':>6} {'reduce s':>9} {'reduce %':>8} {'idle %':>6}")
    for r in runs:
        sp = f"{r['speedup']:.2f}" if "speedup" in r else "-"
        ef = f"{100 * r['efficiency']:.1f}%" if "efficiency" in r else "-"
        red_pct = 100 * r["reduction_seconds"] / r["seconds"] if r["seconds"] > 0 else 0.0
        print(f"{r['devices']:>7} {r['seconds']:>9.3f} {r['samples_per_second']:>11.4g} {sp:>8} {ef:>7} "
              f"{r['passes']:>6} {r['reduction_seconds']:>9.4f} {red_pct:>7.2f}% "
              f"{100 * r['idle_fraction_last_pass']:>5.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
