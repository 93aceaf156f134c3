"""Scene selection (cagegs_ns.select): nerfstudio's oriented box, the support plane, the object's
classification, bad boxes, and the scene-safe deformation (outside bitwise, base pinned, no fold)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scene_fixture import make_scene

from cagegs_ns.errors import CageGSError
from cagegs_ns.select import (
    AxisBox,
    OrientedBox,
    SelectionSettings,
    blend_field,
    fade_widths,
    fit_support_plane,
    matrix_to_rpy,
    object_frame,
    pin_base,
    rpy_to_matrix,
    scene_weights,
    select_object,
)
from cagegs_ns.types import Cage

# ------------------------------------------------------------------------------------ the box


def test_oriented_box_matches_nerfstudio_on_random_boxes():
    scene_box = pytest.importorskip("nerfstudio.data.scene_box")
    rng = np.random.default_rng(0)
    for trial in range(40):
        center = tuple(float(v) for v in rng.normal(0, 2, 3))
        rpy = tuple(float(v) for v in rng.uniform(-math.pi, math.pi, 3))
        if trial == 0:
            rpy = (0.0, 0.0, 0.0)
        if trial == 1:
            rpy = (1e-7, 0.0, -3e-6)  # the Taylor branch of the axis rotations
        scale = tuple(float(v) for v in rng.uniform(0.2, 3.0, 3))
        pts = torch.from_numpy((rng.normal(0, max(scale), (20000, 3)) + center).astype(np.float32))
        ref = scene_box.OrientedBox.from_params(center, rpy, scale)
        ours = OrientedBox.from_flags(center, rpy, scale)
        assert torch.equal(ours.rotation_matrix, ref.R), trial
        want = ref.within(pts)
        got = ours.within(pts)
        assert want.any() and torch.equal(got, want), trial


def test_rpy_matrix_round_trip_and_convention():
    rot = rpy_to_matrix(0.3, -0.4, 1.1)
    assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(rot), 1.0)

    def axis(i, t):
        c, s = math.cos(t), math.sin(t)
        m = np.eye(3)
        j, k = (i + 1) % 3, (i + 2) % 3
        m[j, j], m[j, k], m[k, j], m[k, k] = c, -s, s, c
        return m

    assert np.allclose(rot, axis(2, 1.1) @ axis(1, -0.4) @ axis(0, 0.3), atol=1e-12)
    assert np.allclose(matrix_to_rpy(rot), (0.3, -0.4, 1.1), atol=1e-12)


def test_box_flags_are_checked():
    with pytest.raises(CageGSError, match="--obb-scale needs three positive"):
        OrientedBox.from_flags((0, 0, 0), (0, 0, 0), (1, 0, 1))
    with pytest.raises(CageGSError, match="--obb-center must be finite"):
        OrientedBox.from_flags((0, float("nan"), 0), (0, 0, 0), (1, 1, 1))
    with pytest.raises(CageGSError, match="min < max"):
        AxisBox.from_flag((0, 0, 0, 1, -1, 1))
    inclusive = AxisBox.from_flag((0, 0, 0, 1, 1, 1))
    assert bool(inclusive.within(torch.tensor([[1.0, 1.0, 1.0]]))[0])


# ------------------------------------------------------------------------------------ selection


@pytest.fixture(scope="module")
def scene():
    splats, labels, b = make_scene()
    return splats, labels, OrientedBox.from_flags(b["center"], b["rotation"], b["scale"])


def test_support_plane_and_classes(scene):
    splats, labels, box = scene
    sel = select_object(splats.means, splats.opacities, box)
    assert sel.plane is not None and sel.plane.axis == "+y"
    assert abs(float(sel.plane.normal[1])) > 0.9999 and abs(sel.plane.offset) < 0.003
    floor_in = sel.in_box & (labels == 0)
    assert floor_in.sum() > 500 and not (sel.moving & (labels == 0)).any()
    assert bool(sel.support[floor_in].all())
    # the object moves except its lowest cap inside the support layer; nothing else is in the box
    obj = labels == 1
    assert float(sel.moving[obj].double().mean()) > 0.95
    assert not (sel.in_box & (labels >= 2)).any()
    assert not sel.warnings
    assert sel.report["object"] == int(sel.moving.sum())
    # the object's frame: y along the support normal
    assert float(sel.up @ sel.plane.normal) > 0.999999
    r = sel.frame.rotation
    assert torch.allclose(r.T @ r, torch.eye(3, dtype=torch.float64), atol=1e-12)


def test_support_plane_on_its_own_axis_z_up():
    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(-1, 1, (3000, 2)), rng.normal(0.5, 0.002, 3000)]
    blob = rng.normal(0, 0.1, (2000, 3)) + [0.0, 0.0, 0.8]
    pts = torch.from_numpy(np.r_[floor, blob])
    box = OrientedBox.from_flags((0, 0, 0.7), (0, 0, 0.3), (1.5, 1.5, 0.8))
    plane = fit_support_plane(pts[box.within(pts)], box)
    assert plane is not None and plane.axis == "+z" and abs(plane.offset - 0.5) < 0.003
    assert fit_support_plane(torch.from_numpy(blob), box) is None  # a blob alone stands on nothing


def test_empty_box_is_an_error(scene):
    splats, _, _ = scene
    box = OrientedBox.from_flags((10, 10, 10), (0, 0, 0), (1, 1, 1))
    with pytest.raises(CageGSError, match="holds none of the 23,500 Gaussians"):
        select_object(splats.means, splats.opacities, box)


def test_box_of_scattered_gaussians_is_an_error(scene):
    splats, _, _ = scene
    rng = np.random.default_rng(5)
    floaters = torch.from_numpy(rng.uniform(-0.5, 0.5, (80, 3)).astype(np.float32)) + torch.tensor(
        [0, 3.0, 0]
    )
    means = torch.cat([splats.means, floaters])
    opac = torch.cat([splats.opacities, torch.full((80, 1), 2.0)])
    box = OrientedBox.from_flags((0, 3, 0), (0, 0, 0), (1.2, 1.2, 1.2))
    with pytest.raises(CageGSError, match="holds only 80 scattered Gaussians"):
        select_object(means, opac, box)


def test_box_cutting_through_the_object_warns(scene):
    splats, _, _ = scene
    box = OrientedBox.from_flags((0.15, 0.25, 0.0), (0, 0, 0), (0.5, 0.7, 0.9))  # -x face at x=-0.1
    sel = select_object(splats.means, splats.opacities, box)
    assert any("box cuts through the object" in w and "-x" in w for w in sel.warnings)
    assert sel.report["box_faces_cut"] == ["-x"]


def test_box_in_the_air_warns_no_support(scene):
    splats, _, _ = scene
    box = OrientedBox.from_flags((0.0, 0.3, 0.0), (0, 0, 0), (0.9, 0.5, 0.9))  # bottom at y = 0.05
    sel = select_object(splats.means, splats.opacities, box, SelectionSettings(support_up="y"))
    assert sel.plane is None and any("no support plane" in w for w in sel.warnings)
    assert float(sel.up[1]) == 1.0


# ------------------------------------------------------------------------------------ the field


def _cube_cage(lo, hi) -> Cage:
    import itertools

    v = torch.tensor(list(itertools.product(*zip(lo, hi, strict=True))), dtype=torch.float64)
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # fmt: skip
    faces = torch.tensor(f, dtype=torch.int64)
    from cagegs_ns.io.mesh import cage_signed_volume

    if cage_signed_volume(Cage(v, faces)) < 0:
        faces = faces[:, [0, 2, 1]]
    return Cage(v, faces)


def test_pin_base_keeps_the_lowest_point_exactly():
    cage = _cube_cage((-1, -1, -1), (1, 1, 1))
    deformed = Cage(cage.verts * torch.tensor([1.0, 2.0, 1.0], dtype=torch.float64), cage.faces)
    pts = torch.rand(500, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 0.5
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    shifted, pin = pin_base(cage, deformed, pts, up)
    from cagegs_ns.ops.mvc import mean_value_coordinates_chunked

    phi, _ = mean_value_coordinates_chunked(pts, cage.verts, cage.faces)
    after = phi @ shifted.verts
    assert abs(float(after[:, 1].min() - pts[:, 1].min())) < 1e-12
    assert pin.shift == pytest.approx(-float(pts[:, 1].min()), abs=1e-12)  # y -> 2y moved the base down


def test_blend_field_jacobian_is_the_derivative(scene):
    """J'' of the faded map equals its finite-difference derivative (a stretching cage, both bands)."""
    splats, _, box = scene
    sel = select_object(splats.means, splats.opacities, box)
    settings = SelectionSettings(contact_band=0.2, face_band=0.2)
    stretch = torch.tensor([[1.2, 0.1, 0.0], [0.0, 1.4, 0.0], [0.0, 0.0, 0.9]], dtype=torch.float64)

    def fmap(x):
        return x @ stretch.T  # an affine "cage map": μ' = A x, J = A

    rng = torch.Generator().manual_seed(1)
    x = box.center_tensor + (torch.rand(300, 3, dtype=torch.float64, generator=rng) - 0.5) * 0.8
    x = x[sel.box.within(x.float())]

    widths = fade_widths(x, fmap(x) - x, sel, settings)

    def full(xx):
        w, g = scene_weights(xx, sel, widths)
        return blend_field(xx, fmap(xx), stretch.expand(xx.shape[0], 3, 3), w, g)

    _, jac = full(x)
    w, _ = scene_weights(x, sel, widths)
    assert ((w > 0) & (w < 1)).sum() > 30
    eps = 1e-6
    for j in range(3):
        dx = torch.zeros(3, dtype=torch.float64)
        dx[j] = eps
        fd = (full(x + dx)[0] - full(x - dx)[0]) / (2 * eps)
        assert torch.allclose(jac[:, :, j], fd, atol=1e-5), j


def test_object_frame_is_right_handed():
    box = OrientedBox.from_flags((0, 0, 0), (0.2, 0.1, 0.7), (1, 1, 1))
    frame = object_frame(box, box.rotation_matrix[:, 2])
    assert float(torch.linalg.det(frame.rotation)) == pytest.approx(1.0)
    p = torch.randn(10, 3, dtype=torch.float64)
    assert torch.allclose(frame.to_world(frame.to_local(p)), p, atol=1e-12)


@pytest.mark.parametrize("tilt", [(1e-3, 1e-4), (1e-4, 1e-3), (-1e-3, 2e-3)])
def test_object_frame_does_not_turn_about_up_when_the_normal_tilts(tilt):
    """A support normal a hair off the box's y axis (as a fitted plane is) gives the box's own frame,
    not one turned by a quarter about up (which would turn the target against the object)."""
    box = OrientedBox.from_flags((0, 0, 0), (0.0, 0.0, 0.4), (1, 1, 1))
    rot = box.rotation_matrix
    up = rot[:, 1] + tilt[0] * rot[:, 0] + tilt[1] * rot[:, 2]
    frame = object_frame(box, up / up.norm())
    assert torch.allclose(frame.rotation, rot, atol=5e-3)


# ------------------------------------------------------------------------------------ end to end


def _chamfer_normalised(a: torch.Tensor, b: torch.Tensor) -> float:
    from cagegs_ns.ops.chamfer import chamfer_distance, normalise_points

    return float(chamfer_distance(normalise_points(a)[0], normalise_points(b)[0]))


def test_deform_scene_moves_only_the_object_and_keeps_its_base(scene):
    """A learned cage (object samples in the object's frame → a tall cylinder), the base pinned, the
    fades on: outside the box bitwise equal, the floor in place, the base on the floor, no fold."""
    from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
    from cagegs_ns.ops.covariance import det3
    from cagegs_ns.ops.deform import DeformSettings
    from cagegs_ns.select import deform_scene, object_samples, seam_metric

    splats, labels, box = scene
    settings = SelectionSettings()
    sel = select_object(splats.means, splats.opacities, box, settings)
    samples = object_samples(splats, sel, 3000, seed=0)
    rng = np.random.default_rng(1)
    theta, y = rng.uniform(0, 2 * np.pi, 4000), rng.uniform(-0.5, 0.5, 4000)
    target = torch.tensor(np.stack([0.2 * np.cos(theta), y, 0.2 * np.sin(theta)], 1))
    cfg = CageLearnConfig(num_steps=60, refine_steps=40, batch_size=512, encoder_points=1024)
    learned = learn_cages(sel.frame.to_local(samples), target, cfg, progress=False)
    cage_s = Cage(sel.frame.to_world(learned.cage_src.verts), learned.cage_src.faces)
    cage_d = Cage(sel.frame.to_world(learned.cage_dst.verts), learned.cage_dst.faces)
    cage_d, pin = pin_base(cage_s, cage_d, samples, sel.up)
    assert pin.deformed_base_unpinned < pin.source_base - 0.01  # unpinned, the cylinder would sink
    result = deform_scene(splats, sel, cage_s, cage_d, DeformSettings(), settings)
    out = result.splats

    outside = ~sel.in_box
    for name, value in splats.as_dict().items():
        assert torch.equal(getattr(out, name)[outside], value[outside]), name
    height = float(box.size[1])
    floor_in = sel.in_box & (labels == 0)
    assert float((out.means - splats.means)[floor_in].norm(dim=1).max()) <= 0.01 * height
    obj = sel.moving & (labels == 1)
    base_before = float(splats.means[obj][:, 1].min())
    base_after = float(out.means[obj][:, 1].min())
    assert abs(base_after - base_before) <= 0.02 * height
    before = _chamfer_normalised(sel.frame.to_local(splats.means[obj]), target)
    after = _chamfer_normalised(sel.frame.to_local(out.means[obj]), target)
    assert after < 0.5 * before
    assert result.stats["det_nonpositive"] == 0
    assert int((det3(result.jacobian) <= 0).sum()) == 0
    # continuity: neighbouring Gaussians' displacements differ by about their distance at most
    seam = seam_metric(splats.means[sel.in_box], out.means[sel.in_box])
    assert seam["ratio_p99"] < 3.0


def test_box_on_a_bare_floor_is_an_error(scene):
    splats, _, _ = scene
    box = OrientedBox.from_flags((-0.8, 0.1, 0.8), (0, 0, 0), (0.4, 0.4, 0.4))
    with pytest.raises(CageGSError, match="lie above its support plane .* the box holds no object"):
        select_object(splats.means, splats.opacities, box)


def test_built_in_example_scene_floor_is_the_support():
    """The chair of the built-in example: its seat and back are planar layers too, but only the floor
    reaches across the box."""
    from cagegs_ns.example import make_procedural_scene

    scene = make_procedural_scene()
    b = scene.object_box
    box = OrientedBox.from_flags(b.center, b.rotation, b.scale)
    sel = select_object(scene.splats.means, scene.splats.opacities, box)
    assert sel.plane is not None and sel.plane.axis == "+y" and not sel.warnings
    assert abs(sel.plane.offset - scene.floor_height) < 0.01
    floor, chair = torch.from_numpy(scene.floor_mask), torch.from_numpy(scene.object_mask)
    assert (sel.in_box & floor).any() and not (sel.moving & floor).any()
    assert float(sel.moving[chair].double().mean()) > 0.95
    assert torch.equal(sel.in_box, torch.from_numpy(b.within(scene.splats.means)))


# ------------------------------------------------------------------------------------ the settings


@pytest.mark.parametrize(
    ("make", "flag", "allowed"),
    [
        (lambda v: _job_selection(select=v), "--select", "auto, all"),
        (lambda v: _job_selection(source_filter=v), "--source-filter", "auto, none, density"),
        (lambda v: SelectionSettings(support=v), "--support", "auto, none"),
        (lambda v: SelectionSettings(support_up=v), "--support-up", "auto, x, y, z, -x, -y, -z"),
        (lambda v: SelectionSettings(base=v), "--base", "pin, free"),
    ],
)
def test_every_selection_choice_is_checked(make, flag, allowed):
    """A value outside a setting's choices (another spelling of one of them, too) is one error line
    naming them all, not another choice in disguise."""
    for bad in ("Density", "ALL", "Auto", "", "+y"):
        with pytest.raises(CageGSError) as err:
            make(bad)
        assert str(err.value) == f"{flag} must be one of {allowed}, got {bad!r}"
    for good in allowed.split(", "):
        make(good)


@pytest.mark.parametrize(
    ("name", "bad"),
    [("contact_band", 0.5), ("face_band", -0.1), ("plane_threshold", float("nan")), ("cut_fraction", 0.7),
     ("max_fade_stretch", 1.0), ("scattered_ratio", 0.5), ("min_gaussians", 0)],
)  # fmt: skip
def test_selection_numbers_are_checked(name, bad):
    with pytest.raises(CageGSError, match=f"^selection {name.replace('_', '-')} must be .*, got {bad}$"):
        SelectionSettings(**{name: bad})


def _job_selection(**kwargs):
    from cagegs_ns.job import Selection

    return Selection(**kwargs)


def _with_floaters(splats, box, n: int = 200, seed: int = 5):
    """``splats`` and ``n`` opaque Gaussians scattered through the upper half of ``box``."""
    from cagegs_ns.types import Splats

    rng = np.random.default_rng(seed)
    local = rng.uniform(-0.45, 0.45, (n, 3)) * np.array(box.scale)
    local[:, 1] = np.abs(local[:, 1])
    pts = torch.from_numpy(local) @ box.rotation_matrix.T + box.center_tensor
    pick = torch.arange(n) % splats.num
    floaters = splats.index(pick).replace(means=pts.to(splats.means.dtype), opacities=torch.full((n, 1), 4.0))
    return Splats(
        *[
            torch.cat([a, b])
            for a, b in zip(splats.as_dict().values(), floaters.as_dict().values(), strict=True)
        ]
    )


def test_source_filter_is_honoured_in_an_oriented_box(scene):
    """In an object's box auto leaves scattered Gaussians out of the cage's samples, exactly as
    density does; none keeps them (the box's selection no longer filters whatever the setting);
    on the whole model auto keeps them."""
    from cagegs_ns.job import Selection, select

    splats, _, box = scene
    both = _with_floaters(splats, box)
    flags = {"obb_center": box.center, "obb_rotation": box.rotation, "obb_scale": box.scale}
    got = {}
    for mode in ("auto", "density", "none"):
        got[mode] = select(both, Selection(num_samples=3000, source_filter=mode, **flags), seed=0)
    assert got["auto"].report["source_density"]["split"]
    assert torch.equal(got["auto"].points, got["density"].points)
    assert got["auto"].report["source_density"] == got["density"].report["source_density"]
    assert got["density"].report["source_density"]["dropped"] > 0
    assert got["density"].points.shape[0] < 3000
    assert got["none"].report["source_density"]["filter"] == "none"
    assert got["none"].points.shape[0] == 3000 and "dropped" not in got["none"].report["source_density"]
    assert any("--source-filter density leaves them out" in n for n in got["none"].notes)
    assert not any("--crop-box" in n for n in got["none"].notes)  # no crop box beside an oriented box
    whole = select(both, Selection(num_samples=3000, select="all"), seed=0)
    assert whole.report["source_density"]["filter"] == "none"


def test_names_keep_their_import_paths():
    """Every name that code, tests, benchmarks and docs import from ``cagegs_ns.select`` and
    ``cagegs_ns.objects`` is still there, and is the one of the package's module."""
    import cagegs_ns.objects as objects_shim
    import cagegs_ns.select as select_pkg
    from cagegs_ns.select import objects

    for name in ("AxisBox", "BasePin", "Box", "ObjectFrame", "OrientedBox", "SUPPORT_THICKER", "SceneDeformation",
                 "Selection", "SelectionSettings", "SupportPlane", "UP_CHOICES", "blend_field", "box_local",
                 "buffers_of", "deform_scene", "fade_widths", "fit_support_plane", "lowest_point_report",
                 "matrix_to_rpy", "object_frame", "object_samples", "pin_base", "place_cages", "rpy_to_matrix",
                 "scatter_splats", "scene_weights", "seam_metric", "select_object"):  # fmt: skip
        assert getattr(select_pkg, name) is not None, name
    for name in ("FoundObject", "find_object", "look_at_point", "run_cameras", "selection_png", "seen_fraction",
                 "knn_spacing", "dense_clusters", "OPAQUE", "SEEN_BY", "MIN_CORE", "PAD", "SCATTERED"):  # fmt: skip
        assert getattr(objects_shim, name) is getattr(objects, name), name
