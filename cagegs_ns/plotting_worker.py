"""The report PNGs drawn in a plotting process of their own, so that matplotlib's import and drawing
hold that process's interpreter lock, not the job's: a thread of the job that waits for a figure
then only waits on a pipe, while the job's main thread goes on.

A job opens the process at its start (:func:`plotting_process`), so that its interpreter and the
matplotlib import overlap the job's first stages; the process draws every figure of the job and is
closed when the job ends (and when the job's process exits or is interrupted: it also ends by itself
once its input is closed). Nested :func:`plotting_process` blocks share one process, so a caller that
runs many jobs keeps one open around them all.

:func:`draw_png` sends a drawing (a picklable function of plain arrays that returns PNG bytes, from
:mod:`cagegs_ns.drawings`) to the process and returns its bytes. The process imports only the
drawing modules, numpy and matplotlib, not the package's top (nor torch). The drawing is done in the
calling process instead, giving the same bytes, when no process is open, when it could not start or
has died, and when the drawing failed there (so that its error is raised in the caller as usual).

The process gets the caller's environment with matplotlib's config folder made private
(:func:`cagegs_ns.io.cache_dirs.keep_tool_caches_private`) and one CPU thread for numpy's libraries.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

_HEADER = struct.Struct("<Q")
_PACKAGE_DIR = Path(__file__).resolve().parent

NICENESS = 10
"""Added to the plotting process's niceness (POSIX): on a CPU whose cores the job's threads fill, the
drawing takes the time they leave instead of slowing them."""

# The child's program: the package's folder as a namespace whose top (``__init__``, which imports torch)
# is not run, and not the current folder first on the import path.
_BOOT = (
    "import sys, types\n"
    "if sys.path and sys.path[0] in ('', '.'):\n"
    "    del sys.path[0]\n"
    "package = types.ModuleType('cagegs_ns')\n"
    "package.__path__ = [sys.argv[1]]\n"
    "sys.modules['cagegs_ns'] = package\n"
    "from cagegs_ns.plotting_worker import serve\n"
    "serve()\n"
)


def _read_exact(stream, size: int) -> bytes:
    data = bytearray()
    while len(data) < size:
        chunk = stream.read(size - len(data))
        if not chunk:
            raise EOFError("the plotting process's pipe closed")
        data += chunk
    return bytes(data)


def _send(stream, obj: object) -> None:
    _send_pickled(stream, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _send_pickled(stream, data: bytes) -> None:
    stream.write(_HEADER.pack(len(data)))
    stream.write(data)
    stream.flush()


def _receive_pickled(stream) -> bytes:
    (size,) = _HEADER.unpack(_read_exact(stream, _HEADER.size))
    return _read_exact(stream, size)


def _receive(stream) -> object:
    return pickle.loads(_receive_pickled(stream))


def serve() -> None:
    """The plotting process's loop: loads matplotlib, then draws each function read from stdin and
    answers ``("png", bytes)`` or ``("error", text)`` on stdout, until stdin closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the job's to handle; it closes us
    try:  # the job's own threads come first where cores are few; this one draws in what they leave
        os.nice(NICENESS)
    except (AttributeError, OSError):
        pass
    requests, answers = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a stray print must not corrupt the answers
    try:
        from cagegs_ns.plotting import _import_and_warm

        _import_and_warm()
    except Exception:  # noqa: BLE001 (the drawings report it, or fall back)
        pass
    while True:
        try:
            data = _receive_pickled(requests)
        except EOFError:
            return
        try:
            answer: tuple[str, object] = ("png", pickle.loads(data)())
        except Exception as exc:  # noqa: BLE001 (the caller draws again itself and raises)
            answer = ("error", f"{type(exc).__name__}: {exc}")
        del data
        try:
            _send(answers, answer)
        except (BrokenPipeError, OSError):
            return


class PlotProcess:
    """One plotting process; :meth:`draw` sends it a drawing and waits for the PNG bytes."""

    def __init__(self) -> None:
        from cagegs_ns.io.cache_dirs import keep_tool_caches_private

        keep_tool_caches_private()
        env = dict(os.environ)
        env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        self._lock = threading.Lock()
        self.owner = os.getpid()
        """The process that started it."""
        self._proc: subprocess.Popen | None = subprocess.Popen(
            [sys.executable, "-c", _BOOT, str(_PACKAGE_DIR)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            env=env,
            close_fds=True,
        )

    @property
    def alive(self) -> bool:
        """Whether the process runs and has not failed."""
        return self._proc is not None and self._proc.poll() is None

    def draw(self, drawing: Callable[[], bytes]) -> bytes | None:
        """The PNG bytes the process draws from ``drawing``, or None where it could not (it failed,
        the drawing cannot be pickled, or the process is gone; a process whose pipe broke is closed)."""
        try:
            data = pickle.dumps(drawing, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PickleError, TypeError, AttributeError, RecursionError):
            return None
        with self._lock:  # one drawing at a time on the pipe
            proc = self._proc
            if proc is None or proc.poll() is not None:
                return None
            try:
                _send_pickled(proc.stdin, data)
                kind, value = _receive(proc.stdout)
            except (OSError, EOFError, pickle.PickleError, ValueError, TypeError, AttributeError):
                self._close_locked()
                return None
        return value if kind == "png" and isinstance(value, bytes) else None

    def close(self, kill: bool = False) -> None:
        """Ends the process once a drawing under way is done, or at once with ``kill`` (that drawing
        is then made in its caller's process)."""
        proc = self._proc
        if kill and proc is not None:  # at once, even while a drawing holds the pipe
            try:
                proc.kill()
            except OSError:
                pass
        with self._lock:
            self._close_locked()

    def _close_locked(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:  # no drawing is under way (we hold the pipe): nothing of the process is left to wait for
            proc.kill()
        except OSError:
            pass
        proc.wait()
        for stream in (proc.stdin, proc.stdout):
            try:
                stream.close()
            except OSError:  # its input's buffer could not be flushed: the process is gone anyway
                pass


_OPEN: list[PlotProcess] = []
_USERS = [0]
_GUARD = threading.Lock()
_KEPT: list[contextlib.AbstractContextManager] = []


def _current() -> PlotProcess | None:
    """The open process of this process (one that a forked parent opened is not ours)."""
    proc = _OPEN[0] if _OPEN else None
    return proc if proc is not None and proc.owner == os.getpid() else None


@contextlib.contextmanager
def plotting_process(enabled: bool = True) -> Iterator[PlotProcess | None]:
    """A plotting process for the figures drawn in this block (:func:`draw_png`), started now unless
    an enclosing block opened one; the outermost block closes it (killed when the block ends by an
    error or Ctrl-C). With ``enabled`` False nothing is started. A process that cannot start leaves
    the drawings to the calling process."""
    if not enabled:
        yield None
        return
    with _GUARD:
        if _OPEN and _current() is None:  # inherited through a fork: the parent's to close
            _OPEN.clear()
            _USERS[0] = 0
        if not _OPEN:
            try:
                _OPEN.append(PlotProcess())
            except OSError:
                pass
        _USERS[0] += 1
        proc = _current()
    failed = True
    try:
        yield proc
        failed = False
    finally:
        with _GUARD:
            _USERS[0] -= 1
            last = _USERS[0] == 0
            closing = _OPEN.pop() if last and _current() is not None else None
        if closing is not None:
            closing.close(kill=failed)


def plotting_process_open() -> bool:
    """Whether this process has a plotting process open that runs (:func:`plotting_process`)."""
    proc = _current()
    return proc is not None and proc.alive


def keep_plotting_process() -> None:
    """Opens a plotting process that stays open until this process exits, so that the many jobs of a
    batch worker share one (each job's own :func:`plotting_process` block then finds it open). Does
    nothing when one is kept already."""
    if _KEPT and _current() is not None:
        return
    _KEPT.clear()
    block = plotting_process()
    block.__enter__()
    _KEPT.append(block)
    atexit.register(block.__exit__, None, None, None)


def draw_png(drawing: Callable[[], bytes]) -> bytes:
    """``drawing()``'s PNG bytes, drawn in the open plotting process when there is one, else (or when
    it could not) in this process.

    Raises:
        Exception: whatever ``drawing`` raises (drawn again here after it failed in the process).
    """
    proc = _current()
    if proc is not None:
        png = proc.draw(drawing)
        if png is not None:
            return png
    return drawing()
