"""Cost of a forward-mode camera derivative against a primal render of the same spp (CPU).

    PYTHONPATH=. python benchmarks/bench_focus_grad.py [--resolution 48] [--spp 64] [--repeats 3]

Renders scenes/dof.txt at a small resolution with the tent filter, after compiling each
program once: the primal (``jaxpt.render``), the exact focus derivative (``jax.jvp`` through
``jaxpt.render``, image and derivative together) and the naive one. Prints the median seconds
of each and the ratios to the primal. The numbers in docs/GRADIENTS.md come from this script.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import jax

from jaxpt import build_scene, load_scene, render
from jaxpt.grad import camera_gradient
from jaxpt.integrator.passes import device_kind

ROOT = Path(__file__).resolve().parents[1]


def dof_scene(res: int):
    desc = load_scene(ROOT / "scenes" / "dof.txt")
    cam = dataclasses.replace(desc.camera, width=res, height=res)
    return build_scene(dataclasses.replace(desc, camera=cam).validate())


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first call seconds, median of the next ``repeats`` calls)."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=48)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--key", "--seed", dest="key", type=int, default=0, help="random seed (also --seed)")
    args = ap.parse_args()
    sc = dof_scene(args.resolution)
    kw = dict(spp=args.spp, key=args.key, filter="tent")

    def primal():
        jax.block_until_ready(render(sc, **kw))

    def exact():
        camera_gradient(sc, "focus_distance", gradient="exact", **kw)

    def naive():
        camera_gradient(sc, "focus_distance", gradient="naive", **kw)

    print(f"device {device_kind()}, {args.resolution}x{args.resolution}, {args.spp} spp, "
          f"scenes/dof.txt (depth {sc.depth}), tent filter, median of {args.repeats} after compilation")
    rows = [("primal render", *timed(primal, args.repeats))]
    rows.append(("jvp exact (focus)", *timed(exact, args.repeats)))
    rows.append(("jvp naive (focus)", *timed(naive, args.repeats)))
    base = rows[0][2]
    print(f"{'':<20}{'first call s':>14}{'seconds':>10}{'ratio':>8}")
    for name, first, med in rows:
        print(f"{name:<20}{first:>14.2f}{med:>10.3f}{med / base:>8.2f}")


if __name__ == "__main__":
    main()
