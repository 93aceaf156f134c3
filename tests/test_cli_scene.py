"""``ns-cage-deform`` on a scene with an oriented box (--obb-*): outside the box bitwise equal, the
floor in the box in place, the object's base on the floor, the shape closer to the target; bad
boxes refused in one line with nothing written."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scene_fixture import make_scene

from cagegs_ns.cli._common import run_cli
from cagegs_ns.cli.deform import parse_command
from cagegs_ns.io.ply import read_gaussian_ply, write_gaussian_ply
from cagegs_ns.ops.chamfer import chamfer_distance, normalise_points
from cagegs_ns.select import OrientedBox


def _run(args: list[str]) -> int:
    return run_cli(lambda: parse_command(args).main(), verbose=False)


def _box_flags(box: dict) -> list[str]:
    out = []
    for flag, key in (("--obb-center", "center"), ("--obb-rotation", "rotation"), ("--obb-scale", "scale")):
        out += [flag, *[repr(float(v)) for v in box[key]]]
    return out


FAST = ["--device", "cpu", "--learn.num-steps", "60", "--learn.refine-steps", "40",
        "--learn.batch-size", "512", "--learn.encoder-points", "1024", "--num-samples", "4000"]  # fmt: skip


@pytest.fixture(scope="module")
def scene_ply(tmp_path_factory):
    splats, labels, box = make_scene()
    folder = tmp_path_factory.mktemp("scene")
    ply = folder / "scene.ply"
    write_gaussian_ply(ply, splats)
    # the target: a tall cylinder (y up), more than twice as tall as wide
    rng = np.random.default_rng(1)
    theta, y = rng.uniform(0, 2 * np.pi, 6000), rng.uniform(-0.5, 0.5, 6000)
    target = folder / "cylinder.npy"
    np.save(target, np.stack([0.2 * np.cos(theta), y, 0.2 * np.sin(theta)], 1))
    return ply, target, read_gaussian_ply(ply), labels, box


def test_obb_deforms_the_object_in_its_scene(scene_ply, tmp_path, capsys):
    ply, target, source, labels, box_args = scene_ply
    out = tmp_path / "out.ply"
    rc = _run(
        [
            "--load-ply",
            str(ply),
            "--target",
            str(target),
            "--output-ply",
            str(out),
            *_box_flags(box_args),
            *FAST,
        ]
    )
    printed = " ".join(capsys.readouterr().err.split())
    assert rc == 0, printed
    result = read_gaussian_ply(out)
    box = OrientedBox.from_flags(box_args["center"], box_args["rotation"], box_args["scale"])
    inside = box.within(source.means)
    outside = ~inside
    assert outside.sum() > 15000
    for name, value in source.as_dict().items():
        assert torch.equal(getattr(result, name)[outside], value[outside]), name
    height = float(box.size[1])
    floor = inside & (labels == 0)
    floor_moved = float((result.means - source.means)[floor].norm(dim=1).max())
    assert floor_moved <= 0.01 * height
    obj = labels == 1
    base_moved = abs(float(result.means[obj][:, 1].min() - source.means[obj][:, 1].min()))
    assert base_moved <= 0.02 * height
    # the object's part above the support layer, against the cylinder (both normalised)
    above = obj & (source.means[:, 1] > 0.02)
    tgt = torch.from_numpy(np.load(target))
    before = float(
        chamfer_distance(normalise_points(source.means[above].double())[0], normalise_points(tgt)[0])
    )
    after = float(
        chamfer_distance(normalise_points(result.means[above].double())[0], normalise_points(tgt)[0])
    )
    assert after < 0.5 * before, (before, after)
    assert "selection" in printed and "support plane" in printed, printed
    print(f"floor moved {floor_moved / height:.2e} h, base moved {base_moved / height:.2e} h, "
          f"Chamfer {before:.4f} -> {after:.4f}")  # fmt: skip


@pytest.mark.parametrize(
    "box, message",
    [
        ({"center": (10, 10, 10), "rotation": (0, 0, 0), "scale": (1, 1, 1)}, "holds none of the"),
        (
            {"center": (0, 0.25, 0), "rotation": (0, 0, 0), "scale": (0.9, -0.7, 0.9)},
            "--obb-scale needs three positive",
        ),
    ],
)
def test_bad_boxes_are_refused_and_write_nothing(scene_ply, tmp_path, capsys, box, message):
    ply, target, _, _, _ = scene_ply
    out = tmp_path / "out.ply"
    rc = _run(
        ["--load-ply", str(ply), "--target", str(target), "--output-ply", str(out), *_box_flags(box), *FAST]
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert message in " ".join(err.split())
    assert len([line for line in err.splitlines() if line.startswith("error:")]) == 1
    assert not out.exists() and not list(tmp_path.iterdir())


def test_scattered_box_is_refused(tmp_path, capsys):
    splats, _, _ = make_scene()
    rng = np.random.default_rng(5)
    floaters = torch.from_numpy(rng.uniform(-0.5, 0.5, (80, 3)).astype(np.float32)) + torch.tensor(
        [0, 3.0, 0]
    )
    pick = torch.arange(80)
    from cagegs_ns.types import Splats

    both = Splats(
        torch.cat([splats.means, floaters]),
        *[
            torch.cat([t, t[pick]])
            for t in (splats.quats, splats.scales, splats.opacities, splats.features_dc, splats.features_rest)
        ],  # fmt: skip
    )
    ply = tmp_path / "in.ply"
    write_gaussian_ply(ply, both)
    target = tmp_path / "t.npy"
    np.save(target, np.random.default_rng(0).normal(size=(500, 3)))
    out = tmp_path / "out.ply"
    box = {"center": (0, 3, 0), "rotation": (0, 0, 0), "scale": (1.2, 1.2, 1.2)}
    rc = _run(
        ["--load-ply", str(ply), "--target", str(target), "--output-ply", str(out), *_box_flags(box), *FAST]
    )
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 2 and "scattered Gaussians" in err and not out.exists()


def test_box_cutting_the_object_warns(scene_ply, tmp_path, capsys):
    ply, target, _, _, _ = scene_ply
    out = tmp_path / "out.ply"
    box = {"center": (0.15, 0.25, 0.0), "rotation": (0, 0, 0), "scale": (0.5, 0.7, 0.9)}
    rc = _run(["--load-ply", str(ply), "--target", str(target), "--output-ply", str(out), *_box_flags(box),
               *FAST[:1 + 1], "--learn.num-steps", "5", "--learn.refine-steps", "0"])  # fmt: skip
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 0 and "the box cuts through the object" in err and "-x" in err


def test_rotated_obb_matches_ns_export_mask(scene_ply):
    """The selection is nerfstudio's: the same Gaussians as ns-export's --obb crop of the means."""
    scene_box = pytest.importorskip("nerfstudio.data.scene_box")
    _, _, source, _, b = scene_ply
    ours = OrientedBox.from_flags(b["center"], b["rotation"], b["scale"]).within(source.means)
    ref = scene_box.OrientedBox.from_params(b["center"], b["rotation"], b["scale"]).within(source.means)
    assert torch.equal(ours, ref) and math.isclose(b["rotation"][1], math.radians(20.0))


@pytest.fixture(scope="module")
def example_scene_run(tmp_path_factory):
    """An untrained splatfacto run (stock format, step 0) holding the built-in example scene: 8,000
    procedural Gaussians (chair, floor, wall, crate)."""
    pytest.importorskip("nerfstudio")
    from cagegs_ns.example import make_procedural_scene
    from cagegs_ns.ns.example_run import make_example_run

    scene = make_procedural_scene(n=8000, sh_degree=1, seed=0)
    root = tmp_path_factory.mktemp("example_scene")
    config = make_example_run(root, splats=scene.splats, timestamp="2000-01-01_000000")
    return config, scene


def test_run_with_obb_keeps_the_room_and_stores_the_box(example_scene_run, tmp_path, capsys):
    """A learned cage (the built-in example's target chair) and a manual squash, each through a run
    directory: outside the box bitwise equal in the checkpoint, the floor in place, the chair's
    lowest point on it, the box in the viewer buffers and the selection in the report."""
    import json

    from cagegs_ns.example import make_procedural_target_mesh
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.io.mesh import obj_text, read_cage

    config, scene = example_scene_run
    b = scene.object_box
    box = {"center": b.center, "rotation": b.rotation, "scale": b.scale}
    target = tmp_path / "target.obj"
    make_procedural_target_mesh().export(target)
    _, src, _ = load_splatfacto_checkpoint(find_latest_checkpoint(config))
    obb = OrientedBox.from_flags(b.center, b.rotation, b.scale)
    inside = obb.within(src.means)
    height = float(obb.size[1])
    floor = inside & torch.from_numpy(scene.floor_mask)
    runs = {}
    rc = _run(["--load-config", str(config), "--target", str(target), "--output-dir", str(tmp_path / "out"),
               "--timestamp", "learned", *_box_flags(box), *FAST])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    runs["learned"] = next((tmp_path / "out").rglob("learned/config.yml"))
    # the manual edit: the learned source cage squashed to 0.6 of its height about the floor
    cage = read_cage(runs["learned"].parent / "cage_source.obj")
    v = cage.verts.clone()
    v[:, 1] = scene.floor_height + 0.6 * (v[:, 1] - scene.floor_height)
    (tmp_path / "squashed.obj").write_text(obj_text(v, cage.faces))
    rc = _run(["--load-config", str(config), "--source-cage", str(runs["learned"].parent / "cage_source.obj"),
               "--deformed-cage", str(tmp_path / "squashed.obj"), "--output-dir", str(tmp_path / "out"),
               "--timestamp", "squashed", *_box_flags(box), "--device", "cpu"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    runs["squashed"] = next((tmp_path / "out").rglob("squashed/config.yml"))
    for label, cfg in runs.items():
        ckpt, out, _ = load_splatfacto_checkpoint(find_latest_checkpoint(cfg))
        for name, value in src.as_dict().items():
            assert torch.equal(getattr(out, name)[~inside], value[~inside]), (label, name)
        assert float((out.means - src.means)[floor].norm(dim=1).max()) <= 0.01 * height
        state = ckpt["pipeline"]
        for key, want in (("center", b.center), ("rotation", b.rotation), ("scale", b.scale)):
            assert torch.allclose(state[f"_model.cage_obb_{key}"], torch.tensor(want, dtype=torch.float32))
        report = json.loads((cfg.parent / "deform_report.json").read_text())
        sel = report["selection"]
        assert sel["support_plane"]["box_axis"] == "+y" and sel["base"]["pinned"]
        assert abs(sel["object_lowest_after"] - sel["object_lowest_before"]) <= 0.02 * height
        assert sel["support_max_displacement"] == 0.0
        # the object moved: the learned chair and the squashed one are no longer the source
        moved = (out.means - src.means).norm(dim=1)
        assert float(moved[inside].max()) > 0.05 * height, label
    sq = json.loads((runs["squashed"].parent / "deform_report.json").read_text())["selection"]
    assert sq["object_top_after"] < 0.7 * sq["object_top_before"]
