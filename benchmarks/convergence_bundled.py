"""The convergence study of every bundled scene (docs/CONVERGENCE.md, "The bundled scenes").

    PYTHONPATH=. python benchmarks/convergence_bundled.py [--resolution 100x100] [--spp 1,2,...,128]
        [--scenes glass,glossy,...] [--out DIR]

Per scene: a reference rendered by jaxpt at 16x the largest spp, with the independent sampler and
a seed of its own (so its noise is independent of the measured runs), then
``benchmarks/convergence_study.py`` against it: the four pool variants with NEE, the independent
sampler, no NEE, and Mitsuba 3 when importable (media through its volpath integrator). Against
a jaxpt reference Mitsuba's curve is the bias check: a Mitsuba relMSE that stops falling would
mean the two renderers disagree. Prints one summary line per run and scene.

Writes three files to ``--out``, each rewritten after every scene (so a run stopped by a time
limit keeps the scenes it finished, and the device tool's limit of 8 files back is kept):
``tables.txt`` (every study's tables), ``studies.json`` (every study's report, by scene) and
``summary.json`` (one row per run: the last point). References go to ``--ref-dir``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import convergence_study  # noqa: E402

from jaxpt.build import build_scene  # noqa: E402
from jaxpt.converge import parse_spp_points  # noqa: E402
from jaxpt.render import RenderSession  # noqa: E402
from jaxpt.io.scene_file import load_scene  # noqa: E402

SCENES = ("glass", "glossy", "mirror", "dof", "frames", "mesh", "medium")


def reference(path, w, h, spp, seed=987_654):
    desc = load_scene(path).with_camera(width=w, height=h)
    s = RenderSession(build_scene(desc), spp=spp, key=seed, rng="hash")
    s.compile()
    for _ in s.passes():
        pass
    return s.image(), s.render_seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--resolution", default="100x100")
    p.add_argument("--spp", default="1,2,4,8,16,32,64,128")
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--out", default="/tmp/convergence_bundled")
    p.add_argument("--ref-dir", default="/tmp/convergence_bundled_refs")
    a = p.parse_args(argv)
    convergence_study.distributed.use_cpu_cores()  # before JAX starts: one CPU device per core
    w, h = (int(x) for x in a.resolution.lower().split("x"))
    pts = parse_spp_points(a.spp)
    out, ref_dir = Path(a.out), Path(a.ref_dir)
    out.mkdir(parents=True, exist_ok=True)
    ref_dir.mkdir(parents=True, exist_ok=True)
    rows, studies, tables = [], {}, []
    for name in a.scenes.split(","):
        path = ROOT / "scenes" / f"{name}.txt"
        ref, secs = reference(path, w, h, 16 * pts[-1])
        ref_path = ref_dir / f"{name}.ref.npy"
        np.save(ref_path, ref.astype(np.float32))
        print(f"# {name}: reference {16 * pts[-1]} spp in {secs:.1f} s", file=sys.stderr, flush=True)
        buf = io.StringIO()
        study_json = ref_dir / f"{name}.json"
        with contextlib.redirect_stdout(buf):
            convergence_study.main([str(path), "--reference", str(ref_path), "--resolution", a.resolution,
                                    "--spp", a.spp, "--json", str(study_json)])
        rep = json.loads(study_json.read_text())
        for label, r in zip(rep["labels"], rep["reports"], strict=True):
            last = r["points"][-1]
            rows.append({"scene": name, "run": label, "spp": last["spp"], "seconds": last["seconds"],
                         "relmse": last["relmse"], "relmse_spp": last["relmse"] * last["spp"],
                         "slope": r["slope"], "flagged": r["slope_flagged"]})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        studies[name] = rep
        tables.append(f"# {name}\n\n{buf.getvalue()}")
        (out / "tables.txt").write_text("\n".join(tables))
        (out / "studies.json").write_text(json.dumps(studies) + "\n")
        (out / "summary.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("| scene | run | seconds to the last point | relMSE | relMSE x spp | slope |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        flag = " (flagged)" if r["flagged"] else ""
        print(f"| {r['scene']} | {r['run']} | {r['seconds']:.3g} | {r['relmse']:.3g} | "
              f"{r['relmse_spp']:.3g} | {r['slope']:.3f}{flag} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
