"""Figure: an image, its exact and naive focus derivatives and a finite-difference derivative.

    PYTHONPATH=. python examples/focus_gradient.py [--resolution 64] [--spp 256] [--fd-spp 1024]

Renders scenes/dof.txt at 64x64 px (DEPTH 3 to keep it quick on a CPU; APERTURE 1.0 instead of
0.35 so the defocus, and the derivative, is strong; FOCAL 12 as in the file) with the tent
filter and forms d image / d focus distance three ways:

* exact: ``jax.jvp`` through ``jaxpt.render`` with gradient='exact' (film reparametrisation);
* naive: the same with gradient='naive' (each camera ray differentiated; misses visibility);
* FD: central differences (render(f + h) - render(f - h)) / 2h with h = 0.2 and common random
  numbers (the same seed on both sides), averaged over two seeds of --fd-spp spp each.

Draws the image and the three derivatives (luminance, a diverging colormap, one symmetric
range for all three) into docs/images/focus_gradient.png, and prints the relative L2 error of
4x4 block means of exact and naive against FD, with the FD's own noise level (half the
relative difference of its two seeds) for scale.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from jaxpt import build_scene, load_scene, render
from jaxpt.grad import focus_gradient, with_camera

ROOT = Path(__file__).resolve().parents[1]
BLOCK = 4


def scene(res: int, depth: int, aperture: float):
    desc = load_scene(ROOT / "scenes" / "dof.txt")
    cam = dataclasses.replace(desc.camera, width=res, height=res, depth=depth, aperture=aperture)
    return build_scene(dataclasses.replace(desc, camera=cam).validate())


def blocks(x: np.ndarray) -> np.ndarray:
    h, w = x.shape[0] // BLOCK, x.shape[1] // BLOCK
    return x[: h * BLOCK, : w * BLOCK].reshape(h, BLOCK, w, BLOCK, -1).mean(axis=(1, 3))


def rel_l2(x: np.ndarray, ref: np.ndarray) -> float:
    bx, br = blocks(x), blocks(ref)
    return float(np.linalg.norm(bx - br) / np.linalg.norm(br))


def luminance(x: np.ndarray) -> np.ndarray:
    return x @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--aperture", type=float, default=1.0)
    ap.add_argument("--depth", type=int, default=3)
    ap.add_argument("--spp", type=int, default=256, help="spp of the exact and naive derivatives")
    ap.add_argument("--fd-spp", type=int, default=1024, help="spp of each FD render (4 renders)")
    ap.add_argument("--h", type=float, default=0.2)
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "focus_gradient.png"))
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = scene(args.resolution, args.depth, args.aperture)
    f0 = float(sc.camera.focus_distance)
    t0 = time.perf_counter()
    img, exact = focus_gradient(sc, spp=args.spp, key=0, filter="tent", gradient="exact")
    t_exact = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, naive = focus_gradient(sc, spp=args.spp, key=0, filter="tent", gradient="naive")
    t_naive = time.perf_counter() - t0
    t0 = time.perf_counter()
    fds = []
    for seed in (100, 101):
        def r(f, seed=seed):
            return render(with_camera(sc, focus_distance=f), spp=args.fd_spp, key=seed, filter="tent")

        fds.append((r(f0 + args.h) - r(f0 - args.h)) / (2 * args.h))
    fd = (fds[0] + fds[1]) / 2
    t_fd = time.perf_counter() - t0

    bad = int(np.count_nonzero(~np.isfinite(naive)))
    naive = np.nan_to_num(naive, nan=0.0, posinf=0.0, neginf=0.0)  # see the note printed below
    e_exact, e_naive = rel_l2(exact, fd), rel_l2(naive, fd)
    fd_noise = float(np.linalg.norm(blocks(fds[0]) - blocks(fds[1])) / (2 * np.linalg.norm(blocks(fd))))
    print(f"scenes/dof.txt {args.resolution}x{args.resolution}, depth {args.depth}, FOCAL {f0:g}, "
          f"APERTURE {float(sc.camera.aperture):g}, tent filter")
    print(f"exact  {args.spp} spp ({t_exact:.1f} s), naive {args.spp} spp ({t_naive:.1f} s), "
          f"FD h={args.h:g} CRN 2 x {args.fd_spp} spp per side ({t_fd:.1f} s)")
    print(f"relative L2 error of {BLOCK}x{BLOCK} block means against FD: exact {e_exact:.3f}, "
          f"naive {e_naive:.3f} (FD noise level {fd_noise:.3f})")
    if bad:
        print(f"note: {bad} non-finite values in the naive derivative (NEE tangents), drawn as 0")

    lum = [luminance(d) for d in (exact, naive, fd)]
    vmax = float(np.percentile(np.abs(np.concatenate([lum[0].ravel(), lum[2].ravel()])), 99.5))
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6), constrained_layout=True)
    axes[0].imshow(np.clip(img, 0, 1) ** (1 / 2.2))
    axes[0].set_title(f"image (FOCAL {f0:g})")
    titles = (f"exact d/d focus\nrel. L2 vs FD {e_exact:.2f}",
              f"naive d/d focus\nrel. L2 vs FD {e_naive:.2f}",
              f"central difference h={args.h:g}\n(CRN, {2 * args.fd_spp} spp per side)")
    for ax, d, title in zip(axes[1:], lum, titles, strict=True):
        im = ax.imshow(d, cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        ax.set_title(title)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes[1:], shrink=0.85, label="d luminance / d focus distance")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
