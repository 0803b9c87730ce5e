"""Errors raised for bad input."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene (file or Python description) that breaks the format's rules.

    ``str(err)`` starts with ``FILE:LINE:`` when the problem has a place in a file.
    """

    def __init__(self, message: str, file: str | None = None, line: int | None = None):
        self.file = file
        self.line = line
        self.reason = message
        prefix = ""
        if file is not None:
            prefix = f"{file}:{line}: " if line is not None else f"{file}: "
        super().__init__(prefix + message)
