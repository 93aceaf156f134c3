"""The deformation pipeline on Splats: invariants, λ linearity, policies, baselines, robustness."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh
from _reference import covariance as _covariance

from cagegs_ns.cage.known_map import wavy_cage_map
from cagegs_ns.ops.covariance import polar_rotation
from cagegs_ns.ops.deform import (
    DeformField,
    DeformSettings,
    FastDeformGraph,
    _fast_core,
    apply_deformation,
    apply_deformation_fast,
    compute_deformation,
    deform_splats,
    interpolate_cage,
)
from cagegs_ns.ops.quaternion import quat_to_rotmat
from cagegs_ns.ops.sh import rotate_sh
from cagegs_ns.types import Cage, Splats

F64 = torch.float64


def _ico_cage() -> Cage:
    mesh = trimesh.creation.icosphere(subdivisions=1)
    return Cage(torch.tensor(mesh.vertices, dtype=F64), torch.tensor(mesh.faces, dtype=torch.int64))


def _box_cage() -> Cage:
    mesh = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    return Cage(torch.tensor(mesh.vertices, dtype=F64), torch.tensor(mesh.faces, dtype=torch.int64))


def _bent(cage: Cage) -> Cage:
    return cage.with_verts(wavy_cage_map(cage.verts))


def _splats(n: int, seed: int, degree: int = 3, radius: float = 0.7, dtype=F64, device="cpu") -> Splats:
    g = torch.Generator().manual_seed(seed)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)
    means = dirs * radius * torch.rand(n, 1, generator=g, dtype=F64) ** (1 / 3)
    splats = Splats(
        means=means,
        quats=torch.randn(n, 4, generator=g, dtype=F64) * 2,
        scales=torch.randn(n, 3, generator=g, dtype=F64) - 4,
        opacities=torch.randn(n, 1, generator=g, dtype=F64),
        features_dc=torch.randn(n, 3, generator=g, dtype=F64),
        features_rest=torch.randn(n, (degree + 1) ** 2 - 1, 3, generator=g, dtype=F64),
    )
    return splats.to(device=device, dtype=dtype)


def _cov(splats: Splats) -> torch.Tensor:
    return _covariance(splats.quats, splats.scales)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs().amax((-1, -2)) / b.abs().amax((-1, -2))).max())


def test_identity_cage_changes_nothing(device):
    cage = _ico_cage().to(device)
    splats = _splats(200, seed=0, device=device)
    out, field, stats = deform_splats(splats, cage, cage)
    assert torch.equal(out.means, splats.means)
    assert torch.equal(field.jacobian, torch.eye(3, dtype=F64, device=device).expand(200, 3, 3))
    assert _rel(_cov(out), _cov(splats)) < 1e-12
    assert (out.features_rest - splats.features_rest).abs().max() < 1e-12
    assert out.opacities is splats.opacities and out.features_dc is splats.features_dc
    assert stats["det_nonpositive"] == 0 and stats["nonfinite_inputs"] == 0 and stats["num_outside"] == 0
    assert set(stats["timings"]) == {"mvc_jacobian", "covariance_sh", "total"}


def test_affine_cage_maps_everything_exactly(device):
    cage = _ico_cage()
    rot = quat_to_rotmat(torch.tensor([0.9, 0.2, -0.3, 0.25], dtype=F64))
    a = rot @ torch.diag(torch.tensor([1.5, 0.7, 1.1], dtype=F64))
    t = torch.tensor([0.5, -1.0, 2.0], dtype=F64)
    dst = cage.with_verts(cage.verts @ a.T + t)
    splats = _splats(150, seed=1, device=device)
    out, field, _ = deform_splats(splats, cage.to(device), dst.to(device))
    a_d, t_d = a.to(device), t.to(device)
    assert (out.means - (splats.means @ a_d.T + t_d)).abs().max() < 1e-10
    assert (field.jacobian - a_d).abs().max() < 1e-10
    assert _rel(_cov(out), a_d @ _cov(splats) @ a_d.T) < 1e-10
    ref_sh = rotate_sh(splats.features_rest, polar_rotation(a_d).expand(150, 3, 3))
    assert (out.features_rest - ref_sh).abs().max() < 1e-10
    assert (polar_rotation(a) - rot).abs().max() < 1e-12  # the SH rotation is the cage's rotation


def test_lambda_endpoints_and_linearity():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(120, seed=2)
    field = compute_deformation(splats.means, cage, dst)
    out0, _ = apply_deformation(splats, field, 0.0)
    assert torch.equal(out0.means, splats.means)
    assert _rel(_cov(out0), _cov(splats)) < 1e-12
    assert (out0.features_rest - splats.features_rest).abs().max() < 1e-12
    out1, _ = apply_deformation(splats, field, 1.0)
    assert torch.equal(out1.means, field.deformed_means)
    for lam in (0.5, -0.3, 1.4):
        # The λ shortcut equals a fresh MVC evaluation with the interpolated cage C(λ).
        fresh = compute_deformation(splats.means, cage, interpolate_cage(cage, dst, lam))
        out, _ = apply_deformation(splats, field, lam)
        assert (out.means - fresh.deformed_means).abs().max() < 1e-12
        jac_lam = lam * field.jacobian + (1 - lam) * torch.eye(3, dtype=F64)
        assert (fresh.jacobian - jac_lam).abs().max() < 1e-10
        ref, _ = apply_deformation(splats, fresh, 1.0)
        assert _rel(_cov(out), _cov(ref)) < 1e-9
        assert (out.features_rest - ref.features_rest).abs().max() < 1e-9


def test_interpolate_cage():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    mid = interpolate_cage(cage, dst, 0.25)
    assert torch.allclose(mid.verts, 0.25 * dst.verts + 0.75 * cage.verts, atol=1e-15)
    assert torch.equal(interpolate_cage(cage, dst, 0.0).verts, cage.verts)
    assert torch.equal(interpolate_cage(cage, dst, 1.0).verts, dst.verts)
    assert torch.allclose(interpolate_cage(cage, dst, 2.0).verts, 2 * dst.verts - cage.verts, atol=1e-14)
    with pytest.raises(ValueError, match="λ is NaN"):
        interpolate_cage(cage, dst, float("nan"))


def test_outside_policies():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(50, seed=3)
    far = torch.tensor([[1.5, 0.2, 0.1], [-0.3, -1.4, 0.9]], dtype=F64)
    splats.means[:2] = far
    deform = compute_deformation(splats.means, cage, dst, DeformSettings(outside="deform"))
    keep = compute_deformation(splats.means, cage, dst, DeformSettings(outside="keep"))
    assert deform.num_outside == keep.num_outside == 2 and not keep.inside[:2].any()
    assert torch.equal(keep.deformed_means[:2], far)
    assert torch.equal(keep.jacobian[:2], torch.eye(3, dtype=F64).expand(2, 3, 3))
    assert (deform.deformed_means[:2] - far).abs().max() > 0.05  # extrapolated
    assert torch.equal(deform.deformed_means[2:], keep.deformed_means[2:])
    _, stats = apply_deformation(splats, keep, 1.0)
    assert stats["num_outside"] == 2 and math.isclose(stats["fraction_outside"], 2 / 50)


def test_covariance_keep_and_sh_off():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(40, seed=4)
    settings = DeformSettings(covariance="keep", rotate_sh=False)
    out, field, _ = deform_splats(splats, cage, dst, settings)
    assert torch.equal(out.quats, splats.quats) and torch.equal(out.scales, splats.scales)
    assert torch.equal(out.features_rest, splats.features_rest)
    assert torch.equal(out.means, field.deformed_means)
    fast = apply_deformation_fast(splats, field.deformed_means, field.jacobian, 1.0, settings)
    assert torch.equal(fast.quats, splats.quats) and torch.equal(fast.features_rest, splats.features_rest)


def test_bbox_mode_on_a_box_cage():
    """A box cage scaled per axis: the bbox baseline is that affine map, and so is MVC."""
    cage = _box_cage()
    scale = torch.tensor([1.5, 0.5, 2.0], dtype=F64)
    shift = torch.tensor([0.2, -0.1, 0.3], dtype=F64)
    dst = cage.with_verts(cage.verts * scale + shift)
    splats = _splats(80, seed=5, radius=0.9)
    out_box, field_box, _ = deform_splats(splats, cage, dst, DeformSettings(mode="bbox"))
    out_cage, field_cage, _ = deform_splats(splats, cage, dst, DeformSettings(mode="cage"))
    assert (field_box.deformed_means - (splats.means * scale + shift)).abs().max() < 1e-14
    assert torch.equal(field_box.jacobian, torch.diag(scale).expand(80, 3, 3))
    assert (field_box.deformed_means - field_cage.deformed_means).abs().max() < 1e-12
    assert (field_box.jacobian - field_cage.jacobian).abs().max() < 1e-10
    assert _rel(_cov(out_box), _cov(out_cage)) < 1e-9
    # Non-box cage: bbox maps the bounding boxes onto each other.
    ico, bent = _ico_cage(), _bent(_ico_cage())
    field = compute_deformation(ico.verts, ico, bent, DeformSettings(mode="bbox"))
    assert torch.allclose(field.deformed_means.amin(0), bent.verts.amin(0), atol=1e-14)
    assert torch.allclose(field.deformed_means.amax(0), bent.verts.amax(0), atol=1e-14)


def test_sampled_scheme_runs_and_differs():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(100, seed=6)
    exact = compute_deformation(splats.means, cage, dst)
    settings = DeformSettings(jacobian="sampled", jacobian_samples=20, jacobian_batch=7)
    sampled = compute_deformation(splats.means, cage, dst, settings)
    assert torch.equal(sampled.inside, exact.inside)
    assert (sampled.deformed_means - exact.deformed_means).abs().max() < 1e-12
    assert (sampled.jacobian - exact.jacobian).abs().max() > 1e-3
    assert sampled.stats["jacobian_samples"] == 20


def test_nan_lambda_and_bad_settings_raise():
    cage = _ico_cage()
    splats = _splats(5, seed=7)
    field = compute_deformation(splats.means, cage, cage)
    with pytest.raises(ValueError, match="λ is NaN"):
        apply_deformation(splats, field, float("nan"))
    with pytest.raises(ValueError, match="λ is NaN"):
        apply_deformation_fast(splats, field.deformed_means, field.jacobian, float("nan"))
    with pytest.raises(ValueError, match="λ is NaN"):
        DeformSettings(interpolation=float("nan"))
    with pytest.raises(ValueError, match="λ must be finite"):
        apply_deformation(splats, field, float("inf"))
    with pytest.raises(ValueError, match="DeformSettings.jacobian must be one of"):
        DeformSettings(jacobian="autograd")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="DeformSettings.mode must be one of"):
        DeformSettings(mode="lattice")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="DeformSettings.jacobian_samples must be >= 1"):
        DeformSettings(jacobian_samples=0)
    with pytest.raises(ValueError, match="deformed cage has"):
        compute_deformation(splats.means, cage, Cage(cage.verts[:-1], cage.faces[:-1]))
    with pytest.raises(ValueError, match="same topology"):
        compute_deformation(splats.means, cage, Cage(cage.verts, cage.faces.flip(0)))
    with pytest.raises(ValueError, match="means must have shape"):
        compute_deformation(splats.means[:, :2], cage, cage)
    with pytest.raises(ValueError, match="jacobian must have shape"):
        apply_deformation_fast(splats, field.deformed_means, field.jacobian[:3], 1.0)


def test_non_finite_inputs_are_untouched():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(30, seed=8)
    splats.means[0, 1] = float("nan")
    splats.quats[1, 0] = float("inf")
    splats.features_rest[2, 4, 1] = float("nan")
    splats.scales[3, 2] = float("inf")
    out, field, stats = deform_splats(splats, cage, dst)
    assert (
        stats["nonfinite_means"] == 1 and stats["nonfinite_inputs"] == 4 and stats["nonfinite_outputs"] == 0
    )
    assert not field.finite[0] and not field.inside[0]
    for name in ("means", "quats", "scales", "features_rest"):
        a, b = getattr(out, name)[:4], getattr(splats, name)[:4]
        assert torch.equal(torch.nan_to_num(a, nan=7.0), torch.nan_to_num(b, nan=7.0)), name
    for name in ("means", "quats", "scales", "features_rest"):
        assert torch.isfinite(getattr(out, name)[4:]).all()
    fast = apply_deformation_fast(splats, field.deformed_means, field.jacobian, 1.0)
    assert torch.equal(torch.nan_to_num(fast.means[:4], nan=7.0), torch.nan_to_num(splats.means[:4], nan=7.0))
    assert torch.isfinite(fast.quats[4:]).all()


def test_folded_cage_is_counted():
    cage = _ico_cage()
    mirror = cage.with_verts(cage.verts * torch.tensor([-1.0, 1.0, 1.0], dtype=F64))
    splats = _splats(20, seed=9)
    out, _, stats = deform_splats(splats, cage, mirror)
    assert stats["det_nonpositive"] == 20
    assert (quat_to_rotmat(out.quats).det() - 1).abs().max() < 1e-12  # still rotations


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_fast_path_matches_reference(device, degree):
    cage, dst = _ico_cage().to(device), _bent(_ico_cage()).to(device)
    splats = _splats(300, seed=10, degree=degree, device=device)
    field = compute_deformation(splats.means, cage, dst)
    for lam in (1.0, 0.35):
        ref, _ = apply_deformation(splats, field, lam)
        f32 = splats.to(torch.float32)
        fast = apply_deformation_fast(f32, field.deformed_means.float(), field.jacobian.float(), lam)
        assert fast.means.dtype == torch.float32
        assert (fast.means.double() - ref.means).abs().max() < 1e-6
        assert _rel(_cov(fast), _cov(ref)) < 2e-5
        sh_err = (fast.features_rest.double() - ref.features_rest).abs()
        assert sh_err.numel() == 0 or sh_err.max() < 1e-5 * (1 + ref.features_rest.abs().max())
        fast64 = apply_deformation_fast(splats, field.deformed_means, field.jacobian, lam)
        assert _rel(_cov(fast64), _cov(ref)) < 1e-9


def test_fast_core_takes_lambda_as_a_tensor():
    """The sync-free core that the CUDA graph captures gives the same Gaussians for a 0-d tensor λ
    as apply_deformation_fast for the float, with and without a mask of non-finite Gaussians."""
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(200, seed=12, degree=3).to(torch.float32)
    field = compute_deformation(splats.means.double(), cage, dst)
    dm, jac = field.deformed_means.float(), field.jacobian.float()
    for lam in (0.35, 1.0, -0.4):
        want = apply_deformation_fast(splats, dm, jac, lam)
        got = _fast_core(splats, dm, jac, torch.tensor(lam), DeformSettings(), None)
        for name, value in want.as_dict().items():
            assert torch.allclose(getattr(got, name), value, rtol=0, atol=1e-6), (lam, name)
    means = splats.means.clone()
    means[3] = float("nan")
    broken = Splats(
        means, splats.quats, splats.scales, splats.opacities, splats.features_dc, splats.features_rest
    )
    want = apply_deformation_fast(broken, dm, jac, 0.5)
    good = torch.isfinite(means).all(-1)
    got = _fast_core(broken, dm, jac, torch.tensor(0.5), DeformSettings(), good)
    assert torch.equal(torch.nan_to_num(got.means, nan=7.0), torch.nan_to_num(want.means, nan=7.0))
    assert torch.equal(got.quats[3], splats.quats[3]) and torch.equal(
        got.features_rest[3], splats.features_rest[3]
    )


def test_fast_core_is_cuda_graph_safe():
    """What the CUDA graph captures may not create tensors from host data (a host-to-device copy,
    which capture refuses: `x[0] = 1.0` on a CUDA tensor is one) nor read values back (a sync).
    Checked on the CPU by recording every aten op of one update."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Recorder(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.ops: list[str] = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.ops.append(str(func))
            return func(*args, **(kwargs or {}))

    splats = _splats(64, seed=15, degree=3).to(torch.float32)
    jac = torch.eye(3) + 0.3 * torch.randn(64, 3, 3, generator=torch.Generator().manual_seed(1))
    lam = torch.tensor(0.5)
    _fast_core(splats, splats.means + 0.1, jac, lam, DeformSettings(), None)  # fills the caches
    for good in (None, torch.ones(64, dtype=torch.bool)):
        with Recorder() as rec:
            _fast_core(splats, splats.means + 0.1, jac, lam, DeformSettings(), good)
        assert len(rec.ops) > 1000  # it did record the update
        bad = [op for op in rec.ops if any(k in op for k in ("lift_fresh", "_local_scalar_dense", "nonzero"))]
        assert bad == [], bad


def test_fast_deform_graph_needs_cuda():
    splats = _splats(10, seed=13).to(torch.float32)
    with pytest.raises(ValueError, match="CUDA"):
        FastDeformGraph(splats, splats.means, torch.eye(3).expand(10, 3, 3).contiguous())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_fast_deform_graph_matches_eager_update():
    dev = torch.device("cuda")
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(5000, seed=14, degree=3).to(torch.float32)
    field = compute_deformation(splats.means.double(), cage, dst)
    splats = splats.to(dev)
    dm, jac = field.deformed_means.float().to(dev), field.jacobian.float().to(dev)
    graph = FastDeformGraph(splats, dm, jac)
    assert graph.matches(splats, dm, jac) and not graph.matches(splats, dm.clone(), jac)
    for lam in (0.2, 1.0, 1.3):
        want = apply_deformation_fast(splats, dm, jac, lam)
        got = graph(lam)
        for name, value in want.as_dict().items():
            assert torch.allclose(getattr(got, name), value, rtol=0, atol=1e-6), (lam, name)
    with pytest.raises(ValueError, match="NaN"):
        graph(float("nan"))


def test_float32_splats_keep_dtype():
    cage, dst = _ico_cage(), _bent(_ico_cage())
    splats = _splats(25, seed=11, dtype=torch.float32)
    out, field, _ = deform_splats(splats, cage, dst)
    assert field.deformed_means.dtype == F64 and field.jacobian.dtype == F64
    for name, value in out.as_dict().items():
        assert value.dtype == torch.float32, name
    assert isinstance(field, DeformField) and field.num == 25


def test_empty_splats():
    cage = _ico_cage()
    splats = _splats(0, seed=12)
    out, field, stats = deform_splats(splats, cage, _bent(cage))
    assert out.num == 0 and field.num == 0 and stats["fraction_outside"] == 0.0
