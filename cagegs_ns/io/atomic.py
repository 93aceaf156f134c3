"""Atomic file and directory writes.

A file is written to a temporary file in the same folder and moved into place with `os.replace`, so a
reader never sees half a file. A run directory is assembled in a hidden temporary folder next to its
final place (`.<name>.tmp-XXXX`) and renamed into place at the end; on any exception the temporary
folder, and the parent folders this module created for it, are removed, so a failed write leaves
nothing behind.

What is written gets the permissions a plain `open` or `mkdir` would give under the process's umask
(a file that is replaced keeps its mode), not the private 0600/0700 of temporary files.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def current_umask() -> int:
    """The process's umask, read without changing it where the system allows (Linux /proc)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: read by setting and restoring it
    os.umask(mask)
    return mask


def _mode_for(final: Path, default: int) -> int:
    """Mode a new file (default 0o666) or folder (0o777) gets under the umask; an existing one keeps its mode."""
    try:
        return final.stat().st_mode & 0o7777
    except OSError:
        return default & ~current_umask()


def _fsync_dir(folder: Path) -> None:
    """Best-effort fsync of a folder entry (makes the rename durable on POSIX)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path`; move it onto `path` when the block succeeds.

    For writers that want a file name (e.g. `torch.save`, `trimesh.export`). The temporary file is
    removed if the block raises.

    Args:
        path: final file path. Its folder must exist.

    Yields:
        An (empty, existing) temporary file path in the same folder to write to.
    """
    final = Path(path)
    if not final.parent.is_dir():
        raise FileNotFoundError(f"cannot write {final}: folder {final.parent} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, _mode_for(final, 0o666))
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", **kwargs: Any) -> Iterator[IO]:
    """Open a temporary file next to `path` for writing; on success fsync it and move it onto `path`.

    Args:
        path: final file path. Its folder must exist.
        mode: a write mode for `open` ("w", "wb", "wt").
        **kwargs: passed to `open` (e.g. encoding).

    Yields:
        The open file object.
    """
    if not any(c in mode for c in "wx"):
        raise ValueError(f"atomic_open needs a write mode, got {mode!r}")
    mode = mode.replace("x", "w")
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` to `path` atomically; returns the path."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write `text` to `path` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def _missing_parents(folder: Path) -> list[Path]:
    """Folders from `folder` upwards that do not exist yet, deepest first."""
    missing = []
    p = folder
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    return missing


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """Build a directory in a temporary folder and rename it to `path` when the block succeeds.

    The temporary folder is `<parent>/.<name>.tmp-XXXX`. Missing parent folders are created; if the
    block raises, the temporary folder and the parents created here (when left empty) are removed.

    Args:
        path: final directory; must not exist.

    Yields:
        The temporary directory to write into.

    Raises:
        ValueError: if `path` already exists (checked before and after the block).
    """
    final = Path(path).absolute()
    if final.exists():
        raise ValueError(f"output directory {final} already exists; refusing to overwrite it")
    created = _missing_parents(final.parent)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        os.chmod(tmp, 0o777 & ~current_umask())
        yield tmp
        if final.exists():
            raise ValueError(f"output directory {final} appeared while writing; refusing to overwrite it")
        os.rename(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for folder in created:  # deepest first
            try:
                folder.rmdir()
            except OSError:
                break
        raise
