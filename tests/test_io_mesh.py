"""Cage mesh IO and the closed-manifold check (cagegs_ns.io.mesh)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import REPO

from cagegs_ns.io.mesh import (
    cage_is_closed_manifold,
    cage_signed_volume,
    check_cage,
    obj_text,
    read_cage,
    write_obj,
)
from cagegs_ns.types import Cage


def _icosphere(subdiv: int = 1) -> Cage:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv)
    return Cage(
        torch.from_numpy(np.asarray(m.vertices, dtype=np.float64)), torch.from_numpy(np.asarray(m.faces))
    )


def test_obj_round_trip_is_exact_and_keeps_order(tmp_path):
    cage = _icosphere(1)
    g = torch.Generator().manual_seed(0)
    perm = torch.randperm(cage.num_verts, generator=g)
    inv = torch.argsort(perm)
    verts = cage.verts[perm] + torch.rand(cage.num_verts, 3, generator=g, dtype=torch.float64) * 1e-9
    faces = inv[cage.faces]
    write_obj(tmp_path / "c.obj", verts, faces)
    back = read_cage(tmp_path / "c.obj")
    assert back.verts.dtype == torch.float64 and back.faces.dtype == torch.int64
    assert torch.equal(back.verts, verts)  # 17 significant digits: exact float64
    assert torch.equal(back.faces, faces)


def test_plain_obj_cages_read_as_trimesh_keeps_them_without_importing_it(tmp_path):
    """Our OBJ cages (and hand-written ones: an unused vertex, groups, one material) read exactly
    as trimesh's order-keeping load reads them, without importing trimesh; OBJ files with texture
    coordinates or normals still go through trimesh."""
    import subprocess
    import sys

    import trimesh

    from cagegs_ns.io.mesh import read_triangle_obj

    cage = _icosphere(2)
    write_obj(tmp_path / "ours.obj", cage.verts * 1.3 + 0.1, cage.faces)
    v = "v 0 0 0\nv 1 0 0\nv 9 9 9\nv 0 1 0\nv 0 0 1\n"
    (tmp_path / "hand.obj").write_text(
        "mtllib x.mtl\no cage\n" + v + "g a\nusemtl m\ns off\nf 1 2 4\nf 1 4 5\nf 1 5 2\nf 2 5 4\n"
    )
    (tmp_path / "uv.obj").write_text(
        v + "vt 0 0\nf 1/1 2/1 4/1\nf 1/1 4/1 5/1\nf 1/1 5/1 2/1\nf 2/1 5/1 4/1\n"
    )
    for name in ("ours", "hand"):
        path = tmp_path / f"{name}.obj"
        assert read_triangle_obj(path, positions_only=True) is not None
        mesh = trimesh.load(str(path), process=False, force="mesh", maintain_order=True)
        got = read_cage(path)
        assert torch.equal(got.verts, torch.from_numpy(np.asarray(mesh.vertices, dtype=np.float64))), name
        assert torch.equal(got.faces, torch.from_numpy(np.asarray(mesh.faces, dtype=np.int64))), name
    assert read_triangle_obj(tmp_path / "uv.obj", positions_only=True) is None
    assert read_triangle_obj(tmp_path / "uv.obj") is not None
    assert read_cage(tmp_path / "uv.obj").faces.shape == (4, 3)
    code = (
        "import sys; from cagegs_ns.io.mesh import read_cage; "
        f"read_cage({str(tmp_path / 'ours.obj')!r}); print('trimesh' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("ext", ["off", "ply", "stl", "glb"])
def test_read_cage_other_formats(tmp_path, ext):
    import trimesh

    cage = _icosphere(1)
    mesh = trimesh.Trimesh(cage.verts.numpy(), cage.faces.numpy(), process=False)
    mesh.export(tmp_path / f"c.{ext}")
    back = read_cage(tmp_path / f"c.{ext}")
    if ext == "stl":  # STL stores triangle soups: only the geometry survives
        assert back.faces.shape == cage.faces.shape
        return
    torch.testing.assert_close(back.verts, cage.verts, atol=1e-6, rtol=0)
    assert torch.equal(back.faces, cage.faces)


def test_read_shared_cages(shared_data):
    for name in ("neuralcage_sphere_V42_F80.off", "neuralcage_cage_tpose.ply"):
        cage = read_cage(shared_data / "cages" / name)
        ok, reason = cage_is_closed_manifold(cage)
        assert ok, (name, reason)
        assert cage_signed_volume(cage) > 0, name
    sphere = read_cage(shared_data / "cages" / "neuralcage_sphere_V42_F80.off")
    assert sphere.num_verts == 42 and sphere.faces.shape == (80, 3)


def test_read_cage_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_cage(tmp_path / "missing.obj")
    (tmp_path / "pts.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(ValueError, match="no triangle faces"):
        read_cage(tmp_path / "pts.obj")


def test_manifold_check_detects_problems():
    cage = _icosphere(1)
    assert cage_is_closed_manifold(cage) == (True, "ok")
    assert cage_signed_volume(cage) > 0
    flipped = Cage(cage.verts, cage.faces.flip(1))
    assert cage_is_closed_manifold(flipped)[0] and cage_signed_volume(flipped) < 0

    ok, reason = cage_is_closed_manifold(Cage(cage.verts, cage.faces[1:]))
    assert not ok and "not closed: 3 boundary edges" in reason
    one_flipped = cage.faces.clone()
    one_flipped[0] = one_flipped[0].flip(0)
    ok, reason = cage_is_closed_manifold(Cage(cage.verts, one_flipped))
    assert not ok and "inconsistent orientation" in reason
    extra_vert = Cage(torch.cat([cage.verts, torch.zeros(1, 3, dtype=torch.float64)]), cage.faces)
    ok, reason = cage_is_closed_manifold(extra_vert)
    assert not ok and "not used by any face" in reason
    degenerate = cage.faces.clone()
    degenerate[3, 1] = degenerate[3, 0]
    ok, reason = cage_is_closed_manifold(Cage(cage.verts, degenerate))
    assert not ok and "degenerate" in reason

    # two tetrahedra sharing one vertex: every edge has two faces, but vertex 0 has two fans
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    tet2 = np.array([[0, 5, 4], [0, 4, 6], [0, 6, 5], [4, 5, 6]])
    bowtie = Cage(torch.from_numpy(verts), torch.from_numpy(np.concatenate([tet, tet2])))
    ok, reason = cage_is_closed_manifold(bowtie)
    assert not ok and "non-manifold vertex 0" in reason
    assert cage_is_closed_manifold(Cage(torch.from_numpy(verts[:4]), torch.from_numpy(tet)))[0]


def test_obj_text_validates():
    with pytest.raises(ValueError, match=r"verts must have shape \[V, 3\]"):
        obj_text(np.zeros((3, 2)), np.zeros((1, 3), dtype=int))
    with pytest.raises(ValueError, match="face indices must be in"):
        obj_text(np.zeros((3, 3)), np.array([[0, 1, 3]]))


def test_check_cage_is_the_one_policy():
    cage = _icosphere(1)
    assert check_cage(cage, "c") is cage  # outward already: unchanged
    inward = Cage(cage.verts, cage.faces[:, [0, 2, 1]])
    fixed = check_cage(inward, "c")
    assert cage_signed_volume(fixed) == pytest.approx(cage_signed_volume(cage), rel=1e-12)
    with pytest.raises(ValueError, match="my cage is not a closed 2-manifold triangle mesh: not closed"):
        check_cage(Cage(cage.verts, cage.faces[:-1]), "my cage")
    flat = Cage(cage.verts * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64), cage.faces)
    with pytest.raises(ValueError, match="my cage has zero volume"):
        check_cage(flat, "my cage")


def test_read_cage_merges_vertices_on_request(tmp_path):
    import trimesh

    cage = _icosphere(1)
    soup = cage.verts[cage.faces.reshape(-1)].numpy()  # every triangle's corners apart, as STL stores them
    trimesh.Trimesh(soup, np.arange(len(soup)).reshape(-1, 3), process=False).export(tmp_path / "s.stl")
    assert read_cage(tmp_path / "s.stl").num_verts == len(soup)
    merged = read_cage(tmp_path / "s.stl", merge_vertices=True)
    assert merged.num_verts == cage.num_verts and cage_is_closed_manifold(merged)[0]


def test_closed_manifold_check_agrees_with_trimesh_and_also_checks_fans():
    """Where trimesh decides (watertight, consistent winding) ours agrees; it also rejects a vertex
    where two closed sheets touch, which trimesh calls watertight."""
    import trimesh

    box = trimesh.creation.box()
    ico = trimesh.creation.icosphere(subdivisions=1)
    flipped = ico.faces.copy()
    flipped[0] = flipped[0, ::-1]
    cases = {
        "box": (box.vertices, box.faces),
        "icosphere": (ico.vertices, ico.faces),
        "open": (box.vertices, box.faces[:-2]),
        "one face flipped": (ico.vertices, flipped),
        "two boxes apart": (
            np.concatenate([box.vertices, box.vertices + 3.0]),
            np.concatenate([box.faces, box.faces + len(box.vertices)]),
        ),
    }
    for name, (v, f) in cases.items():
        mesh = trimesh.Trimesh(v, f, process=False)
        ours, _ = cage_is_closed_manifold(Cage(torch.as_tensor(v, dtype=torch.float64), torch.as_tensor(f)))
        assert ours == (mesh.is_watertight and mesh.is_winding_consistent), name
    # Two tetrahedra sharing one vertex: every edge has two faces, but the vertex has two fans.
    tet_v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tet_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    v = np.concatenate([tet_v, -tet_v[1:]])
    f = np.concatenate([tet_f, np.where(tet_f == 0, 0, tet_f + 3)])
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    ok, why = cage_is_closed_manifold(Cage(torch.as_tensor(v), torch.as_tensor(f)))
    assert not ok and "more than one fan" in why
