"""The package's shape: pyproject.toml ships every package of cagegs_ns and the top-level configs/ as
cagegs_ns.configs, the version is one, and the core imports without nerfstudio."""

from __future__ import annotations

import subprocess
import sys

import pytest
from _subprocess import repo_env
from conftest import REPO

tomllib = pytest.importorskip("tomllib")


def _setuptools() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_is_listed():
    listed = set(_setuptools()["packages"])
    on_disk = {
        ".".join(p.parent.relative_to(REPO).parts)
        for p in (REPO / "cagegs_ns").rglob("__init__.py")
        if "__pycache__" not in p.parts
    }
    assert on_disk <= listed, sorted(on_disk - listed)


def test_presets_ship_as_cagegs_ns_configs():
    st = _setuptools()
    assert st["package-dir"]["cagegs_ns.configs"] == "configs"
    assert "cagegs_ns.configs" in st["packages"]
    assert "*.yaml" in st["package-data"]["cagegs_ns.configs"]
    assert (REPO / "configs" / "__init__.py").is_file()
    names = {p.stem for p in (REPO / "configs").glob("*.yaml")}
    assert {"default", "paper", "position-only", "bbox-scaling", "preview"} <= names


def test_version_is_the_same_in_pyproject_and_the_package():
    import cagegs_ns
    from cagegs_ns._version import __version__

    assert tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"] == __version__
    assert cagegs_ns.__version__ == __version__


PUBLIC_API = ("Job", "Source", "Target", "run", "Outcome", "DeformSettings", "CageLearnConfig")
"""Names users import from the package top."""

_IMPORT_CHECK = """
import importlib, sys
banned = {banned!r}
for name in {modules!r}:
    importlib.import_module(name)
    bad = sorted(m for m in sys.modules if any(m == b or m.startswith(b + ".") for b in banned))
    assert not bad, f"importing {{name}} loads {{bad}}"
import cagegs_ns
missing = [n for n in {names!r} if not hasattr(cagegs_ns, n)]
assert not missing, f"cagegs_ns lacks {{missing}}"
"""


@pytest.mark.parametrize(
    "modules, banned, names",
    [
        pytest.param(
            (
                "cagegs_ns",
                "cagegs_ns.cage.lambda_state",
                "cagegs_ns.cage.edit",
                "cagegs_ns.image",
                "cagegs_ns.image.report",
                "cagegs_ns.proxy",
            ),
            ("nerfstudio", "gsplat", "matplotlib", "cagegs_ns.ns"),
            (),
            id="top-viewer-state-image",
        ),
        pytest.param(
            (
                "cagegs_ns",
                "cagegs_ns.io.ply",
                "cagegs_ns.io.checkpoint",
                "cagegs_ns.io.mesh",
                "cagegs_ns.io.atomic",
                "cagegs_ns.example",
                "cagegs_ns.job",
                "cagegs_ns.presets",
                "cagegs_ns.ns.run_writer",
                "cagegs_ns.ns.config_io",
            ),
            ("nerfstudio",),
            PUBLIC_API,
            id="core-and-run-writer",
        ),
    ],
)
def test_import_loads_no_nerfstudio(modules, banned, names):
    """Importing these modules, one after the other in a fresh process, loads none of ``banned``
    (nor their submodules); the package top still offers the public names."""
    code = _IMPORT_CHECK.format(modules=modules, banned=banned, names=names)
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=repo_env(), timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
