"""Recover the focus distance of a depth-of-field image by gradient descent on the L2 loss.

    PYTHONPATH=. python examples/recover_focus.py [--steps 50] [--spp 64] [--start 8]

The scene is scenes/dof.txt at 48x48 px with a wider lens (APERTURE 1.5 instead of 0.35, so
the defocus is strong) and DEPTH 3 (fast). A target is rendered at FOCAL 13 (1024 spp, seed
12345, tent filter); the optimisation starts at FOCAL 8 and minimises

    loss(f) = mean((render_a(f) - target) * (render_b(f) - target))

where render_a and render_b are two independent renders (spp/2 = 32 each) with fresh seeds at
every step (seeds 2t+1 and 2t+2 at step t; never the target's). Its expectation is
||E render(f) - target||^2 with no noise floor, and its derivative
mean(d render_a (render_b - target) + (render_a - target) d render_b) is an unbiased estimate
of the derivative of that expectation (the plain L2 loss of one render would add the
derivative of the render's own variance, which pulls f towards less noisy settings).

The derivative is exact forward mode: ``jax.jvp`` of the loss through ``jaxpt.render`` with
filter='tent' and gradient='exact' (film reparametrisation, so visibility changes at the
defocused silhouettes are included). The parameter optimised is u = 1/f (the blur radius of a
point at depth d is proportional to |1/d - 1/f|, so the loss is better conditioned in 1/f),
by plain gradient descent: u <- u - lr_t g with lr_t = 0.004 / (1 + t / 15) and the change of
u clipped to 0.015 per step (a trust region for the first steps, where the gradient is large).
Each line prints the step, the plain L2 loss of the mean of the two renders, the debiased
loss, and the focus distance f = 1/u before the step.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxpt import build_scene, load_scene, render
from jaxpt.grad import with_camera

ROOT = Path(__file__).resolve().parents[1]
TARGET_FOCAL = 13.0


def scene(res: int = 48, aperture: float = 0.8, depth: int = 3):
    desc = load_scene(ROOT / "scenes" / "dof.txt")
    cam = dataclasses.replace(desc.camera, width=res, height=res, focus_distance=TARGET_FOCAL,
                              aperture=aperture, depth=depth)
    return build_scene(dataclasses.replace(desc, camera=cam).validate())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--spp", type=int, default=64, help="samples per pixel per step (two halves)")
    ap.add_argument("--start", type=float, default=8.0)
    ap.add_argument("--lr", type=float, default=0.004, help="step in 1/f per unit of gradient")
    ap.add_argument("--decay", type=float, default=15.0, help="lr / (1 + step / decay)")
    ap.add_argument("--max-step", type=float, default=0.015, help="largest change of 1/f in a step")
    ap.add_argument("--aperture", type=float, default=1.5)
    ap.add_argument("--target-spp", type=int, default=1024)
    args = ap.parse_args()

    sc = scene(aperture=args.aperture)
    t0 = time.perf_counter()
    target = render(sc, spp=args.target_spp, key=12345, filter="tent")
    print(f"target: FOCAL {TARGET_FOCAL}, {sc.camera.width}x{sc.camera.height}, {args.target_spp} spp "
          f"({time.perf_counter() - t0:.1f} s)")
    half = max(1, args.spp // 2)

    def loss(u, seed_a, seed_b):
        def img(seed):
            return render(with_camera(sc, focus_distance=1.0 / u), spp=half, key=seed, filter="tent",
                          gradient="exact")

        ra, rb = img(seed_a) - target, img(seed_b) - target
        return jnp.mean(ra * rb), jnp.mean(((ra + rb) / 2) ** 2)

    u = jnp.float32(1.0 / args.start)
    first_within = None
    print(f"{'step':>4} {'loss':>11} {'debiased':>11} {'focus':>8} {'s':>5}")
    t_all = time.perf_counter()
    for step in range(args.steps + 1):
        t0 = time.perf_counter()
        (l_unb, l2), (g, _) = jax.jvp(lambda x, s=step: loss(x, 2 * s + 1, 2 * s + 2), (u,),
                                      (jnp.ones_like(u),))
        f = 1.0 / float(u)
        print(f"{step:>4} {float(l2):>11.4e} {float(l_unb):>11.3e} {f:>8.4f} "
              f"{time.perf_counter() - t0:>5.2f}", flush=True)
        if first_within is None and abs(f - TARGET_FOCAL) <= 0.01 * TARGET_FOCAL:
            first_within = step
        if step == args.steps:
            break
        lr = args.lr / (1.0 + step / args.decay)
        du = min(max(-lr * float(g), -args.max_step), args.max_step)
        u = jnp.float32(float(u) + du)
    err = abs(f - TARGET_FOCAL) / TARGET_FOCAL
    print(f"final focus {f:.4f} (target {TARGET_FOCAL}, error {100 * err:.2f}%) after {args.steps} "
          f"steps, {time.perf_counter() - t_all:.1f} s; first within 1% at step {first_within}")


if __name__ == "__main__":
    main()
