"""Errors that the command-line tools report as one readable line (no traceback)."""

from __future__ import annotations


class CageGSError(ValueError):
    """A problem with the user's inputs or settings, explained in one line."""


class NotAvailableYet(CageGSError):
    """A flag whose feature has not landed yet."""

    def __init__(self, flag: str, what: str) -> None:
        super().__init__(f"{flag} is not available yet: {what}")
