"""Inverse rendering: recover three scene parameters from a target image with Adam and jax.grad.

The bundled glass scene (a glass sphere and a blue block in a Cornell box) is rendered with its
own values as the target. From wrong starting values of the red wall's colour, the light's
EMITTANCE and the glass sphere's REFRIOR, Adam (optax) fits them by gradient descent on the
mean squared error against the target, each step with fresh keys: the residual comes from
one render and the derivative from another, so the gradient is an unbiased estimate of the
gradient of |E[image] - target|^2.

All three derivatives come from one ``jax.grad``: the colour's and the emittance's by path
replay, the IOR's by jaxpt's exact IOR derivative, a central difference on common random
numbers (two more renders with the same key at IOR +- ``IOR_STEP``, of the module
``jaxpt.render``), which includes the motion of the edges seen through the glass. In this scene
those edges are most of what the IOR changes: the per-ray derivative (``gradient="naive"``)
misses them and points the wrong way at some IORs (docs/GRADIENTS.md;
benchmarks/ior_derivative_probe.py compares them).

    pip install -e '.[fit,plot]'
    python examples/fit_materials.py                     # 160 steps at 32x32, 16 spp a render
    python examples/fit_materials.py --plot fit.png      # and a plot of the loss and parameters

Prints the loss and each parameter's error per step.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxpt
from jaxpt.bundled import bundled_scene

WALL, LIGHT, GLASS = "material.1.rgb", "material.3.emittance", "material.4.ior"
START = {WALL: jnp.array([0.4, 0.4, 0.4]), LIGHT: jnp.array(8.0), GLASS: jnp.array(1.2)}


def to_values(theta):
    """Scene values from the optimiser's unconstrained variables: colour and IOR - 1 through a
    sigmoid and a softplus keep them in range; the emittance is fitted in log space."""
    return {WALL: jax.nn.sigmoid(theta["wall"]), LIGHT: jnp.exp(theta["log_light"]),
            GLASS: 1.0 + jax.nn.softplus(theta["ior_m1"])}


def from_values(values):
    inv_softplus = lambda y: jnp.log(jnp.expm1(y))
    return {"wall": jnp.log(values[WALL] / (1 - values[WALL])), "log_light": jnp.log(values[LIGHT]),
            "ior_m1": inv_softplus(values[GLASS] - 1.0)}


def main(argv=None):
    import optax

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=160)
    ap.add_argument("--resolution", "--res", dest="res", type=int, default=32,
                    help="image width and height (default 32; --res is the former name)")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel per step (default 16)")
    ap.add_argument("--target-spp", type=int, default=1024)
    ap.add_argument("--lr", type=float, default=0.06,
                    help="Adam's first learning rate, decayed to 1/20 of it by a cosine (default 0.06)")
    ap.add_argument("--plot", help="write a plot of the loss and the parameters (needs matplotlib)")
    args = ap.parse_args(argv)

    desc = jaxpt.load_scene(bundled_scene("glass.txt"))
    desc = desc.with_camera(width=args.res, height=args.res)
    scene = jaxpt.build_scene(desc)
    truth = {k: v for k, v in jaxpt.parameters(scene).items() if k in START}
    t0 = time.perf_counter()
    target = jaxpt.render(scene, spp=args.target_spp, key=12345)
    print(f"target: {args.res}x{args.res}, {args.target_spp} spp, {time.perf_counter() - t0:.1f} s")

    def render(theta, key):
        return jaxpt.render(jaxpt.replace_parameters(scene, to_values(theta)), spp=args.spp, key=key)

    def surrogate(theta, residual, key):
        """2 <residual, image>: its gradient, with the residual from an independent render,
        is an unbiased estimate of the gradient of |E[image] - target|^2 (the residual and the
        derivative from one render would be correlated, which biases the gradient)."""
        return 2.0 * jnp.mean(residual * render(theta, key))

    grad_fn = jax.jit(jax.grad(surrogate))

    def value_and_grad(theta, step):
        residual = render(theta, 2 * step) - target
        return jnp.mean(residual ** 2), grad_fn(theta, residual, 2 * step + 1)

    # The gradients are noisy: a decaying step lets the fit settle instead of wandering. Their
    # scale falls by orders of magnitude as the fit closes in, so Adam's second moment
    # forgets within about ten steps (b2 0.9): with the default 0.999 the early, large
    # gradients keep the later steps small, and the wall's green and blue stall near 0.11.
    opt = optax.adam(optax.cosine_decay_schedule(args.lr, args.steps, alpha=0.05), b2=0.9)
    theta = from_values(START)
    state = opt.init(theta)
    history = []
    t0 = time.perf_counter()
    for step in range(args.steps):
        value, g = value_and_grad(theta, step)
        updates, state = opt.update(g, state)
        theta = optax.apply_updates(theta, updates)
        vals = to_values(theta)
        err = {k: float(jnp.max(jnp.abs(vals[k] - truth[k]))) for k in START}
        history.append((float(value), {k: np.asarray(v) for k, v in vals.items()}))
        print(f"step {step:3d}  loss {float(value):.3e}  |wall err| {err[WALL]:.3f}  "
              f"|emittance err| {err[LIGHT]:.3f}  |ior err| {err[GLASS]:.3f}  "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
    vals = to_values(theta)
    print("fitted:", {k: np.round(np.asarray(v), 3).tolist() for k, v in vals.items()})
    print("truth: ", {k: np.round(np.asarray(v), 3).tolist() for k, v in truth.items()})
    print(f"{args.steps} steps in {time.perf_counter() - t0:.1f} s")
    if args.plot:
        plot(history, truth, args.plot)


def plot(history, truth, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(14, 3))
    ax[0].semilogy([h[0] for h in history])
    ax[0].set_title("loss (MSE)")
    labels = ((WALL, "red wall RGB"), (LIGHT, "light EMITTANCE"), (GLASS, "glass REFRIOR"))
    for i, (k, label) in enumerate(labels):
        v = np.array([h[1][k] for h in history])
        ax[i + 1].plot(v)
        for t in np.atleast_1d(np.asarray(truth[k])):
            ax[i + 1].axhline(t, color="k", ls=":", lw=1)
        ax[i + 1].set_title(label)
    for a in ax:
        a.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
