"""The IOR's derivative where edges are seen through the glass: jaxpt's forward-mode
derivative (``jax.grad``) against a central difference on common random numbers, for the
gradient of the fitting loss of examples/fit_materials.py (the bundled glass scene, the target
at IOR 1.5, the residual from an independent render), at IORs below and above the truth.

    PYTHONPATH=. python benchmarks/ior_derivative_probe.py [--res 32] [--spp 16] [--keys 8]
        [--out benchmarks/results/ior_derivative_probe.json]

The central difference includes the motion of the edges seen through the sphere (a boundary
term jaxpt's derivative of an IOR misses) and has a bias of order h^2. Prints and writes JSON:
per IOR, each key's two estimates and their means with standard errors. A descent on the
loss needs the sign of the gradient: negative below the truth, positive above.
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

GLASS = "material.4.ior"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--keys", type=int, default=8)
    ap.add_argument("--h", type=float, default=0.01, help="the central difference's step in IOR")
    ap.add_argument("--iors", default="1.2,1.35,1.65")
    ap.add_argument("--out")
    args = ap.parse_args(argv)

    desc = jaxpt.load_scene(bundled_scene("glass.txt"))
    desc = desc.with_camera(width=args.res, height=args.res)
    scene = jaxpt.build_scene(desc)
    target = jaxpt.render(scene, spp=1024, key=12345)

    def render(eta, key):
        return jaxpt.render(jaxpt.replace_parameters(scene, {GLASS: eta}), spp=args.spp, key=key)

    def surrogate(eta, residual, key):
        return 2.0 * jnp.mean(residual * render(eta, key))

    grad = jax.jit(jax.grad(surrogate))
    value = jax.jit(surrogate)
    rows = []
    for eta in (float(x) for x in args.iors.split(",")):
        ad, fd = [], []
        for k in range(args.keys):
            e = jnp.float32(eta)
            residual = render(e, 100 + 2 * k) - target
            key = 101 + 2 * k
            ad.append(float(grad(e, residual, key)))
            up, down = value(e + args.h, residual, key), value(e - args.h, residual, key)
            fd.append(float((up - down) / (2 * args.h)))
        row = dict(ior=eta, ad=ad, central_difference=fd)
        for name, v in (("ad", ad), ("central_difference", fd)):
            v = np.asarray(v)
            row[f"{name}_mean"] = float(v.mean())
            row[f"{name}_stderr"] = float(v.std(ddof=1) / np.sqrt(len(v)))
        rows.append(row)
        print(f"IOR {eta}: jax.grad {row['ad_mean']:+.4f} +- {row['ad_stderr']:.4f}   central difference "
              f"{row['central_difference_mean']:+.4f} +- {row['central_difference_stderr']:.4f}", flush=True)
    report = dict(scene="glass.txt", truth=1.5, res=args.res, spp=args.spp, keys=args.keys, h=args.h,
                  device=jax.devices()[0].device_kind, host=platform.node(), jax=jax.__version__, rows=rows)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
