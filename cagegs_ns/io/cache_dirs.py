"""Where cagegs_ns keeps its own caches, and keeping other tools' caches out of the user's home.

Our caches (kernel builds, matplotlib's font list) live under ``$CAGEGS_CACHE`` (default
``~/.cache/cagegs_ns``). Nothing is written into other tools' caches or settings: matplotlib, which
the reports and nerfstudio import, would otherwise create ``~/.config/matplotlib`` and
``~/.cache/matplotlib``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def cache_root() -> Path:
    """``$CAGEGS_CACHE``, or ``~/.cache/cagegs_ns``."""
    return Path(os.environ.get("CAGEGS_CACHE") or Path.home() / ".cache" / "cagegs_ns")


def keep_tool_caches_private() -> None:
    """Give matplotlib a config folder of ours for this process (and its children), unless the user
    chose one (``MPLCONFIGDIR``) or matplotlib is already imported. Call it before importing it."""
    if "MPLCONFIGDIR" in os.environ or "matplotlib" in sys.modules:
        return
    os.environ["MPLCONFIGDIR"] = str(cache_root() / "matplotlib")
