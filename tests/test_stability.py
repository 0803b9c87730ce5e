"""The stability battery (jaxpt.tools.check): one test per case. Each case states its expectation
(see ``jaxpt check`` or docs/STABILITY.md); every image of every case must be finite and no
sample may be dropped by the film guard (``nonfinite_samples == 0``).

Statistical cases compare block means against a two-seed noise estimate: the ratio T must lie
below the quantile of F(nu, 2 nu) at the case's share of the battery's 1% false-alarm rate
(jaxpt.tools.check.block_t; each case draws its own seeds); mean checks allow 4 standard errors
estimated from the pixels; zero-variance furnaces allow a relative 1e-5. The mesh cases run with
the default intersector: Embree on a CPU where embreex is installed (as in CI), the XLA BVH
otherwise (whose watertight and grazing-ray hits tests/test_bvh.py checks).

Every float32 case runs here. Of the float32-against-float64 cases (``f64/...``), the suite runs
those where float32 precision is what is at stake (tiny and huge scales, near-degenerate
optics, slivers and edge-on meshes, extreme exponents and emitters); the others repeat a float32
case that already checks the expectation, at twice its compile cost, and run in ``jaxpt check``
(the whole battery), whose f64 cases all pass."""

from __future__ import annotations

import pytest

from jaxpt.tools.check import battery, run_case

# The float64 comparisons of the suite: precision-bound cases.
F64_IN_SUITE = {"scale_1e-4", "scale_1e4", "focal_1e-3", "focal_1e6", "fovy_0.01", "aperture_10",
                "aperture_1e-6", "grazing_camera_furnace", "inside_glass_sphere", "ior_1.0001",
                "ior_4_furnace", "refrior_1_invisible", "specx_1e-3_uniform", "specx_1e6_mirror",
                "tiny_bright_emitter", "mesh_edge_on", "mesh_slivers", "media_dense_absorber"}
CASES = {c.name: c for c in battery()
         if not c.name.startswith("f64/") or c.name.removeprefix("f64/") in F64_IN_SUITE}


def test_suite_float64_cases_exist():
    """Every name the suite picks is a float64 case of the battery (a rename cannot drop one)."""
    names = {c.name for c in battery()}
    assert {f"f64/{n}" for n in F64_IN_SUITE} <= names


@pytest.mark.parametrize("name", list(CASES))
def test_stability_case(name):
    r = run_case(CASES[name])
    assert r["passed"], f"{name}: expected {r['expectation']}; measured {r['measured']}"
    assert r["nonfinite_samples"] == 0
