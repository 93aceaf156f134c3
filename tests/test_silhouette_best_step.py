"""The silhouette fit keeps its best step: the cage of the best IoU is the one returned, the fit stops
when the IoU stops improving, a frame full of floaters is reported, only the object is rendered, and
image targets do not extrapolate the cage map to the Gaussians outside the cage."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from cagegs_ns.cage.known_map import known_cage_map
from cagegs_ns.cage.template import fit_template, icosphere
from cagegs_ns.cameras import circle_cameras, look_at_camera
from cagegs_ns.image.fit import (
    SilhouetteFitConfig,
    SilhouetteTarget,
    fit_cage_to_silhouettes,
    iou,
    render_silhouettes,
)
from cagegs_ns.image.linear_deform import LinearCageDeformer
from cagegs_ns.image.render import render_alpha
from cagegs_ns.types import Cage, Splats

F64 = torch.float64
LEGO = "gaussians/lego_splatfacto3k_100k.compressed.ply"
LEGO_BOX = (-0.75, -1.3, -0.5, 0.75, 1.35, 1.2)
"""The lego's axis-aligned box in the model's frame (the file's README), a little padded."""


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _blob_splats(n: int = 300, seed: int = 0, scale: float = 0.07) -> Splats:
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=1)
    return Splats(
        means=(d * torch.tensor([0.5, 0.7, 0.35], dtype=F64)).float(),
        quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1),
        scales=torch.full((n, 3), math.log(scale)),
        opacities=torch.full((n, 1), 3.0),
        features_dc=torch.zeros(n, 3),
        features_rest=torch.zeros(n, 0, 3),
    )


def _known_case(size: int = 32):
    splats = _blob_splats()
    cage = fit_template(icosphere(42), splats.means.double(), 0.1)
    cage_true = Cage(
        known_cage_map(
            cage.verts, axis=1, bend_axis=0, stretch=1.25, bend=0.15, taper=-0.15, bend_offset=1.0
        ),
        cage.faces,
    )
    d = LinearCageDeformer.from_splats(splats, cage, dtype=torch.float32)
    center = (cage.verts.amax(0) + cage.verts.amin(0)) / 2
    cams = circle_cameras(center, 3.0, 2, size=size, fov_deg=45, elevation_deg=20, start_deg=30)
    with torch.no_grad():
        masks = render_silhouettes(d, cage_true.verts, cams, backend="torch")
    targets = [SilhouetteTarget(m, c, c.name) for m, c in zip(masks, cams, strict=True)]
    return d, cage, targets


class _FailingRenderer:
    """The torch renderer for the first ``honest_steps`` steps, then a faint alpha that fades to
    nothing (an IoU that rises, then falls, as a fit that runs away does)."""

    def __init__(self, views: int, honest_steps: int) -> None:
        self.calls, self.views, self.honest_steps = 0, views, honest_steps

    def __call__(self, means, covs, opacities, cam):
        step = self.calls // self.views
        self.calls += 1
        alpha = render_alpha(means, covs, opacities, cam, backend="torch")
        if step < self.honest_steps:
            return alpha
        return alpha * max(0.05, 0.45 - 0.1 * (step - self.honest_steps))  # below the IoU's 0.5


def test_the_best_step_is_kept_and_the_fit_stops_when_the_iou_falls():
    d, cage, targets = _known_case()
    cfg = SilhouetteFitConfig(num_steps=80, backend="torch", mvc_samples=64, log_every=10, patience=6)
    stub = _FailingRenderer(len(targets), honest_steps=20)
    cage_fit, report = fit_cage_to_silhouettes(d, cage, targets, cfg, renderer=stub)
    hist = np.array(report.iou_history)
    assert report.iou_history[0] == pytest.approx(report.mean_iou_before)
    assert hist[:20].max() > hist[0] + 0.05  # it rose ...
    assert hist[-1] < hist.max() - 0.3  # ... then fell
    assert report.best_step == int(np.argmax(hist)) and report.best_step < 20
    assert report.mean_iou_after == pytest.approx(float(hist.max()))
    assert report.stopped_early and report.steps_run < cfg.num_steps and len(hist) == report.steps_run + 1
    # the returned cage is the best step's: its silhouettes (honestly rendered) have the best IoU
    with torch.no_grad():
        alphas = render_silhouettes(d, cage_fit.verts.to(d.phi.device), [t.camera for t in targets], "torch")
    again = np.mean([iou(a, t.mask) for a, t in zip(alphas, targets, strict=True)])
    assert again == pytest.approx(report.mean_iou_after, abs=1e-6)
    assert again > np.mean(report.iou_last) + 0.3
    rep = json.loads(json.dumps(report.to_json()))
    assert rep["best_step"] == report.best_step and len(rep["iou_history"]) == len(hist)
    assert any(row["step"] == report.best_step for row in rep["curve"])
    from cagegs_ns.image.report import silhouette_report_png

    assert silhouette_report_png(report)[:8] == b"\x89PNG\r\n\x1a\n"


def test_patience_zero_runs_every_step_and_still_returns_the_best():
    d, cage, targets = _known_case(24)
    cfg = SilhouetteFitConfig(num_steps=12, backend="torch", mvc_samples=64, patience=0)
    stub = _FailingRenderer(len(targets), honest_steps=6)
    _, report = fit_cage_to_silhouettes(d, cage, targets, cfg, renderer=stub)
    assert not report.stopped_early and report.steps_run == 12 and len(report.iou_history) == 13
    assert report.best_step <= 6 and report.mean_iou_after == pytest.approx(max(report.iou_history))


def test_a_fit_that_cannot_improve_keeps_the_source_cage_and_says_so():
    d, cage, targets = _known_case(24)
    cfg = SilhouetteFitConfig(num_steps=10, backend="torch", mvc_samples=64, patience=3)
    stub = _FailingRenderer(len(targets), honest_steps=1)
    cage_fit, report = fit_cage_to_silhouettes(d, cage, targets, cfg, renderer=stub)
    assert report.best_step == 0 and torch.equal(cage_fit.verts, cage.verts.double())
    assert any("did not raise the mean IoU" in w for w in report.warnings)


# --------------------------------------------------------------------------------------------------
# a real splatfacto model: floaters fill the frame; the object alone does not
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lego(shared_data):
    from cagegs_ns.io.ply import read_gaussian_ply

    path = shared_data / LEGO
    if not path.is_file():
        pytest.skip(f"{path} is not available")
    return read_gaussian_ply(path)


def _lego_camera(size: int = 24):
    return look_at_camera(
        (3.2, -2.4, 2.2), (0.0, 0.0, 0.3), up=(0.0, 0.0, 1.0), fov_deg=45, width=size, height=size
    )


def test_floaters_covering_the_frame_warn_and_the_object_alone_is_rendered(lego):
    from cagegs_ns.image.target import source_cage_points
    from cagegs_ns.select import AxisBox

    cam = _lego_camera()
    target = torch.zeros(cam.height, cam.width)
    target[6:18, 8:16] = 1.0
    views = [SilhouetteTarget(target, cam, "side")]
    cfg = SilhouetteFitConfig(num_steps=0, backend="torch")
    lego = lego.index(torch.arange(0, lego.num, 20))  # every 20th Gaussian: floaters and all, less work
    cage_all = fit_template(icosphere(42), source_cage_points(lego), 0.1)
    _, everything = fit_cage_to_silhouettes(lego, cage_all, views, cfg)
    assert everything.source_coverage[0] > 0.5
    assert any("covers" in w and "floaters" in w for w in everything.warnings)

    obj = AxisBox.from_flag(LEGO_BOX).within(lego.means)
    idx = torch.nonzero(obj).squeeze(1)
    cage_obj = fit_template(icosphere(42), source_cage_points(lego.index(idx)), 0.1)
    _, alone = fit_cage_to_silhouettes(lego, cage_obj, views, cfg, objects=obj)
    assert alone.num_gaussians <= int(obj.sum()) and alone.num_not_object == lego.num - int(obj.sum())
    assert alone.source_coverage[0] < 0.5 and not any("covers" in w for w in alone.warnings)
    _, by_index = fit_cage_to_silhouettes(lego, cage_obj, views, cfg, objects=idx)
    assert by_index.num_gaussians == alone.num_gaussians


def _write_rgba(path, alpha: np.ndarray) -> None:
    from PIL import Image

    img = np.zeros(alpha.shape + (4,), np.uint8)
    img[..., 0] = 200
    img[..., 3] = np.clip(alpha * 255 + 0.5, 0, 255).astype(np.uint8)
    Image.fromarray(img).save(path)


def test_image_target_job_keeps_what_is_outside_the_cage(lego, shared_data, tmp_path):
    """ns-cage-deform --load-ply lego --target side.png --target-camera-json cam.json --crop-box ...:
    the object alone is fitted and the Gaussians outside its cage stay bitwise as they were."""
    from cagegs_ns.job import Job, Output, Runtime, SelectionSpec, Source, Target, run

    cam = _lego_camera(32)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_json()))
    alpha = np.zeros((32, 32))
    alpha[6:26, 11:21] = 1.0
    _write_rgba(tmp_path / "side.png", alpha)
    job = Job(
        source=Source(ply=shared_data / LEGO, up="z"),
        target=Target(path=tmp_path / "side.png", camera_json=tmp_path / "cam.json"),
        selection=SelectionSpec(crop_box=LEGO_BOX, num_samples=4000),
        output=Output(output_ply=tmp_path / "out.ply", report_png=False),
        runtime=Runtime(device="cpu", progress=False),
    )
    job.silhouette.num_steps = 4
    job.silhouette.mvc_samples = 64
    outcome = run(job)
    fit = outcome.report["image_target"]["fit"]
    assert fit["num_not_object"] > 0 and fit["num_gaussians"] < lego.num - fit["num_not_object"] + 1
    assert "best_step" in fit and len(fit["iou_history"]) == fit["steps_run"] + 1
    assert outcome.report["outside_source_cage"] > 10_000  # the floaters
    far = lego.means.norm(dim=1) > 3.0  # far outside the lego's cage
    assert int(far.sum()) > 1000
    assert torch.equal(outcome.splats.means[far], lego.means[far])  # not extrapolated
    assert torch.equal(outcome.splats.opacities[far], lego.opacities[far])


# --------------------------------------------------------------------------------------------------
# CUDA: gsplat on the real lego, a chair's silhouette from a training camera
# --------------------------------------------------------------------------------------------------


def _chair_silhouette(shared_data, cam, box, device):
    """[H, W] mask of a chair mesh's surface, standing where the lego's box is, seen by ``cam``."""
    from cagegs_ns.targets import load_target

    mesh = shared_data / "meshes" / "chair" / "gonzalez2018" / "ChairNoArms1.obj"
    if not mesh.is_file():
        pytest.skip(f"{mesh} is not available")
    pts = load_target(mesh, num_samples=40_000, up="y").points
    pts = torch.stack([pts[:, 0], -pts[:, 2], pts[:, 1]], 1)  # y up -> the lego's z up
    lo, hi = torch.tensor(box[:3], dtype=F64), torch.tensor(box[3:], dtype=F64)
    plo, phi = pts.amin(0), pts.amax(0)
    pts = (pts - (plo + phi) / 2) * float(0.9 * (hi - lo)[2] / (phi - plo)[2]) + (lo + hi) / 2
    n = pts.shape[0]
    covs = torch.eye(3, dtype=F64).expand(n, 3, 3) * 0.015**2
    with torch.no_grad():
        alpha = render_alpha(
            pts.to(device), covs.to(device), torch.full((n,), 0.9, dtype=F64, device=device), cam
        )
    return (alpha > 0.5).float()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gsplat_fit_of_the_real_lego_to_a_chair_keeps_its_best_step(lego, shared_data, capsys):
    """The lego (a 3000-step splatfacto model) fitted to a chair's silhouette from training camera
    12 with gsplat: the cage returned is the one of the best IoU of the curve (re-rendered, it has
    that IoU), with and without early stopping, and when the curve falls."""
    from cagegs_ns.cameras import PinholeCamera
    from cagegs_ns.image.target import source_cage_points
    from cagegs_ns.select import AxisBox

    meta_path = shared_data / "multiview" / "lego" / "transforms_train.json"
    if not meta_path.is_file():
        pytest.skip(f"{meta_path} is not available")
    meta = json.loads(meta_path.read_text())
    dev = torch.device("cuda")
    focal = 0.5 * 800 / math.tan(0.5 * meta["camera_angle_x"])
    c2w = torch.tensor(meta["frames"][12]["transform_matrix"], dtype=F64)
    cam = PinholeCamera.from_pose(c2w, focal, focal, 400.0, 400.0, 800, 800, "opengl").resized(256, 256)
    mask = _chair_silhouette(shared_data, cam, LEGO_BOX, dev)
    obj = AxisBox.from_flag(LEGO_BOX).within(lego.means)
    cage = fit_template(icosphere(42), source_cage_points(lego.index(torch.nonzero(obj).squeeze(1))), 0.1)
    splats = lego.to(dev)
    views = [SilhouetteTarget(mask, cam, "chair from camera 12")]

    def returned_iou(cage_fit):
        d = LinearCageDeformer.from_splats(
            splats.index(torch.nonzero(obj).squeeze(1).to(dev)), cage, dtype=torch.float32, device=dev
        )
        keep = d.inside & (d.opacities >= 0.01)
        d = d.index(keep)
        with torch.no_grad():
            alpha = render_silhouettes(d, cage_fit.verts.to(dev), [cam], "gsplat")[0]
        return iou(alpha, mask)

    for cfg in (SilhouetteFitConfig(patience=0), SilhouetteFitConfig()):
        cage_fit, report = fit_cage_to_silhouettes(splats, cage, views, cfg, device=dev, objects=obj)
        hist = np.array(report.iou_history)
        with capsys.disabled():
            print(
                f"\n[gsplat, lego -> chair, patience {cfg.patience}] IoU {hist[0]:.3f} -> best {hist.max():.3f} "
                f"at step {report.best_step}, last {hist[-1]:.3f} at step {report.steps_run}; "
                f"every 25 steps: {np.round(hist[::25], 3).tolist()}"
            )
        assert report.backend == "gsplat" and report.best_step == int(np.argmax(hist))
        assert hist.max() > hist[0] + 0.05
        assert returned_iou(cage_fit) == pytest.approx(float(hist.max()), abs=5e-3)
        assert report.mean_iou_after >= hist[-1]

    # a curve that surely falls: the same gsplat renders, faint after 40 steps
    def falling(means, covs, opacities, camera, calls=[0]):  # noqa: B006 (a call counter)
        calls[0] += 1
        alpha = render_alpha(means, covs, opacities, camera, "gsplat")
        return alpha if calls[0] <= 40 else alpha * 0.4

    cage_fit, report = fit_cage_to_silhouettes(
        splats, cage, views, SilhouetteFitConfig(patience=20), device=dev, objects=obj, renderer=falling
    )
    hist = np.array(report.iou_history)
    assert report.stopped_early and report.best_step < 40 and hist[-1] < hist.max() - 0.3
    assert returned_iou(cage_fit) == pytest.approx(float(hist.max()), abs=5e-3)
