"""Offline stand-in for the AlexNet weights that splatfacto's LPIPS metric downloads.

nerfstudio builds ``LearnedPerceptualImagePatchSimilarity`` with every splatfacto model, which
fetches ``alexnet-owt-7be5be79.pth`` through torch.hub. On a machine without internet this module
writes a randomly initialised AlexNet state dict under ``$TORCH_HOME/hub/checkpoints`` so models
can be built. LPIPS values computed with it are meaningless; nothing in cagegs_ns reports them.
If real weights are already there they are left untouched.

Usage: ``python -m cagegs_ns.offline_weights [TORCH_HOME]``
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"


def ensure_offline_alexnet(torch_home: str | os.PathLike | None = None) -> Path:
    """Create the AlexNet stub under ``torch_home`` if no file is there yet; returns its path."""
    root = Path(torch_home or os.environ.get("TORCH_HOME") or Path.home() / ".cache" / "torch")
    target = root / "hub" / "checkpoints" / ALEXNET_FILE
    if target.exists() and target.stat().st_size > 0:
        return target
    import torch
    import torchvision

    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".tmp")
    torch.save(torchvision.models.alexnet(weights=None).state_dict(), tmp)
    os.replace(tmp, target)
    return target


if __name__ == "__main__":
    ensure_offline_alexnet(sys.argv[1] if len(sys.argv) > 1 else None)
