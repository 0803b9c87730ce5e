"""``jaxpt bench``: throughput, compile time, memory and time-to-error on this device.

Renders the seed scene (800x800, depth 8) and optionally other scenes, for each compaction
variant and NEE on/off, and prints samples/s, path segments/s, compile seconds, peak device
memory and the seconds to reach a relMSE target against a reference image. When ``mitsuba``
is importable, Mitsuba 3 renders the same scenes in the same run (``examples/compare_mitsuba``).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys

import numpy as np

from .build import build_scene
from .bundled import bundled_scene
from .metrics import relmse
from .render import RenderSession, default_pool_size, device_kind
from .scene_file import load_scene


def _peak_bytes() -> int | None:
    import jax

    d = jax.devices()[0]
    try:
        stats = d.memory_stats()
    except Exception:  # noqa: BLE001 - CPU backends may not implement it
        stats = None
    if stats and "peak_bytes_in_use" in stats:
        return int(stats["peak_bytes_in_use"])
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def downsample_to(ref: np.ndarray, h: int, w: int) -> np.ndarray:
    """Box-downsample a reference by an integer factor to (h, w)."""
    fy, fx = ref.shape[0] // h, ref.shape[1] // w
    if fy * h != ref.shape[0] or fx * w != ref.shape[1]:
        raise ValueError(f"reference {ref.shape[:2]} is not an integer multiple of {(h, w)}")
    return ref.reshape(h, fy, w, fx, 3).mean(axis=(1, 3))


def throughput(scene, *, spp, nee, variant, pool_size=None, filter="box", seed=0):
    """One timed render; returns a dict of measurements (compile excluded from rates)."""
    s = RenderSession(scene, spp=spp, key=seed, nee=nee, variant=variant, pool_size=pool_size,
                      filter=filter)
    compile_s = s.compile()
    s.step()  # warm-up pass: first execution pays allocation
    warm = s.render_seconds
    for _ in s.passes():
        pass
    n_pix = scene.camera.width * scene.camera.height
    timed_spp = s.spp_done - s.cfg.k if s.spp_done > s.cfg.k else s.spp_done
    secs = s.render_seconds - warm if s.spp_done > s.cfg.k else s.render_seconds
    return {
        "variant": variant, "nee": nee, "spp": s.spp_done, "pool_size": s.cfg.pool,
        "spp_per_pass": s.cfg.k, "compile_seconds": round(compile_s, 3),
        "render_seconds": round(s.render_seconds, 3),
        "samples_per_second": n_pix * timed_spp / secs,
        "segments_per_sample": s.segments / (n_pix * s.spp_done),
        "segments_per_second": s.segments / (n_pix * s.spp_done) * n_pix * timed_spp / secs,
        "nonfinite_samples": s.nonfinite_samples, "peak_bytes": _peak_bytes(),
        "image_mean": [float(x) for x in s.image().mean(axis=(0, 1))],
    }


def time_to_error(scene, reference, *, target=1e-2, nee=True, variant="regen", max_seconds=120.0,
                  seed=1, spp_per_pass=None):
    """Seconds of rendering (compile excluded) until relMSE(img, ref) <= target."""
    big = 1 << 20
    s = RenderSession(scene, spp=big, key=seed, nee=nee, variant=variant, spp_per_pass=spp_per_pass)
    s.compile()
    trace = []
    while s.render_seconds < max_seconds:
        s.step()
        e = relmse(s.image(), reference)
        trace.append((s.spp_done, round(s.render_seconds, 3), e))
        if e <= target:
            return {"target": target, "seconds": s.render_seconds, "spp": s.spp_done, "relmse": e,
                    "trace": trace[-5:]}
    return {"target": target, "seconds": None, "spp": s.spp_done, "relmse": trace[-1][2],
            "trace": trace[-5:], "note": f"not reached in {max_seconds} s"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="jaxpt bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="*", default=None, help="scene files (default: the seed scene)")
    p.add_argument("--resolution", default="800x800")
    p.add_argument("--spp", type=int, default=None, help="spp per throughput run")
    p.add_argument("--variants", default="regen,mask")
    p.add_argument("--nee", default="on,off")
    p.add_argument("--pool-sizes", default=None, help="comma list of pool sizes to sweep")
    p.add_argument("--reference", default=None, help="reference EXR for time-to-relMSE")
    p.add_argument("--target", type=float, default=1e-2)
    p.add_argument("--max-seconds", type=float, default=120.0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)

    import dataclasses

    from .image import read_image

    w, h = (int(x) for x in a.resolution.lower().split("x"))
    on_cpu = device_kind() == "cpu"
    spp = a.spp or (4 if on_cpu else 256)
    scenes = a.scenes or [str(bundled_scene())]
    out = {"device": device_kind(), "default_pool": default_pool_size(), "runs": []}
    for path in scenes:
        desc = load_scene(path)
        desc = dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=w, height=h))
        scene = build_scene(desc)
        pools = [int(x) for x in a.pool_sizes.split(",")] if a.pool_sizes else [None]
        for variant in a.variants.split(","):
            for nee in a.nee.split(","):
                for pool in pools:
                    r = throughput(scene, spp=spp, nee=nee == "on", variant=variant, pool_size=pool)
                    r["scene"] = path
                    out["runs"].append(r)
                    _log(r)
        if a.reference:
            raw = np.load(a.reference) if a.reference.endswith(".npy") else read_image(a.reference)
            ref = downsample_to(raw, h, w)
            for nee in a.nee.split(","):
                r = time_to_error(scene, ref, target=a.target, nee=nee == "on",
                                  max_seconds=a.max_seconds)
                r.update(scene=path, nee=nee == "on")
                out.setdefault("time_to_error", []).append(r)
                _log(r)
    if a.json:
        print(json.dumps(out, indent=1))
    return 0


def _log(r):
    keys = ("variant", "nee", "pool_size", "spp", "compile_seconds", "samples_per_second",
            "segments_per_second", "peak_bytes", "seconds", "relmse")
    print("  ".join(f"{k}={_fmt(r[k])}" for k in keys if k in r), file=sys.stderr, flush=True)


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


if __name__ == "__main__":
    sys.exit(main())
