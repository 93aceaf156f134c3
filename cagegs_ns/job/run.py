"""The whole job: :func:`run` calls the stages in order and assembles the typed
:class:`~cagegs_ns.job.report.Report` (``deform_report.json``) from their results.

Stages, in order (each a function that takes only what it needs and returns a typed result):

1. :func:`~cagegs_ns.job.stages.plan` — check every input cheaply and decide where the output goes
   (nothing is read beyond headers, nothing is written);
2. :func:`~cagegs_ns.job.stages.resolve_target` — the target shape, the image targets, or the manual
   cage pair;
3. :func:`~cagegs_ns.job.stages.load_source` — the source Gaussians (a splatfacto run or a 3DGS .ply);
4. :func:`~cagegs_ns.job.select_stage.select` — which source samples shape the cage (crop box,
   density filter), or, with an oriented box, which Gaussians are the object in its scene;
5. the cage: :func:`~cagegs_ns.job.cage_stage.learn_cage` | ``manual_cage`` | ``silhouette_cage``;
6. :func:`~cagegs_ns.job.deform_stage.deform` — every Gaussian through the cage, or only the object's
   (``deform_in_scene``); made cages that fold some Gaussians are repaired (``fold_free``);
7. :func:`~cagegs_ns.job.stages.write` — the new nerfstudio run and/or the .ply, with cages and the
   report.

Nothing here imports nerfstudio; only writing a run from a .ply source (no source config) does.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable

import torch

from cagegs_ns._version import __version__
from cagegs_ns.errors import CageGSError
from cagegs_ns.job.cage_stage import (
    fold_free,
    fold_hint,
    learn_cage,
    learn_cage_in_scene,
    manual_cage,
    silhouette_cage,
)
from cagegs_ns.job.deform_stage import deform, deform_in_scene, guard_result, report_files
from cagegs_ns.job.report import JsonDict, Report, jsonable
from cagegs_ns.job.results import DeformResult, Outcome, Plan, SourceResult
from cagegs_ns.job.select_stage import select, selected_objects, selection_figure
from cagegs_ns.job.spec import Job, Source
from cagegs_ns.job.stages import CONSOLE, load_source, plan, resolve_target, write
from cagegs_ns.plotting_worker import plotting_process, plotting_process_open
from cagegs_ns.threads import Background, configure_threads, usable_cpus


class _StageTimer:
    """Wall-clock seconds per named stage (CUDA-synchronised when a GPU is in use)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds: dict[str, float] = {}
        self._t0 = 0.0
        self._name = ""

    def first_cuda_call(self) -> None:
        """Times the process's first CUDA call as a stage of its own, ``cuda_init``: the context's
        creation (a large part of a fresh process's start on a GPU; near 0 once it exists), which
        the first stage's synchronisation would otherwise pay before its clock starts."""
        t0 = time.perf_counter()
        torch.cuda.synchronize(self.device)
        self.seconds["cuda_init"] = time.perf_counter() - t0

    def __call__(self, name: str) -> _StageTimer:
        self._name = name
        return self

    def __enter__(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self._t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.seconds[self._name] = self.seconds.get(self._name, 0.0) + time.perf_counter() - self._t0


def run(
    job: Job,
    *,
    load: Callable[[Source], SourceResult] | None = None,
    report_extra: JsonDict | None = None,
) -> Outcome:
    """Runs the job stage by stage and returns what it produced.

    Every input is checked (:func:`~cagegs_ns.job.stages.plan`) before anything expensive happens, so
    a bad input costs nothing and leaves no output behind.

    ``load`` reads the source in place of :func:`~cagegs_ns.job.stages.load_source` (e.g. a cache
    that loads a source once for many jobs; the stages never modify what it returns);
    ``report_extra`` adds entries to the report (e.g. a batch's job hash).

    Raises:
        CageGSError: an invalid input or setting (one line).
        FileNotFoundError: a named input does not exist.
    """
    threads = configure_threads(job.runtime.threads)
    location = plan(job)
    # the figures are drawn in a plotting process, which starts now and loads matplotlib meanwhile
    with plotting_process(job.output.report_png):
        return _run(job, threads, location, load, report_extra)


def _run(
    job: Job,
    threads: int,
    location: Plan,
    load: Callable[[Source], SourceResult] | None,
    report_extra: JsonDict | None,
) -> Outcome:
    device = location.device
    seed = job.runtime.seed
    timer = _StageTimer(device)
    if device.type == "cuda":
        timer.first_cuda_call()
    report = Report(__version__, str(device), threads, job.preset, extra=dict(report_extra or {}))
    notes: list[str] = []

    with timer("resolve_target"):
        target = resolve_target(
            job.target,
            job.cages,
            num_samples=job.selection.num_samples,
            seed=seed + 1,
            source_up=job.source.up,
            source_config=job.source.config,
            silhouette=job.silhouette,
            kind=location.target_kind,
            proxy=job.proxy,
            device=str(device),
        )
    notes += target.notes
    report.proxy_target, report.target = target.proxy_report, target.target_report

    with timer("load_source"):
        source = (load or load_source)(job.source)
    splats = source.splats
    report.num_gaussians, report.sh_degree = splats.num, splats.sh_degree
    report.source, report.step = str(source.path), source.step
    CONSOLE.print(
        f"[bold]source[/bold] {source.path}: {splats.num:,} Gaussians, SH degree {splats.sh_degree}"
    )

    selection = None
    box = job.selection.box()
    auto = (
        job.selection.select == "auto"
        and job.selection.crop_box is None
        and target.kind in ("shape", "image")
    )
    if target.kind == "shape" or auto or job.selection.crop_box is not None or box is not None:
        with timer("select"):
            selection = select(
                splats,
                job.selection,
                seed=seed,
                density_check=target.kind == "shape",
                device=device,
                source_config=source.config,
                source_up=job.source.up,
            )
        notes += selection.notes
        report.source_density, report.object = selection.density, selection.object_report
        report.selection = selection.scene_report
        if selection.scene is not None:
            box = selection.scene.box

    # The report figure is drawn in a thread. On a GPU it overlaps the deformation and the write;
    # on the CPU too where the plotting process draws it on a CPU that the deformation's intra-op
    # threads leave free, else only the write (it would take cores from those threads).
    overlap = device.type == "cuda" or (plotting_process_open() and threads < usable_cpus())
    with timer("cage"):
        if target.kind == "manual":
            cages = manual_cage(target)
        elif target.kind == "image":
            cages = silhouette_cage(
                splats,
                target.image,
                job.silhouette,
                job.learn,
                points=None if selection is None else selection.points,
                device=device,
                report_png=job.output.report_png,
                title=f"{source.label} → {', '.join(p.name for p in target.image.images)}",
                progress=job.runtime.progress,
                seed=seed,
                objects=selected_objects(splats, job.selection, selection),
            )
        else:
            yaw_auto = job.target.yaw == "auto"
            scale, progress = job.output.keep_target_scale, job.runtime.progress
            if selection.scene is None:
                cages = learn_cage(
                    selection.points, target.shape.points, job.learn, source_up=job.source.up,
                    yaw_auto=yaw_auto, seed=seed, keep_target_scale=scale, device=device, progress=progress,
                )  # fmt: skip
            else:
                given_up = job.target.up is not None or location.target_kind == "proxy"
                turned = given_up and job.source.up not in (None, "y", "+y")
                cages = learn_cage_in_scene(
                    selection, target.shape.points, job.learn, to_source_up=job.source.up if turned else None,
                    yaw_auto=yaw_auto, seed=seed, keep_target_scale=scale, device=device, progress=progress,
                )  # fmt: skip
    notes += cages.notes
    report.learning, report.image_target = cages.learning, cages.image_target
    if cages.yaw_search is not None:
        report.target.yaw_search = cages.yaw_search
        report.target.frame.yaw_deg = cages.yaw_search.chosen_deg
    learn_points = None  # the source samples in the frame the cage was learned in
    if selection is not None:
        scene = selection.scene
        learn_points = selection.points if scene is None else scene.frame.to_local(selection.points)

    def files_beside() -> dict[str, bytes | str | Callable[[], bytes]]:
        with timer("report_files"):
            files = report_files(
                cages,
                job.deform.interpolation,
                source_points=learn_points if cages.method == "learn" else splats.means,
                report_png=job.output.report_png,
                title=f"{source.label} → {target.path.name if target.path is not None else 'target'}",
                background=True,
                target_mesh=target.proxy_mesh,
            )
            if job.output.report_png and selection is not None and selection.scene is not None:
                draw = selection_figure(splats, selection, title=source.label)
                files["selection.png"] = Background(draw, name="cagegs-selection-png").result
            return {**files, **target.files}

    files = files_beside() if overlap else None
    deform_settings = job.deform if cages.outside is None else replace(job.deform, outside=cages.outside)

    def deform_all() -> DeformResult:
        if selection is not None and selection.scene is not None:
            result, added = deform_in_scene(
                splats, selection, cages, deform_settings, job.selection.scene, device=device, seed=seed
            )
            report.selection = {**(selection.scene_report or {}), **added}
            return result
        return deform(splats, cages.cage_src, cages.cage_dst, deform_settings, device=device, seed=seed)

    with timer("deform"):
        result = deform_all()
    with timer("fold_repair"):
        result, repairs = fold_free(
            result,
            cages,
            splats,
            deform_all,
            job.learn,
            samples=None if selection is None else selection.points,
            hint=lambda: fold_hint(learn_points, cages.target_points, job.target, job.source.up, seed),
            seed=seed,
        )
    if repairs:
        report.fold_repairs = repairs
        files = None  # the cage files show the repaired cage
    notes += result.notes
    report.deformation = jsonable(result.stats)
    report.outside_source_cage = result.field.num_outside
    with timer("guard"):
        verdict = guard_result(splats, result, cages, selection)
    report.guard = verdict.as_json()
    notes += [f"result guard: {line}" for line in verdict.borderline]
    if not verdict.ok:
        if job.output.force or cages.method == "manual":
            notes += [f"result guard: {line} (written anyway{': --force' if job.output.force else ': a manual cage'})"
                      for line in verdict.broken]  # fmt: skip
        else:
            from cagegs_ns.guard import HINTS

            for note in notes:
                CONSOLE.print(f"[yellow]warning:[/yellow] {note}")
            raise CageGSError(
                f"the result looks broken, nothing was written: {'; '.join(verdict.broken)}; {HINTS}"
            )
    for note in notes:
        CONSOLE.print(f"[yellow]warning:[/yellow] {note}")
    report.warnings = notes
    report.settings = jsonable(job)
    files = files_beside() if files is None else files
    report.timings = dict(timer.seconds)
    with timer("write"):
        written = write(
            job.output,
            location,
            source,
            result,
            cages,
            files=files,
            report=report.to_json(),
            selection_box=box,
        )
    timings = dict(timer.seconds)
    total = sum(timings.values())
    CONSOLE.print(
        "[bold]timings[/bold] "
        + ", ".join(f"{k} {v:.2f}s" for k, v in timings.items())
        + f" (total {total:.2f}s)"
    )
    if device.type == "cuda":
        report.peak_gpu_memory_bytes = int(torch.cuda.max_memory_allocated(device))
    report.timings = timings
    return Outcome(written.config_path, report.to_json(), result.splats, timings, written.ply_path, report)
