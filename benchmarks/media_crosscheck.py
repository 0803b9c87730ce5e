"""Do jaxpt and Mitsuba 3 render the same image of a scene? A statistical cross-check, made for the
media translation (docs/CONVERGENCE.md, "Media against Mitsuba").

    pip install mitsuba          # optional, for this check only (not a jaxpt dependency)
    PYTHONPATH=. python benchmarks/media_crosscheck.py scenes/medium.txt [more scenes] \\
        [--resolution 64x64] [--spp 1024] [--depth D] [--runs 4] [--without K] [--integrator path]

Each renderer renders ``--runs`` independent images of ``spp / runs`` samples (jaxpt with its
independent sampler, ``rng="hash"``, so the runs' errors are independent; Mitsuba with a seed per
run). Over ``8 x 8`` blocks of the image, the block means of the two averages are compared with
the spread of the runs: ``z = (mitsuba - jaxpt) / sqrt(var_m / runs + var_j / runs)`` per block and
channel. Two renderers of the same image give an rms z near ``sqrt(v / (v - 2))`` with
``v = 2 (runs - 1)`` (z is then roughly Student's t with ``v`` degrees of freedom: 1.22 for 4
runs, 1.08 for 8); a bias shows as a larger rms z or as a ratio of image means whose difference
from 1 is many of its standard errors. Prints one line per scene.

``--without K`` also checks the scene without object ``K`` (e.g. the index-matched box of
``benchmarks/scenes/null_box.txt``, whose near-vacuum fog should change the image by well under 1%):
the control shows which renderer moves when the object is added. ``--integrator path`` gives
Mitsuba its ``path`` integrator when the scene (with the object removed) has no media.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxpt import metrics  # noqa: E402
from jaxpt.tools import peer_mitsuba  # noqa: E402
from jaxpt.build import build_scene  # noqa: E402
from jaxpt.render import RenderSession  # noqa: E402
from jaxpt.io.scene_file import load_scene  # noqa: E402

BLOCKS = 8


def jaxpt_runs(desc, spp, runs, seed=4242):
    out = []
    for r in range(runs):
        s = RenderSession(build_scene(desc), spp=spp, key=seed + r, rng="hash")
        for _ in s.passes():
            pass
        out.append(np.asarray(s.image(), np.float64))
    return np.stack(out)


def mitsuba_runs(desc, spp, runs, integrator=None):
    import mitsuba as mi

    d, notes = peer_mitsuba.scene_dict(desc)
    if integrator:
        d["integrator"]["type"] = integrator
    scene = mi.load_dict(peer_mitsuba._realise(mi, d))
    return np.stack(peer_mitsuba.render_mitsuba(scene, [spp] * runs, seed0=777)[0]), notes


def block_means(imgs):
    """``jaxpt.metrics.block_means`` of each run: tiles of 1/BLOCKS of the shorter side."""
    b = min(imgs.shape[1:3]) // BLOCKS
    return np.stack([metrics.block_means(x, b) for x in imgs])


def compare(jx, mt) -> dict:
    """Block z scores and the ratio of image means (with its standard error) of two stacks of
    independent runs."""
    bj, bm = block_means(jx), block_means(mt)
    n = jx.shape[0]
    var = bj.var(axis=0, ddof=1) / n + bm.var(axis=0, ddof=1) / n
    z = (bm.mean(0) - bj.mean(0)) / np.sqrt(np.maximum(var, 1e-30))
    mj, mm = jx.mean(axis=(1, 2, 3)), mt.mean(axis=(1, 2, 3))  # one image mean per run
    ratio = mm.mean() / mj.mean()
    se = ratio * np.sqrt(mm.var(ddof=1) / n / mm.mean() ** 2 + mj.var(ddof=1) / n / mj.mean() ** 2)
    v = 2 * (n - 1)
    return {"rms_z": float(np.sqrt(np.mean(z ** 2))), "max_abs_z": float(np.abs(z).max()),
            "expected_rms_z": float(np.sqrt(v / (v - 2))) if v > 2 else None,
            "n_z": int(z.size), "mean_ratio": float(ratio), "mean_ratio_se": float(se),
            "jaxpt_mean": [float(x) for x in jx.mean(axis=(0, 1, 2))],
            "mitsuba_mean": [float(x) for x in mt.mean(axis=(0, 1, 2))]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="+")
    p.add_argument("--resolution", default="64x64")
    p.add_argument("--spp", type=int, default=1024, help="samples per pixel in all, per renderer")
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--depth", type=int)
    p.add_argument("--without", type=int, metavar="K", help="also check the scene without object K")
    p.add_argument("--integrator", help="Mitsuba's integrator for the scene without object K")
    p.add_argument("--mi-variant", default="llvm_ad_rgb")
    p.add_argument("--json", metavar="PATH", help="write the results to PATH")
    a = p.parse_args(argv)
    import mitsuba as mi

    mi.set_variant(a.mi_variant)
    w, h = (int(x) for x in a.resolution.lower().split("x"))
    per_run = max(1, a.spp // a.runs)
    results = []
    for path in a.scenes:
        desc = load_scene(path).with_camera(width=w, height=h, **({"depth": a.depth} if a.depth else {}))
        cases = [("as is", desc, None)]
        if a.without is not None:
            objs = tuple(o for i, o in enumerate(desc.objects) if i != a.without)
            cases.append((f"without object {a.without}", dataclasses.replace(desc, objects=objs),
                          a.integrator))
        for label, dsc, integ in cases:
            jx = jaxpt_runs(dsc, per_run, a.runs)
            mt, notes = mitsuba_runs(dsc, per_run, a.runs, integ)
            r = {"scene": path, "case": label, "resolution": a.resolution, "spp": per_run * a.runs,
                 "runs": a.runs, "depth": dsc.camera.depth, "mitsuba_integrator": integ or "default",
                 **compare(jx, mt), "notes": notes}
            results.append(r)
            expected = r["expected_rms_z"] or float("nan")
            print(f"{path} ({label}): mean ratio mitsuba/jaxpt {r['mean_ratio']:.4f} "
                  f"+- {r['mean_ratio_se']:.4f}, rms z {r['rms_z']:.2f} over {r['n_z']} "
                  f"(expected {expected:.2f}; max |z| {r['max_abs_z']:.1f}); "
                  f"jaxpt {np.round(r['jaxpt_mean'], 4).tolist()} "
                  f"mitsuba {np.round(r['mitsuba_mean'], 4).tolist()}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
