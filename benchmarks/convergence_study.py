"""The convergence study of docs/CONVERGENCE.md in one process: jaxpt with each pool variant
(NEE on, the default sampler), jaxpt with the independent sampler (``hash``), jaxpt without
NEE, and Mitsuba 3 (when importable) on the same scene, resolution,
reference and spp points, measured back to back.

    PYTHONPATH=. python benchmarks/convergence_study.py scenes/cornell.txt --reference REF \\
        --resolution 200x200 --spp 1,2,4,...,256 [--variants regen,mask,compact,sort] \\
        [--mi-variant llvm_ad_rgb] [--devices auto|all|N|none] [--plot out.png] [--json out.json]

Prints one table per run (``jaxpt converge``'s format) and a summary: seconds to each spp point
for every run side by side. jaxpt runs on every device by default: on a CPU, one XLA device per
core (as ``jaxpt render`` does), beside Mitsuba's one thread per core. The errors of the four
variants are identical (the image is bit-identical for any variant); only their seconds differ.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxpt import converge as cv  # noqa: E402
from jaxpt.parallel import distributed  # noqa: E402
from jaxpt.tools import peer_mitsuba  # noqa: E402
from jaxpt.integrator.passes import device_kind  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene")
    p.add_argument("--reference", required=True)
    p.add_argument("--resolution", default="200x200")
    p.add_argument("--spp", default="1,2,4,8,16,32,64,128,256")
    p.add_argument("--variants", default="regen,mask,compact,sort")
    p.add_argument("--mi-variant", default=None, help="default: llvm_ad_rgb on a CPU, cuda_ad_rgb on a GPU")
    p.add_argument("--no-mitsuba", action="store_true")
    p.add_argument("--no-hash", action="store_true", help="skip the independent-sampler run")
    p.add_argument("--plot", default=None)
    p.add_argument("--json", default=None, help="write all reports to this file")
    p.add_argument("--devices", default="auto", help="jaxpt's devices: auto (default: all of them when "
                   "there are several, else the single-device path), all, a count, or none")
    a = p.parse_args(argv)
    distributed.use_cpu_cores()  # before JAX starts: one CPU device per core
    if a.devices == "auto":
        import jax

        devices = "all" if jax.local_device_count() > 1 else None
    else:
        devices = None if a.devices == "none" else (a.devices if a.devices == "all" else int(a.devices))
    w, h = (int(x) for x in a.resolution.lower().split("x"))
    pts = cv.parse_spp_points(a.spp)
    reports, labels = [], []

    def show(rep, label):
        reports.append(rep)
        labels.append(label)
        print(f"## {label}\n{cv.format_report(rep)}\n", flush=True)

    for variant in a.variants.split(","):
        rep = cv.convergence(a.scene, spp_points=pts, reference=a.reference, resolution=(w, h),
                             variant=variant, nee=True, devices=devices)
        show(rep, f"jaxpt {variant} NEE ({rep['device']}{cv.devices_note(rep)})")
    if not a.no_hash:
        rep = cv.convergence(a.scene, spp_points=pts, reference=a.reference, resolution=(w, h),
                             variant="regen", nee=True, rng="hash", devices=devices)
        show(rep, f"jaxpt regen NEE, independent sampler ({rep['device']}{cv.devices_note(rep)})")
    rep = cv.convergence(a.scene, spp_points=pts, reference=a.reference, resolution=(w, h),
                         variant="regen", nee=False, devices=devices)
    show(rep, f"jaxpt regen no NEE ({rep['device']}{cv.devices_note(rep)})")
    if not a.no_mitsuba and peer_mitsuba.mitsuba_available():
        mv = a.mi_variant or peer_mitsuba.default_variant(device_kind())
        try:
            rep = peer_mitsuba.mitsuba_convergence(a.scene, spp_points=pts, reference=a.reference,
                                                   resolution=(w, h), variant=mv)
            show(rep, rep["renderer"])
        except ValueError as e:  # a scene the translation refuses
            print(f"mitsuba: skipped: {e}", flush=True)
    # Side by side: seconds to each spp point, and relMSE (variants share theirs).
    print("| spp | " + " | ".join(labels) + " |")
    print("| --- | " + " | ".join("---" for _ in labels) + " |")
    for i, s in enumerate(pts):
        cells = []
        for r in reports:
            pt = r["points"][i] if i < len(r["points"]) else None
            cells.append(f"{pt['seconds']:.3g} s, {pt['relmse']:.3g}" if pt else "-")
        print(f"| {s} | " + " | ".join(cells) + " |")
    if a.plot:
        cv.plot_convergence(reports, a.plot, labels=labels)
    if a.json:
        Path(a.json).write_text(json.dumps({"labels": labels, "reports": reports}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
