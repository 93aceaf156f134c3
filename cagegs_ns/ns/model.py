"""`CageGSModel`: a splatfacto model that carries its cage deformation and re-evaluates it for any λ.

A run written by `ns-cage-deform` stores, next to the six `gauss_params.*` (the Gaussians at the
run's λ), the source Gaussians and the deformation at λ = 1 as `cage_*` buffers. Because mean value
coordinates are linear in the cage (DESIGN §4), every λ follows without any MVC:

    μ(λ) = λ·μ' + (1−λ)·μ,    J(λ) = λ·J + (1−λ)·I,

and the covariance and SH colour follow from J(λ) as in DESIGN §7. The viewer gets a λ slider, a
"Show cages" checkbox (source and current-λ cages as wireframes) and a "Write run at current λ"
button. A checkpoint without `cage_*` buffers (plain splatfacto) loads as plain splatfacto, with the
cage controls hidden.

How the viewer reaches the model: nerfstudio's `Viewer` collects every public attribute of the
pipeline that is a `ViewerElement` (installed as GUI controls) or a `ViewerControl` (`_setup(viewer)`
is called once the GUI exists). `CageGSModel.viewer_control` is a `ViewerControl` subclass whose
`_setup` also tells the model, which then draws the cages with `viewer.viser_server.scene` and
learns its run directory from `viewer.log_filename.parent`.

Conventions: quats wxyz, scales log, features_rest [N, K-1, 3] in gsplat's real-SH ordering; N
gaussians, V cage vertices, F cage faces.
"""

from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Literal, Mapping, Optional, Tuple, Type

import numpy as np
import torch
from nerfstudio.models.splatfacto import SplatfactoModel, SplatfactoModelConfig
from nerfstudio.utils.rich_utils import CONSOLE
from nerfstudio.viewer.viewer_elements import (
    ViewerButton,
    ViewerCheckbox,
    ViewerControl,
    ViewerDropdown,
    ViewerNumber,
    ViewerSlider,
    ViewerText,
    ViewerVec3,
)
from torch import Tensor

from cagegs_ns.cage.edit import LatestWins
from cagegs_ns.types import CAGE_BUFFERS, PER_GAUSSIAN_BUFFERS, SELECTION_BUFFERS, Splats

SLIDER_NAME = "Deformation λ"
SHOW_CAGES_NAME = "Show cages"
WRITE_RUN_NAME = "Write run at current λ"
EDIT_NAME = "Edit cage"
SELECT_RADIUS_NAME = "Select radius"
ADD_TO_SELECTION_NAME = "Add to selection"
SELECTION_NAME = "Selected vertices"
MOVE_BY_NAME = "Move selection by"
MOVE_NAME = "Move selection"
MIRROR_NAME = "Mirror plane"
UNDO_NAME = "Undo edit"
RESET_NAME = "Reset cage"
SAVE_CAGE_NAME = "Save cage (OBJ)"
ALLOW_FOLDS_NAME = "Write even if folded"
STATUS_NAME = "Edit status"
SELECTION_BOX_PREFIX = "cage_obb_"
GIZMO_SIZE = 0.15
"""Length of the transform gizmo's arrows, as a fraction of the source cage's diagonal."""
CPU_NOTE = (
    "**Rendering needs a CUDA GPU** (gsplat): on this machine the viewer shows the Gaussian centres as "
    "points. The cages, the λ slider, cage editing and *Write run* work."
)


@dataclass
class CageGSModelConfig(SplatfactoModelConfig):
    """Splatfacto with a cage deformation that can be re-evaluated for any λ."""

    _target: Type = field(default_factory=lambda: CageGSModel)
    interpolation: float = 1.0
    """λ the run was written at (recorded for reference; the checkpoint's `cage_lambda` buffer is what
    the model loads and the slider starts from)."""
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
    every slider move (the eager update is launch-bound: ~2,800 small kernels)."""
    edit_handle_size: float = 0.012
    """Radius of the cage-vertex handles in the viewer, as a fraction of the source cage's diagonal."""
    edit_state_file: Optional[Path] = None
    """After every viewer update, write the deformation's state (λ, edited cage, checksums of the
    means, folds) as JSON to this file; for scripted checks of a running viewer. None: off."""


class _CageViewerControl(ViewerControl):
    """A `ViewerControl` that calls back once nerfstudio's viewer has set it up."""

    def __init__(self, on_setup: Callable[[Any], None]) -> None:
        self._on_setup = on_setup

    def _setup(self, viewer: Any) -> None:
        super()._setup(viewer)
        self._on_setup(viewer)


class CageGSModel(SplatfactoModel):
    """Splatfacto model with `cage_*` buffers and viewer controls for the deformation λ.

    Args:
        config: the model config.
    """

    config: CageGSModelConfig

    def populate_modules(self) -> None:
        super().populate_modules()
        for name in CAGE_BUFFERS:
            self.register_buffer(name, self._empty_cage_buffer(name), persistent=True)
        self._lambda = float(self.config.interpolation)
        # the run "Write run at current λ" copies: set from the viewer (or by the caller)
        self.run_dir: Optional[Path] = None
        self._cage_nodes: Dict[str, Any] = {}
        self._slider_graph: Any = None  # FastDeformGraph of the λ update (CUDA, float32 slider)
        self._graph_failed = False
        lo, hi = self.config.slider_range
        self.lambda_slider = ViewerSlider(
            SLIDER_NAME,
            default_value=self._lambda,
            min_value=float(lo),
            max_value=float(hi),
            step=float(self.config.slider_step),
            cb_hook=self._on_lambda_slider,
            hint="Interpolate the cage deformation: 0 = source, 1 = deformed.",
        )
        self.show_cages_checkbox = ViewerCheckbox(
            SHOW_CAGES_NAME,
            default_value=bool(self.config.show_cages),
            cb_hook=self._on_show_cages,
            hint="Draw the source (blue) and current-λ (orange) cages as wireframes.",
        )
        self.write_run_button = ViewerButton(WRITE_RUN_NAME, cb_hook=self._on_write_run)
        self._init_edit_elements()
        self.viewer_control = _CageViewerControl(self._on_viewer_setup)
        self._sync_viewer_elements()

    def _init_edit_elements(self) -> None:
        """The cage-editing controls and state (see `cagegs_ns.ns.editor`)."""
        self._editor: Any = None  # CageEditor, made when editing starts
        self._scene: Any = None  # EditorScene, made when the viewer is set up
        self._viewer: Any = None
        self._viewer_lock: Any = None
        self._tls = threading.local()
        self._updates = LatestWins(self._apply_state, {"lam": self._lambda, "verts": None})
        self.selection_box: Optional[Dict[str, Tensor]] = None
        self.cpu_preview = False  # the viewer turns it on
        hooked = self._gui_hook
        self.edit_checkbox = ViewerCheckbox(
            EDIT_NAME, default_value=False, cb_hook=hooked(self._on_edit_toggle),
            hint="Show handles on the cage vertices; click one to select, drag the gizmo to move.",
        )  # fmt: skip
        self.select_radius_number = ViewerNumber(
            SELECT_RADIUS_NAME, default_value=0.0,
            hint="A click selects every vertex within this distance (world units) of the clicked one.",
        )  # fmt: skip
        self.add_to_selection_checkbox = ViewerCheckbox(ADD_TO_SELECTION_NAME, default_value=False)
        self.selection_text = ViewerText(
            SELECTION_NAME, default_value="", cb_hook=hooked(self._on_selection_text),
            hint="Indices of the selected cage vertices (comma-separated; editable).",
        )  # fmt: skip
        self.move_by_vec3 = ViewerVec3(MOVE_BY_NAME, default_value=(0.0, 0.0, 0.0), step=0.01)
        self.move_button = ViewerButton(MOVE_NAME, cb_hook=hooked(self._on_move_button))
        self.mirror_dropdown = ViewerDropdown(
            MIRROR_NAME, default_value="none", options=["none", "x", "y", "z"],
            cb_hook=hooked(self._on_mirror), hint="Mirror moves across this plane through the cage centre.",
        )  # fmt: skip
        self.undo_button = ViewerButton(UNDO_NAME, cb_hook=hooked(lambda _: self.edit_undo()))
        self.reset_button = ViewerButton(RESET_NAME, cb_hook=hooked(lambda _: self.edit_reset()))
        self.save_cage_button = ViewerButton(SAVE_CAGE_NAME, cb_hook=hooked(self._on_save_cage))
        self.allow_folds_checkbox = ViewerCheckbox(ALLOW_FOLDS_NAME, default_value=False)
        self.status_text = ViewerText(STATUS_NAME, default_value="", disabled=True)

    def _edit_elements(self) -> Tuple[Any, ...]:
        return (
            self.edit_checkbox, self.select_radius_number, self.add_to_selection_checkbox,
            self.selection_text, self.move_by_vec3, self.move_button, self.mirror_dropdown,
            self.undo_button, self.reset_button, self.save_cage_button, self.allow_folds_checkbox,
            self.status_text,
        )  # fmt: skip

    # ------------------------------------------------------------------ state

    def _empty_cage_buffer(self, name: str) -> Tensor:
        """The value of buffer `name` for a model without a cage (zero Gaussians; λ from the config)."""
        shape, dtype = CAGE_BUFFERS[name]
        if name == "cage_source_features_rest":
            shape = (0, self.features_rest.shape[1], 3)
        if name == "cage_lambda":
            return torch.tensor(float(self.config.interpolation), dtype=dtype, device=self.means.device)
        return torch.zeros(shape, dtype=dtype, device=self.means.device)

    @property
    def has_cage(self) -> bool:
        """Whether the loaded checkpoint carries a cage deformation for the current Gaussians."""
        n = self.num_points
        return n > 0 and all(getattr(self, name).shape[0] == n for name in PER_GAUSSIAN_BUFFERS)

    @property
    def interpolation(self) -> float:
        """The λ the Gaussians currently hold."""
        return self._lambda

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
        return torch.lerp(self.cage_source_verts, self.cage_deformed_verts, float(lam))

    def load_state_dict(self, dict: Mapping[str, Any], **kwargs: Any):  # type: ignore[override]
        """Load a checkpoint, resizing the `cage_*` buffers to the checkpoint's shapes.

        A checkpoint without the buffers (plain splatfacto) gets empty ones, so a strict load passes
        and the cage controls stay hidden. Nothing is recomputed: the Gaussians are the checkpoint's.
        """
        state = dict
        self.selection_box = None
        for key in [k for k in self._buffers if k in SELECTION_BUFFERS]:
            del self._buffers[key]
        for key in [k for k in state if k in SELECTION_BUFFERS]:
            value = torch.as_tensor(state.pop(key)).detach().to(device=self.device, dtype=torch.float32)
            self.register_buffer(key, value, persistent=True)
            self.selection_box = {**(self.selection_box or {}), key[len(SELECTION_BOX_PREFIX) :]: value}
        for name, (_, dtype) in CAGE_BUFFERS.items():
            if name in state:
                value = state[name]
                new_dtype = torch.int64 if dtype == torch.int64 else value.dtype
                self._buffers[name] = torch.zeros(value.shape, dtype=new_dtype, device=self.device)
            else:
                self._buffers[name] = self._empty_cage_buffer(name)
                state[name] = self._buffers[name]
        self._slider_graph = None  # the captured graph read the old buffers
        self._editor = None  # its field belongs to the old Gaussians
        if self.selection_box is not None:
            state.update({SELECTION_BOX_PREFIX + k: v for k, v in self.selection_box.items()})
        result = super().load_state_dict(state, **kwargs)
        if self.cage_source_means.shape[0] > 0:
            self._check_cage_shapes()
        self._lambda = float(self.cage_lambda) if self.has_cage else float(self.config.interpolation)
        self._updates = LatestWins(self._apply_state, {"lam": self._lambda, "verts": None})
        self.lambda_slider.default_value = self._lambda
        self._sync_viewer_elements()
        return result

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
        lam = float(lam)
        if not math.isfinite(lam):
            raise ValueError(f"interpolation must be finite, got {lam}")
        with torch.no_grad():
            graph = self._slider_graph_for_update()
            if graph is not None:
                out = graph(lam)
            else:
                out = deform_at_lambda(
                    lam,
                    self.source_splats(),
                    self.cage_deformed_means,
                    self.cage_jacobian,
                    self._use_fast_path(),
                    rotate_sh=self.config.rotate_sh,
                )
            for name in ("means", "quats", "scales", "features_rest"):
                self.gauss_params[name].copy_(getattr(out, name))
        self._lambda = lam
        self._draw_cages()

    def _slider_graph_for_update(self) -> Any:
        """The CUDA graph of the fast λ update (`FastDeformGraph`), captured on first use and again
        whenever the buffers or parameters it reads were replaced; None where it does not apply
        (CPU, float64 slider, `slider_cuda_graph` off) or could not be captured (then the eager
        update runs, with one warning)."""
        if self._graph_failed or not self._graph_wanted():
            return None
        from cagegs_ns.ops.deform import DeformSettings, FastDeformGraph

        source = self.source_splats()
        graph = self._slider_graph
        if graph is None or not graph.matches(source, self.cage_deformed_means, self.cage_jacobian):
            self._slider_graph = None
            try:
                graph = FastDeformGraph(
                    source,
                    self.cage_deformed_means,
                    self.cage_jacobian,
                    DeformSettings(rotate_sh=self.config.rotate_sh),
                )
            except Exception as err:  # noqa: BLE001 - any capture failure falls back to eager
                self._graph_failed = True
                CONSOLE.print(
                    f"[yellow]λ slider: CUDA graph capture failed ({type(err).__name__}: {err}); "
                    "updating eagerly[/yellow]"
                )
                return None
            self._slider_graph = graph
        return graph

    def _graph_wanted(self) -> bool:
        return (
            bool(self.config.slider_cuda_graph) and self._use_fast_path() and self.means.device.type == "cuda"
        )

    def _use_fast_path(self) -> bool:
        if self.config.slider_precision == "auto":
            return self.means.device.type == "cuda"
        return self.config.slider_precision == "float32"

    def _on_lambda_slider(self, element: ViewerSlider) -> None:
        # Viser runs each GUI message in a worker thread; the update queue serialises them and
        # folds a burst of moves into one update to the latest value.
        lam = float(element.value)
        if self.has_cage and math.isfinite(lam):
            with self._hook_context():
                self._updates.submit(lam=lam)

    # ------------------------------------------------------------------ serialised updates

    def _gui_hook(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """Wrap a GUI callback: it runs under the viewer's callback lock (nerfstudio wraps element
        callbacks in it), which the update then need not take again; errors go to the console."""

        def hook(element: Any) -> None:
            if not self.has_cage:
                return
            with self._hook_context():
                try:
                    fn(element)
                except (ValueError, OSError) as err:
                    self._set_status(f"error: {err}")
                    CONSOLE.print(f"[bold red]cagegs: {err}")

        return hook

    @contextlib.contextmanager
    def _hook_context(self):
        previous = getattr(self._tls, "in_hook", False)
        self._tls.in_hook = True
        try:
            yield
        finally:
            self._tls.in_hook = previous

    def _apply_state(self, state: Dict[str, Any]) -> None:
        """Bring the Gaussians to ``state`` ({"lam": λ, "verts": edited cage or None}); run by
        `LatestWins`, one at a time. Off a GUI element's callback (a gizmo drag) it takes the viewer's
        callback lock, which the render thread holds while it reads the Gaussians."""
        lock = self._viewer_lock
        if lock is None or getattr(self._tls, "in_hook", False):
            lock = contextlib.nullcontext()
        with lock:
            lam = float(state["lam"])
            verts = state.get("verts")
            editor = self._editor
            changed = verts is not None and editor is not None
            changed = changed and not np.array_equal(np.asarray(verts), editor.applied_verts)
            if changed:
                editor.apply_verts(np.asarray(verts), lam)
            if changed or lam != self._lambda:
                self.set_interpolation(lam)
        self._after_update()

    def wait_updates(self, timeout: float = 30.0) -> bool:
        """Block until every requested viewer update has been applied (False on timeout)."""
        return self._updates.wait_idle(timeout)

    def _after_update(self) -> None:
        editor = self._editor
        if editor is not None and self._scene is not None and bool(self.edit_checkbox.value):
            self._scene.draw_handles(
                editor.applied_verts, editor.session.selection, editor.fold_verts, self._handle_radius()
            )
        if editor is not None:
            self._set_status(editor.status())
        if self.config.edit_state_file is not None:
            from cagegs_ns.ns.editor import write_state_file

            write_state_file(Path(self.config.edit_state_file), self)
        viewer = self._viewer
        if viewer is not None and not getattr(self._tls, "in_hook", False):
            viewer._trigger_rerender()

    def _set_status(self, text: str) -> None:
        self.status_text.value = text

    # ------------------------------------------------------------------ cage editing

    @property
    def editor(self) -> Any:
        """The `CageEditor` of this model (made on first use; editing starts from the λ = 1 cage)."""
        if not self.has_cage:
            raise ValueError("this checkpoint has no cage_* buffers (plain splatfacto): nothing to edit")
        if self._editor is None:
            from cagegs_ns.ns.editor import CageEditor

            self._editor = CageEditor(self)
            self._editor.session.mirror = str(self.mirror_dropdown.value)  # type: ignore[assignment]
        return self._editor

    def _submit_edit(self) -> None:
        self._updates.submit(verts=self.editor.session.verts.copy())

    def edit_select(self, indices: Any, add: bool = False) -> list:
        """Select cage vertices (``add``: toggle them in the selection); places the gizmo."""
        selection = self.editor.session.select(list(indices), add=add)
        self.selection_text.value = ", ".join(str(i) for i in selection)
        self._place_gizmo()
        self._after_update()
        return selection

    def edit_click(self, index: int) -> list:
        """What a click on vertex ``index`` does: select it (or all within the select radius)."""
        radius = float(self.select_radius_number.value or 0.0)
        chosen = self.editor.session.within(index, radius) if radius > 0 else [int(index)]
        return self.edit_select(chosen, add=bool(self.add_to_selection_checkbox.value))

    def edit_drag(self, position: Any, wxyz: Any = (1.0, 0.0, 0.0, 0.0)) -> None:
        """Move the selection to the gizmo pose (world units) and update the Gaussians."""
        self.editor.session.drag(np.asarray(position, dtype=np.float64), np.asarray(wxyz, dtype=np.float64))
        self._submit_edit()

    def edit_move(self, offset: Any) -> None:
        """Translate the selection by ``offset`` (world units) and update the Gaussians."""
        self.editor.session.move(np.asarray(offset, dtype=np.float64))
        self._place_gizmo()
        self._submit_edit()

    def set_cage(self, verts: Any) -> None:
        """Deform by the cage ``verts`` [V, 3] (the source's faces; one undo step)."""
        self.editor.session.set_verts(np.asarray(torch.as_tensor(verts).detach().cpu(), dtype=np.float64))
        self._submit_edit()

    def edit_undo(self) -> None:
        self.editor.session.undo()
        self._place_gizmo()
        self._submit_edit()

    def edit_reset(self) -> None:
        self.editor.session.reset()
        self._place_gizmo()
        self._submit_edit()

    def save_cage(self, path: Optional[Path] = None) -> Path:
        """Write the edited cage (λ = 1) as an OBJ usable with ``ns-cage-deform --deformed-cage``.

        Args:
            path: where (default: ``cage_edited_<time>.obj`` in the run directory).
        """
        from cagegs_ns.io.mesh import write_obj
        from cagegs_ns.ns.run_writer import default_timestamp

        if path is None:
            if self.run_dir is None:
                raise ValueError("no run directory known: pass a path")
            path = Path(self.run_dir) / f"cage_edited_{default_timestamp()}.obj"
        return write_obj(path, self.cage_deformed_verts.detach().cpu().double(), self.cage_faces.cpu())

    def _handle_radius(self) -> float:
        verts = self.cage_source_verts.detach()
        return float(self.config.edit_handle_size) * float((verts.amax(0) - verts.amin(0)).norm())

    def _place_gizmo(self) -> None:
        if self._scene is None or self._editor is None or not bool(self.edit_checkbox.value):
            return
        session = self._editor.session
        if not session.selection:
            self._scene.remove_gizmo()
            return
        verts = self.cage_source_verts.detach()
        size = GIZMO_SIZE * float((verts.amax(0) - verts.amin(0)).norm())
        self._scene.place_gizmo(session.pivot(), size)

    def _on_edit_toggle(self, element: ViewerCheckbox) -> None:
        if bool(element.value):
            editor = self.editor
            if self._lambda != 1.0:  # edits change the λ = 1 cage: show it
                self.lambda_slider.value = 1.0
                self._updates.submit(lam=1.0)
            editor.refresh_folds(1.0)
            self._after_update()
            self._place_gizmo()
        elif self._scene is not None:
            self._scene.remove_handles()

    def _on_selection_text(self, element: ViewerText) -> None:
        text = str(element.value).replace(";", ",").strip()
        indices = [int(t) for t in text.split(",") if t.strip()]
        if indices != self.editor.session.selection:
            self.edit_select(indices)

    def _on_move_button(self, element: ViewerButton) -> None:
        self.edit_move(tuple(float(c) for c in self.move_by_vec3.value))

    def _on_mirror(self, element: ViewerDropdown) -> None:
        self.editor.session.mirror = str(element.value)  # type: ignore[assignment]

    def _on_save_cage(self, element: ViewerButton) -> None:
        path = self.save_cage()
        self._set_status(f"saved the cage: {path}")
        CONSOLE.print(f"[bold green]cagegs: saved the edited cage: {path}")

    def _on_click_vertex(self, index: int) -> None:
        if bool(self.edit_checkbox.value):
            self.edit_click(index)

    def _on_gizmo(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        if self._editor is not None and self._editor.session.selection:
            self.edit_drag(position, wxyz)

    # ------------------------------------------------------------------ rendering

    def get_outputs(self, camera: Any) -> Dict[str, Any]:  # type: ignore[override]
        """Splatfacto's rendering; in the viewer without CUDA (gsplat cannot run) a preview of the
        centres (`cpu_preview`, set when the viewer is set up; elsewhere a CPU render fails as in
        splatfacto)."""
        if self.cpu_preview and self.device.type != "cuda" and not self.training:
            from cagegs_ns.ns.editor import preview_outputs

            return preview_outputs(self, camera)
        return super().get_outputs(camera)

    # ------------------------------------------------------------------ viewer glue

    def _sync_viewer_elements(self) -> None:
        """Show the cage controls only when there is a cage (before or after GUI install)."""
        enabled = self.has_cage
        elements = (
            self.lambda_slider,
            self.show_cages_checkbox,
            self.write_run_button,
        ) + self._edit_elements()
        for element in elements:
            element.visible = enabled
            element.disabled = not enabled
            if element.gui_handle is not None:
                element.set_visible(enabled)
                element.set_disabled(not enabled)
        self.status_text.disabled = True
        if self.status_text.gui_handle is not None:
            self.status_text.set_disabled(True)

    def _on_viewer_setup(self, viewer: Any) -> None:
        log_filename = getattr(viewer, "log_filename", None)
        if self.run_dir is None and log_filename is not None:
            self.run_dir = Path(log_filename).parent
        self._viewer = viewer
        self._viewer_lock = getattr(viewer, "train_lock", None)
        self.cpu_preview = True
        server = self._viser_server()
        if server is not None:
            from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

            from cagegs_ns.ns.editor import EditorScene

            self._scene = EditorScene(
                server, VISER_NERFSTUDIO_SCALE_RATIO, self._on_click_vertex, self._on_gizmo
            )
            if self.device.type != "cuda":
                self._cpu_note = server.gui.add_markdown(CPU_NOTE)
        self._draw_cages()

    def _viser_server(self) -> Any:
        return getattr(self.viewer_control, "viser_server", None)

    def _on_show_cages(self, element: ViewerCheckbox) -> None:
        self._draw_cages()
        self._after_update()

    def _draw_cages(self) -> None:
        """Add / update / remove the cage wireframes in the viewer's scene (no-op without a viewer).

        The cages are `add_mesh_simple(..., wireframe=True)` nodes (viser 0.2.7 has no line-segment
        primitive) in the viewer's scene frame, i.e. world coordinates times
        `VISER_NERFSTUDIO_SCALE_RATIO`, like nerfstudio's own camera frustums and point clouds.
        """
        server = self._viser_server()
        if server is None:
            return
        if not (self.has_cage and self.cage_faces.shape[0] > 0 and bool(self.show_cages_checkbox.value)):
            for handle in self._cage_nodes.values():
                handle.remove()
            self._cage_nodes.clear()
            if self._scene is not None:
                self._scene.remove_box()
            return
        from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

        faces = self.cage_faces.detach().cpu().numpy().astype(np.uint32)
        if self._scene is not None and self.selection_box is not None:
            box = {k: v.detach().cpu().double().numpy() for k, v in self.selection_box.items()}
            if {"center", "rotation", "scale"} <= set(box):
                self._scene.draw_box(box["center"], box["rotation"], box["scale"])
        cages = {"/cagegs/deformed_cage": (self.cage_verts_at(self._lambda), (255, 140, 0))}
        if "/cagegs/source_cage" not in self._cage_nodes:
            cages["/cagegs/source_cage"] = (self.cage_source_verts, (90, 160, 255))
        for name, (verts, color) in cages.items():
            self._cage_nodes[name] = server.scene.add_mesh_simple(
                name,
                vertices=verts.detach().cpu().numpy().astype(np.float32) * VISER_NERFSTUDIO_SCALE_RATIO,
                faces=faces,
                color=color,
                wireframe=True,
            )

    def _on_write_run(self, element: ViewerButton) -> None:
        editor = self._editor
        if editor is not None and editor.folds and not bool(self.allow_folds_checkbox.value):
            message = (
                f"not written: the edited cage folds {editor.folds} Gaussians (det J <= 0; vertices "
                f"{', '.join(str(i) for i in editor.fold_verts[:8])}); tick '{ALLOW_FOLDS_NAME}' to write anyway"
            )
            self._set_status(message)
            CONSOLE.print(f"[bold red]cagegs: {message}")
            return
        if self.run_dir is None:
            CONSOLE.print("[bold red]cagegs: no run directory known; cannot write a run")
            return
        try:
            out = self.write_run_at_current_lambda(self.run_dir)
        except (ValueError, OSError) as e:  # viser runs callbacks in a thread pool that drops exceptions
            CONSOLE.print(f"[bold red]cagegs: could not write the run: {e}")
            return
        CONSOLE.print(f"[bold green]cagegs: wrote the run at λ={self._lambda:.3f}: {out}")
        self._set_status(f"wrote the run: {out.parent}")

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
        return write_run_at_lambda(run_dir, self)


# ---------------------------------------------------------------------- λ maths


def deform_at_lambda(
    lam: float,
    source: Splats,
    deformed_means: Tensor,
    jacobian: Tensor,
    fast: bool = False,
    rotate_sh: bool = True,
) -> Splats:
    """Gaussians deformed by the λ-interpolated cage map (DESIGN §4, §7), via `cagegs_ns.ops.deform`.

    μ(λ) = λ·μ' + (1−λ)·μ and J(λ) = λ·J + (1−λ)·I; quats and scales from the SVD of J(λ)·R·S, SH
    rotated by the polar rotation of J(λ); opacities and features_dc unchanged.

    Args:
        lam: interpolation weight (0 = source, 1 = deformed; others extrapolate).
        source: the N source Gaussians.
        deformed_means: [N, 3] deformed centres μ' at λ = 1.
        jacobian: [N, 3, 3] J = ∂μ'/∂μ at λ = 1.
        fast: `apply_deformation_fast` (maths in the inputs' dtype: Jacobi SVD, 12 SH directions)
            instead of the float64 reference `apply_deformation`.
        rotate_sh: rotate features_rest by the polar rotation of J(λ) (False keeps the source's).

    Returns:
        The Gaussians at λ, in the dtypes and on the device of `source`.
    """
    from cagegs_ns.ops.deform import DeformField, DeformSettings, apply_deformation, apply_deformation_fast

    settings = DeformSettings(rotate_sh=rotate_sh)
    if fast:
        return apply_deformation_fast(source, deformed_means, jacobian, lam, settings)
    every = torch.ones(source.num, dtype=torch.bool, device=source.means.device)
    field = DeformField(deformed_means=deformed_means, jacobian=jacobian, inside=every, finite=every)
    return apply_deformation(source, field, lam, settings)[0]


# ---------------------------------------------------------------------- run writer

_NOT_COPIED = ("config.yml", "deform_report.json", "dataparser_transforms.json", "viewer_log_filename.txt")
"""Top-level files of a run that `write_run` writes itself (or that are the viewer's own log)."""


def write_run_at_lambda(run_dir: Path, model: CageGSModel) -> Path:
    """Write `model`'s current Gaussians as a new cagegs run beside `run_dir`, via `write_run`.

    The new run is `<output_dir>/<experiment>/cagegs/<now>` (a sibling when `run_dir` is a cagegs
    run): the source config and checkpoint with the Gaussians replaced, the model's `cage_*` buffers
    (with `cage_lambda` = the current λ) and the source run's other top-level files (cages, ...).

    Args:
        run_dir: the run the model was loaded from (`<output_dir>/<experiment>/<method>/<timestamp>`).
        model: the loaded model.

    Returns:
        The new run's config.yml.
    """
    from cagegs_ns.io.checkpoint import (
        find_latest_checkpoint,
        load_splatfacto_checkpoint,
        splats_from_pipeline_state,
    )
    from cagegs_ns.ns.run_writer import default_timestamp, write_run

    run_dir = Path(run_dir).resolve()
    config_path = run_dir / "config.yml"
    source_ckpt, _, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config_path))
    source_ckpt["pipeline"] = {
        k: v for k, v in source_ckpt["pipeline"].items() if not k.removeprefix("_model.").startswith("cage_")
    }
    gauss = {f"_model.gauss_params.{k}": v.detach().cpu() for k, v in model.gauss_params.items()}
    buffers = {name: getattr(model, name).detach().cpu() for name in CAGE_BUFFERS}
    buffers["cage_lambda"] = torch.tensor(model.interpolation, dtype=torch.float32)
    for key, value in (model.selection_box or {}).items():
        buffers[SELECTION_BOX_PREFIX + key] = value.detach().cpu()
    files = {
        p.name: p.read_bytes() for p in sorted(run_dir.iterdir()) if p.is_file() and p.name not in _NOT_COPIED
    }
    if model._editor is not None:  # the cage the buffers now hold
        from cagegs_ns.io.mesh import obj_text

        files["cage_deformed.obj"] = obj_text(
            model.cage_deformed_verts.detach().cpu().double(), model.cage_faces.cpu(),
            header="cagegs_ns deformed cage (lambda=1), edited in the viewer",
        ).encode()  # fmt: skip
    output_dir, experiment = run_dir.parents[2], run_dir.parents[1].name
    stamp = timestamp = default_timestamp()
    i = 0
    while (output_dir / experiment / "cagegs" / timestamp).exists():
        i += 1
        timestamp = f"{stamp}_{i}"
    return write_run(
        config_path,
        output_dir,
        experiment,
        splats_from_pipeline_state(gauss, "model"),
        method_name="cagegs",
        timestamp=timestamp,
        extra_buffers=buffers,
        files=files,
        report={"written_by": "cagegs viewer: Write run at current λ", "source_run": str(run_dir)},
        source_ckpt=source_ckpt,
        interpolation=model.interpolation,
    )
