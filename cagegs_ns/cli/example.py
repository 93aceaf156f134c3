"""``ns-cage-example``: the built-in example, end to end, with nothing downloaded.

It generates a procedural textured splat as a real (stock-format) splatfacto run with a tiny
dataset, and a procedural target mesh (the same object stretched and bent), then runs
``ns-cage-deform`` on them and prints the commands that open the result.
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
    """Build the procedural example (source run + target mesh) and deform it onto the target."""

    output_dir: Path = Path("outputs/example")
    """Where the example data, the source run and the deformed run go."""
    num_gaussians: int = 20_000
    """Gaussians in the procedural source splat."""
    steps: int = 600
    """Cage-learning steps (the full default is longer; the example is kept quick on a CPU)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto uses CUDA when it is available."""
    seed: int = 0
    """Random seed."""
    verbose: bool = False
    """Show full tracebacks on errors."""

    def main(self) -> int:
        import trimesh  # noqa: F401  (fail early with a clear message if missing)

        from cagegs_ns.cli.deform import DeformCommand
        from cagegs_ns.example import make_example_run, make_procedural_target_mesh

        console = Console(stderr=True)
        root = self.output_dir.resolve()
        root.mkdir(parents=True, exist_ok=True)
        console.print(f"[bold]example[/bold] building a procedural splatfacto run under {root}")
        config = make_example_run(root, n=self.num_gaussians, seed=self.seed)
        target = root / "target.obj"
        make_procedural_target_mesh().export(target)
        console.print(f"[bold]example[/bold] source run {config}\n[bold]example[/bold] target mesh {target}")
        cmd = DeformCommand(load_config=config, target=target, device=self.device, seed=self.seed)
        cmd.learn.num_steps = self.steps
        return cmd.main()


def entrypoint() -> None:
    """Console script entry point."""
    from cagegs_ns.cli._common import run_cli

    cmd = tyro.cli(ExampleCommand)
    sys.exit(run_cli(cmd.main, verbose=cmd.verbose))


if __name__ == "__main__":
    entrypoint()
