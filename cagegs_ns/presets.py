"""Named job presets (the top-level ``configs/`` folder, installed as ``cagegs_ns.configs``).

Each preset is a YAML file ``<name>.yaml`` with a ``description`` and the ``settings`` it changes
from :class:`cagegs_ns.job.Job`'s defaults, nested like the job (``learn: {refine_steps: 0}``).
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from cagegs_ns.errors import CageGSError

PRESET_SUFFIX = ".yaml"


def _preset_folder() -> Any:
    """The presets: ``configs/`` beside the package in a source checkout, else the installed
    ``cagegs_ns.configs`` package."""
    checkout = Path(__file__).resolve().parent.parent / "configs"
    if (checkout / "default.yaml").is_file() and (checkout.parent / "pyproject.toml").is_file():
        return checkout
    return resources.files("cagegs_ns.configs")


@lru_cache(maxsize=None)
def _read_all() -> dict[str, dict[str, Any]]:
    out = {}
    for entry in _preset_folder().iterdir():
        if entry.name.endswith(PRESET_SUFFIX):
            data = yaml.safe_load(entry.read_text(encoding="utf-8")) or {}
            out[entry.name[: -len(PRESET_SUFFIX)]] = {
                "description": str(data.get("description", "")).strip(),
                "settings": data.get("settings") or {},
            }
    return dict(sorted(out.items()))


def preset_names() -> tuple[str, ...]:
    """The names of the shipped presets."""
    return tuple(_read_all())


def preset_descriptions() -> dict[str, str]:
    """Preset name -> its one-paragraph description."""
    return {name: p["description"] for name, p in _read_all().items()}


def preset_settings(name: str) -> dict[str, Any]:
    """The settings preset ``name`` changes, nested like the job.

    Raises:
        CageGSError: no preset of that name.
    """
    presets = _read_all()
    if name not in presets:
        raise CageGSError(f"no preset {name!r}; known presets: {', '.join(presets)}")
    return presets[name]["settings"]


def _coerce(value: Any, current: Any) -> Any:
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def apply_settings(obj: Any, settings: dict[str, Any], where: str = "") -> Any:
    """A copy of the dataclass ``obj`` with nested ``settings`` applied (lists become tuples where
    the field holds a tuple).

    Raises:
        CageGSError: a key that is not a field.
    """
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in settings.items():
        if key not in names:
            raise CageGSError(f"unknown setting {where}{key!r} (fields: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = apply_settings(current, value, f"{where}{key}.")
        else:
            changes[key] = _coerce(value, current)
    return dataclasses.replace(obj, **changes)
