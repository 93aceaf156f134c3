"""Splatfacto checkpoints (`nerfstudio_models/step-XXXXXXXXX.ckpt`), read and written without nerfstudio.

A checkpoint is the dict `Trainer.save_checkpoint` writes: {"step", "pipeline" (the pipeline
state dict: `_model.gauss_params.<name>` for the six Gaussian parameters, plus LPIPS/metric weights
etc.), "optimizers", "schedulers", "scalers"}. Stock checkpoints hold numpy scalars (learning rates
from nerfstudio's schedulers), so they need `torch.load(weights_only=False)`; the checkpoints written
here are sanitised so that `torch.load(weights_only=True)` (the default since torch 2.6, used by
`eval_setup`) reads them.

Conventions: splatfacto with `sh_degree=0` stores logit RGB colours in `features_dc` (it renders
`sigmoid(features_dc)`); `load_splatfacto_checkpoint` converts them to degree-0 SH coefficients, as
`Splats` always holds, and `write_splatfacto_checkpoint` converts back when the source checkpoint
has no SH rest coefficients.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.io.atomic import atomic_path
from cagegs_ns.types import GAUSS_PARAM_NAMES, Splats

logger = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814
_CKPT_RE = re.compile(r"^step-(\d+)\.ckpt$")
_KEY_RE = re.compile(
    r"^(?P<prefix>(?:module\.)?_model\.(?:module\.)?(?:gauss_params\.)?)(?P<name>"
    + "|".join(GAUSS_PARAM_NAMES)
    + r")$"
)
_DROP = object()


def find_latest_checkpoint(config_path: str | os.PathLike) -> Path:
    """Latest `step-*.ckpt` of a run, looked up next to its config.

    The checkpoint folder is `<folder of config.yml>/nerfstudio_models/`, not the folder the yaml's
    output_dir points to (runs are often moved after training).

    Args:
        config_path: the run's config.yml.

    Returns:
        The checkpoint with the largest step number.

    Raises:
        FileNotFoundError: if the folder is missing or holds no step-*.ckpt file.
    """
    folder = Path(config_path).parent / "nerfstudio_models"
    if not folder.is_dir():
        raise FileNotFoundError(f"no checkpoint folder {folder} next to {config_path}")
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _CKPT_RE.match(p.name)) and p.is_file()]
    if not found:
        raise FileNotFoundError(f"no step-*.ckpt checkpoint in {folder}")
    return max(found)[1]


def _gauss_keys(state: dict[str, Any], what: str) -> dict[str, str]:
    """Map each Gaussian parameter name to its key in a pipeline state dict (one prefix for all six)."""
    by_prefix: dict[str, dict[str, str]] = collections.defaultdict(dict)
    for key in state:
        if isinstance(key, str) and (m := _KEY_RE.match(key)):
            by_prefix[m.group("prefix")][m.group("name")] = key
    if not by_prefix:
        raise ValueError(
            f"{what}: no Gaussian parameters (_model.gauss_params.means, ...) in the pipeline state; "
            "not a splatfacto checkpoint"
        )
    prefix, keys = max(by_prefix.items(), key=lambda kv: (len(kv[1]), "gauss_params" in kv[0]))
    missing = [n for n in GAUSS_PARAM_NAMES if n not in keys]
    if missing:
        raise ValueError(
            f"{what}: pipeline state lacks {[prefix + n for n in missing]}; not a splatfacto checkpoint"
        )
    return keys


def _sh0_logit_to_sh(dc: Tensor) -> Tensor:
    """splatfacto sh_degree=0 colours (logit RGB) -> degree-0 SH coefficients (float64 maths)."""
    return ((torch.sigmoid(dc.double()) - 0.5) / SH_C0).to(dc.dtype)


def _sh0_sh_to_logit(dc: Tensor, eps: float = 1e-7) -> Tensor:
    """Degree-0 SH coefficients -> splatfacto sh_degree=0 colours (logit RGB, clamped to (eps, 1-eps))."""
    rgb = (dc.double() * SH_C0 + 0.5).clamp(eps, 1.0 - eps)
    return torch.logit(rgb).to(dc.dtype)


def _load(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except (EOFError, RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable PyTorch checkpoint (truncated or corrupt?): {e}") from e


@contextlib.contextmanager
def stock_checkpoints_loadable() -> Iterator[None]:
    """Within the block, ``torch.load`` calls that do not pass ``weights_only`` (nerfstudio's
    ``eval_setup``) read stock splatfacto checkpoints, whose numpy scalars ``weights_only=True``
    (torch >= 2.6) refuses: sets ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` and restores it after.

    The same trust as :func:`load_splatfacto_checkpoint`, which reads a source run with
    ``weights_only=False``: use it only for runs the user pointed us at. A user who forces
    ``TORCH_FORCE_WEIGHTS_ONLY_LOAD`` keeps it (torch then reports the stock checkpoint itself).
    """
    key = "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"
    if os.environ.get("TORCH_FORCE_WEIGHTS_ONLY_LOAD", "0").lower() in ("1", "y", "yes", "true"):
        yield
        return
    old = os.environ.get(key)
    os.environ[key] = "1"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = old


def splats_from_pipeline_state(state: dict[str, Any], what: str = "checkpoint") -> Splats:
    """Splats from a splatfacto pipeline state dict (see `load_splatfacto_checkpoint`)."""
    keys = _gauss_keys(state, what)
    tensors = {}
    for name, key in keys.items():
        t = state[key]
        if not isinstance(t, Tensor):
            raise ValueError(f"{what}: {key} is a {type(t).__name__}, not a tensor")
        tensors[name] = t.detach().cpu()
    if tensors["features_rest"].dim() == 3 and tensors["features_rest"].shape[1] == 0:
        tensors["features_dc"] = _sh0_logit_to_sh(tensors["features_dc"])
    try:
        return Splats(**tensors)
    except ValueError as e:
        raise ValueError(f"{what}: Gaussian parameters have inconsistent shapes: {e}") from e


def load_splatfacto_checkpoint(path: str | os.PathLike) -> tuple[dict[str, Any], Splats, int]:
    """Read a splatfacto checkpoint without building a pipeline.

    Accepts the `_model.gauss_params.<name>` layout, DDP `module.` prefixes and the old bare
    `_model.<name>` layout. Uses `torch.load(weights_only=False)` (stock checkpoints need it), which
    unpickles arbitrary objects: only load checkpoints you trust.

    Args:
        path: a step-*.ckpt file.

    Returns:
        (ckpt, splats, step): the whole checkpoint dict (as loaded, tensors on the CPU), the N
        Gaussians as stored (quats not normalised; for sh_degree=0 models features_dc is converted
        from logit RGB to SH, see the module note), and the training step.

    Raises:
        FileNotFoundError: if `path` does not exist.
        ValueError: if the file is truncated/garbage, or is not a splatfacto checkpoint (the message
            says which keys are missing).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    ckpt = _load(path)
    if not isinstance(ckpt, dict) or "pipeline" not in ckpt:
        got = sorted(map(str, ckpt))[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path}: no 'pipeline' entry (got {got}); not a nerfstudio checkpoint")
    if not isinstance(ckpt["pipeline"], dict):
        raise ValueError(f"{path}: 'pipeline' is a {type(ckpt['pipeline']).__name__}, not a state dict")
    if "step" not in ckpt:
        raise ValueError(f"{path}: no 'step' entry; not a nerfstudio checkpoint")
    splats = splats_from_pipeline_state(ckpt["pipeline"], str(path))
    return ckpt, splats, int(ckpt["step"])


def _sanitize(obj: Any, where: str) -> Any:
    if isinstance(obj, Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.generic):  # before float/int: np.float64 is a float subclass
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.integer):
            return int(obj)
        if isinstance(obj, np.floating):
            return float(obj)
        if isinstance(obj, np.complexfloating):
            return complex(obj)
        if isinstance(obj, (np.str_, np.bytes_)):
            return obj.item()
        logger.debug("dropping numpy %s at %s", type(obj).__name__, where)
        return _DROP
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "biufc":
            return torch.from_numpy(np.ascontiguousarray(obj).copy())
        logger.debug("dropping numpy array of dtype %s at %s", obj.dtype, where)
        return _DROP
    if obj is None or type(obj) in (bool, int, float, complex, str, bytes):
        return obj
    if isinstance(obj, (bool, int, float, str, bytes)):  # subclasses (e.g. IntEnum): plain value
        for base in (bool, int, float, str, bytes):
            if isinstance(obj, base):
                return base(obj)
    if isinstance(obj, (torch.dtype, torch.device, torch.Size)):
        return obj
    if isinstance(obj, dict):
        out = collections.OrderedDict() if isinstance(obj, collections.OrderedDict) else {}
        for k, v in obj.items():
            k2 = _sanitize(k, f"{where}[key]")
            if k2 is _DROP or not isinstance(k2, (str, int, float, bool, type(None), tuple)):
                logger.debug("dropping entry with key of type %s at %s", type(k).__name__, where)
                continue
            v2 = _sanitize(v, f"{where}[{k!r}]")
            if v2 is not _DROP:
                out[k2] = v2
        return out
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = [_sanitize(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        items = [None if v is _DROP else v for v in items]  # keep positions
        if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
            return tuple(items)
        return items
    logger.debug("dropping %s at %s", type(obj).__name__, where)
    return _DROP


def sanitize_for_weights_only(obj: Any) -> Any:
    """Make `obj` readable by `torch.load(weights_only=True)`.

    Recursively: numpy scalars become Python numbers, numpy arrays become tensors, parameters and
    tensors become plain detached CPU tensors, dicts/OrderedDicts/lists/tuples are rebuilt (sets and
    named tuples become lists). Anything else (functions, arbitrary objects) is dropped: dict entries
    are removed, list/tuple items become None so positions are kept. A top-level object that cannot
    be kept becomes None.

    Args:
        obj: a checkpoint-like nest of containers.

    Returns:
        A sanitised copy (tensors are shared, not copied, when already plain CPU tensors).
    """
    out = _sanitize(obj, "ckpt")
    return None if out is _DROP else out


def _normalise_pipeline_key(key: str) -> str:
    """Drop DDP `module.` prefixes: `module._model.module.x` -> `_model.x` (what load_pipeline does)."""
    if key.startswith("module."):
        key = key[len("module.") :]
    if key.startswith("_model.module."):
        key = "_model." + key[len("_model.module.") :]
    return key


def build_checkpoint(
    source_ckpt: dict[str, Any],
    splats: Splats,
    extra_buffers: dict[str, Tensor] | None = None,
    drop_prefixes: tuple[str, ...] = (),
) -> dict[str, Any]:
    """The checkpoint dict `write_splatfacto_checkpoint` writes (sanitised, not yet saved)."""
    if not isinstance(source_ckpt, dict) or not isinstance(source_ckpt.get("pipeline"), dict):
        raise ValueError("source_ckpt must be a nerfstudio checkpoint dict with a 'pipeline' state dict")
    src_state = source_ckpt["pipeline"]
    keys = _gauss_keys(src_state, "source checkpoint")
    src_rest = src_state[keys["features_rest"]]
    if src_rest.shape[1] != splats.features_rest.shape[1]:
        raise ValueError(
            f"splats have SH degree {splats.sh_degree} ({splats.features_rest.shape[1]} rest coefficients) "
            f"but the source checkpoint has {src_rest.shape[1]}; the config's sh_degree would not match"
        )
    gauss_keys = set(keys.values())
    state: dict[str, Any] = collections.OrderedDict()
    drop = tuple(f"_model.{p}" for p in drop_prefixes)
    for key, value in src_state.items():
        if key in gauss_keys:
            continue
        key = _normalise_pipeline_key(key) if isinstance(key, str) else key
        if drop and isinstance(key, str) and key.startswith(drop):
            continue
        state[key] = value
    new_values = splats.as_dict()
    if src_rest.shape[1] == 0:
        new_values["features_dc"] = _sh0_sh_to_logit(new_values["features_dc"])
    new_shapes = {}
    for name in GAUSS_PARAM_NAMES:
        src = src_state[keys[name]]
        dtype = src.dtype if src.is_floating_point() else torch.float32
        t = new_values[name].detach().to("cpu", dtype).contiguous().clone()
        if not torch.isfinite(t).all():
            logger.warning("%d non-finite values in %s", int((~torch.isfinite(t)).sum()), name)
        state[f"_model.gauss_params.{name}"] = t
        new_shapes[name] = t.shape
    for name, buf in (extra_buffers or {}).items():
        if not isinstance(name, str) or not name or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.]*", name):
            raise ValueError(f"extra buffer name {name!r} is not a valid module attribute path")
        key = f"_model.{name}"
        if name.startswith("gauss_params.") or key == "_model.device_indicator_param":
            raise ValueError(f"extra buffer {name!r} collides with a splatfacto parameter {key!r}")
        if key in state:
            logger.info("extra buffer %r replaces the source checkpoint's %r", name, key)
        if not isinstance(buf, Tensor):
            raise ValueError(f"extra buffer {name!r} is a {type(buf).__name__}, not a tensor")
        state[key] = buf.detach().cpu().contiguous().clone()

    optimizers = {}
    for opt_name, opt_state in (source_ckpt.get("optimizers") or {}).items():
        if opt_name in new_shapes and isinstance(opt_state, dict):
            opt_state = _drop_mismatched_optimizer_state(opt_name, opt_state, new_shapes[opt_name])
        optimizers[opt_name] = opt_state

    ckpt = {k: v for k, v in source_ckpt.items() if k not in ("pipeline", "optimizers")}
    ckpt["step"] = int(source_ckpt.get("step", 0))
    ckpt["pipeline"] = state
    ckpt["optimizers"] = optimizers
    ckpt.setdefault("schedulers", {})
    ckpt.setdefault("scalers", {})
    return sanitize_for_weights_only(ckpt)


def _drop_mismatched_optimizer_state(
    name: str, opt_state: dict[str, Any], shape: torch.Size
) -> dict[str, Any]:
    """Empty an optimizer's per-parameter state if any of its tensors no longer has the parameter's shape."""
    per_param = opt_state.get("state") or {}
    mismatched = any(
        isinstance(v, Tensor) and v.dim() > 0 and v.shape != shape
        for st in per_param.values()
        if isinstance(st, dict)
        for v in st.values()
    )
    if not mismatched:
        return opt_state
    logger.info("dropping optimizer state of %r: its shapes no longer match %s", name, tuple(shape))
    return {**opt_state, "state": {}}


def write_splatfacto_checkpoint(
    path: str | os.PathLike,
    source_ckpt: dict[str, Any],
    splats: Splats,
    extra_buffers: dict[str, Tensor] | None = None,
    drop_prefixes: tuple[str, ...] = (),
) -> Path:
    """Write a splatfacto checkpoint: the source checkpoint with its Gaussians replaced.

    The step, the other pipeline state (metric weights etc.), schedulers and scalers are kept; the six
    Gaussian parameters are written as `_model.gauss_params.<name>` in the source's dtype (DDP
    `module.` prefixes are removed from every key); source entries `_model.<prefix>*` for each of
    `drop_prefixes` are left out (e.g. a previous deformation's `cage_` buffers); each
    `extra_buffers` entry is stored as `_model.<name>`, replacing a source entry of that name (a
    model that registers such buffers loads them; stock splatfacto ignores them with its non-strict
    fallback); optimizer states whose tensors no longer match the new
    parameter shapes are emptied. Everything is sanitised for `torch.load(weights_only=True)`, and
    the file is written atomically.

    Args:
        path: output step-XXXXXXXXX.ckpt path (its folder must exist).
        source_ckpt: the source checkpoint dict (from `load_splatfacto_checkpoint`).
        splats: the N' Gaussians to store; SH degree must equal the source's.
        extra_buffers: name -> tensor, added to the pipeline state under `_model.<name>`.
        drop_prefixes: name prefixes (after `_model.`) of source pipeline entries to leave out.

    Returns:
        The path written.

    Raises:
        ValueError: on an SH degree mismatch, a bad extra buffer name or one that collides with a
            Gaussian parameter, or if the result is not readable with weights_only=True.
    """
    ckpt = build_checkpoint(source_ckpt, splats, extra_buffers, drop_prefixes)
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
        try:
            torch.load(tmp, map_location="cpu", weights_only=True, mmap=True)
        except Exception as e:  # pragma: no cover - sanitize guarantees this
            raise ValueError(f"written checkpoint is not readable with weights_only=True: {e}") from e
    return path


def checkpoint_name(step: int) -> str:
    """nerfstudio's checkpoint file name for `step`: step-XXXXXXXXX.ckpt."""
    return f"step-{int(step):09d}.ckpt"


def fresh_checkpoint(splats: Splats, step: int = 0) -> dict[str, Any]:
    """A minimal checkpoint dict holding only `splats` (for runs made from a PLY, without a source run).

    Only the Gaussian parameters, in splatfacto's convention (logit RGB features_dc for SH degree 0);
    no optimizer state. Usable as `source_ckpt` for `write_splatfacto_checkpoint`.
    """
    state = collections.OrderedDict(
        (f"_model.gauss_params.{name}", t.detach().to("cpu", torch.float32))
        for name, t in splats.as_dict().items()
    )
    if splats.sh_degree == 0:
        state["_model.gauss_params.features_dc"] = _sh0_sh_to_logit(state["_model.gauss_params.features_dc"])
    return {"step": int(step), "pipeline": state, "optimizers": {}, "schedulers": {}, "scalers": {}}
