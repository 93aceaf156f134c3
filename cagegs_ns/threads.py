"""CPU thread count for torch's intra-op pool.

``configure_threads`` is called once at the start of a job (CLI or library API). ``None`` leaves the
choice to cagegs_ns; a positive number is used as given.
"""

from __future__ import annotations

import torch


def configure_threads(threads: int | None = None) -> int:
    """Sets torch's intra-op thread count and returns the count in effect.

    Args:
        threads: threads to use; ``None`` keeps torch's current setting.
    """
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        torch.set_num_threads(int(threads))
    return torch.get_num_threads()
