"""The examples a user runs first, run as a user runs them (a subprocess, small settings)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from jaxpt.io.image import read_image

ROOT = Path(__file__).resolve().parents[1]


def test_render_scene_example_stops_at_its_target_and_writes_the_image(tmp_path):
    """examples/render_scene.py on the bundled Cornell box at 16x16: with a target the noise
    estimate meets as soon as it exists, it stops before --spp and writes that image; the
    output is a finite, non-black EXR of the asked size, and the log names the samples done."""
    out = tmp_path / "cornell.exr"
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAXPT_CPU_DEVICES="1")
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "render_scene.py"), "cornell.txt",
                        "--resolution", "16x12", "--spp", "4096", "--target-relmse", "1e9",
                        "--output", str(out)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    img = read_image(out)
    assert img.shape == (12, 16, 3) and np.all(np.isfinite(img)) and img.mean() > 0.01
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith(f"wrote {out} (") and "spp in" in last, r.stdout
    spp_done = int(last.split("(")[1].split()[0])
    assert 0 < spp_done < 4096, r.stdout
