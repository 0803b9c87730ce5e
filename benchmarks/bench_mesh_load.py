"""Loading and building a large mesh: ``load_obj`` against the line-by-line OBJ parser, and
``build_scene`` of the bundled mesh scene with its .obj swapped for an icosphere.

    PYTHONPATH=. python benchmarks/bench_mesh_load.py [--subdivs 5,8] [--rounds 2] [--threads N]
        [--out benchmarks/results/mesh_load_cpu.json]

Per size (``20 * 4**s`` triangles, written by ``write_obj`` with vertex normals, as
``benchmarks/bench_mesh_series.py`` writes them): seconds of ``load_obj`` (the vectorised parser
and the rest of the load) and of the line-by-line parser on the same bytes, alternating in one
process, ``--rounds`` of each, best taken; then ``build_scene`` of the scene (three instances of
the mesh, the mesh cache cleared before each round) and, inside it, the intersector's build of
the three instances (``build.mesh_accelerator``: Embree on a CPU where it loads). The machine's
load average is recorded with each size: timings on a shared machine are only comparable within
one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def bench_size(subdiv: int, rounds: int, tmp: Path) -> dict:
    import jax

    from jaxpt import build
    from jaxpt.io import obj
    from jaxpt.io.scene_file import load_scene

    mesh = obj.icosphere(subdiv, 0.5)
    path = tmp / f"ico{subdiv}.obj"
    obj.write_obj(path, mesh)
    scene_file = tmp / f"mesh{subdiv}.txt"
    scene_file.write_text((ROOT / "scenes" / "mesh.txt").read_text().replace("icosphere.obj", path.name))
    desc = load_scene(scene_file)
    data = path.read_bytes()
    rec = {"triangles": len(mesh.faces), "obj_bytes": len(data), "load_average": os.getloadavg()}
    t_load, t_lines = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        obj.load_obj(path)
        t_load.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        obj._parse_lines(obj._decode(data), str(path))
        t_lines.append(time.perf_counter() - t0)
    rec.update(load_obj_seconds=min(t_load), line_parser_seconds=min(t_lines))

    accel = []
    real = build.mesh_accelerator

    def timed(tris):
        t0 = time.perf_counter()
        out = real(tris)
        jax.block_until_ready(out[:2])
        accel.append(time.perf_counter() - t0)
        return out

    build.mesh_accelerator = timed
    t_build = []
    try:
        for _ in range(rounds):
            build._MESH_CACHE.clear()
            t0 = time.perf_counter()
            jax.block_until_ready(build.build_scene(desc))
            t_build.append(time.perf_counter() - t0)
    finally:
        build.mesh_accelerator = real
    best = t_build.index(min(t_build))
    rec.update(build_scene_seconds=t_build[best], accelerator_seconds=accel[best],
               scene_triangles=3 * len(mesh.faces), load_average_after=os.getloadavg())
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subdivs", default="5,8")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="threads of the OBJ parser (default: CPUs)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from jaxpt.io import obj_bulk

    obj_bulk.THREADS = a.threads
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for s in (int(x) for x in a.subdivs.split(",")):
            rec = bench_size(s, a.rounds, Path(d))
            rows.append(rec)
            print(json.dumps(rec), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps({"rows": rows, "threads": a.threads}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
