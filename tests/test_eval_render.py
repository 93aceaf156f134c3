"""Camera conventions, mesh refinement, the OpenGL mesh renderer and the fidelity benchmark's CPU stages.

The renderer tests need an EGL OpenGL context (Mesa llvmpipe on a CPU) and moderngl; they skip
without them. The central check: a point projected by the camera model lands where the renderer
draws it, and the nerfstudio ray through that pixel passes through the point.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO

from cagegs_ns.cameras import (
    CameraSet,
    focal_from_fov,
    gl_projection,
    look_at,
    orbit_cameras,
    orbit_directions,
    project_points,
    read_dataparser_transform,
    read_transforms,
    write_transforms,
)
from cagegs_ns.eval.mesh_render import MeshPart, TexturedMesh, max_edge_length, refine_mesh


def _cams(n: int = 5, size: int = 48) -> CameraSet:
    return orbit_cameras(n, np.array([0.1, -0.2, 0.3]), 4.0, 45.0, size, size - 8)


# ---------------------------------------------------------------------- cameras


def test_look_at_projects_target_to_principal_point():
    cams = _cams()
    target = np.array([[0.1, -0.2, 0.3]])
    for c2w in cams.c2w:
        uv, depth = project_points(target, c2w, cams.fx, cams.fy, cams.cx, cams.cy)
        assert np.allclose(uv, [[cams.cx, cams.cy]]) and depth[0] == pytest.approx(4.0)
        assert np.allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3)) and np.linalg.det(
            c2w[:3, :3]
        ) == pytest.approx(1)
    # image axes: world +y (up) goes up in the image (smaller v), camera +x right (larger u)
    c2w = look_at(np.array([0.0, 0.0, 5.0]), np.zeros(3))
    uv, _ = project_points(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), c2w, 100, 100, 50, 40)
    assert uv[0, 1] < 40 and uv[1, 0] > 50
    with pytest.raises(ValueError, match="parallel to the up vector"):
        look_at(np.array([0.0, 3.0, 0.0]), np.zeros(3))


def test_camera_set_member_is_the_same_pinhole_camera():
    cams = _cams(3)
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 0.5
    for i in range(len(cams)):
        cam = cams.camera(i)
        assert (cam.width, cam.height, cam.fx, cam.cx) == (cams.width, cams.height, cams.fx, cams.cx)
        uv_gl, depth_gl = project_points(pts, cams.c2w[i], cams.fx, cams.fy, cams.cx, cams.cy)
        uv_cv, depth_cv = cam.project(torch.from_numpy(pts))
        np.testing.assert_allclose(uv_cv.numpy(), uv_gl, atol=1e-9)
        np.testing.assert_allclose(depth_cv.numpy(), depth_gl, atol=1e-12)


def test_read_dataparser_transform(tmp_path):
    config = tmp_path / "config.yml"
    assert read_dataparser_transform(config) is None
    t = np.eye(4)[:3] + 0.1
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"transform": t.tolist(), "scale": 0.5}))
    got, scale = read_dataparser_transform(config)
    assert (
        got.shape == (4, 4) and np.allclose(got[:3], t) and np.allclose(got[3], [0, 0, 0, 1]) and scale == 0.5
    )
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"transform": [[1.0, 0.0]]}))
    with pytest.raises(ValueError, match="transform must be 3x4 or 4x4"):
        read_dataparser_transform(config)


def test_orbit_directions_band_and_disjoint_offsets():
    a = orbit_directions(50, -20, 70, 0.5)
    b = orbit_directions(50, -20, 70, 0.0)
    assert np.allclose(np.linalg.norm(a, axis=1), 1)
    elev = np.degrees(np.arcsin(a[:, 1]))
    assert elev.min() >= -20 and elev.max() <= 70
    assert np.min(np.linalg.norm(a[:, None] - b[None], axis=-1)) > 1e-3
    with pytest.raises(ValueError, match="min_elevation"):
        orbit_directions(4, 10, 5)


def test_gl_projection_matches_project_points():
    cams = _cams()
    pts = np.random.default_rng(0).uniform(-1, 1, size=(20, 3))
    for c2w in cams.c2w:
        uv, depth = project_points(pts, c2w, cams.fx, cams.fy, cams.cx, cams.cy)
        proj = gl_projection(cams.fx, cams.fy, cams.cx, cams.cy, cams.width, cams.height, 0.1, 100.0)
        clip = (proj @ np.linalg.inv(c2w) @ np.c_[pts, np.ones(len(pts))].T).T
        ndc = clip[:, :3] / clip[:, 3:]
        u = (ndc[:, 0] + 1) / 2 * cams.width
        v = (1 - ndc[:, 1]) / 2 * cams.height
        assert np.allclose(np.c_[u, v], uv, atol=1e-9) and (depth > 0).all()


def test_transforms_round_trip_and_dataset_frame(tmp_path):
    cams = _cams(4)
    names = [f"images/{i}.png" for i in range(4)]
    write_transforms(tmp_path, cams, names, extra={"note": "x"})
    back, files = read_transforms(tmp_path)
    assert np.allclose(back.c2w, cams.c2w) and (back.fx, back.cy, back.width, back.height) == (
        cams.fx, cams.cy, cams.width, cams.height
    )  # fmt: skip
    assert files == [tmp_path / n for n in names]
    meta = json.loads((tmp_path / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and meta["note"] == "x"
    t = np.eye(4)[:3].copy()
    t[:, 3] = [1.0, 2.0, 3.0]
    moved = cams.transformed(t, 0.5)
    assert np.allclose(moved.c2w[:, :3, 3], (cams.c2w[:, :3, 3] + [1, 2, 3]) * 0.5)
    with pytest.raises(ValueError, match="image paths for 4 cameras"):
        write_transforms(tmp_path, cams, names[:2])


def test_nerfstudio_reads_the_dataset_frame_and_rays_hit_projected_points(tmp_path):
    """nerfstudio's parser (frame kept) gives our cameras; its ray through a projected pixel hits the point."""
    pytest.importorskip("nerfstudio")
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
    from PIL import Image

    from cagegs_ns.ns.cameras import nerfstudio_cameras

    cams = _cams(3, size=32)
    (tmp_path / "images").mkdir()
    names = []
    for i in range(3):
        Image.new("RGBA", (cams.width, cams.height)).save(tmp_path / f"images/{i}.png")
        names.append(f"images/{i}.png")
    write_transforms(tmp_path, cams, names)
    parser = NerfstudioDataParserConfig(
        data=tmp_path,
        orientation_method="none",
        center_method="none",
        auto_scale_poses=False,
        eval_mode="all",
    ).setup()
    out = parser.get_dataparser_outputs("train")
    assert np.allclose(out.dataparser_transform.numpy(), np.eye(4)[:3]) and out.dataparser_scale == 1.0
    assert np.allclose(out.cameras.camera_to_worlds.numpy(), cams.c2w[:, :3, :4], atol=1e-6)
    assert float(out.cameras.fx[0]) == pytest.approx(cams.fx) and int(out.cameras.width[0]) == cams.width
    ours = nerfstudio_cameras(cams)
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, size=(6, 3))
    for i, c2w in enumerate(cams.c2w):
        uv, _ = project_points(pts, c2w, cams.fx, cams.fy, cams.cx, cams.cy)
        coords = torch.from_numpy(uv[:, ::-1].copy()).float()  # nerfstudio coords are (row, column)
        rays = ours.generate_rays(camera_indices=i, coords=coords)
        o, d = rays.origins.double().numpy(), rays.directions.double().numpy()
        t = ((pts - o) * d).sum(1)
        assert np.allclose(o + t[:, None] * d, pts, atol=1e-5)


# ---------------------------------------------------------------------- refinement


def _cube_part(textured: bool = True) -> MeshPart:
    import trimesh

    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    v = np.asarray(box.vertices)
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0) if textured else None
    tex = np.zeros((4, 4, 4), np.uint8) if textured else None
    colors = np.c_[np.abs(v) / np.abs(v).max(), np.ones(len(v))]
    return MeshPart(v, np.asarray(box.faces), colors, uv, tex)


def test_refine_mesh_is_crack_free_and_exact():
    import trimesh

    part = _cube_part()
    mesh = TexturedMesh([part])
    fine = refine_mesh(mesh, 0.3)
    p = fine.parts[0]
    assert max_edge_length(fine) <= 0.3 and len(p.faces) > 10 * len(part.faces)
    tm = trimesh.Trimesh(p.verts, p.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent  # no T-junction, orientation kept
    assert tm.volume == pytest.approx(1.0) and tm.area == pytest.approx(7.0)
    # attributes are linear on the original faces: uv and colour of every new vertex equal the
    # affine functions they were on the original box (faces are planar, uv is linear in x, y)
    assert np.allclose(p.uv, (p.verts[:, :2] + [1.0, 0.5]) / [2.0, 1.0], atol=1e-6)
    assert np.allclose(p.colors[:, 3], 1.0)
    with pytest.raises(ValueError, match="max_edge must be positive"):
        refine_mesh(mesh, 0.0)


def test_textured_mesh_vertex_bookkeeping():
    a, b = _cube_part(), _cube_part(textured=False)
    mesh = TexturedMesh([a, b])
    moved = mesh.map_verts(lambda v: v * 2)
    assert np.allclose(moved.parts[1].verts, 2 * b.verts) and moved.num_faces == 24
    with pytest.raises(ValueError, match="give both uv and texture"):
        MeshPart(a.verts, a.faces, a.colors, a.uv, None)


# ---------------------------------------------------------------------- the EGL renderer


@pytest.fixture(scope="module")
def renderer():
    from cagegs_ns.eval.mesh_render import MeshRenderer, RendererUnavailable

    try:
        r = MeshRenderer(ssaa=1)
    except RendererUnavailable as e:
        pytest.skip(f"no headless OpenGL here: {e}")
    yield r
    r.release()


def _quad(
    center: np.ndarray, half: float, normal_axis: int = 2, texture: np.ndarray | None = None
) -> MeshPart:
    a, b = [i for i in range(3) if i != normal_axis]
    corners = np.zeros((4, 3))
    for k, (sa, sb) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
        corners[k, a], corners[k, b] = sa * half, sb * half
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32) if texture is not None else None
    return MeshPart(corners + center, [[0, 1, 2], [0, 2, 3]], np.ones((4, 4)), uv, texture)


def test_renderer_draws_points_where_the_camera_model_projects_them(renderer):
    c2w = look_at(np.array([0.3, 0.4, 5.0]), np.array([0.0, 0.0, 0.0]))
    f = focal_from_fov(30.0, 64)
    cams = CameraSet(c2w[None], f, f * 1.1, 29.0, 27.5, 64, 56)
    rng = np.random.default_rng(4)
    for center in rng.uniform(-0.5, 0.5, size=(4, 3)):
        img = renderer.render(TexturedMesh([_quad(center, 0.05)]), cams)[0]
        assert img.shape == (56, 64, 4)
        ys, xs = np.nonzero(img[..., 3] > 0.5)
        centroid = np.array([xs.mean() + 0.5, ys.mean() + 0.5])  # pixel centres at half-integers
        uv, _ = project_points(center[None], c2w, cams.fx, cams.fy, cams.cx, cams.cy)
        assert np.abs(centroid - uv[0]).max() < 0.5, (centroid, uv)


def test_renderer_texture_orientation_occlusion_and_refinement(renderer):
    tex = np.zeros((8, 8, 4), np.uint8)
    tex[..., 3] = 255
    tex[:4, :4, 0] = 255  # top-left quarter red (first row = top of the image)
    tex[4:, 4:, 2] = 255  # bottom-right quarter blue
    c2w = look_at(np.array([0.0, 0.0, 3.0]), np.zeros(3))
    f = focal_from_fov(40.0, 32)
    cams = CameraSet(c2w[None], f, f, 16.0, 16.0, 32, 32)
    quad = _quad(np.zeros(3), 0.3, texture=tex)  # uv (0, 1) at world (-x, +y): top-left in the image
    img = renderer.render(TexturedMesh([quad]), cams)[0]
    uv, _ = project_points(np.array([[-0.15, 0.15, 0.0], [0.15, -0.15, 0.0]]), c2w, f, f, 16, 16)
    (u0, v0), (u1, v1) = uv.astype(int)
    assert img[v0, u0, 0] > 0.9 and img[v0, u0, 2] < 0.1  # red where the texture's top-left goes
    assert img[v1, u1, 2] > 0.9 and img[v1, u1, 0] < 0.1
    # a nearer opaque quad hides the textured one
    front = MeshPart(
        _quad(np.array([0.0, 0.0, 1.0]), 0.1).verts, [[0, 1, 2], [0, 2, 3]], np.tile([0, 1, 0, 1.0], (4, 1))
    )
    both = renderer.render(TexturedMesh([quad, front]), cams)[0]
    assert np.allclose(both[16, 16, :3], [0, 1, 0], atol=1e-3)
    # refinement does not change the image (edges aside)
    big = TexturedMesh([_cube_part()])
    cams2 = _cams(2, size=40)
    a = renderer.render(big, cams2)
    b = renderer.render(refine_mesh(big, 0.25), cams2)
    assert np.mean(np.abs(a - b) > 1e-3) < 0.02


# ---------------------------------------------------------------------- the benchmark script


def _fidelity():
    spec = importlib.util.spec_from_file_location("fidelity", REPO / "benchmarks" / "gpu" / "fidelity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _textured_quad_obj(tmp_path: Path) -> tuple[Path, Path]:
    from PIL import Image

    obj = tmp_path / "quad.obj"
    obj.write_text(
        "v -0.5 -0.5 0\nv 0.5 -0.5 0\nv 0.5 0.5 0\nv -0.5 0.5 0\n"
        "v -0.5 -0.5 -0.2\nv 0.5 -0.5 -0.2\nv 0.5 0.5 -0.2\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0 0\nvt 1 0\nvt 1 1\n"
        "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\nf 5/5 6/6 7/7\n"
    )
    img = np.zeros((8, 8, 3), np.uint8)
    img[:4, :4] = (255, 0, 0)
    img[4:, 4:] = (0, 0, 255)
    img[:4, 4:] = (0, 255, 0)
    img[4:, :4] = (255, 255, 0)
    Image.fromarray(img).save(tmp_path / "tex.png")
    return obj, tmp_path / "tex.png"


def test_fidelity_dataset_projection_lands_on_the_drawn_texture(renderer, tmp_path):
    from PIL import Image

    fid = _fidelity()
    obj, tex = _textured_quad_obj(tmp_path)
    meta = fid.write_dataset(tmp_path / "data", obj, tex, views=4, size=40, ssaa=1, max_edge=0.2)
    cams, files = read_transforms(tmp_path / "data")
    assert len(cams) == 4 and all(f.is_file() for f in files)
    assert json.loads((tmp_path / "data" / fid.BENCH_FILE).read_text())["scale"] == pytest.approx(
        meta["scale"]
    )
    # the red quarter's centre (texture top-left) in the normalised frame
    center, scale = np.array(meta["center"]), meta["scale"]
    red = (np.array([[-0.25, 0.25, 0.0]]) - center) * scale
    seen = 0
    for c2w, f in zip(cams.c2w, files, strict=True):
        img = np.asarray(Image.open(f))
        assert img.shape == (40, 40, 4)
        uv, _ = project_points(red, c2w, cams.fx, cams.fy, cams.cx, cams.cy)
        if c2w[2, 3] > 0.5:  # a camera in front of the textured face (+z)
            u, v = uv[0].astype(int)
            assert img[v, u, 3] == 255 and img[v, u, 0] > 200 and img[v, u, 1] < 60, img[v, u]
            seen += 1
    assert seen >= 1


def test_fidelity_cages_map_and_metrics(example_run, tmp_path):
    from cagegs_ns.errors import CageGSError
    from cagegs_ns.io.mesh import cage_is_closed_manifold, read_cage
    from cagegs_ns.ops.mvc import mean_value_coordinates_chunked

    fid = _fidelity()
    obj, tex = _textured_quad_obj(tmp_path)
    meta = {"mesh": str(obj), "texture": str(tex), "center": [0, 0, -0.1], "scale": 1.0, "max_edge": 0.3}
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / fid.BENCH_FILE).write_text(json.dumps(meta))
    cs, cd = fid.make_cages(
        example_run, tmp_path / "data", tmp_path / "cages", stretch=1.3, bend=0.3, taper=0.25
    )
    assert cage_is_closed_manifold(read_cage(tmp_path / "cages" / "source_cage.obj"))[0]
    assert torch.allclose(read_cage(tmp_path / "cages" / "deformed_cage.obj").verts, cd.verts)
    mesh_verts = fid.prepare_mesh(meta).all_verts()
    _, wsum = mean_value_coordinates_chunked(torch.from_numpy(mesh_verts), cs.verts, cs.faces)
    assert (wsum > 0).all()  # the whole mesh lies inside the source cage
    # the known map: identity for neutral parameters; the MVC map reproduces an affine cage map
    assert torch.allclose(fid.known_cage_map(cs.verts, stretch=1.0, bend=0.0, taper=0.0), cs.verts)
    a = torch.tensor([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.1]], dtype=torch.float64)
    affine = type(cs)(cs.verts @ a.T + 0.3, cs.faces)
    assert np.allclose(fid.mvc_map(mesh_verts, cs, affine), mesh_verts @ a.numpy().T + 0.3, atol=1e-10)

    gt = np.zeros((2, 16, 16, 4), np.float32)
    gt[:, 4:12, 4:12] = [0.5, 0.25, 0.0, 1.0]
    pred = torch.from_numpy(fid.composite(gt, (0.0, 0.0, 0.0))).clone()
    acc = torch.from_numpy(gt[..., 3].copy())
    same = fid.image_metrics(pred, acc, gt, (0.0, 0.0, 0.0))
    assert same["psnr"] == math.inf and same["ssim"] == pytest.approx(1.0) and same["lpips"] is None
    pred[:, 4:8, 4:12] += 0.1
    worse = fid.image_metrics(pred, acc, gt, (0.0, 0.0, 0.0))
    # object mask: the mesh's 8x8 pixels (grown by 3 px at 512², under a pixel at 16²); union: the same
    assert fid.mask_grow_pixels(16) < 1
    assert worse["psnr_object"] == pytest.approx(10 * math.log10(1 / 0.005))
    grown = fid.object_mask(gt, grow=3)  # a disc of radius 3 around the 8x8 square: 8x8 + 4 sides + corners
    assert int(grown[0].sum()) == 64 + 4 * 8 * 3 + 4 * 4  # a corner adds (1, 1), (1, 2), (2, 1), (2, 2)
    assert worse["psnr_union"] == pytest.approx(10 * math.log10(1 / 0.005))
    assert worse["psnr"] > worse["psnr_object"]
    row = {"label": "ours", **worse}
    results = {
        "device": "cpu", "background": "black", "lpips_unavailable": "no weights",
        "objects": [{
            "name": "quad", "mesh": str(obj), "test_views": 2, "size": 16,
            "source": {"description": "stand-in"}, "ceiling": same,
            "deformations": {"mild": {"rows": [row]}},
        }],
    }  # fmt: skip
    md = fid.write_markdown(results, tmp_path / "r.md")
    assert f"| mild | ours | {worse['psnr_object']:.2f} | {worse['ssim_object']:.4f} | 23.01 | 29.03 |" in md
    assert "PSNR inf dB" in md and "LPIPS: no weights" in md
    fid.comparison_png(
        tmp_path / "r.png", list(fid.composite(gt, (0, 0, 0))), [("ours", pred.numpy())], [0, 1]
    )
    assert (tmp_path / "r.png").stat().st_size > 1000
    if not torch.cuda.is_available():
        with pytest.raises(CageGSError, match="needs a CUDA GPU"):
            fid.main(["evaluate", "--data", str(tmp_path / "data"), "--ceiling", str(example_run),
                      "--out", str(tmp_path / "out")])  # fmt: skip


def test_fidelity_known_maps():
    """Neutral parameters give the identity; each map does what its docstring says."""
    fid = _fidelity()
    from cagegs_ns.cage.template import icosphere

    v = icosphere(162).verts * torch.tensor([2.0, 0.8, 0.6], dtype=torch.float64) + 0.3
    assert torch.allclose(fid.twist_map(v, stretch=1.0, twist_deg=0.0), v)
    assert torch.allclose(fid.hinge_map(v, angle_deg=0.0), v)
    assert torch.allclose(fid.squash_map(v, low=1.0, high=1.0, widen=1.0), v)
    c = 0.5 * (v.amin(0) + v.amax(0))
    t = fid.twist_map(v, stretch=2.0, twist_deg=60.0)
    # stretch doubles the length; the twist keeps each vertex's distance from the axis
    assert torch.allclose(t[:, 0] - c[0], 2 * (v[:, 0] - c[0]))
    assert torch.allclose((t[:, 1:] - c[1:]).norm(dim=1), (v[:, 1:] - c[1:]).norm(dim=1))
    # the twist angle grows linearly along the length: the two ends turn by ±30 degrees
    off = (v[:, 1:] - c[1:]).norm(dim=1) > 1e-3
    d0, d1 = v[off][:, 1:] - c[1:], t[off][:, 1:] - c[1:]
    ang = torch.atan2(d0[:, 0] * d1[:, 1] - d0[:, 1] * d1[:, 0], (d0 * d1).sum(1))
    xhat = (v[off, 0] - c[0]) / 2.0  # the largest half-extent is 2
    assert torch.allclose(ang, math.radians(60.0) * xhat / 2.0, atol=1e-9)
    h = fid.hinge_map(v, angle_deg=90.0)
    left = v[:, 0] <= c[0]
    assert torch.allclose(h[left], v[left])  # the half before the hinge stays
    right = ~left
    assert torch.allclose(
        torch.cdist(h[right], h[right]), torch.cdist(v[right], v[right]), atol=1e-6
    )  # rigid
    sq = fid.squash_map(v, low=0.4, high=1.0, widen=1.5)
    assert torch.allclose(sq[:, 0], v[:, 0])
    lo_end = v[:, 0] == v[:, 0].min()
    assert torch.allclose(sq[lo_end, 1] - c[1], 0.4 * (v[lo_end, 1] - c[1]))


def test_fidelity_split_keeps_the_second_moment():
    from cagegs_ns.ops.covariance import quat_to_rotmat
    from cagegs_ns.types import Cage, Splats

    fid = _fidelity()
    from cagegs_ns.cage.template import icosphere

    cage = icosphere(42)
    cage = Cage(cage.verts.double() * 2.0, cage.faces)
    stretched = Cage(cage.verts * torch.tensor([3.0, 1.0, 1.0], dtype=torch.float64), cage.faces)
    n = 5
    g = torch.Generator().manual_seed(0)
    sp = Splats(
        means=torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.4,
        quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=torch.float64), dim=-1),
        scales=torch.log(torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.05 + 0.01),
        opacities=torch.zeros(n, 1, dtype=torch.float64),
        features_dc=torch.zeros(n, 3, dtype=torch.float64),
        features_rest=torch.zeros(n, 15, 3, dtype=torch.float64),
    )
    out, num = fid.split_stretched(sp, cage, stretched, ratio=1.5)
    assert num == n and out.num == 2 * n  # the affine x3 stretch exceeds 1.5 along some axis of each
    a, b = out.index(torch.arange(0, n)), out.index(torch.arange(n, 2 * n))
    assert torch.allclose(0.5 * (a.means + b.means), sp.means)

    def cov(s):
        r = quat_to_rotmat(torch.nn.functional.normalize(s.quats, dim=-1))
        return r @ torch.diag_embed(torch.exp(2 * s.scales)) @ r.transpose(1, 2)

    d = (a.means - sp.means)[..., None]
    mixture = 0.5 * (cov(a) + cov(b)) + d @ d.transpose(1, 2)
    assert torch.allclose(mixture, cov(sp), atol=1e-12)
    same, zero = fid.split_stretched(sp, cage, cage, ratio=1.5)
    assert zero == 0 and same.num == n
    far = sp.replace(means=sp.means + 10.0 * (torch.arange(n)[:, None] == 0))  # the first one far away
    kept, dropped = fid.drop_outside(far, cage)
    assert dropped == 1 and kept.num == n - 1 and torch.equal(kept.means, sp.means[1:])


def test_fidelity_reference_splats_render_where_the_mesh_is(renderer):
    """The CPU rasteriser (splatfacto's camera conventions) puts a mesh's surface splats on the mesh."""
    fid = _fidelity()
    mesh = fid.procedural_box(res=8)
    cams = fid.eval_cameras([mesh], 2, 40.0, 40)
    gt = renderer.render(mesh, cams)
    rgb, acc = fid.render_splats(fid.mesh_splats(mesh, 4000), cams, (0.0, 0.0, 0.0), torch.device("cpu"))
    cover = torch.from_numpy(gt[..., 3] > 0.5)
    assert float((acc > 0.5)[cover].float().mean()) > 0.95
    ys, xs = torch.meshgrid(torch.arange(40.0), torch.arange(40.0), indexing="ij")
    for a, b in zip(torch.from_numpy(gt[..., 3]), acc, strict=True):  # same silhouette centroid
        ca = torch.stack([(a * xs).sum(), (a * ys).sum()]) / a.sum()
        cb = torch.stack([(b * xs).sum(), (b * ys).sum()]) / b.sum()
        assert (ca - cb).abs().max() < 0.3, (ca, cb)
    m = fid.image_metrics(rgb, acc, gt, (0.0, 0.0, 0.0))
    assert m["psnr"] > 18 and 0 < m["ssim_object"] < 1
    assert fid.masked_ssim(rgb, rgb, cover).min() == pytest.approx(1.0)
    tex = fid.pattern_texture(64, cells=4)
    assert tex.shape == (64, 64, 4) and len(np.unique(tex[..., :3].reshape(-1, 3), axis=0)) > 8
