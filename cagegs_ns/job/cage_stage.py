"""The cage stage: the cage pair that carries the source onto the target, learned
(:func:`learn_cage`, :func:`learn_cage_in_scene`), given by hand (:func:`manual_cage`) or fitted to
silhouettes (:func:`silhouette_cage`); and :func:`fold_free`, which repairs a made cage that folds
some Gaussians."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import TYPE_CHECKING, Callable, Literal

import torch

from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import SilhouetteFitConfig
from cagegs_ns.job.report import JsonDict, LearningReport, YawSearch
from cagegs_ns.job.results import CageResult, DeformResult, SelectionResult, TargetResult
from cagegs_ns.job.spec import Target
from cagegs_ns.job.stages import CONSOLE
from cagegs_ns.types import Cage, Splats

if TYPE_CHECKING:
    from cagegs_ns.image.target import ImageTargetSpec


def learn_cage_in_scene(
    selection: SelectionResult,
    target_points: torch.Tensor,
    config: CageLearnConfig,
    *,
    to_source_up: str | None = None,
    yaw_auto: bool = False,
    seed: int = 0,
    keep_target_scale: bool = False,
    device: torch.device | str = "cpu",
    progress: bool = True,
) -> CageResult:
    """:func:`learn_cage` in the object's frame (y along the support's normal, so a y-up target
    stands on the support), the cages brought back to the model's frame.

    Args:
        selection: from :func:`~cagegs_ns.job.select_object_in_scene`.
        target_points: [Q, 3] target samples from :func:`~cagegs_ns.job.resolve_target`.
        config: learning settings.
        to_source_up: the up axis :func:`~cagegs_ns.job.resolve_target` turned the target to (None: it left the
            target y-up); the target is turned back to y-up first.
        yaw_auto, seed, keep_target_scale, device, progress: as for :func:`learn_cage`.
    """
    from cagegs_ns.targets import up_rotation

    frame = selection.scene.frame
    if to_source_up is not None:
        target_points = (
            target_points @ torch.as_tensor(up_rotation(to_source_up), dtype=target_points.dtype).T
        )
    cages = learn_cage(
        frame.to_local(selection.points),
        target_points,
        config,
        source_up="y",
        yaw_auto=yaw_auto,
        seed=seed,
        keep_target_scale=keep_target_scale,
        device=device,
        progress=progress,
    )
    cages.cage_src = Cage(frame.to_world(cages.cage_src.verts.cpu()), cages.cage_src.faces.cpu())
    cages.cage_dst = Cage(frame.to_world(cages.cage_dst.verts.cpu()), cages.cage_dst.faces.cpu())
    return cages


def learn_cage(
    points: torch.Tensor,
    target_points: torch.Tensor,
    config: CageLearnConfig,
    *,
    yaw_auto: bool = False,
    source_up: str = "y",
    seed: int = 0,
    keep_target_scale: bool = False,
    device: torch.device | str = "cpu",
    progress: bool = True,
) -> CageResult:
    """Learns the cage pair carrying the source samples onto the target samples.

    Args:
        points: [P, 3] source samples (from :func:`~cagegs_ns.job.select`).
        target_points: [Q, 3] target samples in the source's up frame.
        config: learning settings.
        yaw_auto: first turn the target about ``source_up`` by the best of 0/90/180/270 degrees.
        source_up: the source's up axis.
        seed: learning seed.
        keep_target_scale: give the deformed cage the target's size.
        device: where to learn.
        progress: show a progress bar.
    """
    from cagegs_ns.targets import rotation_about_up, search_yaw

    yaw_search = None
    timings: dict[str, float] = {}
    if yaw_auto:
        t0 = time.perf_counter()
        yaw, scores = search_yaw(points, target_points, up=source_up, seed=seed)
        rot = torch.as_tensor(rotation_about_up(yaw, source_up), dtype=target_points.dtype)
        lo, hi = target_points.amin(0), target_points.amax(0)
        center = (lo + hi) / 2
        target_points = (target_points - center) @ rot.T + center
        timings["search_yaw"] = time.perf_counter() - t0
        yaw_search = YawSearch(yaw, {str(k): v for k, v in scores.items()})
        listing = ", ".join(f"{k:g}°: {v:.5f}" for k, v in scores.items())
        CONSOLE.print(f"[bold]target yaw[/bold] auto → {yaw:g}° (Chamfer by yaw: {listing})")
    t0 = time.perf_counter()
    learned = learn_cages(
        points.to(device),
        target_points.to(device),
        config,
        progress=progress,
        seed=seed,
        keep_target_scale=keep_target_scale,
    )
    timings["learn_cages"] = time.perf_counter() - t0
    learning = LearningReport(
        chamfer_before=learned.chamfer_before,
        chamfer_after=learned.chamfer_after,
        losses=learned.losses,
        outside_fraction_of_samples=learned.outside_fraction,
        unfold=learned.unfold,
        timings=learned.timings,
        cuda_graph=learned.cuda_graph,
    )
    CONSOLE.print(
        f"[bold]cage[/bold] learned: Chamfer (normalised frame) {learned.chamfer_before:.5f} → "
        f"{learned.chamfer_after:.5f}"
    )
    return CageResult(
        "learn",
        learned.cage_src,
        learned.cage_dst,
        learned=learned,
        target_points=target_points.cpu(),
        learning=learning,
        yaw_search=yaw_search,
        timings=timings,
    )


def manual_cage(target: TargetResult) -> CageResult:
    """The manual cage pair of :func:`~cagegs_ns.job.resolve_target` as the job's cages."""
    if target.manual is None:
        raise CageGSError("no manual cages: give --source-cage and --deformed-cage")
    cs, cd = target.manual
    return CageResult("manual", cs, cd)


def silhouette_cage(
    splats: Splats,
    image: ImageTargetSpec,
    config: SilhouetteFitConfig,
    learn: CageLearnConfig,
    *,
    points: torch.Tensor | None = None,
    device: torch.device | str = "cpu",
    report_png: bool = True,
    title: str = "silhouette fit",
    progress: bool = True,
    seed: int = 0,
    objects: torch.Tensor | None = None,
    outside: Literal["keep", "deform"] = "keep",
) -> CageResult:
    """Fits the cage pair to image targets (silhouettes) of the source.

    Args:
        splats: the source Gaussians.
        image: the image targets from :func:`~cagegs_ns.job.resolve_target`.
        config: silhouette fit settings.
        learn: the template settings (template, margin, anisotropic_template) are used.
        points: source samples to fit the source cage around (default: the source's opaque means).
        device: where to fit.
        report_png: render the fit's report figure.
        title: the figure's title.
        progress: show a progress bar.
        seed: seed of the fit.
        objects: the object's Gaussians ([N] bool mask or index set; e.g. the selected object): only
            they are rendered for the fit and shape the source cage; None: every Gaussian.
        outside: how the deformation treats Gaussians outside the fitted source cage (the result's
            ``outside``): keep them as they are, or deform them by extrapolating the cage map.
    """
    from cagegs_ns.image.target import run_silhouette_fit

    fit = run_silhouette_fit(
        splats,
        image,
        config,
        device=device,
        template=learn.template,
        margin=learn.margin,
        anisotropic_template=learn.anisotropic_template,
        source_points=points,
        progress=progress,
        report_png=report_png,
        title=title,
        seed=seed,
        objects=objects,
    )
    r = fit.report
    stopped = f", stopped at step {r.steps_run} (no gain for {config.patience})" if r.stopped_early else ""
    CONSOLE.print(
        f"[bold]cage[/bold] fitted to {len(image.targets)} silhouette(s): mean IoU "
        f"{r.mean_iou_before:.3f} → {r.mean_iou_after:.3f} (the best step, {r.best_step}{stopped}; "
        f"{r.num_gaussians:,} Gaussians rendered)"
    )
    return CageResult(
        "silhouette",
        fit.cage_src,
        fit.cage_dst,
        png=fit.png,
        image_target=fit.report_json,
        notes=list(image.notes) + list(r.warnings),
        outside=outside,
    )


FOLD_REPAIRS = 2
"""Rounds of :func:`repair_folds` before a made cage that still folds fails the job."""

INVERTED_FRACTION = 0.5
"""A made cage that folds more than this fraction of the points it moves (check points, or the
Gaussians) is inverted rather than folded in places: the job fails instead of repairing it."""


def folded_gaussians(result: DeformResult) -> torch.Tensor:
    """Indices of the Gaussians the deformation folds (det J(λ) <= 0 at their centre, finite ones)."""
    from cagegs_ns.ops.covariance import det3

    jac = result.field.jacobian
    eye = torch.eye(3, dtype=jac.dtype, device=jac.device)
    det = det3(torch.lerp(eye.expand_as(jac), jac, float(result.settings.interpolation)))
    return torch.nonzero((det <= 0) & result.field.finite.to(jac.device).bool()).squeeze(1)


def repair_folds(
    cages: CageResult,
    centres: torch.Tensor,
    samples: torch.Tensor | None,
    config: CageLearnConfig,
    *,
    seed: int = 0,
) -> JsonDict:
    """Moves ``cages.cage_dst`` (a learned or fitted cage) until it no longer folds at the folded
    Gaussians' ``centres`` [M, 3], the source ``samples`` and random points inside the source cage
    (:func:`cagegs_ns.cage.unfold.unfold`, ``config.min_det``, ``config.fold_check_points``).
    Returns the projection's report."""
    from cagegs_ns.cage.unfold import box_points, fold_check, merge_checks, unfold

    cs, cd = cages.cage_src, cages.cage_dst
    verts = cs.verts.detach().to(torch.float64).cpu()
    faces = cs.faces.cpu()
    gen = torch.Generator().manual_seed(seed + 7919)
    checks = [
        fold_check(centres.detach().to(torch.float64).cpu(), verts, faces),
        fold_check(box_points(verts, config.fold_check_points, gen), verts, faces, inside_only=True),
    ]
    if samples is not None:
        pick = torch.randperm(samples.shape[0], generator=gen)[: config.fold_check_points]
        checks.append(fold_check(samples[pick].detach().to(torch.float64).cpu(), verts, faces))
    ratio = 1.0  # det J scales by the cube of the deformed cage's scale over the source cage's
    learned = cages.learned
    if learned is not None and learned.config.get("keep_target_scale"):
        ratio = float(learned.target_scale / learned.source_scale) ** 3
    fixed, report = unfold(merge_checks(checks), cd.verts, config.min_det * ratio)
    cages.cage_dst = Cage(fixed.to(cd.verts), cd.faces)
    return asdict(report)


def fold_free(
    result: DeformResult,
    cages: CageResult,
    splats: Splats,
    redo: Callable[[], DeformResult],
    config: CageLearnConfig,
    *,
    samples: torch.Tensor | None = None,
    hint: Callable[[], str] | None = None,
    seed: int = 0,
) -> tuple[DeformResult, list[JsonDict]]:
    """The deformation of a learned or fitted cage pair with no folded Gaussian: while some
    Gaussians fold, :func:`repair_folds` at them and ``redo()`` the deformation, at most
    :data:`FOLD_REPAIRS` times. A manual cage pair is returned as it is (its folds stay a warning).

    Returns:
        The deformation and the repairs' reports (empty when nothing folded).

    Raises:
        CageGSError: the cage still folds after the repairs (with the counts and what to try).
    """
    repairs: list[JsonDict] = []
    if cages.method not in ("learn", "silhouette"):
        return result, repairs
    what = "; or raise --learn.min-det, --learn.fold-weight or --learn.fold-check-points"
    learned = cages.learned.unfold if cages.learned is not None else {}
    for _ in range(FOLD_REPAIRS + 1):
        folded = folded_gaussians(result)
        if folded.numel() == 0:
            return result, repairs
        jac = result.field.jacobian
        moved = int(((jac - torch.eye(3, dtype=jac.dtype, device=jac.device)).abs().amax((1, 2)) > 0).sum())
        share = max(
            folded.numel() / max(moved, 1),
            learned.get("folded_before", 0) / max(learned.get("check_points", 1), 1),
        )
        if share > INVERTED_FRACTION:
            raise CageGSError(
                f"the {cages.method} cage is inverted: it folds {folded.numel():,} of the {moved:,} Gaussians it "
                "moves (det J <= 0); "
                + (hint() if hint is not None else "check the frames of source and target")
            )
        if len(repairs) == FOLD_REPAIRS:
            break
        centres = splats.means[folded.cpu()]
        report = repair_folds(cages, centres, samples, config, seed=seed)
        repairs.append({"folded_gaussians": int(folded.numel()), **report})
        CONSOLE.print(
            f"[bold]folds[/bold] {folded.numel():,} Gaussians had det J <= 0: deformed cage moved off the "
            f"fold (largest vertex move {report['max_move']:.3g} of the cage's diagonal)"
        )
        result = redo()
    first = repairs[0]["folded_gaussians"] if repairs else folded.numel()
    raise CageGSError(
        f"the {cages.method} cage still folds {folded.numel():,} Gaussians (det J <= 0; {first:,} before "
        f"{len(repairs)} repairs of the deformed cage): "
        + (hint() if hint is not None else "check the frames of source and target")
        + what
    )


def fold_hint(
    source_points: torch.Tensor, target_points: torch.Tensor, target: Target, source_up: str, seed: int = 0
) -> str:
    """What usually fixes a learned cage that folds: the frames of source and target. When the
    target's yaw was given, the yaw search is tried (cheap) and its choice named."""
    hint = (
        "source and target are usually in different frames then: give their up axes (--source-up, "
        "--target-up, e.g. --source-up z --target-up y)"
    )
    if target.yaw == "auto":
        return hint
    from cagegs_ns.targets import search_yaw

    yaw, scores = search_yaw(source_points, target_points, up=source_up, seed=seed)
    if yaw % 360 == 0:
        return hint + " or try --target-yaw auto"
    return (
        f"{hint} or --target-yaw auto (it turns this target by a further {yaw:g}°: Chamfer "
        f"{scores[yaw]:.4g} against {scores[min(scores, key=lambda k: abs(k))]:.4g})"
    )
