"""Derivatives with respect to the medium coefficients and the camera's lens values against
central finite differences at DEPTH 16 (the method and its false-alarm rates:
tests/test_param_grad.py; a file of its own so that the test workers share the load)."""

from __future__ import annotations

from test_param_grad import camera_scene, check_against_fd, medium_scene


def test_medium_parameter_derivatives_match_finite_differences():
    check_against_fd(medium_scene(), {"material.2.abscoeff": 0.01, "material.2.rsctcoeff": 0.03},
                     spp=32, seed0=7)


def test_camera_parameter_derivatives_match_finite_differences():
    """FOCAL, FOVY and APERTURE through a thin lens, out of focus, tent filter."""
    check_against_fd(camera_scene(), {"camera.focus_distance": 0.1, "camera.fovy": 0.2,
                                      "camera.aperture": 0.05}, spp=32, filter="tent", seed0=11)
