"""The stability battery's statistics (jaxpt.tools.check): every case draws its own seeds, the block T
test holds its stated false-alarm rate over independent seed sets of a correct case, and it still
fails a case that is actually broken. Renders are the seed scene at the scene checks' 32x32 and
8 spp (one compiled program, about 75 ms a render on 2 cores)."""

from __future__ import annotations

import dataclasses

import pytest

from jaxpt.tools import check
from jaxpt.bundled import bundled_scene

SCENE_RUN_ALPHA = check.RUN_ALPHA / 4  # `jaxpt check SCENE` runs 4 cases


def test_the_battery_counts_its_cases():
    """CASE_ALPHA, the share of RUN_ALPHA that each pytest of the battery tests at, divides by
    the number of cases the whole battery has."""
    assert len(check.battery()) == check.BATTERY_CASES
    assert check.CASE_ALPHA * check.BATTERY_CASES == pytest.approx(check.RUN_ALPHA)


def test_every_case_draws_its_own_seeds():
    """No two cases (nor two keys of one case, nor two salts) render with the same seed: the two
    scale cases once reused one pair of unscaled renders, so one unlucky draw failed both."""
    names = [c.name for c in check.battery()] + [c.name for c in check.scene_battery(bundled_scene())]
    seeds = [check.case_seed(n, k, salt) for n in set(names) for k in range(1, 9) for salt in range(3)]
    assert len(set(seeds)) == len(seeds)
    p, q = check.Probe(name="scale_1e-4"), check.Probe(name="scale_1e4")
    assert p.key(1) != q.key(1) and p.key(1) == check.case_seed("scale_1e-4", 1)


def _scale_case():
    return next(c for c in check.scene_battery(bundled_scene()) if c.name == "scale_1e-4")


def test_false_alarm_rate_holds_over_20_seed_sets():
    """`jaxpt check scenes/cornell.txt`'s scale_1e-4 case (a correct case: the scaled renders agree
    with the unscaled ones to 4e-5) over 20 independent seed sets (salts), at the rate the scene
    run gives each case, alpha = 0.01 / 4 = 2.5e-3. At most 2 of the 20 may fail: if the stated
    rate holds, P(3 or more) <= C(20, 3) alpha^3 = 1.8e-5. The calibration is checked where 20 sets
    can see it too: at most 7 of the 20 p-values below 0.1 (P <= P(Binomial(20, 0.1) >= 8) =
    4.3e-4 while T's tail is no heavier than F(nu, 2 nu)'s). The test's own false-failure
    probability is below 5e-4. (With the former limit, the 0.999 quantile of F(n, n) with n the
    256 blocks, 3 of 100 seed sets of the seed scene failed: 30 times its stated rate, and the
    seed set the check used was one of them.)"""
    case = _scale_case()
    rows = [check.run_case(case, alpha=SCENE_RUN_ALPHA, salt=salt) for salt in range(20)]
    check.clear_cache()
    fails = [r["measured"] for r in rows if not r["passed"]]
    assert len(fails) <= 2, fails
    small_p = [r["details"]["p"] for r in rows if r["details"]["p"] < 0.1]
    assert len(small_p) <= 7, small_p
    assert all(r["details"]["alpha"] == SCENE_RUN_ALPHA and r["nonfinite_samples"] == 0 for r in rows)


def _dimmer_light(desc, factor):
    mats = tuple(dataclasses.replace(m, emittance=m.emittance * factor) if m.emittance > 0 else m
                 for m in desc.materials)
    return dataclasses.replace(desc, materials=mats)


def test_a_broken_case_fails():
    """A case whose two scenes really differ fails: the seed scene against itself with the light
    15% dimmer (what a leak, acne or a lost light sample easily exceeds), at the scene run's
    alpha, in each of 3 seed sets; the whole-image mean statistic Tm catches it (about 7 standard
    errors at 32x32 and 8 spp; a 5% dimmer light gives Tm 5-8 against a limit of 11.6, 2-3
    standard errors, which these few samples cannot tell from noise)."""
    base = _small_cornell()

    def broken(probe):
        return check.compare_renders(probe, base, _dimmer_light(base, 0.85), spp=8)

    case = check.Case("broken_light", "scale", "a real difference", "the same image (block T)", broken)
    rows = [check.run_case(case, alpha=SCENE_RUN_ALPHA, salt=salt) for salt in range(3)]
    check.clear_cache()
    assert not any(r["passed"] for r in rows), [r["measured"] for r in rows]


def _small_cornell():
    from jaxpt.io.scene_file import load_scene

    src = load_scene(bundled_scene())
    return check.with_camera(src, width=32, height=32)
