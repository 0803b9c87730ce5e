"""The IOR's derivative where edges are seen through the glass: ``jax.grad`` with jaxpt's
exact derivative (``gradient="exact"``, the default: a central difference of step
``IOR_STEP`` of ``jaxpt.render`` on the same key) and with the per-ray derivative
(``gradient="naive"``: forward mode through the refracted rays), against an independent
central difference on common random numbers of another step (``--h``), for the gradient of the
fitting loss of examples/fit_materials.py (the bundled glass scene, the target at IOR 1.5, the
residual from an independent render), at IORs below and above the truth.

    PYTHONPATH=. python benchmarks/ior_derivative_probe.py [--resolution 32] [--spp 16] [--keys 8]
        [--out benchmarks/results/ior_derivative_probe.json]

A central difference includes the motion of the edges seen through the sphere (a boundary term
the per-ray derivative misses) and has a bias of order h^2. Prints and writes JSON: per IOR,
each key's three estimates and their means with standard errors. A descent on the loss needs
the sign of the gradient: negative below the truth, positive above.
"""

from __future__ import annotations

import argparse
import json
import platform

import jax
import jax.numpy as jnp
import numpy as np

import jaxpt
from jaxpt.bundled import bundled_scene
from jaxpt.render import IOR_STEP

GLASS = "material.4.ior"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", "--res", dest="res", type=int, default=32,
                    help="image width and height (default 32; also written --res)")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--keys", type=int, default=8)
    ap.add_argument("--h", type=float, default=0.1, help="the independent central difference's step in IOR")
    ap.add_argument("--iors", default="1.2,1.35,1.65")
    ap.add_argument("--out")
    args = ap.parse_args(argv)

    desc = jaxpt.load_scene(bundled_scene("glass.txt"))
    desc = desc.with_camera(width=args.res, height=args.res)
    scene = jaxpt.build_scene(desc)
    target = jaxpt.render(scene, spp=1024, key=12345)

    def render(eta, key, gradient="exact"):
        return jaxpt.render(jaxpt.replace_parameters(scene, {GLASS: eta}), spp=args.spp, key=key,
                            gradient=gradient)

    def surrogate(eta, residual, key, gradient="exact"):
        return 2.0 * jnp.mean(residual * render(eta, key, gradient))

    grad = jax.jit(jax.grad(surrogate), static_argnums=3)
    value = jax.jit(surrogate)
    rows = []
    names = ("exact", "naive", "central_difference")
    for eta in (float(x) for x in args.iors.split(",")):
        est = {n: [] for n in names}
        for k in range(args.keys):
            e = jnp.float32(eta)
            residual = render(e, 100 + 2 * k) - target
            key = 101 + 2 * k
            for n in ("exact", "naive"):
                est[n].append(float(grad(e, residual, key, n)))
            up, down = value(e + args.h, residual, key), value(e - args.h, residual, key)
            est["central_difference"].append(float((up - down) / (2 * args.h)))
        row = dict(ior=eta, **est)
        for name in names:
            v = np.asarray(est[name])
            row[f"{name}_mean"] = float(v.mean())
            row[f"{name}_stderr"] = float(v.std(ddof=1) / np.sqrt(len(v)))
        rows.append(row)
        print(f"IOR {eta}: " + "   ".join(
            f"{n} {row[n + '_mean']:+.4f} +- {row[n + '_stderr']:.4f}" for n in names), flush=True)
    report = dict(scene="glass.txt", truth=1.5, res=args.res, spp=args.spp, keys=args.keys, h=args.h,
                  exact_step=IOR_STEP,
                  device=jax.devices()[0].device_kind, host=platform.node(), jax=jax.__version__, rows=rows)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
