"""The cost of RenderSession(noise=True) (the reference-free error estimate of
``jaxpt render --target-relmse``) on whatever device JAX finds: the seed scene rendered with
and without it, alternating, wall seconds of the passes (compile excluded).

    python benchmarks/bench_noise.py [--resolution 800] [--spp 256] [--rounds 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from jaxpt.build import build_scene
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import load_scene

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--resolution", type=int, default=800)
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    desc = load_scene(ROOT / "scenes" / "cornell.txt").with_camera(width=a.resolution, height=a.resolution)
    sc = build_scene(desc)
    for r in range(a.rounds):
        for noise in (False, True):
            s = RenderSession(sc, spp=a.spp, key=1, noise=noise)
            s.compile()
            t = time.perf_counter()
            for _ in s.passes():
                pass
            wall = time.perf_counter() - t
            est = f"  estimated relMSE {s.noise.relmse()}" if noise else ""
            print(f"round {r} noise={noise!s:5}  passes {s._pass_index} of {s.cfg.spp_per_pass} spp  "
                  f"wall {wall:.3f} s  in the pass programs {s.render_seconds:.3f} s{est}", flush=True)


if __name__ == "__main__":
    main()
