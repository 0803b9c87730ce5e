"""Every bundled scene, and two of long specular chains, jaxpt against Mitsuba 3 on the CPU.

    PYTHONPATH=. python benchmarks/bench_scenes.py [--resolution 128x128] [--spp 256] [--rounds 3]
        [--ref-spp 4096] [--scenes cornell,mirror,...] [--out benchmarks/results/scenes_cpu]
    PYTHONPATH=. python benchmarks/bench_scenes.py --table benchmarks/results/scenes_cpu.json

Scenes: the eight of ``scenes/`` (cornell, mirror, glass, glossy, dof, medium, mesh, frames: frame 0)
and ``benchmarks/scenes/glass_in_glass.txt`` and ``facing_mirrors.txt``, at ``--resolution`` and
each scene's own DEPTH. jaxpt renders as ``jaxpt render`` does by default: one process, one XLA
device per core (``distributed.use_cpu_cores`` and ``default_devices``), the default sampler,
pool and passes, the command line's persistent compilation cache. Mitsuba 3 ``llvm_ad_rgb``
renders the translated scene (:mod:`jaxpt.tools.peer_mitsuba`) in the same process with its
``independent``, ``multijitter`` and ``ldsampler`` samplers, all at ``--spp``.

Per scene, ``--rounds`` rounds alternate the four renderers, each round with a seed of its own;
jaxpt's time is that of its passes after the first (:func:`jaxpt.tools.bench.throughput`), a
Mitsuba render is timed after one warm-up render of the same spp (its kernels compiled).
Reported: samples/s and segments/s of the best round (Mitsuba reports no segment count); relMSE
against the reference, averaged over the rounds, less the reference's own noise; efficiency
``1 / (relMSE * seconds)`` of the best round's seconds; seconds to relMSE 1e-2, *estimated* from
relMSE ~ 1/spp (``relMSE * spp / 1e-2`` samples per pixel at the best rate), not measured; and
jaxpt's efficiency over that of Mitsuba's best sampler on the scene (and of its independent one).

The reference is Mitsuba's (independent sampler, ``--ref-spp`` in chunks of ``--ref-chunk``),
cached in ``--ref-dir`` by scene text, size, spp and Mitsuba version; its noise is estimated
from its two halves (``(A - B)^2 / 4`` per pixel) and subtracted from every relMSE. Where the
translation is not exact (glossy: Phong as Beckmann) a relMSE against Mitsuba also holds the
difference of the two renderers, so ``relmse_variance`` is given too: the spread over the
rounds' images (unbiased sample variance per pixel over ``ref^2 + 1e-2``), free of any bias, and
``relmse_bias`` = relMSE - that. Writes ``--out``.json and a Markdown table ``--out``.md made from
the JSON (``--table`` remakes it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BUNDLED = ("cornell", "mirror", "glass", "glossy", "dof", "medium", "mesh", "frames")
OWN = ("glass_in_glass", "facing_mirrors")
MI_SAMPLERS = ("independent", "multijitter", "ldsampler")
TARGET = 1e-2
EPS = 1e-2  # jaxpt.metrics.relmse's
# Debian 12's LLVM 19 (apt-get install libllvm19): drjit 1.5 fails with the default LLVM 14/15.
_LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"


def scene_path(name: str) -> Path:
    return ROOT / ("scenes" if name in BUNDLED else "benchmarks/scenes") / f"{name}.txt"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def reference(name, desc, *, spp, chunk, ref_dir: Path, variant, text: bytes | None = None,
              mi_scene=None) -> dict:
    """Mitsuba's reference image and its own relMSE (from its two halves), cached on disk under
    ``name`` and a hash of ``text`` (default: the scene file's bytes; it must identify the
    scene, meshes included), the size, spp and Mitsuba version. ``mi_scene``: the translated
    scene, loaded with the ``independent`` sampler, when the caller has it (else it is loaded)."""
    import mitsuba as mi

    from jaxpt.tools.peer_mitsuba import load_peer_scene, render_mitsuba

    w, h = desc.camera.width, desc.camera.height
    text = scene_path(name).read_bytes() if text is None else text
    key = hashlib.sha1(text + f"{w}x{h} {spp} {chunk} {mi.__version__} {variant}".encode()).hexdigest()[:10]
    f = ref_dir / f"{name}_{w}x{h}_{spp}spp_{key}.npz"
    if f.is_file():
        z = np.load(f)
        return {"image": z["image"].astype(np.float64), "relmse_self": float(z["relmse_self"]),
                "seconds": float(z["seconds"]), "file": _rel(f), "cached": True}
    n = max(2, spp // chunk)
    n += n % 2
    if mi_scene is None:
        mi_scene, _ = load_peer_scene(desc, variant, "independent")
    imgs, secs = render_mitsuba(mi_scene, [chunk] * n, seed0=1_000_000)
    a, b = np.mean(imgs[: n // 2], axis=0), np.mean(imgs[n // 2:], axis=0)
    ref = 0.5 * (a + b)
    self_err = float(np.mean((a - b) ** 2 / 4 / (ref * ref + EPS)))
    ref_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(f, image=ref.astype(np.float32), relmse_self=self_err, seconds=sum(secs))
    return {"image": ref, "relmse_self": self_err, "seconds": sum(secs), "file": _rel(f),
            "cached": False}


def summarise(rec: dict, imgs, ref: dict, pixels: int) -> dict:
    """relMSE (less the reference's noise), its variance part, efficiency, time to 1e-2."""
    from jaxpt.metrics import relmse

    r = ref["image"]
    errs = [relmse(i, r) - ref["relmse_self"] for i in imgs]
    var = float(np.mean(np.var(np.stack(imgs), axis=0, ddof=1) / (r * r + EPS))) if len(imgs) > 1 else None
    secs = min(rec["seconds_rounds"])
    err = float(np.mean(errs))
    sps = pixels * rec["spp"] / secs
    rec.update(seconds=secs, samples_per_second=sps, relmse_rounds=errs, relmse=err,
               relmse_spp=err * rec["spp"], relmse_variance=var,
               relmse_bias=None if var is None else err - var,
               efficiency=1.0 / (err * secs), efficiency_variance=None if var is None else 1.0 / (var * secs),
               spp_to_target_est=err * rec["spp"] / TARGET,
               seconds_to_target_est=err * rec["spp"] / TARGET * pixels / sps)
    if "segments_per_sample" in rec:
        rec["segments_per_second"] = rec["segments_per_sample"] * sps
    return rec


def bench_scene(name, a, ref_dir, devices, variant) -> dict:
    from jaxpt.build import build_scene
    from jaxpt.io.scene_file import load_scene
    from jaxpt.tools.bench import throughput
    from jaxpt.tools.peer_mitsuba import load_peer_scene, render_mitsuba

    w, h = a.width, a.height
    desc = load_scene(scene_path(name)).with_camera(width=w, height=h)
    t0 = time.perf_counter()
    ref = reference(name, desc, spp=a.ref_spp, chunk=a.ref_chunk, ref_dir=ref_dir, variant=variant)
    print(f"# {name}: reference {a.ref_spp} spp ({'cached' if ref['cached'] else 'rendered'}, "
          f"{time.perf_counter() - t0:.1f} s), its relMSE {ref['relmse_self']:.3g}",
          file=sys.stderr, flush=True)
    scene = build_scene(desc)
    mi_scenes, notes = {}, []
    for s in MI_SAMPLERS:
        mi_scenes[s], notes = load_peer_scene(desc, variant, s)
        # warm-up: compiles this spp's kernels (the first render with a second seed recompiles too)
        render_mitsuba(mi_scenes[s], [a.spp, a.spp], seed0=77_000)
    recs = {"jaxpt": {"renderer": "jaxpt", "sampler": "sobol (default)", "spp": a.spp, "seconds_rounds": []}}
    for s in MI_SAMPLERS:
        recs[s] = {"renderer": f"mitsuba {variant}", "sampler": s, "spp": a.spp, "seconds_rounds": []}
    imgs = {k: [] for k in recs}
    for rnd in range(a.rounds):
        r = throughput(scene, spp=a.spp, nee=True, variant="regen", devices=devices, key=rnd + 1,
                       keep_image=True)
        j = recs["jaxpt"]
        # the whole render's seconds at the rate of its passes after the first
        j["seconds_rounds"].append(w * h * r["spp"] / r["samples_per_second"])
        j.setdefault("compile_seconds", []).append(r["compile_seconds"])
        j["segments_per_sample"] = r["segments_per_sample"]
        j.update(devices=r["devices"], spp_per_pass=r["spp_per_pass"], pool_size=r["pool_size"])
        imgs["jaxpt"].append(r["image"])
        for s in MI_SAMPLERS:
            (img,), (dt,) = render_mitsuba(mi_scenes[s], [a.spp], seed0=rnd + 1)
            recs[s]["seconds_rounds"].append(dt)
            imgs[s].append(img)
        print(f"  round {rnd}: " + "  ".join(f"{k} {v['seconds_rounds'][-1]:.2f} s" for k, v in recs.items()),
              file=sys.stderr, flush=True)
    for k, rec in recs.items():
        summarise(rec, imgs[k], ref, w * h)
    mis = [recs[s] for s in MI_SAMPLERS]
    best = max(mis, key=lambda m: m["efficiency"])
    best_var = max(mis, key=lambda m: m["efficiency_variance"] or 0.0)
    j = recs["jaxpt"]
    out = {"scene": name, "file": str(scene_path(name).relative_to(ROOT)), "width": w, "height": h,
           "depth": desc.camera.depth, "spp": a.spp, "rounds": a.rounds,
           "reference": {k: v for k, v in ref.items() if k != "image"} | {"spp": a.ref_spp},
           "mitsuba_notes": notes, "runs": list(recs.values()),
           "mitsuba_best": best["sampler"],
           "efficiency_ratio_best": j["efficiency"] / best["efficiency"],
           "efficiency_ratio_independent": j["efficiency"] / recs["independent"]["efficiency"],
           "samples_per_second_ratio_best": j["samples_per_second"] / best["samples_per_second"],
           "mitsuba_best_variance": best_var["sampler"],
           "efficiency_variance_ratio_best": j["efficiency_variance"] / best_var["efficiency_variance"]}
    print(f"  {name}: efficiency jaxpt/mitsuba {best['sampler']} {out['efficiency_ratio_best']:.3f}, "
          f"/independent {out['efficiency_ratio_independent']:.3f}", file=sys.stderr, flush=True)
    return out


def _g(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def _m(v):
    return f"{v / 1e6:.2f} M"


def table(res: dict) -> str:
    """The Markdown tables of a result JSON."""
    lines = [f"Generated by `benchmarks/bench_scenes.py` from `{res.get('json', 'the JSON')}`. "
             f"{res['cpu']}, {res['cores']} cores; load average {res['load_start']} at the start, "
             f"{res['load_end']} at the end (1, 5, 15 min). {res['width']}x{res['height']}, "
             f"{res['spp']} spp, "
             f"{res['rounds']} rounds, reference Mitsuba {res['ref_spp']} spp. Efficiency = "
             f"1 / (relMSE x seconds); seconds to relMSE 1e-2 estimated from relMSE ~ 1/spp.", "",
             "| scene | jaxpt samples/s | jaxpt segments/s | Mitsuba best sampler | its samples/s | "
             "relMSE x spp: jaxpt / indep. / best | s to 1e-2: jaxpt / best | efficiency jaxpt / indep. | "
             "**efficiency jaxpt / best** | same, variance only |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in res["scenes"]:
        runs = {r["sampler"]: r for r in s["runs"]}
        j = s["runs"][0]
        b, ind = runs[s["mitsuba_best"]], runs["independent"]
        lines.append(
            f"| {s['scene']} | {_m(j['samples_per_second'])} | {_m(j['segments_per_second'])} | "
            f"{s['mitsuba_best']} | {_m(b['samples_per_second'])} | "
            f"{j['relmse_spp']:.3g} / {ind['relmse_spp']:.3g} / {b['relmse_spp']:.3g} | "
            f"{j['seconds_to_target_est']:.3g} / {b['seconds_to_target_est']:.3g} | "
            f"{s['efficiency_ratio_independent']:.2f} | **{s['efficiency_ratio_best']:.2f}** | "
            f"{s['efficiency_variance_ratio_best']:.2f} ({s['mitsuba_best_variance']}) |")
    lines += ["", "Every run (relMSE averaged over the rounds, less the reference's own; bias = relMSE - "
              "the rounds' spread):", "",
              "| scene | renderer | sampler | best s | samples/s | relMSE | variance part | bias | "
              "efficiency | s to 1e-2 (est.) |", "|" + " --- |" * 10]
    for s in res["scenes"]:
        for r in s["runs"]:
            lines.append(f"| {s['scene']} | {r['renderer']} | {r['sampler']} | {r['seconds']:.3g} | "
                         f"{_m(r['samples_per_second'])} | {r['relmse']:.3g} | {_g(r['relmse_variance'])} | "
                         f"{_g(r['relmse_bias'], '.2g')} | {r['efficiency']:.3g} | "
                         f"{r['seconds_to_target_est']:.3g} |")
    return "\n".join(lines) + "\n"


def comparison_arguments(p, *, rounds, ref_spp, ref_chunk, out):
    """The options every jaxpt-against-Mitsuba benchmark takes: rounds, the reference's spp,
    chunk and cache directory, the output stem (under benchmarks/results) and ``--table``."""
    p.add_argument("--rounds", type=int, default=rounds)
    p.add_argument("--ref-spp", type=int, default=ref_spp)
    p.add_argument("--ref-chunk", type=int, default=ref_chunk, help="spp per Mitsuba call of the reference")
    p.add_argument("--ref-dir", default=str(ROOT / "benchmarks/results/refs"))
    p.add_argument("--out", default=str(ROOT / "benchmarks/results" / out), help="writes OUT.json and OUT.md")
    p.add_argument("--table", metavar="JSON", help="only remake the Markdown table of a result JSON")


def write_results(out: Path, res: dict, table=None) -> None:
    """``res`` to ``out``.json (after every case, so an interrupted run keeps what it measured);
    with ``table``, also its Markdown table to ``out``.md and stdout."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    if table is not None:
        out.with_suffix(".md").write_text(table(res))
        print(table(res))


def remake_table(path, table) -> int:
    """Writes and prints the Markdown table (``table(result)``) of the result JSON ``path``."""
    res = json.loads(Path(path).read_text())
    Path(path).with_suffix(".md").write_text(table(res))
    print(table(res))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--resolution", default="128x128")
    p.add_argument("--spp", type=int, default=256)
    comparison_arguments(p, rounds=3, ref_spp=4096, ref_chunk=256, out="scenes_cpu")
    p.add_argument("--scenes", default=",".join(BUNDLED + OWN))
    a = p.parse_args(argv)
    if a.table:
        return remake_table(a.table, table)
    if Path(_LLVM).is_file():
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", _LLVM)
    from jaxpt.cli.main import compilation_cache
    from jaxpt.parallel import distributed
    from jaxpt.tools.peer_mitsuba import pick_variant

    distributed.use_cpu_cores()  # as jaxpt render: one CPU device per core, before JAX starts
    variant, vnotes = pick_variant("llvm_ad_rgb")
    if variant != "llvm_ad_rgb":
        print(f"bench_scenes: {vnotes[0]}", file=sys.stderr)
        return 1
    import mitsuba as mi

    a.width, a.height = (int(x) for x in a.resolution.lower().split("x"))
    out = Path(a.out)
    res = {"cpu": cpu_model(), "cores": os.cpu_count(), "load_start": _load(), "width": a.width,
           "height": a.height, "spp": a.spp, "rounds": a.rounds, "ref_spp": a.ref_spp,
           "mitsuba": f"{mi.__version__} {variant}", "json": _rel(out.with_suffix(".json")),
           "command": " ".join(["python benchmarks/run.py bench_scenes",
                                 *(argv if argv is not None else sys.argv[1:])]),
           "scenes": []}
    t0 = time.perf_counter()
    with compilation_cache(off=False):
        devices = distributed.default_devices()
        for name in a.scenes.split(","):
            res["scenes"].append(bench_scene(name, a, Path(a.ref_dir), devices, variant))
            res["load_end"], res["wall_seconds"] = _load(), round(time.perf_counter() - t0, 1)
            write_results(out, res)
    write_results(out, res, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
