"""The one entry point of the benchmarks: list them, or run one by name with its own arguments.

    python benchmarks/run.py list                     # what each measures, its command, its JSON
    python benchmarks/run.py NAME [ARGS...]           # e.g. python benchmarks/run.py bench_mesh --spp 16
    python benchmarks/run.py NAME --help              # the benchmark's own options

NAME is a script's file name without its extension (``bench_mesh``, ``gpu_session``, ...). The
script runs from the repository root (scene paths such as ``scenes/cornell.txt`` are relative to
it) with the root on PYTHONPATH, under this Python (``.sh`` scripts under bash); its exit status
is this command's. See benchmarks/README.md.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# name: (what it measures, a typical command's arguments, machine-readable output)
BENCHMARKS = {
    "bench_grad": (
        "derivative cost against the primal: jax.jvp and jax.grad, 1 and 5 scalar parameters",
        "--resolution 64 --spp 64 --out benchmarks/results/grad_cpu.json",
        "JSON to --out"),
    "bench_focus_grad": (
        "focus-derivative cost (exact and naive jax.jvp) against the primal, scenes/dof.txt",
        "--resolution 48 --spp 64 --repeats 3",
        "text"),
    "bench_bvh": (
        "BVH build seconds and traversal rays/s against icosphere size",
        "--rays 65536 --max-subdiv 8",
        "text"),
    "bench_mesh": (
        "render samples/s and BVH build seconds against triangle count (80 to 1.3 M)",
        "--resolution 200 --spp 16 --subdivs 1,3,5,7,8",
        "text"),
    "bench_traversal": (
        "BVH traversal steps, loop iterations and time per setting of its knobs",
        "--subdivs 1,8 --configs base,stack64,u8,w4,w4u8,sortu4",
        "text"),
    "bench_features": (
        "compile size, compile and run time of the specialised programs per material set",
        "--resolution 200 --spp 8",
        "text"),
    "bench_noise": (
        "cost of RenderSession(noise=True), the reference-free error estimate",
        "--resolution 800 --spp 256 --rounds 2",
        "text"),
    "focus_nan_probe": (
        "non-finite values of the naive and exact focus derivative on a thin-lens box at 256x256",
        "--out benchmarks/results/focus_nan.json",
        "JSON on stdout and to --out"),
    "ior_derivative_probe": (
        "jax.grad of an IOR against a central difference on common random numbers, glass scene fit loss",
        "--out benchmarks/results/ior_derivative_probe.json",
        "JSON to --out"),
    "bench_pallas_bvh": (
        "Pallas BVH kernel against the XLA traversal per icosphere size (GPU): rays/s, mismatches, renders",
        "--out benchmarks/results/pallas_bvh_gpu.json  (--smoke: compile and check once)",
        "JSON to --out or $OUT"),
    "scaling": (
        "multi-device scaling of one render: speedup, efficiency, reduction time",
        "--json > benchmarks/results/scaling.json",
        "JSON on stdout (--json)"),
    "convergence_study": (
        "relMSE against seconds: jaxpt's pool variants, samplers, NEE off, and Mitsuba 3",
        "scenes/cornell.txt --reference REF --json benchmarks/results/convergence.json",
        "JSON to --json"),
    "convergence_bundled": (
        "the convergence study of every bundled scene against a jaxpt reference",
        "--resolution 100x100 --out benchmarks/results/convergence_bundled",
        "studies.json, summary.json, tables.txt in --out"),
    "bench_scenes": (
        "every bundled scene and two long specular chains, jaxpt against Mitsuba 3 on the CPU: "
        "samples/s, segments/s, relMSE and efficiency at equal spp, time to relMSE 1e-2",
        "--resolution 128x128 --spp 64 --rounds 3 --ref-spp 1024 --out benchmarks/results/scenes_cpu",
        "OUT.json and the table OUT.md made from it"),
    "bench_mesh_series": (
        "the mesh scene with an icosphere of 80 to 1.31 M triangles and a displaced one, jaxpt against "
        "Mitsuba 3 in one process (CPU or GPU): samples/s, time to relMSE 1e-2, build, compile, memory",
        "--resolution 400 --spp 64 --rounds 1 --ref-spp 128 --out benchmarks/results/mesh_series_cpu",
        "OUT.json and the table OUT.md made from it"),
    "sampler_study": (
        "error at equal samples: jaxpt's samplers against Mitsuba 3's",
        "--reference REF --json benchmarks/results/samplers.json",
        "JSON to --json"),
    "media_crosscheck": (
        "statistical check that jaxpt and Mitsuba 3 render the same image of a medium scene",
        "scenes/medium.txt benchmarks/scenes/null_box.txt --without 6 "
        "--json benchmarks/results/media.json",
        "JSON to --json"),
    "gpu_check": (
        "correctness across pool sizes on the present device (image mean, relMSE)",
        ".refs/sampleScene.ref.npy",
        "text"),
    "gpu_session": (
        "the GPU figures of docs/PERF.md and docs/CONVERGENCE.md, in numbered parts",
        "10 benchmarks/results/gpu",
        "JSON files and log*.txt in OUTDIR"),
    "pack_mitsuba_wheels": (
        "(setup, not a measurement) packs Mitsuba 3 wheels into .whl/ for an offline GPU machine",
        "",
        "-"),
}


def script_of(name: str) -> Path:
    for ext in (".py", ".sh"):
        p = HERE / f"{name}{ext}"
        if p.is_file():
            return p
    raise FileNotFoundError(name)


def print_list() -> None:
    w = max(map(len, BENCHMARKS))
    for name, (what, args, out) in BENCHMARKS.items():
        print(f"{name:<{w}}  {what}")
        print(f"{'':<{w}}    python benchmarks/run.py {name} {args}".rstrip())
        print(f"{'':<{w}}    output: {out}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    if argv[0] == "list":
        print_list()
        return 0
    name = argv[0].removesuffix(".py").removesuffix(".sh")
    if name not in BENCHMARKS:
        print(f"unknown benchmark {argv[0]!r}; 'python benchmarks/run.py list' shows them", file=sys.stderr)
        return 2
    path = script_of(name)
    cmd = ["bash" if path.suffix == ".sh" else sys.executable, str(path.relative_to(ROOT)), *argv[1:]]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return subprocess.call(cmd, cwd=ROOT, env=env)


if __name__ == "__main__":
    raise SystemExit(main())
