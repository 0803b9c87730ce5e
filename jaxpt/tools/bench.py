"""``jaxpt bench``: throughput, compile time, memory and time-to-error on this device.

Renders the seed scene (800x800, depth 8) and optionally other scenes, for each compaction
variant and NEE on/off, and prints samples/s, path segments/s, compile seconds, peak device
memory and the seconds to reach a relMSE target against a reference image. When ``mitsuba``
is importable, Mitsuba 3 renders the same scenes in the same process (``cuda_ad_rgb`` on a
GPU, ``llvm_ad_rgb`` on a CPU; :mod:`jaxpt.tools.peer_mitsuba`) and the jaxpt/Mitsuba ratios are
printed: samples/s (above 1 is jaxpt faster) and seconds to the relMSE target (below 1 is
jaxpt faster).

The physical bound: each path segment must read and write the per-lane state of the pool once
(``lane_bytes``: origin, direction, throughput, radiance and the counters, as stored), and each
finished sample writes its radiance once; ``bytes_per_segment * segments/s`` is the bandwidth
that traffic alone needs, reported against a measured device copy (read + write) bandwidth.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import resource
import sys

import numpy as np

from ..build import build_scene
from ..bundled import bundled_scene
from ..converge import first_below
from ..integrator.passes import default_pool_size, device_kind
from .. import options
from ..options import DEFAULT_RNG
from ..render import RenderSession
from ..io.scene_file import load_scene


def _peak_bytes() -> int | None:
    """The device's peak bytes in use, else (the CPU) the process's resident high-water mark."""
    dev = device_memory()
    return dev["peak_bytes_in_use"] if dev else host_memory()["peak_rss_bytes"]


def host_memory() -> dict:
    """This process's resident memory: ``rss_bytes`` now and ``peak_rss_bytes``, its high-water
    mark (``VmHWM`` of /proc/self/status since the start or the last :func:`reset_host_peak`;
    where there is no /proc, ``getrusage``'s ``ru_maxrss``, since the start). Process-wide: it
    counts every library in the process, jaxpt's and any other's alike."""
    out = {}
    try:
        for line in open("/proc/self/status"):
            if line.startswith(("VmRSS:", "VmHWM:")):
                key = "rss_bytes" if line.startswith("VmRSS") else "peak_rss_bytes"
                out[key] = int(line.split()[1]) * 1024
    except OSError:
        pass
    if "peak_rss_bytes" not in out:
        out["peak_rss_bytes"] = int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    return out


def reset_host_peak() -> bool:
    """Restart the high-water mark of :func:`host_memory` at the present resident size (Linux:
    ``5`` written to /proc/self/clear_refs). False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def device_memory() -> dict | None:
    """``bytes_in_use`` and ``peak_bytes_in_use`` of JAX's first device (the peak since the process
    started: JAX cannot reset it), or None where the backend keeps no statistics (the CPU)."""
    import jax

    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - CPU backends may not implement it
        stats = None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return {"bytes_in_use": int(stats.get("bytes_in_use", 0)),
            "peak_bytes_in_use": int(stats["peak_bytes_in_use"])}


def lane_bytes(scene, rng: str = DEFAULT_RNG) -> int:
    """Bytes of pool state per lane, as the while loop carries it (see ``wavefront.PoolState``)."""
    f = 4 if scene.camera.eye.dtype == np.float32 else 8
    # sid, bounce (int32), key (uint32); the float fields; delta_prev (bool)
    widths = {"o": 3, "d": 3, "beta": 3, "L": 3, "pdf_prev": 1, "eta2": 1}
    n = 4 + 4 + 4 + sum(w * f for w in widths.values()) + 1
    if scene.features.media:
        n += 4 + 3 * f  # medium id, last scattering vertex
    if rng == "sobol":
        n += 4  # the sample index
    return n


def copy_bandwidth(n_bytes: int = 1 << 28, repeats: int = 5) -> float:
    """Device copy bandwidth in bytes/s (bytes read plus bytes written) of ``x + 1`` on a
    float32 array of ``n_bytes``, best of ``repeats`` after one warm-up."""
    import time

    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: x + 1.0)
    x = jnp.zeros(n_bytes // 4, jnp.float32)
    f(x).block_until_ready()
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(x).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2 * n_bytes / best


def bandwidth_bound(run: dict, lane_b: int, copy_bps: float) -> dict:
    """The state traffic a run needed per second, against the device's copy bandwidth."""
    per_seg = 2 * lane_b + 12 / run["segments_per_sample"]
    need = per_seg * run["segments_per_second"]
    return {"lane_bytes": lane_b, "bytes_per_segment": round(per_seg, 2),
            "state_bytes_per_second": need, "copy_bytes_per_second": copy_bps,
            "fraction_of_copy_bandwidth": need / copy_bps}


def throughput(scene, *, spp, nee, variant, pool_size=None, filter="box", key=0, devices=None,
               rng=DEFAULT_RNG, light_sampling="area", fences=None, workers=None, worker_pool=None,
               keep_image=False, seed=None):
    """One timed render; returns a dict of measurements (compile excluded from rates).
    ``key``: the random seed, as :class:`RenderSession`'s (``seed=``: its deprecated former name).
    ``keep_image``: also return the rendered image (``"image"``, a numpy array of all its spp).
    ``workers``: on CPU worker processes (:mod:`jaxpt.parallel.workers`) instead of ``devices``; their
    rate is that of the whole render (the workers report no warm-up pass apart).
    ``worker_pool``: a :class:`jaxpt.parallel.workers.WorkerPool` of ``workers`` processes to render on
    (default: processes of the run's own)."""
    if seed is not None:
        key = options.renamed({"seed": seed}, ("seed",), "throughput")["key"]
    kw = dict(key=key, nee=nee, variant=variant, pool_size=pool_size, filter=filter, rng=rng,
              light_sampling=light_sampling, fences=fences)
    if workers:
        from ..parallel.workers import WorkerSession

        s = WorkerSession(scene, spp=spp, workers=workers, pool=worker_pool, **kw)
    else:
        s = RenderSession(scene, spp=spp, devices=devices, **kw)
    compile_s = s.compile()
    if workers:
        warm = warm_spp = 0
        step_spp = s.cfg.spp_per_pass * s.n_workers  # one sub-pass per worker: a devices= pass
    else:
        s.step()  # warm-up pass: first execution pays allocation
        warm, warm_spp = s.render_seconds, s.spp_done
        step_spp = warm_spp
    for _ in s.passes():
        pass
    n_pix = scene.camera.width * scene.camera.height
    image = np.asarray(s.image())
    more = s.spp_done > warm_spp  # time only the passes after the warm-up, when there are any
    timed_spp = s.spp_done - warm_spp if more else s.spp_done
    secs = s.render_seconds - warm if more else s.render_seconds
    return {
        "variant": variant, "nee": nee, "spp": s.spp_done, "pool_size": s.cfg.pool_size,
        "devices": s.n_workers if workers else s.n_devices, "workers": workers, "rng": rng,
        "light_sampling": light_sampling, "fences": s.cfg.fences,
        "spp_per_pass": s.cfg.spp_per_pass, "spp_per_step": step_spp, "compile_seconds": round(compile_s, 3),
        "render_seconds": round(s.render_seconds, 3),
        "samples_per_second": n_pix * timed_spp / secs,
        "segments_per_sample": s.segments / (n_pix * s.spp_done),
        "segments_per_second": s.segments / (n_pix * s.spp_done) * n_pix * timed_spp / secs,
        "nonfinite_samples": s.nonfinite_samples, "peak_bytes": None if workers else _peak_bytes(),
        "image_mean": [float(x) for x in image.mean(axis=(0, 1))],
        **({"image": image} if keep_image else {}),
    }


def time_to_error(scene, reference, *, target=1e-2, nee=True, variant="regen", max_seconds=120.0,
                  key=1, spp_per_pass=None, devices=None, rng=DEFAULT_RNG, light_sampling="area",
                  fences=None, workers=None, worker_pool=None, seed=None):
    """Seconds of rendering (compile excluded) until relMSE(img, ref) <= target. ``workers``:
    on CPU worker processes: the error of each snapshot (:meth:`WorkerSession.snapshot`, taken
    while the workers go on), timed at the end of the last pass that the snapshot holds
    (``worker_pool``, ``key``: as for :func:`throughput`)."""
    if seed is not None:
        key = options.renamed({"seed": seed}, ("seed",), "time_to_error")["key"]
    kw = dict(key=key, nee=nee, variant=variant, spp_per_pass=spp_per_pass, rng=rng,
              light_sampling=light_sampling, fences=fences)
    if workers:
        from ..parallel.workers import WorkerSession

        s = WorkerSession(scene, spp=1 << 16, workers=workers, pool=worker_pool, **kw)
        try:
            s.compile()
            r = first_below(_snapshot_points(s), reference, target, max_seconds)
            s.stop()  # after their current passes: a shared pool's workers stay for the next run
        finally:
            s.close()
        r["workers"] = workers
    else:
        s = RenderSession(scene, spp=1 << 20, devices=devices, **kw)
        s.compile()
        r = first_below(_pass_points(s), reference, target, max_seconds)
    r["fences"] = s.cfg.fences
    return r


def _pass_points(s):
    """(spp, render seconds, image) after each pass of a RenderSession."""
    while not s.done:
        s.step()
        yield s.spp_done, s.render_seconds, s.image()


def _snapshot_points(s):
    """(spp, render seconds, image) of each WorkerSession snapshot, the workers going on."""
    while True:
        snap = s.snapshot()
        yield sum(snap.worker_spp), snap.render_seconds, snap.image
        if s.done:
            return


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxpt bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="*", default=None, help="scene files (default: the seed scene)")
    p.add_argument("--resolution", default="800x800", metavar="WxH",
                   help="film size every scene is rendered at (default 800x800)")
    p.add_argument("--spp", type=int, default=None, help="spp per throughput run")
    p.add_argument("--variants", default="regen,mask",
                   help="comma list of pool variants to time: regen (path regeneration), mask "
                        "(refill when all lanes are done), compact, sort (default regen,mask)")
    p.add_argument("--nee", default="on,off",
                   help="comma list: on (next-event estimation with MIS), off (plain path "
                        "tracing); each is timed (default on,off)")
    p.add_argument("--pool-sizes", default=None, help="comma list of pool sizes to sweep")
    p.add_argument("--reference", default=None, help="reference image (.exr or .npy) for "
                   "time-to-relMSE; box-downsampled to the resolution (first scene only)")
    p.add_argument("--target", type=float, default=1e-2,
                   help="relMSE against --reference that time-to-error stops at (default 1e-2)")
    p.add_argument("--max-seconds", type=float, default=120.0,
                   help="give up time-to-error after this many seconds of rendering (default 120)")
    p.add_argument("--mitsuba", choices=("auto", "on", "off"), default="auto",
                   help="run Mitsuba 3 on the same scenes (auto: when importable)")
    p.add_argument("--mi-variant", default=None,
                   help="Mitsuba variant (default: cuda_ad_rgb on a GPU, llvm_ad_rgb on a CPU)")
    p.add_argument("--rng", default=DEFAULT_RNG, help="comma list of samplers: sobol (the default, "
                   "Owen-scrambled Sobol), hash (independent, the counter hash), threefry (JAX's)")
    p.add_argument("--light-sampling", default="area", help="comma list: area (the default), "
                   "solid_angle (near cube-light faces by solid angle)")
    p.add_argument("--fences", default="auto", help="comma list: auto (the default: on on a CPU), "
                   "on, off (fusion fences, jaxpt.kernels.fusion)")
    p.add_argument("--devices", default=None, metavar="N|all|one",
                   help="devices per render (default as jaxpt render: on a CPU one device per core)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="render on N CPU worker processes (jaxpt.parallel.workers) instead of the devices; "
                        "time-to-error reads the workers' snapshots as they go on")
    p.add_argument("--json", action="store_true",
                   help="print every run's figures as JSON on stdout (the log lines go to stderr)")
    return p


def main(argv=None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    if a.workers is not None and a.workers < 1:
        p.error(f"--workers {a.workers}: expected at least 1")
    lists = [("variant", "--variants", a.variants, None), ("nee", "--nee", a.nee, ("on", "off")),
             ("rng", "--rng", a.rng, None), ("light_sampling", "--light-sampling", a.light_sampling, None),
             ("fences", "--fences", a.fences, tuple(_FENCES))]
    for name, flag, text, allowed in lists:  # every value before the first run
        for v in text.split(","):
            try:
                options.check(name, v, allowed)
            except ValueError as e:
                p.error(f"{flag}: {e}")

    from ..parallel import distributed
    from . import peer_mitsuba
    from ..converge import load_reference

    distributed.use_cpu_cores()  # as the command line does (a no-op once JAX has started)
    if a.devices is None:
        devices = distributed.default_devices()
    elif a.devices == "one":
        devices = None
    else:
        devices = a.devices if a.devices == "all" else int(a.devices)

    w, h = (int(x) for x in a.resolution.lower().split("x"))
    device = device_kind()
    on_cpu = device == "cpu"
    spp = a.spp or (4 if on_cpu else 256)
    scenes = a.scenes or [str(bundled_scene())]
    use_mi = a.mitsuba == "on" or (a.mitsuba == "auto" and peer_mitsuba.mitsuba_available())
    if a.mitsuba == "on" and not peer_mitsuba.mitsuba_available():
        print("jaxpt bench: --mitsuba on, but mitsuba is not importable (pip install mitsuba)",
              file=sys.stderr)
        return 2
    copy_bps = copy_bandwidth()
    out = {"device": device, "default_pool": default_pool_size(), "copy_bytes_per_second": copy_bps,
           "runs": []}
    print(f"device={device} copy_bandwidth={copy_bps / 1e9:.1f} GB/s", file=sys.stderr, flush=True)
    if use_mi:
        mi_variant, notes = peer_mitsuba.pick_variant(a.mi_variant or peer_mitsuba.default_variant(device))
        out["mitsuba"] = {"variant": mi_variant, "notes": notes, "runs": []}
        if mi_variant == "scalar_rgb":  # a fallback: its timings say nothing of Mitsuba's speed
            print(f"mitsuba: {notes[0]}; no Mitsuba timings", file=sys.stderr)
            use_mi = False
    # With --workers, one pool of processes renders every run: they start once, and keep
    # their JAX and compiled programs from run to run.
    worker_pool = None
    if a.workers:
        from ..parallel.workers import WorkerPool

        worker_pool = WorkerPool(a.workers)
    with worker_pool if worker_pool is not None else contextlib.nullcontext():
        for si, path in enumerate(scenes):
            desc = load_scene(path).with_camera(width=w, height=h)
            scene = build_scene(desc)
            pools = [int(x) for x in a.pool_sizes.split(",")] if a.pool_sizes else [None]
            for variant in a.variants.split(","):
                for nee in a.nee.split(","):
                    for pool in pools:
                        for rng, ls, fe in _choices(a):
                            r = throughput(scene, spp=spp, nee=nee == "on", variant=variant,
                                           pool_size=pool, devices=devices, rng=rng, light_sampling=ls,
                                           fences=fe, workers=a.workers,
                                           worker_pool=worker_pool)
                            r["scene"] = path
                            r["bandwidth"] = bandwidth_bound(r, lane_bytes(scene, rng), copy_bps)
                            out["runs"].append(r)
                            _log(r)
            ref = None
            if a.reference and si == 0:
                ref, _ = load_reference(a.reference, w, h)
                for nee in a.nee.split(","):
                    for rng, ls, fe in _choices(a):
                        r = time_to_error(scene, ref, target=a.target, nee=nee == "on",
                                          max_seconds=a.max_seconds, devices=devices, rng=rng,
                                          light_sampling=ls, fences=fe, workers=a.workers,
                                          worker_pool=worker_pool)
                        r.update(scene=path, nee=nee == "on", rng=rng, light_sampling=ls)
                        out.setdefault("time_to_error", []).append(r)
                        _log(r)
            if use_mi:
                out["mitsuba"]["runs"].append(_mitsuba_runs(peer_mitsuba, desc, path, out, ref, spp, a))
    if use_mi:
        out["ratios"] = ratios(out)
        for r in out["ratios"]:
            _log(r)
    if a.json:
        print(json.dumps(out, indent=1))
    return 0


_FENCES = {"auto": None, "on": True, "off": False}


def _choices(a):
    """(rng, light_sampling, fences) of the command line, the first of each first."""
    return [(r, ls, _FENCES[f]) for r in a.rng.split(",") for ls in a.light_sampling.split(",")
            for f in a.fences.split(",")]


def _mitsuba_runs(peer, desc, path, out, ref, spp, a) -> dict:
    """Mitsuba's throughput (and time to error when there is a reference) on one scene."""
    w, h = desc.camera.width, desc.camera.height
    rec = {"scene": path}
    try:
        mi_scene, notes = peer.load_peer_scene(desc, out["mitsuba"]["variant"])
    except ValueError as e:  # a scene the translation refuses
        rec["skipped"] = str(e)
        print(f"mitsuba: {path}: skipped: {e}", file=sys.stderr)
        return rec
    rec["notes"] = notes
    rec.update(peer.peer_throughput(mi_scene, width=w, height=h, spp=spp))
    _log({"renderer": "mitsuba", **rec})
    if ref is not None:
        # The same increment as jaxpt's passes, so both are checked as often.
        inc = next((r["spp_per_step"] for r in out["runs"] if r["scene"] == path), 1)
        t = peer.peer_time_to_error(mi_scene, ref, increment=inc, target=a.target,
                                    max_seconds=a.max_seconds)
        rec["time_to_error"] = {**t, "increment": inc}
        _log({"renderer": "mitsuba", **t})
    return rec


def ratios(out: dict) -> list[dict]:
    """jaxpt/Mitsuba per scene: samples/s of jaxpt's fastest NEE run (> 1: jaxpt faster) and
    seconds to the relMSE target (< 1: jaxpt faster) of the first ``--rng`` listed."""
    res = []
    for m in out["mitsuba"]["runs"]:
        if "samples_per_second" not in m:
            continue
        ours = [r for r in out["runs"] if r["scene"] == m["scene"] and r["nee"]]
        if not ours:
            continue
        best = max(ours, key=lambda r: r["samples_per_second"])
        row = {"scene": m["scene"], "variant": best["variant"],
               "samples_per_second_ratio": best["samples_per_second"] / m["samples_per_second"]}
        tte = [t for t in out.get("time_to_error", []) if t["scene"] == m["scene"] and t["nee"]]
        mt = m.get("time_to_error", {})
        if tte and tte[0]["seconds"] and mt.get("seconds"):
            row["seconds_to_target_ratio"] = tte[0]["seconds"] / mt["seconds"]
            row["rng"] = tte[0].get("rng")
            row["light_sampling"] = tte[0].get("light_sampling")
        res.append(row)
    return res


def _log(r):
    keys = ("renderer", "scene", "variant", "nee", "rng", "light_sampling", "fences",
            "devices", "pool_size", "spp", "compile_seconds",
            "samples_per_second", "segments_per_second", "peak_bytes", "seconds", "relmse",
            "samples_per_second_ratio", "seconds_to_target_ratio")
    line = "  ".join(f"{k}={_fmt(r[k])}" for k in keys if k in r)
    if "bandwidth" in r:
        line += f"  state_traffic={r['bandwidth']['fraction_of_copy_bandwidth']:.2%}_of_copy_bandwidth"
    print(line, file=sys.stderr, flush=True)


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


if __name__ == "__main__":
    sys.exit(main())
