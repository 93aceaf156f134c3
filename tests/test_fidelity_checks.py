"""The fidelity benchmark's metrics on known answers, its self-checks (a ceiling that bounds every row,
a source that converged) and its CPU path (the tiled rasteriser, the exact affine deformation)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO

from cagegs_ns.eval.metrics import psnr, ssim


def _fidelity():
    spec = importlib.util.spec_from_file_location("fidelity", REPO / "benchmarks" / "gpu" / "fidelity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def fid():
    return _fidelity()


# ---------------------------------------------------------------------- the metric on known answers


def test_psnr_identical_images_and_a_known_noise_level():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 32, 40, 3, generator=g, dtype=torch.float64) * 0.6 + 0.2
    assert torch.isinf(psnr(img, img)).all()
    assert torch.allclose(ssim(img, img), torch.ones(2, dtype=torch.float64))
    # every pixel off by exactly ±sigma: MSE = sigma², PSNR = -20 log10(sigma)
    for sigma in (0.1, 0.03, 0.01):
        sign = torch.where(torch.rand(img.shape, generator=g) < 0.5, -1.0, 1.0).double()
        assert torch.allclose(
            psnr(img + sigma * sign, img), torch.full((2,), -20 * math.log10(sigma), dtype=torch.float64)
        )
    # Gaussian noise of sigma 0.02 (no clipping in [0.2, 0.8]): 33.98 dB up to sampling
    noisy = img + 0.02 * torch.randn(img.shape, generator=g, dtype=torch.float64)
    assert psnr(noisy, img).sub(-20 * math.log10(0.02)).abs().max() < 0.05
    # in a mask: only the masked pixels count
    mask = torch.zeros(2, 32, 40, dtype=torch.bool)
    mask[:, 8:24, 10:30] = True
    off = img.clone()
    off[:, :8] += 0.5  # outside the mask
    off[mask] += 0.1
    assert torch.allclose(psnr(off, img, mask=mask), torch.full((2,), 20.0, dtype=torch.float64))


@pytest.mark.parametrize("width", [1, 2, 4, 8])
def test_psnr_of_a_one_pixel_shift(width):
    """Vertical stripes ``width`` pixels wide, 0 and 1: a one-pixel shift changes 1 column in
    ``width``, by 1, so MSE = 1/width and PSNR = 10 log10(width)."""
    x = torch.arange(64)
    stripes = ((x // width) % 2).double()[None, :, None].expand(48, 64, 3).contiguous()
    shifted = torch.roll(stripes, 1, dims=1)
    assert float(psnr(shifted, stripes)) == pytest.approx(10 * math.log10(width), abs=1e-12)


def _silhouette(size: int) -> np.ndarray:
    """[1, size, size, 4] premultiplied RGBA of a tilted ellipse (the same shape at every size)."""
    c = (np.arange(size) + 0.5) / size - 0.5
    y, x = np.meshgrid(c, c, indexing="ij")
    a = math.radians(25.0)
    u, v = math.cos(a) * x + math.sin(a) * y, -math.sin(a) * x + math.cos(a) * y
    inside = (u / 0.32) ** 2 + (v / 0.14) ** 2 <= 1.0
    out = np.zeros((1, size, size, 4), np.float32)
    out[0, inside] = [0.5, 0.4, 0.3, 1.0]
    return out


def test_object_mask_covers_the_same_part_of_the_object_at_two_sizes(fid):
    small, large = fid.object_mask(_silhouette(256))[0], fid.object_mask(_silhouette(512))[0]
    assert fid.mask_grow_pixels(512) == fid.OBJECT_MASK_GROW and fid.mask_grow_pixels(256) == 1.5
    # the same fraction of the image
    assert float(small.double().mean()) == pytest.approx(float(large.double().mean()), rel=0.01)
    # and the same pixels: the large mask averaged over 2x2 blocks agrees with the small one
    down = large.double().view(256, 2, 256, 2).mean((1, 3)) > 0.5
    assert float((down ^ small).double().sum() / small.double().sum()) < 0.02
    # the mask contains the coverage and grows beyond it by the radius, no further
    cover = torch.from_numpy(_silhouette(512)[0, ..., 3] > 0.01)
    assert bool(large[cover].all()) and int(large.sum()) > int(cover.sum())
    assert torch.equal(fid.object_mask(_silhouette(512), grow=0)[0], cover)
    ring = fid.object_mask(_silhouette(512), grow=10)[0] & ~fid.object_mask(_silhouette(512), grow=9)[0]
    assert int(ring.sum()) > 0 and not bool(ring[cover].any())


# ---------------------------------------------------------------------- the self-checks


def _rows(**psnrs: float) -> list[dict]:
    return [{"method": k, "psnr_object": v} for k, v in psnrs.items()]


def test_bound_check_marks_a_row_above_the_ceiling_invalid(fid):
    ok = {
        "affine": {"rows": _rows(ours=29.8, position=27.0)},
        "mild": {"rows": _rows(ours=29.0, position=30.9)},
    }
    good = fid.bound_checks(30.0, ok, margin=1.0, affine_tol=0.5)
    assert good["valid"] and good["rows_above_ceiling"] == [] and good["affine_minus_ceiling_db"] == -0.2
    over = {**ok, "strong": {"rows": _rows(ours=31.2, position=29.0)}}
    bad = fid.bound_checks(30.0, over, margin=1.0, affine_tol=0.5)
    assert not bad["valid"]
    assert bad["rows_above_ceiling"] == [{"deformation": "strong", "method": "ours", "excess_db": 1.2}]
    off = {"affine": {"rows": _rows(ours=29.3)}}
    assert not fid.bound_checks(30.0, off, margin=1.0, affine_tol=0.5)["valid"]
    assert "affine" in fid.bound_checks(30.0, off, margin=1.0, affine_tol=0.5)["reasons"][0]


def test_source_check_flags_a_source_that_did_not_converge(fid):
    tv_good, tv_bad = {"psnr_object": 31.0}, {"psnr_object": 19.0}
    done = {"train_steps": 15000, "planned_steps": 15000, "full_resolution_step": 6000}
    assert fid.source_checks(done, tv_good, 512, 512, 25.0)["converged"]
    short = {**done, "train_steps": 4000, "stopped_by_time_limit": True}
    c = fid.source_checks(short, tv_good, 512, 512, 25.0)
    assert not c["converged"] and "4,000 of 15,000" in c["reasons"][0] and "time limit" in c["reasons"][0]
    assert "full resolution" in c["reasons"][1]
    # all planned steps, but a schedule that never reached full resolution (6,000 steps with the defaults)
    lowres = {"train_steps": 6000, "planned_steps": 6000, "full_resolution_step": 6000,
              "resolution_schedule": 3000, "num_downscales": 2}  # fmt: skip
    c = fid.source_checks(lowres, tv_good, 384, 384, 25.0)
    assert (
        not c["converged"]
        and c["reasons"] == [c["reasons"][0]]
        and "never trained at full" in c["reasons"][0]
    )
    c = fid.source_checks(done, tv_bad, 512, 512, 25.0)
    assert not c["converged"] and "below the floor of 25 dB" in c["reasons"][0]
    assert not fid.source_checks(done, tv_good, 384, 512, 25.0)["converged"]  # another size than trained


def test_run_schedule_reads_the_run_config(fid, example_run):
    sched = fid.run_schedule(example_run)
    assert sched["planned_steps"] > 0 and sched["resolution_schedule"] > 0 and sched["num_downscales"] >= 0
    assert sched["full_resolution_step"] == sched["resolution_schedule"] * sched["num_downscales"]
    assert fid.run_schedule(example_run.parent / "missing.yml") == {}


def test_markdown_states_the_checks(fid, tmp_path):
    row = {"method": "ours", "label": "ours", "psnr_object": 31.5, "ssim_object": 0.9, "psnr_union": 30.0,
           "psnr": 33.0, "lpips": None}  # fmt: skip
    obj = {
        "name": "box", "mesh": "procedural:box", "test_views": 2, "size": 64,
        "source": {"description": "stand-in"}, "ceiling": {"psnr_object": 30.0, "ssim_object": 0.95},
        "deformations": {"strong": {"rows": [row], "ceiling_at_this_framing": {"psnr_object": 31.0},
                                    "camera_distance_ratio": 1.6}},
    }  # fmt: skip
    obj["checks"] = {
        "source": fid.source_checks(
            {"train_steps": 10, "planned_steps": 20}, {"psnr_object": 28.0}, 64, 64, 25.0
        ),
        "bound": fid.bound_checks(30.0, obj["deformations"], 1.0, 0.5),
    }
    obj["checks"]["valid"] = obj["checks"]["bound"]["valid"]
    md = fid.write_markdown(
        {"device": "cpu", "background": "black", "valid": False, "objects": [obj]}, tmp_path / "r.md"
    )
    assert "**INVALID RESULT**" in md and "**INVALID**: strong / ours is 1.50 dB above the ceiling" in md
    assert "**Source not converged**: trained 10 of 20 planned steps" in md
    assert "ceiling at its framing 31.00 dB (cameras ×1.6 as far)" in md


# ---------------------------------------------------------------------- the CPU path


def test_tiled_rasteriser_equals_the_whole_image_one(fid):
    from cagegs_ns.cameras import orbit_cameras

    g = torch.Generator().manual_seed(3)
    n = 1500
    args = (
        torch.randn(n, 3, generator=g) * 0.5,
        torch.randn(n, 4, generator=g),
        torch.rand(n, 3, generator=g) * 0.05 + 0.005,
        torch.rand(n, generator=g),
        torch.randn(n, 16, 3, generator=g) * 0.3,
    )
    cams = orbit_cameras(1, np.zeros(3), 3.0, 40.0, 45, 38)
    vm, ks = fid._camera_matrices(cams, torch.device("cpu"))
    whole = fid._reference_rasterize(*args, vm[0], ks[0], 45, 38, tile=64, chunk=n)
    tiled = fid._reference_rasterize(*args, vm[0], ks[0], 45, 38, tile=7, chunk=100)
    assert float(whole[1].mean()) > 0.5  # the picture is mostly covered
    assert torch.allclose(whole[0], tiled[0], atol=1e-6) and torch.allclose(whole[1], tiled[1], atol=1e-6)


def test_antialiased_reference_scales_a_small_gaussians_opacity_as_gsplat(fid):
    """Mip-Splatting's 2D filter (gsplat's 'antialiased' mode): a Gaussian of screen variance v pixels²
    along both axes is drawn with variance v + ε and its opacity times sqrt(v² / (v + ε)²); the
    classic mode draws the same footprint at full opacity."""
    from cagegs_ns.cameras import orbit_cameras

    cams = orbit_cameras(1, np.zeros(3), 4.0, 40.0, 33, 33)
    vm, ks = fid._camera_matrices(cams, torch.device("cpu"))
    fx = float(ks[0][0, 0])
    sigma_px = 0.4
    args = (
        torch.zeros(1, 3),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.full((1, 3), sigma_px * 4.0 / fx),  # the centre is 4 from the camera: sigma_px pixels
        torch.tensor([0.9]),
        torch.full((1, 1, 3), 1.0),
    )
    classic = fid._reference_rasterize(*args, vm[0], ks[0], 33, 33)[1]
    aa = fid._reference_rasterize(*args, vm[0], ks[0], 33, 33, antialiased=True)[1]
    v = sigma_px**2
    assert float(classic.max()) == pytest.approx(0.9, rel=1e-3)  # the pixel centre is on the mean
    assert float(aa.max()) == pytest.approx(0.9 * v / (v + 0.3), rel=1e-3)
    seen = aa > 0.02  # the same footprint (up to the 1/255 cut-off, which a lower opacity reaches sooner)
    assert int(seen.sum()) >= 5
    assert torch.allclose((aa / aa.max())[seen], (classic / classic.max())[seen], atol=1e-6)


def test_affine_map_is_exact_for_the_cage_and_its_mvc_map(fid):
    from cagegs_ns.cage.template import icosphere
    from cagegs_ns.types import Cage

    cage = Cage(
        icosphere(162).verts.double() * torch.tensor([2.0, 0.8, 0.6], dtype=torch.float64),
        icosphere(162).faces,
    )
    moved = fid.affine_map(cage.verts, 0, 1, angle_deg=30.0, scale=(1.25, 0.8, 1.1))
    # a linear map: A = turn about y · diag(1.25, 0.8, 1.1), about the centre (here 0)
    a = math.radians(30.0)
    rot = torch.tensor(
        [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64
    )
    lin = rot @ torch.diag(torch.tensor([1.25, 0.8, 1.1], dtype=torch.float64))
    assert torch.allclose(moved, cage.verts @ lin.T, atol=1e-12)
    inner = torch.rand(200, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 0.5
    inner = inner * torch.tensor([2.0, 0.6, 0.4], dtype=torch.float64)
    mapped = fid.mvc_map(inner.numpy(), cage, Cage(moved, cage.faces))
    assert np.allclose(mapped, (inner @ lin.T).numpy(), atol=1e-9)


def _smooth_box_obj(folder: Path) -> tuple[Path, Path]:
    """A 2 x 0.9 x 0.7 box, each face textured with the same 4 x 4 cells of flat colour (large patches
    that a stand-in splat of small Gaussians reproduces except at the silhouette)."""
    from PIL import Image

    ext = np.array([1.0, 0.45, 0.35])
    verts, uvs, faces, k = [], [], [], 0
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            for ua, vb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[a], p[b] = sign * ext[axis], ua * ext[a], vb * ext[b]
                verts.append("v {:.6f} {:.6f} {:.6f}".format(*p))
                uvs.append(f"vt {(ua + 1) / 2:g} {(vb + 1) / 2:g}")
            faces += [
                f"f {k + 1}/{k + 1} {k + 2}/{k + 2} {k + 3}/{k + 3}",
                f"f {k + 1}/{k + 1} {k + 3}/{k + 3} {k + 4}/{k + 4}",
            ]
            k += 4
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "box.obj").write_text("\n".join(verts + uvs + faces) + "\n")
    cells = np.random.default_rng(1).uniform(0.15, 1.0, size=(4, 4, 3))
    Image.fromarray((np.kron(cells, np.ones((16, 16, 1))) * 255).astype(np.uint8)).save(folder / "tex.png")
    return folder / "box.obj", folder / "tex.png"


@pytest.fixture(scope="module")
def box_dataset(tmp_path_factory):
    fid = _fidelity()
    from cagegs_ns.eval.mesh_render import RendererUnavailable

    root = tmp_path_factory.mktemp("fidelity")
    obj, tex = _smooth_box_obj(root / "mesh")
    try:
        fid.write_dataset(root / "data_box", obj, tex, views=8, size=48, ssaa=2, max_edge=0.2)
    except RendererUnavailable as e:
        pytest.skip(f"no headless OpenGL here: {e}")
    return root / "data_box"


def test_cpu_dry_run_bounds_itself_and_the_affine_row_equals_the_ceiling(fid, box_dataset, tmp_path):
    fid.main(["evaluate", "--data", str(box_dataset), "--reference-splats", "6000", "--test-views", "6",
              "--deformations", "affine", "strong", "--methods", "ours", "bbox", "--ceiling-floor", "10",
              "--out", str(tmp_path), "--name", "box", "--tag", "t"])  # fmt: skip
    res = json.loads((tmp_path / "fidelity_cpu_t.json").read_text())
    obj = res["objects"][0]
    ceiling = obj["ceiling"]["psnr_object"]
    aff = {r["method"]: r["psnr_object"] for r in obj["deformations"]["affine"]["rows"]}
    # the known answer: exact for ours, so on the ceiling; bounding-box scaling cannot turn, and is not
    assert abs(aff["ours"] - ceiling) <= fid.AFFINE_TOLERANCE_DB
    assert aff["bbox"] < ceiling - 2.0
    assert obj["deformations"]["affine"]["camera_distance_ratio"] == pytest.approx(1.0, abs=0.02)
    ch = obj["checks"]
    assert ch["bound"]["affine_minus_ceiling_db"] == pytest.approx(aff["ours"] - ceiling, abs=1e-3)
    assert ch["valid"] == (not ch["bound"]["rows_above_ceiling"]) and res["valid"] == ch["valid"]
    assert ch["source"]["train_view_ceiling_db"] > 10 and ch["converged"]
    strong = obj["deformations"]["strong"]
    assert strong["camera_distance_ratio"] > 1.2 and "psnr_object" in strong["ceiling_at_this_framing"]
    md = (tmp_path / "fidelity_cpu_t.md").read_text()
    assert "Affine map (exact for ours)" in md and ("**Valid**" in md or "**INVALID**" in md)
    assert (tmp_path / "fidelity_box_t.png").stat().st_size > 5000
    assert [p.name for p in tmp_path.glob("fidelity_box*.png")] == ["fidelity_box_t.png"]  # grids: --grids
