"""Reading, editing and dumping nerfstudio run configs (config.yml).

A config.yml is a `TrainerConfig` dumped by `yaml.dump` with python object tags and YAML anchors.
It is only ever edited by loading it (`yaml.Loader`, as nerfstudio's `eval_setup` does), changing
the dataclasses and dumping it again (as `ExperimentConfig.save_config` does), never by text
substitution. nerfstudio is imported inside the functions, so importing this module is cheap;
:func:`edit_output_config` does the same edit on the YAML nodes and needs no nerfstudio at all.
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


def eval_setup_any_run(config_path: str | os.PathLike, test_mode: str = "inference") -> Any:
    """nerfstudio's ``eval_setup`` for our runs and stock splatfacto runs alike (see
    :func:`cagegs_ns.io.checkpoint.stock_checkpoints_loadable`); returns its
    ``(config, pipeline, checkpoint_path, step)``."""
    from nerfstudio.utils.eval_utils import eval_setup

    from cagegs_ns.io.checkpoint import stock_checkpoints_loadable

    with stock_checkpoints_loadable():
        return eval_setup(Path(config_path), test_mode=test_mode)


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


# ---------------------------------------------------------------------------------------------
# editing a config.yml at the YAML node level (no nerfstudio import)
# ---------------------------------------------------------------------------------------------

_PY = "tag:yaml.org,2002:python/"
_STR, _NULL = "tag:yaml.org,2002:str", "tag:yaml.org,2002:null"
_PATH_TAG = _PY + "object/apply:pathlib.PosixPath"
MODEL_CLASSES = {
    "splatfacto": (
        "nerfstudio.models.splatfacto.SplatfactoModelConfig",
        "nerfstudio.models.splatfacto.SplatfactoModel",
    ),
    "cagegs": ("cagegs_ns.ns.model.CageGSModelConfig", "cagegs_ns.ns.model.CageGSModel"),
}
"""Method name -> (model config class, model class), as the config.yml's python tags name them."""

CAGEGS_MODEL_FIELDS = (
    "show_cages",
    "slider_range",
    "slider_step",
    "rotate_sh",
    "slider_precision",
    "slider_cuda_graph",
    "edit_handle_size",
    "edit_state_file",
)
"""Fields `CageGSModelConfig` adds to `SplatfactoModelConfig` (dropped when a cagegs run is written
as plain splatfacto)."""

LEGACY_CAGEGS_MODEL_FIELDS = ("interpolation",)
"""Fields older cagegs configs carry that no model reads (λ is the checkpoint's `cage_lambda`);
dropped from every written config."""

_RESUME_FIELDS = ("load_dir", "load_step", "load_config", "load_checkpoint")


def _key_index(node: Any, key: str) -> int | None:
    for i, (k, _) in enumerate(node.value):
        if getattr(k, "value", None) == key:
            return i
    return None


def _get(node: Any, key: str) -> Any:
    i = _key_index(node, key)
    return None if i is None else node.value[i][1]


def _set(node: Any, key: str, value: Any) -> None:
    """Set mapping entry `key` to the node `value`, inserting it in sorted position (as `yaml.dump`)."""
    import yaml

    i = _key_index(node, key)
    if i is not None:
        node.value[i] = (node.value[i][0], value)
        return
    pos = next((j for j, (k, _) in enumerate(node.value) if str(k.value) > key), len(node.value))
    node.value.insert(pos, (yaml.ScalarNode(_STR, key), value))


def _drop(node: Any, key: str) -> None:
    i = _key_index(node, key)
    if i is not None:
        del node.value[i]


def _value_node(value: Any) -> Any:
    """The YAML node `yaml.dump` writes for a plain value (str, number, bool, None, tuple of those)."""
    import yaml

    if isinstance(value, tuple):
        items = [_value_node(v) for v in value]
        return yaml.SequenceNode(_PY + "tuple", items, flow_style=False if items else True)
    return yaml.representer.SafeRepresenter().represent_data(value)


def _path_node(path: Path) -> Any:
    import yaml

    parts = [yaml.ScalarNode(_STR, p) for p in Path(path).parts]
    return yaml.SequenceNode(_PATH_TAG, parts, flow_style=False if parts else True)


def _node_path(node: Any) -> Path | None:
    if node is None or node.tag == _NULL:
        return None
    if node.tag != _PATH_TAG:
        raise ValueError(f"expected a path in the config, found a {node.tag} node")
    return Path(*[p.value for p in node.value]) if node.value else Path()


def _make_data_absolute(node: Any) -> None:
    """`_absolute_data_path` on a path node, in place (so anchored copies change with it)."""
    path = _node_path(node)
    new = _absolute_data_path(path)
    if new is not None and new != path:
        node.value = _path_node(new).value
        node.flow_style = False


def compose_config(text: str) -> Any:
    """The YAML node tree of a config.yml (python tags kept as tags; nothing is constructed).

    libyaml's parser composes it where PyYAML was built with it (faster than the pure Python one;
    the same nodes)."""
    import yaml

    try:
        root = yaml.compose(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as e:
        raise ValueError(f"not a readable nerfstudio config.yml ({e})") from e
    if not isinstance(root, yaml.MappingNode) or not root.tag.endswith("TrainerConfig"):
        raise ValueError("not a nerfstudio config (top level is not a TrainerConfig)")
    return root


def config_model_node(root: Any) -> Any:
    """The `pipeline.model` mapping node of a composed config."""
    pipeline = _get(root, "pipeline")
    model = None if pipeline is None else _get(pipeline, "model")
    if model is None or not hasattr(model, "value") or not isinstance(model.value, list):
        raise ValueError("the config has no pipeline.model")
    return model


def edit_output_config(
    text: str | Any,
    output_dir: str | os.PathLike,
    experiment_name: str,
    method_name: str,
    timestamp: str,
    model_fields: dict[str, Any] | None = None,
) -> str:
    """`make_output_config` + `dump_config` on the YAML text, without importing nerfstudio.

    The config is composed into YAML nodes (python tags and anchors kept), the same fields are
    changed (output_dir, experiment_name, method_name, timestamp, the training-resume fields,
    absolute dataset paths) and the model config's class becomes the one of `method_name` (see
    :data:`MODEL_CLASSES`; :data:`CAGEGS_MODEL_FIELDS` are dropped for plain splatfacto).

    Args:
        text: the source config.yml, or its node tree from :func:`compose_config` (then edited in place).
        output_dir: root of the output runs.
        experiment_name: experiment folder name.
        method_name: "cagegs" or "splatfacto".
        timestamp: run folder name.
        model_fields: model config fields to set (e.g. ``{"rotate_sh": False}``).

    Returns:
        The new config.yml text (loads with nerfstudio's `yaml.Loader` as the edited `TrainerConfig`).

    Raises:
        ValueError: for another method name, a name with a path separator, or a text that is not a
            nerfstudio config.
    """
    import yaml

    if method_name not in MODEL_CLASSES:
        raise ValueError(f"method_name must be one of {tuple(MODEL_CLASSES)}, got {method_name!r}")
    for what, value in (("experiment_name", experiment_name), ("timestamp", timestamp)):
        if not value or "/" in value or "\\" in value or value in (".", ".."):
            raise ValueError(f"{what} must be a plain folder name, got {value!r}")
    root = compose_config(text) if isinstance(text, str) else text
    _set(root, "output_dir", _path_node(Path(output_dir).absolute()))
    for key, value in (
        ("experiment_name", experiment_name),
        ("method_name", method_name),
        ("timestamp", timestamp),
    ):
        _set(root, key, yaml.ScalarNode(_STR, value))
    for key in _RESUME_FIELDS:
        _set(root, key, yaml.ScalarNode(_NULL, "null"))
    if (data := _get(root, "data")) is not None and data.tag == _PATH_TAG:
        _make_data_absolute(data)
    datamanager = _get(_get(root, "pipeline"), "datamanager")
    if (
        datamanager is not None
        and (dm_data := _get(datamanager, "data")) is not None
        and dm_data.tag == _PATH_TAG
    ):
        _make_data_absolute(dm_data)
    model = config_model_node(root)
    if not model.tag.endswith(("SplatfactoModelConfig", "CageGSModelConfig")):
        raise ValueError(
            f"model config {model.tag.rpartition(':')[2] or 'unknown'} is not splatfacto-based; "
            "only splatfacto runs can be deformed"
        )
    config_cls, model_cls = MODEL_CLASSES[method_name]
    model.tag = _PY + "object:" + config_cls
    _set(model, "_target", yaml.ScalarNode(_PY + "name:" + model_cls, ""))
    for key in LEGACY_CAGEGS_MODEL_FIELDS + (CAGEGS_MODEL_FIELDS if method_name != "cagegs" else ()):
        _drop(model, key)
    for key, value in (model_fields or {}).items():
        _set(model, key, _value_node(value))
    return yaml.serialize(root, Dumper=yaml.SafeDumper)


def model_sh_degree(root: Any) -> int:
    """`pipeline.model.sh_degree` of a composed config (splatfacto's default 3 when absent)."""
    node = _get(config_model_node(root), "sh_degree")
    return 3 if node is None else int(node.value)
