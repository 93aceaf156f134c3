"""Nerfstudio method specification for `cagegs` (entry point `nerfstudio.method_configs`).

`cagegs_method` is splatfacto's `TrainerConfig` (copied from `nerfstudio.configs.method_configs`)
with `method_name="cagegs"` and the model config swapped for `CageGSModelConfig`, so `ns-train
--help` lists `cagegs` and `eval_setup` (ns-viewer, ns-export, ns-render) can load a run written by
`ns-cage-deform`.

Import order: importing `nerfstudio.configs.method_configs` runs `discover_methods()`, which loads
this module through the entry point. When this module is imported first, that nested load finds
this module half-initialised, so `cagegs_method` is bound to a placeholder *before* the import and
filled in place afterwards (the registry keeps a reference to the same `TrainerConfig` object).
"""

from __future__ import annotations

import copy
import dataclasses

from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from cagegs_ns.ns.model import CageGSModel, CageGSModelConfig

DESCRIPTION = (
    "Cage-deformed splatfacto (CAGE-GS): loads a run written by ns-cage-deform, with a deformation "
    "λ slider and the cages in the viewer."
)

cagegs_method = MethodSpecification(config=TrainerConfig(method_name="cagegs"), description=DESCRIPTION)
"""The `cagegs` method: splatfacto's trainer config with `CageGSModelConfig` as the model."""


def _splatfacto_trainer_config() -> TrainerConfig:
    """A deep copy of nerfstudio's registered `splatfacto` trainer config."""
    from nerfstudio.configs.method_configs import method_configs

    return copy.deepcopy(method_configs["splatfacto"])


def make_cagegs_config(base: TrainerConfig | None = None) -> TrainerConfig:
    """Build the `cagegs` trainer config from a splatfacto trainer config.

    Args:
        base: a splatfacto `TrainerConfig` to copy (default: nerfstudio's `splatfacto` entry).

    Returns:
        A new `TrainerConfig` with `method_name="cagegs"` and a `CageGSModelConfig` holding every
        field value of the base model config.
    """
    config = copy.deepcopy(base) if base is not None else _splatfacto_trainer_config()
    config.method_name = "cagegs"
    base_model = config.pipeline.model
    values = {f.name: getattr(base_model, f.name) for f in dataclasses.fields(base_model) if f.init}
    values.pop("_target", None)
    config.pipeline.model = CageGSModelConfig(**values)
    return config


def _fill_in_place(target: TrainerConfig, source: TrainerConfig) -> None:
    """Copy every dataclass field of `source` onto `target` (keeps `target`'s identity)."""
    for f in dataclasses.fields(source):
        setattr(target, f.name, getattr(source, f.name))


_fill_in_place(cagegs_method.config, make_cagegs_config())

__all__ = ["DESCRIPTION", "CageGSModel", "CageGSModelConfig", "cagegs_method", "make_cagegs_config"]
