"""Shared command-line plumbing: one readable error line instead of a traceback."""

from __future__ import annotations

import atexit
import os
import sys
import threading
import traceback
from collections.abc import Callable
from typing import Any, NoReturn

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


def exit_now(rc: int, main: Any = None) -> NoReturn:
    """Ends a console command with exit code ``rc`` once its work is done: output flushed, the
    other non-daemon threads joined and the ``atexit`` handlers run, but without the interpreter's
    teardown of every module and object (about half a second once torch is imported), which
    nothing of the command needs (its files are written and closed).

    It exits the ordinary way (``sys.exit``) unless ``main`` (the entry point calling it) is what
    the program's ``__main__`` runs (a console script, ``python -m``), and never in an interactive
    session or under a tracer or profiler (coverage, cProfile), so that a host program lives on
    and tools still write their results.
    """
    hosted = (
        main is None
        or getattr(sys.modules.get("__main__"), "entrypoint", None) is not main
        or hasattr(sys, "ps1")
        or sys.flags.interactive
        or "IPython" in sys.modules
        or sys.gettrace() is not None
        or sys.getprofile() is not None
    )
    if hosted:
        sys.exit(rc)
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or broken pipe: nothing more to write
            pass
    os._exit(rc)
