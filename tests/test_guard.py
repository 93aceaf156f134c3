"""The result guard: what a user would see as broken is measured, and a broken result is refused."""

from __future__ import annotations

import math

import pytest
import torch

from cagegs_ns.cameras import PinholeCamera
from cagegs_ns.guard import NEAR, check_result, near_field_entries


def _camera(eye=(0.0, 0.0, 4.0)) -> PinholeCamera:
    """A camera at ``eye`` looking at the origin along -z (OpenCV: +z forward), 100 x 100 pixels."""
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    c2w[:3, 3] = torch.tensor(eye, dtype=torch.float64)
    return PinholeCamera(100.0, 100.0, 50.0, 50.0, 100, 100, c2w)


def _splats(n: int = 1000, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5) * 0.5
    scales = torch.full((n, 3), math.log(0.01), dtype=torch.float64)
    return means, scales, torch.full((n, 1), 5.0)


def test_an_untouched_result_passes():
    means, scales, opac = _splats()
    v = check_result(means, scales, opac, means, scales, moved=torch.ones(len(means), dtype=torch.bool),
                     cameras=[_camera()])  # fmt: skip
    assert v.ok and not v.borderline and v.numbers["near_field"] == 0 and v.numbers["stretched"] == 0


def test_gaussians_thrown_in_front_of_a_camera_are_broken():
    cams = [_camera(), _camera((0.0, 0.0, -4.0))]
    means, scales, opac = _splats()
    after = means.clone()
    after[:50, 2] = 4.0 - 0.5 * NEAR * 4.0  # half the near-field distance in front of the first camera
    after[:50, :2] = 0.0
    entered = near_field_entries(means, after, cams)
    assert int(entered.sum()) == 50 and bool(entered[:50].all())
    v = check_result(
        means, scales, opac, after, scales, moved=torch.ones(len(means), dtype=torch.bool), cameras=cams
    )
    assert not v.ok and "near field" in v.broken[0] and v.numbers["near_field"] == 50


def test_stretched_and_folded_shares():
    means, scales, opac = _splats()
    moved = torch.ones(len(means), dtype=torch.bool)
    big = scales.clone()
    big[:100, 0] += math.log(4.0)  # 10 % grew 4x
    v = check_result(means, scales, opac, means, big, moved=moved)
    assert not v.ok and v.numbers["stretched"] == 100 and "3x" in v.broken[0]
    big = scales.clone()
    big[:10, 0] += math.log(4.0)  # 1 %: borderline
    v = check_result(means, scales, opac, means, big, moved=moved, det_nonpositive=1)
    assert v.ok and len(v.borderline) == 2
    v = check_result(means, scales, opac, means, scales, moved=moved, det_nonpositive=50)
    assert not v.ok and "det J <= 0" in v.broken[0]


def test_only_the_moved_gaussians_count():
    means, scales, opac = _splats()
    big = scales.clone()
    big[:100, 0] += math.log(4.0)
    moved = torch.zeros(len(means), dtype=torch.bool)
    moved[500:] = True
    v = check_result(means, scales, opac, means, big, moved=moved)
    assert v.ok and v.numbers["moved"] == 500 and v.numbers["stretched"] == 0


@pytest.mark.parametrize(
    "report, broken",
    [
        ({"mean_iou_before": 0.17, "mean_iou_after": 0.17}, True),
        ({"mean_iou_before": 0.30, "mean_iou_after": 0.80}, False),
        # a fit report that also records its IoU history (the best step)
        ({"mean_iou_before": 0.3, "mean_iou_after": 0.32, "history": [{"iou": 0.3}, {"iou": 0.8}]}, False),
    ],
)
def test_an_image_fit_that_did_not_improve_is_broken(report, broken):
    means, scales, opac = _splats()
    v = check_result(means, scales, opac, means, scales, moved=torch.ones(len(means), dtype=torch.bool),
                     image_report=report)  # fmt: skip
    assert v.ok is not broken
    if "history" in report:
        assert v.numbers["iou_best"] == 0.8 and v.borderline
