"""The cost of derivatives relative to the primal render: forward mode (jax.jvp) and reverse
mode (jax.grad) with respect to 1, 5 and 16 scalar parameters, on the bundled glass scene,
of the mean squared error of the image against a target image.

    python benchmarks/bench_grad.py [--resolution 64] [--spp 64] [--out benchmarks/results/grad_cpu.json]

Writes JSON (seconds after compilation, best of --repeat runs; compile seconds of the first
call; the ratio of each to the primal) and prints a Markdown table. The device is whatever JAX
runs on (name in the JSON).

The camera's focus derivative (exact and naive ``jax.jvp`` on scenes/dof.txt, the "Cost" table
of docs/GRADIENTS.md) has its own script, benchmarks/bench_focus_grad.py.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp

import jaxpt
from jaxpt.bundled import bundled_scene

# (label, parameter names, forward mode timed too, reverse mode timed without jax.jit too).
# Colours and emission are path replay's in reverse mode; the IOR bends rays, and its exact
# derivative takes two more renders (a central difference) in both modes.
SETS = (
    ("1 scalar", ("material.3.emittance",), True, True),
    ("4 scalars", ("material.1.rgb", "material.3.emittance"), True, True),
    ("5 scalars with an IOR", ("material.1.rgb", "material.3.emittance", "material.4.ior"),
     True, True),
    ("16 scalars", ("material.0.rgb", "material.1.rgb", "material.2.rgb", "material.5.rgb",
                    "material.3.emittance", "material.0.refl", "material.1.refl", "material.2.refl"),
     False, False),
)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", "--res", dest="res", type=int, default=64,
                    help="image width and height (default 64; also written --res)")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", help="JSON file to write")
    args = ap.parse_args(argv)

    desc = jaxpt.load_scene(bundled_scene("glass.txt"))
    desc = desc.with_camera(width=args.res, height=args.res)
    scene = jaxpt.build_scene(desc)
    p0 = jaxpt.parameters(scene)

    def render_with(values, key):
        return jaxpt.render(jaxpt.replace_parameters(scene, values), spp=args.spp, key=key)

    def values_of(names):
        return {n: p0[n] for n in names}

    # The loss a fit differentiates: the mean squared error against a target image (it needs
    # the image itself, unlike a linear loss, whose derivative needs no primal image).
    target = jaxpt.render(scene, spp=args.spp, key=12345)

    def loss(values, key):
        return jnp.mean((render_with(values, key) - target) ** 2)

    cases = {
        "primal": lambda key: jaxpt.render(scene, spp=args.spp, key=key),
        "primal, jax.jit": jax.jit(lambda key: render_with({}, key)),
    }
    for label, names, forward, plain in SETS:
        v = values_of(names)
        t = jax.tree_util.tree_map(jnp.ones_like, v)
        if forward:
            cases[f"forward (jax.jvp), {label}"] = jax.jit(
                lambda key, v=v, t=t: jax.jvp(lambda x: loss(x, key), (v,), (t,)))
        cases[f"reverse (jax.grad), {label}"] = jax.jit(lambda key, v=v: jax.grad(loss)(v, key))
        if plain:
            # Not jitted: each pass and each replay pass runs as its own program, as in a plain render.
            cases[f"reverse (jax.grad, not jitted), {label}"] = lambda key, v=v: jax.grad(loss)(v, key)

    rows = {}
    for name, fn in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(0))
        first = time.perf_counter() - t0
        best = float("inf")
        for r in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(r + 1))
            best = min(best, time.perf_counter() - t0)
        rows[name] = {"seconds": best, "first_call_seconds": first}
        print(f"{name}: {best:.3f} s (first call {first:.1f} s)", flush=True)
    base = rows["primal"]["seconds"]
    for r in rows.values():
        r["ratio_to_primal"] = r["seconds"] / base
    dev = jax.devices()[0]
    result = {"benchmark": "grad", "scene": "glass.txt", "resolution": args.res, "spp": args.spp,
              "device": getattr(dev, "device_kind", dev.platform), "platform": dev.platform,
              "host": platform.node(), "jax": jax.__version__, "rows": rows}
    print(f"\n| {args.res}x{args.res}, {args.spp} spp, {result['device']} "
          "| seconds | x primal | first call s |")
    print("| --- | --- | --- | --- |")
    for name, r in rows.items():
        print(f"| {name} | {r['seconds']:.3f} | {r['ratio_to_primal']:.2f} | {r['first_call_seconds']:.1f} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
