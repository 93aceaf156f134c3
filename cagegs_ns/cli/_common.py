"""Shared command-line plumbing: one readable error line instead of a traceback."""

from __future__ import annotations

import traceback
from collections.abc import Callable

from rich.console import Console
from rich.markup import escape

from cagegs_ns.io.cache_dirs import keep_tool_caches_private

CONSOLE = Console(stderr=True)


def run_cli(fn: Callable[[], int | None], verbose: bool = False) -> int:
    """Runs ``fn``; known input errors become ``error: ...`` and exit code 2 (1 for others).

    Every command keeps other tools' caches out of the user's home first (``keep_tool_caches_private``).
    """
    keep_tool_caches_private()
    try:
        rc = fn()
        return int(rc or 0)
    except KeyboardInterrupt:
        CONSOLE.print("[red]interrupted[/red]")
        return 130
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as e:
        if verbose:
            traceback.print_exc()
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        CONSOLE.print(f"[bold red]error:[/bold red] {escape(msg)}", highlight=False, soft_wrap=True)
        return 2
    except Exception as e:  # noqa: BLE001 - last-resort line, full trace with --verbose
        if verbose:
            traceback.print_exc()
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        CONSOLE.print(
            f"[bold red]error:[/bold red] {type(e).__name__}: {escape(msg)} (run with --verbose for the traceback)",
            highlight=False,
            soft_wrap=True,
        )
        return 1
