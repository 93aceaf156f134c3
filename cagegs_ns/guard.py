"""The result guard: measures, after the deformation, what a user would see as a broken result.

:func:`check_result` compares the deformed Gaussians with the source's and returns a
:class:`Verdict` with these numbers:

- **near field** (when the training cameras are known): opaque Gaussians that the deformation moved
  into a camera's near field (in its image, closer than :data:`NEAR` x that camera's distance to
  the cameras' look-at point) and that were not there before: the fog in front of the lens;
- **stretched**: the share of the moved Gaussians whose largest axis grew more than
  :data:`STRETCH` times;
- **folded**: the share of the moved Gaussians with det J <= 0;
- **IoU** (image targets): the silhouette's IoU before and after the fit (the best one of its
  history where the fit records one); a fit that did not improve it has failed.

Each number is *broken* above its limit (the result is not written unless forced) and
*borderline* above a lower one (a warning). The limits are module constants.

Conventions: N Gaussians; geometry in float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import torch
from torch import Tensor

NEAR = 0.25
"""A camera's near field: closer than this fraction of its distance to the look-at point."""
STRETCH = 3.0
"""A Gaussian is stretched when its largest axis grew more than this many times."""
NEAR_BROKEN, NEAR_BORDERLINE = 0.005, 0.0
"""Shares of the moved opaque Gaussians brought into a camera's near field."""
STRETCH_BROKEN, STRETCH_BORDERLINE = 0.05, 0.005
"""Shares of the moved Gaussians stretched more than :data:`STRETCH` times."""
FOLD_BROKEN, FOLD_BORDERLINE = 0.01, 0.0
"""Shares of the moved Gaussians with det J <= 0."""
IOU_GAIN_BROKEN, IOU_GAIN_BORDERLINE = 0.005, 0.05
"""Gains of the silhouette IoU (after − before) at or below which a fit failed / is weak."""


@dataclass
class Verdict:
    """What :func:`check_result` measured.

    Attributes:
        numbers: the measured values (the report's ``guard`` entry).
        broken: one line per clearly broken measure.
        borderline: one line per borderline measure.
    """

    numbers: dict[str, Any] = field(default_factory=dict)
    broken: list[str] = field(default_factory=list)
    borderline: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.broken

    def as_json(self) -> dict[str, Any]:
        return {**self.numbers, "broken": list(self.broken), "borderline": list(self.borderline)}


def near_field_entries(
    before: Tensor, after: Tensor, cameras: Sequence[Any], look_at: Tensor | None = None
) -> Tensor:
    """[M] bool: points that lie in some camera's near field after and in none before.

    Args:
        before, after: [M, 3] centres before and after the deformation (model frame).
        cameras: ``PinholeCamera`` s in the model frame.
        look_at: [3] the cameras' look-at point (default: from their poses).
    """
    from cagegs_ns.select.objects import look_at_point

    b = before.detach().to("cpu", torch.float64)
    a = after.detach().to("cpu", torch.float64)
    if look_at is None:
        look_at = look_at_point(torch.stack([c.camera_to_world for c in cameras]))
    was = torch.zeros(b.shape[0], dtype=torch.bool)
    now = torch.zeros(a.shape[0], dtype=torch.bool)
    for cam in cameras:
        reach = NEAR * float((cam.camera_to_world[:3, 3].to(torch.float64) - look_at).norm())
        for pts, hit in ((b, was), (a, now)):
            uv, z = cam.project(pts)
            in_image = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            hit |= (z > 0) & (z < reach) & in_image
    return now & ~was


def _iou_numbers(image_report: dict[str, Any]) -> tuple[float | None, float | None, float | None]:
    """(IoU before, IoU of the kept cage, best IoU of the history) from a silhouette fit's report,
    whichever of them it records."""

    def num(v):
        try:
            f = float(v)
        except (TypeError, ValueError):
            return None
        return f if f == f else None

    before = num(image_report.get("mean_iou_before"))
    after = num(image_report.get("mean_iou_after", image_report.get("best_iou")))
    best = None
    for key in ("history", "iou_history", "steps"):
        rows = image_report.get(key)
        if isinstance(rows, list) and rows:
            vals = [num(r.get("iou")) if isinstance(r, dict) else num(r) for r in rows]
            vals = [v for v in vals if v is not None]
            if vals:
                best = max(vals)
                break
    return before, after, best


def check_result(
    source_means: Tensor,
    source_scales: Tensor,
    opacities: Tensor,
    deformed_means: Tensor,
    deformed_scales: Tensor,
    *,
    moved: Tensor,
    det_nonpositive: int = 0,
    cameras: Sequence[Any] | None = None,
    image_report: dict[str, Any] | None = None,
) -> Verdict:
    """Measures a deformation's result (see the module docstring).

    Args:
        source_means, deformed_means: [N, 3] centres before and after.
        source_scales, deformed_scales: [N, 3] log scales before and after.
        opacities: [N, 1] or [N] logit opacities.
        moved: [N] bool, the Gaussians the deformation was applied to (the object's, or all).
        det_nonpositive: how many of them have det J <= 0.
        cameras: the training cameras (model frame), if known.
        image_report: an image target's fit report (``mean_iou_before``/``mean_iou_after`` and
            optionally an IoU history), if any.
    """
    v = Verdict()
    moved = moved.detach().cpu().bool()
    n_moved = int(moved.sum())
    v.numbers["moved"] = n_moved
    if n_moved == 0:
        return v
    idx = torch.nonzero(moved).squeeze(1)
    grow = (deformed_scales.detach().cpu()[idx].to(torch.float64).amax(1)
            - source_scales.detach().cpu()[idx].to(torch.float64).amax(1)).exp()  # fmt: skip
    grow = torch.nan_to_num(grow, nan=float("inf"))
    stretched = float((grow > STRETCH).double().mean())
    folded = det_nonpositive / n_moved
    v.numbers.update(stretched_share=stretched, stretched=int((grow > STRETCH).sum()), folded_share=folded)
    if stretched > STRETCH_BROKEN:
        v.broken.append(f"{stretched:.1%} of the moved Gaussians' largest axes grew more than {STRETCH:g}x")
    elif stretched > STRETCH_BORDERLINE:
        v.borderline.append(
            f"{stretched:.1%} of the moved Gaussians' largest axes grew more than {STRETCH:g}x"
        )
    if folded > FOLD_BROKEN:
        v.broken.append(f"{folded:.1%} of the moved Gaussians have det J <= 0 (the cage folds over itself)")
    elif folded > FOLD_BORDERLINE:
        v.borderline.append(f"{folded:.2%} of the moved Gaussians have det J <= 0")
    if cameras:
        opaque = torch.sigmoid(opacities.detach().cpu().reshape(-1).to(torch.float64))[idx] > 0.5
        sub = idx[opaque]
        entered = near_field_entries(
            source_means.detach().cpu()[sub], deformed_means.detach().cpu()[sub], cameras
        )
        share = float(entered.double().mean()) if entered.numel() else 0.0
        v.numbers.update(near_field=int(entered.sum()), near_field_share=share)
        what = (
            f"{int(entered.sum()):,} opaque Gaussians ({share:.2%} of the moved ones) were moved into a training "
            f"camera's near field (closer than {NEAR:g}x its distance to the object)"
        )
        if share > NEAR_BROKEN:
            v.broken.append(what)
        elif share > NEAR_BORDERLINE:
            v.borderline.append(what)
    if image_report:
        before, after, best = _iou_numbers(image_report)
        v.numbers.update(iou_before=before, iou_after=after, iou_best=best)
        if before is not None and after is not None:
            gain = after - before
            if gain <= IOU_GAIN_BROKEN:
                v.broken.append(f"the silhouette IoU did not improve ({before:.3f} → {after:.3f})")
            elif gain <= IOU_GAIN_BORDERLINE:
                v.borderline.append(f"the silhouette IoU barely improved ({before:.3f} → {after:.3f})")
    return v


HINTS = (
    "try: --obb-center/--obb-rotation/--obb-scale around the object (copy ns-viewer's crop box), "
    "--target-up/--source-up/--target-yaw auto when the target lands turned, or --force to write it anyway"
)
"""What to try, printed with a refused result."""
