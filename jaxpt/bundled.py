"""Scenes shipped with jaxpt (the top-level ``scenes/`` directory, installed as ``jaxpt.scenes``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["bundled_scene", "bundled_scene_names"]

DEFAULT_SCENE = "cornell.txt"


def _scene_dirs() -> list[Path]:
    dirs = []
    try:
        root = resources.files("jaxpt.scenes")
        # Installed packages (wheel, editable) live on the file system: a real directory.
        dirs.append(Path(str(root)))
    except (ModuleNotFoundError, TypeError):
        pass
    # A source tree that is not installed: <repo>/scenes beside <repo>/jaxpt.
    dirs.append(Path(__file__).resolve().parent.parent / "scenes")
    return dirs


def bundled_scene(name: str = DEFAULT_SCENE) -> Path:
    """The path of the bundled scene file ``name`` (e.g. ``"cornell.txt"``, ``"glass.txt"``).

    Looks in the installed package data ``jaxpt.scenes`` first, then in ``<repo>/scenes/``
    when running from a source tree.

    Raises:
        FileNotFoundError: no bundled scene has that name.
    """
    for d in _scene_dirs():
        p = d / name
        if p.is_file():
            return p
    raise FileNotFoundError(f"no bundled scene {name!r}; bundled scenes: {', '.join(bundled_scene_names())}")


def bundled_scene_names() -> list[str]:
    """Names of the bundled ``.txt`` scenes."""
    for d in _scene_dirs():
        if d.is_dir():
            names = sorted(p.name for p in d.glob("*.txt"))
            if names:
                return names
    return []
