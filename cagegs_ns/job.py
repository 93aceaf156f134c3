"""A deformation job as a small dataclass tree, and :func:`run`, which runs it stage by stage.

Stages, in order (each a function that takes only what it needs and returns a typed result):

1. :func:`plan` — check every input cheaply and decide where the output goes (nothing is read
   beyond headers, nothing is written);
2. :func:`resolve_target` — the target shape, the image targets, or the manual cage pair;
3. :func:`load_source` — the source Gaussians (a splatfacto run or a 3DGS .ply);
4. :func:`select` — which source samples shape the cage (crop box, density filter), or, with an
   oriented box, which Gaussians are the object in its scene (:mod:`cagegs_ns.select`);
5. the cage: :func:`learn_cage` | :func:`manual_cage` | :func:`silhouette_cage`;
6. :func:`deform` — every Gaussian through the cage (:func:`cagegs_ns.ops.deform.deform_splats`),
   or only the object's (:func:`cagegs_ns.select.deform_scene`);
7. :func:`write` — the new nerfstudio run and/or the .ply, with cages and the report.

The report (``deform_report.json``) is assembled from the stage results by :func:`run`. Nothing
here imports nerfstudio; only writing a run from a .ply source (no source config) does.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Tuple, Union

import torch
import tyro
from rich.console import Console
from typing_extensions import Annotated

from cagegs_ns._version import __version__
from cagegs_ns.cage.learn import CageLearnConfig, LearnedCages, learn_cages
from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import SilhouetteFitConfig
from cagegs_ns.ops.deform import DeformField, DeformSettings, check_lambda, deform_splats, interpolate_cage
from cagegs_ns.proxy import ProxySettings
from cagegs_ns.select.settings import SelectionSettings, SelectMode, SourceFilter, check_choice, sample_filter
from cagegs_ns.threads import Background, configure_threads
from cagegs_ns.types import Cage, Splats

CONSOLE = Console(stderr=True, soft_wrap=True)


def _flag(name: str) -> Any:
    """The command-line spelling of a job field (``ns-cage-deform``'s historic flag names)."""
    return tyro.conf.arg(name=name)


# ---------------------------------------------------------------------------------------------
# the job description
# ---------------------------------------------------------------------------------------------


@dataclass
class Source:
    """The model to deform: a splatfacto run or a 3DGS .ply (exactly one)."""

    config: Annotated[Optional[Path], _flag("load-config")] = None
    """Source splatfacto run: its config.yml (the latest checkpoint beside it is used)."""
    ply: Annotated[Optional[Path], _flag("load-ply")] = None
    """Source as a 3DGS .ply (original trainer layout or SuperSplat compressed) instead of a run."""
    up: Annotated[str, _flag("source-up")] = "y"
    """Up axis of the source (x, y, z, -x, -y, -z); a target's up axis is turned onto it."""


@dataclass
class Target:
    """What to deform the source onto (a shape, images, or a text prompt)."""

    path: Annotated[Optional[Path], _flag("target")] = None
    """Target: a mesh, point cloud or 3DGS file, another splatfacto run's config.yml, or an image."""
    kind: Annotated[Literal["auto", "mesh", "points", "gaussians", "image"], _flag("target-type")] = "auto"
    """How to read the target; auto detects by content."""
    up: Annotated[Optional[str], _flag("target-up")] = None
    """Up axis of the target (x, y, z, -x, -y, -z); it is turned onto the source's up axis."""
    yaw: Annotated[Union[float, Literal["auto"]], _flag("target-yaw")] = 0.0
    """Turn of the target about the up axis in degrees; auto keeps the best of 0/90/180/270."""
    transform: Annotated[Optional[Tuple[float, ...]], _flag("target-transform")] = None
    """Row-major 4x4 matrix (16 numbers) applied to the target after up and yaw."""
    camera: Annotated[Optional[int], _flag("target-camera")] = None
    """Image targets: index of a training camera of the source run."""
    camera_json: Annotated[Optional[Path], _flag("target-camera-json")] = None
    """Image targets: a camera as JSON (intrinsics and camera-to-world)."""
    text: Annotated[Optional[str], _flag("target-text")] = None
    """Text prompt turned into a target mesh by a proxy generator."""
    proxy_generator: Annotated[Optional[str], _flag("proxy-generator")] = None
    """Generator of --target-text (entry-point group cagegs_ns.proxy_generators); default: shap-e."""
    image_proxy: Annotated[Optional[str], _flag("image-proxy")] = None
    """Generator of an image --target without a camera (inflate, shap-e or another installed one);
    default: shap-e when the generators extra and its image weights are installed, else inflate."""


@dataclass
class ManualCages:
    """A cage pair given by hand instead of a target (skips learning)."""

    source: Annotated[Optional[Path], _flag("source-cage")] = None
    """The source cage: any closed mesh around the source."""
    deformed: Annotated[Optional[Path], _flag("deformed-cage")] = None
    """The edited copy of the source cage (same vertices and faces, moved)."""

    @property
    def given(self) -> bool:
        return self.source is not None or self.deformed is not None


@dataclass
class Selection:
    """Which Gaussians shape the cage."""

    num_samples: int = 30_000
    """Source and target points used to learn the cage."""
    select: SelectMode = "auto"
    """auto: find the object and move only it (the rest stays bitwise); all: move every Gaussian."""
    crop_box: Optional[Tuple[float, float, float, float, float, float]] = None
    """xmin ymin zmin xmax ymax zmax: learn the cage from the Gaussians inside this box only."""
    source_filter: SourceFilter = "auto"
    """density: leave scattered Gaussians (floaters, background) out of the cage; none: use every sample;
    auto: density in an object's box (an oriented box, or the object found by default), none elsewhere."""
    obb_center: Optional[Tuple[float, float, float]] = None
    """Oriented box around one object of a scene, as ns-export's --obb-*: only it is deformed."""
    obb_rotation: Optional[Tuple[float, float, float]] = None
    """Roll, pitch, yaw of the oriented box in radians."""
    obb_scale: Optional[Tuple[float, float, float]] = None
    """Full edge lengths of the oriented box."""
    scene: Annotated[SelectionSettings, tyro.conf.OmitArgPrefixes] = field(default_factory=SelectionSettings)
    """With an oriented box: the support under the object, its base, the fades at the box and support."""

    def __post_init__(self) -> None:
        check_choice(self.select, SelectMode, "--select")
        check_choice(self.source_filter, SourceFilter, "--source-filter")

    def box(self):
        """The oriented box of ``obb_*`` (a :class:`cagegs_ns.select.OrientedBox`), None without one.

        Raises:
            CageGSError: only some of the three given, invalid values, or a crop box as well.
        """
        from cagegs_ns.select import OrientedBox

        given = (self.obb_center, self.obb_rotation, self.obb_scale)
        if all(v is None for v in given):
            return None
        if any(v is None for v in given):
            raise CageGSError(
                "an oriented box needs all three of --obb-center, --obb-rotation and --obb-scale"
            )
        if self.crop_box is not None:
            raise CageGSError("give either --crop-box or an oriented box (--obb-*), not both")
        return OrientedBox.from_flags(self.obb_center, self.obb_rotation, self.obb_scale)


@dataclass
class Output:
    """What is written and where."""

    method: Literal["cagegs", "splatfacto"] = "cagegs"
    """Method of the written run: cagegs (viewer slider and cages) or plain splatfacto."""
    output_dir: Optional[Path] = None
    """Root of the new run; default: the source run's output root."""
    experiment_name: Optional[str] = None
    """Experiment name of the new run; default: the source's."""
    timestamp: Optional[str] = None
    """Timestamp folder of the new run; default: now."""
    output_ply: Optional[Path] = None
    """Also (with a .ply source: only) write the result as a standard 3DGS .ply."""
    report_png: bool = True
    """Write a PNG of samples, target and cages (deform_report.png)."""
    force: bool = False
    """Write the result even when the result guard finds it clearly broken."""
    keep_target_scale: bool = False
    """Give the result the target's size instead of the source's."""


@dataclass
class Runtime:
    """Where and how the job runs."""

    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto uses CUDA when it is available."""
    threads: Optional[int] = None
    """CPU threads for PyTorch; default: chosen by cagegs_ns."""
    seed: int = 0
    """Random seed of sampling, learning and the sampled Jacobian."""
    progress: bool = True
    """Show progress bars."""


_Group = tyro.conf.OmitArgPrefixes  # a group's fields keep their plain flag names (--target-up, ...)


@dataclass
class Job:
    """Everything a deformation needs. Build one in Python or with ``ns-cage-deform``; run it with
    :func:`run`."""

    source: Annotated[Source, _Group] = field(default_factory=Source)
    """The model to deform."""
    target: Annotated[Target, _Group] = field(default_factory=Target)
    """What to deform it onto."""
    cages: Annotated[ManualCages, _Group] = field(default_factory=ManualCages)
    """A manual cage pair instead of a target."""
    selection: Annotated[Selection, _Group] = field(default_factory=Selection)
    """Which Gaussians shape the cage."""
    deform: Annotated[DeformSettings, _Group] = field(default_factory=DeformSettings)
    """How the Gaussians follow the cage."""
    output: Annotated[Output, _Group] = field(default_factory=Output)
    """What is written and where."""
    runtime: Annotated[Runtime, _Group] = field(default_factory=Runtime)
    """Device, threads, seed."""
    learn: CageLearnConfig = field(default_factory=CageLearnConfig)
    """Cage learning (network, losses, steps)."""
    silhouette: SilhouetteFitConfig = field(default_factory=SilhouetteFitConfig)
    """Image targets: the silhouette fit."""
    proxy: Annotated[ProxySettings, _Group] = field(default_factory=ProxySettings)
    """Text targets and images without a camera: the proxy generator's settings."""
    preset: str = "default"
    """Named settings to start from (configs/: default, paper, position-only, bbox-scaling,
    preview); flags change single settings on top."""

    @classmethod
    def from_preset(cls, name: str = "default", **groups: Any) -> Job:
        """The job of preset ``name`` (its settings over the defaults), with ``groups`` (e.g.
        ``source=Source(config=...)``) replaced. A job built otherwise records ``preset`` only.

        Raises:
            CageGSError: no preset of that name.
        """
        from cagegs_ns.presets import apply_settings, preset_settings

        job = apply_settings(cls(), preset_settings(name))
        return replace(job, preset=name, **groups)


# ---------------------------------------------------------------------------------------------
# stage results
# ---------------------------------------------------------------------------------------------


@dataclass
class Plan:
    """What :func:`plan` decided before any expensive work.

    Attributes:
        device: where the maths runs.
        target_kind: "shape", "image", "proxy" or "manual".
        run_dir: the new run's folder (None: a .ply output only).
        output_root, experiment_name, timestamp: its parts.
    """

    device: torch.device
    target_kind: str
    run_dir: Path | None = None
    output_root: Path | None = None
    experiment_name: str | None = None
    timestamp: str | None = None


@dataclass
class TargetResult:
    """What :func:`resolve_target` produced: exactly one of ``shape``, ``image`` or ``manual``.

    Attributes:
        kind: "shape", "image" or "manual".
        shape: the sampled target shape (``cagegs_ns.targets.TargetShape``), in the source's up frame.
        image: the image targets (``cagegs_ns.image.target.ImageTargetSpec``).
        manual: the checked (source, deformed) cage pair, wound outward.
        path: the shape file used (a proxy generator's output for text targets).
        files: files to put into the run (a proxy target's ``target_proxy.obj``).
        report: the report's ``target`` / ``proxy_target`` entries.
        notes: warnings for the user.
    """

    kind: str
    shape: Any = None
    image: Any = None
    manual: tuple[Cage, Cage] | None = None
    path: Path | None = None
    files: dict[str, bytes | str] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    work_dir: Any = None  # keeps a proxy generator's folder alive as long as the result
    proxy_mesh: Any = None  # a proxy target's (verts, faces, label), for the report PNG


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
    ckpt: dict[str, Any] | None = None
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
        report: the report's ``source_density`` entry.
        notes: warnings for the user.
    """

    points: torch.Tensor
    report: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    scene: Any = None
    """With an oriented box: the object in its scene (a :class:`cagegs_ns.select.Selection`)."""
    cameras: Any = None
    """The source run's training cameras (model frame), where the selection read them."""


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
        report: the report's ``learning`` / ``image_target`` / ``target`` additions.
        notes: warnings for the user.
        timings: seconds per sub-step.
        outside: the ``--outside`` policy the deformation must use with this pair (None: the job's).
    """

    method: str
    cage_src: Cage
    cage_dst: Cage
    learned: LearnedCages | None = None
    target_points: torch.Tensor | None = None
    png: bytes | None = None
    report: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    outside: str | None = None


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
    stats: dict[str, Any]
    notes: list[str] = field(default_factory=list)


@dataclass
class WriteResult:
    """What :func:`write` wrote: the new run's config.yml and/or the .ply (None where not written)."""

    config_path: Path | None = None
    ply_path: Path | None = None


@dataclass
class Outcome:
    """What a job produced.

    Attributes:
        config_path: the new run's config.yml (None when only a .ply was written).
        report: the report (as written into deform_report.json).
        splats: the deformed Gaussians.
        timings: seconds per stage (on CUDA first ``cuda_init``, the first CUDA call of the job).
        ply_path: the .ply written, if any.
    """

    config_path: Path | None
    report: dict[str, Any]
    splats: Splats
    timings: dict[str, float]
    ply_path: Path | None = None


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------


def pick_device(name: str) -> torch.device:
    """``auto`` → CUDA when available, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise CageGSError("--device cuda was given but no CUDA device is available (use --device auto/cpu)")
    return torch.device(name)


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

    def __exit__(self, *exc: Any) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.seconds[self._name] = self.seconds.get(self._name, 0.0) + time.perf_counter() - self._t0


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


def jsonable(obj: Any) -> Any:
    """A JSON-ready copy of nested dataclasses, dicts, tensors and paths (non-finite floats as text)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


# ---------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------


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
        proxy_report: dict[str, Any] = {}
        resolved = resolve_image_or_text_target(
            target.path, target.kind, target.camera, target.camera_json, target.text, target.proxy_generator,
            source_config=source_config, work_dir=work.name, config=silhouette, image_proxy=target.image_proxy,
            proxy_settings=proxy, device=device, proxy_report=proxy_report,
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
        result.report["proxy_target"] = {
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
    result.report["target"] = {
        "path": str(shape_path),
        "kind": shape.kind,
        "points": int(shape.points.shape[0]),
        "frame": {
            "up": up,
            "source_up": source_up,
            "yaw_deg": target.yaw,
            "transform": target.transform,
        },
    }
    return result


def _proxy_mesh(path: Path, label: str) -> tuple[Any, Any, str] | None:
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


def _filter_sparse_samples(
    points: torch.Tensor,
    source_filter: Literal["none", "density"],
    device: torch.device | None = None,
    crop_hint: bool = True,
) -> tuple[torch.Tensor, str | None, dict]:
    """Split the samples into a dense core and scattered Gaussians; with ``density`` keep the core.
    The neighbour search runs on ``device`` (default: the points'; on a GPU it needs no scipy).
    ``crop_hint``: the warning may suggest a crop box (not within an oriented box).
    Returns (samples, a warning or None, report)."""
    from cagegs_ns.targets import split_sparse_samples

    split = split_sparse_samples(points if device is None else points.to(device))
    split = replace(split, dense=split.dense.to(points.device))
    info: dict[str, Any] = {"filter": source_filter, "split": split.split}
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
    selection: Selection,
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
    return SelectionResult(points, {"source_density": info}, [note] if note else [])


ALL_IN_BOX = 0.99
"""The found object's box holding this share of the Gaussians or more leaves nothing to keep apart:
the job then deforms every Gaussian (as ``--select all``)."""


def find_source_object(
    splats: Splats,
    selection: Selection,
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
    result.report["object"] = found.report
    result.notes[:0] = found.notes
    if why is not None and source_config is not None:
        result.notes.insert(0, f"the object was found without cameras: {why}")
    return result


def select_object_in_scene(
    splats: Splats,
    selection: Selection,
    box: Any,
    *,
    seed: int = 0,
    core: torch.Tensor | None = None,
    cameras: Any = None,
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
    return SelectionResult(points, {"source_density": info, "selection": dict(r)}, notes, scene, cameras)


def selection_figure(splats: Splats, selection: SelectionResult, *, title: str | None = None) -> bytes:
    """``selection.png``: the Gaussians that move (red) among the others and the box
    (:func:`cagegs_ns.select.objects.selection_png`)."""
    from cagegs_ns.select.objects import selection_png

    scene = selection.scene
    r = scene.report
    head = f"{title} — " if title else ""
    text = f"{head}{r['object']:,} of {r['num_gaussians']:,} Gaussians move; {scene.box.describe()}"
    return selection_png(splats.means, splats.opacities, scene.box, scene.moving, title=text)


def learn_cage_in_scene(
    selection: SelectionResult,
    target_points: torch.Tensor,
    config: CageLearnConfig,
    *,
    to_source_up: str | None = None,
    **kwargs: Any,
) -> CageResult:
    """:func:`learn_cage` in the object's frame (y along the support's normal, so a y-up target
    stands on the support), the cages brought back to the model's frame.

    Args:
        selection: from :func:`select_object_in_scene`.
        target_points: [Q, 3] target samples from :func:`resolve_target`.
        config: learning settings.
        to_source_up: the up axis :func:`resolve_target` turned the target to (None: it left the
            target y-up); the target is turned back to y-up first.
        kwargs: the other arguments of :func:`learn_cage` (not ``source_up``).
    """
    from cagegs_ns.targets import up_rotation

    frame = selection.scene.frame
    if to_source_up is not None:
        target_points = (
            target_points @ torch.as_tensor(up_rotation(to_source_up), dtype=target_points.dtype).T
        )
    cages = learn_cage(frame.to_local(selection.points), target_points, config, source_up="y", **kwargs)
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
        points: [P, 3] source samples (from :func:`select`).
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

    report: dict[str, Any] = {}
    timings: dict[str, float] = {}
    if yaw_auto:
        t0 = time.perf_counter()
        yaw, scores = search_yaw(points, target_points, up=source_up, seed=seed)
        rot = torch.as_tensor(rotation_about_up(yaw, source_up), dtype=target_points.dtype)
        lo, hi = target_points.amin(0), target_points.amax(0)
        center = (lo + hi) / 2
        target_points = (target_points - center) @ rot.T + center
        timings["search_yaw"] = time.perf_counter() - t0
        report["yaw_search"] = {"chosen_deg": yaw, "chamfer_by_yaw_deg": scores}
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
    report["learning"] = {
        "chamfer_before": learned.chamfer_before,
        "chamfer_after": learned.chamfer_after,
        "losses": learned.losses,
        "outside_fraction_of_samples": learned.outside_fraction,
        "unfold": learned.unfold,
        "timings": learned.timings,
        "cuda_graph": learned.cuda_graph,
    }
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
        report=report,
        timings=timings,
    )


def manual_cage(target: TargetResult) -> CageResult:
    """The manual cage pair of :func:`resolve_target` as the job's cages."""
    if target.manual is None:
        raise CageGSError("no manual cages: give --source-cage and --deformed-cage")
    cs, cd = target.manual
    return CageResult("manual", cs, cd)


def silhouette_cage(
    splats: Splats,
    image: Any,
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
        image: the image targets from :func:`resolve_target`.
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
        report={"image_target": fit.report_json},
        notes=list(image.notes) + list(r.warnings),
        outside=outside,
    )


def selected_objects(splats: Splats, settings: Selection, selection: SelectionResult | None):
    """[N] bool: the Gaussians of the selected object (the oriented box's object, the crop box's
    content), None when nothing is selected (every Gaussian)."""
    if selection is not None and selection.scene is not None:
        return selection.scene.moving.cpu()
    if settings.crop_box is not None:
        from cagegs_ns.select import AxisBox

        return AxisBox.from_flag(settings.crop_box).within(splats.means).cpu()
    return None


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


def _fold_and_nonfinite_notes(stats: dict[str, Any]) -> list[str]:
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
) -> tuple[DeformResult, dict[str, Any]]:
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
) -> Any:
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
        image_report=cages.report.get("image_target"),
    )


def report_files(
    cages: CageResult,
    lam: float,
    *,
    source_points: torch.Tensor | None = None,
    report_png: bool = True,
    title: str | None = None,
    background: bool = False,
    target_mesh: tuple[Any, Any, str] | None = None,
) -> dict[str, bytes | str | Callable[[], bytes]]:
    """The files beside the result: cages as OBJ (``cage_interpolated.obj`` when λ ≠ 1) and the
    report PNG (``deform_report.png``: the learned, manual or fitted cages over the source).

    With ``background`` the PNG is drawn in a thread that overlaps what the caller does next, and
    its entry is a function that waits for the bytes (and raises the drawing's error), which
    :func:`write` and ``write_run`` call when they write the file. ``target_mesh`` (a proxy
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
) -> dict[str, Any]:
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
) -> tuple[DeformResult, list[dict[str, Any]]]:
    """The deformation of a learned or fitted cage pair with no folded Gaussian: while some
    Gaussians fold, :func:`repair_folds` at them and ``redo()`` the deformation, at most
    :data:`FOLD_REPAIRS` times. A manual cage pair is returned as it is (its folds stay a warning).

    Returns:
        The deformation and the repairs' reports (empty when nothing folded).

    Raises:
        CageGSError: the cage still folds after the repairs (with the counts and what to try).
    """
    repairs: list[dict[str, Any]] = []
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


def write(
    output: Output,
    location: Plan,
    source: SourceResult,
    result: DeformResult,
    cages: CageResult,
    *,
    files: dict[str, bytes | str | Callable[[], bytes]] | None = None,
    report: dict[str, Any] | None = None,
    selection_box: Any = None,
) -> WriteResult:
    """Writes the new run (a splatfacto source) and/or the .ply, with the files and the report.

    The cagegs viewer buffers (:func:`cagegs_ns.types.viewer_buffers`) go into the run's checkpoint
    for ``method="cagegs"``, with the oriented box ``selection_box`` (if any) as the
    ``cage_obb_*`` buffers. With a .ply source the files and the report are written beside the
    .ply as ``<stem>.cage_source.obj``, ``<stem>.deform_report.json``, ``<stem>.deform_report.png``.
    A file given as a function (see :func:`report_files`) is called when it is written, after the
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


# ---------------------------------------------------------------------------------------------
# the whole job
# ---------------------------------------------------------------------------------------------


def _box_buffers(box: Any) -> dict[str, torch.Tensor]:
    from cagegs_ns.select import buffers_of

    return buffers_of(box)


def run(
    job: Job,
    *,
    load: Callable[[Source], SourceResult] | None = None,
    report_extra: dict[str, Any] | None = None,
) -> Outcome:
    """Runs the job stage by stage and returns what it produced.

    Every input is checked (:func:`plan`) before anything expensive happens, so a bad input costs
    nothing and leaves no output behind.

    ``load`` reads the source in place of :func:`load_source` (e.g. a cache that loads a source once
    for many jobs; the stages never modify what it returns); ``report_extra`` adds entries to the
    report (e.g. a batch's job hash).

    Raises:
        CageGSError: an invalid input or setting (one line).
        FileNotFoundError: a named input does not exist.
    """
    threads = configure_threads(job.runtime.threads)
    location = plan(job)
    device = location.device
    seed = job.runtime.seed
    timer = _StageTimer(device)
    if device.type == "cuda":
        timer.first_cuda_call()
    report: dict[str, Any] = {
        "cagegs_ns_version": __version__,
        "device": str(device),
        "threads": threads,
        "preset": job.preset,
        **(report_extra or {}),
    }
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
    report.update(target.report)

    with timer("load_source"):
        source = (load or load_source)(job.source)
    splats = source.splats
    report.update({"num_gaussians": splats.num, "sh_degree": splats.sh_degree, "source": str(source.path)})
    report["step"] = source.step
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
        report.update(selection.report)
        if selection.scene is not None:
            box = selection.scene.box

    # The report figure is drawn in a thread. On a GPU it overlaps the deformation and the write;
    # on the CPU only the write, as it would take cores from the deformation's intra-op threads.
    overlap = device.type == "cuda"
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
            common = dict(
                yaw_auto=job.target.yaw == "auto",
                seed=seed,
                keep_target_scale=job.output.keep_target_scale,
                device=device,
                progress=job.runtime.progress,
            )
            if selection.scene is None:
                cages = learn_cage(
                    selection.points, target.shape.points, job.learn, source_up=job.source.up, **common
                )
            else:
                given_up = job.target.up is not None or location.target_kind == "proxy"
                turned = given_up and job.source.up not in (None, "y", "+y")
                cages = learn_cage_in_scene(
                    selection,
                    target.shape.points,
                    job.learn,
                    to_source_up=job.source.up if turned else None,
                    **common,
                )
    notes += cages.notes
    for key, value in cages.report.items():
        if key == "yaw_search":
            report.setdefault("target", {})["yaw_search"] = value
        else:
            report[key] = value
    if "yaw_search" in cages.report:
        report["target"]["frame"]["yaw_deg"] = cages.report["yaw_search"]["chosen_deg"]
    learn_points = None  # the source samples in the frame the cage was learned in
    if selection is not None:
        scene = selection.scene
        learn_points = selection.points if scene is None else scene.frame.to_local(selection.points)

    def files_beside() -> dict[str, Any]:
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
                files["selection.png"] = selection_figure(splats, selection, title=source.label)
            return {**files, **target.files}

    files = files_beside() if overlap else None
    deform_settings = job.deform if cages.outside is None else replace(job.deform, outside=cages.outside)

    def deform_all() -> DeformResult:
        if selection is not None and selection.scene is not None:
            result, added = deform_in_scene(
                splats, selection, cages, deform_settings, job.selection.scene, device=device, seed=seed
            )
            report["selection"].update(added)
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
        report["fold_repairs"] = repairs
        files = None  # the cage files show the repaired cage
    notes += result.notes
    report["deformation"] = jsonable(result.stats)
    report["outside_source_cage"] = result.field.num_outside
    with timer("guard"):
        verdict = guard_result(splats, result, cages, selection)
    report["guard"] = verdict.as_json()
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
    report["warnings"] = notes
    report["settings"] = jsonable(job)
    files = files_beside() if files is None else files
    report["timings"] = dict(timer.seconds)
    with timer("write"):
        written = write(
            job.output, location, source, result, cages, files=files, report=report, selection_box=box
        )
    timings = dict(timer.seconds)
    total = sum(timings.values())
    CONSOLE.print(
        "[bold]timings[/bold] "
        + ", ".join(f"{k} {v:.2f}s" for k, v in timings.items())
        + f" (total {total:.2f}s)"
    )
    if device.type == "cuda":
        report["peak_gpu_memory_bytes"] = int(torch.cuda.max_memory_allocated(device))
    report["timings"] = timings
    return Outcome(written.config_path, report, result.splats, timings, written.ply_path)
