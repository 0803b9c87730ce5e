"""The stability battery (jaxpt.tools.check): one test per case. Each case states its expectation
(see ``jaxpt check`` or docs/STABILITY.md); every image of every case must be finite and no
sample may be dropped by the film guard (``nonfinite_samples == 0``).

Statistical cases compare block means against a two-seed noise estimate: the ratio T must lie
below the quantile of F(nu, 2 nu) at the case's share of the battery's 1% false-alarm rate
(jaxpt.tools.check.block_t; each case draws its own seeds); mean checks allow 4 standard errors
estimated from the pixels; zero-variance furnaces allow a relative 1e-5. The mesh cases run with
the default intersector: Embree on a CPU where embreex is installed (as in CI), the XLA BVH
otherwise (whose watertight and grazing-ray hits tests/test_bvh.py checks)."""

from __future__ import annotations

import pytest

from jaxpt.tools.check import battery, run_case

CASES = {c.name: c for c in battery()}


@pytest.mark.parametrize("name", list(CASES))
def test_stability_case(name):
    r = run_case(CASES[name])
    assert r["passed"], f"{name}: expected {r['expectation']}; measured {r['measured']}"
    assert r["nonfinite_samples"] == 0
