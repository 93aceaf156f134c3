"""The environment of a test's child Python process: the repository first on ``PYTHONPATH``, then
whatever path the interpreter running the tests was given (where its packages may be installed)."""

from __future__ import annotations

import os

from conftest import REPO


def repo_env(**extra: str) -> dict[str, str]:
    """``os.environ`` with the repository prepended to ``PYTHONPATH`` and ``extra`` set."""
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path, **extra}
