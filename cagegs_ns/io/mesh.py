"""Cage meshes: OBJ writing, reading any trimesh format, and a closed-2-manifold check.

Conventions: Cage verts [V, 3] float64, faces [F, 3] int64, counter-clockwise seen from outside.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.io.atomic import atomic_write_text
from cagegs_ns.types import Cage


def _as_numpy(a: Tensor | np.ndarray, dtype) -> np.ndarray:
    if isinstance(a, Tensor):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=dtype)


def obj_text(verts: Tensor | np.ndarray, faces: Tensor | np.ndarray, header: str | None = None) -> str:
    """Wavefront OBJ text of a triangle mesh, vertices with 17 significant digits (float64 round trip).

    Args:
        verts: [V, 3] positions.
        faces: [F, 3] 0-based vertex indices.
        header: optional comment line(s) written first.
    """
    v = _as_numpy(verts, np.float64)
    f = _as_numpy(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape [V, 3], got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must be in [0, {len(v) - 1}], got [{f.min()}, {f.max()}]")
    buf = io.StringIO()
    if header:
        for line in header.splitlines():
            buf.write(f"# {line}\n")
    np.savetxt(buf, v, fmt="v %.17g %.17g %.17g")
    np.savetxt(buf, f + 1, fmt="f %d %d %d")
    return buf.getvalue()


def write_obj(path: str | os.PathLike, verts: Tensor | np.ndarray, faces: Tensor | np.ndarray) -> Path:
    """Write a triangle mesh as OBJ, atomically, keeping vertex order and full float64 precision.

    Args:
        path: output .obj path (its folder must exist).
        verts: [V, 3] positions.
        faces: [F, 3] 0-based vertex indices.

    Returns:
        The path written.
    """
    return atomic_write_text(path, obj_text(verts, faces, header="written by cagegs_ns"))


def read_triangle_obj(
    path: str | os.PathLike, positions_only: bool = False
) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and faces of a plain triangle OBJ file, read with numpy alone (no trimesh import).

    Reads ``v`` and ``f`` lines (``f a/b/c ...``: the position index); normals, texture coordinates,
    groups, smoothing and a single material are skipped. For everything else the file is left to
    trimesh and None is returned: polygons other than triangles (trimesh's triangulation decides
    their order), relative (negative) indices, several materials or faces before the material
    (trimesh regroups those), line continuations, other statements, non-finite coordinates or
    indices out of range. When it returns arrays, their triangles are the ones
    ``trimesh.load(path)`` gives, in the same order.

    Args:
        path: the OBJ file.
        positions_only: also leave files with texture coordinates or normals to trimesh (which
            may then split vertices), so that the vertices returned are the file's, in its order,
            as ``trimesh.load(path, process=False, maintain_order=True)`` keeps them.

    Returns:
        (verts [V, 3] float64 as written, faces [F, 3] int64 0-based), or None.
    """
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError):
        return None
    verts: list[str] = []
    faces: list[str] = []
    materials = 0
    for line in text.splitlines():
        if line.rstrip().endswith("\\"):
            return None
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        key = parts[0]
        if key == "v":
            if len(parts) < 4:
                return None
            verts.extend(parts[1:4])
        elif key == "f":
            if len(parts) != 4:
                return None
            faces.extend(p.split("/", 1)[0] for p in parts[1:])
        elif key == "usemtl":
            materials += 1
            if materials > 1 or faces:
                return None
        elif key in ("vn", "vt"):
            if positions_only:
                return None
        elif key not in ("o", "g", "s", "mtllib"):
            return None
    if not verts or not faces:
        return None
    try:
        v = np.array(verts, dtype=np.float64).reshape(-1, 3)
        f = np.array(faces, dtype=np.int64).reshape(-1, 3) - 1
    except ValueError:
        return None
    if f.min() < 0 or f.max() >= len(v) or not np.isfinite(v[np.unique(f)]).all():
        return None
    return v, f


def read_cage(path: str | os.PathLike, merge_vertices: bool = False) -> Cage:
    """Read a triangle cage from any format trimesh reads (.obj .off .ply .stl .glb ...).

    Loaded with `process=False` (and `maintain_order=True` for OBJ), so vertices keep the file's order
    and are not merged: a source cage and its edited copy keep their correspondence. Polygons are
    triangulated by trimesh; multi-mesh scenes are concatenated. A plain triangle OBJ (as
    :func:`write_obj` writes) is read without importing trimesh (:func:`read_triangle_obj`).

    Args:
        path: mesh file.
        merge_vertices: merge coincident vertices (trimesh's ``process=True``), for formats such as
            STL that store every triangle's corners apart. The file's vertex order is then lost.

    Returns:
        Cage with verts [V, 3] float64 and faces [F, 3] int64.

    Raises:
        ValueError: if the file holds no triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"cage file {path} does not exist")
    keep_obj_order = path.suffix.lower() == ".obj" and not merge_vertices
    if keep_obj_order:
        read = read_triangle_obj(path, positions_only=True)
        if read is not None:
            return Cage(torch.from_numpy(read[0]), torch.from_numpy(read[1]))
    import trimesh

    kwargs = {"maintain_order": True} if keep_obj_order else {}
    try:
        mesh = trimesh.load(str(path), process=merge_vertices, force="mesh", **kwargs)
    except Exception as e:
        raise ValueError(f"{path}: cannot read a mesh ({e})") from e
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    verts = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if faces.ndim != 2 or len(faces) == 0:
        raise ValueError(f"{path}: no triangle faces (a cage must be a closed triangle mesh)")
    return Cage(torch.from_numpy(verts.copy()), torch.from_numpy(faces.copy()))


def cage_signed_volume(cage: Cage) -> float:
    """Signed enclosed volume of a closed cage (> 0 for outward winding), as a Python float."""
    v = cage.verts.detach().cpu().double()
    tri = v[cage.faces.cpu()]  # [F, 3, 3]
    return float(torch.einsum("fi,fi->f", tri[:, 0], torch.linalg.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def cage_is_closed_manifold(cage: Cage) -> tuple[bool, str]:
    """Check that a cage is a closed, consistently oriented 2-manifold triangle mesh.

    Checked in order: indices in range, no degenerate face (repeated vertex), no duplicate face,
    every vertex used, every edge shared by exactly two faces, consistent orientation (each directed
    edge used once), and every vertex's faces forming one fan (no two sheets touching at a vertex).
    Winding direction is not checked here; see `cage_signed_volume` (both together:
    :func:`check_cage`).

    Args:
        cage: the cage.

    Returns:
        (ok, reason): reason is "ok" or a sentence naming the first problem found.
    """
    f = cage.faces.detach().cpu().numpy().astype(np.int64)
    nv = cage.num_verts
    if len(f) == 0:
        return False, "cage has no faces"
    if f.min() < 0 or f.max() >= nv:
        return False, f"face indices out of range [0, {nv - 1}]"
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if degenerate.any():
        return (
            False,
            f"{int(degenerate.sum())} degenerate faces (repeated vertex), e.g. face {int(np.argmax(degenerate))}",
        )
    _, counts = np.unique(np.sort(f, axis=1), axis=0, return_counts=True)
    if (counts > 1).any():
        return False, f"{int((counts > 1).sum())} duplicated faces"
    unused = np.setdiff1d(np.arange(nv), f.ravel())
    if len(unused):
        return False, f"{len(unused)} vertices not used by any face, e.g. vertex {int(unused[0])}"
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # [3F, 2]
    undirected = np.sort(directed, axis=1)
    edges, ecount = np.unique(undirected, axis=0, return_counts=True)
    if (ecount == 1).any():
        e = edges[np.argmax(ecount == 1)]
        return False, f"not closed: {int((ecount == 1).sum())} boundary edges, e.g. ({e[0]}, {e[1]})"
    if (ecount > 2).any():
        e = edges[np.argmax(ecount > 2)]
        return (
            False,
            f"non-manifold: {int((ecount > 2).sum())} edges shared by more than two faces, e.g. ({e[0]}, {e[1]})",
        )
    _, dcount = np.unique(directed, axis=0, return_counts=True)
    if (dcount > 1).any():
        return False, "inconsistent orientation: neighbouring faces are wound in opposite directions"
    # One fan per vertex: around v, each face (v, a, b) links a -> b; the links must form one cycle.
    # Count the corners of each vertex and the length of the cycle through its first corner.
    corner_v = f.ravel()  # [3F] vertex of each corner
    nxt = np.roll(f, -1, axis=1).ravel()
    prv = np.roll(f, 1, axis=1).ravel()
    # map (v, a) -> b for corner (v, a=next, b=prev): walking a->b around v
    key = corner_v * nv + nxt
    order = np.argsort(key)
    sorted_key = key[order]
    degree = np.bincount(corner_v, minlength=nv)
    start = np.full(nv, -1, dtype=np.int64)
    start[corner_v[::-1]] = np.arange(len(corner_v))[::-1]  # first corner of each vertex
    cur = start.copy()
    steps = np.zeros(nv, dtype=np.int64)
    active = np.ones(nv, dtype=bool)
    for _ in range(int(degree.max())):
        b = prv[cur[active]]
        pos = np.searchsorted(sorted_key, corner_v[cur[active]] * nv + b)
        cur[active] = order[pos]
        steps[active] += 1
        active[active] = cur[active] != start[active]
        if not active.any():
            break
    bad = np.nonzero(steps != degree)[0]
    if len(bad):
        return False, f"non-manifold vertex {int(bad[0])}: its faces form more than one fan"
    return True, "ok"


def check_cage(cage: Cage, what: str) -> Cage:
    """The package's one cage-validity policy: a closed, consistently wound 2-manifold of non-zero
    volume, returned wound outward (faces flipped when the file winds it inward).

    Args:
        cage: the cage.
        what: how to name the cage in messages (e.g. ``"cage template cage.obj"``).

    Returns:
        The cage, wound outward (a new Cage when its faces were flipped).

    Raises:
        ValueError: "<what> is not a closed 2-manifold triangle mesh: <reason>", or "<what> has zero
            volume".
    """
    ok, why = cage_is_closed_manifold(cage)
    if not ok:
        raise ValueError(f"{what} is not a closed 2-manifold triangle mesh: {why}")
    volume = cage_signed_volume(cage)
    if abs(volume) < 1e-12 * float(cage.verts.detach().abs().amax()) ** 3:
        raise ValueError(f"{what} has zero volume")
    return cage if volume > 0 else Cage(cage.verts, cage.faces[:, [0, 2, 1]])
