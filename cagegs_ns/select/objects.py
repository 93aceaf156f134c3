"""Finding the object of a trained capture, so that the cage is learned on it and nothing else moves.

A model that ``ns-train splatfacto`` really produces holds, besides the object, many opaque
Gaussians scattered around it (floaters that survived the random initialisation, background). Learned
on all of them, the cage spends itself on the floater cloud and throws floaters in front of the
cameras. :func:`find_object` finds the object and returns a box around it, which the job turns into
the same scene selection as an oriented box (``--obb-*``): the cage is learned on the object, the
move fades to zero inside the box's faces, and every Gaussian outside the box stays bitwise as it
was.

The rule, on the opaque Gaussians (sigmoid(opacity) > :data:`OPAQUE`):

1. **With cameras** (a run whose dataset is on the machine): the Gaussians that at least
   :data:`SEEN_BY` of the training cameras see (their centre projects into the image, in front of
   the camera) are the candidates; a capture keeps its object in every view, a floater or the room
   leaves most of them. The cameras' least-squares look-at point is reported and picks between
   cores of similar size.
2. **Without cameras** (a .ply, or a run whose dataset is gone): every opaque Gaussian is a
   candidate.
3. **The dense, connected core**: the candidates (without cameras only their denser half, by the
   distance to their 8th neighbour: the floater cloud around an object is as connected as the
   object) linked into connected clusters (two Gaussians are linked when they are closer than the
   median of that spacing); the largest cluster (with cameras: of the clusters at least
   half as large as the largest, the one nearest the look-at point) is the object's core.
4. **The box**: axis-aligned in the model's frame, from the 0.5 % to the 99.5 % quantile of the
   core along each axis, grown by :data:`PAD` of its edge on every side. It only counts when the
   opaque Gaussians outside it are scattered ones (:data:`SCATTERED`): a clean model has nothing to
   keep apart.

Conventions: N Gaussians, C cameras; geometry in float64.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.drawings import selection_figure_png
from cagegs_ns.errors import CageGSError
from cagegs_ns.plotting_worker import draw_png

OPAQUE = 0.5
"""Gaussians with sigmoid(opacity) above this are the ones searched."""
SEEN_BY = 0.9
"""With cameras: the share of the training cameras that must see a Gaussian's centre."""
DENSE_SHARE = 0.5
"""The share of the candidates (the densest, by their 8-NN spacing) linked into clusters."""
PAD = 0.1
"""The box grows by this fraction of the core's extent on each side."""
SCATTERED = 1.8
"""The box separates an object from scattered Gaussians when the opaque Gaussians outside it are at
least this many times sparser (median 8-NN spacing) than those inside; below it the model is one
clean object (or a scene without floaters) and the job deforms every Gaussian."""
MIN_CORE = 200
"""Fewest Gaussians of a core."""
_K = 8


@dataclass
class FoundObject:
    """What :func:`find_object` found.

    Attributes:
        box: the box around the object (a :class:`cagegs_ns.select.boxes.OrientedBox`, axis-aligned in
            the model's frame).
        core: [N] bool, the Gaussians of the object's dense core (the cage's samples come from them).
        method: ``"cameras"`` or ``"density"``.
        report: counts, the box, the look-at point (the report's ``object`` entry).
        notes: warnings for the user.
        separates: whether the Gaussians outside the box are scattered ones (:data:`SCATTERED`).
    """

    box: Any
    core: Tensor
    method: str
    report: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    separates: bool = True


def look_at_point(camera_to_worlds: Tensor) -> Tensor:
    """[3] float64 point closest (least squares) to every camera's optical axis.

    Args:
        camera_to_worlds: [C, 4, 4] poses, OpenCV convention (the camera looks along +z).
    """
    c2w = camera_to_worlds.to(torch.float64)
    d = c2w[:, :3, 2] / c2w[:, :3, 2].norm(dim=1, keepdim=True)
    proj = torch.eye(3, dtype=torch.float64) - d[:, :, None] * d[:, None, :]
    a = proj.sum(0)
    b = (proj @ c2w[:, :3, 3, None]).sum(0)[:, 0]
    return torch.linalg.lstsq(a, b[:, None]).solution[:, 0]


def seen_fraction(points: Tensor, cameras: Sequence[Any], chunk: int = 1_000_000) -> Tensor:
    """[N] float64 share of ``cameras`` whose image holds each point (in front of the camera).

    Args:
        points: [N, 3] centres in the model's frame.
        cameras: :class:`cagegs_ns.cameras.PinholeCamera` s in the same frame.
        chunk: points projected at once.
    """
    pts = points.detach().to("cpu", torch.float64)
    seen = torch.zeros(pts.shape[0], dtype=torch.float64)
    for cam in cameras:
        for start in range(0, pts.shape[0], chunk):
            uv, z = cam.project(pts[start : start + chunk])
            inside = (
                (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            )
            seen[start : start + chunk] += inside.to(torch.float64)
    return seen / max(len(cameras), 1)


def _workers() -> int:
    """Threads for scipy's neighbour searches: as many as the job gave torch (bit-identical results)."""
    return max(1, torch.get_num_threads())


def knn_spacing(points: np.ndarray) -> np.ndarray:
    """[M] distance of each point to its 8th nearest other point (0 for fewer than 9 points)."""
    from scipy.spatial import cKDTree

    if len(points) <= _K + 1:
        return np.zeros(len(points))
    return cKDTree(points).query(points, k=_K + 1, workers=_workers())[0][:, _K]


def dense_clusters(
    points: np.ndarray, dense_share: float = DENSE_SHARE, spacing: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Connected clusters of the denser part of a point set.

    Args:
        points: [M, 3] float64 points.
        dense_share: the share of the points (smallest 8-NN spacing first) that is clustered.
        spacing: [M] :func:`knn_spacing` of ``points`` when the caller has it (computed otherwise).

    Returns:
        (labels [M] int64: the cluster of each point, -1 for the sparser points; counts [L] of the
        clusters).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    m = len(points)
    labels = np.full(m, -1, dtype=np.int64)
    if m <= _K + 1:
        return labels, np.zeros(0, dtype=np.int64)
    spacing = knn_spacing(points) if spacing is None else spacing
    dense = spacing <= np.quantile(spacing, dense_share)
    sub = points[dense]
    tree = cKDTree(sub)
    if dense.all():  # the neighbours within the dense part are those already searched
        eps = float(np.median(spacing))
    else:
        eps = float(np.median(tree.query(sub, k=min(_K + 1, len(sub)), workers=_workers())[0][:, -1]))
    pairs = tree.query_pairs(max(eps, 1e-300), output_type="ndarray")
    n = len(sub)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(graph, directed=False)
    labels[dense] = lab
    return labels, np.bincount(lab)


def find_object(
    means: Tensor,
    opacities: Tensor,
    cameras: Sequence[Any] | None = None,
    *,
    up: str = "z",
) -> FoundObject:
    """The object of a capture and a box around it (see the module docstring).

    Args:
        means: [N, 3] the model's Gaussian centres.
        opacities: [N, 1] or [N] logit opacities.
        cameras: the training cameras in the model's frame (``PinholeCamera``), or None.
        up: the model's up axis (``x``, ``y``, ``z``, ``-x``, ...): the box's third axis follows it,
            so that without a support plane the object's frame is upright.

    Returns:
        The :class:`FoundObject`.

    Raises:
        CageGSError: fewer than :data:`MIN_CORE` opaque Gaussians form a core.
    """
    from cagegs_ns.select.boxes import OrientedBox

    m64 = means.detach().to("cpu", torch.float64)
    n = m64.shape[0]
    opac = torch.sigmoid(opacities.detach().reshape(-1).to("cpu", torch.float64))
    opaque = torch.isfinite(m64).all(1) & (opac > OPAQUE)
    candidates = opaque
    report: dict[str, Any] = {"num_gaussians": n, "opaque": int(candidates.sum())}
    notes: list[str] = []
    method = "density"
    look_at = None
    if cameras:
        c2w = torch.stack([c.camera_to_world for c in cameras]).to(torch.float64)
        look_at = look_at_point(c2w)
        seen = seen_fraction(m64, cameras)
        in_view = candidates & (seen >= SEEN_BY)
        report.update(cameras=len(cameras), look_at=look_at.tolist(), seen_by_cameras=int(in_view.sum()))
        if int(in_view.sum()) >= MIN_CORE:
            candidates, method = in_view, "cameras"
        else:
            notes.append(
                f"only {int(in_view.sum()):,} opaque Gaussians are seen by {SEEN_BY:.0%} of the training "
                "cameras: the object was found by density alone"
            )
    idx = torch.nonzero(candidates).squeeze(1)
    pts = m64[idx].numpy()
    opaque_spacing = knn_spacing(m64[opaque].numpy())  # the opaque Gaussians' 8-NN spacing
    if method == "cameras":
        labels, counts = dense_clusters(pts, 1.0)
    else:  # the candidates are the opaque Gaussians, in the same order
        labels, counts = dense_clusters(pts, DENSE_SHARE, spacing=opaque_spacing)
    if counts.size == 0 or counts.max() < MIN_CORE:
        raise CageGSError(
            f"no dense core of opaque Gaussians found ({int(candidates.sum()):,} candidates): give the "
            "object's box with --obb-center/--obb-rotation/--obb-scale or --crop-box, or --select all"
        )
    best = int(np.argmax(counts))
    if look_at is not None:
        big = np.flatnonzero(counts >= 0.5 * counts[best])
        if big.size > 1:
            centres = np.stack([pts[labels == b].mean(0) for b in big])
            best = int(big[np.argmin(np.linalg.norm(centres - look_at.numpy(), axis=1))])
    core = torch.zeros(n, dtype=torch.bool)
    core[idx[torch.from_numpy(labels == best)]] = True
    c = pts[labels == best]
    lo, hi = np.quantile(c, 0.005, axis=0), np.quantile(c, 0.995, axis=0)
    pad = PAD * np.maximum(hi - lo, 1e-9)
    lo, hi = lo - pad, hi + pad
    box = OrientedBox.from_flags(
        ((lo + hi) / 2).tolist(), _rotation_for_up(up), _permuted_size(hi - lo, up).tolist()
    )
    ratio = _outside_spacing_ratio(m64[opaque], box, opaque_spacing)
    report.update(
        outside_spacing_ratio=ratio,
        method=method,
        core=int(core.sum()),
        clusters=int(counts.size),
        largest_clusters=sorted((int(v) for v in counts), reverse=True)[:5],
        box={"center": list(box.center), "rotation_rpy": list(box.rotation), "scale": list(box.scale)},
        box_flags=box.describe(),
        bounds=[lo.tolist(), hi.tolist()],
    )
    return FoundObject(box, core, method, report, notes, ratio >= SCATTERED)


def _outside_spacing_ratio(points: Tensor, box: Any, spacing: np.ndarray) -> float:
    """Median 8-NN spacing (``spacing``, of ``points``) of the points outside ``box`` over that of the
    points inside (0 when none lies outside)."""
    inside = box.within(points).numpy()
    if inside.all() or not inside.any() or len(points) <= _K + 1:
        return 0.0
    return float(np.median(spacing[~inside]) / max(float(np.median(spacing[inside])), 1e-300))


_UP_RPY = {
    "z": (0.0, 0.0, 0.0),
    "-z": (math.pi, 0.0, 0.0),
    "y": (-math.pi / 2, 0.0, 0.0),
    "-y": (math.pi / 2, 0.0, 0.0),
    "x": (0.0, math.pi / 2, 0.0),
    "-x": (0.0, -math.pi / 2, 0.0),
}


def _rotation_for_up(up: str) -> tuple[float, float, float]:
    """Roll-pitch-yaw of a box whose third axis is the model's axis ``up``."""
    key = up.lstrip("+")
    if key not in _UP_RPY:
        raise CageGSError(f"up axis must be one of x, y, z, -x, -y, -z, got {up!r}")
    return _UP_RPY[key]


def _permuted_size(size_world: np.ndarray, up: str) -> np.ndarray:
    """Edge lengths along the box's axes of a box with the world extents ``size_world`` turned by
    :func:`_rotation_for_up`."""
    from cagegs_ns.select.boxes import rpy_to_matrix

    rot = rpy_to_matrix(*_rotation_for_up(up))
    return np.abs(rot.T) @ size_world


def run_cameras(config: Any) -> tuple[list[Any] | None, str | None]:
    """The training cameras of a run in the model's frame, or (None, why not).

    Read without nerfstudio: the dataset folder named in the run's config.yml (relative paths as
    image targets resolve them), its ``transforms.json`` (nerfstudio data) or
    ``transforms_train.json`` (Blender data), and the run's ``dataparser_transforms.json``, which
    carries the dataset's poses into the model's frame (c2w' = T c2w, translation times the scale).
    Every frame of the file counts (the split does not matter for what the cameras look at); each
    camera is named by its image's file stem.
    """
    import json
    from pathlib import Path

    from cagegs_ns.cameras import PinholeCamera, read_dataparser_transform
    from cagegs_ns.cameras import resolve_data_path as _resolve_data_path
    from cagegs_ns.io.config_peek import peek_config

    config = Path(config)
    try:
        cfg = peek_config(config)
        dm = cfg.get("pipeline", {}).get("datamanager", {}) or {}
        data = dm.get("data") or (dm.get("dataparser", {}) or {}).get("data")
        if not data:
            return None, "the run's config names no dataset"
        data = _resolve_data_path(Path(*data) if isinstance(data, list) else Path(str(data)), config)
        files = (
            [data] if data.suffix == ".json" else [data / "transforms.json", data / "transforms_train.json"]
        )
        found = next((f for f in files if f.is_file()), None)
        if found is None:
            return None, f"the run's dataset {data} is not here"
        dp = read_dataparser_transform(config)
        if dp is None:
            return None, f"{config.parent} has no dataparser_transforms.json"
        transform, scale = dp
        meta = json.loads(found.read_text())
        cams = []
        for i, frame in enumerate(meta.get("frames", [])):
            get = {**meta, **frame}.get
            w, h = get("w"), get("h")
            if w is None or h is None:
                w, h = _image_size(found.parent, frame.get("file_path", ""))
            if get("fl_x") is not None:
                fx, fy = float(get("fl_x")), float(get("fl_y", get("fl_x")))
                cx, cy = float(get("cx", w / 2)), float(get("cy", h / 2))
            elif get("camera_angle_x") is not None:
                fx = fy = 0.5 * w / math.tan(0.5 * float(get("camera_angle_x")))
                cx, cy = w / 2, h / 2
            else:
                return None, f"{found} gives no focal length"
            c2w = transform @ np.asarray(frame["transform_matrix"], dtype=np.float64)
            c2w[:3, 3] *= scale
            cams.append(PinholeCamera.from_pose(torch.from_numpy(c2w), fx, fy, cx, cy, int(w), int(h),
                                                convention="opengl", name=Path(str(frame.get("file_path", f"camera {i}"))).stem))  # fmt: skip
        if not cams:
            return None, f"{found} holds no frames"
        return cams, None
    except (OSError, ValueError, KeyError, TypeError, CageGSError) as e:
        return None, f"the run's cameras could not be read ({type(e).__name__}: {e})"


def _image_size(folder: Any, file_path: str) -> tuple[int, int]:
    """(width, height) of a dataset image (Blender data names it without its .png)."""
    from pathlib import Path

    from PIL import Image

    path = Path(folder) / file_path
    for cand in (path, path.with_name(path.name + ".png")):
        if cand.is_file():
            with Image.open(cand) as im:
                return im.size
    raise FileNotFoundError(f"image {path} not found")


def selection_png(
    means: Tensor,
    opacities: Tensor,
    box: Any,
    moving: Tensor,
    *,
    title: str | None = None,
    max_points: int = 60_000,
    seed: int = 0,
) -> bytes:
    """A PNG of what was selected: the opaque Gaussians (grey), the ones that move (red) and the
    box (black), seen along each of the box's axes, around the box and at the whole model's scale.

    Args:
        means: [N, 3] centres; opacities: [N, 1] or [N] logit opacities.
        box: the selection box (``OrientedBox`` or ``AxisBox``).
        moving: [N] bool, the object's Gaussians.
        title: the figure's title.
        max_points: at most this many Gaussians are drawn per set (a seeded random subset).
        seed: seed of that subset.
    """
    return selection_drawing(means, opacities, box, moving, title=title, max_points=max_points, seed=seed)()


def selection_drawing(
    means: Tensor,
    opacities: Tensor,
    box: Any,
    moving: Tensor,
    *,
    title: str | None = None,
    max_points: int = 60_000,
    seed: int = 0,
) -> Callable[[], bytes]:
    """:func:`selection_png` in two steps: the points are brought into the box's frame on the CPU
    now, and the function returned draws them (PNG bytes). The drawing reads none of the caller's
    tensors, so it may run in another thread while the caller goes on. Arguments as for
    :func:`selection_png`."""
    from cagegs_ns.select.boxes import box_local

    m = means.detach().to("cpu", torch.float64)
    opac = torch.sigmoid(opacities.detach().reshape(-1).to("cpu", torch.float64))
    finite = torch.isfinite(m).all(1)
    local = box_local(box, torch.where(finite[:, None], m, torch.zeros_like(m))).numpy()
    mov = moving.cpu().numpy() & finite.numpy()
    rest = (opac > OPAQUE).numpy() & finite.numpy() & ~mov
    half = box.size.numpy() / 2
    return partial(draw_png, partial(selection_figure_png, local, rest, mov, half, title, max_points, seed))
