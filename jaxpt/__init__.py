"""jaxpt: a physically based wavefront path tracer in JAX.

The public API, from a scene file to an image on disk::

    desc = load_scene("scene.txt")          # host: text -> SceneDesc (plain Python)
    scene = build_scene(desc, frame=0)      # bridge: SceneDesc -> Scene pytree + Features
    img = render(scene, spp=64, key=0)      # device: (H, W, 3) float32 linear radiance
    write_image("out.exr", img)

The names below load on first use (``jaxpt.render``, ``from jaxpt import render``): ``import
jaxpt`` alone imports neither JAX nor numpy, so that ``jaxpt --help`` answers at once. Optional
extras (``matplotlib`` for plots) are imported only by the modules that use them, so the
package needs only the core dependencies.
"""

from __future__ import annotations

import importlib as _importlib
import sys as _sys
import types as _types
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from . import bundled, metrics, options
    from .bundled import bundled_scene
    from .build import build_scene
    from .io.description import CameraDesc, CameraFrame, MaterialDesc, ObjectDesc, SceneDesc, TransformDesc
    from .errors import SceneError
    from .grad import camera_gradient, focus_gradient, fovy_gradient
    from .options import Execution
    from .io.image import read_image, write_image
    from .params import parameters, replace_parameters
    from .render import RenderSession, render
    from .scene import Features, Scene
    from .io.scene_file import load_scene, parse_scene

    __version__: str

# Public name -> the submodule that defines it ("" for a submodule exported by its own name).
_LAZY = {
    "CameraDesc": ".io.description",
    "CameraFrame": ".io.description",
    "MaterialDesc": ".io.description",
    "ObjectDesc": ".io.description",
    "SceneDesc": ".io.description",
    "TransformDesc": ".io.description",
    "SceneError": ".errors",
    "Execution": ".options",
    "build_scene": ".build",
    "camera_gradient": ".grad",
    "focus_gradient": ".grad",
    "fovy_gradient": ".grad",
    "read_image": ".io.image",
    "write_image": ".io.image",
    "parameters": ".params",
    "replace_parameters": ".params",
    "RenderSession": ".render",
    "render": ".render",
    "Features": ".scene",
    "Scene": ".scene",
    "load_scene": ".io.scene_file",
    "parse_scene": ".io.scene_file",
    "metrics": "",  # jaxpt.metrics: relmse, rmse, mean_delta_e, block_mean_error
    "options": "",  # jaxpt.options: the string options' allowed values and defaults
    "bundled": "",  # jaxpt.bundled: the scenes shipped with jaxpt
    "bundled_scene": ".bundled",
}

__all__ = [
    "CameraDesc",
    "CameraFrame",
    "Execution",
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
    "bundled",
    "bundled_scene",
    "camera_gradient",
    "focus_gradient",
    "fovy_gradient",
    "metrics",
    "load_scene",
    "options",
    "parameters",
    "parse_scene",
    "read_image",
    "render",
    "replace_parameters",
    "write_image",
]


def _version() -> str:
    from importlib import metadata  # 70 ms on the test machine: only when asked for

    try:
        return metadata.version("jaxpt")
    except metadata.PackageNotFoundError:  # running from a source tree that is not installed
        return "0.0.0+unknown"


def __getattr__(name: str):
    if name == "__version__":
        globals()[name] = value = _version()
        return value
    where = _LAZY.get(name)
    if where is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if where == "":
        value = _importlib.import_module(f".{name}", __name__)
    else:
        value = getattr(_importlib.import_module(where, __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(_types.ModuleType):
    """``jaxpt.render`` is the function, as it was when the package imported it eagerly, even
    after ``import jaxpt.render`` or ``from jaxpt.render import ...`` (the import system sets
    the package's attribute to the submodule of that name once it has loaded)."""

    def __setattr__(self, name, value):
        if name == "render" and isinstance(value, _types.ModuleType) and hasattr(value, "RenderSession"):
            value = value.render
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
