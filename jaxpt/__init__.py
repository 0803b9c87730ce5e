"""jaxpt: a physically based wavefront path tracer in JAX.

The public API, from a scene file to an image on disk::

    desc = load_scene("scene.txt")          # host: text -> SceneDesc (plain Python)
    scene = build_scene(desc, frame=0)      # bridge: SceneDesc -> Scene pytree + Features
    img = render(scene, spp=64, key=0)      # device: (H, W, 3) float32 linear radiance
    write_image("out.exr", img)

Optional extras (``matplotlib`` for plots) are imported only by the modules that use them, so
``import jaxpt`` needs only the core dependencies.
"""

from __future__ import annotations

from importlib import metadata as _metadata

from .build import build_scene
from .description import CameraDesc, CameraFrame, MaterialDesc, ObjectDesc, SceneDesc, TransformDesc
from .errors import SceneError
from .grad import camera_gradient, focus_gradient, fovy_gradient
from .image import read_image, write_image
from .params import parameters, replace_parameters
from .render import RenderSession, render
from .scene import Features, Scene
from .scene_file import load_scene, parse_scene
from . import metrics  # noqa: E402  (jaxpt.metrics: relmse, rmse, mean_delta_e, block_mean_error)

try:
    __version__ = _metadata.version("jaxpt")
except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "CameraDesc",
    "CameraFrame",
    "Features",
    "MaterialDesc",
    "ObjectDesc",
    "RenderSession",
    "Scene",
    "SceneDesc",
    "SceneError",
    "TransformDesc",
    "__version__",
    "build_scene",
    "camera_gradient",
    "focus_gradient",
    "fovy_gradient",
    "metrics",
    "load_scene",
    "parameters",
    "parse_scene",
    "read_image",
    "render",
    "replace_parameters",
    "write_image",
]
