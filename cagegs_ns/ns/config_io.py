"""Reading, editing and dumping nerfstudio run configs (config.yml).

A config.yml is a `TrainerConfig` dumped by `yaml.dump` with python object tags and YAML anchors.
It is only ever edited by loading it (`yaml.Loader`, as nerfstudio's `eval_setup` does), changing
the dataclasses and dumping it again (as `ExperimentConfig.save_config` does), never by text
substitution. nerfstudio is imported inside the functions, so importing this module is cheap.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


def load_trainer_config(path: str | os.PathLike) -> Any:
    """Load a nerfstudio run config and check that it is a splatfacto-based run.

    Args:
        path: the run's config.yml.

    Returns:
        The `TrainerConfig`.

    Raises:
        FileNotFoundError: if `path` does not exist.
        ValueError: if the file is not a nerfstudio config, or its model config is not a
            `SplatfactoModelConfig` (subclass).
    """
    import yaml
    from nerfstudio.engine.trainer import TrainerConfig
    from nerfstudio.models.splatfacto import SplatfactoModelConfig

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config {path} does not exist")
    try:
        cfg = yaml.load(path.read_text(encoding="utf-8"), Loader=yaml.Loader)
    except (yaml.YAMLError, UnicodeDecodeError, ImportError, AttributeError, TypeError) as e:
        raise ValueError(f"{path}: not a readable nerfstudio config.yml ({type(e).__name__}: {e})") from e
    if not isinstance(cfg, TrainerConfig):
        raise ValueError(
            f"{path}: not a nerfstudio config (top level is {type(cfg).__name__}, not TrainerConfig)"
        )
    model = getattr(getattr(cfg, "pipeline", None), "model", None)
    if not isinstance(model, SplatfactoModelConfig):
        raise ValueError(
            f"{path}: method {cfg.method_name!r} is not splatfacto-based "
            f"(model config {type(model).__name__}); only splatfacto runs can be deformed"
        )
    return cfg


def swap_model_config(model_cfg: Any, model_config_cls: type) -> Any:
    """A `model_config_cls` instance carrying every field value of `model_cfg` that the class has.

    `_target` keeps the new class's default (so the new model class is instantiated); fields of
    `model_cfg` unknown to the new class are dropped (logged).
    """
    new_fields = {f.name for f in dataclasses.fields(model_config_cls) if f.init}
    old = {f.name: getattr(model_cfg, f.name) for f in dataclasses.fields(model_cfg) if f.init}
    values = {k: copy.deepcopy(v) for k, v in old.items() if k in new_fields and k != "_target"}
    dropped = sorted(set(old) - new_fields)
    if dropped:
        logger.info("model config fields not in %s dropped: %s", model_config_cls.__name__, dropped)
    return model_config_cls(**values)


def _absolute_data_path(p: Path | None) -> Path | None:
    """Relative dataset paths were relative to the training cwd: resolve them when they exist here."""
    if p is None or Path(p).is_absolute():
        return p
    return Path(p).resolve() if Path(p).exists() else p


def _is_registered_method(method_name: str) -> bool:
    """Whether nerfstudio knows `method_name`. "splatfacto" is built in and "cagegs" is checked in
    this package's entry points, which skips importing every method nerfstudio ships (seconds);
    other names are looked up in nerfstudio's full method list."""
    if method_name == "splatfacto":
        return True
    from importlib.metadata import entry_points

    if method_name in {ep.name for ep in entry_points(group="nerfstudio.method_configs")}:
        return True
    from nerfstudio.configs.method_configs import all_methods

    return method_name in all_methods


def make_output_config(
    source_cfg: Any,
    output_dir: str | os.PathLike,
    experiment_name: str,
    method_name: str,
    timestamp: str,
    model_config_cls: type | None = None,
) -> Any:
    """A copy of `source_cfg` pointing at a new run `<output_dir>/<experiment_name>/<method_name>/<timestamp>`.

    Sets output_dir (absolute), experiment_name, method_name and timestamp, so that `eval_setup`
    finds the new checkpoint in that run's nerfstudio_models/; clears the training-resume fields
    (load_dir, load_step, load_config, load_checkpoint); makes relative dataset paths absolute when
    they exist from the current folder; optionally swaps `pipeline.model` for a `model_config_cls`
    instance with the same field values.

    Args:
        source_cfg: the source `TrainerConfig` (not modified).
        output_dir: root of the output runs.
        experiment_name: experiment folder name.
        method_name: a method registered with nerfstudio ("cagegs", "splatfacto", ...).
        timestamp: run folder name.
        model_config_cls: optional `SplatfactoModelConfig` subclass for the new model config.

    Returns:
        The new `TrainerConfig`.

    Raises:
        ValueError: if `method_name` is not a registered nerfstudio method, or a name is empty or
            contains a path separator.
    """
    for what, value in (
        ("experiment_name", experiment_name),
        ("method_name", method_name),
        ("timestamp", timestamp),
    ):
        if not value or "/" in value or "\\" in value or value in (".", ".."):
            raise ValueError(f"{what} must be a plain folder name, got {value!r}")
    if not _is_registered_method(method_name):
        from nerfstudio.configs.method_configs import all_methods

        raise ValueError(
            f"method {method_name!r} is not registered with nerfstudio (eval_setup looks it up); "
            f"known splatfacto-like methods: {sorted(m for m in all_methods if 'splat' in m or 'cage' in m)}"
        )
    cfg = copy.deepcopy(source_cfg)
    cfg.output_dir = Path(output_dir).absolute()
    cfg.experiment_name = experiment_name
    cfg.method_name = method_name
    cfg.timestamp = timestamp
    cfg.load_dir = None
    cfg.load_step = None
    cfg.load_config = None
    cfg.load_checkpoint = None
    cfg.data = _absolute_data_path(cfg.data)
    dm = cfg.pipeline.datamanager
    if getattr(dm, "data", None) is not None:
        dm.data = _absolute_data_path(dm.data)
    if model_config_cls is not None and type(cfg.pipeline.model) is not model_config_cls:
        cfg.pipeline.model = swap_model_config(cfg.pipeline.model, model_config_cls)
    return cfg


def dump_config(cfg: Any) -> str:
    """The config.yml text of a `TrainerConfig`, exactly as nerfstudio's `save_config` writes it."""
    import yaml

    return yaml.dump(cfg)


def stock_splatfacto_config(data_dir: Path, sh_degree: int) -> Any:
    """nerfstudio's stock splatfacto ``TrainerConfig`` (a deep copy) reading ``data_dir`` in the identity
    frame (no re-orientation, centring or auto scale), with the given SH degree."""
    from nerfstudio.configs.method_configs import method_configs

    cfg = copy.deepcopy(method_configs["splatfacto"])
    cfg.data = data_dir
    cfg.pipeline.datamanager.data = data_dir
    dp = cfg.pipeline.datamanager.dataparser
    dp.orientation_method = "none"
    dp.center_method = "none"
    dp.auto_scale_poses = False
    cfg.pipeline.model.sh_degree = sh_degree
    return cfg
