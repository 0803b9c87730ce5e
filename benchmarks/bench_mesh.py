"""Render cost against triangle count: the Cornell box with one icosphere of
80 ... 1.3 M triangles (subdivisions 1..6 of the 20-face icosahedron), BVH build seconds and
samples/s of the render for each, on the present device.

    PYTHONPATH=. python benchmarks/bench_mesh.py [--resolution 64] [--spp 4] [--max-subdiv 6]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from jaxpt.build import build_scene
from jaxpt.io.bvh_build import build_bvh
from jaxpt.io.obj import icosphere, write_obj
from jaxpt.integrator.passes import device_kind
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import parse_scene

SCENE = """
MATERIAL 0
RGB 0.7 0.7 0.7

MATERIAL 1
RGB 1 1 1
EMITTANCE 15

MATERIAL 2
RGB 0.8 0.5 0.3

CAMERA
RES {res} {res}
FOVY 25
ITERATIONS {spp}
FILE m.exr
frame 0
EYE 0 4.5 12
VIEW 0 0 -1
UP 0 1 0
""" + "".join(
    f"\nOBJECT {i}\ncube\nmaterial {m}\nframe 0\nTRANS {t}\nROTAT 0 0 0\nSCALE {s}\n"
    for i, (t, s, m) in enumerate([("0 0 0", "10 0.01 10", 0), ("0 10 0", "10 0.01 10", 0),
                                   ("0 5 -5", "10 10 0.01", 0), ("-5 5 0", "0.01 10 10", 0),
                                   ("5 5 0", "0.01 10 10", 0), ("0 9.5 0", "3 0.3 3", 1)])
) + "\nOBJECT 6\nmesh ico.obj\nmaterial 2\nframe 0\nTRANS 0 3 0\nROTAT 0 0 0\nSCALE 5 5 5\n"


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--max-subdiv", type=int, default=6)
    ap.add_argument("--subdivs", type=str, default=None,
                    help="comma-separated subdivision levels (overrides --max-subdiv), e.g. 1,6")
    ap.add_argument("--repeat", type=int, default=1,
                    help="render each scene this many times and report the best rate")
    a = ap.parse_args(argv)
    subs = [int(x) for x in a.subdivs.split(",")] if a.subdivs else range(1, a.max_subdiv + 1)
    print(f"device={device_kind()} resolution={a.resolution} spp={a.spp}")
    with tempfile.TemporaryDirectory() as tmp:
        for sub in subs:
            mesh = icosphere(sub, radius=0.5)
            write_obj(Path(tmp) / "ico.obj", mesh)
            t0 = time.perf_counter()
            build_bvh(mesh.triangles.astype("float32"))
            t_bvh = time.perf_counter() - t0
            sc = build_scene(parse_scene(SCENE.format(res=a.resolution, spp=a.spp), base_dir=tmp))
            best = None
            for _ in range(max(1, a.repeat)):
                s = RenderSession(sc, spp=a.spp, key=1)
                if best is not None:  # the same program: reuse the compiled pass
                    s._compiled, s.compile_seconds = best._compiled, best.compile_seconds
                c = s.compile()
                for _ in s.passes():
                    pass
                if best is None or s.render_seconds < best.render_seconds:
                    best = s
            s = best
            rate = a.resolution**2 * s.spp_done / s.render_seconds
            print(f"triangles={len(mesh.faces):8d} bvh_build_s={t_bvh:7.3f} compile_s={c:6.2f} "
                  f"samples_per_s={rate:10.4g} segments_per_s={s.segments / s.render_seconds:10.4g}",
                  flush=True)


if __name__ == "__main__":
    main()
