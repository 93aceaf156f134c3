"""Read a nerfstudio config.yml as plain data, without importing nerfstudio.

nerfstudio dumps its configs with python object tags (``!!python/object:...``). Constructing
them needs nerfstudio (a slow import). For validating inputs and reading a few fields we
only need the data, so this loader turns every python tag into a plain dict (with the tag kept
under ``__tag__``). Writing configs goes through :mod:`cagegs_ns.ns.config_io` instead.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from cagegs_ns.errors import CageGSError


class _TolerantLoader(yaml.SafeLoader):
    pass


def _construct_any(loader: yaml.Loader, tag_suffix: str, node: yaml.Node) -> Any:
    if isinstance(node, yaml.MappingNode):
        data = loader.construct_mapping(node, deep=True)
        out = {str(k): v for k, v in data.items()}
        out["__tag__"] = tag_suffix
        return out
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_TolerantLoader.add_multi_constructor("tag:yaml.org,2002:python/", _construct_any)
_TolerantLoader.add_multi_constructor("!", _construct_any)


def peek_config(path: str | os.PathLike) -> dict[str, Any]:
    """Loads a nerfstudio ``config.yml`` as nested dicts.

    Raises:
        FileNotFoundError: the file does not exist.
        CageGSError: it is not YAML or not a nerfstudio trainer config.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config not found: {path}")
    try:
        data = yaml.load(path.read_text(), Loader=_TolerantLoader)
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise CageGSError(f"{path} is not a readable nerfstudio config (YAML error: {e})") from None
    if not isinstance(data, dict) or "pipeline" not in data or "method_name" not in data:
        raise CageGSError(f"{path} is not a nerfstudio config (no pipeline / method_name)")
    return data


def model_class_name(cfg: dict[str, Any]) -> str:
    """The model config's class (e.g. ``nerfstudio.models.splatfacto.SplatfactoModelConfig``)."""
    model = cfg.get("pipeline", {}).get("model", {})
    tag = model.get("__tag__", "") if isinstance(model, dict) else ""
    return tag.split(":", 1)[-1]


def check_splatfacto_config(path: str | os.PathLike) -> dict[str, Any]:
    """Loads the config and checks that its model is splatfacto (or a subclass of ours)."""
    cfg = peek_config(path)
    name = model_class_name(cfg)
    known = ("SplatfactoModelConfig", "CageGSModelConfig")
    if not name.endswith(known):
        raise CageGSError(
            f"{path} is a '{cfg.get('method_name')}' run (model {name or 'unknown'}); "
            "ns-cage-deform needs a splatfacto run"
        )
    return cfg


def run_root_of(config_path: Path, cfg: dict[str, Any]) -> tuple[Path, str]:
    """Output root and experiment name of a run, from where its config.yml actually lies.

    nerfstudio lays runs out as ``<output_dir>/<experiment_name>/<method_name>/<timestamp>/``.
    The yaml's ``output_dir`` is often relative to wherever training ran, so the real location of
    the file is preferred when it matches that layout.
    """
    config_path = config_path.resolve()
    exp = str(cfg.get("experiment_name") or config_path.parents[2].name)
    method = str(cfg.get("method_name") or "")
    parents = config_path.parents
    if len(parents) >= 4 and parents[1].name == method and parents[2].name == exp:
        return parents[3], exp
    return Path(str(cfg.get("output_dir") or "outputs")).resolve(), exp
