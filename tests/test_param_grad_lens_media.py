"""Derivatives with respect to the medium coefficients, a Phong exponent and the camera's lens values against
central finite differences at DEPTH 16 (the method and its false-alarm rates:
tests/test_param_grad.py; a file of its own so that the test workers share the load)."""

from __future__ import annotations

from conftest import box_scene
from jaxpt.build import build_scene
from jaxpt.io.scene_file import parse_scene
from test_param_grad import camera_scene, check_against_fd, medium_scene

GLOSSY = "\nMATERIAL 2\nRGB 0 0 0\nSPECX 3\nSPECRGB 1 1 1\nREFL 1\n"
GLOSSY_OBJECT = "\nOBJECT 7\nsphere\nmaterial 2\nframe 0\nTRANS 0 5 0\nROTAT 0 0 0\nSCALE 6 6 6\n"


def test_medium_parameter_derivatives_match_finite_differences():
    check_against_fd(medium_scene(), {"material.2.abscoeff": 0.01, "material.2.rsctcoeff": 0.03},
                     spp=32, seed0=7)


def test_camera_parameter_derivatives_match_finite_differences():
    """FOCAL, FOVY and APERTURE through a thin lens, out of focus, tent filter."""
    check_against_fd(camera_scene(), {"camera.focus_distance": 0.1, "camera.fovy": 0.2,
                                      "camera.aperture": 0.05}, spp=32, filter="tent", seed0=11)


def test_phong_exponent_derivative_matches_finite_differences():
    """SPECX of a large, purely glossy sphere under the light at a low exponent, where the
    exponent visibly reshapes the highlight (at SPECX 30 in the surface scene the block means
    hardly move with it)."""
    scene = build_scene(parse_scene(box_scene(res=(12, 12), depth=16, wall_rgb="0.7 0.7 0.7",
                                              extra_materials=GLOSSY, extra_objects=GLOSSY_OBJECT)))
    check_against_fd(scene, {"material.2.specx": 0.3}, spp=64, seed0=13)
