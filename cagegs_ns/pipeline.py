"""The ``ns-cage-deform`` job: validate → load → cages → deform → write.

Every expensive step happens after every input has been checked, so a bad input costs nothing
and leaves no output behind. Only the writer touches nerfstudio (lazily).
"""

from __future__ import annotations

import math
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from rich.console import Console

from cagegs_ns.errors import CageGSError
from cagegs_ns.types import Cage, Splats

if TYPE_CHECKING:
    from cagegs_ns.cli.deform import DeformCommand

CONSOLE = Console(stderr=True)


@dataclass
class StageTimer:
    """Wall-clock seconds per named stage (CUDA-synchronised when a GPU is in use)."""

    device: torch.device
    seconds: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


@dataclass
class Plan:
    """What was decided from the command line before any expensive work."""

    source_kind: str  # "config" | "ply"
    source_path: Path
    source_run_dir: Path | None
    source_cfg: dict[str, Any] | None
    run_dir: Path | None  # where the new run goes (None: ply output only)
    output_root: Path | None
    experiment_name: str | None
    timestamp: str | None
    manual: bool
    device: torch.device
    target_kind: str = "shape"  # "shape" | "image" | "proxy" (cagegs_ns.image.target.classify_target)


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


def plan_job(cmd: DeformCommand) -> Plan:
    """Checks every input cheaply and decides where the output goes. Raises CageGSError."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint
    from cagegs_ns.io.config_peek import check_splatfacto_config, run_root_of

    if (cmd.load_config is None) == (cmd.load_ply is None):
        raise CageGSError("give exactly one source: --load-config CONFIG.yml or --load-ply FILE.ply")
    if not math.isfinite(cmd.interpolation):
        raise CageGSError(f"--interpolation must be a finite number, got {cmd.interpolation}")
    if cmd.target_yaw != "auto" and not math.isfinite(cmd.target_yaw):
        raise CageGSError(f"--target-yaw must be a finite number of degrees or auto, got {cmd.target_yaw}")
    from cagegs_ns.image.target import classify_target

    manual = cmd.source_cage is not None or cmd.deformed_cage is not None
    if manual and (cmd.source_cage is None or cmd.deformed_cage is None):
        raise CageGSError("a manual deformation needs both --source-cage and --deformed-cage")
    if manual and (cmd.target is not None or cmd.target_text is not None):
        raise CageGSError("give either --target (learn a cage) or --source-cage/--deformed-cage, not both")
    if not manual and cmd.target is None and cmd.target_text is None:
        raise CageGSError("nothing to deform to: give --target PATH, or --source-cage A --deformed-cage B")
    target_kind = "shape"
    if not manual:
        target_kind = classify_target(
            cmd.target,
            cmd.target_type,
            cmd.target_camera,
            cmd.target_camera_json,
            cmd.target_text,
            cmd.proxy_generator,
            source_config=cmd.load_config,
        )
    for flag, p in (
        ("--target", cmd.target),
        ("--source-cage", cmd.source_cage),
        ("--deformed-cage", cmd.deformed_cage),
    ):
        if p is not None and not Path(p).exists():
            raise FileNotFoundError(f"{flag} not found: {p}")
    if cmd.num_samples < 100:
        raise CageGSError(f"--num-samples must be at least 100, got {cmd.num_samples}")
    if cmd.target_transform is not None and len(cmd.target_transform) != 16:
        raise CageGSError(
            f"--target-transform needs 16 numbers (row-major 4x4), got {len(cmd.target_transform)}"
        )
    if cmd.crop_box is not None:
        lo, hi = cmd.crop_box[:3], cmd.crop_box[3:]
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise CageGSError(
                f"--crop-box needs xmin ymin zmin xmax ymax zmax with min < max, got {cmd.crop_box}"
            )
    device = pick_device(cmd.device)

    if cmd.load_ply is not None:
        src = Path(cmd.load_ply)
        if not src.is_file():
            raise FileNotFoundError(f"--load-ply not found: {src}")
        if cmd.output_ply is None:
            raise CageGSError("with --load-ply, give --output-ply OUT.ply (there is no run to write beside)")
        _check_ply_output(cmd.output_ply, src)
        return Plan("ply", src, None, None, None, None, None, None, manual, device, target_kind)

    config_path = Path(cmd.load_config)
    cfg = check_splatfacto_config(config_path)
    find_latest_checkpoint(config_path)  # raises a clear error when there is none
    run_dir_src = config_path.resolve().parent
    root, exp = run_root_of(config_path, cfg)
    output_root = Path(cmd.output_dir).resolve() if cmd.output_dir is not None else root
    experiment = cmd.experiment_name or exp
    timestamp = cmd.timestamp or datetime.now().strftime("%Y-%m-%d_%H%M%S")
    run_dir = output_root / experiment / cmd.method / timestamp
    if _is_inside(run_dir, run_dir_src):
        raise CageGSError(f"the output run {run_dir} would be inside the source run {run_dir_src}")
    if run_dir.exists():
        raise CageGSError(f"the output run {run_dir} already exists (choose another --timestamp)")
    if cmd.output_ply is not None:
        _check_ply_output(cmd.output_ply, run_dir_src)
    return Plan(
        "config",
        config_path,
        run_dir_src,
        cfg,
        run_dir,
        output_root,
        experiment,
        timestamp,
        manual,
        device,
        target_kind,
    )


def _check_ply_output(out: Path, source: Path) -> None:
    out = Path(out)
    if out.resolve() == source.resolve():
        raise CageGSError(f"--output-ply {out} would overwrite the source")
    if source.is_dir() and _is_inside(out, source):
        raise CageGSError(f"--output-ply {out} is inside the source run {source}")
    if not out.resolve().parent.is_dir():
        raise FileNotFoundError(f"folder of --output-ply does not exist: {out.parent}")


def _filter_sparse_samples(src_pts, source_filter: str) -> tuple[Any, str | None, dict[str, Any]]:
    """Split the source samples into a dense core and scattered Gaussians (`split_sparse_samples`);
    with --source-filter density keep the core. Returns (samples, a warning or None, report)."""
    from cagegs_ns.targets import split_sparse_samples

    split = split_sparse_samples(src_pts)
    info: dict[str, Any] = {"filter": source_filter, "split": split.split}
    if not split.split:
        return src_pts, None, info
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
            src_pts[split.dense],
            f"{what}: the cage is learned from the core (--source-filter density)",
            info,
        )
    crop = " ".join(f"{v:.3g}" for v in box)
    return (
        src_pts,
        f"{what}; they shape the cage too: --source-filter density or --crop-box {crop} leaves them out",
        info,
    )


def load_manual_cages(source: Path, deformed: Path) -> tuple[Cage, Cage, list[str]]:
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


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def viewer_buffers(
    source: Splats, field_, cage_s: Cage, cage_d: Cage, lam: float, position_only: bool = False
) -> dict[str, torch.Tensor]:
    """Buffers the ``cagegs`` viewer model needs to re-evaluate any λ without MVC.

    With ``position_only`` (``--covariance keep``) the stored Jacobian is the identity, so the
    viewer's slider moves centres only, like the run itself.
    """
    f32 = torch.float32
    jac = field_.jacobian.detach().to("cpu", f32)
    if position_only:
        jac = torch.eye(3, dtype=f32).expand_as(jac).contiguous()
    return {
        "cage_source_means": source.means.detach().to("cpu", f32),
        "cage_deformed_means": field_.deformed_means.detach().to("cpu", f32),
        "cage_jacobian": jac,
        "cage_source_quats": source.quats.detach().to("cpu", f32),
        "cage_source_scales": source.scales.detach().to("cpu", f32),
        "cage_source_features_rest": source.features_rest.detach().to("cpu", f32),
        "cage_source_verts": cage_s.verts.detach().to("cpu", f32),
        "cage_deformed_verts": cage_d.verts.detach().to("cpu", f32),
        "cage_faces": cage_s.faces.detach().to("cpu", torch.int64),
        "cage_lambda": torch.tensor(float(lam), dtype=f32),
    }


@dataclass
class DeformOutcome:
    """What a job produced: the new run's config (if a run was written), the report, timings."""

    config_path: Path | None
    report: dict[str, Any]
    timings: dict[str, float]
    splats: Splats


def run_deform(cmd: DeformCommand) -> int:
    """Runs the whole job for the command line; returns the exit code."""
    outcome = deform(cmd)
    config_out = outcome.config_path
    if config_out is not None:
        out_console = Console()
        out_console.print(f"[bold green]new run[/bold green] {config_out}")
        out_console.print(f"  view:   ns-viewer --load-config {config_out}")
        out_console.print(
            f"  export: ns-export gaussian-splat --load-config {config_out} --output-dir {Path(config_out).parent / 'export'}"
        )
    return 0


def deform(cmd: DeformCommand) -> DeformOutcome:
    """Runs the whole job and returns what it produced."""
    import cagegs_ns
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import obj_text
    from cagegs_ns.io.ply import read_gaussian_ply, write_gaussian_ply
    from cagegs_ns.ops.deform import DeformSettings, apply_deformation, compute_deformation, interpolate_cage

    plan = plan_job(cmd)
    timer = StageTimer(plan.device)
    report: dict[str, Any] = {"cagegs_ns_version": cagegs_ns.__version__, "device": str(plan.device)}
    notes: list[str] = []

    # Manual cages are read and checked before the (possibly large) source is loaded.
    cage_s = cage_d = None
    if plan.manual:
        with timer.stage("read_cages"):
            cage_s, cage_d, notes_c = load_manual_cages(Path(cmd.source_cage), Path(cmd.deformed_cage))
            notes += notes_c
    target = None
    image_spec = None
    target_path = cmd.target
    extra_files: dict[str, bytes | str] = {}
    work = tempfile.TemporaryDirectory(prefix="cagegs_target_")  # proxy output lives until the job ends
    if not plan.manual and plan.target_kind != "shape":
        from cagegs_ns.image.target import ImageTargetSpec, resolve_image_or_text_target

        with timer.stage("resolve_target"):
            resolved = resolve_image_or_text_target(
                cmd.target,
                cmd.target_type,
                cmd.target_camera,
                cmd.target_camera_json,
                cmd.target_text,
                cmd.proxy_generator,
                source_config=cmd.load_config,
                work_dir=work.name,
                config=cmd.silhouette,
            )
        if isinstance(resolved, ImageTargetSpec):
            image_spec = resolved
        else:
            target_path = resolved
            extra_files[f"proxy_target{resolved.suffix}"] = resolved.read_bytes()
            report["proxy_target"] = {
                "generator": cmd.proxy_generator,
                "prompt": cmd.target_text,
                "image": None if cmd.target is None else str(cmd.target),
            }
    if not plan.manual and image_spec is None:
        from cagegs_ns.targets import load_target

        with timer.stage("load_target"):
            target = load_target(
                target_path,
                target_type=cmd.target_type if plan.target_kind == "shape" else "auto",
                num_samples=cmd.num_samples,
                up=cmd.target_up,
                yaw_deg=0.0 if cmd.target_yaw == "auto" else cmd.target_yaw,
                transform=cmd.target_transform,
                seed=cmd.seed + 1,
            )
        if cmd.target_up is not None and cmd.source_up not in (None, "y", "+y"):
            from cagegs_ns.targets import up_rotation

            # load_target brought the target to y-up; take it on to the source's up axis.
            rot = torch.as_tensor(up_rotation(cmd.source_up), dtype=target.points.dtype)
            target = replace(
                target,
                points=target.points @ rot,
                normals=None if target.normals is None else target.normals @ rot.to(target.normals.dtype),
            )
        report["target"] = {
            "path": str(target_path),
            "kind": target.kind,
            "points": int(target.points.shape[0]),
        }

    with timer.stage("load_source"):
        if plan.source_kind == "ply":
            ckpt, step = None, 0
            splats = read_gaussian_ply(plan.source_path)
            ckpt_path = plan.source_path
        else:
            ckpt_path = find_latest_checkpoint(plan.source_path)
            ckpt, splats, step = load_splatfacto_checkpoint(ckpt_path)
    n = splats.num
    report.update({"num_gaussians": n, "sh_degree": splats.sh_degree, "source": str(ckpt_path), "step": step})
    CONSOLE.print(f"[bold]source[/bold] {ckpt_path}: {n:,} Gaussians, SH degree {splats.sh_degree}")
    if n == 0:
        raise CageGSError(f"the source {ckpt_path} has no Gaussians")

    fit = None
    if image_spec is not None:
        from cagegs_ns.image.target import run_silhouette_fit
        from cagegs_ns.targets import sample_source_points

        with timer.stage("silhouette_fit"):
            src_pts = None
            if cmd.crop_box is not None:
                src_pts = sample_source_points(splats, cmd.num_samples, crop_box=cmd.crop_box, seed=cmd.seed)
            fit = run_silhouette_fit(
                splats,
                image_spec,
                cmd.silhouette,
                device=plan.device,
                template=cmd.learn.template,
                margin=cmd.learn.margin,
                anisotropic_template=cmd.learn.anisotropic_template,
                source_points=src_pts,
                progress=True,
                report_png=cmd.report_png,
                title=f"{Path(plan.source_path).name} → {', '.join(p.name for p in image_spec.images)}",
            )
        cage_s, cage_d = fit.cage_src, fit.cage_dst
        notes += image_spec.notes
        report["image_target"] = fit.report_json
        CONSOLE.print(
            f"[bold]cage[/bold] fitted to {len(image_spec.targets)} silhouette(s): mean IoU "
            f"{fit.report.mean_iou_before:.3f} → {fit.report.mean_iou_after:.3f}"
        )
    elif not plan.manual:
        from cagegs_ns.cage.learn import learn_cages
        from cagegs_ns.targets import sample_source_points

        with timer.stage("sample_source"):
            src_pts = sample_source_points(splats, cmd.num_samples, crop_box=cmd.crop_box, seed=cmd.seed)
            src_pts, density_note, report["source_density"] = _filter_sparse_samples(
                src_pts, cmd.source_filter
            )
        if density_note:
            notes.append(density_note)
        if cmd.target_yaw == "auto":
            from cagegs_ns.targets import rotate_target_about_up, search_yaw

            with timer.stage("search_yaw"):
                yaw, scores = search_yaw(src_pts, target.points, up=cmd.source_up, seed=cmd.seed)
                target = rotate_target_about_up(target, yaw, up=cmd.source_up)
            report["target"]["yaw_search"] = {"chosen_deg": yaw, "chamfer_by_yaw_deg": scores}
            listing = ", ".join(f"{k:g}°: {v:.5f}" for k, v in scores.items())
            CONSOLE.print(f"[bold]target yaw[/bold] auto → {yaw:g}° (Chamfer by yaw: {listing})")
        learn_cfg = replace(
            cmd.learn, seed=cmd.seed, keep_target_scale=cmd.keep_target_scale or cmd.learn.keep_target_scale
        )
        with timer.stage("learn_cages"):
            learned = learn_cages(
                src_pts.to(plan.device), target.points.to(plan.device), learn_cfg, progress=True
            )
        cage_s, cage_d = learned.cage_src, learned.cage_dst
        report["learning"] = {
            "chamfer_before": learned.chamfer_before,
            "chamfer_after": learned.chamfer_after,
            "losses": learned.losses,
            "outside_fraction_of_samples": learned.outside_fraction,
            "timings": learned.timings,
            "cuda_graph": learned.cuda_graph,
        }
        CONSOLE.print(
            f"[bold]cage[/bold] learned: Chamfer (normalised frame) {learned.chamfer_before:.5f} → "
            f"{learned.chamfer_after:.5f}"
        )

    assert cage_s is not None and cage_d is not None
    settings = DeformSettings(
        jacobian=cmd.jacobian,
        jacobian_samples=cmd.jacobian_samples,
        covariance=cmd.covariance,
        outside=cmd.outside,
        interpolation=cmd.interpolation,
        # Position-only means position-only: no SH rotation either.
        rotate_sh=cmd.rotate_sh and cmd.covariance != "keep",
        mode=cmd.mode,
        seed=cmd.seed,
    )
    dev = plan.device
    splats_dev = splats.to(dev)
    with timer.stage("mvc_jacobian"):
        field_ = compute_deformation(splats_dev.means, cage_s.to(dev), cage_d.to(dev), settings)
    with timer.stage("covariance_sh"):
        out, stats = apply_deformation(splats_dev, field_, cmd.interpolation, settings)
    out = out.to("cpu")
    report["deformation"] = _jsonable(stats)
    n_out = int(getattr(field_, "num_outside", int((~field_.inside).sum())))
    report["outside_source_cage"] = n_out
    if n_out:
        verb = "kept as they are" if cmd.outside == "keep" else "deformed by extrapolation"
        notes.append(f"{n_out:,} of {n:,} Gaussians lie outside the source cage ({verb}; --outside)")
    bad_det = int(stats.get("det_nonpositive", 0)) if isinstance(stats, dict) else 0
    if bad_det:
        notes.append(
            f"{bad_det:,} Gaussians have det J <= 0: the deformed cage folds over itself there (inverted cage)"
        )
    nonfinite = int(stats.get("nonfinite_inputs", 0)) if isinstance(stats, dict) else 0
    if nonfinite:
        notes.append(f"{nonfinite:,} Gaussians had NaN/inf parameters in the source and were left untouched")
    for note in notes:
        CONSOLE.print(f"[yellow]warning:[/yellow] {note}")
    report["warnings"] = notes
    report["settings"] = _jsonable(cmd)
    cage_at = interpolate_cage(cage_s, cage_d, cmd.interpolation)

    files: dict[str, bytes | str] = {
        "cage_source.obj": obj_text(cage_s.verts, cage_s.faces, header="cagegs_ns source cage"),
        "cage_deformed.obj": obj_text(
            cage_d.verts, cage_d.faces, header="cagegs_ns deformed cage (lambda=1)"
        ),
    }
    if cmd.interpolation != 1.0:
        files["cage_interpolated.obj"] = obj_text(
            cage_at.verts, cage_at.faces, header=f"cagegs_ns cage at lambda={cmd.interpolation}"
        )
    files.update(extra_files)
    if fit is not None and fit.png is not None:
        files["deform_report.png"] = fit.png
    elif cmd.report_png and not plan.manual:
        with timer.stage("report_png"):
            from cagegs_ns.cage.report import render_report

            files["deform_report.png"] = render_report(
                learned,
                src_pts,
                target.points,
                title=f"{Path(plan.source_path).name} → {Path(str(target_path)).name}",
            )

    config_out = None
    if plan.run_dir is not None:
        from cagegs_ns.io.run_writer import write_run

        report["timings"] = dict(timer.seconds)
        with timer.stage("write"):
            config_out = write_run(
                source_config=plan.source_path,
                source_ckpt=ckpt,
                splats=out,
                output_dir=plan.output_root,
                experiment_name=plan.experiment_name,
                method_name=cmd.method,
                timestamp=plan.timestamp,
                extra_buffers=viewer_buffers(
                    splats, field_, cage_s, cage_d, cmd.interpolation, cmd.covariance == "keep"
                )
                if cmd.method == "cagegs"
                else None,
                files=files,
                report=_jsonable(report),
                interpolation=cmd.interpolation,
                rotate_sh=settings.rotate_sh,
            )
    if cmd.output_ply is not None:
        with timer.stage("write_ply"):
            write_gaussian_ply(cmd.output_ply, out)
        if plan.source_kind == "ply":
            from cagegs_ns.io.atomic import atomic_write_text

            stem = Path(cmd.output_ply)
            for name, data in files.items():
                if name.endswith(".obj"):
                    atomic_write_text(stem.with_name(f"{stem.stem}.{name}"), str(data))
        CONSOLE.print(f"[bold green]wrote[/bold green] {cmd.output_ply}")

    total = sum(timer.seconds.values())
    CONSOLE.print(
        "[bold]timings[/bold] "
        + ", ".join(f"{k} {v:.2f}s" for k, v in timer.seconds.items())
        + f" (total {total:.2f}s)"
    )
    if plan.device.type == "cuda":
        report["peak_gpu_memory_bytes"] = int(torch.cuda.max_memory_allocated(plan.device))
    return DeformOutcome(config_out, report, dict(timer.seconds), out)
