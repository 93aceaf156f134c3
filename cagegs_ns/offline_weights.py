"""Offline stand-in for the AlexNet weights that splatfacto's LPIPS metric downloads, for test and
development machines without internet.

nerfstudio builds ``LearnedPerceptualImagePatchSimilarity`` with every splatfacto model, which
fetches ``alexnet-owt-7be5be79.pth`` through torch.hub. This module writes a randomly initialised
AlexNet state dict under ``<TORCH_HOME>/hub/checkpoints`` of a folder that must be named explicitly
(a private one, never a user's torch cache: torch.hub never re-checks a file it finds, so every
later LPIPS read from that folder would be meaningless). LPIPS values computed with it are
meaningless; nothing in cagegs_ns reports them. If a file is already there it is left untouched.
The built-in example does not need it.

Usage: ``python -m cagegs_ns.offline_weights PRIVATE_TORCH_HOME``
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"


def ensure_offline_alexnet(torch_home: str | os.PathLike) -> Path:
    """Create the AlexNet stub under the private folder ``torch_home`` if no file is there yet.

    Args:
        torch_home: a private TORCH_HOME (the stub goes to ``hub/checkpoints`` inside it).

    Returns:
        The weights file's path.

    Raises:
        ValueError: if ``torch_home`` is empty, or is this user's default torch cache and holds no
            weights file.
    """
    if not str(torch_home or ""):
        raise ValueError("ensure_offline_alexnet needs an explicit private TORCH_HOME folder")
    root = Path(torch_home).expanduser().absolute()
    target = root / "hub" / "checkpoints" / ALEXNET_FILE
    if target.exists() and target.stat().st_size > 0:
        return target
    if root == (Path.home() / ".cache" / "torch").absolute():
        raise ValueError(f"refusing to write an AlexNet stub into the user's torch cache {root}")
    import torch
    import torchvision

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".tmp")
    torch.save(torchvision.models.alexnet(weights=None).state_dict(), tmp)
    os.replace(tmp, target)
    return target


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m cagegs_ns.offline_weights PRIVATE_TORCH_HOME")
    ensure_offline_alexnet(sys.argv[1])
