"""The CPU parts of benchmarks/gpu/scene_capture.py (the real-capture GPU script): finding the
object's box from cameras and Gaussians, and the squashed manual cage."""

from __future__ import annotations

import importlib.util
import json
import math
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO
from scene_fixture import make_scene

from cagegs_ns.select import OrientedBox

SCRIPT = REPO / "benchmarks" / "gpu" / "scene_capture.py"


def _script():
    spec = importlib.util.spec_from_file_location("scene_capture", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _z_up(p: np.ndarray) -> np.ndarray:
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], 1)  # y-up → z-up (x, y, z) → (x, -z, y)


def _orbit(centre: np.ndarray, radius: float, height: float, count: int = 24) -> np.ndarray:
    out = []
    for k in range(count):
        a = 2 * math.pi * k / count
        eye = centre + np.array([radius * math.cos(a), radius * math.sin(a), height])
        fwd = (centre - eye) / np.linalg.norm(centre - eye)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -fwd, eye
        out.append(m)
    return np.stack(out)


def test_find_box_on_a_synthetic_capture(tmp_path):
    mod = _script()
    splats, labels, _ = make_scene()
    means = _z_up(splats.means.double().numpy())
    c2w = _orbit(np.array([0.0, 0.0, 0.25]), 2.5, 1.5)
    assert np.allclose(mod.look_at_point(c2w), [0.0, 0.0, 0.25], atol=1e-9)
    res = mod.find_box(means, splats.opacities[:, 0].double().numpy(), c2w, pick="largest")
    assert res["picked"]["count"] > 5000
    assert abs(res["support_plane"]["normal"][2]) > 0.999 and abs(res["support_plane"]["offset"]) < 0.005
    box = OrientedBox.from_flags(res["center"], res["rotation"], res["scale"])
    inside = box.within(torch.from_numpy(means).float())
    obj = labels == 1
    assert float(inside[obj].double().mean()) == 1.0  # the whole object
    assert not inside[labels >= 2].any()  # neither the wall nor the crate
    assert inside[labels == 0].any()  # and the floor under it
    assert res["object_height"] == np.float64(res["object_height"]) and 0.45 < res["object_height"] < 0.55


def test_squash_cage_keeps_the_base_plane(tmp_path):
    from cagegs_ns.io.mesh import obj_text, read_cage

    mod = _script()
    verts = torch.tensor([[0, 0, 0.5], [1, 0, 0.5], [0, 1, 0.5], [0, 0, 2.0]], dtype=torch.float64)
    faces = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    (tmp_path / "c.obj").write_text(obj_text(verts, faces))
    box = {"center": [0.0, 0.0, 1.0], "support_plane": {"normal": [0.0, 0.0, 1.0], "offset": 0.5}}
    (tmp_path / "box.json").write_text(json.dumps(box))
    args = Namespace(
        cage=tmp_path / "c.obj", box=tmp_path / "box.json", out=tmp_path / "s.obj", up=0.5, wide=2.0
    )
    mod.cmd_squash_cage(args)
    out = read_cage(tmp_path / "s.obj").verts
    assert torch.allclose(out[:3, 2], torch.full((3,), 0.5, dtype=torch.float64))  # on the plane: stay on it
    assert torch.allclose(out[3], torch.tensor([0.0, 0.0, 1.25], dtype=torch.float64))
    assert torch.allclose(out[1], torch.tensor([2.0, 0.0, 0.5], dtype=torch.float64))


def test_zoom_window_is_a_clipped_square():
    mod = _script()
    x0, y0, x1, y1 = mod.zoom_window(np.array([[10.0, 20.0], [40.0, 30.0]]), 100, 80)
    assert x1 - x0 == y1 - y0 == 48 and x0 >= 0 and y0 >= 0 and x1 <= 100 and y1 <= 80
    x0, y0, x1, y1 = mod.zoom_window(np.array([[90.0, 70.0], [99.0, 79.0]]), 100, 80)
    assert x1 <= 100 and y1 <= 80


def test_projection_matches_nerfstudio_rays_and_cameras_see_the_object():
    """The render step's pixel projection agrees with nerfstudio's own rays; the cameras picked look
    at the object."""
    cameras_mod = pytest.importorskip("nerfstudio.cameras.cameras")
    mod = _script()
    c2w = _orbit(np.array([0.0, 0.0, 0.25]), 2.5, 1.5, count=12)
    cams = cameras_mod.Cameras(
        camera_to_worlds=torch.from_numpy(c2w[:, :3, :4]).float(),
        fx=300.0,
        fy=310.0,
        cx=160.0,
        cy=120.0,
        width=320,
        height=240,
    )
    for i in (0, 5):
        cam = cams[i : i + 1]
        rays = cam.generate_rays(camera_indices=0, coords=torch.tensor([[37.5, 201.5]]))  # (y, x)
        point = (rays.origins + 1.7 * rays.directions).double().numpy().reshape(1, 3)
        xy = mod._project(cam, point)[0]
        assert np.allclose(xy, [201.5, 37.5], atol=1e-3), xy
    picked = mod.pick_cameras(cams, np.array([0.0, 0.0, 0.25]))
    assert len(picked) == 3 and len(set(picked)) == 3


def test_find_box_on_a_thick_soft_support():
    """A capture's support can be a thick fuzzy layer (a mattress): the box is still found."""
    mod = _script()
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-1.5, 1.5, (200_000, 2)), rng.normal(0, 0.02, 200_000)]
    d = rng.normal(size=(4000, 3))
    apple = np.array([0.05, 0.0, 0.08]) + 0.08 * d / np.linalg.norm(d, axis=1)[:, None]
    banana = np.c_[
        rng.uniform(-0.35, -0.05, 4000),
        0.25 + rng.normal(0, 0.03, 4000),
        0.03 + np.abs(rng.normal(0, 0.02, 4000)),
    ]
    floaters = rng.uniform(-1.5, 1.5, (3000, 3)) + [0, 0, 0.8]
    means = np.concatenate([floor, apple, banana, floaters])
    res = mod.find_box(
        means, np.full(len(means), 3.0), _orbit(np.array([0.0, 0.1, 0.06]), 0.75, 0.7), pick="round"
    )
    assert abs(res["support_plane"]["normal"][2]) > 0.99 and abs(res["support_plane"]["offset"]) < 0.02
    box = OrientedBox.from_flags(res["center"], res["rotation"], res["scale"])
    inside = box.within(torch.from_numpy(apple).float())
    assert float(inside.double().mean()) > 0.95  # the apple
    assert not box.within(torch.from_numpy(banana).float()).any()  # not the banana


def test_find_box_on_a_support_that_ends_near_the_object():
    """A mattress whose edge runs through the searched neighbourhood (it does not reach across it, as
    the RANSAC fit asks): the densest-layer search still finds it, and the apple's box."""
    mod = _script()
    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(-1.5, 0.1, (150_000, 1)), rng.uniform(-1.5, 1.5, (150_000, 1)),
                  rng.normal(0, 0.01, 150_000)]  # fmt: skip
    d = rng.normal(size=(4000, 3))
    apple = np.array([-0.12, 0.0, 0.08]) + 0.08 * d / np.linalg.norm(d, axis=1)[:, None]
    room_floor = np.c_[rng.uniform(0.3, 1.5, (20_000, 2)), np.full(20_000, -0.5)]
    means = np.concatenate([floor, apple, room_floor])
    c2w = _orbit(np.array([-0.1, 0.0, 0.06]), 0.75, 0.7)
    centre, half = mod.neighbourhood(c2w)
    near = (np.abs(means - centre) < half).all(1)
    region = mod.AxisBox(tuple(centre - half), tuple(centre + half))
    for t in mod.SUPPORT_THRESHOLDS:  # the case the fallback is for: RANSAC finds no support here
        assert mod.fit_support_plane(torch.from_numpy(means[near]), region, up="z", threshold=t,
                                     low_fraction=0.7) is None  # fmt: skip
    res = mod.find_box(means, np.full(len(means), 3.0), c2w, pick="round")
    assert res["support_threshold"] == "densest layer"
    assert res["support_plane"]["normal"][2] > 0.999 and abs(res["support_plane"]["offset"]) < 0.01
    box = OrientedBox.from_flags(res["center"], res["rotation"], res["scale"])
    assert float(box.within(torch.from_numpy(apple).float()).double().mean()) > 0.95
    assert mod.densest_layer(np.random.default_rng(2).uniform(-1, 1, (5000, 3)), np.zeros(3), 1.0) is None


def test_check_of_a_given_box_with_a_y_up_support(tmp_path, monkeypatch):
    """``check`` with a box given by its flags (no find-box fields) whose support normal is the box's
    y axis: heights are measured along that normal, the outside-box test is bitwise."""
    mod = _script()
    splats, labels, box = make_scene()
    obb = OrientedBox.from_flags(box["center"], box["rotation"], box["scale"])
    inside = obb.within(splats.means)
    lifted = (labels == 1) & inside  # the object: squashed to 0.8 of its height
    means = splats.means.clone()
    means[lifted, 1] *= 0.8
    squashed = splats.replace(means=means)
    moved_outside = splats.means.clone()
    moved_outside[torch.nonzero(~inside)[0, 0], 0] += 1e-6
    runs = {"src": splats, "squash": squashed, "bad": splats.replace(means=moved_outside)}
    monkeypatch.setattr(mod, "_ckpt_splats", lambda cfg: runs[Path(cfg).name])
    plane = {"normal": [0.0, 1.0, 0.0], "offset": 0.0, "tolerance": 0.01, "inliers": 1, "box_axis": "+y"}
    (tmp_path / "box.json").write_text(json.dumps({**box, "given": True, "support_plane": plane}))
    mod.cmd_check(Namespace(source="src", box=tmp_path / "box.json", out=tmp_path / "checks.json",
                            run=["squash=squash", "bad=bad"]))  # fmt: skip
    out = json.loads((tmp_path / "checks.json").read_text())
    assert out["box"] == obb.describe()
    good, bad = out["runs"]["squash"], out["runs"]["bad"]
    assert good["outside_box_bitwise_equal"] and not bad["outside_box_bitwise_equal"]
    assert abs(float(obb.rotation_matrix[1, 1])) > 0.999  # the fixture's box turns about y only
    height_along_y = float(obb.size[1])
    # the support layer (height <= 0.01): the floor, and the object's lowest points, squashed by 0.8
    assert 0 < good["support_max_displacement_over_box_height"] <= 0.2 * 0.01 / height_along_y + 1e-9
    assert good["object_height_after"] == pytest.approx(0.8 * good["object_height_before"], rel=1e-6)
    lowest = good["object_lowest_before"]
    assert good["object_lowest_moved_over_box_height"] == pytest.approx(
        0.2 * lowest / height_along_y, rel=1e-5
    )


def test_find_box_skips_a_dense_floater_over_the_support():
    """A dense round floater hovering over the mattress (splatfacto from random points makes such
    blobs) is no object: the round pick is still the apple, which stands on the support."""
    mod = _script()
    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(-1.5, 1.5, (200_000, 2)), rng.normal(0, 0.01, 200_000)]
    d = rng.normal(size=(4000, 3))
    apple = np.array([0.05, 0.0, 0.08]) + 0.08 * d / np.linalg.norm(d, axis=1)[:, None]
    apple[:, :2] *= [1.0, 0.85]  # a slightly oval footprint: the floater below is rounder
    d = rng.normal(size=(3000, 3))
    floater = np.array([-0.15, 0.2, 0.3]) + 0.04 * d / np.linalg.norm(d, axis=1)[:, None]
    means = np.concatenate([floor, apple, floater])
    c2w = _orbit(np.array([0.0, 0.1, 0.06]), 0.75, 0.7)
    res = mod.find_box(means, np.full(len(means), 3.0), c2w, pick="round")
    box = OrientedBox.from_flags(res["center"], res["rotation"], res["scale"])
    assert float(box.within(torch.from_numpy(apple).float()).double().mean()) > 0.95
    assert not box.within(torch.from_numpy(floater).float()).any()
    assert res["clusters"]  # the floater was not counted as an object (at any cut)
    assert all(np.linalg.norm(np.subtract(c["centre"], [-0.15, 0.2, 0.3])) > 0.15 for c in res["clusters"])
    assert not mod._stands(np.array([0.26, 0.3, 0.34]), floor_cut=0.02)
    assert mod._stands(np.array([0.021, 0.1, 0.16]), floor_cut=0.02)


def test_find_box_when_the_cameras_aim_under_the_support_and_the_objects_touch():
    """As on the real phone capture: the cameras' axes meet under the mattress's surface (a cube
    round that point holds only the mattress's top and clips the fruit), and the banana curls round
    the apple, touching it up to its own height. The cube is raised onto the support, and the apple
    comes apart from the banana above the banana's top: its box is the apple's."""
    mod = _script()
    rng = np.random.default_rng(4)
    floor = np.c_[rng.uniform(-1.5, 1.5, (200_000, 2)), rng.normal(0, 0.01, 200_000)]
    under = np.c_[rng.uniform(-1.5, 1.5, (30_000, 2)), rng.uniform(-0.6, -0.05, 30_000)]  # floaters
    d = rng.normal(size=(6000, 3))
    apple = np.array([0.0, 0.0, 0.1]) + 0.1 * d / np.linalg.norm(d, axis=1)[:, None]
    apple = apple[apple[:, 2] > 0.0]
    a = rng.uniform(0.0, 1.2 * math.pi, 6000)
    tube = rng.normal(size=(6000, 3))
    tube = 0.045 * tube / np.linalg.norm(tube, axis=1)[:, None]
    banana = np.c_[0.15 * np.cos(a), 0.15 * np.sin(a), np.full(6000, 0.045)] + tube
    banana = banana[banana[:, 2] > 0.0]
    means = np.concatenate([floor, under, apple, banana])
    c2w = _orbit(np.array([0.0, 0.0, -0.1]), 0.75, 0.6)
    assert mod.look_at_point(c2w)[2] == pytest.approx(-0.1)
    centre = mod.over_support(means, mod.look_at_point(c2w), mod.neighbourhood(c2w)[1], c2w)
    assert centre[2] > 0.0  # the cube now stands on the support
    res = mod.find_box(means, np.full(len(means), 3.0), c2w, pick="round")
    assert abs(res["support_plane"]["offset"]) < 0.02 and res["support_plane"]["normal"][2] > 0.99
    box = OrientedBox.from_flags(res["center"], res["rotation"], res["scale"])
    assert float(box.within(torch.from_numpy(apple).float()).double().mean()) > 0.95
    assert max(res["scale"][:2]) < 0.3  # 1.4 x the apple's 0.2 (with the banana: over 0.5)
    assert 0.18 < res["object_height"] < 0.22
    assert res["picked"]["cut"] > 0.09  # above the banana's top (0.09): the apple alone
    tallest = mod.find_box(means, np.full(len(means), 3.0), c2w, pick="tallest")
    assert tallest["picked"]["cut"] == max(c["cut"] for c in tallest["clusters"])
    box = OrientedBox.from_flags(tallest["center"], tallest["rotation"], tallest["scale"])
    assert float(box.within(torch.from_numpy(apple).float()).double().mean()) > 0.95
    assert max(tallest["scale"][:2]) < 0.3
