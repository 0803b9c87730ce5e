"""Camera derivatives: the exact (film-reparametrised) derivative against finite differences
at defocused silhouettes, the naive per-ray derivative failing the same comparison, fovy, and
degenerate inputs (reverse mode against forward mode: tests/test_replay.py, test_param_grad.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import stats

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.grad import camera_gradient, focus_gradient, with_camera
from jaxpt.render import render
from jaxpt.io.scene_file import parse_scene

RES = 24
BLOCK = 4


def dof_scene(focal=6.0, aperture=0.5, depth=2):
    """A white sphere in front of the camera, the ceiling light's edge in view, both out of
    focus (FOCAL 6 while they lie 5-10 away)."""
    mats = "\nMATERIAL 2\nRGB 0.9 0.9 0.9\n"
    objs = "\nOBJECT 7\nsphere\nmaterial 2\nframe 0\nTRANS -1 4 2\nROTAT 0 0 0\nSCALE 3 3 3\n"
    text = box_scene(res=(RES, RES), spp=8, depth=depth, extra_materials=mats, extra_objects=objs,
                     camera_extra=f"FOCAL {focal}\nAPERTURE {aperture}\n")
    return build_scene(parse_scene(text))


def blocks(x):
    n = RES // BLOCK
    return x.reshape(n, BLOCK, n, BLOCK, 3).mean(axis=(1, 3))


def same_mean_stat(xs, ys):
    """Do two sets of independent replicate images estimate the same mean? Block-averaged
    (4x4 px) squared differences of the replicate means over the estimated variance of that
    difference (per-block sample variances): T ~ F(k, k (K-1)) under equal means, where k is
    the Satterthwaite effective number of blocks (the signal and noise of a derivative are
    concentrated at silhouettes, so k is far below the block count) and K the replicates.
    Returns (T, 99.9% quantile)."""
    xs = np.stack([blocks(x) for x in xs])
    ys = np.stack([blocks(y) for y in ys])
    d = xs.mean(0) - ys.mean(0)
    noise = xs.var(0, ddof=1) / len(xs) + ys.var(0, ddof=1) / len(ys)
    k = float(noise.sum() ** 2 / np.sum(noise**2))
    dof = min(len(xs), len(ys)) - 1
    return float(np.sum(d**2) / np.sum(noise)), float(stats.f.ppf(0.999, k, k * dof))


def finite_difference(scene, field, x0, h, seeds, spp=512):
    def r(x, seed):
        return render(with_camera(scene, **{field: x}), spp=spp, key=seed, filter="tent")

    return (r(x0 + h, seeds[0]) - r(x0 - h, seeds[1])) / (2 * h)


K = 4  # replicates of every estimator


@pytest.fixture(scope="module")
def focus_case():
    sc = dof_scene()
    exact = [camera_gradient(sc, "focus_distance", spp=64, key=s)[1] for s in range(K)]
    naive = [camera_gradient(sc, "focus_distance", spp=64, key=s, gradient="naive")[1] for s in range(K)]
    fd_crn = [finite_difference(sc, "focus_distance", 6.0, 0.05, (100 + s, 100 + s)) for s in range(K)]
    fd_ind = [finite_difference(sc, "focus_distance", 6.0, 0.1, (100 + 2 * s, 101 + 2 * s))
              for s in range(K)]
    return exact, naive, fd_crn, fd_ind


def test_exact_focus_derivative_matches_finite_differences(focus_case):
    """The exact derivative agrees with central differences of renders, h = 0.05 with common
    random numbers and h = 0.1 with independent seeds (T below the 99.9% quantile; h = 0.2
    is visibly biased: the derivative changes within the step). The derivative is large at
    the defocused silhouettes, so there is a visibility term to get right."""
    exact, _, fd_crn, fd_ind = focus_case
    for fd in (fd_crn, fd_ind):
        t, q = same_mean_stat(exact, fd)
        assert t < q, (t, q)
    assert np.abs(blocks(np.mean(exact, axis=0))).max() > 0.1


def test_naive_focus_derivative_misses_silhouettes(focus_case):
    """The per-ray derivative fails the same comparison against the common-random-number
    differences (measured T = 23 against a 99.9% quantile of 4.2 with these seeds; another seed
    set gave 4.5 against 9.5, so the power of this one comparison varies) and, decisively,
    against the exact derivative that passed it."""
    exact, naive, fd_crn, _ = focus_case
    t, q = same_mean_stat(naive, fd_crn)
    assert t > q, (t, q)
    t, q = same_mean_stat(naive, exact)
    assert t > 3 * q, (t, q)


def test_exact_fovy_derivative_matches_finite_differences():
    """The same check for the field of view (FOVY 30 degrees, h = 0.1 degrees, common random
    numbers); the naive derivative is rejected against the exact one."""
    sc = dof_scene()
    exact = [camera_gradient(sc, "fovy", spp=64, key=s)[1] for s in range(K)]
    naive = [camera_gradient(sc, "fovy", spp=64, key=s, gradient="naive")[1] for s in range(K)]
    fd = [finite_difference(sc, "fovy", 30.0, 0.1, (100 + s, 100 + s)) for s in range(K)]
    t, q = same_mean_stat(exact, fd)
    assert t < q, (t, q)
    t_naive, q_naive = same_mean_stat(naive, exact)
    assert t_naive > 3 * q_naive, (t_naive, q_naive)


def test_box_filter_has_no_exact_derivative():
    sc = dof_scene()
    with pytest.raises(ValueError, match="filter='tent'"):
        focus_gradient(sc, spp=1, filter="box")
    with pytest.warns(DeprecationWarning, match="wrt='focal' is deprecated"):  # the former name
        with pytest.raises(ValueError, match="filter='tent'"):
            camera_gradient(sc, "focal", spp=1, filter="box")


def test_pinhole_focus_derivative_is_exactly_zero():
    with pytest.warns(UserWarning, match="pinhole"):
        img, d = focus_gradient(dof_scene(aperture=0.0), spp=2, key=1)
    assert np.all(d == 0.0) and img.max() > 0


@pytest.mark.parametrize("focal", [1e-3, 1e6])
def test_extreme_focus_distances_give_finite_derivatives(focal):
    img, d = focus_gradient(dof_scene(focal=focal), spp=2, key=1)
    assert np.all(np.isfinite(img)) and np.all(np.isfinite(d))


def test_naive_derivative_is_finite_with_grazing_light_samples():
    """The per-ray derivative through next-event estimation stays finite: light samples at
    grazing angles on the emitter (pdf ~ 1/cos) once produced NaN tangents; 1/pdf is now
    formed without dividing by the cosine (regression test on the bundled DoF scene)."""
    from jaxpt.bundled import bundled_scene
    from jaxpt.io.scene_file import load_scene

    desc = load_scene(bundled_scene("dof.txt"))
    desc = dataclasses.replace(desc, camera=dataclasses.replace(desc.camera, width=96, height=96))
    img, d = camera_gradient(build_scene(desc), "focus_distance", spp=8, key=1,
                             gradient="naive")  # had 27 NaN
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(img))
