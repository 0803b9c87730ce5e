"""Compile size, compile time and run time of the specialised programs: a diffuse-only
scene against the same scene with glass, mirror, glossy spheres and a thin lens.

    PYTHONPATH=. python benchmarks/bench_features.py [--resolution 200] [--spp 8]
"""

from __future__ import annotations

import argparse

import numpy as np

from jaxpt.build import build_scene
from jaxpt.integrator.passes import pass_step
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import parse_scene

BOX = """
MATERIAL 0
RGB 0.7 0.7 0.7

MATERIAL 1
RGB 1 1 1
EMITTANCE 15
{mats}
CAMERA
RES {res} {res}
FOVY 30
ITERATIONS 8
FILE out.exr
DEPTH 8
{lens}frame 0
EYE 0 5 9.5
VIEW 0 0 -1
UP 0 1 0
"""
WALLS = [("0 0 2.5", "10.2 0.1 15.2"), ("0 10 2.5", "10.2 0.1 15.2"), ("-5 5 2.5", "0.1 10.2 15.2"),
         ("5 5 2.5", "0.1 10.2 15.2"), ("0 5 -5", "10.2 10.2 0.1"), ("0 5 10", "10.2 10.2 0.1"),
         ("0 9.7 0", "3 0.3 3")]


def scene_text(res, full):
    objs = ""
    for i, (t, s) in enumerate(WALLS):
        m = 1 if i == 6 else 0
        objs += f"\nOBJECT {i}\ncube\nmaterial {m}\nframe 0\nTRANS {t}\nROTAT 0 0 0\nSCALE {s}\n"
    mats = ""
    if full:
        mats = "\nMATERIAL 2\nREFR 1\nREFRIOR 1.5\n\nMATERIAL 3\nREFL 1\n\nMATERIAL 4\nREFL 1\nSPECX 50\n"
    for i in range(3):
        objs += (f"\nOBJECT {7 + i}\nsphere\nmaterial {2 + i if full else 0}\nframe 0\n"
                 f"TRANS {3 * i - 3} 2 0\nROTAT 0 0 0\nSCALE 2 2 2\n")
    lens = "FOCAL 9\nAPERTURE 0.2\n" if full else ""
    return BOX.format(mats=mats, res=res, lens=lens) + objs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=200)
    ap.add_argument("--spp", type=int, default=8)
    a = ap.parse_args()
    for full in (False, True):
        sc = build_scene(parse_scene(scene_text(a.resolution, full)))
        s = RenderSession(sc, spp=a.spp, key=1)
        text = pass_step.lower(*s._args(1), cfg=s.cfg).as_text()
        c = s.compile()
        s.step()
        t0 = s.render_seconds
        for _ in s.passes():
            pass
        rate = a.resolution**2 * (s.spp_done - s.cfg.spp_per_pass) / (s.render_seconds - t0)
        print(f"{'full' if full else 'diffuse':8s} features={','.join(sc.features.names())}")
        print(f"         lowered_chars={len(text)} lines={text.count(chr(10))} compile_s={c:.2f} "
              f"samples_per_s={rate:.4g} mean={np.asarray(s.image()).mean():.4f}")


if __name__ == "__main__":
    main()
