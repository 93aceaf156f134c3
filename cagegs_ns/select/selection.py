"""The object in its box: which Gaussians are untouched, support or object, and the object's frame.

:func:`select_object` splits a model's Gaussians: those outside the box never move; those on or
under the support plane (:func:`cagegs_ns.select.support.fit_support_plane`) are *support* and
never move either; the others in the box *move*. The cage is learned from the object's dense core,
in the object's frame (:class:`ObjectFrame`: y along the support's normal, so a y-up target stands
on the support like the object did).

Conventions: N Gaussians, P samples; geometry in float64 except the box test (see
:mod:`cagegs_ns.select.boxes`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError
from cagegs_ns.select.boxes import Box, box_local
from cagegs_ns.select.settings import SelectionSettings
from cagegs_ns.select.support import SupportPlane, _axis_candidates, fit_support_plane

SUPPORT_THICKER = (1.0, 2.0, 4.0, 6.0)
"""Multiples of ``plane_threshold`` tried in turn for the support layer, until one finds a plane."""
SUPPORT_PASSES = ((3.0, 0.4), (2.0, 0.6))
"""(layer contrast, low fraction) of :func:`fit_support_plane` tried in turn, each with every thickness:
the second finds a soft support under an object that fills its box (the object's base sits in the slab
right above the layer, and the box reaches deep into the support's noisy underside)."""


@dataclass
class ObjectFrame:
    """The frame cage learning runs in: origin at the box's centre, y along the support's normal (or
    the chosen box axis), x along the box axis most perpendicular to it.

    ``local = (world − origin) @ rotation``; ``world = local @ rotation.T + origin``. MVC commutes
    with rigid motions, so cages learned here and mapped back deform the world exactly as if learned
    in the world.
    """

    rotation: Tensor
    """[3, 3] float64, columns: the frame's x, y, z axes in the model's frame."""
    origin: Tensor
    """[3] float64."""

    def to_local(self, points: Tensor) -> Tensor:
        return (points.to(torch.float64) - self.origin.to(points.device)) @ self.rotation.to(points.device)

    def to_world(self, points: Tensor) -> Tensor:
        return points.to(torch.float64) @ self.rotation.T.to(points.device) + self.origin.to(points.device)


def object_frame(box: Box, up_dir: Tensor) -> ObjectFrame:
    """:class:`ObjectFrame` of a box with the given up direction ([3], unit, model frame)."""
    rot = box.rotation_matrix
    y = up_dir.to(torch.float64) / up_dir.norm()
    # x: the box axis that precedes the up axis in the cycle x -> y -> z, so that the frame is the
    # box's own frame (no turn about up) whichever way the fitted normal tilts by a hair
    k = (int(torch.argmax((rot.T @ y).abs())) + 2) % 3
    x = rot[:, k] - (rot[:, k] @ y) * y
    x = x / x.norm()
    z = torch.linalg.cross(x, y)
    return ObjectFrame(torch.stack([x, y, z], 1), box.center_tensor.clone())


@dataclass
class Selection:
    """The result of :func:`select_object`."""

    box: Box
    in_box: Tensor
    """[N] bool: the Gaussian is in the box."""
    moving: Tensor
    """[N] bool: the Gaussian belongs to the object (in the box, above the support layer)."""
    support: Tensor
    """[N] bool: in the box, on or under the support plane (never moves)."""
    plane: SupportPlane | None
    frame: ObjectFrame
    warnings: list[str] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def up(self) -> Tensor:
        """[3] float64 the object's up direction (model frame)."""
        return self.frame.rotation[:, 1]


def _spacing(queries: Tensor, tree, k: int) -> float:
    dist, _ = tree.query(queries.numpy(), k=k + 1)
    return float(np.median(dist[:, k]))


def select_object(
    means: Tensor,
    opacities: Tensor,
    box: Box,
    settings: SelectionSettings | None = None,
    seed: int = 0,
) -> Selection:
    """Split a model's Gaussians into untouched (outside the box), support and object.

    Args:
        means: [N, 3] the model's Gaussian centres (checkpoint dtype: the box test follows
            nerfstudio's arithmetic in it).
        opacities: [N, 1] or [N] logit opacities.
        box: the selection box.
        settings: options (defaults if None).
        seed: seed of the support plane's RANSAC and of the spacing estimate's subsets.

    Returns:
        The :class:`Selection` with counts and the support plane in ``report`` and any warnings.

    Raises:
        CageGSError: the box holds no Gaussian, only scattered ones, or fewer than
            ``settings.min_gaussians`` above the support.
    """
    settings = settings or SelectionSettings()
    n = int(means.shape[0])
    finite = torch.isfinite(means).all(1)
    in_box = box.within(means).cpu() & finite.cpu()
    n_in = int(in_box.sum())
    if n_in == 0:
        lo = means[finite].amin(0).tolist() if bool(finite.any()) else [float("nan")] * 3
        hi = means[finite].amax(0).tolist() if bool(finite.any()) else [float("nan")] * 3
        span = " ".join(f"{a:.3g}..{b:.3g}" for a, b in zip(lo, hi, strict=True))
        raise CageGSError(
            f"the box ({box.describe()}) holds none of the {n:,} Gaussians (they span x y z {span}): "
            "set it in the model's frame, e.g. copy ns-viewer's crop box values"
        )
    m64 = means.detach().to("cpu", torch.float64)
    pts_in = m64[in_box]
    opac = torch.sigmoid(opacities.detach().reshape(-1).to("cpu", torch.float64))

    from scipy.spatial import cKDTree

    gen = torch.Generator().manual_seed(seed)
    all_finite = m64[finite.cpu()]
    tree = cKDTree(all_finite.numpy())
    k = 8
    if all_finite.shape[0] > k + 1 and n_in > 0:
        sub_all = all_finite[torch.randperm(all_finite.shape[0], generator=gen)[:4000]]
        sub_in = pts_in[torch.randperm(n_in, generator=gen)[:4000]]
        model_spacing = _spacing(sub_all, tree, min(k, all_finite.shape[0] - 1))
        box_spacing = _spacing(sub_in, tree, min(k, all_finite.shape[0] - 1))
    else:
        model_spacing = box_spacing = float("nan")
    if n_in < settings.min_gaussians or (
        math.isfinite(model_spacing)
        and model_spacing > 0
        and box_spacing >= settings.scattered_ratio * model_spacing
    ):
        raise CageGSError(
            f"the box holds only {n_in:,} scattered Gaussians (k-NN spacing {box_spacing:.3g}, "
            f"{model_spacing:.3g} in the model's dense parts): move or grow the box onto the object"
        )

    plane = None
    if settings.support == "auto":
        # a soft support (a mattress, a cushion) is a thick layer: thicker inlier slabs in turn
        for (contrast, low), factor in itertools.product(SUPPORT_PASSES, SUPPORT_THICKER):
            threshold = min(settings.plane_threshold * factor, 0.45)
            plane = fit_support_plane(
                pts_in, box, settings.support_up, threshold=threshold, low_fraction=low,
                layer_contrast=contrast, seed=seed,
            )  # fmt: skip
            if plane is not None:
                break
    warnings: list[str] = []
    if plane is not None:
        height = plane.height(m64)
        support = in_box & (height <= plane.tolerance)
        up_dir = plane.normal
    else:
        support = torch.zeros(n, dtype=torch.bool)
        if settings.support == "auto":
            warnings.append(
                "no support plane under the object in the box: the whole box content is deformed and "
                "its base is not pinned (--support none to say so, or lower the box onto the floor)"
            )
        if settings.support_up == "auto":
            up_dir = box.rotation_matrix[:, 2]  # nerfstudio's frames are z-up
        else:
            name, idx, sign = _axis_candidates(settings.support_up)[0]
            up_dir = box.rotation_matrix[:, idx] * sign
    moving = in_box & ~support
    n_move = int(moving.sum())
    if n_move < settings.min_gaussians:
        raise CageGSError(
            f"only {n_move} Gaussians of the box lie above its support plane (of {n_in:,} in the box): "
            "the box holds no object; move it onto one or use --support none"
        )
    frame = object_frame(box, up_dir)

    # Does the box cut through the object? Dense object Gaussians at a side or top face.
    local = box_local(box, m64[moving])
    half = box.size / 2
    band = torch.clamp(box.size * max(settings.face_band, 0.01), min=1e-12)
    near_lo = (local + half) < band
    near_hi = (half - local) < band
    up_local = box.rotation_matrix.T @ frame.rotation[:, 1]
    down_axis = int(torch.argmax(up_local.abs()))
    down_is_lo = bool(up_local[down_axis] > 0)
    if down_is_lo:
        near_lo[:, down_axis] = False
    else:
        near_hi[:, down_axis] = False
    dense_move = opac[moving] > 0.5
    cut_faces = []
    names = "xyz"
    for axis in range(3):
        for side, near in (("-", near_lo), ("+", near_hi)):
            hit = near[:, axis] & dense_move
            frac = float(hit.double().mean()) if hit.numel() else 0.0
            if frac > settings.cut_fraction:
                cut_faces.append((f"{side}{names[axis]}", int(hit.sum()), frac))
    if cut_faces:
        listing = ", ".join(f"{c} {f:.0%}" for c, _, f in cut_faces)
        warnings.append(
            f"the box cuts through the object: {sum(c for _, c, _ in cut_faces):,} opaque Gaussians lie at "
            f"its faces ({listing} of the object): enlarge --obb-scale / the crop box on those faces "
            "(their deformation fades to zero there)"
        )
    report = {
        "box": {"center": list(box.center), "rotation_rpy": list(box.rotation), "scale": list(box.scale)},
        "num_gaussians": n,
        "in_box": n_in,
        "support": int(support.sum()),
        "object": n_move,
        "untouched_outside_box": n - n_in,
        "support_plane": None if plane is None else plane.as_json(),
        "object_height": float(
            (m64[moving] @ frame.rotation[:, 1]).max() - (m64[moving] @ frame.rotation[:, 1]).min()
        )
        if plane is None
        else float(plane.height(m64[moving]).max()),
        "spacing_box": box_spacing,
        "spacing_model": model_spacing,
        "box_faces_cut": [c for c, _, _ in cut_faces],
    }
    return Selection(box, in_box, moving, support, plane, frame, warnings, report)


def object_samples(splats, selection: Selection, num_samples: int, seed: int = 0) -> Tensor:
    """Opacity-weighted samples of the object's Gaussians (model frame), for cage learning.

    Returns:
        [P, 3] float64 samples (``cagegs_ns.targets.sample_source_points`` of the moving Gaussians).
    """
    from cagegs_ns.targets import sample_source_points

    idx = torch.nonzero(selection.moving.to(splats.means.device)).squeeze(1)
    return sample_source_points(splats.index(idx), num_samples, seed=seed)
