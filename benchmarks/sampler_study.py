"""Error at equal samples: jaxpt's samplers (``hash``, ``sobol``) against Mitsuba 3's.

    PYTHONPATH=. python benchmarks/sampler_study.py --reference REF.npy [--resolution 100]
        [--spp 256,1024] [--seeds 3] [--mitsuba independent,ldsampler,multijitter] [--nee on]

Each point is one render of N spp from scratch (not progressive), so a sampler that stratifies
within a pixel's N samples (Mitsuba's ``ldsampler``, ``multijitter``) is measured at its best;
relMSE is averaged over ``--seeds`` seeds. Also prints samples/s of each, so that error
against time follows (seconds = N * pixels / samples/s). See docs/PERF.md ("Samplers").
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from jaxpt.build import build_scene
from jaxpt.converge import load_reference
from jaxpt.metrics import relmse
from jaxpt.render import RenderSession
from jaxpt.io.scene_file import load_scene


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--scene", default="scenes/cornell.txt")
    p.add_argument("--reference", required=True)
    p.add_argument("--resolution", type=int, default=100)
    p.add_argument("--spp", default="256,1024")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--rng", default="hash,sobol")
    p.add_argument("--mitsuba", default="", help="comma list of Mitsuba samplers ('' for none)")
    p.add_argument("--mi-variant", default="llvm_ad_rgb")
    p.add_argument("--nee", default="on")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    n = a.resolution
    desc = load_scene(a.scene)
    desc = desc.with_camera(width=n, height=n)
    ref, _ = load_reference(a.reference, n, n)
    spps = [int(x) for x in a.spp.split(",")]
    rows = []
    nee = a.nee == "on"
    scene = build_scene(desc)
    from jaxpt.parallel import distributed
    devices = distributed.default_devices()  # as jaxpt render and jaxpt bench: a device per core
    for rng in a.rng.split(","):
        for spp in spps:
            errs, secs = [], []
            for seed in range(a.seeds):
                s = RenderSession(scene, spp=spp, key=seed + 1, nee=nee, rng=rng, devices=devices)
                s.compile()
                for _ in s.passes():
                    pass
                errs.append(relmse(s.image(), ref))
                secs.append(s.render_seconds)
            rows.append({"renderer": "jaxpt", "sampler": rng, "spp": spp, "relmse": float(np.mean(errs)),
                         "relmse_seeds": errs, "seconds": float(np.median(secs)),
                         "samples_per_second": n * n * spp / float(np.median(secs))})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    if a.mitsuba:
        from jaxpt.tools.peer_mitsuba import load_peer_scene, render_mitsuba
        for sampler in a.mitsuba.split(","):
            mi_scene, _ = load_peer_scene(desc, a.mi_variant, sampler=sampler)
            for spp in spps:
                render_mitsuba(mi_scene, [spp], seed0=10_000)  # compiles this spp's kernel
                errs, secs = [], []
                for seed in range(a.seeds):
                    (img,), (dt,) = render_mitsuba(mi_scene, [spp], seed0=seed + 1)
                    errs.append(relmse(img, ref))
                    secs.append(dt)
                rows.append({"renderer": "mitsuba", "sampler": sampler, "spp": spp,
                             "relmse": float(np.mean(errs)),
                             "relmse_seeds": errs,
                             "seconds": float(np.median(secs)),
                             "samples_per_second": n * n * spp / float(np.median(secs))})
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(f"{'renderer':8s} {'sampler':12s} {'spp':>5s} {'relMSE':>9s} {'relMSE*spp':>10s} "
          f"{'samples/s':>10s} {'s to 1e-2':>9s}")
    for r in rows:
        # seconds to relMSE 1e-2 at this point's efficiency (relMSE ~ 1/spp)
        t = r["relmse"] * r["spp"] / 1e-2 * n * n / r["samples_per_second"]
        r["seconds_to_1e-2_est"] = t
        print(f"{r['renderer']:8s} {r['sampler']:12s} {r['spp']:5d} {r['relmse']:9.4g} "
              f"{r['relmse'] * r['spp']:10.4g} {r['samples_per_second']:10.4g} {t:9.3g}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
