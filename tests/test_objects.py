"""The default selection on real splatfacto models: the object is found, only it moves.

Two models that ``ns-train splatfacto`` produced at 3000 steps, floaters and all: the lego of the
shared data (100k of its Gaussians, in the Blender frame, z up) and a subsample of a phone capture
of an apple and a banana on a mattress (``tests/data/fruit_mattress``; its cameras are read from the
capture in the shared data).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from cagegs_ns.cage.learn import CageLearnConfig
from cagegs_ns.io.ply import read_gaussian_ply
from cagegs_ns.job import Job, Output, Runtime, SelectionSpec, Source, Target, find_source_object, run
from cagegs_ns.objects import find_object, look_at_point, run_cameras

DATA = Path(__file__).parent / "data" / "fruit_mattress"
LEGO = ("gaussians", "lego_splatfacto3k_100k.compressed.ply")
# the lego itself (the shared file's README), a little grown
LEGO_LO = torch.tensor([-0.7, -1.25, -0.45], dtype=torch.float64)
LEGO_HI = torch.tensor([0.7, 1.3, 1.0], dtype=torch.float64)


def _opaque(splats) -> torch.Tensor:
    return torch.sigmoid(splats.opacities[:, 0].double()) > 0.5


@pytest.fixture(scope="module")
def lego(shared_data):
    path = shared_data.joinpath(*LEGO)
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    return read_gaussian_ply(path)


@pytest.fixture(scope="module")
def fruit_run(tmp_path_factory, shared_data) -> Path:
    """A run folder (config.yml naming the capture, its dataparser transform) around the subsample."""
    capture = shared_data / "multiview" / "fruit_mattress"
    if not (capture / "transforms.json").is_file():
        pytest.skip(f"{capture} is not available")
    run = tmp_path_factory.mktemp("fruit_run")
    (run / "dataparser_transforms.json").write_text((DATA / "dataparser_transforms.json").read_text())
    parts = "\n".join(f"      - {p}" for p in capture.resolve().parts)
    (run / "config.yml").write_text(
        "method_name: splatfacto\npipeline:\n  datamanager:\n    data: !!python/object/apply:pathlib.PosixPath\n"
        f"{parts}\n"
    )
    return run / "config.yml"


@pytest.fixture(scope="module")
def fruit():
    return read_gaussian_ply(DATA / "fruit_3k_80k.compressed.ply")


def test_lego_ply_core_is_the_lego_whole_without_its_floaters(lego):
    found = find_object(lego.means, lego.opacities, None, up="z")
    inside = found.box.within(lego.means)
    m = lego.means.double()
    opaque = _opaque(lego)
    in_lego = opaque & ((m >= LEGO_LO) & (m <= LEGO_HI)).all(1)
    assert found.method == "density"
    assert float(inside[in_lego].double().mean()) > 0.99  # the lego comes out whole
    centre = (LEGO_LO + LEGO_HI) / 2
    far = opaque & ((m - centre).norm(dim=1) > 3.0)
    assert int(far.sum()) > 30_000 and not bool(inside[far].any())  # the floater cloud stays out
    assert float(inside[opaque].double().mean()) < 0.2
    assert found.report["core"] >= 5_000 and found.report["box_flags"].startswith("--obb-center")


def test_lego_ply_default_job_moves_only_the_object(lego, shared_data, tmp_path):
    """The default command on the lego: the cage is learned on the lego, and every Gaussian outside
    the object's box (the floaters) is bitwise the source's."""
    table = shared_data / "meshes" / "table" / "gonzalez2018" / "Table4.obj"
    src = tmp_path / "lego.ply"
    src.write_bytes(shared_data.joinpath(*LEGO).read_bytes())
    job = Job(
        source=Source(ply=src, up="z"),
        target=Target(path=table, up="y"),
        selection=SelectionSpec(num_samples=2000),
        learn=replace(CageLearnConfig(), num_steps=20, refine_steps=0),
        output=Output(output_ply=tmp_path / "out.ply"),
        runtime=Runtime(device="cpu", progress=False, threads=1),
    )
    outcome = run(job)
    rep = outcome.report
    assert rep["object"]["method"] == "density"
    box = rep["object"]["box"]
    from cagegs_ns.select import OrientedBox

    inside = OrientedBox.from_flags(box["center"], box["rotation_rpy"], box["scale"]).within(lego.means)
    out = outcome.splats
    for name, t in lego.as_dict().items():
        assert torch.equal(getattr(out, name)[~inside], t[~inside]), name
    assert int((~inside).sum()) == rep["selection"]["untouched_outside_box"] > 80_000
    moved = (out.means - lego.means).norm(dim=1) > 0
    assert int(moved.sum()) > 2_000 and not bool(moved[~inside].any())
    assert {"moved", "stretched_share", "folded_share", "broken", "borderline"} <= set(rep["guard"])
    png = tmp_path / "out.selection.png"
    assert png.read_bytes()[:4] == b"\x89PNG"
    written = json.loads((tmp_path / "out.deform_report.json").read_text())
    assert written["object"]["core"] == rep["object"]["core"]


def test_lego_select_all_deforms_every_gaussian(lego, shared_data, tmp_path):
    table = shared_data / "meshes" / "table" / "gonzalez2018" / "Table4.obj"
    job = Job(
        source=Source(ply=shared_data.joinpath(*LEGO), up="z"),
        target=Target(path=table, up="y"),
        selection=SelectionSpec(num_samples=2000, select="all"),
        learn=replace(CageLearnConfig(), num_steps=5, refine_steps=0),
        output=Output(output_ply=tmp_path / "out.ply", report_png=False, force=True),
        runtime=Runtime(device="cpu", progress=False, threads=1),
    )
    outcome = run(job)
    assert "object" not in outcome.report
    far = (lego.means.double() - (LEGO_LO + LEGO_HI) / 2).norm(dim=1) > 3.0
    assert bool(((outcome.splats.means - lego.means).norm(dim=1)[far] > 0).any())


def test_fruit_cameras_are_read_without_nerfstudio(fruit_run):
    cams, why = run_cameras(fruit_run)
    assert why is None and len(cams) == 81
    look = look_at_point(torch.stack([c.camera_to_world for c in cams]))
    # the capture circles the fruit: every camera looks at a point near the look-at point
    for cam in cams[::10]:
        uv, z = cam.project(look[None])
        assert float(z[0]) > 0 and 0 <= float(uv[0, 0]) < cam.width and 0 <= float(uv[0, 1]) < cam.height


def test_fruit_selection_is_the_fruit_on_its_support(fruit, fruit_run):
    """With the run's cameras the default selection is the apple and the banana: a small box at the
    cameras' look-at point, the mattress under them as its support; the room stays out."""
    selected = find_source_object(
        fruit, SelectionSpec(num_samples=3000), source_config=fruit_run, source_up="z"
    )
    assert selected is not None
    rep = selected.report["object"]
    assert rep["method"] == "cameras" and rep["cameras"] == 81
    scene = selected.scene
    size = torch.tensor(rep["box"]["scale"])
    assert float(size.max()) < 1.2  # the room spans about 9 in this frame
    centre = torch.tensor(rep["box"]["center"], dtype=torch.float64)
    assert float((centre - torch.tensor(rep["look_at"], dtype=torch.float64)).norm()) < 0.5
    assert rep["up_from_cameras"] == "z"  # the cameras look down on the fruit: the support is below
    # the mattress is a thick, soft layer right under the fruit: it is found and stays put
    assert scene.plane is not None and float(scene.plane.normal[2]) > 0.8
    support, moving = scene.support, scene.moving
    assert int(support.sum()) > 1_000
    heights = scene.plane.height(fruit.means.double())
    assert float(heights[moving].median()) > 2 * scene.plane.tolerance  # the fruit stands above it
    inside = scene.box.within(fruit.means)
    assert float(inside.double().mean()) < 0.15
    assert int(scene.moving.sum()) > 1_000
    assert selected.cameras is not None and len(selected.cameras) == 81


def test_a_clean_object_is_deformed_whole():
    """Without scattered Gaussians around it there is nothing to keep apart: every Gaussian follows
    the cage, as with --select all."""
    from cagegs_ns.example import make_procedural_splats

    splats = make_procedural_splats(n=4000, sh_degree=0, seed=0)
    found = find_object(splats.means, splats.opacities, None)
    assert not found.separates and found.report["outside_spacing_ratio"] < 1.5
    assert find_source_object(splats, SelectionSpec(num_samples=1000)) is None
