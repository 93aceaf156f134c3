"""The job's input: a small dataclass tree that ``ns-cage-deform``, the presets and a batch build.

A :class:`Job` groups what to deform (:class:`Source`), onto what (:class:`Target` or
:class:`ManualCages`), which Gaussians shape the cage (:class:`SelectionSpec`), how they follow it
(:class:`cagegs_ns.ops.deform.DeformSettings`), what is written (:class:`Output`) and where the maths
runs (:class:`Runtime`). :func:`cagegs_ns.job.run` runs one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Optional, Tuple, Union

import tyro
from typing_extensions import Annotated

from cagegs_ns.cage.learn import CageLearnConfig
from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import SilhouetteFitConfig
from cagegs_ns.ops.deform import DeformSettings
from cagegs_ns.proxy import ProxySettings
from cagegs_ns.select.settings import SelectionSettings, SelectMode, SourceFilter, check_choice

if TYPE_CHECKING:
    from cagegs_ns.select import OrientedBox


def _flag(name: str) -> object:
    """The command-line spelling of a job field (``ns-cage-deform``'s historic flag names)."""
    return tyro.conf.arg(name=name)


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
class SelectionSpec:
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

    def box(self) -> OrientedBox | None:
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
    :func:`~cagegs_ns.job.run`."""

    source: Annotated[Source, _Group] = field(default_factory=Source)
    """The model to deform."""
    target: Annotated[Target, _Group] = field(default_factory=Target)
    """What to deform it onto."""
    cages: Annotated[ManualCages, _Group] = field(default_factory=ManualCages)
    """A manual cage pair instead of a target."""
    selection: Annotated[SelectionSpec, _Group] = field(default_factory=SelectionSpec)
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
    def from_preset(cls, name: str = "default", **groups: object) -> Job:
        """The job of preset ``name`` (its settings over the defaults), with ``groups`` (e.g.
        ``source=Source(config=...)``) replaced. A job built otherwise records ``preset`` only.

        Raises:
            CageGSError: no preset of that name.
        """
        from cagegs_ns.presets import apply_settings, preset_settings

        job = apply_settings(cls(), preset_settings(name))
        return replace(job, preset=name, **groups)


Selection = SelectionSpec
"""The former name of :class:`SelectionSpec` (the job's selection settings), kept for scripts that
import it; :class:`cagegs_ns.select.Selection` is the object a selection finds."""
