"""``ns-cage-deform``: deform a trained splatfacto model (or a 3DGS .ply) with a cage.

Examples:
    ns-cage-deform --load-config outputs/chair/splatfacto/2024-01-01_000000/config.yml --target chair.obj
    ns-cage-deform --preset preview --load-config .../config.yml --target chair.obj
    ns-cage-deform --load-config .../config.yml --source-cage cage.obj --deformed-cage edited.obj
    ns-cage-deform --load-ply scene.ply --target other.ply --output-ply deformed.ply

The command only builds a :class:`cagegs_ns.job.Job` from the flags and runs it.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Optional

import tyro
from rich.console import Console
from typing_extensions import Annotated

from cagegs_ns.cage.learn import CageLearnConfig
from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import SilhouetteFitConfig
from cagegs_ns.job import Job, SelectionSpec, run
from cagegs_ns.ops.deform import DeformSettings, check_lambda
from cagegs_ns.presets import preset_names
from cagegs_ns.proxy import ProxySettings
from cagegs_ns.select import SelectionSettings

_PRESET_METAVAR = "{" + ",".join(preset_names()) + "}"


@dataclass
class _DeformFlags(DeformSettings):
    """How the Gaussians follow the cage."""

    def __post_init__(self) -> None:
        """Checked when the job is built, so that a bad value is one error line."""


@dataclass
class DeformCommand(Job):
    """Deform a trained splatfacto model onto a target shape with a learned (or given) cage and
    write a new nerfstudio run (the source run is never modified)."""

    preset: Annotated[str, tyro.conf.arg(metavar=_PRESET_METAVAR)] = "default"
    """Named settings to start from (configs/); flags change single settings on top."""
    deform: Annotated[_DeformFlags, tyro.conf.OmitArgPrefixes] = field(default_factory=_DeformFlags)
    """How the Gaussians follow the cage."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def to_job(self) -> Job:
        """The job these flags describe.

        Raises:
            ValueError: an invalid deformation setting.
        """
        groups = {f.name: getattr(self, f.name) for f in fields(Job)}
        groups["deform"] = DeformSettings(
            **{f.name: getattr(self.deform, f.name) for f in fields(DeformSettings)}
        )
        return Job(**groups)

    def main(self) -> int:
        check_lambda(self.deform.interpolation, "--interpolation")
        if self.preset != getattr(self, "_preset_applied", "default"):
            raise CageGSError(
                f"--preset {self.preset} was not applied: build the command with "
                "cagegs_ns.cli.deform.parse_command"
            )
        return run_and_report(self.to_job())


@dataclass
class _BriefDeform(_DeformFlags):
    """How the Gaussians follow the cage (more: --help-all)."""

    jacobian_batch: tyro.conf.Suppress[int] = DeformSettings.jacobian_batch
    jacobian_backend: tyro.conf.Suppress[str] = DeformSettings.jacobian_backend
    chunk_elements: tyro.conf.Suppress[Optional[int]] = DeformSettings.chunk_elements
    gaussian_chunk: tyro.conf.Suppress[int] = DeformSettings.gaussian_chunk
    min_scale: tyro.conf.Suppress[float] = DeformSettings.min_scale


@dataclass
class _BriefSelection(SelectionSpec):
    """Which Gaussians shape the cage (the settings of an oriented box's scene: --help-all)."""

    scene: tyro.conf.Suppress[SelectionSettings] = field(default_factory=SelectionSettings)


@dataclass
class _BriefHelp(DeformCommand):
    """Deform a trained splatfacto model onto a target shape with a learned (or given) cage and
    write a new nerfstudio run (the source run is never modified). Expert settings of cage
    learning (--learn.*), of image targets (--silhouette.*), of text and image proxies (--proxy-*)
    and of an object's scene (--support, --base, ...): ns-cage-deform --help-all."""

    deform: Annotated[_BriefDeform, tyro.conf.OmitArgPrefixes] = field(default_factory=_BriefDeform)
    selection: Annotated[_BriefSelection, tyro.conf.OmitArgPrefixes] = field(default_factory=_BriefSelection)
    learn: tyro.conf.Suppress[CageLearnConfig] = field(default_factory=CageLearnConfig)
    silhouette: tyro.conf.Suppress[SilhouetteFitConfig] = field(default_factory=SilhouetteFitConfig)
    proxy: tyro.conf.Suppress[ProxySettings] = field(default_factory=ProxySettings)


def _preset_arg(args: Sequence[str]) -> str:
    """The value of ``--preset`` in ``args`` (the last one wins, as in tyro), else "default"."""
    name = "default"
    for i, a in enumerate(args):
        if a == "--preset" and i + 1 < len(args):
            name = args[i + 1]
        elif a.startswith("--preset="):
            name = a.split("=", 1)[1]
    return name


def parse_command(args: Sequence[str] | None = None) -> DeformCommand:
    """Parses ``ns-cage-deform`` flags: the ``--preset`` settings first, the other flags on top.

    ``--help`` shows the common flags, ``--help-all`` every flag.
    """
    args = list(sys.argv[1:] if args is None else args)
    name = _preset_arg(args)
    if "--help-all" in args:
        return tyro.cli(DeformCommand, args=["--help"])
    if "-h" in args or "--help" in args:
        return tyro.cli(_BriefHelp, args=["--help"])
    base = DeformCommand.from_preset(name) if name in preset_names() else DeformCommand()
    cmd = tyro.cli(DeformCommand, args=args, default=base)
    if cmd.preset not in preset_names():
        raise CageGSError(f"no preset {cmd.preset!r}; known presets: {', '.join(preset_names())}")
    cmd._preset_applied = name  # type: ignore[attr-defined]
    return cmd


def run_and_report(job: Job) -> int:
    """Runs ``job`` and prints how to open the result (each command whole, on its own line)."""
    outcome = run(job)
    if outcome.config_path is not None:
        config = outcome.config_path
        out = Console(soft_wrap=True, highlight=False)
        out.print(f"[bold green]new run[/bold green] {config}")
        out.print("  view:", markup=False)
        out.print(f"    ns-viewer --load-config {config}", markup=False)
        out.print("  export:", markup=False)
        out.print(
            f"    ns-export gaussian-splat --load-config {config} --output-dir {Path(config).parent / 'export'}",
            markup=False,
        )
    return 0


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import exit_now, run_cli

    args = sys.argv[1:]
    exit_now(run_cli(lambda: parse_command(args).main(), verbose="--verbose" in args), main=entrypoint)


if __name__ == "__main__":
    entrypoint()
