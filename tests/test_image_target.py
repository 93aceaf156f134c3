"""Image targets: masks, cameras, MVC gradients, the alpha renderers and the silhouette fit.

Everything but the gsplat renderer runs on the CPU; CUDA-only tests skip without a GPU.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from cagegs_ns.cage.known_map import known_cage_map
from cagegs_ns.cage.template import fit_template, icosphere
from cagegs_ns.cameras import (
    PinholeCamera,
    camera_from_dict,
    circle_cameras,
    load_camera_json,
    look_at_camera,
)
from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import (
    SilhouetteFitConfig,
    SilhouetteTarget,
    fit_cage_to_silhouettes,
    relative_cage_error,
    render_silhouettes,
    uniform_laplacian,
)
from cagegs_ns.image.linear_deform import LinearCageDeformer, mvc_gradients
from cagegs_ns.image.mask import extract_mask, load_mask
from cagegs_ns.image.render import project_gaussians, render_alpha
from cagegs_ns.image.target import classify_target, resolve_image_or_text_target, run_silhouette_fit
from cagegs_ns.ops.mvc import mean_value_coordinates
from cagegs_ns.types import Cage, Splats

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
F64 = torch.float64


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small dense tensors: one intra-op thread is several times faster on a shared CPU."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _blob_splats(n: int = 200, seed: int = 0, scale: float = 0.06) -> Splats:
    """n round Gaussians on the surface of an ellipsoid (0.5, 0.7, 0.35), opaque."""
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=1)
    means = d * torch.tensor([0.5, 0.7, 0.35], dtype=F64)
    return Splats(
        means=means.float(),
        quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1),
        scales=torch.full((n, 3), math.log(scale)),
        opacities=torch.full((n, 1), 3.0),
        features_dc=torch.zeros(n, 3),
        features_rest=torch.zeros(n, 0, 3),
    )


def _known_map(verts: torch.Tensor) -> torch.Tensor:
    """Stretch along y, bend x with height, taper z: smooth and non-affine."""
    return known_cage_map(verts, axis=1, bend_axis=0, stretch=1.25, bend=0.15, taper=-0.15, bend_offset=1.0)


# --------------------------------------------------------------------------------------------------
# masks
# --------------------------------------------------------------------------------------------------


def test_mask_from_alpha_channel_is_soft_alpha():
    img = np.zeros((8, 10, 4), np.uint8)
    img[..., :3] = 200
    img[2:5, 3:7, 3] = 255
    img[5, 3, 3] = 128
    tm = extract_mask(img)
    assert tm.method == "alpha"
    assert tm.mask.shape == (8, 10)
    assert float(tm.mask[3, 4]) == 1.0 and float(tm.mask[0, 0]) == 0.0
    assert abs(float(tm.mask[5, 3]) - 128 / 255) < 1e-6


def test_mask_from_background_colour():
    img = np.full((12, 12, 3), 255, np.uint8)
    img[3:9, 4:8] = (30, 120, 200)
    img[1, 1] = (250, 250, 250)  # within the tolerance of white
    tm = extract_mask(img)
    assert tm.method == "background" and tm.background == (1.0, 1.0, 1.0)
    expect = np.zeros((12, 12), np.float32)
    expect[3:9, 4:8] = 1
    np.testing.assert_array_equal(tm.mask.numpy(), expect)
    # an opaque alpha channel falls back to the background rule; a given background wins
    rgba = np.concatenate([img, np.full((12, 12, 1), 255, np.uint8)], 2)
    assert extract_mask(rgba).method == "background"
    black_bg = extract_mask(img, background=(30 / 255, 120 / 255, 200 / 255), tolerance=0.05)
    assert float(black_bg.mask[5, 5]) == 0.0 and float(black_bg.mask[0, 0]) == 1.0


def test_mask_errors():
    with pytest.raises(ValueError, match="no foreground"):
        extract_mask(np.full((6, 6, 3), 255, np.uint8))
    full = np.full((6, 6, 3), 255, np.uint8)
    with pytest.raises(ValueError, match="whole target image is foreground"):
        extract_mask(full, background=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="tolerance must be in"):
        extract_mask(full, tolerance=1.5)
    with pytest.raises(ValueError, match="float images must be in"):
        extract_mask(np.full((4, 4, 3), 2.0))


def test_load_mask_from_png(tmp_path):
    from PIL import Image

    rgba = np.zeros((16, 20, 4), np.uint8)
    rgba[4:12, 5:15] = (255, 0, 0, 255)
    Image.fromarray(rgba).save(tmp_path / "t.png")
    tm = load_mask(tmp_path / "t.png")
    assert tm.method == "alpha" and float(tm.mask.sum()) == 80.0
    with pytest.raises(FileNotFoundError, match="target image not found"):
        load_mask(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="not a readable image"):
        load_mask(tmp_path / "bad.png")


# --------------------------------------------------------------------------------------------------
# cameras
# --------------------------------------------------------------------------------------------------


def _gl_look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Reference OpenGL camera-to-world (nerfstudio/Blender): x right, y up, looking along -z."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, np.cross(right, fwd), -fwd, eye
    return c2w


def test_camera_json_conventions_agree(tmp_path):
    gl = _gl_look_at((0.4, 0.5, 3.0), (0.0, 0.1, 0.0))
    base = {"fx": 50.0, "fy": 52.0, "cx": 16.0, "cy": 15.0, "width": 32, "height": 30}
    cam_gl = camera_from_dict({**base, "camera_to_world": gl.tolist(), "convention": "opengl"})
    cv = gl @ np.diag([1.0, -1.0, -1.0, 1.0])
    cam_cv = camera_from_dict({**base, "camera_to_world": cv[:3].tolist(), "convention": "opencv"})
    torch.testing.assert_close(cam_gl.camera_to_world, cam_cv.camera_to_world)
    # nerfstudio transforms.json aliases, and a list of cameras
    alias = {
        "fl_x": 50.0,
        "fl_y": 52.0,
        "cx": 16.0,
        "cy": 15.0,
        "w": 32,
        "h": 30,
        "transform_matrix": gl.tolist(),
    }
    path = tmp_path / "cams.json"
    path.write_text(
        json.dumps({"cameras": [alias, {**base, "camera_to_world": cv.tolist(), "convention": "opencv"}]})
    )
    cams = load_camera_json(path)
    assert len(cams) == 2
    torch.testing.assert_close(cams[0].world_to_camera(), cams[1].world_to_camera())
    torch.testing.assert_close(cams[0].world_to_camera() @ cams[0].camera_to_world, torch.eye(4, dtype=F64))
    # a scene point ahead of the camera has positive depth; the look-at target is near the centre
    uv, depth = cam_gl.project(torch.tensor([[0.0, 0.1, 0.0]], dtype=F64))
    assert float(depth[0]) > 0
    torch.testing.assert_close(uv[0], torch.tensor([16.0, 15.0], dtype=F64))


def test_projection_matches_the_opengl_image_convention():
    """Right of the camera → larger u; world up → smaller v (image rows go down), as in nerfstudio."""
    gl = _gl_look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    cam = PinholeCamera.from_pose(torch.tensor(gl), 40.0, 40.0, 20.0, 20.0, 40, 40, "opengl")
    uv, _ = cam.project(torch.tensor([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0]], dtype=F64))
    # reference: OpenGL camera coordinates (x right, y up, -z forward) → u = cx + f x / d, v = cy - f y / d
    pc = (np.linalg.inv(gl) @ np.array([[0.3, 0, 0, 1], [0, 0.3, 0, 1]]).T).T
    d = -pc[:, 2]
    ref = np.stack([20 + 40 * pc[:, 0] / d, 20 - 40 * pc[:, 1] / d], 1)
    np.testing.assert_allclose(uv.numpy(), ref, atol=1e-12)
    assert float(uv[0, 0]) > 20 and float(uv[1, 1]) < 20


def test_camera_json_errors(tmp_path):
    good = {
        "fx": 50,
        "fy": 50,
        "cx": 16,
        "cy": 16,
        "width": 32,
        "height": 32,
        "camera_to_world": np.eye(4).tolist(),
    }
    with pytest.raises(ValueError, match=r"lacks \['fy'\]"):
        camera_from_dict({k: v for k, v in good.items() if k != "fy"})
    with pytest.raises(ValueError, match="not a rotation"):
        camera_from_dict({**good, "camera_to_world": (2 * np.eye(4)).tolist()})
    with pytest.raises(ValueError, match="convention must be"):
        camera_from_dict({**good, "convention": "dx"})
    with pytest.raises(ValueError, match="fx must be a positive"):
        camera_from_dict({**good, "fx": -1})
    with pytest.raises(ValueError, match="must be 4x4 or 3x4"):
        camera_from_dict({**good, "camera_to_world": [[1, 0], [0, 1]]})
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not a JSON file"):
        load_camera_json(tmp_path / "bad.json")
    with pytest.raises(CageGSError, match="frame 'dataset' needs"):
        camera_from_dict({**good, "frame": "dataset"})


def test_camera_json_dataset_frame(tmp_path):
    (tmp_path / "config.yml").write_text("")
    tf = np.eye(4)[:3]
    tf[:, 3] = (0.1, -0.2, 0.3)
    (tmp_path / "dataparser_transforms.json").write_text(json.dumps({"transform": tf.tolist(), "scale": 0.5}))
    gl = _gl_look_at((1.0, 0.0, 3.0), (0.0, 0.0, 0.0))
    data = {"fx": 50, "fy": 50, "cx": 16, "cy": 16, "width": 32, "height": 32, "camera_to_world": gl.tolist()}
    cam = camera_from_dict({**data, "frame": "dataset"}, run_config=tmp_path / "config.yml")
    expect = gl[:3, 3] + tf[:, 3]
    np.testing.assert_allclose(cam.camera_to_world[:3, 3].numpy(), 0.5 * expect, atol=1e-12)


def test_resized_camera_keeps_the_image_of_a_point():
    cam = look_at_camera((0.3, 0.4, 2.5), (0.0, 0.0, 0.0), width=40, height=30)
    small = cam.resized(20, 15)
    p = torch.tensor([[0.1, -0.2, 0.05]], dtype=F64)
    uv, _ = cam.project(p)
    uv2, _ = small.project(p)
    torch.testing.assert_close(uv2, uv * 0.5)


def test_rendered_blob_lands_where_the_camera_projects_it():
    """A tiny opaque Gaussian is drawn in the pixel that contains its projected centre."""
    cam = look_at_camera((0.6, 0.5, 2.8), (0.0, 0.0, 0.0), width=40, height=32)
    for p in ([0.013, 0.021, 0.0], [0.25, -0.1, 0.1], [-0.3, 0.2, -0.2]):
        mean = torch.tensor([p], dtype=F64)
        cov = torch.eye(3, dtype=F64)[None] * 1e-6
        alpha = render_alpha(mean, cov, torch.tensor([0.9], dtype=F64), cam, backend="torch")
        uv, _ = cam.project(mean)
        u, v = float(uv[0, 0]), float(uv[0, 1])
        row, col = divmod(int(alpha.argmax()), cam.width)
        assert (row, col) == (int(math.floor(v)), int(math.floor(u)))


# --------------------------------------------------------------------------------------------------
# MVC gradients and the linear deformer
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_case():
    splats = _blob_splats(60, seed=1)
    cage = fit_template(icosphere(42), splats.means.double(), 0.1)
    return splats, cage


def test_mvc_gradients_match_finite_differences(small_case):
    splats, cage = small_case
    pts = splats.means[:25].double()
    phi, grad = mvc_gradients(pts, cage.verts, cage.faces, chunk_elements=800)  # several chunks
    ref_phi, _ = mean_value_coordinates(pts, cage.verts, cage.faces)
    torch.testing.assert_close(phi, ref_phi, atol=1e-14, rtol=0)
    h = 1e-6
    for b in range(3):
        e = torch.zeros(3, dtype=F64)
        e[b] = h
        fd = (
            mean_value_coordinates(pts + e, cage.verts, cage.faces)[0]
            - mean_value_coordinates(pts - e, cage.verts, cage.faces)[0]
        ) / (2 * h)
        torch.testing.assert_close(grad[..., b], fd, atol=1e-7, rtol=1e-6)
    # linear precision: sum_i v_i ⊗ grad phi_i = I, and rows of grad sum to 0
    jac = torch.einsum("nib,ia->nab", grad, cage.verts)
    torch.testing.assert_close(jac, torch.eye(3, dtype=F64).expand_as(jac), atol=1e-11, rtol=0)
    torch.testing.assert_close(grad.sum(1), torch.zeros(25, 3, dtype=F64), atol=1e-11, rtol=0)


def test_linear_deformer_identity_and_affine(small_case):
    splats, cage = small_case
    d = LinearCageDeformer.from_splats(splats, cage, dtype=F64)
    assert bool(d.inside.all())
    means, covs = d.deform(cage.verts)
    torch.testing.assert_close(means, splats.means.double(), atol=1e-6, rtol=0)
    from cagegs_ns.ops.quaternion import quat_to_rotmat

    rot = quat_to_rotmat(splats.quats.double())
    s2 = torch.exp(2 * splats.scales.double())
    ref = rot @ torch.diag_embed(s2) @ rot.transpose(1, 2)
    torch.testing.assert_close(covs, ref, atol=1e-12, rtol=1e-9)
    a = torch.tensor([[1.2, 0.3, 0.0], [0.0, 0.8, 0.1], [0.2, 0.0, 1.1]], dtype=F64)
    t = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    verts = cage.verts @ a.T + t
    torch.testing.assert_close(d.jacobians(verts), a.expand(d.num, 3, 3), atol=1e-10, rtol=0)
    torch.testing.assert_close(d.means(verts), splats.means.double() @ a.T + t, atol=1e-6, rtol=0)
    torch.testing.assert_close(d.covariances(verts), a @ ref @ a.T, atol=1e-10, rtol=1e-8)


# --------------------------------------------------------------------------------------------------
# the CPU renderer
# --------------------------------------------------------------------------------------------------


def _naive_alpha(means, covs, opac, cam: PinholeCamera, eps2d=0.3) -> np.ndarray:
    """Per pixel, per Gaussian, front to back (gsplat classic rules), in float64 numpy."""
    w2c = cam.world_to_camera().numpy()
    mc = means @ w2c[:3, :3].T + w2c[:3, 3]
    out = np.zeros((cam.height, cam.width))
    order = np.argsort(mc[:, 2])
    for i in range(cam.height):
        for j in range(cam.width):
            px, py = j + 0.5, i + 0.5
            trans = 1.0
            for n in order:
                x, y, z = mc[n]
                if z <= 0.01:
                    continue
                lim_x = 1.3 * 0.5 * cam.width / cam.fx  # cx = W/2 here, so both limits are equal
                lim_y = 1.3 * 0.5 * cam.height / cam.fy
                xc, yc = z * np.clip(x / z, -lim_x, lim_x), z * np.clip(y / z, -lim_y, lim_y)
                jac = np.array([[cam.fx / z, 0, -cam.fx * xc / z**2], [0, cam.fy / z, -cam.fy * yc / z**2]])
                cov2 = jac @ (w2c[:3, :3] @ covs[n] @ w2c[:3, :3].T) @ jac.T + eps2d * np.eye(2)
                conic = np.linalg.inv(cov2)
                d = np.array([px - (cam.fx * x / z + cam.cx), py - (cam.fy * y / z + cam.cy)])
                sigma = 0.5 * d @ conic @ d
                a = min(0.999, opac[n] * math.exp(-sigma))
                if sigma < 0 or a < 1 / 255:
                    continue
                trans *= 1 - a
            out[i, j] = 1 - trans
    return out


def test_torch_renderer_matches_a_naive_reference():
    g = torch.Generator().manual_seed(3)
    n = 12
    means = torch.randn(n, 3, generator=g, dtype=F64) * 0.3
    a = torch.randn(n, 3, 3, generator=g, dtype=F64) * 0.08
    covs = a @ a.transpose(1, 2) + 1e-5 * torch.eye(3, dtype=F64)
    opac = torch.rand(n, generator=g, dtype=F64) * 0.9 + 0.05
    cam = look_at_camera((0.5, 0.4, 2.5), (0.0, 0.0, 0.0), width=16, height=14, fov_deg=45)
    alpha = render_alpha(means, covs, opac, cam, backend="torch")
    ref = _naive_alpha(means.numpy(), covs.numpy(), opac.numpy(), cam)
    np.testing.assert_allclose(alpha.numpy(), ref, atol=1e-12)
    assert float(alpha.max()) > 0.5


def test_projection_matches_gsplat_reference():
    gsplat_ref = pytest.importorskip("gsplat.cuda._torch_impl")
    g = torch.Generator().manual_seed(4)
    means = torch.randn(30, 3, generator=g, dtype=F64) * 0.4
    a = torch.randn(30, 3, 3, generator=g, dtype=F64) * 0.05
    covs = a @ a.transpose(1, 2)
    cam = look_at_camera((0.2, -0.3, 2.0), (0.0, 0.0, 0.0), width=24, height=20)
    m2, conics, depth = project_gaussians(means, covs, cam)
    _, m2g, dg, cg, _ = gsplat_ref._fully_fused_projection(
        means, covs, cam.world_to_camera()[None], cam.intrinsics()[None], 24, 20
    )
    torch.testing.assert_close(m2, m2g[0])
    torch.testing.assert_close(conics, cg[0])
    torch.testing.assert_close(depth, dg[0])


def test_gradients_flow_into_cage_vertices(small_case):
    splats, cage = small_case
    d = LinearCageDeformer.from_splats(splats, cage, dtype=F64)
    cam = look_at_camera((0.0, 0.3, 2.6), (0.0, 0.0, 0.0), width=20, height=20)
    target = torch.zeros(20, 20, dtype=F64)
    target[4:16, 6:14] = 1

    def loss(offsets):
        alpha = render_silhouettes(d, cage.verts + offsets, [cam], backend="torch")[0]
        return (alpha - target).square().mean()

    offsets = torch.zeros_like(cage.verts, requires_grad=True)
    loss(offsets).backward()
    grad = offsets.grad
    assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0
    # directional derivative vs a central difference
    direction = torch.randn(cage.verts.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    h = 1e-6
    with torch.no_grad():
        fd = (loss(h * direction) - loss(-h * direction)) / (2 * h)
    assert abs(float((grad * direction).sum()) - float(fd)) <= 1e-5 * max(1.0, abs(float(fd)))


def test_laplacian_of_constant_offsets_is_zero():
    cage = icosphere(42)
    lap = uniform_laplacian(cage.faces, cage.num_verts)
    torch.testing.assert_close(lap @ torch.ones(42, 3, dtype=F64), torch.zeros(42, 3, dtype=F64))


# --------------------------------------------------------------------------------------------------
# the silhouette fit on a known cage deformation
# --------------------------------------------------------------------------------------------------


def test_silhouette_fit_recovers_a_known_cage_deformation(capsys):
    splats = _blob_splats(200, seed=0, scale=0.07)
    cage = fit_template(icosphere(42), splats.means.double(), 0.1)
    cage_true = Cage(_known_map(cage.verts), cage.faces)
    d = LinearCageDeformer.from_splats(splats, cage, dtype=torch.float32)
    center = (cage.verts.amax(0) + cage.verts.amin(0)) / 2
    cams = circle_cameras(center, 3.0, 3, size=32, fov_deg=45, elevation_deg=20, start_deg=30)
    with torch.no_grad():
        masks = render_silhouettes(d, cage_true.verts, cams, backend="torch")
    targets = [SilhouetteTarget(m, c, c.name) for m, c in zip(masks, cams, strict=True)]
    cfg = SilhouetteFitConfig(num_steps=60, backend="torch", mvc_samples=128, log_every=10)
    cage_fit, report = fit_cage_to_silhouettes(d, cage, targets, cfg)
    err_before = relative_cage_error(cage, cage_true)
    err_after = relative_cage_error(cage_fit, cage_true)
    with capsys.disabled():
        print(
            f"\n[silhouette fit, CPU] IoU {report.mean_iou_before:.3f} -> {report.mean_iou_after:.3f}; "
            f"cage RMS error / half-diagonal {err_before:.4f} -> {err_after:.4f} ({report.seconds:.1f}s)"
        )
    assert report.mean_iou_after > max(0.95, report.mean_iou_before + 0.1)
    assert err_after < 0.6 * err_before
    assert report.loss_after < 0.2 * report.loss_before
    assert report.curve[0]["step"] == 0 and report.curve[-1]["step"] == 60
    json.dumps(report.to_json())
    from cagegs_ns.image.report import silhouette_report_png

    png = silhouette_report_png(report)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_fit_errors(small_case):
    splats, cage = small_case
    with pytest.raises(ValueError, match="at least one target view"):
        fit_cage_to_silhouettes(splats, cage, [], SilhouetteFitConfig(backend="torch"))
    cam = look_at_camera((0, 0, 3), (0, 0, 0), width=8, height=8)
    with pytest.raises(ValueError, match="mask is"):
        SilhouetteTarget(torch.zeros(6, 8), cam)
    with pytest.raises(ValueError, match="lr must be"):
        SilhouetteFitConfig(lr=0)
    with pytest.raises(ValueError, match="gsplat renderer needs CUDA"):
        render_alpha(torch.zeros(1, 3), torch.eye(3)[None], torch.ones(1), cam, backend="gsplat")


# --------------------------------------------------------------------------------------------------
# the pipeline integration
# --------------------------------------------------------------------------------------------------


def _write_rgba(path, alpha: np.ndarray) -> None:
    from PIL import Image

    img = np.zeros(alpha.shape + (4,), np.uint8)
    img[..., 0] = 200
    img[..., 3] = np.clip(alpha * 255 + 0.5, 0, 255).astype(np.uint8)
    Image.fromarray(img).save(path)


def test_classify_target_messages(tmp_path):
    img = tmp_path / "t.png"
    _write_rgba(img, np.eye(8))
    mesh = tmp_path / "m.obj"
    mesh.write_text("v 0 0 0\n")
    cam_json = tmp_path / "cam.json"
    cam = {"fx": 8, "fy": 8, "cx": 4, "cy": 4, "width": 8, "height": 8, "camera_to_world": np.eye(4).tolist()}
    cam_json.write_text(json.dumps(cam))
    assert classify_target(mesh) == "shape"
    assert classify_target(img, target_camera_json=cam_json) == "image"
    assert classify_target(img, target_camera=3, source_config=tmp_path / "config.yml") == "image"
    assert classify_target(img, image_proxy="inflate") == "proxy"  # no camera: the image becomes a shape
    with pytest.raises(CageGSError, match="need an image --target"):
        classify_target(mesh, target_camera=0)
    with pytest.raises(CageGSError, match="needs a source run"):
        classify_target(img, target_camera=0)
    with pytest.raises(CageGSError, match=r"2 target image\(s\) but 1"):
        classify_target([img, img], target_camera_json=cam_json)
    assert classify_target(None, target_text="a chair") == "proxy"  # shap-e, built in
    with pytest.raises(CageGSError, match="not both"):
        classify_target(img, target_camera=0, target_camera_json=cam_json, source_config=tmp_path / "c.yml")
    with pytest.raises(FileNotFoundError, match="--target not found"):
        classify_target(tmp_path / "nope.png", target_camera_json=cam_json)


def test_resolve_image_target_with_camera_json(tmp_path):
    cam = look_at_camera((0.0, 0.3, 2.6), (0.0, 0.0, 0.0), width=32, height=32)
    alpha = np.zeros((16, 16))
    alpha[4:12, 5:11] = 1.0
    _write_rgba(tmp_path / "t.png", alpha)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_json()))
    spec = resolve_image_or_text_target(tmp_path / "t.png", target_camera_json=tmp_path / "cam.json")
    assert len(spec.targets) == 1 and spec.mask_methods == ["alpha"]
    t = spec.targets[0]
    assert (t.camera.width, t.camera.height) == (16, 16) and t.camera.fx == pytest.approx(cam.fx / 2)
    assert any("rescaled" in n for n in spec.notes)
    json.dumps(spec.to_json())


def test_run_from_source_camera_of_example_run(example_run, tmp_path):
    """--target image.png --target-camera N on a real run: cameras from nerfstudio's dataparser."""
    from cagegs_ns.io.checkpoint import find_latest_checkpoint, load_splatfacto_checkpoint
    from cagegs_ns.ns.cameras import cameras_from_run

    [(cam, image_file)] = cameras_from_run(example_run, [1])
    meta = json.loads((example_run.parents[4] / "data" / "transforms.json").read_text())
    frame = next(f for f in meta["frames"] if image_file is not None and image_file.name in f["file_path"])
    gl = torch.tensor(frame["transform_matrix"], dtype=F64)
    torch.testing.assert_close(
        cam.camera_to_world, gl @ torch.diag(torch.tensor([1.0, -1, -1, 1], dtype=F64))
    )
    assert (cam.width, cam.height, cam.fx) == (meta["w"], meta["h"], pytest.approx(meta["fl_x"]))

    _, splats, _ = load_splatfacto_checkpoint(find_latest_checkpoint(example_run))
    splats = splats.index(torch.arange(0, splats.num, 4))  # 500 Gaussians keep the CPU render cheap
    cage = fit_template(icosphere(42), splats.means.double(), 0.1)
    d = LinearCageDeformer.from_splats(splats, cage, dtype=torch.float32)
    small = cam.resized(32, 32)
    with torch.no_grad():
        target = render_silhouettes(d, _known_map(cage.verts), [small], backend="torch")[0]
    _write_rgba(tmp_path / "target.png", target.numpy())
    from cagegs_ns.job.stages import _run_cameras

    spec = resolve_image_or_text_target(
        tmp_path / "target.png", target_camera=1, source_config=example_run, run_cameras=_run_cameras
    )
    cfg = SilhouetteFitConfig(num_steps=8, backend="torch", mvc_samples=64, log_every=4)
    fit = run_silhouette_fit(splats, spec, cfg, device="cpu", progress=False)
    assert fit.cage_dst.verts.shape == fit.cage_src.verts.shape
    assert fit.png is not None and fit.png[:4] == b"\x89PNG"
    rep = json.loads(json.dumps(fit.report_json))
    assert rep["fit"]["iou_after"][0] >= rep["fit"]["iou_before"][0]
    assert rep["targets"]["cameras"][0]["width"] == 32


# --------------------------------------------------------------------------------------------------
# CUDA: gsplat renderer
# --------------------------------------------------------------------------------------------------


@CUDA
def test_gsplat_backend_matches_torch_backend(small_case):
    splats, cage = small_case
    dev = torch.device("cuda")
    d = LinearCageDeformer.from_splats(splats, cage, dtype=torch.float32, device=dev)
    cam = look_at_camera((0.3, 0.3, 2.6), (0.0, 0.0, 0.0), width=48, height=40)
    target = torch.zeros(40, 48, device=dev)
    target[8:32, 12:36] = 1
    alphas, grads = {}, {}
    for backend in ("torch", "gsplat"):
        offsets = torch.zeros_like(cage.verts, device=dev, requires_grad=True)
        alpha = render_silhouettes(d, cage.verts.to(dev) + offsets, [cam], backend=backend)[0]
        (alpha.float() - target).square().mean().backward()
        alphas[backend], grads[backend] = alpha.detach().float(), offsets.grad
    assert float((alphas["torch"] - alphas["gsplat"]).abs().max()) < 0.02
    cos = torch.nn.functional.cosine_similarity(grads["torch"].flatten(), grads["gsplat"].flatten(), dim=0)
    assert float(cos) > 0.95


def test_cpu_guard_refuses_huge_fits(small_case, monkeypatch, tmp_path):
    import cagegs_ns.image.target as target_mod

    splats, _ = small_case
    cam = look_at_camera((0.0, 0.3, 2.6), (0.0, 0.0, 0.0), width=16, height=16)
    alpha = np.zeros((16, 16))
    alpha[4:12, 5:11] = 1.0
    _write_rgba(tmp_path / "t.png", alpha)
    (tmp_path / "cam.json").write_text(json.dumps(cam.to_json()))
    spec = resolve_image_or_text_target(tmp_path / "t.png", target_camera_json=tmp_path / "cam.json")
    monkeypatch.setattr(target_mod, "CPU_PAIR_LIMIT", 1000)
    with pytest.raises(CageGSError, match="on the CPU is too slow"):
        run_silhouette_fit(splats, spec, SilhouetteFitConfig(num_steps=1), device="cpu", progress=False)


@CUDA
def test_gsplat_silhouette_fit_recovers_a_known_cage_deformation(capsys):
    dev = torch.device("cuda")
    splats = _blob_splats(2000, seed=0, scale=0.04)
    cage = fit_template(icosphere(42), splats.means.double(), 0.1)
    cage_true = Cage(_known_map(cage.verts), cage.faces)
    d = LinearCageDeformer.from_splats(splats, cage, dtype=torch.float32, device=dev)
    center = (cage.verts.amax(0) + cage.verts.amin(0)) / 2
    cams = circle_cameras(center, 3.0, 3, size=128, fov_deg=45, elevation_deg=20, start_deg=30)
    with torch.no_grad():
        masks = render_silhouettes(d, cage_true.verts.to(dev), cams, backend="gsplat")
    targets = [SilhouetteTarget(m.float(), c, c.name) for m, c in zip(masks, cams, strict=True)]
    cage_fit, report = fit_cage_to_silhouettes(
        d, cage, targets, SilhouetteFitConfig(num_steps=200), device=dev
    )
    err_before, err_after = relative_cage_error(cage, cage_true), relative_cage_error(cage_fit, cage_true)
    with capsys.disabled():
        print(
            f"\n[silhouette fit, gsplat] IoU {report.mean_iou_before:.3f} -> {report.mean_iou_after:.3f}; "
            f"cage RMS error / half-diagonal {err_before:.4f} -> {err_after:.4f} ({report.seconds:.1f}s)"
        )
    assert report.backend == "gsplat"
    assert report.mean_iou_after > max(0.95, report.mean_iou_before + 0.1)
    assert err_after < 0.6 * err_before
