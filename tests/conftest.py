"""Shared fixtures: an offline TORCH_HOME, the shared data folder, and one procedural example run in
splatfacto's stock format."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
"""The repository root (tests import it: `from conftest import REPO`)."""
SHARED = REPO.parent / "shared"
"""The shared folder beside the repository (data, hooks); it may be absent."""
ALEXNET = Path("hub") / "checkpoints" / "alexnet-owt-7be5be79.pth"


def private_home_env(tmp_path: Path) -> tuple[dict[str, str], Path, Path]:
    """(environment, home, cache) for a child process whose HOME is an empty folder and whose
    CAGEGS_CACHE is another one, with no matplotlib or XDG folder chosen: what it writes shows."""
    home, cache = tmp_path / "home", tmp_path / "cache"
    home.mkdir()
    env = {
        k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CACHE_HOME", "XDG_CONFIG_HOME")
    }
    env.update(HOME=str(home), CAGEGS_CACHE=str(cache))
    return env, home, cache


def _has_alexnet(home: Path | str | None) -> bool:
    return bool(home) and (Path(home) / ALEXNET).is_file()


@pytest.fixture(scope="session", autouse=True)
def torch_home(tmp_path_factory) -> Path:
    """A TORCH_HOME where splatfacto's LPIPS finds AlexNet weights (set in os.environ, so subprocesses
    inherit it). An existing one with weights is kept (TORCH_HOME, the repo's .cache/torch_home made by
    scripts/setup.sh, or ~/.cache/torch); otherwise a temporary folder, filled with a random-weight stub
    only when a test needs it (`alexnet_stub`)."""
    for cand in (
        os.environ.get("TORCH_HOME"),
        REPO / ".cache" / "torch_home",
        Path.home() / ".cache" / "torch",
    ):
        if _has_alexnet(cand):
            os.environ["TORCH_HOME"] = str(cand)
            return Path(cand)
    home = tmp_path_factory.mktemp("torch_home")
    os.environ["TORCH_HOME"] = str(home)
    return home


@pytest.fixture(scope="session", autouse=True)
def native_cache(tmp_path_factory) -> Path:
    """Builds of the fused MVC-Jacobian kernel go to a per-session folder (CAGEGS_CACHE, inherited by
    subprocesses), so every test session builds it from the source it tests."""
    path = tmp_path_factory.mktemp("cagegs_cache")
    os.environ["CAGEGS_CACHE"] = str(path)
    return path


@pytest.fixture(scope="session")
def alexnet_stub(torch_home: Path) -> Path:
    """Make sure the AlexNet weights file exists under TORCH_HOME (writes the offline stub if not)."""
    from cagegs_ns.offline_weights import ensure_offline_alexnet

    home = Path(os.environ.get("TORCH_HOME", torch_home))
    return ensure_offline_alexnet(home)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared data folder (`../shared/data` next to the repo); skips when it is absent."""
    path = SHARED / "data"
    if not path.is_dir():
        pytest.skip(f"shared data folder {path} is not available")
    return path


@pytest.fixture(scope="session")
def example_run(tmp_path_factory, alexnet_stub) -> Path:
    """config.yml of an untrained splatfacto run in nerfstudio's stock format: 2,000 procedural
    Gaussians (SH degree 3), not a trained model.

    Written once per session by `cagegs_ns.ns.example_run.make_example_run`: nerfstudio sets up a
    stock splatfacto model, the procedural Gaussians replace its parameters, one zero-gradient
    optimizer step gives the checkpoint Adam state and numpy learning rates as `ns-train` writes
    them, and it is saved labelled step 29999 (no training step is run). Writing it needs no AlexNet
    weights; `alexnet_stub` is for the tests that build models from it. Tests must not modify it.
    """
    pytest.importorskip("nerfstudio")
    from cagegs_ns.ns.example_run import make_example_run

    return make_example_run(
        tmp_path_factory.mktemp("example"),
        n=2000,
        seed=0,
        sh_degree=3,
        timestamp="2000-01-01_000000",
        step=29999,
        like_trained=True,
    )


@pytest.fixture(params=["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def device(request) -> torch.device:
    """Runs a test body on the CPU and, when one is present, on CUDA (skipped otherwise)."""
    if request.param == "cuda" and not torch.cuda.is_available():
        pytest.skip("CUDA not available")
    return torch.device(request.param)
