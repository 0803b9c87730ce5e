"""``jaxpt.converge`` and ``jaxpt converge``: unbiasedness shows as relMSE falling like 1/spp.

With independent samples (``rng="hash"``) an unbiased estimator's relMSE is exactly
proportional to 1/spp in expectation, so the flatness and bias checks use that sampler; the
default Owen-scrambled Sobol sampler falls at least as fast (its slope is steeper), which a
test below checks. Tolerances, on a 16x16 closed box (tests/conftest.py ``box_scene``, depth 3,
NEE on), spp points 1, 2, 4, ..., 64 of one progressive session, against a 1024 spp render with
another seed:

- relMSE*spp, averaged over seeds 0, 1 and 2, stays within a factor 2 across the points
  (max / min <= 2). Measured: 1.44. With 256 pixels the relMSE of one image is itself noisy
  and heavy-tailed: one seed alone gave 1.64-2.62 over seeds 0-5, so the bound is on the mean of three.
- the slope of log relMSE against log spp lies in [-1.25, -0.8] for each of the three seeds.
  Measured: -1.21, -1.03, -0.91.
- biased estimators are flagged (slope flatter than -0.8): a per-sample clamped estimator (every
  1-spp sample clamped at 1.0, as firefly clamping does; measured slope -0.60) and a constant
  offset of 10% of the mean (-0.72).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxpt import RenderSession, build_scene, metrics, parse_scene, render
from jaxpt.converge import (SLOPE_THRESHOLD, box_downsample, convergence, fit_slope, format_report,
                            parse_spp_points, reference_key)

from conftest import box_scene

ROOT = Path(__file__).resolve().parents[1]
PTS = [1, 2, 4, 8, 16, 32, 64]
FLAT_FACTOR = 2.0
SLOPE_RANGE = (-1.25, -0.8)


@pytest.fixture(scope="module")
def box():
    desc = parse_scene(box_scene(res=(16, 16), depth=3, spp=4))
    scene = build_scene(desc)
    ref = render(scene, spp=16 * PTS[-1], key=reference_key(0), spp_per_pass=PTS[-1])
    return desc, scene, ref


# ---------------------------------------------------------------------------------------------
# fit_slope and helpers (no rendering)
# ---------------------------------------------------------------------------------------------


def test_fit_slope_exact_power_laws():
    spp = np.array([1, 2, 4, 8, 16, 32])
    f = fit_slope(spp, 3.0 / spp)
    assert f.slope == pytest.approx(-1.0) and f.intercept == pytest.approx(math.log(3.0))
    assert not f.flagged and f.n == 6 and f.threshold == SLOPE_THRESHOLD
    assert fit_slope(spp, spp ** -0.5).flagged  # flatter than -0.8
    assert not fit_slope(spp, spp ** -2.0).flagged
    # A bias floor: error = variance/spp + bias^2 flattens the tail.
    assert fit_slope(spp, 1.0 / spp + 0.1).flagged


def test_fit_slope_skips_unusable_points():
    f = fit_slope([1, 2, 4, 8], [1.0, 0.0, 0.25, float("nan")])  # zero and NaN have no log
    assert f.n == 2 and f.slope == pytest.approx(-1.0)
    f = fit_slope([4], [0.5])
    assert math.isnan(f.slope) and not f.flagged
    with pytest.raises(ValueError):
        fit_slope([1, 2], [1.0])


def test_parse_spp_points():
    assert parse_spp_points("1,2,4, 8") == [1, 2, 4, 8]
    for bad in ("", "0,1", "4,2", "1,1", "a,b"):
        with pytest.raises(ValueError):
            parse_spp_points(bad)


def test_box_downsample_is_block_mean():
    rng = np.random.default_rng(0)
    big = rng.random((8, 12, 3))
    small = box_downsample(big, 2, 3)
    assert small.shape == (2, 3, 3)
    assert small[1, 2] == pytest.approx(big[4:8, 8:12].mean(axis=(0, 1)))
    assert box_downsample(big, 8, 12) is not None
    with pytest.raises(ValueError, match="integer multiple"):
        box_downsample(big, 3, 3)


# ---------------------------------------------------------------------------------------------
# Unbiasedness and the bias check
# ---------------------------------------------------------------------------------------------


def test_unbiased_relmse_times_spp_is_flat(box):
    desc, _, ref = box
    prods = []
    for seed in (0, 1, 2):
        rep = convergence(desc, spp_points=PTS, reference=ref, key=seed, rng="hash")
        assert rep["rng"] == "hash"
        assert [p["spp"] for p in rep["points"]] == PTS
        prod = np.array([p["relmse_spp"] for p in rep["points"]])
        assert np.allclose(prod, [p["relmse"] * p["spp"] for p in rep["points"]])
        assert SLOPE_RANGE[0] <= rep["slope"] <= SLOPE_RANGE[1], (seed, rep["slope"])
        assert not rep["slope_flagged"]
        secs = [p["seconds"] for p in rep["points"]]
        assert all(b >= a for a, b in zip(secs, secs[1:], strict=False)) and secs[0] > 0
        prods.append(prod)
    prod = np.mean(prods, axis=0)  # one seed's 256-pixel relMSE is too heavy-tailed alone
    assert prod.max() / prod.min() <= FLAT_FACTOR, prod
    assert rep["reference"] == "<array>" and rep["reference_key"] is None
    text = format_report(rep)
    assert "relMSE*spp" in text and "slope of log relMSE against log spp" in text


def test_the_estimate_from_the_passes_sits_beside_the_measured_relmse(box):
    """One sample per pass: from the eighth pass on, each point carries the relMSE estimated
    from the passes with no reference (jaxpt.metrics.PassNoise). It errs high, most at few
    samples (about 30x at 8 spp on this box with its small light), and at 64 spp it is 1.2-1.4x the
    relMSE measured against the reference (seeds 0-2), which itself holds 1/16 of the image's
    variance; it falls from point to point."""
    desc, _, ref = box
    rep = convergence(desc, spp_points=PTS, reference=ref, key=0, rng="hash", spp_per_pass=1)
    est = [p["estimated_relmse"] for p in rep["points"]]
    assert est[:3] == [None, None, None] and all(e is not None for e in est[3:])
    assert all(b < a for a, b in zip(est[3:], est[4:], strict=False)), est
    last = rep["points"][-1]
    assert 1.0 < last["estimated_relmse"] / last["relmse"] < 2.0, (last["estimated_relmse"], last["relmse"])
    assert "est. relMSE" in format_report(rep)


def test_biased_estimators_are_flagged(box):
    _, scene, ref = box
    # One sample per pass: the pass increments are single samples, clamped one by one.
    s = RenderSession(scene, spp=PTS[-1], key=0, spp_per_pass=1, rng="hash")
    prev = np.zeros_like(ref, dtype=np.float64)
    clamped = np.zeros_like(prev)
    err_plain, err_clamped, err_offset = [], [], []
    for n in range(1, PTS[-1] + 1):
        s.step()
        cur = s.image().astype(np.float64) * n
        clamped += np.minimum(cur - prev, 1.0)  # a clamped estimator: biased, less variance
        prev = cur
        if n in PTS:
            img = cur / n
            err_plain.append(metrics.relmse(img, ref))
            err_clamped.append(metrics.relmse(clamped / n, ref))
            err_offset.append(metrics.relmse(img + 0.1 * ref.mean(), ref))
    plain = fit_slope(PTS, err_plain)
    assert not plain.flagged and SLOPE_RANGE[0] <= plain.slope <= SLOPE_RANGE[1], plain
    for name, errs in (("clamped", err_clamped), ("offset", err_offset)):
        f = fit_slope(PTS, errs)
        assert f.flagged, (name, f)


def test_sobol_converges_at_least_as_fast_as_independent_sampling(box):
    """The default sampler: not flagged (slope steeper than -0.8), and at 64 spp its relMSE is
    below the independent sampler's. Measured on this box (seed 0): slope -1.28 against -1.12,
    relMSE at 64 spp 0.76 of the independent sampler's."""
    desc, _, ref = box
    sob = convergence(desc, spp_points=PTS, reference=ref, key=0)
    ind = convergence(desc, spp_points=PTS, reference=ref, key=0, rng="hash")
    assert sob["rng"] == "sobol"
    assert not sob["slope_flagged"] and sob["slope"] <= SLOPE_RANGE[1], sob["slope"]
    assert sob["points"][-1]["relmse"] < ind["points"][-1]["relmse"], (sob["points"][-1], ind["points"][-1])


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------


def _run_cli(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "jaxpt", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_cli_converge_json_and_table(tmp_path):
    scene = tmp_path / "box.txt"
    scene.write_text(box_scene(res=(8, 8), depth=3, spp=2))
    r = _run_cli(["converge", str(scene), "--spp", "1,2,4", "--json", "--resolution", "16x16"], tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    for key in ("scene", "reference", "device", "compile_seconds", "slope", "points"):
        assert key in rep
    assert rep["devices"] == (os.cpu_count() or 1)  # as for render: one CPU device per core
    assert (rep["width"], rep["height"]) == (16, 16)
    assert [p["spp"] for p in rep["points"]] == [1, 2, 4]
    for p in rep["points"]:
        assert set(p) >= {"spp", "seconds", "samples_per_second", "relmse", "rmse", "delta_e",
                          "estimated_relmse"}
        assert p["relmse"] > 0 and p["samples_per_second"] > 0
    assert rep["reference_spp"] == 64 and "16x the largest spp" in rep["reference"]

    # The table, with --no-nee and a reference file at 4x the size (box-downsampled).
    from jaxpt import write_image

    big = np.repeat(np.repeat(np.asarray(render(build_scene(parse_scene(box_scene(res=(16, 16), depth=3))),
                                                spp=8, key=5), np.float32), 2, 0), 2, 1)
    write_image(tmp_path / "ref.exr", big)
    r = _run_cli(["converge", str(scene), "--spp", "1,2", "--no-nee", "--resolution", "16x16", "-q"],
                 tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    header = next(ln for ln in lines if ln.lstrip().startswith("spp"))
    assert header.split() == ["spp", "seconds", "samples/s", "relMSE", "RMSE", "mean", "dE2000",
                              "relMSE*spp", "est.", "relMSE"]
    ref_line = next(ln for ln in lines if ln.startswith("reference: "))
    assert "(16x the largest spp, key" in ref_line
    assert any(ln.startswith("slope of log relMSE against log spp") for ln in lines)
    assert "nee off" in r.stdout

    r = _run_cli(["converge", str(scene), "--spp", "1", "--resolution", "16x16", "--json",
                  "--reference", "ref.exr"], tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert "box-downsampled 2x2 to 16x16" in rep["reference"] and rep["slope"] is None
    assert rep["points"][0]["relmse"] > 0


def test_cli_converge_bad_arguments(tmp_path):
    from jaxpt.cli import main as cli

    scene = tmp_path / "box.txt"
    scene.write_text(box_scene(res=(8, 8), depth=3, spp=2))
    assert cli.main(["converge", str(scene), "--spp", "4,2"]) == cli.EXIT_USAGE
    assert cli.main(["converge", str(scene), "--reference", str(tmp_path / "missing.exr")]) == cli.EXIT_USAGE


def test_cli_delegates_bench_and_check(monkeypatch, capsys):
    import types

    from jaxpt.cli import main as cli

    seen = {}

    def fake_main(argv):
        seen["argv"] = argv
        return 0

    fake = types.ModuleType("jaxpt.tools.check")
    fake.main = fake_main
    monkeypatch.setitem(sys.modules, "jaxpt.tools.check", fake)
    assert cli.main(["check", "--fast", "x", "--json"]) == 0
    assert seen["argv"] == ["--fast", "x", "--json"]

    monkeypatch.setitem(sys.modules, "jaxpt.tools.bench", None)  # import fails as if it were missing
    assert cli.main(["bench", "--help"]) == cli.EXIT_FAILURE
    assert "the module jaxpt.tools.bench is missing" in capsys.readouterr().err
