"""No seam: the cage's map faded to zero at the support and the box's faces.

:func:`scene_weights` gives every moving Gaussian a weight w in [0, 1] that is 1 in the object and
falls smoothly (smoothstep) to 0 over a thin band above the support and a thin band inside each box
face (widths from :func:`fade_widths`); :func:`blend_field` turns the cage's map into
μ'' = x + w (μ'(x) − x) with its exact Jacobian J'' = I + w (J − I) + (μ'(x) − x) ∇wᵀ. The
displacement is therefore continuous everywhere: zero on the support and at the box faces, where
the untouched Gaussians are, and the cage's (continuous, also extrapolated) map inside.

Conventions: M moving Gaussians; float64.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

if TYPE_CHECKING:
    from cagegs_ns.select.selection import Selection
    from cagegs_ns.select.settings import SelectionSettings


def _smoothstep(t: Tensor) -> tuple[Tensor, Tensor]:
    """s(t) = 3t² − 2t³ clamped to [0, 1], and ds/dt."""
    tc = t.clamp(0.0, 1.0)
    s = tc * tc * (3.0 - 2.0 * tc)
    ds = torch.where((t > 0) & (t < 1), 6.0 * tc * (1.0 - tc), torch.zeros_like(t))
    return s, ds


def _fold_safe_width(t: Tensor, inward: Tensor, width: float, cap: float) -> float:
    """Widen a fade band until no Gaussian in it can fold.

    Across a band of width b the weight's slope is at most 1.5 / b, so a Gaussian moving by ``inward``
    (its displacement along the band coordinate's gradient) folds over its neighbours when
    1.5 · (−inward) / b >= 1. The band grows until 1.5 · max(−inward) / b <= 0.5 over the Gaussians
    in it (at most ``cap``)."""
    for _ in range(8):
        inside = (t >= 0) & (t < width)
        push = float((-inward[inside]).clamp(min=0).max()) if bool(inside.any()) else 0.0
        need = 3.0 * push
        if need <= width or width >= cap:
            break
        width = min(cap, max(need, 1.25 * width))
    return width


def fade_widths(
    points: Tensor, displacement: Tensor, selection: Selection, settings: SelectionSettings
) -> dict[str, Any]:
    """Widths of the fade bands (model units) for :func:`scene_weights`.

    The bands start at ``contact_band`` x the object's height above its support layer and
    ``face_band`` x the box's edge, and are widened where the cage pushes Gaussians towards the
    support or a face faster than a band of that width can fade without folding
    (:func:`_fold_safe_width`).

    Args:
        points: [M, 3] centres of the moving Gaussians.
        displacement: [M, 3] their displacement by the cage (μ' − x).
        selection: from :func:`select_object`.
        settings: the bands.

    Returns:
        ``{"contact": b or None, "faces": {"-x": b, "+x": b, ...} or None}``.
    """
    x = points.detach().to(torch.float64)
    disp = displacement.detach().to(torch.float64)
    out: dict[str, Any] = {"contact": None, "faces": None}
    plane = selection.plane
    if plane is not None and settings.contact_band > 0:
        h = plane.height(x) - plane.tolerance
        span = max(float(h.max()) if h.numel() else 0.0, 1e-12)
        width = max(settings.contact_band * span, 1e-12)
        out["contact"] = _fold_safe_width(h, disp @ plane.normal.to(x.device), width, 0.5 * span)
    if settings.face_band > 0:
        rot = selection.box.rotation_matrix.to(x.device)
        local = (x - selection.box.center_tensor.to(x.device)) @ rot
        half = selection.box.size / 2
        faces = {}
        for axis in range(3):
            for sign in (1.0, -1.0):
                depth = float(half[axis]) + sign * local[:, axis]  # distance inside the face
                inward = sign * (disp @ rot[:, axis])
                width = max(float(selection.box.size[axis]) * settings.face_band, 1e-12)
                faces[f"{'-' if sign > 0 else '+'}{'xyz'[axis]}"] = _fold_safe_width(
                    depth, inward, width, float(half[axis])
                )
        out["faces"] = faces
    return out


def scene_weights(points: Tensor, selection: Selection, widths: dict[str, Any]) -> tuple[Tensor, Tensor]:
    """Weights w in [0, 1] of the moving Gaussians and their gradients ∇w (model frame).

    w = w_contact · Π_faces w_face with w_contact = s((h − tol) / b_c), h the height above the
    support, and w_face = s(d / b_f) for each face at depth d inside the box; s is the smoothstep
    and the widths b come from :func:`fade_widths` (a missing band is no fade).

    Args:
        points: [M, 3] centres of the moving Gaussians.
        selection: from :func:`select_object`.
        widths: from :func:`fade_widths`.

    Returns:
        w: [M] float64; grad: [M, 3] float64.
    """
    x = points.detach().to(torch.float64)
    dev = x.device
    w = torch.ones(x.shape[0], dtype=torch.float64, device=dev)
    grad = torch.zeros(x.shape[0], 3, dtype=torch.float64, device=dev)
    plane = selection.plane
    if plane is not None and widths.get("contact"):
        width = float(widths["contact"])
        normal = plane.normal.to(dev)
        s, ds = _smoothstep((plane.height(x) - plane.tolerance) / width)
        grad = grad * s[:, None] + (w * ds / width)[:, None] * normal[None, :]
        w = w * s
    if widths.get("faces"):
        rot = selection.box.rotation_matrix.to(dev)
        local = (x - selection.box.center_tensor.to(dev)) @ rot
        half = selection.box.size.to(dev) / 2
        for axis in range(3):
            for sign in (1.0, -1.0):
                width = float(widths["faces"][f"{'-' if sign > 0 else '+'}{'xyz'[axis]}"])
                s, ds = _smoothstep((half[axis] + sign * local[:, axis]) / width)
                dworld = rot[:, axis] * (sign / width)
                grad = grad * s[:, None] + (w * ds)[:, None] * dworld[None, :]
                w = w * s
    return w, grad


def _widen_bands(widths: dict[str, Any], points: Tensor, selection: Selection, factor: float = 1.5) -> bool:
    """Widen (in place) every fade band that holds one of ``points`` (folded or stretched there) by
    ``factor``, up to its cap (half the object's height; the box's edge less the opposite face's
    band, at least half the edge). Returns whether any band grew."""
    x = points.detach().to(torch.float64)
    grew = False
    plane = selection.plane
    if plane is not None and widths.get("contact"):
        h = plane.height(x) - plane.tolerance
        cap = 0.5 * float(selection.report.get("object_height", widths["contact"] * 10))
        if bool(((h >= 0) & (h < widths["contact"])).any()) and widths["contact"] < cap:
            widths["contact"] = min(cap, factor * widths["contact"])
            grew = True
    if widths.get("faces"):
        rot = selection.box.rotation_matrix.to(x.device)
        local = (x - selection.box.center_tensor.to(x.device)) @ rot
        half = selection.box.size / 2
        for axis in range(3):
            for sign in (1.0, -1.0):
                key = f"{'-' if sign > 0 else '+'}{'xyz'[axis]}"
                opposite = f"{'+' if sign > 0 else '-'}{'xyz'[axis]}"
                depth = float(half[axis]) + sign * local[:, axis]
                # up to the opposite face's band: the whole edge is the most a fade can use
                cap = max(float(half[axis]), 2 * float(half[axis]) - widths["faces"][opposite])
                if bool((depth < widths["faces"][key]).any()) and widths["faces"][key] < cap:
                    widths["faces"][key] = min(cap, factor * widths["faces"][key])
                    grew = True
    return grew


def blend_field(means: Tensor, deformed: Tensor, jacobian: Tensor, w: Tensor, grad: Tensor):
    """The cage map faded by weights: μ'' = x + w (μ' − x), J'' = I + w (J − I) + (μ' − x) ∇wᵀ.

    Args:
        means: [M, 3] centres x.
        deformed: [M, 3] μ' (float64).
        jacobian: [M, 3, 3] J = dμ'/dx.
        w: [M] weights; grad: [M, 3] their gradients.

    Returns:
        (deformed [M, 3], jacobian [M, 3, 3]) float64.
    """
    x = means.detach().to(torch.float64)
    disp = deformed.to(torch.float64) - x
    eye = torch.eye(3, dtype=torch.float64, device=x.device)
    jac = eye + w[:, None, None] * (jacobian.to(torch.float64) - eye) + disp[:, :, None] * grad[:, None, :]
    return x + w[:, None] * disp, jac
