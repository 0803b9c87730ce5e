"""The stability battery (jaxpt.tools.check): one test per case. Each case states its expectation
(see ``jaxpt check`` or docs/STABILITY.md); every image of every case must be finite and no
sample may be dropped by the film guard (``nonfinite_samples == 0``).

Statistical cases compare block means against a two-seed noise estimate: the ratio T must lie
below the quantile of F(nu, 2 nu) at the case's share of the battery's 1% false-alarm rate
(jaxpt.tools.check.block_t; each case draws its own seeds); mean checks allow 4 standard errors
estimated from the pixels; zero-variance furnaces allow a relative 1e-5."""

from __future__ import annotations

import pytest

from jaxpt.tools.check import battery, run_case

CASES = {c.name: c for c in battery()}


@pytest.mark.parametrize("name", list(CASES))
def test_stability_case(name):
    r = run_case(CASES[name])
    assert r["passed"], f"{name}: expected {r['expectation']}; measured {r['measured']}"
    assert r["nonfinite_samples"] == 0


@pytest.mark.parametrize("name", ["tir_depth_512", "tiny_bright_emitter"])
def test_packed_state_passes_the_stiff_cases(name):
    """The packed lane state (float16 throughput and eta2) on two stiff cases: 512 total internal
    reflections in a sphere (a packing with a float16 direction, tried first, fails this case:
    the chain wanders out of its angle) and a tiny light of EMITTANCE 1e6 (radiance and pdfs
    stay float32 because their range exceeds float16's 65504; docs/PERF.md)."""
    r = run_case(CASES[name], state="packed")
    assert r["passed"], f"{name}: expected {r['expectation']}; measured {r['measured']}"
    assert r["nonfinite_samples"] == 0


def test_packed_state_rounds_the_throughput_within_float16():
    """Where the packed state's float16 throughput shows: an eye inside an absorbing sphere,
    whose every pixel is an exact transmittance. float32 meets the case's 1e-4; the packed state
    rounds each stored throughput by up to 2^-11 (4.9e-4) relative, systematically here since
    every path carries the same value, and measures 2.6e-4: outside the case's tolerance, inside
    float16's bound (docs/PERF.md)."""
    r = run_case(CASES["media_camera_inside"], state="packed")
    assert r["nonfinite_samples"] == 0
    assert 1e-4 < r["details"]["worst_rel_dev"] < 2.0 ** -11, r["measured"]
