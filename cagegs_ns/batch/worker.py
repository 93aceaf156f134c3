"""What a warm worker process does for each job: :func:`execute` runs it through
:func:`cagegs_ns.job.run` with the process's :class:`SourceCache`, its output sent to the job's log.

This module imports nothing heavy at the top, so that a worker can set its environment (the GPU it
sees) before torch starts.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from cagegs_ns.batch.summary import JobResult


class SourceCache:
    """The last few sources a process loaded (:func:`cagegs_ns.job.load_source`), so that the jobs
    of one source load it once. An entry is keyed by the source file (or the run's latest
    checkpoint) with its size and modification time, so a changed file is read again."""

    def __init__(self, size: int = 2) -> None:
        self.size = size
        self._items: OrderedDict[tuple, Any] = OrderedDict()
        self.last_hit = False

    @staticmethod
    def _key(source: Any) -> tuple:
        if source.ply is not None:
            path = Path(source.ply).resolve()
        else:
            from cagegs_ns.io.checkpoint import find_latest_checkpoint

            path = Path(find_latest_checkpoint(source.config)).resolve()
        st = path.stat()
        config = None if source.config is None else str(Path(source.config).resolve())
        return (str(path), config, st.st_size, st.st_mtime_ns)

    def load(self, source: Any) -> Any:
        """The :class:`cagegs_ns.job.SourceResult` of ``source`` (read on a miss)."""
        from cagegs_ns.job import load_source

        key = self._key(source)
        self.last_hit = key in self._items
        if self.last_hit:
            self._items.move_to_end(key)
            return self._items[key]
        result = load_source(source)
        self._items[key] = result
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return result


CACHE = SourceCache()
"""The worker process's source cache."""


@contextlib.contextmanager
def output_to(log: Path | None) -> Iterator[None]:
    """Sends the process's stdout and stderr (Python's and the file descriptors', so compilers and
    native code too) to ``log`` (appended) for the block; nothing changes with None."""
    if log is None:
        yield
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        for stream in (sys.stdout, sys.stderr):  # a log one can follow while the job runs
            with contextlib.suppress(AttributeError, ValueError, OSError):
                stream.reconfigure(line_buffering=True)
        yield
    finally:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                stream.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (*saved, fd):
            os.close(f)


def _chamfer(report: dict[str, Any]) -> tuple[float | None, float | None]:
    learning = report.get("learning") or {}
    before, after = learning.get("chamfer_before"), learning.get("chamfer_after")
    return (
        None if before is None else float(before),
        None if after is None else float(after),
    )


def execute(spec: Any, worker: str, log_dir: Path | None = None) -> JobResult:
    """Runs one job of a batch (a :class:`cagegs_ns.batch.jobs.BatchJob`) in this process.

    The job's output goes to ``<log_dir>/<name>.log``. A .ply source's result is assembled in a
    hidden folder and renamed into place (a run source's run is written atomically by the run
    writer), so an interrupted job leaves nothing behind. An exception of the job becomes a failed
    result (its traceback in the log); KeyboardInterrupt goes through.
    """
    from cagegs_ns.io.atomic import atomic_directory
    from cagegs_ns.job import run
    from cagegs_ns.plotting_worker import keep_plotting_process

    if spec.job.output.report_png:  # one plotting process serves this worker's jobs
        keep_plotting_process()

    log = None if log_dir is None else Path(log_dir) / f"{spec.name}.log"
    t0 = time.perf_counter()
    result = JobResult(spec.name, spec.label, "failed", worker=worker, log=None if log is None else str(log))
    with output_to(log):
        print(f"== {spec.name} ({spec.label}) on {worker}, job hash {spec.hash}", flush=True)
        try:
            extra = spec.report_entry()
            if spec.ply_source:
                with atomic_directory(spec.out_dir) as tmp:
                    output = replace(spec.job.output, output_ply=tmp / f"{spec.name}.ply")
                    outcome = run(replace(spec.job, output=output), load=CACHE.load, report_extra=extra)
                    report = tmp / spec.report_path.name  # it names the folder it will have
                    report.write_text(report.read_text(encoding="utf-8").replace(str(tmp), str(spec.out_dir)))
            else:
                outcome = run(spec.job, load=CACHE.load, report_extra=extra)
        except Exception as e:  # noqa: BLE001 - the job's failure, recorded; the worker goes on
            traceback.print_exc()
            msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
            result.error = f"{type(e).__name__}: {msg}" if msg else type(e).__name__
            result.seconds = time.perf_counter() - t0
            return result
    report = outcome.report
    result.status = "done"
    result.path = str(spec.result_path)
    result.chamfer_before, result.chamfer_after = _chamfer(report)
    result.warnings = [str(w) for w in report.get("warnings", [])]
    result.timings = {k: float(v) for k, v in outcome.timings.items()}
    result.source_cached = CACHE.last_hit
    result.seconds = time.perf_counter() - t0
    return result


def finished_result(spec: Any) -> JobResult:
    """The result of a job found finished (skipped), read from its report."""
    import json

    result = JobResult(spec.name, spec.label, "skipped", path=str(spec.result_path))
    try:
        report = json.loads(spec.report_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return result
    result.chamfer_before, result.chamfer_after = _chamfer(report)
    result.warnings = [str(w) for w in report.get("warnings", [])]
    return result
