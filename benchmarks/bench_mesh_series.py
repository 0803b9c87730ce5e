"""The mesh series: jaxpt against Mitsuba 3 in one process, an icosphere of 80 to 1.31 M triangles.

    PYTHONPATH=. python benchmarks/bench_mesh_series.py [--subdivs 1,2,3,4,5,6,7,8] [--displaced 7]
        [--resolution 400] [--spp 64] [--ref-spp 1024] [--rounds 2] [--budget SECONDS]
        [--out benchmarks/results/mesh_series_cpu]
    PYTHONPATH=. python benchmarks/bench_mesh_series.py --table benchmarks/results/mesh_series_cpu.json

The scene is the bundled mesh scene (``scenes/mesh.txt``: a Cornell box and three instances of
one icosphere, glossy gold, white diffuse and glass, DEPTH 8) at ``--resolution`` squared, its
``icosphere.obj`` replaced by an icosphere of ``20 * 4**s`` triangles for each ``s`` of
``--subdivs`` (written with vertex normals), so the scene holds three times that many. With
``--displaced S`` (on by default, S = 7) one more: a scanned-style mesh
(:func:`jaxpt.io.obj.displaced_icosphere`: vertices crowded toward one pole, so triangle areas
spread by a factor of thousands, and a bumpy surface); each row reports its largest over its
smallest triangle area.

jaxpt renders with its defaults for the device, as ``jaxpt render`` does (one process, one XLA
device per core on a CPU; Embree on a CPU where it loads, else the BVH traversal the device
defaults to; the row names it), through :func:`jaxpt.tools.bench.throughput`, without the
persistent compilation cache (so each size's compile is a compile). Mitsuba 3 renders the
translated scene (:mod:`jaxpt.tools.peer_mitsuba`) in the same process: ``llvm_ad_rgb`` on a CPU,
``cuda_ad_rgb`` when JAX's default backend is a GPU and that variant loads; its ``independent``
sampler (its default). Per size Mitsuba goes first (its load, two 4-spp warm-up renders, the
reference, its first round), then jaxpt (its build, compile and first round); further
``--rounds`` alternate the two, each round with a seed of its own.

Per size: samples/s of the best round and its ratio; relMSE against a Mitsuba reference of
``--ref-spp`` less that reference's own noise, and the seconds to relMSE 1e-2 *estimated* from
relMSE ~ 1/spp (``benchmarks/bench_scenes.py``: its reference cache, relMSE and estimate);
build seconds: ``build_scene`` of the whole scene (the .obj parse, the transforms and the
intersector's build over the three instances) and the intersector's build alone
(:func:`jaxpt.build.mesh_accelerator`: the Embree scene or the BVH with its device layout) over
one instance's world-space triangles; Mitsuba's ``load_dict`` (its .obj parses and its own
acceleration build); compile seconds: jaxpt's (``RenderSession.compile``, no cache), and
Mitsuba's first 4-spp render less its second, after Dr.Jit's in-memory kernel cache is flushed
(its on-disk cache, ``~/.drjit``, still serves kernels compiled before, so that figure is a warm
one and jaxpt's a cold one); peak memory. On a CPU that is the process's resident high-water
mark (``VmHWM``, restarted before each renderer's phase of each size: process-wide, so it counts
everything resident, the other renderer's scene included; the increase over the phase's
starting RSS is given too).
On a GPU, JAX's ``peak_bytes_in_use`` of jaxpt (since the process started: the sizes run in
increasing order) and none of Mitsuba's (Dr.Jit has no such counter).

``--budget SECONDS`` skips a size (reported as skipped) when the seconds spent so far plus a
forecast of it (the last size's wall seconds times the square root of the triangle ratio) pass
the budget. Writes ``--out``.json after each size and the Markdown table ``--out``.md made from
the JSON (``--table`` remakes it).
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_scenes import (_LLVM, ROOT, _load, _rel, comparison_arguments, cpu_model, reference,  # noqa: E402
                          remake_table, summarise, write_results)

SCENE = ROOT / "scenes" / "mesh.txt"
MESH_NAME = "icosphere.obj"
RADIUS = 0.5  # the bundled icosphere's


def intersector(scene) -> str:
    """Which intersector a built scene's meshes use."""
    nodes = scene.meshes.nodes
    kind = type(nodes).__name__
    if kind == "EmbreeNodes":
        return "embree"
    if kind == "PallasNodes":
        return "pallas bvh"
    return f"xla bvh, {getattr(nodes, 'width', 2)}-wide"


def make_mesh(spec: dict):
    from jaxpt.io.obj import displaced_icosphere, icosphere

    if spec["displaced"]:
        return displaced_icosphere(spec["subdiv"], RADIUS)
    return icosphere(spec["subdiv"], RADIUS)


def _phase_start(gpu: bool) -> dict:
    from jaxpt.tools.bench import host_memory, reset_host_peak

    if gpu:
        return {}
    return {"reset": reset_host_peak(), "rss_start": host_memory()["rss_bytes"]}


def _phase_peak(start: dict, gpu: bool, device: bool) -> dict:
    """Peak memory of a phase begun with :func:`_phase_start` (``device``: JAX's, on a GPU)."""
    from jaxpt.tools.bench import device_memory, host_memory

    if gpu:
        d = device_memory() if device else None
        return {"kind": "jax peak_bytes_in_use", "peak_bytes": d and d["peak_bytes_in_use"]}
    peak = host_memory()["peak_rss_bytes"]
    return {"kind": "process VmHWM" if start["reset"] else "process ru_maxrss", "peak_bytes": peak,
            "increase_bytes": peak - start["rss_start"]}


def bench_size(spec: dict, a, tmp: Path, devices, variant: str, gpu: bool) -> dict:
    import drjit as dr
    import jax

    from jaxpt.build import build_scene, mesh_accelerator, object_to_world
    from jaxpt.io.obj import triangle_areas, write_obj
    from jaxpt.io.scene_file import load_scene
    from jaxpt.tools.bench import throughput
    from jaxpt.tools.peer_mitsuba import load_peer_scene, render_mitsuba

    t_size = time.perf_counter()
    w = h = a.resolution
    t0 = time.perf_counter()
    mesh = make_mesh(spec)
    gen_s = time.perf_counter() - t0
    obj = tmp / f"{spec['label']}.obj"
    write_obj(obj, mesh)
    text = SCENE.read_text().replace(MESH_NAME, obj.name)
    scene_file = tmp / f"{spec['label']}.txt"
    scene_file.write_text(text)
    desc = load_scene(scene_file).with_camera(width=w, height=h)
    n_inst = sum(o.kind == "mesh" for o in desc.objects)
    area = triangle_areas(mesh)
    rec = {"label": spec["label"], "displaced": spec["displaced"], "subdiv": spec["subdiv"],
           "triangles": len(mesh.faces), "instances": n_inst, "scene_triangles": n_inst * len(mesh.faces),
           "area_ratio": float(area.max() / area.min()), "generate_seconds": round(gen_s, 3)}
    print(f"# {spec['label']}: {rec['triangles']} triangles x {n_inst}, area max/min "
          f"{rec['area_ratio']:.3g}", file=sys.stderr, flush=True)

    # Mitsuba: its load (the .obj parses and its own acceleration build), the compile of its
    # kernels (the first of two 4-spp renders less the second), the reference, the first round
    mem0 = _phase_start(gpu)
    t0 = time.perf_counter()
    mi_scene, notes = load_peer_scene(desc, variant, "independent")
    mi_rec = {"renderer": f"mitsuba {variant}", "sampler": "independent", "spp": a.spp,
              "seconds_rounds": [], "load_seconds": time.perf_counter() - t0}
    dr.flush_kernel_cache()
    _, warm = render_mitsuba(mi_scene, [4, 4], seed0=77_000)
    mi_rec["compile_seconds"] = max(0.0, warm[0] - warm[1])
    key = text.encode() + hashlib.sha1(obj.read_bytes()).digest()
    t0 = time.perf_counter()
    ref = reference(f"mesh_series_{spec['label']}", desc, spp=a.ref_spp, chunk=a.ref_chunk,
                    ref_dir=Path(a.ref_dir), variant=variant, text=key, mi_scene=mi_scene)
    print(f"  reference {a.ref_spp} spp ({'cached' if ref['cached'] else 'rendered'}, "
          f"{time.perf_counter() - t0:.1f} s), its relMSE {ref['relmse_self']:.3g}",
          file=sys.stderr, flush=True)
    imgs = {"jaxpt": [], "mitsuba": []}

    def mitsuba_round(rnd):
        (img,), (dt,) = render_mitsuba(mi_scene, [a.spp], seed0=rnd + 1)
        mi_rec["seconds_rounds"].append(dt)
        imgs["mitsuba"].append(img)

    mitsuba_round(0)
    mi_rec["memory"] = _phase_peak(mem0, gpu, device=False)

    # jaxpt: the scene's build, one instance's intersector build, the compile and the first round
    mem0 = _phase_start(gpu)
    t0 = time.perf_counter()
    scene = build_scene(desc)
    jax.block_until_ready(scene)
    rec["scene_build_seconds"] = time.perf_counter() - t0
    rec["intersector"] = intersector(scene)
    o = next(o for o in desc.objects if o.kind == "mesh")
    m = object_to_world(o.frame(0))
    one = mesh.triangles @ m[:, :3].T + m[:, 3]
    t0 = time.perf_counter()
    jax.block_until_ready(mesh_accelerator(one)[:2])
    rec["accel_build_seconds"] = time.perf_counter() - t0
    del one
    j = {"renderer": "jaxpt", "sampler": "sobol (default)", "spp": a.spp, "seconds_rounds": []}

    def jaxpt_round(rnd):
        r = throughput(scene, spp=a.spp, nee=True, variant="regen", devices=devices, key=rnd + 1,
                       keep_image=True)
        j["seconds_rounds"].append(w * h * r["spp"] / r["samples_per_second"])
        j.setdefault("compile_seconds_rounds", []).append(r["compile_seconds"])
        j.update(segments_per_sample=r["segments_per_sample"], devices=r["devices"],
                 spp_per_pass=r["spp_per_pass"], pool_size=r["pool_size"])
        imgs["jaxpt"].append(r["image"])

    jaxpt_round(0)
    j["compile_seconds"] = j["compile_seconds_rounds"][0]
    j["memory"] = _phase_peak(mem0, gpu, device=True)
    for rnd in range(1, a.rounds):
        jaxpt_round(rnd)
        mitsuba_round(rnd)
    print("  " + "  ".join(f"{r['renderer']} {min(r['seconds_rounds']):.2f} s" for r in (j, mi_rec)),
          file=sys.stderr, flush=True)
    summarise(j, imgs["jaxpt"], ref, w * h)
    summarise(mi_rec, imgs["mitsuba"], ref, w * h)
    rec.update(reference={k: v for k, v in ref.items() if k != "image"} | {"spp": a.ref_spp},
               mitsuba_notes=notes, runs=[j, mi_rec],
               samples_per_second_ratio=j["samples_per_second"] / mi_rec["samples_per_second"],
               efficiency_ratio=j["efficiency"] / mi_rec["efficiency"],
               wall_seconds=round(time.perf_counter() - t_size, 1))
    print(f"  samples/s jaxpt/mitsuba {rec['samples_per_second_ratio']:.3f}, efficiency "
          f"{rec['efficiency_ratio']:.3f}; build {rec['scene_build_seconds']:.2f} s (intersector "
          f"{rec['accel_build_seconds']:.2f} s), compile {j['compile_seconds']:.1f} s",
          file=sys.stderr, flush=True)
    return rec


def targets(res: dict) -> dict:
    """The series' figures against the targets set for them."""
    rows = [r for r in res["sizes"] if "runs" in r]
    uni = sorted((r for r in rows if not r["displaced"]), key=lambda r: r["triangles"])
    out = {}
    if rows:
        ratios = [r["samples_per_second_ratio"] for r in rows]
        need = 0.7 if not res["gpu"] else 1.0
        out["samples_per_second_ratio_min"] = {"value": min(ratios), "target": f">= {need}",
                                               "met": min(ratios) >= need}
    if len(uni) >= 2 and uni[0]["triangles"] == 80 and uni[-1]["triangles"] == 20 * 4**8:
        for k, name in ((0, "jaxpt"), (1, "mitsuba")):
            g = uni[0]["runs"][k]["samples_per_second"] / uni[-1]["runs"][k]["samples_per_second"]
            out[f"cost_growth_{name}"] = {"value": g, "target": "< 2.5" if k == 0 else "-",
                                          "met": g < 2.5 if k == 0 else None}
    big = [r for r in uni if r["triangles"] == 20 * 4**8]
    if big:
        b = big[0]["accel_build_seconds"]
        out["accel_build_1.31M_seconds"] = {"value": b, "target": "< 3", "met": b < 3}
    if res["gpu"] and rows:
        c = max(r["runs"][0]["compile_seconds"] for r in rows)
        out["compile_seconds_max"] = {"value": c, "target": "< 8", "met": c < 8}
    return out


def _mb(v):
    return "-" if v is None else f"{v / 2**20:.0f}"


def table(res: dict) -> str:
    """The Markdown table of a result JSON."""
    mem = ("jaxpt's JAX peak_bytes_in_use (process-wide, since the start; Mitsuba's is not counted)"
           if res["gpu"] else "the process's resident high-water mark (VmHWM) over each renderer's "
           "phase, process-wide (in brackets: its increase over the phase's starting RSS)")
    lines = [f"Generated by `benchmarks/bench_mesh_series.py` from `{res.get('json', 'the JSON')}`. "
             f"{res['device']}; load average {res['load_start']} at the start, {res['load_end']} at "
             f"the end (1, 5, 15 min). `scenes/mesh.txt` (three instances of the mesh) at "
             f"{res['resolution']}x{res['resolution']}, {res['spp']} spp, rounds: {res['rounds']}; "
             f"Mitsuba {res['mitsuba']} (independent sampler); reference Mitsuba {res['ref_spp']} spp. "
             f"Seconds to relMSE 1e-2 estimated from relMSE ~ 1/spp. Build: `build_scene` of the "
             f"scene / the intersector alone over one instance / Mitsuba's `load_dict`. Memory (MiB): "
             f"{mem}.", "",
             "| triangles (x3) | area max/min | jaxpt intersector | jaxpt samples/s | Mitsuba samples/s | "
             "**ratio** | relMSE x spp: jaxpt / Mitsuba | s to 1e-2: jaxpt / Mitsuba | efficiency ratio | "
             "build s: scene / intersector / Mitsuba | compile s: jaxpt / Mitsuba | peak MiB: jaxpt / "
             "Mitsuba |", "|" + " --- |" * 12]
    for r in res["sizes"]:
        name = f"{r['triangles']:,}".replace(",", " ") + (" displaced" if r["displaced"] else "")
        if "runs" not in r:
            lines.append(f"| {name} | | skipped: {r['skipped']} |" + " |" * 9)
            continue
        j, m = r["runs"]
        jm, mm = j["memory"], m["memory"]
        jmem = _mb(jm["peak_bytes"]) + (f" (+{_mb(jm['increase_bytes'])})" if "increase_bytes" in jm else "")
        mmem = _mb(mm["peak_bytes"]) + (f" (+{_mb(mm['increase_bytes'])})" if "increase_bytes" in mm else "")
        lines.append(
            f"| {name} | {r['area_ratio']:.3g} | {r['intersector']} | "
            f"{j['samples_per_second'] / 1e6:.3g} M | "
            f"{m['samples_per_second'] / 1e6:.3g} M | **{r['samples_per_second_ratio']:.2f}** | "
            f"{j['relmse_spp']:.3g} / {m['relmse_spp']:.3g} | {j['seconds_to_target_est']:.3g} / "
            f"{m['seconds_to_target_est']:.3g} | {r['efficiency_ratio']:.2f} | "
            f"{r['scene_build_seconds']:.2f} / {r['accel_build_seconds']:.2f} / {m['load_seconds']:.2f} | "
            f"{j['compile_seconds']:.1f} / {m['compile_seconds']:.1f} | {jmem} / {mmem} |")
    t = res.get("targets") or targets(res)
    if t:
        lines += ["", "| target | value | wanted | met |", "| --- | --- | --- | --- |"]
        for k, v in t.items():
            met = "-" if v["met"] is None else ("yes" if v["met"] else "**no**")
            lines.append(f"| {k} | {v['value']:.3g} | {v['target']} | {met} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--subdivs", default="1,2,3,4,5,6,7,8",
                   help="icosphere subdivisions (20 * 4**s triangles)")
    p.add_argument("--displaced", default="7", help="subdivision of the displaced mesh, or off")
    p.add_argument("--resolution", type=int, default=400, help="film width and height")
    p.add_argument("--spp", type=int, default=64)
    comparison_arguments(p, rounds=2, ref_spp=1024, ref_chunk=64, out="mesh_series_cpu")
    p.add_argument("--budget", type=float, default=None, metavar="SECONDS",
                   help="skip the sizes that would not fit in this many seconds")
    p.add_argument("--mi-variant", default=None, help="Mitsuba variant (default: by JAX's backend)")
    a = p.parse_args(argv)
    if a.table:
        return remake_table(a.table, table)
    if Path(_LLVM).is_file():
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", _LLVM)
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # Mitsuba shares the GPU
    import jax

    from jaxpt.integrator.passes import device_kind
    from jaxpt.parallel import distributed
    from jaxpt.tools.peer_mitsuba import default_variant, pick_variant

    distributed.use_cpu_cores()  # as jaxpt render: one CPU device per core, before JAX starts
    dev = device_kind()
    gpu = dev != "cpu"
    want = a.mi_variant or default_variant(dev)
    variant, vnotes = pick_variant(want)
    if variant != want:
        print(f"bench_mesh_series: {vnotes[0]}", file=sys.stderr)
        return 1
    import mitsuba as mi

    specs = [{"label": f"ico{s}", "subdiv": s, "displaced": False} for s in map(int, a.subdivs.split(","))]
    if a.displaced != "off":
        specs.append({"label": f"displaced{a.displaced}", "subdiv": int(a.displaced), "displaced": True})
    specs.sort(key=lambda s: (s["subdiv"], s["displaced"]))
    out = Path(a.out)
    res = {"device": f"{dev} ({jax.device_count()} devices)" if gpu else
           f"{cpu_model()}, {os.cpu_count()} cores, {jax.device_count()} XLA devices",
           "gpu": gpu, "load_start": _load(), "resolution": a.resolution, "spp": a.spp,
           "rounds": a.rounds, "ref_spp": a.ref_spp, "mitsuba": f"{mi.__version__} {variant}",
           "json": _rel(out.with_suffix(".json")), "budget_seconds": a.budget,
           "command": " ".join(["python benchmarks/run.py bench_mesh_series",
                                *(argv if argv is not None else sys.argv[1:])]),
           "sizes": []}
    t_start = time.perf_counter()
    last = None  # (wall seconds, triangles) of the last size run
    devices = distributed.default_devices()
    with tempfile.TemporaryDirectory(prefix="jaxpt_mesh_series_") as tmp:
        for spec in specs:
            tris = 20 * 4 ** spec["subdiv"]
            spent = time.perf_counter() - t_start
            forecast = 0.0 if last is None else last[0] * math.sqrt(max(1.0, tris / last[1]))
            if a.budget is not None and spent + forecast > a.budget:
                why = f"budget ({spent:.0f} s spent + {forecast:.0f} s forecast > {a.budget:.0f} s)"
                print(f"# {spec['label']}: skipped, {why}", file=sys.stderr, flush=True)
                res["sizes"].append({"label": spec["label"], "displaced": spec["displaced"],
                                     "subdiv": spec["subdiv"], "triangles": tris, "skipped": why})
                continue
            rec = bench_size(spec, a, Path(tmp), devices, variant, gpu)
            res["sizes"].append(rec)
            last = (rec["wall_seconds"], tris)
            res["load_end"], res["wall_seconds"] = _load(), round(time.perf_counter() - t_start, 1)
            res["targets"] = targets(res)
            write_results(out, res)
    res["load_end"], res["wall_seconds"] = _load(), round(time.perf_counter() - t_start, 1)
    res["targets"] = targets(res)
    write_results(out, res, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
