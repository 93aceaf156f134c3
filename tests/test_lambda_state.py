"""The viewer's λ state (`cagegs_ns.cage.lambda_state`) and the λ helpers of `ops.deform`, without nerfstudio."""

from __future__ import annotations

import pytest
import torch

from cagegs_ns.cage.lambda_state import LambdaState
from cagegs_ns.errors import CageGSError
from cagegs_ns.ops import deform as deform_ops
from cagegs_ns.ops.deform import check_lambda, deform_at_lambda, lerp_cage, lerp_jacobian
from cagegs_ns.types import Splats


def _case(n: int = 6, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    splats = Splats(
        means=torch.randn(n, 3, generator=g, dtype=torch.float64),
        quats=quats / quats.norm(dim=1, keepdim=True),
        scales=torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.1 - 2,
        opacities=torch.randn(n, 1, generator=g, dtype=torch.float64),
        features_dc=torch.randn(n, 3, generator=g, dtype=torch.float64),
        features_rest=torch.randn(n, 15, 3, generator=g, dtype=torch.float64) * 0.1,
    )
    jac = torch.eye(3, dtype=torch.float64) + 0.3 * torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
    return splats, splats.means + torch.randn(n, 3, generator=g, dtype=torch.float64), jac


def test_check_lambda_names_what_it_checks():
    assert check_lambda(torch.tensor(0.25)) == 0.25 and isinstance(check_lambda(1), float)
    with pytest.raises(CageGSError, match="--interpolation is NaN: it must be finite"):
        check_lambda(float("nan"), "--interpolation")
    with pytest.raises(ValueError, match="keyframe 'x': λ must be finite, got -inf"):
        check_lambda(float("-inf"), "keyframe 'x': λ")


def test_lerp_cage_and_jacobian():
    src, dst = torch.zeros(4, 3, dtype=torch.float64), torch.ones(4, 3, dtype=torch.float32)
    torch.testing.assert_close(lerp_cage(src, dst, 0.25), torch.full((4, 3), 0.25, dtype=torch.float64))
    torch.testing.assert_close(lerp_cage(src, dst, 2.0), torch.full((4, 3), 2.0, dtype=torch.float64))
    jac = torch.full((2, 3, 3), 2.0)
    mid = lerp_jacobian(jac, 0.5)
    torch.testing.assert_close(mid, 0.5 * jac + 0.5 * torch.eye(3))
    torch.testing.assert_close(lerp_jacobian(jac, torch.tensor(0.0)), torch.eye(3).expand(2, 3, 3))
    with pytest.raises(ValueError, match="finite"):
        lerp_jacobian(jac, float("inf"))
    with pytest.raises(ValueError, match="NaN"):
        lerp_cage(src, dst, float("nan"))


def test_lambda_state_picks_the_maths():
    splats, mu_d, jac = _case()
    state = LambdaState(0.5)
    assert state.lam == 0.5
    assert not LambdaState.fast("auto", "cpu") and LambdaState.fast("auto", "cuda")
    assert LambdaState.fast("float32", "cpu") and not LambdaState.fast("float64", "cuda")
    assert not state.graph_wanted("float32", True, "cpu") and state.graph_wanted("auto", True, "cuda")
    assert not state.graph_wanted("float64", True, "cuda") and not state.graph_wanted("auto", False, "cuda")
    for lam in (0.0, 0.7, 1.3):
        got = state.deform(lam, splats, mu_d, jac)
        ref = deform_at_lambda(lam, splats, mu_d, jac)
        for name in ("means", "quats", "scales", "features_rest"):
            torch.testing.assert_close(getattr(got, name), getattr(ref, name), rtol=0, atol=0)
    torch.testing.assert_close(state.deform(0.0, splats, mu_d, jac).means, splats.means)
    torch.testing.assert_close(state.deform(1.0, splats, mu_d, jac).means, mu_d)
    fast = state.deform(0.7, splats, mu_d, jac, precision="float32")
    ref = deform_at_lambda(0.7, splats, mu_d, jac)
    torch.testing.assert_close(fast.means, ref.means)
    with pytest.raises(ValueError, match="NaN"):
        LambdaState(float("nan"))
    with pytest.raises(ValueError, match="must be finite"):
        state.deform(float("inf"), splats, mu_d, jac)
    assert state.lam == 0.5  # deform computes; the caller sets the λ it holds


def test_lambda_state_falls_back_once_when_a_graph_cannot_be_captured(monkeypatch):
    splats, mu_d, jac = _case()
    warnings, calls = [], []

    def refuse(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("capture refused")

    monkeypatch.setattr(LambdaState, "graph_wanted", lambda self, *args: True)
    monkeypatch.setattr(deform_ops, "FastDeformGraph", refuse)
    state = LambdaState(1.0, warn=warnings.append)
    for lam in (0.5, 1.0):
        got = state.deform(lam, splats, mu_d, jac, precision="float32")
        torch.testing.assert_close(got.means, torch.lerp(splats.means, mu_d, lam))
    assert len(calls) == 1 and state.graph_failed and state.graph is None
    assert warnings == [
        "λ slider: CUDA graph capture failed (RuntimeError: capture refused); updating eagerly"
    ]
