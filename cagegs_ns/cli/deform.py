"""``ns-cage-deform``: deform a trained splatfacto model (or a 3DGS .ply) with a cage.

Examples:
    ns-cage-deform --load-config outputs/chair/splatfacto/2024-01-01_000000/config.yml --target chair.obj
    ns-cage-deform --load-config .../config.yml --source-cage cage.obj --deformed-cage edited.obj
    ns-cage-deform --load-ply scene.ply --target other.ply --output-ply deformed.ply
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Tuple, Union

import tyro

from cagegs_ns.cage.learn import CageLearnConfig
from cagegs_ns.image.fit import SilhouetteFitConfig


@dataclass
class DeformCommand:
    """Deform a trained splatfacto model onto a target shape with a learned (or given) cage and
    write a new nerfstudio run (the source run is never modified)."""

    load_config: Optional[Path] = None
    """Source splatfacto run: its config.yml. The latest step-*.ckpt beside it is used."""
    load_ply: Optional[Path] = None
    """Source as a 3DGS .ply (original trainer layout or SuperSplat compressed) instead of a run."""
    target: Optional[Path] = None
    """Target shape: mesh (.obj .ply .stl .off .glb), point cloud (.ply .xyz .txt .npy), 3DGS .ply or
    another splatfacto run's config.yml."""
    target_type: Literal["auto", "mesh", "points", "gaussians", "image"] = "auto"
    """How to read --target; auto detects by content (a config.yml or a 3DGS .ply is "gaussians")."""
    target_up: Optional[str] = None
    """Up axis of the target (x, y, z, -x, -y, -z); it is rotated to the source's y-up frame."""
    source_up: str = "y"
    """Up axis of the source run (nerfstudio's Blender scenes are z-up); with --target-up the target is
    rotated from its up axis to this one."""
    target_yaw: Union[float, Literal["auto"]] = 0.0
    """Rotation of the target about its up axis in degrees, applied after --target-up; "auto" tries
    0/90/180/270 about the source's up axis and keeps the one with the lowest Chamfer distance to the
    source (written into deform_report.json)."""
    target_transform: Optional[Tuple[float, ...]] = None
    """Row-major 4x4 matrix (16 numbers) applied to the target after up/yaw."""
    target_camera: Optional[int] = None
    """Image targets: index of a camera of the source run."""
    target_camera_json: Optional[Path] = None
    """Image targets: a camera as JSON (intrinsics and camera-to-world)."""
    target_text: Optional[str] = None
    """Text prompt turned into a target by a --proxy-generator plug-in."""
    proxy_generator: Optional[str] = None
    """Name of an installed proxy generator (entry-point group cagegs_ns.proxy_generators)."""
    source_cage: Optional[Path] = None
    """Manual deformation: the source cage (any closed mesh trimesh reads). Skips learning."""
    deformed_cage: Optional[Path] = None
    """Manual deformation: the edited copy of --source-cage (same vertices and faces)."""
    interpolation: float = 1.0
    """Deformation magnitude: C(l) = l*C' + (1-l)*C. 0 = source, 1 = full; outside [0,1] extrapolates."""
    num_samples: int = 30_000
    """Number of source and target points used to learn the cage."""
    crop_box: Optional[Tuple[float, float, float, float, float, float]] = None
    """xmin ymin zmin xmax ymax zmax: learn the cage from the Gaussians inside this box only."""
    source_filter: Literal["none", "density"] = "none"
    """density: learn the cage from the dense core of the source samples only, dropping sparsely
    scattered Gaussians (floaters, background) when their k-NN spacing is clearly apart from the
    object's; none: use every sample (a warning names the scattered ones when there are any)."""
    keep_target_scale: bool = False
    """Write the result at the target's scale instead of the source's."""
    jacobian: Literal["exact", "sampled"] = "exact"
    """exact: J for every Gaussian; sampled: the paper's autograd on samples + nearest neighbour."""
    jacobian_samples: int = 10_000
    """Gaussians with an autograd Jacobian in --jacobian sampled (the paper uses 10,000)."""
    covariance: Literal["jacobian", "keep"] = "jacobian"
    """jacobian: rotate/stretch every Gaussian by J; keep: move centres only (baseline)."""
    mode: Literal["cage", "bbox"] = "cage"
    """cage: mean value coordinates; bbox: anisotropic bounding-box scaling (baseline)."""
    outside: Literal["deform", "keep"] = "deform"
    """Gaussians outside the source cage: deform (extrapolate the cage map) or keep them as they are."""
    rotate_sh: bool = True
    """Rotate view-dependent colour (SH degrees 1-3) with the local rotation of the deformation."""
    learn: CageLearnConfig = field(default_factory=CageLearnConfig)
    """Cage learning settings (network, losses, steps)."""
    silhouette: SilhouetteFitConfig = field(default_factory=SilhouetteFitConfig)
    """Image targets: silhouette fit settings (steps, weights, mask background, resolution)."""
    method: Literal["cagegs", "splatfacto"] = "cagegs"
    """Method of the written run: cagegs (viewer slider and cages) or plain splatfacto."""
    output_dir: Optional[Path] = None
    """Root of the new run; default: the source run's output root (nerfstudio's output_dir)."""
    experiment_name: Optional[str] = None
    """Experiment name of the new run; default: the source's."""
    timestamp: Optional[str] = None
    """Timestamp folder of the new run; default: now."""
    output_ply: Optional[Path] = None
    """Also (or, with --load-ply, only) write the result as a standard 3DGS .ply."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto uses CUDA when it is available."""
    seed: int = 0
    """Random seed (sampling, learning)."""
    report_png: bool = True
    """Write a PNG of samples, target and cages into the run."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def main(self) -> int:
        from cagegs_ns.pipeline import run_deform

        return run_deform(self)


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import run_cli

    cmd = tyro.cli(DeformCommand)
    sys.exit(run_cli(cmd.main, verbose=cmd.verbose))


if __name__ == "__main__":
    entrypoint()
