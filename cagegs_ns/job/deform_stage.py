"""The deformation stage: every Gaussian through the cage pair (:func:`deform`), or only the
object's in its scene (:func:`deform_in_scene`); the result guard (:func:`guard_result`) and the
files beside the result (:func:`report_files`: cages, report figure)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from cagegs_ns.job.report import JsonDict, JsonValue
from cagegs_ns.job.results import CageResult, DeformResult, SelectionResult
from cagegs_ns.job.stages import CONSOLE
from cagegs_ns.ops.deform import DeformField, DeformSettings, deform_splats, interpolate_cage
from cagegs_ns.select import SelectionSettings
from cagegs_ns.threads import Background
from cagegs_ns.types import Cage, Splats

if TYPE_CHECKING:
    from cagegs_ns.guard import Verdict


def deform(
    splats: Splats,
    cage_src: Cage,
    cage_dst: Cage,
    settings: DeformSettings,
    *,
    device: torch.device | str = "cpu",
    seed: int = 0,
) -> DeformResult:
    """Every Gaussian through the cage pair at ``settings.interpolation`` (see
    :func:`cagegs_ns.ops.deform.deform_splats`); warns about Gaussians outside the source cage,
    folded regions (det J <= 0) and non-finite inputs."""
    dev = torch.device(device)
    out, field_, stats = deform_splats(
        splats.to(dev), cage_src.to(dev), cage_dst.to(dev), settings, seed=seed
    )
    notes: list[str] = []
    n = splats.num
    n_out = field_.num_outside
    if n_out:
        verb = "kept as they are" if settings.outside == "keep" else "deformed by extrapolation"
        notes.append(f"{n_out:,} of {n:,} Gaussians lie outside the source cage ({verb}; --outside)")
    notes += _fold_and_nonfinite_notes(stats)
    return DeformResult(out.to("cpu"), field_, settings, stats, notes)


def _fold_and_nonfinite_notes(stats: dict[str, JsonValue]) -> list[str]:
    """The warnings of a deformation's statistics: folded Gaussians (det J <= 0), non-finite inputs."""
    notes = []
    if stats.get("det_nonpositive", 0):
        notes.append(
            f"{stats['det_nonpositive']:,} Gaussians have det J <= 0: the deformed cage folds over itself "
            "there (inverted cage)"
        )
    if stats.get("nonfinite_inputs", 0):
        notes.append(
            f"{stats['nonfinite_inputs']:,} Gaussians had NaN/inf parameters in the source and were left untouched"
        )
    return notes


def deform_in_scene(
    splats: Splats,
    selection: SelectionResult,
    cages: CageResult,
    settings: DeformSettings,
    scene_settings: SelectionSettings,
    *,
    device: torch.device | str = "cpu",
    seed: int = 0,
) -> tuple[DeformResult, JsonDict]:
    """Only the object's Gaussians through the cage (:func:`cagegs_ns.select.deform_scene`), after
    the deformed cage is placed on the support (:func:`cagegs_ns.select.place_cages`, which updates
    ``cages.cage_dst``). Returns the result and the report's ``selection`` additions."""
    from cagegs_ns.select import deform_scene, lowest_point_report, place_cages

    scene = selection.scene
    cages.cage_dst, base = place_cages(
        scene, selection.points, cages.cage_src, cages.cage_dst, scene_settings
    )
    if base["pinned"]:
        CONSOLE.print(
            f"[bold]base[/bold] kept on the support: the deformed object moved by {base['shift_along_up']:.4g} "
            "along the support's normal (--base free leaves it where the cage put it)"
        )
    dev = torch.device(device)
    out = deform_scene(
        splats.to(dev),
        scene,
        cages.cage_src.to(dev),
        cages.cage_dst.to(dev),
        settings,
        scene_settings,
        seed=seed,
    )
    stats = dict(out.stats)
    added = {"base": base, "fades": stats.pop("fade_widths")}
    added.update(lowest_point_report(splats.means, out.splats.means.cpu(), scene))
    moving = scene.moving.to(dev)
    field_ = DeformField(out.deformed_means, out.jacobian, moving, torch.ones_like(moving), dict(stats))
    notes: list[str] = []
    n_out = stats["object_outside_source_cage"]
    if n_out:
        verb = "kept as they are" if settings.outside == "keep" else "deformed by extrapolation"
        notes.append(
            f"{n_out:,} of the object's {stats['num_deformed']:,} Gaussians lie outside the source cage ({verb}; --outside)"
        )
    notes += _fold_and_nonfinite_notes(stats)
    stats["num_outside"] = n_out
    return DeformResult(out.splats.to("cpu"), field_, settings, stats, notes), added


def guard_result(
    splats: Splats, result: DeformResult, cages: CageResult, selection: SelectionResult | None
) -> Verdict:
    """:func:`cagegs_ns.guard.check_result` of a deformation: the Gaussians it moved (the object's
    in a scene, else all), the training cameras where the selection read them, and an image
    target's IoUs."""
    from cagegs_ns.guard import check_result

    if selection is not None and selection.scene is not None:
        moved = selection.scene.moving
    else:
        moved = torch.ones(splats.num, dtype=torch.bool)
    return check_result(
        splats.means,
        splats.scales,
        splats.opacities,
        result.splats.means,
        result.splats.scales,
        moved=moved,
        det_nonpositive=int(result.stats.get("det_nonpositive", 0)),
        cameras=None if selection is None else selection.cameras,
        image_report=cages.image_target,
    )


def report_files(
    cages: CageResult,
    lam: float,
    *,
    source_points: torch.Tensor | None = None,
    report_png: bool = True,
    title: str | None = None,
    background: bool = False,
    target_mesh: tuple[np.ndarray, np.ndarray, str] | None = None,
) -> dict[str, bytes | str | Callable[[], bytes]]:
    """The files beside the result: cages as OBJ (``cage_interpolated.obj`` when λ ≠ 1) and the
    report PNG (``deform_report.png``: the learned, manual or fitted cages over the source).

    With ``background`` the PNG is drawn in a thread that overlaps what the caller does next, and
    its entry is a function that waits for the bytes (and raises the drawing's error), which
    :func:`~cagegs_ns.job.write` and ``write_run`` call when they write the file. ``target_mesh`` (a proxy
    target's vertices, faces and label) is drawn in a row of its own."""
    from cagegs_ns.cage.report import cage_report_drawing, report_drawing
    from cagegs_ns.io.mesh import obj_text

    cs, cd = cages.cage_src, cages.cage_dst
    files: dict[str, bytes | str | Callable[[], bytes]] = {
        "cage_source.obj": obj_text(cs.verts, cs.faces, header="cagegs_ns source cage"),
        "cage_deformed.obj": obj_text(cd.verts, cd.faces, header="cagegs_ns deformed cage (lambda=1)"),
    }
    if lam != 1.0:
        at = interpolate_cage(cs, cd, lam)
        files["cage_interpolated.obj"] = obj_text(
            at.verts, at.faces, header=f"cagegs_ns cage at lambda={lam}"
        )
    if cages.png is not None:
        files["deform_report.png"] = cages.png
    elif report_png and source_points is not None:
        if cages.learned is not None:
            draw = report_drawing(
                cages.learned, source_points, cages.target_points, title=title, target_mesh=target_mesh
            )
        else:
            draw = cage_report_drawing(cs, cd, source_points, title=title)
        files["deform_report.png"] = (
            Background(draw, name="cagegs-report-png").result if background else draw()
        )
    return files
