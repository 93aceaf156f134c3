"""Machine description shared by the benchmark scripts (they run as ``python benchmarks/X.py``)."""

from __future__ import annotations

import os
import platform
import re
from pathlib import Path

import torch


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, else what ``platform`` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> list[float] | None:
    """1 / 5 / 15-minute load averages, or None where the OS has none."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def machine_info(device: torch.device | str) -> dict:
    """CPU, threads, versions and load of this machine, plus the GPU and CUDA version on CUDA."""
    device = torch.device(device)
    info = {
        "cpu_model": cpu_model(),
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_average_1_5_15min": load_average(),
    }
    if device.type == "cuda" and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    return info


def machine_slug(device: torch.device | str) -> str:
    """The GPU's name (CUDA) or ``cpu-<model>``, lower case with dashes, for result file names."""
    device = torch.device(device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu-{cpu_model()}"
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def portable_command(argv: list[str] | str) -> str:
    """A command line as a result file records it: the interpreter as ``python``, paths inside the
    repository relative to it, temporary folders as ``TMP``, so it names no folder of the machine
    that ran it."""
    import shlex
    import sys
    import tempfile

    text = argv if isinstance(argv, str) else shlex.join(argv)
    repo = str(Path(__file__).resolve().parents[1])
    text = re.sub(r"\S*/(?:\.venv|venv)/bin/(python3?|ns-[\w-]+)\b", r"\1", text)
    text = text.replace(sys.executable, "python").replace(repo + "/", "").replace(repo, ".")
    text = re.sub(r"(?<!\S)/\S*/(benchmarks/\S+)", r"\1", text)  # the same scripts in another checkout
    return re.sub(re.escape(tempfile.gettempdir()) + r"/[\w.-]+", "TMP", text)
