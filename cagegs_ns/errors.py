"""Errors that the command-line tools report as one readable line (no traceback)."""

from __future__ import annotations


class CageGSError(ValueError):
    """A problem with the user's inputs or settings, explained in one line."""
