"""``ns-cage-animate``: animate a cagegs run's cage over keyframes; a PLY sequence and (on CUDA) a video
or PNG frames.

Keyframes are ``TIME:LAMBDA`` (the run's cage pair at λ) or ``TIME:CAGE.obj`` (a cage with the
source cage's vertices and faces, e.g. one saved from the viewer). Between keyframes the cage moves
linearly in vertex positions, so every frame is an exact cage deformation.

Examples:
    ns-cage-animate --load-config outputs/chair/cagegs/2024-01-01_000000/config.yml \\
        --keyframes 0:0 2:1 --output-dir anim
    ns-cage-animate --load-config .../config.yml --keyframes 0:1 1:edited.obj 2:1 --fps 30 \\
        --camera-path camera_path.json --output-dir anim
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional, Tuple

import torch
import tyro
from rich.console import Console
from torch import Tensor

from cagegs_ns.types import Cage, Splats

CONSOLE = Console(stderr=True)


@dataclass
class AnimateCommand:
    """Animate a cagegs run (written by ns-cage-deform) through cage keyframes."""

    load_config: Path
    """The cagegs run: its config.yml (the latest checkpoint beside it is read)."""
    keyframes: List[str] = field(default_factory=lambda: ["0:0", "2:1"])
    """Keyframes TIME:LAMBDA or TIME:CAGE.obj (seconds; at least one)."""
    output_dir: Path = Path("animation")
    """Folder for frame_0000.ply ... and animation.mp4 or frame_0000.png ... (created)."""
    fps: float = 24.0
    """Frames per second."""
    end_time: Optional[float] = None
    """Last time to render (default: the last keyframe's)."""
    ply: bool = True
    """Write the PLY sequence (standard 3DGS layout)."""
    video: bool = True
    """Render the frames along the camera path (needs CUDA: gsplat)."""
    output_format: Literal["video", "images"] = "video"
    """How rendered frames are written: animation.mp4 (PyAV), or frame_0000.png ... beside the PLYs
    (as ns-render's --output-format)."""
    camera_path: Optional[Path] = None
    """A nerfstudio camera_path.json (as ns-render camera-path reads it); default: an orbit around the
    object. The animation is spread over the whole path."""
    resolution: Tuple[int, int] = (960, 540)
    """Width and height of the default orbit's video."""
    orbit_turns: float = 1.0
    """Turns of the default orbit over the animation."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to compute (auto: CUDA when available)."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def main(self) -> int:
        result = run_animation(self)
        CONSOLE.print(f"[bold green]wrote[/bold green] {result['frames']} frames to {self.output_dir}")
        return 0


# ---------------------------------------------------------------------- the run's deformation


@dataclass
class RunDeformation:
    """What a cagegs run stores of its deformation, read from its checkpoint (no nerfstudio)."""

    source: Splats
    source_cage: Cage
    deformed_verts: Tensor
    deformed_means: Tensor
    jacobian: Tensor
    rotate_sh: bool
    position_only: bool


def load_run_deformation(config_path: Path, device: torch.device) -> RunDeformation:
    """Read the source Gaussians, the cages and the stored field of a cagegs run.

    Raises:
        ValueError: if the checkpoint has no cage buffers (not written by ns-cage-deform as cagegs).
    """
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.config_peek import peek_config

    ckpt, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config_path))
    state = ckpt["pipeline"]

    def buf(name: str) -> Tensor:
        key = f"_model.{name}"
        if key not in state or state[key].shape[0] == 0:
            raise ValueError(
                f"{config_path} has no {name} buffer: not a cagegs run written by ns-cage-deform"
            )
        return state[key].to(device)

    f64 = torch.float64
    source = Splats(
        means=buf("cage_source_means").float(),
        quats=buf("cage_source_quats").float(),
        scales=buf("cage_source_scales").float(),
        opacities=splats.opacities.to(device),
        features_dc=splats.features_dc.to(device),
        features_rest=buf("cage_source_features_rest").float(),
    )
    cage = Cage(buf("cage_source_verts").to(f64), buf("cage_faces").long())
    jac = buf("cage_jacobian").float()
    means = buf("cage_deformed_means").float()
    eye = torch.eye(3, device=device)
    position_only = bool((jac == eye).all()) and not bool((means == source.means).all())
    model_cfg = peek_config(config_path).get("pipeline", {}).get("model", {})
    rotate_sh = bool(model_cfg.get("rotate_sh", True)) if isinstance(model_cfg, dict) else True
    return RunDeformation(
        source=source,
        source_cage=cage,
        deformed_verts=buf("cage_deformed_verts").to(f64),
        deformed_means=means,
        jacobian=jac,
        rotate_sh=rotate_sh and not position_only,
        position_only=position_only,
    )


def run_field(run: RunDeformation) -> Any:
    """The float64 `CageField` of the run's source Gaussians, faded as the run's stored deformation is
    (Gaussians outside its selection, or outside the cage with --outside keep, stay fixed)."""
    from cagegs_ns.cage.edit import CageField, stored_weights

    cage = run.source_cage
    means = run.source.means
    full = CageField(means, cage.verts, cage.faces, dtype=torch.float64, position_only=run.position_only)
    weights = stored_weights(means, run.deformed_means, run.jacobian, full, run.deformed_verts)
    if weights is None:
        return full
    return CageField(
        means, cage.verts, cage.faces, dtype=torch.float64, position_only=run.position_only, weights=weights
    )


# ---------------------------------------------------------------------- video


class ImageWriter:
    """Frames (uint8 [H, W, 3]) as ``frame_0000.png`` ... in a folder, each written atomically."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.count = 0

    def add(self, frame: Any) -> None:
        import numpy as np
        from PIL import Image

        from cagegs_ns.io.atomic import atomic_open

        with atomic_open(self.folder / f"frame_{self.count:04d}.png", "wb") as f:
            Image.fromarray(np.ascontiguousarray(frame)).save(f, format="PNG")
        self.count += 1

    def close(self) -> Path:
        return self.folder


class VideoWriter:
    """Frames (uint8 [H, W, 3]) into an H.264 (or MPEG-4) .mp4 with PyAV, written atomically."""

    def __init__(self, path: Path, fps: float) -> None:
        import av

        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.part")
        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        self._fps = fps
        self._stream: Any = None

    def add(self, frame: Any) -> None:
        import av
        import numpy as np

        if self._stream is None:
            height, width = frame.shape[:2]
            try:
                stream = self._container.add_stream("libx264", rate=round(self._fps))
            except Exception:  # noqa: BLE001 - a PyAV build without x264
                stream = self._container.add_stream("mpeg4", rate=round(self._fps))
            stream.width, stream.height = width - width % 2, height - height % 2
            stream.pix_fmt = "yuv420p"
            self._stream = stream
        img = np.ascontiguousarray(frame[: self._stream.height, : self._stream.width])
        for packet in self._stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            self._container.mux(packet)

    def close(self) -> Path:
        if self._stream is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        self._tmp.replace(self.path)
        return self.path


class FrameRenderer:
    """Renders frame i's Gaussians from its camera of the path (camera i·(C−1)/(F−1)) with a loaded
    model, whose Gaussians it replaces in place.

    Args:
        model: the loaded splatfacto / cagegs model.
        cameras: nerfstudio `Cameras` of the path.
        count: number of frames.
    """

    def __init__(self, model: Any, cameras: Any, count: int) -> None:
        self.model, self.cameras, self.count = model, cameras, count

    def __call__(self, index: int, splats: Splats) -> Any:
        model = self.model
        num_cams = int(self.cameras.shape[0])
        with torch.no_grad():
            for name, value in splats.as_dict().items():
                model.gauss_params[name].copy_(value.to(model.gauss_params[name]))
            k = round(index * (num_cams - 1) / max(self.count - 1, 1))
            out = model.get_outputs_for_camera(self.cameras[k : k + 1].to(model.device))
        return (out["rgb"].clamp(0, 1) * 255).byte().cpu().numpy()


def load_renderer(cmd: AnimateCommand, run: RunDeformation, count: int) -> FrameRenderer:
    """Load the run with nerfstudio; the cameras of ``--camera-path`` or an orbit around the object."""
    from cagegs_ns.ns.config_io import eval_setup_any_run

    _, pipeline, _, _ = eval_setup_any_run(Path(cmd.load_config), test_mode="inference")
    model = pipeline.model
    model.eval()
    if cmd.camera_path is not None:
        from nerfstudio.cameras.camera_paths import get_path_from_json

        cameras = get_path_from_json(json.loads(Path(cmd.camera_path).read_text()))
    else:
        means = run.source.means.detach().cpu().double()
        lo, hi = means.quantile(0.02, dim=0), means.quantile(0.98, dim=0)
        width, height = cmd.resolution
        from cagegs_ns.ns.cameras import orbit_path

        cameras = orbit_path(
            ((lo + hi) / 2).float(), 1.6 * float((hi - lo).norm()), count, width, height, cmd.orbit_turns
        )
    return FrameRenderer(model, cameras, count)


# ---------------------------------------------------------------------- the command


def run_animation(cmd: AnimateCommand, renderer: Optional[FrameRenderer] = None) -> Dict[str, Any]:
    """Write the PLY sequence and (on CUDA, or with ``renderer``) the video; returns a summary."""
    from cagegs_ns.cage.animate import animate, cage_at, frame_times, parse_keyframe, sort_keyframes
    from cagegs_ns.io.ply import write_gaussian_ply
    from cagegs_ns.ops.deform import DeformSettings

    if cmd.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but CUDA is not available")
    use_cuda = cmd.device == "cuda" or (cmd.device == "auto" and torch.cuda.is_available())
    device = torch.device("cuda" if use_cuda else "cpu")
    if cmd.video and cmd.output_format == "video" and (use_cuda or renderer is not None):
        try:  # before anything is loaded or written
            import av  # noqa: F401
        except ImportError as exc:
            raise ValueError(
                f"writing the video needs PyAV (pip install av; nerfstudio installs it): {exc}; "
                "--output-format images writes PNG frames instead, --no-video the PLY sequence alone"
            ) from exc
    run = load_run_deformation(Path(cmd.load_config), device)
    keys = sort_keyframes([parse_keyframe(s, run.source_cage, run.deformed_verts) for s in cmd.keyframes])
    end = keys[-1].time if cmd.end_time is None else float(cmd.end_time)
    times = frame_times(keys[0].time, end, cmd.fps)
    field_ = run_field(run)
    settings = DeformSettings(rotate_sh=run.rotate_sh, covariance="keep" if run.position_only else "jacobian")
    out_dir = Path(cmd.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    video = None
    if cmd.video and renderer is None:
        if use_cuda:
            renderer = load_renderer(cmd, run, len(times))
        else:
            CONSOLE.print(
                "[yellow]video skipped: rendering needs CUDA (gsplat); writing the PLY sequence[/yellow]"
            )
    if cmd.video and renderer is not None:
        if cmd.output_format == "images":
            video = ImageWriter(out_dir)
        else:
            video = VideoWriter(out_dir / "animation.mp4", cmd.fps)
    for i, splats in enumerate(animate(run.source, field_, [cage_at(keys, t) for t in times], settings)):
        if cmd.ply:
            write_gaussian_ply(out_dir / f"frame_{i:04d}.ply", splats.to("cpu"))
        if video is not None and renderer is not None:
            video.add(renderer(i, splats))
    summary: Dict[str, Any] = {"frames": len(times), "fps": cmd.fps, "times": times}
    if video is not None:
        summary["video" if cmd.output_format == "video" else "images"] = str(video.close())
    (out_dir / "animation.json").write_text(
        json.dumps({**summary, "keyframes": [{"time": k.time, "cage": k.label} for k in keys]}, indent=2)
    )
    return summary


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import run_cli

    cmd = tyro.cli(AnimateCommand)
    sys.exit(run_cli(cmd.main, verbose=cmd.verbose))


if __name__ == "__main__":
    entrypoint()
