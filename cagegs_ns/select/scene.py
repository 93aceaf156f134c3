"""The scene deformation: the object's Gaussians through the cage, its base kept on the support.

:func:`place_cages` translates the learned deformed cage along the support normal
(:func:`pin_base`) so that the deformed object's lowest point stays where the source's was: MVC
reproduces translations exactly, so the whole object moves by that shift and its base neither
floats nor sinks. :func:`deform_scene` then deforms only the object's Gaussians, faded to zero at
the support and the box's faces (:mod:`cagegs_ns.select.fade`); every other row of the model keeps
its very values.

Conventions: N Gaussians, P samples; float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cagegs_ns.select.fade import _widen_bands, blend_field, fade_widths, scene_weights
from cagegs_ns.select.selection import Selection
from cagegs_ns.select.settings import SelectionSettings


@dataclass
class BasePin:
    """What :func:`pin_base` did."""

    shift: float
    """Translation of the deformed cage along the up direction (model units)."""
    source_base: float
    """Lowest height of the object samples along up, before."""
    deformed_base_unpinned: float
    """Their lowest height after the learned deformation, before the shift."""


def pin_base(cage_src, cage_dst, samples: Tensor, up: Tensor):
    """Translate the deformed cage along ``up`` so the deformed samples' lowest point stays put.

    MVC reproduces translations (Σφ = 1), so moving every deformed-cage vertex by s·up moves every
    deformed point by exactly s·up and leaves the Jacobians unchanged.

    Args:
        cage_src: source cage (model frame).
        cage_dst: deformed cage (same faces).
        samples: [P, 3] the object's samples the cage was learned from (model frame).
        up: [3] unit up direction.

    Returns:
        (the shifted deformed cage, :class:`BasePin`).
    """
    from cagegs_ns.ops.mvc import mean_value_coordinates_chunked
    from cagegs_ns.types import Cage

    up = up.to(torch.float64).cpu()
    x = samples.detach().to("cpu", torch.float64)
    phi, _ = mean_value_coordinates_chunked(x, cage_src.verts.to("cpu", torch.float64), cage_src.faces.cpu())
    deformed = phi @ cage_dst.verts.to("cpu", torch.float64)
    base_src = float((x @ up).min())
    base_def = float((deformed @ up).min())
    shift = base_src - base_def
    verts = cage_dst.verts + (shift * up).to(cage_dst.verts)
    return Cage(verts, cage_dst.faces), BasePin(shift, base_src, base_def)


def scatter_splats(full, moving: Tensor, deformed_subset):
    """``full`` with the rows ``moving`` replaced by ``deformed_subset``'s (every other row is the
    very same value: outside the selection nothing is recomputed)."""
    from cagegs_ns.types import Splats

    idx = torch.nonzero(moving.to(full.means.device)).squeeze(1)
    out = {}
    for name, t in full.as_dict().items():
        new = t.clone()
        new[idx] = getattr(deformed_subset, name).to(t)
        out[name] = new
    return Splats(**out)


def seam_metric(before: Tensor, after: Tensor, k: int = 8) -> dict[str, float]:
    """How continuous a displacement field is between neighbouring Gaussians.

    For every Gaussian that moved and each of its k nearest source neighbours, the jump
    |d_i − d_j| / |x_i − x_j| of the displacement d = after − before. Returns the median and the
    99th percentile of that ratio, and ``max_jump`` (the largest |d_i − d_j| between neighbours).
    """
    from scipy.spatial import cKDTree

    x = before.detach().to("cpu", torch.float64).numpy()
    d = (after.detach().to("cpu", torch.float64) - before.detach().to("cpu", torch.float64)).numpy()
    moved = np.linalg.norm(d, axis=1) > 0
    if not moved.any():
        return {"ratio_median": 0.0, "ratio_p99": 0.0, "max_jump": 0.0}
    dist, idx = cKDTree(x).query(x[moved], k=k + 1)
    jump = np.linalg.norm(d[moved][:, None, :] - d[idx[:, 1:]], axis=-1)
    ratio = jump / np.maximum(dist[:, 1:], 1e-300)
    return {
        "ratio_median": float(np.median(ratio)),
        "ratio_p99": float(np.quantile(ratio, 0.99)),
        "max_jump": float(jump.max()),
    }


@dataclass
class SceneDeformation:
    """The scene after :func:`deform_scene`."""

    splats: Any
    """The whole model: the object's rows deformed, every other row the source's very values."""
    deformed_means: Tensor
    """[N, 3] float64 μ'' at λ = 1 of every Gaussian (the source centre where nothing moves)."""
    jacobian: Tensor
    """[N, 3, 3] float64 J'' at λ = 1 (the identity where nothing moves)."""
    stats: dict[str, Any]


def deform_scene(
    splats,
    selection: Selection,
    cage_src,
    cage_dst,
    deform_settings,
    settings: SelectionSettings,
    seed: int = 0,
):
    """Deform only the object's Gaussians of a scene, faded to zero at its support and box faces.

    Args:
        splats: the whole model (N Gaussians).
        selection: from :func:`select_object`.
        cage_src, cage_dst: the cage pair in the model frame (``cage_dst`` already base-pinned).
        deform_settings: ``cagegs_ns.ops.deform.DeformSettings`` (its ``outside`` policy applies to
            object Gaussians outside the source cage; ``interpolation`` is λ).
        settings: the selection's bands.
        seed: seed of the sampled Jacobian scheme.

    Returns:
        :class:`SceneDeformation`.
    """
    from cagegs_ns.ops.covariance import det3
    from cagegs_ns.ops.deform import DeformField, apply_deformation, compute_deformation

    device = splats.means.device
    moving = selection.moving.to(device)
    idx = torch.nonzero(moving).squeeze(1)
    sub = splats.index(idx)
    field_ = compute_deformation(
        sub.means, cage_src.to(device), cage_dst.to(device), deform_settings, seed=seed
    )
    widths = fade_widths(sub.means, field_.deformed_means - sub.means.double(), selection, settings)
    raw_ok = det3(field_.jacobian) > 0
    # a fade may stretch a Gaussian up to max_fade_stretch, or as much as the cage itself does
    stretch_cap = torch.linalg.matrix_norm(field_.jacobian.to(torch.float64), ord=2).clamp(
        min=settings.max_fade_stretch
    )
    for _ in range(16):
        w, grad = scene_weights(sub.means, selection, widths)
        mu, jac = blend_field(sub.means, field_.deformed_means, field_.jacobian, w, grad)
        bad = (det3(jac) <= 0) & raw_ok  # folded by a fade, not by the cage itself
        faded = torch.nonzero((w > 0) & (w < 1)).squeeze(1)
        if faded.numel():
            stretch = torch.linalg.matrix_norm(jac[faded], ord=2)
            bad[faded[stretch > stretch_cap[faded] * (1 + 1e-9)]] = True  # streaks at a band
        if not bool(bad.any()) or not _widen_bands(widths, sub.means[bad], selection):
            break
    blended = DeformField(mu, jac, field_.inside, field_.finite, dict(field_.stats))
    out_sub, stats = apply_deformation(sub, blended, deform_settings.interpolation, deform_settings)
    out = scatter_splats(splats, moving, out_sub)
    n = splats.num
    all_mu = splats.means.detach().to(torch.float64).clone()
    all_mu[idx] = mu
    all_jac = torch.eye(3, dtype=torch.float64, device=device).repeat(n, 1, 1)
    all_jac[idx] = jac
    stats = {
        **stats,
        "num_deformed": int(idx.numel()),
        "weight_one": int((w >= 1.0).sum()),
        "weight_faded": int(((w > 0) & (w < 1)).sum()),
        "weight_zero": int((w <= 0).sum()),
        "object_outside_source_cage": field_.num_outside,
        "fade_max_stretch": float(torch.linalg.matrix_norm(jac[faded], ord=2).max())
        if faded.numel()
        else 1.0,
        "fade_widths": widths,
    }
    return SceneDeformation(out, all_mu, all_jac, stats)


def place_cages(selection: Selection, samples: Tensor, cage_src, cage_dst, settings: SelectionSettings):
    """The deformed cage placed on the support: :func:`pin_base` when the box has a support plane
    and ``settings.base`` is ``"pin"``; otherwise the cage as it is.

    Args:
        selection: from :func:`select_object`.
        samples: [P, 3] the object's samples (model frame) the cage was made for.
        cage_src, cage_dst: the cage pair in the model frame.
        settings: the base policy.

    Returns:
        (deformed cage, the report's ``base`` entry).
    """
    if selection.plane is None or settings.base != "pin":
        why = "no support plane" if selection.plane is None else "--base free"
        return cage_dst, {"pinned": False, "why": why}
    pinned, pin = pin_base(cage_src, cage_dst, samples, selection.up)
    return pinned, {
        "pinned": True,
        "shift_along_up": pin.shift,
        "lowest_height_source": pin.source_base - selection.plane.offset,
        "lowest_height_unpinned": pin.deformed_base_unpinned - selection.plane.offset,
    }


def lowest_point_report(source_means: Tensor, deformed_means: Tensor, selection: Selection) -> dict[str, Any]:
    """Heights above the support (or along up) of the object's lowest Gaussian before and after, and
    the largest displacement of a support Gaussian (0 when nothing under the object moved)."""
    moving = selection.moving.to(source_means.device)
    up = selection.up.to(source_means.device)
    offset = selection.plane.offset if selection.plane is not None else 0.0
    before = source_means.detach().to(torch.float64) @ up - offset
    after = deformed_means.detach().to(torch.float64) @ up - offset
    support = selection.support.to(source_means.device)
    moved = (deformed_means.detach().to(torch.float64) - source_means.detach().to(torch.float64)).norm(dim=1)
    return {
        "object_lowest_before": float(before[moving].min()),
        "object_lowest_after": float(after[moving].min()),
        "object_top_before": float(before[moving].max()),
        "object_top_after": float(after[moving].max()),
        "support_max_displacement": float(moved[support].max()) if bool(support.any()) else 0.0,
    }
