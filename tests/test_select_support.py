"""Supports in any orientation and the fade at the box's faces (cagegs_ns.select): a wall behind a
mounted head is found as the support however the box is turned against it, stays where it is and
keeps the head's contact; a box face that cuts the object fades the deformation without stretching
a Gaussian more than 3x; the same on real splatfacto models."""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scene_fixture import _plane, _quat_from_normal, make_scene

from cagegs_ns.ops.deform import DeformSettings
from cagegs_ns.select import OrientedBox, SelectionSettings, deform_scene, place_cages, select_object
from cagegs_ns.types import Cage, Splats

MAX_STRETCH = 3.0


def head_on_wall(seed: int = 0):
    """z up. A wall (the plane y = 0, its face towards +y) with a head-like blob mounted on it (an
    ellipsoid touching the wall), and a floor far below. Returns (splats, labels: 0 wall, 1 head,
    2 floor)."""
    rng = np.random.default_rng(seed)
    ex, ey, ez = np.eye(3)
    wall, wall_n = _plane(rng, 12000, np.zeros(3), ex, ez, ey, 3.0, 3.0)
    wall[:, 1] += rng.normal(0, 0.001, len(wall))
    floor, floor_n = _plane(rng, 6000, np.array([0.0, 1.0, -1.5]), ex, ey, ez, 3.0, 2.0)
    dirs = rng.normal(size=(6000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = np.array([0.2, 0.25, 0.28])
    head = dirs * radii + np.array([0.0, 0.25, 0.0])
    head_n = dirs / radii
    head_n /= np.linalg.norm(head_n, axis=1, keepdims=True)
    pts = np.concatenate([wall, head, floor])
    normals = np.concatenate([wall_n, head_n, floor_n])
    labels = np.r_[np.zeros(len(wall)), np.ones(len(head)), np.full(len(floor), 2)].astype(np.int64)
    n = len(pts)
    scales = np.log(np.concatenate([np.full((n, 2), 0.012), np.full((n, 1), 0.002)], 1))
    splats = Splats(
        means=torch.tensor(pts, dtype=torch.float32),
        quats=torch.tensor(_quat_from_normal(normals), dtype=torch.float32),
        scales=torch.tensor(scales, dtype=torch.float32),
        opacities=torch.full((n, 1), 2.0),
        features_dc=torch.zeros(n, 3),
        features_rest=torch.zeros(n, 3, 3),
    )
    return splats, torch.from_numpy(labels)


@pytest.fixture(scope="module")
def wall_scene():
    return head_on_wall()


TURNS = {
    "box yawed 20 deg": (0.0, 0.0, math.radians(20)),
    "box turned 40 deg about two axes": (math.radians(40), 0.0, math.radians(40)),
}


@pytest.mark.parametrize("rotation", list(TURNS.values()), ids=list(TURNS))
def test_the_wall_behind_a_mounted_head_is_its_support(wall_scene, rotation):
    splats, labels = wall_scene
    box = OrientedBox.from_flags((0.0, 0.25, 0.0), rotation, (0.8, 0.7, 0.9))
    sel = select_object(splats.means, splats.opacities, box)
    assert sel.plane is not None, sel.warnings
    assert float(sel.plane.normal[1]) > 0.999 and abs(sel.plane.offset) < 0.005  # the wall, towards the head
    wall_in = sel.in_box & (labels == 0)
    assert int(wall_in.sum()) > 300 and not bool((sel.moving & (labels == 0)).any())
    assert float(sel.moving[labels == 1].double().mean()) > 0.95
    assert not any("no support plane" in w for w in sel.warnings)
    assert float(sel.up @ sel.plane.normal) > 0.999999


def _cube_cage(lo, hi) -> Cage:
    from cagegs_ns.io.mesh import cage_signed_volume

    v = torch.tensor(list(itertools.product(*zip(lo, hi, strict=True))), dtype=torch.float64)
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # fmt: skip
    faces = torch.tensor(f, dtype=torch.int64)
    if cage_signed_volume(Cage(v, faces)) < 0:
        faces = faces[:, [0, 2, 1]]
    return Cage(v, faces)


def test_the_wall_stays_and_the_head_keeps_its_contact(wall_scene):
    """The head stretched out of the wall by 1.5 and shifted: the wall does not move, and the head's
    point nearest the wall stays on it."""
    splats, labels = wall_scene
    box = OrientedBox.from_flags((0.0, 0.25, 0.0), TURNS["box yawed 20 deg"], (0.8, 0.7, 0.9))
    settings = SelectionSettings()
    sel = select_object(splats.means, splats.opacities, box, settings)
    assert sel.plane is not None
    cage_s = _cube_cage((-0.5, -0.2, -0.5), (0.5, 0.7, 0.5))
    cage_d = Cage(cage_s.verts * torch.tensor([1.0, 1.5, 1.0], dtype=torch.float64) + 0.1, cage_s.faces)
    samples = splats.means[sel.moving].double()
    cage_d, base = place_cages(sel, samples, cage_s, cage_d, settings)
    assert base["pinned"]
    out = deform_scene(splats, sel, cage_s, cage_d, DeformSettings(), settings).splats
    wall_in = sel.in_box & (labels == 0)
    assert float((out.means - splats.means)[wall_in].norm(dim=1).max()) < 1e-6
    head = sel.moving & (labels == 1)
    contact_before = float(splats.means[head][:, 1].min())
    contact_after = float(out.means[head][:, 1].min())
    assert abs(contact_after - contact_before) < 0.01
    assert float(out.means[head][:, 1].max()) > 1.3 * float(splats.means[head][:, 1].max())  # it did stretch
    outside = ~sel.in_box
    for name, value in splats.as_dict().items():
        assert torch.equal(getattr(out, name)[outside], value[outside]), name


def _largest_axis_growth(before: Splats, after: Splats, rows: torch.Tensor) -> torch.Tensor:
    return after.scales[rows].double().exp().amax(1) / before.scales[rows].double().exp().amax(1)


def _faded(splats: Splats, sel, cage_s: Cage, cage_d: Cage, settings: SelectionSettings):
    out = deform_scene(splats, sel, cage_s, cage_d, DeformSettings(), settings)
    return out, torch.nonzero(sel.moving).squeeze(1)


def test_a_box_face_cutting_the_object_stretches_no_gaussian_more_than_3x():
    """The box's -x face cuts the object; the cage lifts the object's top by 60 % (a shear along the
    face): inside the -x face's fade band the Gaussians must not become streaks."""
    splats, _, _ = make_scene()
    box = OrientedBox.from_flags((0.15, 0.25, 0.0), (0, 0, 0), (0.5, 0.7, 0.9))  # -x face at x = -0.1
    settings = SelectionSettings()
    sel = select_object(splats.means, splats.opacities, box, settings)
    assert sel.report["box_faces_cut"] == ["-x"]
    cage_s = _cube_cage((-0.15, -0.05, -0.3), (0.45, 0.6, 0.3))
    cage_d = Cage(cage_s.verts * torch.tensor([1.0, 1.6, 1.0], dtype=torch.float64), cage_s.faces)
    out, rows = _faded(splats, sel, cage_s, cage_d, settings)
    growth = _largest_axis_growth(splats, out.splats, rows)
    assert float(growth.max()) <= MAX_STRETCH
    assert out.stats["fade_max_stretch"] <= MAX_STRETCH + 1e-9
    outside = ~sel.in_box
    for name, value in splats.as_dict().items():
        assert torch.equal(getattr(out.splats, name)[outside], value[outside]), name
    # the object still follows the cage away from the cut face
    far = sel.moving & (splats.means[:, 0] > 0.15)
    assert float(out.splats.means[far][:, 1].max()) > 1.4 * float(splats.means[far][:, 1].max())


# --------------------------------------------------------------------------------------------------
# real splatfacto models
# --------------------------------------------------------------------------------------------------


def test_a_box_cutting_the_real_lego_stretches_no_gaussian_more_than_3x(shared_data):
    """The lego of a 3000-step splatfacto run (100k Gaussians, floaters and all), a box whose +x
    face cuts it, a cage that doubles its height: no faded Gaussian grows more than 3x."""
    from cagegs_ns.io.ply import read_gaussian_ply

    path = shared_data / "gaussians" / "lego_splatfacto3k_100k.compressed.ply"
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    splats = read_gaussian_ply(path)
    box = OrientedBox.from_flags((-0.25, 0.0, 0.35), (0, 0, 0), (1.0, 2.7, 1.7))  # +x face at x = 0.25
    settings = SelectionSettings(support="none")
    sel = select_object(splats.means, splats.opacities, box, settings)
    assert "+x" in sel.report["box_faces_cut"]
    cage_s = _cube_cage((-0.8, -1.4, -0.55), (0.3, 1.4, 1.25))
    cage_d = Cage(cage_s.verts * torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64), cage_s.faces)
    out, rows = _faded(splats, sel, cage_s, cage_d, settings)
    growth = _largest_axis_growth(splats, out.splats, rows)
    assert float(growth.max()) <= MAX_STRETCH
    outside = ~sel.in_box
    assert torch.equal(out.splats.means[outside], splats.means[outside])


@pytest.mark.parametrize("turn", ["wall", "ceiling"])
def test_the_real_lego_turned_onto_a_wall_keeps_its_base_plate_as_support(shared_data, turn):
    """The real lego (100k Gaussians of a 3000-step splatfacto run) turned a quarter about x, so that
    its base plate is a wall behind it (or half a turn: a ceiling above it), boxed as it stands: the
    plate is found as the support, facing the lego, and the same Gaussians stay as when it stands
    on the plate."""
    from cagegs_ns.io.ply import read_gaussian_ply
    from cagegs_ns.select import rpy_to_matrix

    path = shared_data / "gaussians" / "lego_splatfacto3k_100k.compressed.ply"
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    splats = read_gaussian_ply(path)
    box = OrientedBox.from_flags((0.0, 0.0, 0.2), (0, 0, 0), (2.6, 3.0, 2.0))
    upright = select_object(splats.means, splats.opacities, box)
    assert upright.plane is not None and float(upright.plane.normal[2]) > 0.95  # the plate, z up
    angle = math.pi / 2 if turn == "wall" else math.pi
    rot = torch.from_numpy(rpy_to_matrix(angle, 0.0, 0.0))
    means = (splats.means.double() @ rot.T).float()
    centre = rot @ torch.tensor(box.center, dtype=torch.float64)
    turned_box = OrientedBox.from_flags(tuple(centre.tolist()), (angle, 0.0, 0.0), box.scale)
    turned = select_object(means, splats.opacities, turned_box)
    assert turned.plane is not None, turned.warnings
    expected = rot @ upright.plane.normal
    assert float(turned.plane.normal @ expected) > 0.99  # the wall (ceiling), facing the lego
    assert (
        abs(float(turned.plane.normal[2])) < 0.1 if turn == "wall" else float(turned.plane.normal[2]) < -0.95
    )
    same = int((turned.support & upright.support).sum()) / int((turned.support | upright.support).sum())
    assert same > 0.95
    assert int((turned.moving & upright.support).sum()) <= 0.01 * int(
        upright.support.sum()
    )  # the plate stays


def _fruit_ply() -> Path:
    """The fruit_mattress capture (3000-step splatfacto): ``CAGEGS_FRUIT_PLY`` (e.g. all its
    Gaussians), else the 80k subsample committed under ``tests/data/fruit_mattress``."""
    path = Path(os.environ.get("CAGEGS_FRUIT_PLY", FRUIT_SUBSAMPLE))
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    return path


FRUIT_SUBSAMPLE = Path(__file__).parent / "data" / "fruit_mattress" / "fruit_3k_80k.compressed.ply"


APPLE_BOX = {
    "center": (0.1219, -0.1894, -0.5663),
    "rotation": (-2.815, -0.0115, 2.957),
    "scale": (0.8798, 0.6454, 0.3328),
}
"""The apple's box in the capture's model frame, found from the cameras and the Gaussians
(``benchmarks/gpu/scene_capture.py find-box``); its z axis points down into the mattress."""


@pytest.mark.parametrize(
    "turn", [(0.0, 0.0), (35.0, 0.0), (45.0, 20.0)], ids=["as found", "rolled 35", "rolled 45 pitched 20"]
)
def test_the_mattress_under_the_real_apple_is_its_support(turn):
    """A phone capture (an apple and a banana on a soft mattress; splatfacto, 3000 steps): however
    the box around the apple is turned, the mattress (a thick, soft layer) is the support, with its
    normal up towards the apple, and the apple is the object."""
    from cagegs_ns.io.ply import read_gaussian_ply

    splats = read_gaussian_ply(_fruit_ply())
    roll, pitch, yaw = APPLE_BOX["rotation"]
    rotation = (roll + math.radians(turn[0]), pitch + math.radians(turn[1]), yaw)
    box = OrientedBox.from_flags(APPLE_BOX["center"], rotation, APPLE_BOX["scale"])
    sel = select_object(splats.means, splats.opacities, box)
    assert sel.plane is not None, sel.warnings
    assert float(sel.plane.normal[2]) > 0.95  # up (the capture's frame is z up), towards the apple
    assert abs(sel.plane.offset - (-0.548)) < 0.02
    assert min(sel.report["support"], sel.report["object"]) > 0.01 * splats.num
    # the apple (the top of the box's content) moves; the mattress far from it does not
    height = sel.plane.height(splats.means)
    assert bool(sel.moving[sel.in_box & (height > 0.1)].all())
    assert not bool(sel.moving[sel.in_box & (height < 0)].any())
