"""The repository's text describes the product, not its development log: no tracked file refers
to a numbered work session or issue (the word followed by a number). Those references point nowhere a
user can follow; a comment or a doc states the fact itself, or names the doc page that does.

Skipped outside a git checkout (an sdist or an installed copy has no history to search).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PATTERN = r"\b(session|issue) [0-9]+\b"
SELF = "tests/test_no_history.py"


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True,
                          timeout=60)


def test_no_numbered_session_or_issue_references():
    if shutil.which("git") is None:
        pytest.skip("git is not installed: cannot list tracked files")
    try:
        top = _git("rev-parse", "--show-toplevel")
    except subprocess.TimeoutExpired:
        pytest.skip("git rev-parse timed out")
    if top.returncode != 0 or Path(top.stdout.strip()).resolve() != ROOT:
        pytest.skip("not a git checkout of jaxpt (an sdist or installed copy): nothing to search")
    r = _git("grep", "-n", "-I", "-i", "-E", PATTERN, "--", ".", f":(exclude){SELF}")
    if r.returncode == 1:  # git grep: no match
        return
    assert r.returncode == 0, f"git grep failed ({r.returncode}): {r.stderr}"
    hits = r.stdout.strip().splitlines()
    shown = "\n".join(hits[:50]) + (f"\n... and {len(hits) - 50} more" if len(hits) > 50 else "")
    pytest.fail(f"{len(hits)} line(s) refer to a numbered session or issue; state the fact or "
                f"name the doc instead:\n{shown}")
