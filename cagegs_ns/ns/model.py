"""`CageGSModel`: a splatfacto model that carries its cage deformation and re-evaluates it for any λ.

A run written by `ns-cage-deform` stores, next to the six `gauss_params.*` (the Gaussians at the
run's λ), the source Gaussians and the deformation at λ = 1 as `cage_*` buffers. Because mean value
coordinates are linear in the cage (docs/design.md), every λ follows without any MVC:

    μ(λ) = λ·μ' + (1−λ)·μ,    J(λ) = λ·J + (1−λ)·I,

and the covariance and SH colour follow from J(λ) (`cagegs_ns.ops.deform`). The viewer gets a λ
slider, a "Show cages" checkbox (source and current-λ cages as wireframes) and a "Write run at
current λ" button. A checkpoint without `cage_*` buffers (plain splatfacto) loads as plain
splatfacto, with the cage controls hidden.

The viewer controls are `cagegs_ns.ns.viewer_gui.CageViewerGui` (a mixin of this model); the λ update
is `cagegs_ns.cage.lambda_state.LambdaState`.

Conventions: quats wxyz, scales log, features_rest [N, K-1, 3] in gsplat's real-SH ordering; N
gaussians, V cage vertices, F cage faces.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Mapping, Optional, Tuple, Type

import torch
from nerfstudio.models.splatfacto import SplatfactoModel, SplatfactoModelConfig
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from cagegs_ns.cage.lambda_state import LambdaState
from cagegs_ns.ns.viewer_gui import CageViewerGui
from cagegs_ns.ops.deform import check_lambda, lerp_cage
from cagegs_ns.types import (
    CAGE_BUFFERS,
    PER_GAUSSIAN_BUFFERS,
    SELECTION_BOX_PREFIX,
    SELECTION_BUFFERS,
    Splats,
)

NO_CAGE_LAMBDA = 1.0
"""The λ of a model without a cage (plain splatfacto: the Gaussians as trained)."""


@dataclass
class CageGSModelConfig(SplatfactoModelConfig):
    """Splatfacto with a cage deformation that can be re-evaluated for any λ."""

    _target: Type = field(default_factory=lambda: CageGSModel)
    # The λ a run holds is stored once, as the checkpoint's `cage_lambda` buffer. Configs written
    # before carry an `interpolation` field too; YAML sets it as a plain attribute and nothing reads it.
    show_cages: bool = True
    """Draw the source and current-λ cages as wireframes in the viewer by default."""
    slider_range: Tuple[float, float] = (-0.5, 1.5)
    """Range of the viewer's λ slider (λ < 0 and λ > 1 extrapolate the deformation)."""
    slider_step: float = 0.01
    """Step of the viewer's λ slider."""
    rotate_sh: bool = True
    """Rotate the SH colour by the polar rotation of J(λ) when λ changes (False for runs written with
    `ns-cage-deform --no-rotate-sh` or `--covariance keep`, so the slider matches the run)."""
    slider_precision: Literal["auto", "float32", "float64"] = "auto"
    """Maths of the λ update: "float64" = `apply_deformation` (float64 reference, torch SVD),
    "float32" = `apply_deformation_fast` (float32, Jacobi SVD), "auto" = float32 on CUDA, float64 on
    CPU."""
    slider_cuda_graph: bool = True
    """On CUDA with the float32 update, capture the λ update once as a CUDA graph and replay it on
    every slider move (the eager update is launch-bound: thousands of small kernels)."""
    edit_handle_size: float = 0.012
    """Radius of the cage-vertex handles in the viewer, as a fraction of the source cage's diagonal."""
    edit_state_file: Optional[Path] = None
    """After every viewer update, write the deformation's state (λ, edited cage, checksums of the
    means, folds) as JSON to this file; for scripted checks of a running viewer. None: off."""


def _warn(message: str) -> None:
    CONSOLE.print(f"[yellow]{message}[/yellow]")


class CageGSModel(CageViewerGui, SplatfactoModel):
    """Splatfacto model with `cage_*` buffers and viewer controls for the deformation λ.

    Args:
        config: the model config.
    """

    config: CageGSModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        for name in CAGE_BUFFERS:
            self.register_buffer(name, self._empty_cage_buffer(name), persistent=True)
        self.register_load_state_dict_post_hook(self._after_load)
        self._loading = False  # a load of this model's keys is under way (see _load_from_state_dict)
        self.lam_state = LambdaState(NO_CAGE_LAMBDA, warn=_warn)
        self.selection_box: Optional[Dict[str, Tensor]] = None
        """The run's object selection box (center, rotation, scale buffers), or None."""
        self._init_viewer_elements()

    # ------------------------------------------------------------------ state

    def _empty_cage_buffer(self, name: str) -> Tensor:
        """The value of buffer `name` for a model without a cage (zero Gaussians; λ = 1)."""
        shape, dtype = CAGE_BUFFERS[name]
        if name == "cage_source_features_rest":
            shape = (0, self.features_rest.shape[1], 3)
        if name == "cage_lambda":
            return torch.tensor(NO_CAGE_LAMBDA, dtype=dtype, device=self.means.device)
        return torch.zeros(shape, dtype=dtype, device=self.means.device)

    @property
    def has_cage(self) -> bool:
        """Whether the loaded checkpoint carries a cage deformation for the current Gaussians."""
        n = self.num_points
        return n > 0 and all(getattr(self, name).shape[0] == n for name in PER_GAUSSIAN_BUFFERS)

    @property
    def interpolation(self) -> float:
        """The λ the Gaussians currently hold."""
        return self.lam_state.lam

    def source_splats(self) -> Splats:
        """The source Gaussians (λ = 0) from the `cage_*` buffers; opacities and colours as loaded."""
        return Splats(
            means=self.cage_source_means,
            quats=self.cage_source_quats,
            scales=self.cage_source_scales,
            opacities=self.opacities.detach(),
            features_dc=self.features_dc.detach(),
            features_rest=self.cage_source_features_rest,
        )

    def cage_verts_at(self, lam: float) -> Tensor:
        """Cage vertices C(λ) = λ·C_s→t + (1−λ)·C_s, [V, 3]."""
        return lerp_cage(self.cage_source_verts, self.cage_deformed_verts, lam)

    def _load_from_state_dict(
        self,
        state_dict: Mapping[str, Any],
        prefix: str,
        local_metadata: Any,
        strict: bool,
        missing_keys: List[str],
        unexpected_keys: List[str],
        error_msgs: List[str],
    ) -> None:
        """Size the `cage_*` and selection-box buffers to the checkpoint's before torch copies them.

        A checkpoint without `cage_*` buffers (plain splatfacto) leaves empty ones and none of them
        missing, so a strict load passes and the cage controls stay hidden. The checkpoint's dict is
        only read. Nothing is recomputed: the Gaussians are the checkpoint's. A load that holds
        none of this model's keys (nerfstudio's pipeline loading its own state) leaves it alone.
        """
        self._loading = any(key.startswith(prefix) for key in state_dict)
        if not self._loading:
            return super()._load_from_state_dict(
                state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
            )
        absent = []
        for name, (_, dtype) in CAGE_BUFFERS.items():
            value = state_dict.get(prefix + name)
            if value is None:
                setattr(self, name, self._empty_cage_buffer(name))
                absent.append(prefix + name)
            else:
                new_dtype = torch.int64 if dtype == torch.int64 else value.dtype
                setattr(self, name, torch.zeros(value.shape, dtype=new_dtype, device=self.device))
        own = dict(self.named_buffers(recurse=False))
        for name in SELECTION_BUFFERS:
            value = state_dict.get(prefix + name)
            if value is not None:
                shape = tuple(torch.as_tensor(value).shape)
                self.register_buffer(name, torch.zeros(shape, dtype=torch.float32, device=self.device))
            elif name in own:
                delattr(self, name)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        missing_keys[:] = [key for key in missing_keys if key not in absent]

    def _after_load(self, module: Any, incompatible_keys: Any) -> None:
        """After a checkpoint load (a `load_state_dict` post-hook): check the cage buffers, take λ
        from `cage_lambda` and reset what belonged to the previous Gaussians."""
        if not self._loading:
            return
        self._loading = False
        own = dict(self.named_buffers(recurse=False))
        box = {name[len(SELECTION_BOX_PREFIX) :]: own[name] for name in SELECTION_BUFFERS if name in own}
        self.selection_box = box or None
        self.lam_state.forget()  # the captured graph read the old buffers
        if self.cage_source_means.shape[0] > 0:
            self._check_cage_shapes()
        self.lam_state.lam = float(self.cage_lambda) if self.has_cage else NO_CAGE_LAMBDA
        self._viewer_after_load()

    def _check_cage_shapes(self) -> None:
        """Raise `ValueError` if loaded cage buffers contradict each other or the Gaussians."""
        n = self.num_points
        expect = {
            "cage_source_means": (n, 3),
            "cage_deformed_means": (n, 3),
            "cage_jacobian": (n, 3, 3),
            "cage_source_quats": (n, 4),
            "cage_source_scales": (n, 3),
            "cage_source_features_rest": (n,) + tuple(self.features_rest.shape[1:]),
        }
        for name, shape in expect.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"checkpoint buffer {name} has shape {got}, expected {shape}")
        if self.cage_source_verts.shape != self.cage_deformed_verts.shape:
            raise ValueError(
                f"cage_source_verts {tuple(self.cage_source_verts.shape)} and cage_deformed_verts "
                f"{tuple(self.cage_deformed_verts.shape)} differ in shape"
            )

    # ------------------------------------------------------------------ λ update

    def set_interpolation(self, lam: float) -> None:
        """Re-evaluate the deformation at `lam` and write it into the Gaussians in place.

        Updates means, quats, scales and features_rest (under `no_grad`, on the model's device), so the
        next render shows the new λ; opacities and features_dc are unchanged. Also redraws the
        current-λ cage when the viewer shows the cages.

        Args:
            lam: interpolation weight; 0 gives the source, 1 the deformed model, other values
                extrapolate.

        Raises:
            ValueError: if the model has no cage buffers, or `lam` is not finite.
        """
        if not self.has_cage:
            raise ValueError(
                "this checkpoint has no cage_* buffers (plain splatfacto): nothing to interpolate"
            )
        lam = check_lambda(lam)
        with torch.no_grad():
            out = self.lam_state.deform(
                lam,
                self.source_splats(),
                self.cage_deformed_means,
                self.cage_jacobian,
                self.config.slider_precision,
                self.config.slider_cuda_graph,
                rotate_sh=self.config.rotate_sh,
            )
            for name in ("means", "quats", "scales", "features_rest"):
                self.gauss_params[name].copy_(getattr(out, name))
        self.lam_state.lam = lam
        self._draw_cages()

    def use_fast_path(self) -> bool:
        """Whether the λ update runs the float32 fast path on this model's device."""
        return self.lam_state.fast(self.config.slider_precision, self.means.device.type)

    # ------------------------------------------------------------------ rendering

    def get_outputs(self, camera: Any) -> Dict[str, Any]:  # type: ignore[override]
        """Splatfacto's rendering; in the viewer without CUDA (gsplat cannot run) a preview of the
        centres (`cpu_preview`, set when the viewer is set up; elsewhere a CPU render fails as in
        splatfacto)."""
        if self.cpu_preview and self.device.type != "cuda" and not self.training:
            from cagegs_ns.ns.editor import preview_outputs

            return preview_outputs(self, camera)
        return super().get_outputs(camera)

    # ------------------------------------------------------------------ writing

    def write_run_at_current_lambda(self, run_dir: Optional[Path] = None) -> Path:
        """Write the Gaussians at the current λ as a new cagegs run beside `run_dir`.

        Uses `cagegs_ns.ns.run_writer.write_run` (atomic): the new run holds the source config, the
        checkpoint with the current Gaussians, the `cage_*` buffers with `cage_lambda` = λ, and the
        source run's other files, in a new timestamp folder.

        Args:
            run_dir: the run this model was loaded from (the folder holding config.yml); default
                `self.run_dir` (set by the viewer).

        Returns:
            The new run's config.yml (loads with `eval_setup` / `ns-viewer`).

        Raises:
            ValueError: if no run directory is known or the model has no cage.
        """
        run_dir = Path(run_dir) if run_dir is not None else self.run_dir
        if run_dir is None:
            raise ValueError("no run directory: pass run_dir (the folder holding config.yml)")
        if not self.has_cage:
            raise ValueError("this checkpoint has no cage_* buffers (plain splatfacto): nothing to write")
        from cagegs_ns.ns.run_writer import write_run_at_lambda

        return write_run_at_lambda(run_dir, self)
