"""Property tests (hypothesis) over random cages and Gaussians: nothing non-finite is ever written,
covariances stay positive semi-definite, quaternions stay unit — for wild, folded and inverted
cages, Gaussians inside and outside the cage, tiny and huge scales, both the exact (float64) and
the viewer's fast (float32) path."""

from __future__ import annotations

import math

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from cagegs_ns.cage.template import icosphere  # noqa: E402
from cagegs_ns.ops.deform import (  # noqa: E402
    DeformSettings,
    apply_deformation,
    apply_deformation_fast,
    compute_deformation,
)
from cagegs_ns.ops.quaternion import quat_to_rotmat  # noqa: E402
from cagegs_ns.types import Cage, Splats  # noqa: E402

SETTINGS = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)


def _random_case(seed: int, n: int, wildness: float, outside_frac: float, scale_exp: float, sh_degree: int):
    g = torch.Generator().manual_seed(seed)
    base = icosphere(42)
    # Source cage: a star-shaped perturbation of the sphere (closed, outward).
    radial = 1.0 + 0.3 * torch.rand(base.verts.shape[0], 1, generator=g, dtype=torch.float64)
    src = Cage(base.verts * radial, base.faces)
    # Deformed cage: smooth part + per-vertex noise of size `wildness` (large values fold the cage).
    smooth = src.verts @ (
        torch.eye(3, dtype=torch.float64) + 0.5 * torch.randn(3, 3, generator=g, dtype=torch.float64)
    )
    noise = wildness * torch.randn(src.verts.shape, generator=g, dtype=torch.float64)
    dst = Cage(smooth + noise, src.faces)
    n_out = int(n * outside_frac)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    r = torch.rand(n, 1, generator=g, dtype=torch.float64) * 0.95
    r[:n_out] = 1.4 + torch.rand(n_out, 1, generator=g, dtype=torch.float64)
    means = (dirs * r).float()
    k = (sh_degree + 1) ** 2 - 1
    splats = Splats(
        means=means,
        quats=torch.randn(n, 4, generator=g) * 3.0,  # not unit, as in checkpoints
        scales=(torch.rand(n, 3, generator=g) * 2 - 1) * scale_exp - 3.0,
        opacities=torch.randn(n, 1, generator=g),
        features_dc=torch.randn(n, 3, generator=g),
        features_rest=torch.randn(n, k, 3, generator=g) * 0.3,
    )
    return splats, src, dst


def _check(out: Splats, src: Splats, tol_unit: float) -> None:
    for name, t in out.as_dict().items():
        assert torch.isfinite(t).all(), f"non-finite {name}"
    norms = out.quats.double().norm(dim=-1)
    assert (norms - 1).abs().max() < tol_unit
    r = quat_to_rotmat(out.quats.double())
    s2 = torch.exp(2 * out.scales.double())
    cov = r @ torch.diag_embed(s2) @ r.transpose(1, 2)
    ev = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(1, 2)))
    assert (ev >= -1e-9 * ev.abs().amax(-1, keepdim=True).clamp(min=1e-30)).all()
    assert torch.equal(out.opacities, src.opacities)


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    wildness=st.sampled_from([0.0, 0.05, 0.4, 2.0]),
    outside_frac=st.sampled_from([0.0, 0.3]),
    scale_exp=st.sampled_from([0.5, 6.0, 12.0]),
    sh_degree=st.integers(0, 3),
    lam=st.sampled_from([0.0, 0.5, 1.0, -0.5, 1.5, 3.0]),
    outside=st.sampled_from(["deform", "keep"]),
)
def test_exact_path_never_writes_non_finite(seed, wildness, outside_frac, scale_exp, sh_degree, lam, outside):
    splats, src, dst = _random_case(seed, 64, wildness, outside_frac, scale_exp, sh_degree)
    cfg = DeformSettings(outside=outside)
    field = compute_deformation(splats.means, src, dst, cfg)
    assert torch.isfinite(field.jacobian).all() and torch.isfinite(field.deformed_means).all()
    out, stats = apply_deformation(splats, field, lam, cfg)
    _check(out, splats, 1e-5)
    assert stats["nonfinite_outputs"] == 0


@SETTINGS
@given(
    seed=st.integers(0, 10_000),
    wildness=st.sampled_from([0.0, 0.4, 2.0]),
    scale_exp=st.sampled_from([0.5, 12.0]),
    sh_degree=st.integers(1, 3),
    lam=st.sampled_from([0.0, 0.7, 1.0, 2.0]),
)
def test_fast_path_never_writes_non_finite(seed, wildness, scale_exp, sh_degree, lam):
    splats, src, dst = _random_case(seed, 64, wildness, 0.2, scale_exp, sh_degree)
    field = compute_deformation(splats.means, src, dst, DeformSettings())
    out = apply_deformation_fast(splats, field.deformed_means.float(), field.jacobian.float(), lam)
    _check(out, splats, 1e-4)


@SETTINGS
@given(seed=st.integers(0, 10_000), bad=st.sampled_from(["nan", "inf", "-inf"]))
def test_non_finite_inputs_stay_untouched_and_others_stay_finite(seed, bad):
    splats, src, dst = _random_case(seed, 32, 0.1, 0.1, 1.0, 3)
    value = float(bad)
    means, scales, quats = splats.means.clone(), splats.scales.clone(), splats.quats.clone()
    means[0, 1] = value
    scales[1, 2] = value
    quats[2, 0] = value
    splats = splats.replace(means=means, scales=scales, quats=quats)
    field = compute_deformation(splats.means, src, dst, DeformSettings())
    out, stats = apply_deformation(splats, field, 1.0, DeformSettings())
    for i in range(3):
        for name in ("means", "scales", "quats", "features_rest"):
            a, b = getattr(out, name)[i], getattr(splats, name)[i]
            assert torch.equal(torch.nan_to_num(a, nan=7.0), torch.nan_to_num(b, nan=7.0)), (i, name)
    rest = splats.index(torch.arange(3, 32))
    _check(out.index(torch.arange(3, 32)), rest, 1e-5)
    assert stats["nonfinite_inputs"] == 3
    assert math.isfinite(float(field.jacobian[3:].abs().max()))
