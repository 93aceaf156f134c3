"""CPU thread count for torch's intra-op pool (and the fused kernel's CPU threads, which follow it).

``configure_threads`` is called once at the start of a job (CLI or library API). A positive number
is used as given. ``None`` lets cagegs_ns choose: the CPUs this process may use (its CPU affinity,
capped by a cgroup CPU quota when there is one), less the share of them that other processes keep
busy right now (the larger of the 1-minute load average and the number of other runnable threads at
this instant, scaled from the whole machine to this process's CPUs), rounded, at least 1. When
``OMP_NUM_THREADS`` is set to a positive integer, ``None`` keeps it: the user chose already.

A count chosen by ``None`` is revised during long CPU loops (:func:`adapt_threads`, called by cage
learning every few steps) from the other runnable threads at that instant, so a job that starts
beside ours later is met too. A given count is never changed: results are bitwise reproducible at
a fixed count, and only there (the order of parallel sums depends on the count).

Why it matters: cage learning runs many small parallel regions a step, and each one waits for its
slowest thread. On cores that another process also uses, a thread that is switched out holds up
all the others, so two threads on two shared cores can be much slower than one
(``benchmarks/bench_contention.py`` measures it).

:class:`Background` runs one function in a thread of its own, for work that overlaps the job's
next stages (the report figure while the Gaussians are deformed and the run is written).
"""

from __future__ import annotations

import math
import os
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

import torch

_PROC = Path("/proc")
_CGROUP = Path("/sys/fs/cgroup")

_AUTO: dict[str, int] = {}
"""While the count in effect was chosen by ``configure_threads(None)``: its usable CPUs (``cpus``)."""
_LAST: list[ThreadChoice] = []


@dataclass(frozen=True)
class ThreadChoice:
    """A thread count and what it was chosen from."""

    threads: int
    """Intra-op threads to use."""
    cpus: int
    """CPUs this process may use (affinity, capped by the cgroup quota)."""
    busy: float | None
    """CPUs' worth of work of other processes on the machine (None: given explicitly, or unknown)."""
    reason: str
    """One line saying how the count was chosen."""


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup CPU quota, at least 1."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    quota = cgroup_cpu_quota()
    if quota is not None:
        cpus = min(cpus, max(1, int(quota)))
    return max(1, cpus)


def cgroup_cpu_quota(root: Path = _CGROUP) -> float | None:
    """CPUs' worth of time the cgroup quota allows (cgroup v2 ``cpu.max`` or v1 CFS), or None."""
    try:
        text = (root / "cpu.max").read_text().split()
        if len(text) >= 2 and text[0] != "max":
            return float(text[0]) / float(text[1])
        if text:
            return None
    except (OSError, ValueError, ZeroDivisionError):
        pass
    try:
        quota = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        if quota > 0 and period > 0:
            return quota / period
    except (OSError, ValueError):
        pass
    return None


def _own_running_threads() -> int:
    """Threads of this process in state R (running or runnable) right now."""
    count = 0
    try:
        for task in (_PROC / "self" / "task").iterdir():
            try:
                stat = (task / "stat").read_text()
            except OSError:
                continue
            if stat[stat.rfind(")") + 2 :].startswith("R"):
                count += 1
    except OSError:
        return 1
    return max(1, count)


def running_others(samples: int = 5, interval_s: float = 0.01) -> float | None:
    """Runnable threads of other processes at this instant (median of a few reads of /proc/loadavg,
    less this process's own running threads), or None where /proc has no such count."""
    values = []
    for i in range(samples):
        try:
            fields = (_PROC / "loadavg").read_text().split()
            running = int(fields[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return None
        values.append(max(0, running - _own_running_threads()))
        if i + 1 < samples:
            time.sleep(interval_s)
    return float(statistics.median(values))


def machine_busy() -> float | None:
    """CPUs' worth of work that other processes keep busy: the larger of the 1-minute load average
    and the other runnable threads right now (a job that just started shows in the second only)."""
    load = None
    if hasattr(os, "getloadavg"):
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = None
    now = running_others()
    known = [v for v in (load, now) if v is not None]
    return max(known) if known else None


def choose_threads(cpus: int, busy: float | None, machine_cpus: int | None = None) -> int:
    """Threads for ``cpus`` usable CPUs on a machine of ``machine_cpus`` CPUs that other processes keep
    ``busy`` CPUs' worth busy: the expected number of free usable CPUs, rounded, between 1 and ``cpus``.

    The load is the whole machine's, so it is scaled to this process's share of the CPUs.
    """
    cpus = max(1, int(cpus))
    if busy is None:
        return cpus
    total = max(cpus, int(machine_cpus or cpus))
    free = cpus * max(0.0, 1.0 - float(busy) / total)
    return int(min(cpus, max(1, math.floor(free + 0.5))))


def _env_threads() -> int | None:
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    try:
        number = int(value)
    except ValueError:
        return None
    return number if number >= 1 else None


def _check_count(threads: object) -> int:
    if isinstance(threads, bool) or not isinstance(threads, int):
        raise TypeError(f"threads must be a positive integer or None, got {threads!r}")
    if threads < 1:
        raise ValueError(f"threads must be at least 1, got {threads}")
    return threads


def thread_choice(threads: int | None = None) -> ThreadChoice:
    """The thread count ``configure_threads(threads)`` would set, and why (changes nothing).

    Args:
        threads: a positive count to use as given, or None to choose (see the module docstring).

    Raises:
        TypeError: ``threads`` is not an integer (or is a bool).
        ValueError: ``threads`` is below 1.
    """
    cpus = usable_cpus()
    if threads is not None:
        count = _check_count(threads)
        return ThreadChoice(count, cpus, None, f"{count} thread(s) as given")
    env = _env_threads()
    if env is not None:
        return ThreadChoice(env, cpus, None, f"{env} thread(s) from OMP_NUM_THREADS")
    busy = machine_busy()
    count = choose_threads(cpus, busy, os.cpu_count())
    if busy is None:
        return ThreadChoice(count, cpus, None, f"{count} thread(s): {cpus} usable CPU(s), load unknown")
    return ThreadChoice(
        count,
        cpus,
        busy,
        f"{count} thread(s): {cpus} usable CPU(s), other processes keep {busy:.1f} of "
        f"{os.cpu_count() or cpus} busy",
    )


def configure_threads(threads: int | None = None) -> int:
    """Sets torch's intra-op thread count and returns the count in effect.

    The fused MVC-Jacobian kernel's CPU threads follow torch's count, so this sets both.

    Args:
        threads: threads to use; ``None`` chooses from the usable CPUs and the current load (see the
            module docstring).

    Raises:
        TypeError: ``threads`` is not an integer (or is a bool).
        ValueError: ``threads`` is below 1.
    """
    choice = thread_choice(threads)
    if torch.get_num_threads() != choice.threads:
        torch.set_num_threads(choice.threads)
    _AUTO.clear()
    if threads is None and choice.busy is not None:
        _AUTO["cpus"] = choice.cpus
    _LAST[:] = [choice]
    return torch.get_num_threads()


def current_choice() -> ThreadChoice | None:
    """The choice the last :func:`configure_threads` call applied (for a job's report), or None."""
    return _LAST[0] if _LAST else None


def adapt_threads() -> int:
    """Re-chooses a count that ``configure_threads(None)`` chose, from the other runnable threads right
    now (the load average would count this job's own work), and returns the count in effect. A count
    given explicitly, or set outside :func:`configure_threads`, is left as it is.
    """
    cpus = _AUTO.get("cpus")
    if cpus is None:
        return torch.get_num_threads()
    others = running_others(samples=3, interval_s=0.002)
    if others is None:
        return torch.get_num_threads()
    count = choose_threads(cpus, others, os.cpu_count())
    if count != torch.get_num_threads():
        torch.set_num_threads(count)
    return count


T = TypeVar("T")


class Background(Generic[T]):
    """``fn()`` run in a daemon thread from construction on, so that it overlaps what the caller
    does next (the report figure while the Gaussians are deformed and the run is written).

    :meth:`result` waits for it and returns its value or raises its error in the caller's thread.
    ``fn`` should read only CPU data that nobody changes meanwhile.
    """

    def __init__(self, fn: Callable[[], T], name: str = "cagegs-background") -> None:
        self._fn = fn
        self._value: T | None = None
        self._error: BaseException | None = None
        self.seconds = 0.0
        """How long ``fn`` ran (set when it is done)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            self._value = self._fn()
        except BaseException as exc:  # handed to the caller by result()
            self._error = exc
        finally:
            self.seconds = time.perf_counter() - t0
            self._fn = None  # type: ignore[assignment]

    def result(self) -> T:
        """The value of ``fn()``, once it has returned.

        Raises:
            BaseException: whatever ``fn`` raised.
        """
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value  # type: ignore[return-value]
