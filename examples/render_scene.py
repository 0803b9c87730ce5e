"""Render a scene from Python: load, build, render pass by pass with an error estimate, write.

    python examples/render_scene.py [SCENE] [--spp 256] [--target-relmse 0.01] [--output OUT.exr]
                                    [--resolution WxH] [--key 0]

SCENE is a scene file or a bundled scene's name (default: cornell.txt). The render runs as a
``jaxpt.RenderSession`` with ``noise=True``: at 1, 2, 4, 8, ... spp it prints the seconds so
far and the relative MSE the passes themselves estimate (no reference image needed); it stops
at ``--spp`` samples or as soon as that estimate reaches ``--target-relmse``, whichever comes
first. The image goes to ``--output`` (default: the
scene's FILE; .exr linear, .png sRGB). On a multi-core CPU it gives JAX one device per core
first and renders on all of them, as the command line does.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default="cornell.txt")
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--target-relmse", type=float, default=0.01)
    ap.add_argument("--output", help="image to write (default: the scene's FILE)")
    ap.add_argument("--resolution", help="WxH instead of the scene's RES")
    ap.add_argument("--key", type=int, default=0, help="random seed")
    args = ap.parse_args(argv)

    from jaxpt.parallel.distributed import use_cpu_cores

    use_cpu_cores()  # before anything starts JAX: one device per core on a CPU
    import jaxpt

    path = Path(args.scene)
    desc = jaxpt.load_scene(path if path.exists() else jaxpt.bundled_scene(args.scene))
    if args.resolution:
        w, h = (int(x) for x in args.resolution.lower().split("x"))
        desc = dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=w, height=h))
    scene = jaxpt.build_scene(desc)

    session = jaxpt.RenderSession(scene, spp=args.spp, key=args.key, noise=True, devices="all")
    print(f"{path.name}: {desc.camera.width}x{desc.camera.height}, DEPTH {desc.camera.depth}, "
          f"compiled in {session.compile():.1f} s")
    estimate = None
    for info in session.passes():
        estimate = session.noise.relmse()
        reached = estimate is not None and estimate <= args.target_relmse
        if reached or session.done or info.spp_done & (info.spp_done - 1) == 0:  # 1, 2, 4, 8, ... spp
            shown = "-" if estimate is None else f"{estimate:.4f}"
            print(f"  {info.spp_done:6d} spp  {session.render_seconds:7.2f} s  estimated relMSE {shown}")
        if reached:
            break
    out = jaxpt.write_image(args.output or desc.camera.output, session.image())
    print(f"wrote {out} ({session.spp_done} spp in {session.render_seconds:.2f} s)")
    return session, estimate, out


if __name__ == "__main__":
    main()
