"""The selection stage: which source samples shape the cage (crop box, density filter), or which
Gaussians are the object in its scene (an oriented box, or the object the default selection finds;
:mod:`cagegs_ns.select`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import torch

from cagegs_ns.job.report import JsonDict
from cagegs_ns.job.results import SelectionResult
from cagegs_ns.job.spec import SelectionSpec
from cagegs_ns.job.stages import CONSOLE
from cagegs_ns.select.settings import sample_filter
from cagegs_ns.types import Splats

if TYPE_CHECKING:
    from cagegs_ns.cameras import PinholeCamera
    from cagegs_ns.select import Box


def _filter_sparse_samples(
    points: torch.Tensor,
    source_filter: Literal["none", "density"],
    device: torch.device | None = None,
    crop_hint: bool = True,
) -> tuple[torch.Tensor, str | None, JsonDict]:
    """Split the samples into a dense core and scattered Gaussians; with ``density`` keep the core.
    The neighbour search runs on ``device`` (default: the points'; on a GPU it needs no scipy).
    ``crop_hint``: the warning may suggest a crop box (not within an oriented box).
    Returns (samples, a warning or None, report)."""
    from cagegs_ns.targets import split_sparse_samples

    split = split_sparse_samples(points if device is None else points.to(device))
    split = replace(split, dense=split.dense.to(points.device))
    info: JsonDict = {"filter": source_filter, "split": split.split}
    if not split.split:
        return points, None, info
    lo, hi = split.bbox_dense
    pad = [0.05 * (b - a) for a, b in zip(lo, hi, strict=True)]
    box = [a - d for a, d in zip(lo, pad, strict=True)] + [b + d for b, d in zip(hi, pad, strict=True)]
    info.update(
        sparse_fraction=split.sparse_fraction,
        spacing_dense=split.spacing_dense,
        spacing_sparse=split.spacing_sparse,
        dense_bbox_padded=box,
    )
    what = (
        f"{split.sparse_fraction:.0%} of the source samples are scattered Gaussians (k-NN spacing "
        f"{split.spacing_sparse:.3g} against {split.spacing_dense:.3g} in the dense core)"
    )
    if source_filter == "density":
        info["dropped"] = int((~split.dense).sum())
        return (
            points[split.dense],
            f"{what}: the cage is learned from the core (--source-filter density)",
            info,
        )
    crop = f" or --crop-box {' '.join(f'{v:.3g}' for v in box)}" if crop_hint else ""
    return (points, f"{what}; they shape the cage too: --source-filter density{crop} leaves them out", info)


def select(
    splats: Splats,
    selection: SelectionSpec,
    *,
    seed: int = 0,
    density_check: bool = True,
    device: torch.device | None = None,
    source_config: Path | None = None,
    source_up: str = "y",
) -> SelectionResult:
    """The object in its scene (an oriented box, or with ``select="auto"`` and no crop box the object
    :func:`find_source_object` finds), else opacity-weighted source samples inside the crop box,
    optionally without scattered Gaussians.

    Args:
        splats: the source Gaussians.
        selection: crop box, density filter, number of samples.
        seed: sampling seed.
        density_check: look for scattered Gaussians (warn, or drop them with the density filter).
        device: where the density check searches neighbours (default: the samples' device).
        source_config: the source run (its training cameras find the object).
        source_up: the source's up axis.
    """
    from cagegs_ns.targets import sample_source_points

    obb = selection.box()
    if obb is not None:
        return select_object_in_scene(splats, selection, obb, seed=seed)
    if selection.select == "auto" and selection.crop_box is None:
        found = find_source_object(
            splats, selection, seed=seed, source_config=source_config, source_up=source_up
        )
        if found is not None:
            return found
    box = selection.crop_box
    crop = None if box is None else (tuple(box[:3]), tuple(box[3:]))
    points = sample_source_points(splats, selection.num_samples, crop_box=crop, seed=seed)
    if not density_check:
        return SelectionResult(points)
    points, note, info = _filter_sparse_samples(points, sample_filter(selection.source_filter, False), device)
    return SelectionResult(points, info, [note] if note else [])


ALL_IN_BOX = 0.99
"""The found object's box holding this share of the Gaussians or more leaves nothing to keep apart:
the job then deforms every Gaussian (as ``--select all``)."""


def find_source_object(
    splats: Splats,
    selection: SelectionSpec,
    *,
    seed: int = 0,
    source_config: Path | None = None,
    source_up: str = "y",
) -> SelectionResult | None:
    """The default selection: the object found by
    :func:`cagegs_ns.select.objects.find_object` (with the run's training cameras where its dataset is
    here) as one, so that only it moves (:func:`select_object_in_scene`). None when the found box
    holds nearly every Gaussian (:data:`ALL_IN_BOX`): then nothing needs keeping apart."""
    from cagegs_ns.select.objects import find_object, run_cameras

    cameras, why = (None, "the source is a .ply") if source_config is None else run_cameras(source_config)
    found = find_object(splats.means, splats.opacities, cameras, up=source_up)
    found.report["cameras_unavailable"] = why
    share = float(found.box.within(splats.means).double().mean())
    found.report["share_in_box"] = share
    how = (
        f"what the {len(cameras)} training cameras look at" if found.method == "cameras" else "the dense core"
    )
    if not found.separates:
        CONSOLE.print(
            f"[bold]object[/bold] {how}: no scattered Gaussians around it (spacing outside its box "
            f"{found.report['outside_spacing_ratio']:.2g}x the inside's), all are deformed"
        )
        return None
    if share >= ALL_IN_BOX:
        CONSOLE.print(
            f"[bold]object[/bold] {how}: its box holds {share:.1%} of the Gaussians, all are deformed"
        )
        return None
    CONSOLE.print(
        f"[bold]object[/bold] found as {how}: a core of {found.report['core']:,} opaque Gaussians, box "
        f"{found.report['box_flags']} (--select all deforms every Gaussian; --obb-* sets the box)"
    )
    if found.method != "cameras" and selection.scene.support == "auto":
        # Without cameras nothing says where a floor would be: a layer of floaters under an object
        # (or its own flat base) would pass for one, so the whole box content is the object.
        selection = replace(selection, scene=replace(selection.scene, support="none"))
        found.report["support"] = "none (no cameras)"
    if cameras and selection.scene.support_up == "auto":
        # the cameras look down on the object: its support lies on their far side
        from cagegs_ns.select.objects import look_at_point

        c2w = torch.stack([c.camera_to_world for c in cameras]).to(torch.float64)
        towards = (c2w[:, :3, 3] - look_at_point(c2w)).mean(0)
        along = found.box.rotation_matrix.T @ towards
        k = int(along.abs().argmax())
        axis = f"{'-' if float(along[k]) < 0 else ''}{'xyz'[k]}"
        selection = replace(selection, scene=replace(selection.scene, support_up=axis))
        found.report["up_from_cameras"] = axis
    result = select_object_in_scene(splats, selection, found.box, seed=seed, core=found.core, cameras=cameras)
    result.object_report = found.report
    result.notes[:0] = found.notes
    if why is not None and source_config is not None:
        result.notes.insert(0, f"the object was found without cameras: {why}")
    return result


def select_object_in_scene(
    splats: Splats,
    selection: SelectionSpec,
    box: Box,
    *,
    seed: int = 0,
    core: torch.Tensor | None = None,
    cameras: list[PinholeCamera] | None = None,
) -> SelectionResult:
    """The object in an oriented box: support plane, object Gaussians, and the dense core of the
    object's samples (:func:`cagegs_ns.select.select_object`; scattered Gaussians in the box shape
    neither the cage nor its base, unless ``source_filter`` is ``none``). With ``core`` ([N] bool)
    the cage's samples come from the object's Gaussians in it; ``cameras`` (the training cameras,
    if known) are kept for the result guard."""
    from cagegs_ns.select import object_samples, select_object

    scene = select_object(splats.means, splats.opacities, box, selection.scene, seed=seed)
    sampled = scene
    if core is not None and int((scene.moving & core).sum()) >= selection.scene.min_gaussians:
        sampled = replace(scene, moving=scene.moving & core)
    points = object_samples(splats, sampled, selection.num_samples, seed=seed)
    source_filter = sample_filter(selection.source_filter, True)
    points, note, info = _filter_sparse_samples(points, source_filter, crop_hint=False)
    r = scene.report
    where = (
        "no support plane"
        if scene.plane is None
        else f"support plane along the box's {scene.plane.axis} axis ({r['support']:,} Gaussians on it stay)"
    )
    CONSOLE.print(
        f"[bold]selection[/bold] {r['in_box']:,} of {r['num_gaussians']:,} Gaussians in the box, "
        f"{r['object']:,} of them the object; {where}; the {r['untouched_outside_box']:,} outside stay as they are"
    )
    notes = list(scene.warnings) + ([note] if note else [])
    return SelectionResult(points, info, notes, scene, cameras, scene_report=dict(r))


def selection_figure(
    splats: Splats, selection: SelectionResult, *, title: str | None = None
) -> Callable[[], bytes]:
    """``selection.png``'s drawing: the Gaussians that move (red) among the others and the box
    (:func:`cagegs_ns.select.objects.selection_drawing`: gathered now, drawn when called)."""
    from cagegs_ns.select.objects import selection_drawing

    scene = selection.scene
    r = scene.report
    head = f"{title} — " if title else ""
    text = f"{head}{r['object']:,} of {r['num_gaussians']:,} Gaussians move; {scene.box.describe()}"
    return selection_drawing(splats.means, splats.opacities, scene.box, scene.moving, title=text)


def selected_objects(
    splats: Splats, settings: SelectionSpec, selection: SelectionResult | None
) -> torch.Tensor | None:
    """[N] bool: the Gaussians of the selected object (the oriented box's object, the crop box's
    content), None when nothing is selected (every Gaussian)."""
    if selection is not None and selection.scene is not None:
        return selection.scene.moving.cpu()
    if settings.crop_box is not None:
        from cagegs_ns.select import AxisBox

        return AxisBox.from_flag(settings.crop_box).within(splats.means).cpu()
    return None
