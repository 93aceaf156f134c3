"""``ns-cage-example``: the built-in example, end to end, with nothing downloaded.

It generates a procedural scene (a textured chair on a floor, with a wall and a crate) as a real
splatfacto run with a tiny dataset, and a procedural target mesh (the chair with a taller back,
longer legs and a wider seat), then runs ``ns-cage-deform`` on the chair alone, selected by a box
around it (the rest of the scene is left as it is, the floor under the chair stays in place), and
prints the commands that open the result.

Layout (nerfstudio's): ``<output-dir>/<experiment-name>/`` holds ``data/`` and ``target.obj``, the
source run ``splatfacto/<timestamp>/`` and the deformed run ``cagegs/<timestamp>/``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console


@dataclass
class ExampleCommand:
    """Build the procedural example scene (source run + target mesh) and deform its chair onto the target."""

    output_dir: Path = Path("outputs")
    """nerfstudio's output root: the example goes to <output-dir>/<experiment-name>/."""
    experiment_name: str = "example"
    """Experiment folder of the example's data, source run and deformed run."""
    num_gaussians: int = 24_000
    """Gaussians in the procedural scene (half of them on the chair)."""
    steps: int = 150
    """Cage-learning steps (fewer than ns-cage-deform's default, to keep the example quick on a CPU)."""
    refine_steps: int = 100
    """Steps of the cage-vertex refinement stage that follows learning."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto uses CUDA when it is available."""
    seed: int = 0
    """Random seed."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def main(self) -> int:
        import trimesh  # noqa: F401  (fail early with a clear message if missing)

        from cagegs_ns.cli.deform import run_and_report
        from cagegs_ns.example import make_procedural_scene, make_procedural_target_mesh
        from cagegs_ns.job import Job, Runtime, Source, Target
        from cagegs_ns.ns.example_run import make_example_run

        console = Console(stderr=True, highlight=False, soft_wrap=True)
        experiment = self.output_dir.absolute() / self.experiment_name
        console.print(f"[bold]example[/bold] building a procedural splatfacto scene under {experiment}")
        scene = make_procedural_scene(n=self.num_gaussians, seed=self.seed)
        config = make_example_run(
            experiment,
            output_dir=self.output_dir,
            experiment_name=self.experiment_name,
            splats=scene.splats,
        )
        target = experiment / "target.obj"
        make_procedural_target_mesh().export(target)
        console.print(f"[bold]example[/bold] source run:\n{config}")
        console.print(f"[bold]example[/bold] target mesh:\n{target}")
        job = Job(
            source=Source(config=config),
            target=Target(path=target),
            runtime=Runtime(device=self.device, seed=self.seed),
        )
        select_object(job, scene, console)
        job.learn.num_steps = self.steps
        job.learn.refine_steps = self.refine_steps
        return run_and_report(job)


def select_object(job, scene, console: Console) -> None:
    """Deform only the scene's chair: the oriented box around it selects it (as ns-export's --obb-*);
    everything outside the box stays as it is and the floor under the chair stays in place."""
    box = scene.object_box
    job.selection.obb_center, job.selection.obb_rotation, job.selection.obb_scale = (
        box.center,
        box.rotation,
        box.scale,
    )

    def three(values) -> str:
        return " ".join(f"{v:g}" for v in values)

    console.print(
        f"[bold]example[/bold] selecting the chair with --obb-center {three(box.center)} "
        f"--obb-rotation {three(box.rotation)} --obb-scale {three(box.scale)}"
    )


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import run_cli

    cmd = tyro.cli(ExampleCommand)
    sys.exit(run_cli(cmd.main, verbose=cmd.verbose))


if __name__ == "__main__":
    entrypoint()
