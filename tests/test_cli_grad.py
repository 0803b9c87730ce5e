"""``jaxpt grad`` run as users run it: ``python -m jaxpt grad`` in a fresh process, in a temporary
directory, on a tiny depth-of-field scene (12x12 px, 2 spp)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from jaxpt import read_image

ROOT = Path(__file__).resolve().parents[1]

SCENE = """\
MATERIAL 0 // white diffuse
RGB .8 .8 .8
EMITTANCE 0

MATERIAL 1 // light
RGB 1 1 1
EMITTANCE 15

CAMERA
RES 16 16
FOVY 25
ITERATIONS 2
FILE dof.png
DEPTH 2
FOCAL 6
APERTURE 0.5
frame 0
EYE 0 4.5 12
VIEW 0 0 -1
UP 0 1 0

OBJECT 0 // floor
cube
material 0
frame 0
TRANS 0 0 0
ROTAT 0 0 90
SCALE .01 10 10

OBJECT 1 // back wall
cube
material 0
frame 0
TRANS 0 5 -5
ROTAT 0 90 0
SCALE .01 10 10

OBJECT 2 // light
cube
material 1
frame 0
TRANS 0 9.8 0
ROTAT 0 0 90
SCALE .3 3 3

OBJECT 3 // sphere, out of focus
sphere
material 0
frame 0
TRANS 0 3 3
ROTAT 0 0 0
SCALE 3 3 3
"""


def _run(args, cwd):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("JAXPT_TRACEBACK", None)
    return subprocess.run([sys.executable, "-m", "jaxpt", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def test_grad_writes_derivative_and_primal(tmp_path):
    (tmp_path / "dof.txt").write_text(SCENE)
    r = _run(["grad", "dof.txt", "--wrt", "focus_distance", "--spp", "2", "--resolution", "12x12", "--json",
              "--output", "d.exr"], tmp_path)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    for key in ("scene", "wrt", "gradient", "key", "filter", "spp", "output", "primal_output", "seconds",
                "compile_seconds", "render_seconds", "mean_derivative", "mean_abs_derivative",
                "device"):
        assert key in report, key
    assert (report["wrt"], report["gradient"], report["filter"], report["spp"]) == (
        "focus_distance", "exact", "tent", 2)
    assert (report["method"], report["seed"]) == (report["gradient"], report["key"])  # former names
    assert report["output"] == "d.exr" and report["primal_output"] == "d.primal.exr"
    d = read_image(tmp_path / "d.exr")
    img = read_image(tmp_path / "d.primal.exr")
    assert d.shape == img.shape == (12, 12, 3)
    assert np.all(np.isfinite(d)) and img.max() > 0
    assert report["mean_abs_derivative"] > 0  # the sphere and light are out of focus
    np.testing.assert_allclose(report["mean_derivative"], d.mean(), rtol=1e-4, atol=1e-7)


def test_grad_box_filter_is_rejected_and_writes_nothing(tmp_path):
    (tmp_path / "dof.txt").write_text(SCENE)
    r = _run(["grad", "dof.txt", "--wrt", "focus_distance", "--spp", "2", "--resolution", "12x12",
              "--filter", "box", "--output", "d.exr"], tmp_path)
    assert r.returncode == 2, r.stderr
    assert "--filter tent" in r.stderr  # the CLI's own spelling, not the library's
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dof.txt"]
