"""Textured meshes as exact ground truth: loading, crack-free refinement, and an OpenGL renderer.

The renderer draws the mesh **unlit**: each pixel is the texture (times the vertex/material colour)
at the visible surface point, so appearance moves with the surface and nothing depends on light or
view. That is what a deformation should carry along exactly, and what splats can represent.

Refinement splits every edge longer than a threshold at its midpoint, face by face according to
how many of its edges were split (1 → 2, 2 → 3, 3 → 4 triangles); shared edges are split once, so
the result has no T-junctions and stays watertight wherever the input was. A smooth deformation
applied to the vertices of the refined mesh then bends large flat triangles too.

Rendering uses moderngl (optional dependency; ``pip install moderngl``) with a headless EGL context
(NVIDIA's EGL on the GPU machine, Mesa's llvmpipe on a CPU). Output images are premultiplied RGBA
floats: RGB over black and coverage alpha, supersampled ``ssaa``² times (box filter).

Conventions: V vertices, F faces of one part; cameras as in :mod:`cagegs_ns.cameras`; UVs
with v up (OBJ style, what trimesh returns for OBJ and glTF alike).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cagegs_ns.cameras import CameraSet, gl_projection
from cagegs_ns.errors import CageGSError


@dataclass
class MeshPart:
    """One drawable part: triangles with per-vertex colour and, optionally, a texture.

    Attributes:
        verts: [V, 3] float64 positions.
        faces: [F, 3] int64 vertex indices.
        colors: [V, 4] float32 RGBA multipliers in [0, 1].
        uv: [V, 2] float32 texture coordinates (v up), or None.
        texture: [H, W, 4] uint8 RGBA image (first row = top), or None.
    """

    verts: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.verts = np.asarray(self.verts, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        v = len(self.verts)
        if self.verts.ndim != 2 or self.verts.shape[1] != 3:
            raise ValueError(f"verts must have shape [V, 3], got {self.verts.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= v):
            raise ValueError(f"face indices must be in [0, {v - 1}]")
        self.colors = np.asarray(self.colors, dtype=np.float32)
        if self.colors.shape != (v, 4):
            raise ValueError(f"colors must have shape ({v}, 4), got {self.colors.shape}")
        if (self.uv is None) != (self.texture is None):
            raise ValueError("give both uv and texture, or neither")
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float32)
            if self.uv.shape != (v, 2):
                raise ValueError(f"uv must have shape ({v}, 2), got {self.uv.shape}")
            self.texture = np.ascontiguousarray(self.texture, dtype=np.uint8)
            if self.texture.ndim != 3 or self.texture.shape[2] != 4:
                raise ValueError(f"texture must be [H, W, 4] uint8, got {self.texture.shape}")


@dataclass
class TexturedMesh:
    """A list of parts in one world frame."""

    parts: list[MeshPart] = field(default_factory=list)

    @property
    def num_verts(self) -> int:
        return sum(len(p.verts) for p in self.parts)

    @property
    def num_faces(self) -> int:
        return sum(len(p.faces) for p in self.parts)

    def all_verts(self) -> np.ndarray:
        """[ΣV, 3] vertices of every part, concatenated in part order."""
        return np.concatenate([p.verts for p in self.parts]) if self.parts else np.zeros((0, 3))

    def bounds(self) -> np.ndarray:
        """[2, 3] bounding box (min, max)."""
        v = self.all_verts()
        if len(v) == 0:
            raise ValueError("empty mesh has no bounds")
        return np.stack([v.min(0), v.max(0)])

    def with_verts(self, verts: np.ndarray) -> TexturedMesh:
        """The same mesh with the concatenated vertices replaced ([ΣV, 3], part order)."""
        verts = np.asarray(verts, dtype=np.float64)
        if verts.shape != (self.num_verts, 3):
            raise ValueError(f"verts must have shape ({self.num_verts}, 3), got {verts.shape}")
        out, start = [], 0
        for p in self.parts:
            out.append(replace(p, verts=verts[start : start + len(p.verts)]))
            start += len(p.verts)
        return TexturedMesh(out)

    def map_verts(self, fn: Callable[[np.ndarray], np.ndarray]) -> TexturedMesh:
        """Apply a point map [P, 3] -> [P, 3] to all vertices at once."""
        return self.with_verts(fn(self.all_verts()))


# --------------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------------


def _rgba_u8(image: Any) -> np.ndarray:
    from PIL import Image

    if isinstance(image, (str, os.PathLike)):
        image = Image.open(image)
    if isinstance(image, Image.Image):
        image = image.convert("RGBA")
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.stack([arr] * 3 + [np.full_like(arr, 255)], -1)
    if arr.shape[2] == 3:
        arr = np.concatenate([arr, np.full(arr.shape[:2] + (1,), 255, arr.dtype)], -1)
    if arr.dtype != np.uint8:
        arr = np.clip(
            np.asarray(arr, dtype=np.float64) * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255
        ).astype(np.uint8)
    return np.ascontiguousarray(arr)


def _factor(value: Any) -> np.ndarray:
    """A material colour (None, uint8 0..255 or float 0..1, RGB or RGBA) as float32 RGBA."""
    if value is None:
        return np.ones(4, dtype=np.float32)
    c = np.asarray(value, dtype=np.float64).reshape(-1)
    if np.issubdtype(np.asarray(value).dtype, np.integer) or c.max() > 1.0:
        c = c / 255.0
    if c.size == 3:
        c = np.concatenate([c, [1.0]])
    return c[:4].astype(np.float32)


def _part_from_trimesh(geom: Any, texture: np.ndarray | None) -> MeshPart:
    verts = np.asarray(geom.vertices, dtype=np.float64)
    faces = np.asarray(geom.faces, dtype=np.int64)
    n = len(verts)
    visual = getattr(geom, "visual", None)
    kind = getattr(visual, "kind", None)
    uv = getattr(visual, "uv", None) if kind == "texture" else None
    image, factor = None, None
    if kind == "texture":
        mat = getattr(visual, "material", None)
        image = getattr(mat, "baseColorTexture", None)
        if image is None:
            image = getattr(mat, "image", None)
        factor = getattr(mat, "baseColorFactor", None)
        if factor is None and image is None:
            factor = getattr(mat, "diffuse", None)
    if kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :4] / 255.0
    elif kind == "face":
        fc = np.asarray(visual.face_colors, dtype=np.float32)[:, :4] / 255.0
        colors = np.ones((n, 4), dtype=np.float32)
        colors[faces.reshape(-1)] = np.repeat(fc, 3, axis=0)
    else:
        colors = np.tile(_factor(factor), (n, 1))
    if uv is not None and len(uv) == n and (texture is not None or image is not None):
        tex = texture if texture is not None else _rgba_u8(image)
        return MeshPart(verts, faces, colors, np.asarray(uv, dtype=np.float32), tex)
    return MeshPart(verts, faces, colors)


def load_textured_mesh(path: str | os.PathLike, texture: str | os.PathLike | None = None) -> TexturedMesh:
    """Read a mesh with its colours and textures (glTF/GLB scenes with their node transforms, OBJ, PLY ...).

    Args:
        path: the mesh file.
        texture: an image to use for every part that has UVs (e.g. the mujoco mug's PNG, whose
            OBJ names no material file); by default each part's own material texture.

    Returns:
        The parts in the file's world frame (vertices not merged, file order kept).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} does not exist")
    tex = _rgba_u8(texture) if texture is not None else None
    kwargs = {"process": False}
    if path.suffix.lower() == ".obj":
        kwargs["maintain_order"] = True
    try:
        loaded = trimesh.load(str(path), **kwargs)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: cannot read a mesh ({e})") from e
    geoms = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    parts = [_part_from_trimesh(g, tex) for g in geoms if len(getattr(g, "faces", ())) > 0]
    if not parts:
        raise ValueError(f"{path}: no triangles")
    return TexturedMesh(parts)


# --------------------------------------------------------------------------------------------------
# refinement
# --------------------------------------------------------------------------------------------------


def _split_once(part: MeshPart, max_edge: float) -> tuple[MeshPart, bool]:
    f = part.faces
    nf = len(f)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # edge k of face i at k*F + i
    key = np.sort(edges, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    length = np.linalg.norm(part.verts[uniq[:, 0]] - part.verts[uniq[:, 1]], axis=1)
    split = length > max_edge
    if not split.any():
        return part, False
    nv = len(part.verts)
    mid = np.full(len(uniq), -1, dtype=np.int64)
    mid[split] = nv + np.arange(int(split.sum()))
    a, b = uniq[split, 0], uniq[split, 1]

    def extend(x: np.ndarray | None) -> np.ndarray | None:
        return (
            None
            if x is None
            else np.concatenate([x, (0.5 * (x[a].astype(np.float64) + x[b])).astype(x.dtype)])
        )

    m = mid[inv].reshape(3, nf).T  # [F, 3]: midpoint of edge (k, k+1), or -1
    s = m >= 0
    count = s.sum(1)
    # Rotate each face so that: one split edge is edge 0; two split edges are edges 0 and 1.
    first_split = np.argmax(s, axis=1)
    unsplit = np.argmin(s, axis=1)
    rot = np.where(count == 1, first_split, np.where(count == 2, (unsplit + 1) % 3, 0))
    idx = (np.arange(3)[None, :] + rot[:, None]) % 3
    fr = np.take_along_axis(f, idx, 1)
    mr = np.take_along_axis(m, idx, 1)
    v0, v1, v2 = fr[:, 0], fr[:, 1], fr[:, 2]
    m01, m12, m20 = mr[:, 0], mr[:, 1], mr[:, 2]
    out = [f[count == 0]]
    c = count == 1
    out += [np.stack([v0[c], m01[c], v2[c]], 1), np.stack([m01[c], v1[c], v2[c]], 1)]
    c = count == 2
    out += [
        np.stack([m01[c], v1[c], m12[c]], 1),
        np.stack([v0[c], m01[c], m12[c]], 1),
        np.stack([v0[c], m12[c], v2[c]], 1),
    ]
    c = count == 3
    out += [
        np.stack([v0[c], m01[c], m20[c]], 1),
        np.stack([v1[c], m12[c], m01[c]], 1),
        np.stack([v2[c], m20[c], m12[c]], 1),
        np.stack([m01[c], m12[c], m20[c]], 1),
    ]
    new = MeshPart(
        extend(part.verts),
        np.concatenate(out),
        extend(part.colors),
        extend(part.uv),
        part.texture,
    )
    return new, True


def refine_mesh(
    mesh: TexturedMesh, max_edge: float, max_faces: int = 4_000_000, max_rounds: int = 40
) -> TexturedMesh:
    """Split edges longer than ``max_edge`` (midpoints; no T-junctions) until none is left.

    Colours and UVs are interpolated linearly, which is exact within a triangle, so the refined
    mesh renders the same image as the input.

    Args:
        mesh: the mesh.
        max_edge: longest edge allowed, in world units.
        max_faces: stop refining (with the longest edges still too long) once the mesh has more faces.
        max_rounds: at most this many split rounds.

    Returns:
        The refined mesh.
    """
    if not max_edge > 0:
        raise ValueError(f"max_edge must be positive, got {max_edge}")
    parts = list(mesh.parts)
    for _ in range(max_rounds):
        if sum(len(p.faces) for p in parts) > max_faces:
            break
        changed = False
        for i, p in enumerate(parts):
            parts[i], did = _split_once(p, max_edge)
            changed |= did
        if not changed:
            break
    return TexturedMesh(parts)


def max_edge_length(mesh: TexturedMesh) -> float:
    """Longest edge of any part."""
    best = 0.0
    for p in mesh.parts:
        f = p.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        if len(e):
            best = max(best, float(np.linalg.norm(p.verts[e[:, 0]] - p.verts[e[:, 1]], axis=1).max()))
    return best


# --------------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------------

_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
in vec2 in_uv;
in vec4 in_color;
out vec2 v_uv;
out vec4 v_color;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_uv = in_uv;
    v_color = in_color;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform sampler2D tex;
uniform bool use_tex;
in vec2 v_uv;
in vec4 v_color;
out vec4 f_color;
void main() {
    vec4 c = v_color;
    if (use_tex) {
        c *= texture(tex, vec2(v_uv.x, 1.0 - v_uv.y));
    }
    f_color = vec4(c.rgb, 1.0);
}
"""


class RendererUnavailable(CageGSError):
    """No OpenGL context could be made (moderngl missing, or no EGL driver)."""


def create_gl_context(backend: str = "egl") -> Any:
    """A headless moderngl context (OpenGL ≥ 3.3).

    Raises:
        RendererUnavailable: when moderngl is not installed or no context can be created.
    """
    try:
        import moderngl
    except ImportError as e:
        raise RendererUnavailable("the mesh renderer needs moderngl: pip install moderngl") from e
    # Mesa's llvmpipe brings its own LLVM; triton (which torch imports lazily) crashes the process when
    # it loads its LLVM after that one. Loading triton first keeps both working.
    try:
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - triton is optional; any import failure just skips this
        pass
    try:
        ctx = moderngl.create_context(standalone=True, backend=backend)
    except Exception as e:  # moderngl/glcontext raise plain Exceptions
        raise RendererUnavailable(
            f"no headless OpenGL context ({backend}): {e}. Install EGL (libegl1 and a driver: NVIDIA's, "
            "or Mesa's libegl-mesa0 libgl1-mesa-dri)"
        ) from e
    if ctx.version_code < 330:
        ctx.release()
        raise RendererUnavailable(f"OpenGL {ctx.version_code} is too old; the renderer needs 3.3")
    return ctx


class MeshRenderer:
    """Renders TexturedMeshes from CameraSets with OpenGL (unlit, see the module note).

    Args:
        ssaa: supersampling factor per axis (box filter).
        backend: moderngl context backend (``egl`` headless).
    """

    def __init__(self, ssaa: int = 2, backend: str = "egl") -> None:
        if ssaa < 1:
            raise ValueError(f"ssaa must be at least 1, got {ssaa}")
        self.ssaa = int(ssaa)
        self.ctx = create_gl_context(backend)
        self.program = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.info = dict(self.ctx.info)

    def release(self) -> None:
        """Free the GL context."""
        self.program.release()
        self.ctx.release()

    def _upload(self, mesh: TexturedMesh) -> list[tuple[Any, Any, Any, Any | None]]:
        import moderngl

        ctx = self.ctx
        out = []
        for p in mesh.parts:
            uv = p.uv if p.uv is not None else np.zeros((len(p.verts), 2), np.float32)
            data = np.concatenate([p.verts.astype(np.float32), uv.astype(np.float32), p.colors], 1)
            vbo = ctx.buffer(np.ascontiguousarray(data, dtype="f4").tobytes())
            ibo = ctx.buffer(np.ascontiguousarray(p.faces, dtype="i4").tobytes())
            vao = ctx.vertex_array(self.program, [(vbo, "3f 2f 4f", "in_pos", "in_uv", "in_color")], ibo)
            tex = None
            if p.texture is not None:
                h, w = p.texture.shape[:2]
                tex = ctx.texture((w, h), 4, p.texture.tobytes())
                tex.build_mipmaps()
                tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
                tex.anisotropy = 16.0
                tex.repeat_x = tex.repeat_y = True
            out.append((vao, vbo, ibo, tex))
        return out

    def render(self, mesh: TexturedMesh, cameras: CameraSet) -> np.ndarray:
        """Premultiplied RGBA images of the mesh from every camera.

        Args:
            mesh: the mesh (world frame of the cameras).
            cameras: C cameras.

        Returns:
            [C, H, W, 4] float32: RGB over black and alpha coverage, rows top first.
        """
        import moderngl

        s = self.ssaa
        w, h = cameras.width * s, cameras.height * s
        ctx = self.ctx
        color = ctx.renderbuffer((w, h), 4, dtype="f4")
        depth = ctx.depth_renderbuffer((w, h))
        fbo = ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
        buffers = self._upload(mesh)
        lo, hi = mesh.bounds()
        center, radius = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo))
        images = []
        try:
            fbo.use()
            ctx.viewport = (0, 0, w, h)
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.disable(moderngl.CULL_FACE)
            for c2w in cameras.c2w:
                dist = float(np.linalg.norm(c2w[:3, 3] - center))
                near = max(dist - radius, 1e-3 * max(radius, 1e-9)) * 0.5
                far = (dist + radius) * 2.0
                proj = gl_projection(
                    cameras.fx * s, cameras.fy * s, cameras.cx * s, cameras.cy * s, w, h, near, far
                )
                mvp = proj @ np.linalg.inv(c2w)
                self.program["mvp"].write(np.ascontiguousarray(mvp.T, dtype="f4").tobytes())
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                for vao, _, _, tex in buffers:
                    self.program["use_tex"].value = tex is not None
                    if tex is not None:
                        tex.use(0)
                        self.program["tex"].value = 0
                    vao.render(moderngl.TRIANGLES)
                raw = np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32).reshape(h, w, 4)[
                    ::-1
                ]
                img = raw.reshape(cameras.height, s, cameras.width, s, 4).mean(axis=(1, 3))
                images.append(img.astype(np.float32))
        finally:
            for vao, vbo, ibo, tex in buffers:
                vao.release()
                vbo.release()
                ibo.release()
                if tex is not None:
                    tex.release()
            fbo.release()
            color.release()
            depth.release()
        return np.stack(images)


def composite(rgba: np.ndarray, background: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """[..., 4] premultiplied RGBA -> [..., 3] RGB over a background colour."""
    bg = np.asarray(background, dtype=np.float32)
    return np.clip(rgba[..., :3] + (1.0 - rgba[..., 3:4]) * bg, 0.0, 1.0)


def to_straight_u8(rgba: np.ndarray) -> np.ndarray:
    """[H, W, 4] premultiplied float RGBA -> straight-alpha uint8 RGBA (for PNG files)."""
    a = rgba[..., 3:4]
    rgb = np.where(a > 1e-6, rgba[..., :3] / np.maximum(a, 1e-6), 0.0)
    out = np.concatenate([rgb, a], -1)
    return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
