"""The built-in example's source run: a real splatfacto run written by nerfstudio's own trainer.

`make_example_run` writes a small nerfstudio dataset of point-splat renders of procedural Gaussians
(`cagegs_ns.example`) and a splatfacto run holding them (config.yml + nerfstudio_models/step-*.ckpt
written by `Trainer.save_checkpoint`), on the CPU, without downloads and without writing anything
outside its own folders.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import warnings
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import torch

from cagegs_ns.example import SH_C0, make_procedural_splats, write_views_dataset
from cagegs_ns.types import GAUSS_PARAM_NAMES, Splats

__all__ = ["make_example_run", "splatfacto_example_config"]


class _LpipsNotBuilt(torch.nn.Module):
    """Stands in for splatfacto's LPIPS metric while the example's model is built: no weights, no
    download; the example never evaluates. A run loaded later builds its own LPIPS."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__()

    def forward(self, *args: object, **kwargs: object) -> torch.Tensor:
        raise RuntimeError("LPIPS is not available while the built-in example's source run is written")


@contextlib.contextmanager
def _quiet_nerfstudio_setup() -> Iterator[None]:
    """Build a splatfacto trainer in this process without LPIPS weights and without its console noise.

    Inside the block, torchmetrics' LPIPS class (which splatfacto builds and which downloads AlexNet
    weights through torch.hub) is replaced by `_LpipsNotBuilt`, nerfstudio's console and stdout are
    captured, and FutureWarnings are ignored; all is restored on exit. On an error the captured
    output is written to stderr before the error propagates.
    """
    import torchmetrics.image.lpip as tm_lpip
    from nerfstudio.utils.rich_utils import CONSOLE as NS_CONSOLE

    original = tm_lpip.LearnedPerceptualImagePatchSimilarity
    quiet = NS_CONSOLE.quiet
    captured = io.StringIO()
    tm_lpip.LearnedPerceptualImagePatchSimilarity = _LpipsNotBuilt
    NS_CONSOLE.quiet = True
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(captured):
            warnings.simplefilter("ignore", FutureWarning)
            yield
    except BaseException:
        sys.stderr.write(captured.getvalue())
        raise
    finally:
        tm_lpip.LearnedPerceptualImagePatchSimilarity = original
        NS_CONSOLE.quiet = quiet


def _import_nerfstudio_quietly() -> None:
    """Import the nerfstudio modules the example uses with their import-time FutureWarnings hidden."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        import nerfstudio.configs.method_configs  # noqa: F401
        import nerfstudio.engine.trainer  # noqa: F401
        import nerfstudio.utils.writer  # noqa: F401


def splatfacto_example_config(
    data_dir: Path, output_dir: Path, experiment_name: str, timestamp: str, sh_degree: int
):
    """nerfstudio's stock splatfacto `TrainerConfig` (a deep copy) set up for the example on the CPU."""
    from cagegs_ns.ns.config_io import stock_splatfacto_config

    config = stock_splatfacto_config(data_dir, sh_degree)
    config.machine.device_type = "cpu"
    config.output_dir = output_dir
    config.experiment_name = experiment_name
    config.timestamp = timestamp
    config.vis = "tensorboard"
    config.logging.local_writer.enable = False
    config.logging.profiler = "none"
    config.pipeline.datamanager.dataparser.load_3D_points = False  # the dataset has no point cloud
    return config


def make_example_run(
    root: str | os.PathLike,
    n: int = 2000,
    seed: int = 0,
    sh_degree: int = 3,
    experiment_name: str = "example",
    timestamp: str | None = None,
    step: int = 0,
    output_dir: str | os.PathLike | None = None,
    splats: Splats | None = None,
    like_trained: bool = False,
) -> Path:
    """Write a dataset and a splatfacto run in nerfstudio's stock format holding given Gaussians, on
    the CPU.

    Layout: `<root>/data/` (transforms.json, images/) and
    `<output_dir>/<experiment_name>/splatfacto/<timestamp>/` (config.yml, dataparser_transforms.json,
    nerfstudio_models/step-XXXXXXXXX.ckpt, a tensorboard events file), nerfstudio's own layout. The
    run is made by nerfstudio itself: the stock splatfacto config, `Trainer.setup()` on the CPU, the
    model's Gaussian parameters overwritten with the given splats, then
    `Trainer.save_checkpoint(step)`. No training iteration is run (that needs CUDA), so the honest
    step is 0 and the checkpoint holds no Adam state. Nothing is downloaded or written outside these
    folders: splatfacto's LPIPS metric is not built (the checkpoint has no LPIPS weights; nerfstudio
    loads it without them), and nerfstudio's console output is kept back.

    Args:
        root: folder of the dataset (created).
        n: number of Gaussians when `splats` is not given.
        seed: random seed of the Gaussians when `splats` is not given.
        sh_degree: 0..3, of the generated Gaussians (with `splats`: theirs).
        experiment_name: experiment folder name.
        timestamp: run folder name (default: now, as nerfstudio names it).
        step: step number of the checkpoint.
        output_dir: nerfstudio's output root (default `<root>/outputs`).
        splats: the Gaussians (default `make_procedural_splats(n, sh_degree, seed)`).
        like_trained: take one zero-gradient optimizer and scheduler step before saving, so the
            checkpoint holds Adam state and numpy learning rates as an `ns-train` checkpoint does
            (stock nerfstudio then needs `torch.load(weights_only=False)` for it: for tests of
            readers of trained runs).

    Returns:
        The run's config.yml path.
    """
    root = Path(root).absolute()
    if splats is None:
        splats = make_procedural_splats(n=n, sh_degree=sh_degree, seed=seed)
    sh_degree = splats.sh_degree
    data_dir = root / "data"
    write_views_dataset(data_dir, splats)
    if timestamp is None:
        timestamp = datetime.now().strftime("%Y-%m-%d_%H%M%S")
    runs = Path(output_dir).absolute() if output_dir is not None else root / "outputs"

    _import_nerfstudio_quietly()
    from nerfstudio.utils import writer

    with _quiet_nerfstudio_setup():
        config = splatfacto_example_config(data_dir, runs, experiment_name, timestamp, sh_degree)
        config.pipeline.model.num_random = max(splats.num, 16)  # only the initial (discarded) random cloud
        config.save_config()
        n_writers = len(writer.EVENT_WRITERS)
        trainer = config.setup(local_rank=0, world_size=1)
        try:
            trainer.setup()
            _write_gaussians(trainer, splats, like_trained)
            trainer.save_checkpoint(step)
            outputs = getattr(trainer.pipeline.datamanager, "train_dataparser_outputs", None)
            if outputs is not None:
                outputs.save_dataparser_transform(trainer.base_dir / "dataparser_transforms.json")
        finally:
            for w in writer.EVENT_WRITERS[n_writers:]:
                tb = getattr(w, "tb_writer", None)
                if tb is not None:
                    tb.close()
            del writer.EVENT_WRITERS[n_writers:]
    return config.get_base_dir() / "config.yml"


def _write_gaussians(trainer, splats: Splats, like_trained: bool) -> None:
    """Put `splats` into the trainer's splatfacto model (and, `like_trained`, step its optimizers once)."""
    model = trainer.pipeline.model
    values = splats.as_dict()
    if splats.sh_degree == 0:  # splatfacto sh_degree=0 stores logit RGB
        rgb = (values["features_dc"].double() * SH_C0 + 0.5).clamp(1e-6, 1 - 1e-6)
        values["features_dc"] = torch.logit(rgb).float()
    with torch.no_grad():
        for name in GAUSS_PARAM_NAMES:
            model.gauss_params[name].data = values[name].to(model.gauss_params[name].dtype).clone()
    if not like_trained:
        _plain_learning_rates(trainer)
        return
    for name in GAUSS_PARAM_NAMES:
        p = model.gauss_params[name]
        p.grad = torch.zeros_like(p)
        trainer.optimizers.optimizers[name].step()  # zero gradient: Adam leaves the values unchanged
        p.grad = None
    for scheduler in trainer.optimizers.schedulers.values():
        scheduler.step()  # the learning rates become numpy scalars, as in a trained run


def _plain_learning_rates(trainer) -> None:
    """Learning rates as Python floats: splatfacto's schedulers set numpy scalars (already at
    construction), which `torch.load(weights_only=True)`, stock nerfstudio's loader with today's
    torch, refuses."""
    import numpy as np

    def plain(v):
        return float(v) if isinstance(v, np.generic) else v

    for optimizer in trainer.optimizers.optimizers.values():
        for group in optimizer.param_groups:
            for key, value in list(group.items()):
                group[key] = plain(value)
    for scheduler in trainer.optimizers.schedulers.values():
        for key in ("base_lrs", "_last_lr"):
            if isinstance(getattr(scheduler, key, None), list):
                setattr(scheduler, key, [plain(v) for v in getattr(scheduler, key)])
