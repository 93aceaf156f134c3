"""Typed results of the job's stages (:mod:`cagegs_ns.job.stages`), and :class:`Outcome`, what
:func:`cagegs_ns.job.run` returns."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from cagegs_ns.cage.learn import LearnedCages
from cagegs_ns.job.report import (
    JsonDict,
    JsonValue,
    LearningReport,
    Report,
    TargetReport,
    YawSearch,
    sections,
)
from cagegs_ns.ops.deform import DeformField, DeformSettings
from cagegs_ns.types import Cage, Splats

if TYPE_CHECKING:
    from cagegs_ns.cameras import PinholeCamera
    from cagegs_ns.image.target import ImageTargetSpec
    from cagegs_ns.select import Selection
    from cagegs_ns.targets import TargetShape


@dataclass
class Plan:
    """What :func:`~cagegs_ns.job.plan` decided before any expensive work.

    Attributes:
        device: where the maths runs.
        target_kind: "shape", "image", "proxy" or "manual".
        run_dir: the new run's folder (None: a .ply output only).
        output_root, experiment_name, timestamp: its parts.
    """

    device: torch.device
    target_kind: Literal["shape", "image", "proxy", "manual"]
    run_dir: Path | None = None
    output_root: Path | None = None
    experiment_name: str | None = None
    timestamp: str | None = None


@dataclass
class TargetResult:
    """What :func:`~cagegs_ns.job.resolve_target` produced: exactly one of ``shape``, ``image`` or ``manual``.

    Attributes:
        kind: "shape", "image" or "manual".
        shape: the sampled target shape (``cagegs_ns.targets.TargetShape``), in the source's up frame.
        image: the image targets (``cagegs_ns.image.target.ImageTargetSpec``).
        manual: the checked (source, deformed) cage pair, wound outward.
        path: the shape file used (a proxy generator's output for text targets).
        files: files to put into the run (a proxy target's ``target_proxy.obj``).
        target_report: the report's ``target`` entry (shape targets).
        proxy_report: the report's ``proxy_target`` entry (a proxy generator's target).
        notes: warnings for the user.
    """

    kind: Literal["shape", "image", "manual"]
    shape: TargetShape | None = None
    image: ImageTargetSpec | None = None
    manual: tuple[Cage, Cage] | None = None
    path: Path | None = None
    files: dict[str, bytes | str] = field(default_factory=dict)
    target_report: TargetReport | None = None
    proxy_report: JsonDict | None = None
    notes: list[str] = field(default_factory=list)
    work_dir: tempfile.TemporaryDirectory | None = None  # keeps a proxy generator's folder alive
    proxy_mesh: tuple[np.ndarray, np.ndarray, str] | None = None  # for the report PNG

    @property
    def report(self) -> JsonDict:
        """The report's ``proxy_target`` / ``target`` entries (as JSON)."""
        return sections(proxy_target=self.proxy_report, target=self.target_report)


@dataclass
class SourceResult:
    """The loaded source.

    Attributes:
        splats: the N source Gaussians (CPU).
        path: the checkpoint or .ply read.
        config: the source run's config.yml (None for a .ply).
        ckpt: the checkpoint dict (None for a .ply).
        step: the checkpoint's step (0 for a .ply).
        label: a short name of the source for titles (the run's experiment/method/timestamp).
    """

    splats: Splats
    path: Path
    config: Path | None = None
    ckpt: dict[str, object] | None = None
    step: int = 0

    @property
    def label(self) -> str:
        if self.config is not None:
            parts = Path(self.config).resolve().parent.parts
            return "/".join(parts[-3:])
        return Path(self.path).name


@dataclass
class SelectionResult:
    """Source samples that shape the cage.

    Attributes:
        points: [P, 3] samples in the source's world frame.
        density: the report's ``source_density`` entry (None: not checked).
        notes: warnings for the user.
        scene: with an oriented box: the object in its scene.
        cameras: the source run's training cameras (model frame), where the selection read them.
        scene_report: with an oriented box: the report's ``selection`` entry.
        object_report: the object the default selection found: the report's ``object`` entry.
    """

    points: torch.Tensor
    density: JsonDict | None = None
    notes: list[str] = field(default_factory=list)
    scene: Selection | None = None
    cameras: list[PinholeCamera] | None = None
    scene_report: JsonDict | None = None
    object_report: JsonDict | None = None

    @property
    def report(self) -> JsonDict:
        """The report's ``source_density`` / ``selection`` / ``object`` entries."""
        return sections(source_density=self.density, selection=self.scene_report, object=self.object_report)


@dataclass
class CageResult:
    """A cage pair and how it was made.

    Attributes:
        method: "learn", "manual" or "silhouette".
        cage_src: the source cage (outward winding).
        cage_dst: the deformed cage at λ = 1 (same faces).
        learned: the learning result (method "learn").
        target_points: the target samples learned against (after any yaw search), for the report.
        png: a report figure made by the stage itself (silhouette fits).
        learning: the report's ``learning`` entry (method "learn").
        image_target: the report's ``image_target`` entry (method "silhouette").
        yaw_search: what ``--target-yaw auto`` tried (the report's ``target.yaw_search``).
        notes: warnings for the user.
        timings: seconds per sub-step.
        outside: the ``--outside`` policy the deformation must use with this pair (None: the job's).
    """

    method: Literal["learn", "manual", "silhouette"]
    cage_src: Cage
    cage_dst: Cage
    learned: LearnedCages | None = None
    target_points: torch.Tensor | None = None
    png: bytes | None = None
    learning: LearningReport | None = None
    image_target: JsonDict | None = None
    yaw_search: YawSearch | None = None
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    outside: Literal["keep", "deform"] | None = None

    @property
    def report(self) -> JsonDict:
        """The report's ``learning`` / ``image_target`` entries and the target's ``yaw_search``."""
        return sections(yaw_search=self.yaw_search, learning=self.learning, image_target=self.image_target)


@dataclass
class DeformResult:
    """The deformed Gaussians.

    Attributes:
        splats: the N deformed Gaussians at the settings' λ (CPU).
        field: the λ = 1 deformation of the centres (for the viewer buffers).
        settings: the settings used.
        stats: counts (outside, det J <= 0, non-finite) and timings.
        notes: warnings for the user.
    """

    splats: Splats
    field: DeformField
    settings: DeformSettings
    stats: dict[str, JsonValue]
    notes: list[str] = field(default_factory=list)


@dataclass
class WriteResult:
    """What :func:`~cagegs_ns.job.write` wrote: the new run's config.yml and/or the .ply (None where not written)."""

    config_path: Path | None = None
    ply_path: Path | None = None


@dataclass
class Outcome:
    """What a job produced.

    Attributes:
        config_path: the new run's config.yml (None when only a .ply was written).
        report: the report as JSON (what deform_report.json holds, with the final timings).
        splats: the deformed Gaussians.
        timings: seconds per stage (on CUDA first ``cuda_init``, the first CUDA call of the job).
        ply_path: the .ply written, if any.
        typed_report: the same report as a :class:`~cagegs_ns.job.report.Report`.
    """

    config_path: Path | None
    report: JsonDict
    splats: Splats
    timings: dict[str, float]
    ply_path: Path | None = None
    typed_report: Report | None = None
