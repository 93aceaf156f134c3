"""Target loading (detection by content, frames, protocol sampling, bad targets) and source sampling."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _subprocess import repo_env
from conftest import REPO
from torch import Tensor

from cagegs_ns import targets
from cagegs_ns.eval.mesh_splats import mesh_to_splats
from cagegs_ns.io.mesh import read_triangle_obj
from cagegs_ns.ops.chamfer import chamfer_distance, normalise_points
from cagegs_ns.targets import (
    TargetShape,
    apply_frame,
    detect_target,
    load_target,
    rotate_target_about_up,
    rotation_about_up,
    sample_source_points,
    search_yaw,
    split_sparse_samples,
    up_rotation,
    yaw_rotation,
)
from cagegs_ns.types import Splats

trimesh = pytest.importorskip("trimesh")


def _box_mesh(extents=(2.0, 1.0, 0.5), center=(0.0, 0.0, 0.0)):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def _write_point_ply(path: Path, pts: np.ndarray, normals: np.ndarray | None = None) -> Path:
    from plyfile import PlyData, PlyElement

    names = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if normals is not None:
        names += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    arr = np.empty(len(pts), dtype=names)
    arr["x"], arr["y"], arr["z"] = pts.T
    if normals is not None:
        arr["nx"], arr["ny"], arr["nz"] = normals.T
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    return path


def _write_gaussian_ply(path: Path, splats: Splats) -> Path:
    from cagegs_ns.io.ply import write_gaussian_ply

    write_gaussian_ply(path, splats)
    return path


# --------------------------------------------------------------------------------------------------
# detection by content
# --------------------------------------------------------------------------------------------------


def test_ply_mesh_point_cloud_and_gaussians_are_told_apart(tmp_path):
    mesh = _box_mesh()
    mesh_ply = tmp_path / "mesh.ply"
    mesh.export(mesh_ply)
    pts = np.random.default_rng(0).normal(size=(500, 3))
    cloud_ply = _write_point_ply(tmp_path / "cloud.ply", pts)
    gs_ply = _write_gaussian_ply(tmp_path / "gs.ply", mesh_to_splats(mesh.vertices, mesh.faces, num=800))

    assert detect_target(mesh_ply) == ("mesh", "ply")
    assert detect_target(cloud_ply) == ("points", "ply_points")
    assert detect_target(gs_ply) == ("gaussians", "gaussian_ply")

    t_mesh = load_target(mesh_ply, num_samples=1000)
    t_cloud = load_target(cloud_ply, num_samples=300)
    t_gs = load_target(gs_ply, num_samples=400)
    assert (t_mesh.kind, t_cloud.kind, t_gs.kind) == ("mesh", "points", "gaussians")
    assert t_mesh.points.shape == (1000, 3) and t_mesh.normals is not None
    assert t_cloud.points.shape == (300, 3) and t_cloud.normals is None
    assert t_gs.points.shape == (400, 3) and t_gs.points.dtype == torch.float64
    # Mesh samples lie on the box surface, with the box's face normals.
    p, n = t_mesh.points.numpy(), t_mesh.normals.numpy()
    on_face = np.isclose(np.abs(p), [1.0, 0.5, 0.25], atol=1e-9).any(1)
    assert on_face.all()
    assert np.allclose(np.abs(n).max(1), 1.0)


def test_wrong_extensions_are_detected_by_content(tmp_path):
    mesh = _box_mesh()
    obj_as_txt = tmp_path / "mesh.txt"
    obj_as_txt.write_text(trimesh.exchange.obj.export_obj(mesh))
    assert detect_target(obj_as_txt) == ("mesh", "obj")
    t = load_target(obj_as_txt, num_samples=500)
    assert t.kind == "mesh" and t.points.shape == (500, 3)

    off_as_dat = tmp_path / "mesh.dat"
    off_as_dat.write_text(trimesh.exchange.off.export_off(mesh))
    assert detect_target(off_as_dat) == ("mesh", "off")
    assert load_target(off_as_dat, num_samples=100).kind == "mesh"

    stl_as_bin = tmp_path / "mesh.bin"
    stl_as_bin.write_bytes(trimesh.exchange.stl.export_stl(mesh))
    assert detect_target(stl_as_bin) == ("mesh", "stl")
    assert load_target(stl_as_bin, num_samples=100).kind == "mesh"

    pts = np.random.default_rng(1).normal(size=(50, 3))
    npy_as_ply = tmp_path / "cloud.ply.npy"
    np.save(npy_as_ply, pts)
    cloud_no_ext = tmp_path / "cloud"
    np.savetxt(cloud_no_ext, pts)
    assert detect_target(npy_as_ply) == ("points", "npy")
    assert detect_target(cloud_no_ext) == ("points", "xyz")
    np.testing.assert_allclose(load_target(cloud_no_ext, num_samples=None).points.numpy(), pts, rtol=1e-15)

    verts_only_obj = tmp_path / "cloud.obj"
    verts_only_obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in pts))
    assert detect_target(verts_only_obj) == ("points", "obj_points")


def test_point_cloud_formats_and_forced_kinds(tmp_path):
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(200, 3))
    normals = rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    xyz = tmp_path / "cloud.xyz"
    np.savetxt(xyz, np.concatenate([pts, pts], 1), delimiter=",", header="x,y,z,r,g,b")
    ply = _write_point_ply(tmp_path / "cloud.ply", pts, normals)
    npy = tmp_path / "cloud.npy"
    np.save(npy, pts.astype(np.float32))
    for path in (xyz, npy):
        t = load_target(path, num_samples=None)
        np.testing.assert_allclose(t.points.numpy(), pts, rtol=1e-6, atol=1e-6)
    t = load_target(ply, num_samples=None)
    np.testing.assert_allclose(t.normals.numpy(), normals, atol=1e-6)
    # Subsampling without replacement, deterministic in the seed.
    a, b = load_target(npy, num_samples=50, seed=3), load_target(npy, num_samples=50, seed=3)
    assert torch.equal(a.points, b.points) and len(np.unique(a.points.numpy(), axis=0)) == 50
    # A mesh read as points uses its vertices; a point cloud cannot be read as a mesh.
    mesh_path = tmp_path / "box.obj"
    _box_mesh().export(mesh_path)
    assert load_target(mesh_path, target_type="points", num_samples=None).points.shape == (8, 3)
    with pytest.raises(ValueError, match="holds a point cloud .no faces., not a mesh"):
        load_target(npy, target_type="mesh")
    with pytest.raises(ValueError, match="not a Gaussian splat model"):
        load_target(mesh_path, target_type="gaussians")


def test_glb_scene_is_concatenated_with_node_transforms(tmp_path):
    a = _box_mesh(extents=(1, 1, 1))
    b = _box_mesh(extents=(1, 1, 1))
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", transform=trimesh.transformations.translation_matrix([-3, 0, 0]))
    scene.add_geometry(b, node_name="b", transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    path = tmp_path / "scene.glb"
    path.write_bytes(scene.export(file_type="glb"))
    assert detect_target(path) == ("mesh", "glb")
    pts = load_target(path, num_samples=2000).points.numpy()
    assert (pts[:, 0] < -2).sum() > 600 and (pts[:, 0] > 2).sum() > 600
    assert np.abs(pts[:, 0]).min() >= 2.5 - 1e-9


def test_gaussian_target_filters_opacity(tmp_path):
    mesh = _box_mesh()
    splats = mesh_to_splats(mesh.vertices, mesh.faces, num=600, opacity=0.9)
    opac = splats.opacities.clone()
    opac[:200] = -5.0  # sigmoid ~ 0.007: dropped
    means = splats.means.clone()
    means[:200] += 100.0  # far away: would show if kept
    path = _write_gaussian_ply(tmp_path / "gs.ply", splats.replace(opacities=opac, means=means))
    t = load_target(path, num_samples=None)
    assert t.points.shape == (400, 3) and float(t.points.abs().max()) < 2
    t_all = load_target(path, target_type="points", num_samples=None)
    assert t_all.points.shape == (600, 3)
    with pytest.raises(ValueError, match=r"no Gaussian has sigmoid\(opacity\) > 0.999"):
        load_target(path, min_opacity=0.999)


def test_splatfacto_config_target(example_run):
    t = load_target(example_run, num_samples=500)
    assert t.kind == "gaussians" and t.points.shape[1] == 3 and 0 < t.points.shape[0] <= 500
    t_dir = load_target(example_run.parent, num_samples=500)
    assert torch.equal(t.points, t_dir.points)


# --------------------------------------------------------------------------------------------------
# frames
# --------------------------------------------------------------------------------------------------


def test_up_yaw_and_transform_follow_the_protocol(tmp_path):
    pts = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0], [0.0, 0.0, 1.0]])
    path = tmp_path / "p.xyz"
    np.savetxt(path, pts)
    z_up = load_target(path, num_samples=None, up="z").points.numpy()
    np.testing.assert_allclose(z_up, np.stack([pts[:, 0], pts[:, 2], -pts[:, 1]], 1), atol=1e-15)
    th = math.radians(30.0)
    yawed = load_target(path, num_samples=None, yaw_deg=30.0).points.numpy()
    ref = np.stack(
        [
            pts[:, 0] * math.cos(th) + pts[:, 2] * math.sin(th),
            pts[:, 1],
            -pts[:, 0] * math.sin(th) + pts[:, 2] * math.cos(th),
        ],
        1,
    )
    np.testing.assert_allclose(yawed, ref, atol=1e-14)
    both = load_target(path, num_samples=None, up="z", yaw_deg=30.0).points.numpy()
    np.testing.assert_allclose(both, z_up @ yaw_rotation(30.0).T, atol=1e-14)
    m = np.eye(4)
    m[:3, :3] *= 2.0
    m[:3, 3] = [1.0, 2.0, 3.0]
    moved = load_target(path, num_samples=None, up="z", yaw_deg=30.0, transform=m).points.numpy()
    np.testing.assert_allclose(moved, 2.0 * both + [1.0, 2.0, 3.0], atol=1e-13)
    moved_t = load_target(path, num_samples=None, up="z", yaw_deg=30.0, transform=torch.tensor(m)).points
    np.testing.assert_allclose(moved_t.numpy(), moved, atol=0)


@pytest.mark.parametrize("up", ["x", "-x", "y", "-y", "z", "-z", "+z", None])
def test_up_rotations_are_proper_and_send_up_to_y(up):
    r = up_rotation(up)
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    if up is not None:
        axis = np.zeros(3)
        axis["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
        np.testing.assert_allclose(r @ axis, [0.0, 1.0, 0.0], atol=1e-15)


def test_normals_follow_a_non_uniform_transform():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    tangent = pts[1] - pts[0]
    normal = np.array([[1.0, -1.0, 0.0]]) / math.sqrt(2.0)
    m = np.diag([3.0, 1.0, 1.0, 1.0])
    out, n = apply_frame(pts, normal, up="z", yaw_deg=45.0, transform=m)
    assert abs(float(np.dot(out[1] - out[0], n[0]))) < 1e-12 and np.isclose(np.linalg.norm(n[0]), 1.0)
    assert np.linalg.norm(tangent) > 0


def _protocol_identity_chamfer(shared: Path, pair: dict) -> tuple[TargetShape, float]:
    """The source's protocol samples (seed 0) and their Chamfer distance to the target's (seed 1)."""
    src = load_target(shared / pair["source"], num_samples=20000, seed=0, up=pair["source_up"])
    tgt = load_target(
        shared / pair["target"],
        num_samples=20000,
        seed=1,
        up=pair["target_up"],
        yaw_deg=pair["target_yaw_deg"],
    )
    cd = chamfer_distance(
        normalise_points(src.points, "diagonal")[0], normalise_points(tgt.points, "diagonal")[0]
    )
    return src, float(cd)


def test_mesh_targets_reproduce_the_protocol_baseline(shared_data):
    """pairs.json's identity baseline for a pair with a z-up target and a yaw, from load_target."""
    pairs = json.loads((shared_data / "pairs.json").read_text())["pairs"]
    pair = next(p for p in pairs if p["target_up"] == "z")
    _, cd = _protocol_identity_chamfer(shared_data, pair)
    assert round(cd, 5) == pair["cd_identity_baseline"]


def test_gaussian_source_reproduces_the_protocol_baseline(shared_data):
    pairs = json.loads((shared_data / "pairs.json").read_text())["pairs"]
    pair = next(p for p in pairs if p["source"].endswith(".ply"))
    src, cd = _protocol_identity_chamfer(shared_data, pair)
    assert src.kind == "gaussians"
    assert round(cd, 5) == pair["cd_identity_baseline"]


# --------------------------------------------------------------------------------------------------
# OBJ targets without trimesh
# --------------------------------------------------------------------------------------------------


def _trimesh_samples(path: Path, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(str(path))
    if isinstance(mesh, trimesh.Scene):
        mesh = mesh.to_mesh()
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return apply_frame(points, mesh.face_normals[face_index], None, 0.0, None)  # as load_target does


def _obj_variants(tmp: Path) -> dict[str, Path]:
    """The same bumpy closed mesh written as OBJ in the ways exporters write triangles."""
    mesh = trimesh.creation.icosphere(subdivisions=2)
    mesh.vertices *= 1.0 + 0.3 * np.sin(5.0 * mesh.vertices[:, :1])
    v, f = mesh.vertices, mesh.faces + 1
    vs = "".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
    out = {}

    def write(name: str, text: str) -> None:
        out[name] = tmp / f"{name}.obj"
        out[name].write_text(text)

    write("plain", vs + "".join(f"f {a} {b} {c}\n" for a, b, c in f))
    vt = "".join(f"vt {i / len(v):.6f} 0.5\n" for i in range(len(v)))
    vn = "".join("vn 0 0 1\n" for _ in range(len(v)))
    write(
        "uv_normals_groups",
        "# exported\nmtllib none.mtl\no body\n"
        + vs
        + vt
        + vn
        + "g part\nusemtl skin\ns 1\n"
        + "".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}\n" for a, b, c in f),
    )
    write("normals_only", vs + vn + "".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in f))
    write(
        "crlf_colours",
        "".join(f"v {a:.9g} {b:.9g} {c:.9g} 0.5 0.5 0.5\r\n" for a, b, c in v)
        + "".join(f"f {a} {b} {c}\r\n" for a, b, c in f),
    )
    return out


def test_plain_obj_targets_sample_as_trimesh_does_without_importing_it(tmp_path):
    """Triangle OBJ files (with uv, normals, groups, one material, CRLF, vertex colours) are read
    with numpy; their samples and normals are bitwise trimesh's, and trimesh is never imported."""
    import subprocess
    import sys

    variants = _obj_variants(tmp_path)
    for name, path in variants.items():
        assert read_triangle_obj(path) is not None, name
        got = load_target(path, num_samples=5000, seed=3)
        want_points, want_normals = _trimesh_samples(path, 5000, 3)
        assert np.array_equal(got.points.numpy(), want_points), name
        assert np.array_equal(got.normals.numpy(), want_normals), name
    code = (
        "import sys; from cagegs_ns.targets import load_target; "
        f"load_target({str(variants['uv_normals_groups'])!r}, num_samples=1000); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'trimesh'))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_obj_files_only_trimesh_reads_the_same_way_go_to_trimesh(tmp_path):
    """Quads, relative indices, several materials, continuations, a NaN corner: read by trimesh,
    with the samples trimesh gives."""
    v = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n"
    cases = {
        "quads": v + "f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 2 3 7 6\nf 3 4 8 7\nf 4 1 5 8\n",
        "relative": v + "f -8 -5 -6\nf -4 -3 -2\nf 1 2 6\n",
        "two_materials": v + "usemtl a\nf 1 2 3\nusemtl b\nf 5 6 7\nf 1 5 8\n",
        "faces_before_material": v + "f 1 2 3\nusemtl b\nf 5 6 7\n",
        "continued": v + "f 1 2 \\\n 3\nf 5 6 7\n",
        "nan_corner": v + "v nan 0 0\nf 1 2 3\nf 5 6 7\nf 9 1 2\n",
    }
    for name, text in cases.items():
        path = tmp_path / f"{name}.obj"
        path.write_text(text)
        assert read_triangle_obj(path) is None, name
        got = load_target(path, num_samples=2000, seed=1)
        want_points, want_normals = _trimesh_samples(path, 2000, 1)
        assert np.array_equal(got.points.numpy(), want_points), name
        assert np.array_equal(got.normals.numpy(), want_normals), name


def test_real_obj_meshes_sample_bitwise_as_trimesh(shared_data):
    paths = sorted((shared_data / "meshes").glob("*/*.obj"))
    fast = [p for p in paths if read_triangle_obj(p) is not None]
    assert len(fast) >= len(paths) // 2
    for path in fast:
        got = load_target(path, num_samples=20000, seed=0)
        want_points, want_normals = _trimesh_samples(path, 20000, 0)
        assert np.array_equal(got.points.numpy(), want_points), path.name
        assert np.array_equal(got.normals.numpy(), want_normals), path.name


# --------------------------------------------------------------------------------------------------
# bad targets
# --------------------------------------------------------------------------------------------------


def _bad_cases(tmp: Path) -> list[tuple[Path, str, dict]]:
    cases = []
    cases.append((tmp / "missing.obj", r"target file not found: .*missing\.obj", {}))
    (tmp / "empty.ply").write_bytes(b"")
    cases.append((tmp / "empty.ply", r"target file is empty", {}))
    nan_pts = np.random.default_rng(0).normal(size=(20, 3))
    nan_pts[3, 1] = np.nan
    np.save(tmp / "nan.npy", nan_pts)
    cases.append((tmp / "nan.npy", r"1 of 20 points have NaN or infinite coordinates", {}))
    np.savetxt(tmp / "one.xyz", np.array([[1.0, 2.0, 3.0]]))
    cases.append((tmp / "one.xyz", r"only one point", {}))
    np.save(tmp / "same.npy", np.ones((30, 3)))
    cases.append((tmp / "same.npy", r"all points are equal", {}))
    flat = trimesh.Trimesh(
        vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], faces=[[0, 1, 2], [1, 2, 3]], process=False
    )
    (tmp / "zero_area.obj").write_text(trimesh.exchange.obj.export_obj(flat))
    cases.append((tmp / "zero_area.obj", r"zero surface area", {}))
    (tmp / "garbage.bin").write_bytes(bytes(range(256)) * 4)
    cases.append((tmp / "garbage.bin", r"cannot tell what .* holds", {}))
    (tmp / "words.txt").write_text("hello world\nthis is not a shape\n")
    cases.append((tmp / "words.txt", r"cannot tell what .* holds", {}))
    np.save(tmp / "flat2d.npy", np.zeros((10, 2)))
    cases.append((tmp / "flat2d.npy", r"must have shape \[P, >=3\]", {}))
    (tmp / "ok.xyz").write_text("0 0 0\n1 1 1\n")
    cases.append((tmp / "ok.xyz", r"up must be one of", {"up": "w"}))
    cases.append((tmp / "ok.xyz", r"transform must be a 4x4 matrix", {"transform": np.eye(3)}))
    cases.append((tmp / "ok.xyz", r"transform is singular", {"transform": np.diag([1.0, 0.0, 1.0, 1.0])}))
    cases.append((tmp / "ok.xyz", r"target_type must be", {"target_type": "image"}))
    cases.append((tmp, r"holds no config.yml", {}))
    return cases


def test_bad_targets_raise_clear_value_errors(tmp_path):
    for path, message, kwargs in _bad_cases(tmp_path):
        with pytest.raises(ValueError, match=message):
            load_target(path, num_samples=100, **kwargs)


def test_bad_target_errors_come_before_sampling(tmp_path, monkeypatch):
    """A zero-area mesh is rejected without calling the surface sampler."""
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=[[0, 1, 2]], process=False)
    path = tmp_path / "zero.obj"
    path.write_text(trimesh.exchange.obj.export_obj(flat))

    def boom(*args, **kwargs):
        raise AssertionError("sampled a degenerate mesh")

    monkeypatch.setattr(trimesh.sample, "sample_surface", boom)
    monkeypatch.setattr(targets, "sample_surface", boom)
    with pytest.raises(ValueError, match="zero surface area"):
        load_target(path, num_samples=10**7)


# --------------------------------------------------------------------------------------------------
# source sampling
# --------------------------------------------------------------------------------------------------


def _two_cluster_splats(n_hi: int = 3000, n_lo: int = 3000) -> Splats:
    rng = np.random.default_rng(0)
    means = np.concatenate([rng.normal(size=(n_hi, 3)), rng.normal(size=(n_lo, 3)) + [10.0, 0, 0]])
    n = n_hi + n_lo
    opac = np.concatenate([np.full(n_hi, math.log(0.9 / 0.1)), np.full(n_lo, math.log(0.1 / 0.9))])
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return Splats(
        means=t(means),
        quats=t(np.tile([1.0, 0, 0, 0], (n, 1))),
        scales=t(np.full((n, 3), -3.0)),
        opacities=t(opac[:, None]),
        features_dc=t(np.zeros((n, 3))),
        features_rest=torch.zeros(n, 0, 3),
    )


def test_source_sampling_is_opacity_weighted_and_deterministic():
    splats = _two_cluster_splats()
    pts = sample_source_points(splats, 1000, seed=0)
    assert pts.shape == (1000, 3) and pts.dtype == torch.float64
    frac_hi = float((pts[:, 0] < 5).to(torch.float64).mean())
    # Without replacement the expected share is a little below 0.9 / (0.9 + 0.1); well above 1/2.
    assert 0.8 < frac_hi < 0.95
    assert torch.equal(pts, sample_source_points(splats, 1000, seed=0))
    assert not torch.equal(pts, sample_source_points(splats, 1000, seed=1))
    assert len(torch.unique(pts, dim=0)) == 1000  # no duplicates
    assert sample_source_points(splats, 10**6).shape == (6000, 3)  # all of them when asked for more


def test_source_sampling_crop_box_and_non_finite():
    splats = _two_cluster_splats()
    means = splats.means.clone()
    means[:10] = float("nan")
    splats = splats.replace(means=means)
    pts = sample_source_points(splats, 10**6, crop_box=([5.0, -100, -100], [100.0, 100, 100]))
    assert pts.shape == (3000, 3) and bool((pts[:, 0] > 5).all())
    pts = sample_source_points(splats, 10**6, crop_box=torch.tensor([[-100.0, -100, -100], [5.0, 100, 100]]))
    assert pts.shape == (2990, 3) and bool(torch.isfinite(pts).all())
    with pytest.raises(ValueError, match="no source Gaussian lies inside the crop box"):
        sample_source_points(splats, 100, crop_box=([50.0, 50, 50], [60.0, 60, 60]))
    # the six numbers of --crop-box select the same Gaussians
    six = sample_source_points(splats, 10**6, crop_box=(5.0, -100, -100, 100.0, 100, 100))
    assert torch.equal(
        six, sample_source_points(splats, 10**6, crop_box=([5.0, -100, -100], [100.0, 100, 100]))
    )
    with pytest.raises(ValueError, match="crop_box min .* exceeds max"):
        sample_source_points(splats, 100, crop_box=([1.0, 1, 1], [0.0, 0, 0]))
    all_nan = splats.replace(means=torch.full_like(means, float("nan")))
    with pytest.raises(ValueError, match="no Gaussian with finite mean"):
        sample_source_points(all_nan, 100)
    same = splats.replace(means=torch.ones_like(means))
    with pytest.raises(ValueError, match="all points are equal"):
        sample_source_points(same, 100)


def test_target_shape_is_a_dataclass_of_tensors(tmp_path):
    np.save(tmp_path / "p.npy", np.random.default_rng(0).normal(size=(10, 3)))
    t = load_target(tmp_path / "p.npy")
    assert isinstance(t, TargetShape) and t.path == tmp_path / "p.npy" and t.kind == "points"


def test_mesh_to_splats_helper_lays_flat_gaussians_in_the_faces():
    mesh = _box_mesh(extents=(2.0, 1.0, 0.5))
    splats = mesh_to_splats(mesh.vertices, mesh.faces, num=500, seed=0, sh_degree=2)
    assert splats.num == 500 and splats.sh_degree == 2
    q = splats.normalized_quats().double()
    w, x, y, z = q.unbind(1)
    # Third column of the rotation matrix (wxyz convention): the Gaussian's thinnest axis.
    axis = torch.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)
    _, face_idx = trimesh.sample.sample_surface(mesh, 500, seed=0)
    normals = torch.from_numpy(np.asarray(mesh.face_normals[face_idx]))
    torch.testing.assert_close(
        (axis * normals).sum(1).abs(), torch.ones(500, dtype=torch.float64), atol=1e-5, rtol=0
    )
    s = splats.scales.exp()
    assert bool((s[:, 2] < 0.1 * s[:, 0]).all())
    pts, _ = trimesh.sample.sample_surface(mesh, 500, seed=0)
    np.testing.assert_allclose(splats.means.numpy(), pts, atol=1e-6)


def _l_shape(num: int = 6000, seed: int = 0) -> Tensor:
    """An asymmetric L of two boxes (no quarter-turn symmetry about any axis)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(num // 2, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 0.4, 0.5])
    b = torch.rand(num // 2, 3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 1.0, 1.6])
    return torch.cat([a, b])


@pytest.mark.parametrize("up", ["y", "z"])
@pytest.mark.parametrize("turn", [0.0, 90.0, 180.0, 270.0])
def test_yaw_search_undoes_a_quarter_turn_about_the_up_axis(up, turn):
    src = _l_shape()
    turned = src @ torch.from_numpy(rotation_about_up(turn, up)).T + torch.tensor([3.0, -1.0, 2.0])
    yaw, scores = search_yaw(src, turned, up=up)
    assert sorted(scores) == [0.0, 90.0, 180.0, 270.0]
    assert yaw == (360.0 - turn) % 360.0
    back = rotate_target_about_up(
        TargetShape(points=turned, normals=None, kind="points", path=Path("x")), yaw, up=up
    ).points
    a = normalise_points(src, mode="diagonal")[0]
    b = normalise_points(back, mode="diagonal")[0]
    assert float(chamfer_distance(a, b)) < 1e-3 * min(v for k, v in scores.items() if k != yaw)


def test_rotation_about_up_turns_about_that_axis_only():
    for up, axis in (("y", 1), ("z", 2), ("x", 0)):
        rot = rotation_about_up(90.0, up)
        e = np.zeros(3)
        e[axis] = 1.0
        assert np.allclose(rot @ e, e)
        assert np.allclose(rot @ rot.T, np.eye(3)) and np.isclose(np.linalg.det(rot), 1.0)
        assert not np.allclose(rot, np.eye(3))


@pytest.mark.parametrize("index", [0, 5, 7, 8])
def test_yaw_search_on_real_pairs_finds_the_listed_yaw(shared_data, index):
    """Chair, car (270), mug (90, z-up source) and cow (270) of pairs.json: the search, blind, lands
    on the listed turn. (Near-symmetric shapes, the square tables and the airplane, have no clear
    winner: there the search keeps the turn of lowest Chamfer, which need not be the listed one.)"""
    pair = json.loads((shared_data / "pairs.json").read_text())["pairs"][index]
    src = load_target(shared_data / pair["source"], num_samples=8000, seed=0, up=pair["source_up"]).points
    tgt = load_target(shared_data / pair["target"], num_samples=8000, seed=1, up=pair["target_up"]).points
    yaw, scores = search_yaw(src, tgt)
    assert yaw == float(pair["target_yaw_deg"]), scores


# ---------------------------------------------------------------------- scattered Gaussians


def _object_and_sheet(n_obj: int = 20000, n_sheet: int = 6000, seed: int = 0) -> tuple[Tensor, int]:
    """A box surface (the object) and a wide slab of scattered points above it (floaters)."""
    import trimesh

    rng = np.random.default_rng(seed)
    obj = trimesh.sample.sample_surface(trimesh.creation.box(extents=(0.3, 0.5, 0.3)), n_obj, seed=seed)[0]
    sheet = np.c_[
        rng.uniform(-1, 1, n_sheet), rng.uniform(-1.2, 1.2, n_sheet), rng.uniform(0.4, 0.9, n_sheet)
    ]
    return torch.tensor(np.r_[obj, sheet]), n_obj


def test_split_sparse_samples_finds_the_object_among_floaters():
    pts, n_obj = _object_and_sheet()
    split = split_sparse_samples(pts)
    assert split.split and split.dense[:n_obj].all() and not split.dense[n_obj:].any()
    assert split.sparse_fraction == pytest.approx(6000 / 26000)
    assert split.spacing_sparse > 6 * split.spacing_dense
    lo, hi = np.array(split.bbox_dense[0]), np.array(split.bbox_dense[1])
    assert np.allclose(hi - lo, [0.3, 0.5, 0.3], atol=0.01)


def test_kth_neighbour_distance_without_the_tree_is_the_trees(monkeypatch):
    """The exhaustive search (what a GPU runs, without importing scipy) gives the k-d tree's
    spacings, and the same split of the object from its floaters."""
    from cagegs_ns.ops import chamfer
    from cagegs_ns.targets import kth_neighbour_distance

    monkeypatch.setattr(chamfer, "KD_TREE_MIN_PAIRS", float("inf"))  # no tree inside knn_indices either
    pts, n_obj = _object_and_sheet()
    pts = torch.cat([pts, pts[:50]])  # duplicated points: a distance of 0 among the neighbours
    tree, exhaustive = kth_neighbour_distance(pts, 8, tree=True), kth_neighbour_distance(pts, 8, tree=False)
    np.testing.assert_allclose(exhaustive, tree, rtol=1e-12, atol=1e-15)
    code = """
import sys, torch
from cagegs_ns.ops import chamfer
from cagegs_ns.targets import kth_neighbour_distance
chamfer.KD_TREE_MIN_PAIRS = float("inf")
kth_neighbour_distance(torch.rand(2000, 3, dtype=torch.float64), 8, tree=False)
print("scipy.spatial" in sys.modules)
"""
    env = repo_env()
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split()[-1] == "False"


@pytest.mark.parametrize("case", ["box", "graded", "scene"])
def test_split_sparse_samples_leaves_objects_whole(case):
    """Uniform surfaces, a surface whose density varies 8x (large flat Gaussians beside fine detail)
    and a mostly sparse scene are not split."""
    import trimesh

    rng = np.random.default_rng(1)
    if case == "box":
        pts = trimesh.sample.sample_surface(trimesh.creation.box(extents=(1.0, 0.6, 0.4)), 20000, seed=1)[0]
    elif case == "graded":
        pts = trimesh.sample.sample_surface(trimesh.creation.icosphere(subdivisions=3), 40000, seed=1)[0]
        keep = (pts[:, 0] > 0) | (rng.random(len(pts)) < 1 / 8)
        pts = pts[keep]
    else:
        pts, _ = _object_and_sheet(n_obj=3000, n_sheet=20000)
        pts = pts.numpy()
    split = split_sparse_samples(torch.tensor(pts))
    assert not split.split and split.dense.all()
