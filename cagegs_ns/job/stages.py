"""The job's first and last stages: :func:`plan` (check every input cheaply, decide where the output
goes), :func:`resolve_target` (the target shape, the image targets, or the manual cage pair),
:func:`load_source` (the source Gaussians) and :func:`write` (the new run and/or the .ply).

The stages between them are in :mod:`cagegs_ns.job.select_stage` (which samples shape the cage),
:mod:`cagegs_ns.job.cage_stage` (the cage pair) and :mod:`cagegs_ns.job.deform_stage` (the
Gaussians through it).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from rich.console import Console

from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import SilhouetteFitConfig
from cagegs_ns.job.report import JsonDict, TargetFrame, TargetReport, jsonable
from cagegs_ns.job.results import CageResult, DeformResult, Plan, SourceResult, TargetResult, WriteResult
from cagegs_ns.job.spec import Job, ManualCages, Output, Source, Target
from cagegs_ns.ops.deform import check_lambda
from cagegs_ns.proxy import ProxySettings
from cagegs_ns.types import Cage

if TYPE_CHECKING:
    from cagegs_ns.cameras import PinholeCamera
    from cagegs_ns.select import Box

CONSOLE = Console(stderr=True, soft_wrap=True)
"""Where the job's stages print their progress and warnings (stderr)."""


def pick_device(name: str) -> torch.device:
    """``auto`` → CUDA when available, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise CageGSError("--device cuda was given but no CUDA device is available (use --device auto/cpu)")
    return torch.device(name)


def _is_inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def _check_ply_output(out: Path, source: Path) -> None:
    out = Path(out)
    if out.resolve() == source.resolve():
        raise CageGSError(f"--output-ply {out} would overwrite the source")
    if source.is_dir() and _is_inside(out, source):
        raise CageGSError(f"--output-ply {out} is inside the source run {source}")
    if not out.resolve().parent.is_dir():
        raise FileNotFoundError(f"folder of --output-ply does not exist: {out.parent}")


def plan(job: Job) -> Plan:
    """Checks every input cheaply and decides where the output goes.

    Raises:
        CageGSError: a contradictory or invalid setting (one line, names the flag).
        FileNotFoundError: a named input does not exist.
    """
    from cagegs_ns.image.target import classify_target
    from cagegs_ns.io.checkpoint import find_latest_checkpoint
    from cagegs_ns.io.config_peek import check_splatfacto_config, run_root_of

    src, tgt, cages, out = job.source, job.target, job.cages, job.output
    if (src.config is None) == (src.ply is None):
        raise CageGSError("give exactly one source: --load-config CONFIG.yml or --load-ply FILE.ply")
    check_lambda(job.deform.interpolation, "--interpolation")
    if tgt.yaw != "auto" and not math.isfinite(tgt.yaw):
        raise CageGSError(f"--target-yaw must be a finite number of degrees or auto, got {tgt.yaw}")
    manual = cages.given
    if manual and (cages.source is None or cages.deformed is None):
        raise CageGSError("a manual deformation needs both --source-cage and --deformed-cage")
    if manual and (tgt.path is not None or tgt.text is not None):
        raise CageGSError("give either --target (learn a cage) or --source-cage/--deformed-cage, not both")
    if not manual and tgt.path is None and tgt.text is None:
        raise CageGSError("nothing to deform to: give --target PATH, or --source-cage A --deformed-cage B")
    target_kind = "manual"
    if not manual:
        target_kind = classify_target(
            tgt.path,
            tgt.kind,
            tgt.camera,
            tgt.camera_json,
            tgt.text,
            tgt.proxy_generator,
            source_config=src.config,
            image_proxy=tgt.image_proxy,
        )
    for flag, p in (
        ("--target", tgt.path),
        ("--source-cage", cages.source),
        ("--deformed-cage", cages.deformed),
    ):
        if p is not None and not Path(p).exists():
            raise FileNotFoundError(f"{flag} not found: {p}")
    if job.selection.num_samples < 100:
        raise CageGSError(f"--num-samples must be at least 100, got {job.selection.num_samples}")
    if tgt.transform is not None and len(tgt.transform) != 16:
        raise CageGSError(f"--target-transform needs 16 numbers (row-major 4x4), got {len(tgt.transform)}")
    if job.selection.crop_box is not None:
        from cagegs_ns.select.boxes import AxisBox

        AxisBox.from_flag(job.selection.crop_box)  # checks the crop box's values
    job.selection.box()  # checks the oriented box's flags
    if job.runtime.threads is not None and job.runtime.threads < 1:
        raise CageGSError(f"--threads must be at least 1, got {job.runtime.threads}")
    device = pick_device(job.runtime.device)
    if target_kind == "proxy":
        from cagegs_ns.image.target import proxy_generator_name
        from cagegs_ns.proxy import check_proxy_ready

        name = proxy_generator_name(tgt.text, tgt.proxy_generator, tgt.image_proxy)
        check_proxy_ready(name, tgt.text, tgt.path, job.proxy, str(device))

    if src.ply is not None:
        ply = Path(src.ply)
        if not ply.is_file():
            raise FileNotFoundError(f"--load-ply not found: {ply}")
        if out.output_ply is None:
            raise CageGSError("with --load-ply, give --output-ply OUT.ply (there is no run to write beside)")
        _check_ply_output(out.output_ply, ply)
        return Plan(device, target_kind)

    config_path = Path(src.config)
    cfg = check_splatfacto_config(config_path)
    find_latest_checkpoint(config_path)  # raises a clear error when there is none
    run_dir_src = config_path.resolve().parent
    root, exp = run_root_of(config_path, cfg)
    output_root = Path(out.output_dir).resolve() if out.output_dir is not None else root
    experiment = out.experiment_name or exp
    timestamp = out.timestamp or datetime.now().strftime("%Y-%m-%d_%H%M%S")
    run_dir = output_root / experiment / out.method / timestamp
    if _is_inside(run_dir, run_dir_src):
        raise CageGSError(f"the output run {run_dir} would be inside the source run {run_dir_src}")
    if run_dir.exists():
        raise CageGSError(f"the output run {run_dir} already exists (choose another --timestamp)")
    if out.output_ply is not None:
        _check_ply_output(out.output_ply, run_dir_src)
    return Plan(device, target_kind, run_dir, output_root, experiment, timestamp)


def read_manual_cages(source: Path, deformed: Path) -> tuple[Cage, Cage, list[str]]:
    """Reads and checks a manual cage pair; returns (source cage, deformed cage, warnings)."""
    from cagegs_ns.io.mesh import cage_is_closed_manifold, cage_signed_volume, read_cage

    notes: list[str] = []
    cs, cd = read_cage(source), read_cage(deformed)
    for flag, c, p in (("--source-cage", cs, source), ("--deformed-cage", cd, deformed)):
        if not torch.isfinite(c.verts).all():
            raise CageGSError(f"{flag} {p} has non-finite vertex coordinates")
    ok, why = cage_is_closed_manifold(cs)
    if not ok:
        raise CageGSError(f"--source-cage {source} is not a closed manifold: {why}")
    if cs.verts.shape != cd.verts.shape or cs.faces.shape != cd.faces.shape:
        raise CageGSError(
            f"--deformed-cage has {cd.num_verts} vertices / {cd.faces.shape[0]} faces, "
            f"--source-cage has {cs.num_verts} / {cs.faces.shape[0]}: they must match"
        )
    if not torch.equal(cs.faces, cd.faces):
        raise CageGSError("--deformed-cage has other faces than --source-cage: edit vertex positions only")
    if cage_signed_volume(cs) < 0:
        notes.append("source cage was wound inward; flipped both cages to outward winding")
        flipped = cs.faces[:, [0, 2, 1]]
        cs, cd = Cage(cs.verts, flipped), Cage(cd.verts, flipped)
    return cs, cd, notes


def _run_cameras(config: Path | str, indices: list[int]) -> list[PinholeCamera]:
    """The run's training cameras of ``indices``, read through its nerfstudio dataparser."""
    from cagegs_ns.ns.cameras import cameras_from_run

    return [c for c, _ in cameras_from_run(config, indices)]


def resolve_target(
    target: Target,
    cages: ManualCages | None = None,
    *,
    num_samples: int = 30_000,
    seed: int = 0,
    source_up: str = "y",
    source_config: Path | None = None,
    silhouette: SilhouetteFitConfig | None = None,
    kind: str | None = None,
    proxy: ProxySettings | None = None,
    device: str = "cpu",
) -> TargetResult:
    """The target of the job: a sampled shape, image targets, or the manual cage pair.

    Args:
        target: the target settings.
        cages: a manual cage pair (then ``target`` is unused).
        num_samples: target samples to draw.
        seed: seed of the target sampling.
        source_up: the source's up axis; a target with an up axis is turned onto it.
        source_config: the source run (image targets use its cameras).
        silhouette: settings of the image targets' fit (mask resolution, ...).
        kind: the target kind from :func:`plan` (detected when None).
        proxy: settings of a text or image target's proxy generator.
        device: where a proxy generator runs.
    """
    if cages is not None and cages.given:
        cs, cd, notes = read_manual_cages(Path(cages.source), Path(cages.deformed))
        return TargetResult("manual", manual=(cs, cd), notes=notes)
    from cagegs_ns.image.target import ImageTargetSpec, classify_target, resolve_image_or_text_target

    if kind is None:
        kind = classify_target(
            target.path, target.kind, target.camera, target.camera_json, target.text, target.proxy_generator,
            source_config=source_config, image_proxy=target.image_proxy,
        )  # fmt: skip
    result = TargetResult("shape", path=None if target.path is None else Path(target.path))
    shape_path = target.path
    up = target.up
    if kind != "shape":
        work = tempfile.TemporaryDirectory(prefix="cagegs_target_")
        proxy_report: JsonDict = {}
        resolved = resolve_image_or_text_target(
            target.path, target.kind, target.camera, target.camera_json, target.text, target.proxy_generator,
            source_config=source_config, work_dir=work.name, config=silhouette, image_proxy=target.image_proxy,
            proxy_settings=proxy, device=device, proxy_report=proxy_report, run_cameras=_run_cameras,
        )  # fmt: skip
        if isinstance(resolved, ImageTargetSpec):
            result.kind, result.image, result.work_dir = "image", resolved, work
            return result
        shape_path, result.path, result.work_dir = resolved, Path(resolved), work
        result.files[f"target_proxy{resolved.suffix}"] = resolved.read_bytes()
        up = "y" if up is None else up  # a proxy is written y-up
        name = proxy_report.get("generator", "proxy")
        source = repr(target.text) if target.text is not None else Path(target.path).name
        result.proxy_mesh = _proxy_mesh(resolved, f"target proxy: {name} of {source}")
        result.proxy_report = {
            **proxy_report,
            "file": f"target_proxy{resolved.suffix}",
            "prompt": target.text,
            "image": None if target.path is None else str(target.path),
        }
    from cagegs_ns.targets import load_target, up_rotation

    shape = load_target(
        shape_path,
        target_type=target.kind if kind == "shape" else "auto",
        num_samples=num_samples,
        up=up,
        yaw_deg=0.0 if target.yaw == "auto" else target.yaw,
        transform=target.transform,
        seed=seed,
    )
    if result.work_dir is not None:
        result.work_dir.cleanup()
        result.work_dir = None
    if up is not None and source_up not in (None, "y", "+y"):
        # load_target brought the target to y-up; take it on to the source's up axis.
        rot = torch.as_tensor(up_rotation(source_up), dtype=shape.points.dtype)
        shape = replace(
            shape,
            points=shape.points @ rot,
            normals=None if shape.normals is None else shape.normals @ rot.to(shape.normals.dtype),
        )
    result.shape = shape
    result.target_report = TargetReport(
        path=str(shape_path),
        kind=shape.kind,
        points=int(shape.points.shape[0]),
        frame=TargetFrame(
            up=up,
            source_up=source_up,
            yaw_deg=target.yaw,
            transform=None if target.transform is None else list(target.transform),
        ),
    )
    return result


def _proxy_mesh(path: Path, label: str) -> tuple[np.ndarray, np.ndarray, str] | None:
    """[V, 3] vertices, [F, 3] faces and ``label`` of a proxy target written as a triangle OBJ (None
    for other files), for the report PNG."""
    from cagegs_ns.io.mesh import read_triangle_obj

    mesh = read_triangle_obj(path) if path.suffix.lower() == ".obj" else None
    return None if mesh is None else (*mesh, label)


def load_source(source: Source) -> SourceResult:
    """Reads the source Gaussians from a splatfacto run or a 3DGS .ply.

    Raises:
        CageGSError: the source has no Gaussians.
    """
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.ply import read_gaussian_ply

    if source.ply is not None:
        path = Path(source.ply)
        result = SourceResult(read_gaussian_ply(path), path)
    else:
        path = find_latest_checkpoint(source.config)
        ckpt, splats, step = load_splatfacto_checkpoint(path)
        result = SourceResult(splats, path, Path(source.config), ckpt, step)
    if result.splats.num == 0:
        raise CageGSError(f"the source {path} has no Gaussians")
    return result


def write(
    output: Output,
    location: Plan,
    source: SourceResult,
    result: DeformResult,
    cages: CageResult,
    *,
    files: dict[str, bytes | str | Callable[[], bytes]] | None = None,
    report: JsonDict | None = None,
    selection_box: Box | None = None,
) -> WriteResult:
    """Writes the new run (a splatfacto source) and/or the .ply, with the files and the report.

    The cagegs viewer buffers (:func:`cagegs_ns.types.viewer_buffers`) go into the run's checkpoint
    for ``method="cagegs"``, with the oriented box ``selection_box`` (if any) as the
    ``cage_obb_*`` buffers. With a .ply source the files and the report are written beside the
    .ply as ``<stem>.cage_source.obj``, ``<stem>.deform_report.json``, ``<stem>.deform_report.png``.
    A file given as a function (see :func:`cagegs_ns.job.deform_stage.report_files`) is called when it is written, after the
    checkpoint or the .ply.
    """
    from cagegs_ns.io.atomic import atomic_write_text
    from cagegs_ns.io.ply import write_gaussian_ply
    from cagegs_ns.types import viewer_buffers

    files = dict(files or {})
    written = WriteResult()
    settings = result.settings
    if location.run_dir is not None:
        from cagegs_ns.ns.run_writer import write_run

        buffers = None
        if output.method == "cagegs":
            buffers = viewer_buffers(
                source.splats,
                result.field.deformed_means,
                result.field.jacobian,
                cages.cage_src,
                cages.cage_dst,
                settings.interpolation,
                position_only=settings.covariance == "keep",
                selection_box=None if selection_box is None else _box_buffers(selection_box),
            )
        written.config_path = write_run(
            source_config=source.config,
            source_ckpt=source.ckpt,
            splats=result.splats,
            output_dir=location.output_root,
            experiment_name=location.experiment_name,
            method_name=output.method,
            timestamp=location.timestamp,
            extra_buffers=buffers,
            files=files,
            report=jsonable(report or {}),
            interpolation=settings.interpolation,
            rotate_sh=settings.rotates_sh,
        )
    if output.output_ply is not None:
        write_gaussian_ply(output.output_ply, result.splats)
        written.ply_path = Path(output.output_ply)
        if source.config is None:
            from cagegs_ns.io.atomic import atomic_write_bytes
            from cagegs_ns.ns.run_writer import REPORT_NAME, report_json

            stem = Path(output.output_ply)
            beside = {**files, REPORT_NAME: report_json(jsonable(report or {}))}
            for name, data in beside.items():
                path = stem.with_name(f"{stem.stem}.{name}")
                data = data() if callable(data) else data
                if isinstance(data, str):
                    atomic_write_text(path, data)
                else:
                    atomic_write_bytes(path, bytes(data))
        CONSOLE.print(f"[bold green]wrote[/bold green] {output.output_ply}")
    return written


def _box_buffers(box: Box) -> dict[str, torch.Tensor]:
    from cagegs_ns.select import buffers_of

    return buffers_of(box)
