"""The suite's compile setting against XLA's default one.

conftest.py compiles the suite with XLA's legacy CPU fusion emitters
(``--xla_cpu_use_fusion_emitters=false``): the same optimized HLO, lowered to LLVM by the
older emitters, compiles in less time (the seed scene's pass in 43% less). Users get XLA's
default. These tests render with the default in a subprocess: the seed scene against the
independent reference, and three scenes (box primitives, a mesh with its BVH, a medium)
against the suite's setting at the same seed, which must agree to float rounding."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from conftest import FAST_CODEGEN_FLAG
from jaxpt.build import build_scene
from jaxpt.metrics import block_means
from jaxpt.render import render
from jaxpt.io.scene_file import load_scene

ROOT = Path(__file__).resolve().parents[1]
REF_100 = ROOT / "tests" / "data" / "sampleScene.ref.100x100.npy"
# (scene, resolution, spp, seed) rendered with both settings (the seed scene as one of the two
# reference renders: one default-codegen program for both tests)
SAME_SEED = [("cornell.txt", 100, 32, 1), ("mesh.txt", 24, 4, 3), ("medium.txt", 24, 8, 3)]

_SCRIPT = r"""
import json, sys
import numpy as np
from jaxpt.build import build_scene
from jaxpt.render import render
from jaxpt.io.scene_file import load_scene
jobs, out = json.loads(sys.argv[1]), sys.argv[2]
imgs = {}
for name, res, spp, seed in jobs:
    desc = load_scene(name).with_camera(width=res, height=res)
    imgs[f"{name}:{seed}"] = render(build_scene(desc), spp=spp, key=seed)
np.savez(out, **imgs)
"""


def _default_env():
    env = dict(os.environ, JAXPT_TEST_CODEGEN="default")
    flags = env.get("XLA_FLAGS", "").replace(FAST_CODEGEN_FLAG, "").strip()
    if flags:
        env["XLA_FLAGS"] = flags
    else:
        env.pop("XLA_FLAGS", None)
    return env


@pytest.fixture(scope="module")
def default_codegen_images(tmp_path_factory):
    """Renders made with XLA's default codegen, in one subprocess."""
    jobs = [[str(ROOT / "scenes" / n), r, s, k] for n, r, s, k in SAME_SEED]
    jobs += [job for job in ([str(ROOT / "scenes" / "cornell.txt"), 100, 32, k] for k in (1, 2))
             if job not in jobs]
    out = tmp_path_factory.mktemp("codegen") / "default.npz"
    env = _default_env()
    assert "xla_cpu_use_fusion_emitters" not in env.get("XLA_FLAGS", "")
    subprocess.run([sys.executable, "-c", _SCRIPT, json.dumps(jobs), str(out)], env=env, check=True,
                   cwd=ROOT, timeout=600)
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def test_the_suite_compiles_with_the_fast_codegen():
    """The setting is in force here (unless JAXPT_TEST_CODEGEN=default asked otherwise)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("JAXPT_TEST_CODEGEN", "fast") == "fast":
        assert FAST_CODEGEN_FLAG in flags
    else:
        assert FAST_CODEGEN_FLAG not in flags


def test_default_codegen_renders_the_seed_scene_like_the_reference(default_codegen_images):
    """The test_render reference check, on XLA's default codegen: 100x100, two seeds of 32 spp,
    10x10-pixel blocks; squared block errors over the two-seed noise below F(300, 300)'s
    99.9% quantile, and the image mean within 1% per channel."""
    ref = np.load(REF_100)
    a = default_codegen_images[f"{ROOT / 'scenes' / 'cornell.txt'}:1"]
    c = default_codegen_images[f"{ROOT / 'scenes' / 'cornell.txt'}:2"]
    ref_b = block_means(ref, 10)
    t = float(np.sum((block_means((a + c) / 2, 10) - ref_b) ** 2) / np.sum(block_means(a - c, 10) ** 2 / 4))
    assert t < stats.f.ppf(0.999, ref_b.size, ref_b.size), t
    np.testing.assert_allclose((a + c).mean(axis=(0, 1)) / 2, ref.mean(axis=(0, 1)), rtol=0.01)


@pytest.mark.parametrize("name,res,spp,seed", SAME_SEED, ids=[s[0] for s in SAME_SEED])
def test_fast_and_default_codegen_agree(default_codegen_images, name, res, spp, seed):
    """Same scene, seed and samples: the two settings' images agree to float rounding. A path
    may still part ways where a rounding difference flips a decision (a hit just missed, a
    roulette draw at its threshold), so the bound is on the image as a whole: the mean
    absolute difference at most 1e-5 of the image's mean, and at most 1% of the pixels
    differing by more than 1e-4 relative. (Measured: the box scene bit for bit, the mesh and
    the medium 1.6e-8 and 1.9e-9 of the mean, no pixel beyond 1.2e-5 relative.)"""
    desc = load_scene(ROOT / "scenes" / name).with_camera(width=res, height=res)
    fast = render(build_scene(desc), spp=spp, key=seed)
    default = default_codegen_images[f"{ROOT / 'scenes' / name}:{seed}"]
    assert np.all(np.isfinite(fast)) and np.all(np.isfinite(default))
    diff = np.abs(fast - default)
    assert diff.mean() <= 1e-5 * default.mean(), (diff.mean(), default.mean())
    far = diff > 1e-4 * np.maximum(np.abs(default), 1e-3 * default.mean())
    assert far.mean() <= 0.01, far.mean()
