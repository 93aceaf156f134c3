"""The deformation pipeline on tensors: MVC + Jacobian field, then the Gaussians at any λ.

Two stages (docs/design.md explains why λ costs no MVC):

1. :func:`compute_deformation` evaluates, once, the cage map at λ = 1 for every Gaussian centre:
   deformed centres μ' and Jacobians J = dμ'/dμ (float64, in chunks; only [N, 3] + [N, 3, 3]
   outputs are ever held).
2. :func:`apply_deformation` gives the Gaussians at any λ without another MVC: MVC is linear in
   the cage, so with C(λ) = λC' + (1-λ)C the map is μ(λ) = λμ' + (1-λ)μ with Jacobian
   J(λ) = λJ + (1-λ)I, exactly. Covariances come from the SVD of J(λ)·R·S, SH colour is rotated by
   the polar rotation of J(λ); opacities and features_dc are unchanged.

:func:`apply_deformation_fast` is the same second stage in the working dtype (float32 on GPU) for
the viewer's λ slider (:class:`FastDeformGraph` replays it as a CUDA graph); :func:`deform_splats` runs both
stages with timings (the deform stage of :mod:`cagegs_ns.job`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from dataclasses import field as _dataclass_field
from typing import Any, Literal

import torch
from torch import Tensor

from cagegs_ns.errors import CageGSError
from cagegs_ns.ops.covariance import (
    DEFAULT_MIN_SCALE,
    det3,
    polar_rotation,
    polar_rotation_fast,
    update_covariance,
    update_covariance_fast,
)
from cagegs_ns.ops.jacobian import BACKENDS as JACOBIAN_BACKENDS
from cagegs_ns.ops.jacobian import Progress, exact_jacobian, sampled_jacobian
from cagegs_ns.ops.mvc import chunk_slices, default_chunk_elements, mvc_unnormalised
from cagegs_ns.ops.sh import NUM_DIRECTIONS, NUM_DIRECTIONS_FAST, rotate_sh
from cagegs_ns.types import Cage, Splats

FAST_CUDA_CHUNK = 1 << 20
"""Gaussians per chunk of :func:`apply_deformation_fast` on CUDA (~1 KB of float32 temporaries each)."""

REFERENCE_CUDA_CHUNK = 1 << 18
"""Gaussians per chunk of the float64 :func:`apply_deformation` on CUDA (~10 KB of temporaries each,
so ~2.6 GB): the CPU's cache-sized ``gaussian_chunk`` would split 1M Gaussians into 31 chunks of
small kernels on a GPU."""

_CHOICES = {
    "jacobian": ("exact", "sampled"),
    "covariance": ("jacobian", "keep"),
    "outside": ("deform", "keep"),
    "mode": ("cage", "bbox"),
    "jacobian_backend": JACOBIAN_BACKENDS,
}


@dataclass
class DeformSettings:
    """How Gaussians follow the cage."""

    interpolation: float = 1.0
    """Deformation magnitude λ of C(λ) = λ·C' + (1-λ)·C: 0 = source, 1 = full, others extrapolate."""
    jacobian: Literal["exact", "sampled"] = "exact"
    """exact: J of every Gaussian; sampled: the paper's autograd J at sampled Gaussians, copied to the rest."""
    jacobian_samples: int = 10_000
    """Gaussians with an autograd Jacobian in the sampled scheme."""
    jacobian_batch: int = 200
    """Gaussians per autograd batch of the sampled scheme."""
    jacobian_backend: Literal["auto", "native", "torch"] = "auto"
    """Exact J by the fused kernel (native), by PyTorch AD (torch), or the kernel where it builds (auto)."""
    covariance: Literal["jacobian", "keep"] = "jacobian"
    """jacobian: rotate and stretch every Gaussian by J (SVD of J·R·S); keep: move centres only."""
    rotate_sh: bool = True
    """Rotate view-dependent colour (SH degrees 1-3) with the deformation (never with covariance keep)."""
    mode: Literal["cage", "bbox"] = "cage"
    """cage: mean value coordinates; bbox: per-axis scaling of the cage's bounding box (a baseline)."""
    outside: Literal["deform", "keep"] = "deform"
    """Gaussians outside the source cage: deform (extrapolate the cage map) or keep them as they are."""
    chunk_elements: int | None = None
    """Point-face pairs per MVC chunk (None: a device-dependent default)."""
    gaussian_chunk: int = 32_768
    """Gaussians per chunk of the covariance/SH update on the CPU."""
    min_scale: float = DEFAULT_MIN_SCALE
    """Absolute floor of the deformed scales (before the log)."""

    @property
    def rotates_sh(self) -> bool:
        """Whether the SH colour is rotated: ``rotate_sh``, and never when only centres move."""
        return self.rotate_sh and self.covariance != "keep"

    def __post_init__(self) -> None:
        for name, allowed in _CHOICES.items():
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"DeformSettings.{name} must be one of {allowed}, got {value!r}")
        check_lambda(self.interpolation)
        for name in ("jacobian_samples", "jacobian_batch", "gaussian_chunk"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DeformSettings.{name} must be >= 1, got {getattr(self, name)}")
        if self.chunk_elements is not None and self.chunk_elements < 1:
            raise ValueError(f"DeformSettings.chunk_elements must be >= 1 or None, got {self.chunk_elements}")
        if not (self.min_scale > 0 and math.isfinite(self.min_scale)):
            raise ValueError(f"DeformSettings.min_scale must be positive and finite, got {self.min_scale}")


@dataclass
class DeformField:
    """The cage map at λ = 1 evaluated at every Gaussian centre.

    Attributes:
        deformed_means: [N, 3] float64 μ'.
        jacobian: [N, 3, 3] float64 J = dμ'/dμ (``J[n, i, j] = dμ'_i/dμ_j``), always finite.
        inside: [N] bool, the centre is inside the source cage (MVC W > 0; in 'bbox' mode: inside
            the source cage's bounding box). False for non-finite centres.
        finite: [N] bool, the source centre is finite (non-finite ones have μ' = μ, J = I).
        stats: counts and timings (JSON-friendly).
    """

    deformed_means: Tensor
    jacobian: Tensor
    inside: Tensor
    finite: Tensor
    stats: dict[str, Any] = _dataclass_field(default_factory=dict)

    @property
    def num(self) -> int:
        return int(self.deformed_means.shape[0])

    @property
    def num_outside(self) -> int:
        """Finite centres outside the source cage."""
        return int((self.finite & ~self.inside).sum())


def check_lambda(lam: float | Tensor, name: str = "interpolation λ") -> float:
    """λ as a float, checked finite (the one place λ is validated).

    Args:
        lam: λ (a number or a one-element tensor).
        name: how the error names it (a flag such as ``--interpolation``, a keyframe, ...).

    Raises:
        CageGSError: (a ``ValueError``) if λ is NaN or infinite.
    """
    lam = float(lam)
    if math.isnan(lam):
        raise CageGSError(f"{name} is NaN: it must be finite (a number)")
    if math.isinf(lam):
        raise CageGSError(f"{name} must be finite, got {lam}")
    return lam


def lerp_cage(verts_src: Tensor, verts_dst: Tensor, lam: float | Tensor) -> Tensor:
    """Cage vertices at λ: C(λ) = λC' + (1-λ)C, [V, 3] in ``verts_src``' dtype and device.

    Args:
        verts_src: [V, 3] source cage C.
        verts_dst: [V, 3] deformed cage C' (any dtype or device).
        lam: λ (a float, checked by :func:`check_lambda`, or a 0-d tensor, used as it is).
    """
    if not isinstance(lam, Tensor):
        lam = check_lambda(lam)
    return torch.lerp(verts_src, verts_dst.to(dtype=verts_src.dtype, device=verts_src.device), lam)


def lerp_jacobian(jacobian: Tensor, lam: float | Tensor) -> Tensor:
    """J(λ) = λJ + (1-λ)I, the Jacobian of the cage map at λ, [..., 3, 3] in ``jacobian``'s dtype.

    Args:
        jacobian: [..., 3, 3] J at λ = 1.
        lam: λ (a float, checked by :func:`check_lambda`, or a 0-d tensor, used as it is).
    """
    if not isinstance(lam, Tensor):
        lam = check_lambda(lam)
    eye = torch.eye(3, dtype=jacobian.dtype, device=jacobian.device)
    return torch.lerp(eye.expand_as(jacobian), jacobian, lam)


def _check_cages(cage_src: Cage, cage_dst: Cage) -> None:
    if cage_dst.verts.shape != cage_src.verts.shape:
        raise ValueError(
            f"deformed cage has {tuple(cage_dst.verts.shape)} vertices, source cage has "
            f"{tuple(cage_src.verts.shape)}"
        )
    if cage_dst.faces.shape != cage_src.faces.shape or not torch.equal(
        cage_dst.faces.cpu(), cage_src.faces.cpu()
    ):
        raise ValueError("deformed cage must have the source cage's faces (same topology and vertex order)")
    if cage_src.faces.shape[0] < 4:
        raise ValueError(f"a closed cage needs at least 4 faces, got {cage_src.faces.shape[0]}")


def interpolate_cage(cage_src: Cage, cage_dst: Cage, lam: float) -> Cage:
    """Cage at λ: C(λ) = λC' + (1-λ)C (extrapolation allowed).

    Args:
        cage_src: source cage C [V, 3].
        cage_dst: deformed cage C' with the same faces.
        lam: λ, finite (NaN raises).

    Returns:
        Cage with vertices [V, 3] in the source's dtype and C's faces.
    """
    lam = check_lambda(lam)
    _check_cages(cage_src, cage_dst)
    return Cage(lerp_cage(cage_src.verts, cage_dst.verts, lam), cage_src.faces)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _bbox_field(means: Tensor, cage_src: Cage, cage_dst: Cage) -> tuple[Tensor, Tensor, Tensor]:
    vs = cage_src.verts.detach().to(device=means.device, dtype=torch.float64)
    vd = cage_dst.verts.detach().to(device=means.device, dtype=torch.float64)
    lo, hi = vs.amin(0), vs.amax(0)
    lo_d, hi_d = vd.amin(0), vd.amax(0)
    extent = hi - lo
    scale = torch.where(extent > 0, (hi_d - lo_d) / extent.clamp(min=1e-300), torch.ones_like(extent))
    x = means.to(torch.float64)
    deformed = lo_d + (x - lo) * scale
    jac = torch.diag_embed(scale).expand(x.shape[0], 3, 3).clone()
    inside = ((x >= lo) & (x <= hi)).all(-1)
    return deformed, jac, inside


def _mvc_means(
    means: Tensor, cage_src: Cage, cage_dst: Cage, chunk_elements: int | None
) -> tuple[Tensor, Tensor]:
    """Deformed centres and W by chunked MVC (no gradients)."""
    vs = cage_src.verts.detach().to(device=means.device, dtype=torch.float64)
    disp = cage_dst.verts.detach().to(device=means.device, dtype=torch.float64) - vs
    faces = cage_src.faces.to(means.device)
    deformed = torch.empty(means.shape[0], 3, dtype=torch.float64, device=means.device)
    wsum = torch.empty(means.shape[0], dtype=torch.float64, device=means.device)
    budget = chunk_elements or default_chunk_elements(means.device)
    with torch.no_grad():
        for sl in chunk_slices(means.shape[0], faces.shape[0], budget):
            x = means[sl].to(torch.float64)
            finite = torch.isfinite(x).all(-1)
            x = torch.where(finite[:, None], x, torch.zeros_like(x))
            w, on_surface = mvc_unnormalised(x, vs, faces)
            ws = w.sum(1)
            safe = torch.where(ws.abs() > 1e-300, ws, torch.ones_like(ws))
            deformed[sl] = x + (w / safe[:, None]) @ disp
            wsum[sl] = torch.where(on_surface, torch.ones_like(ws), ws)
    return deformed, wsum


def compute_deformation(
    means: Tensor,
    cage_src: Cage,
    cage_dst: Cage,
    settings: DeformSettings | None = None,
    progress: Progress | None = None,
    seed: int = 0,
) -> DeformField:
    """Deformed centres and Jacobians of every Gaussian at λ = 1.

    Args:
        means: [N, 3] source Gaussian centres (any float dtype and device; maths in float64).
        cage_src: source cage C (outward winding) enclosing the Gaussians.
        cage_dst: deformed cage C' (same faces and vertex order).
        settings: jacobian scheme, outside policy, mode, chunking (defaults if None).
        progress: optional ``progress(done, total)`` callback (exact scheme only).
        seed: seed of the sampled scheme's choice of Gaussians.

    Returns:
        DeformField on ``means``' device. Non-finite centres are left untouched (μ' = μ, J = I) and
        counted in ``stats['nonfinite_means']``; with ``outside='keep'``, centres outside the source
        cage get μ' = μ and J = I.
    """
    settings = settings or DeformSettings()
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"means must have shape [N, 3], got {tuple(means.shape)}")
    if not means.is_floating_point():
        raise ValueError(f"means must be a floating-point tensor, got {means.dtype}")
    _check_cages(cage_src, cage_dst)
    device = means.device
    means = means.detach()
    finite = torch.isfinite(means).all(-1)
    stats: dict[str, Any] = {"num": int(means.shape[0]), "mode": settings.mode, "jacobian": settings.jacobian}
    _sync(device)
    start = time.perf_counter()
    if settings.mode == "bbox":
        deformed, jac, inside = _bbox_field(means, cage_src, cage_dst)
        stats["jacobian"] = "bbox"
    elif settings.jacobian == "exact":
        deformed, jac, wsum, num_fixed = exact_jacobian(
            means,
            cage_src.verts,
            cage_dst.verts,
            cage_src.faces,
            settings.chunk_elements,
            progress,
            backend=settings.jacobian_backend,
        )
        inside = wsum > 0
        stats["surface_fixups"] = num_fixed
    else:
        deformed, wsum = _mvc_means(means, cage_src, cage_dst, settings.chunk_elements)
        jac, sample_idx = sampled_jacobian(
            means,
            cage_src.verts,
            cage_dst.verts,
            cage_src.faces,
            num_samples=settings.jacobian_samples,
            batch_size=settings.jacobian_batch,
            seed=seed,
        )
        inside = wsum > 0
        stats["jacobian_samples"] = int(sample_idx.numel())
    x = means.to(torch.float64)
    inside = inside & finite
    keep = ~finite
    if settings.outside == "keep":
        keep = keep | ~inside
    eye = torch.eye(3, dtype=torch.float64, device=device)
    deformed = torch.where(keep[:, None], x, deformed)
    jac = torch.where(keep[:, None, None], eye, jac)
    _sync(device)
    stats["seconds"] = time.perf_counter() - start
    stats["nonfinite_means"] = int((~finite).sum())
    stats["num_outside"] = int((finite & ~inside).sum())
    return DeformField(deformed_means=deformed, jacobian=jac, inside=inside, finite=finite, stats=stats)


def _check_field(splats: Splats, deformed_means: Tensor, jacobian: Tensor) -> None:
    n = splats.num
    if tuple(deformed_means.shape) != (n, 3):
        raise ValueError(
            f"deformed_means must have shape [N, 3] = {(n, 3)}, got {tuple(deformed_means.shape)}"
        )
    if tuple(jacobian.shape) != (n, 3, 3):
        raise ValueError(f"jacobian must have shape [N, 3, 3] = {(n, 3, 3)}, got {tuple(jacobian.shape)}")


def _finite_rows(splats: Splats) -> Tensor:
    """[N] bool: every parameter of the Gaussian is finite."""
    ok = torch.ones(splats.num, dtype=torch.bool, device=splats.means.device)
    for t in splats.as_dict().values():
        ok = ok & torch.isfinite(t.flatten(1)).all(-1)
    return ok


@torch.no_grad()
def apply_deformation(
    splats: Splats, field: DeformField, lam: float, settings: DeformSettings | None = None
) -> tuple[Splats, dict[str, Any]]:
    """Gaussians deformed by the cage at λ (float64 reference maths, input dtype out).

    μ(λ) = λμ' + (1-λ)μ, J(λ) = λJ + (1-λ)I (exact: MVC is linear in the cage). Rotations and log
    scales from the SVD of J(λ)·R·S (or kept), features_rest rotated by the polar rotation of J(λ)
    (unless disabled or degree 0); opacities and features_dc unchanged. Gaussians with any
    non-finite parameter are returned untouched.

    Args:
        splats: N source Gaussians.
        field: the deformation of their centres from :func:`compute_deformation`.
        lam: λ, finite (NaN raises); 1 gives the full deformation, 0 the source.
        settings: covariance / SH options and chunking (defaults if None).

    Returns:
        splats: deformed Gaussians, same dtypes and device as the input.
        stats: ``det_nonpositive`` (Gaussians with det J(λ) <= 0: a folded cage there),
            ``nonfinite_inputs``, ``nonfinite_outputs`` (always 0 unless something is broken),
            ``num_outside`` and ``fraction_outside`` (centres outside the source cage), ``lambda``.
    """
    settings = settings or DeformSettings()
    lam = check_lambda(lam)
    _check_field(splats, field.deformed_means, field.jacobian)
    n = splats.num
    device = splats.means.device
    f64 = torch.float64
    good_all = _finite_rows(splats)
    means_out = torch.empty_like(splats.means)
    quats_out = torch.empty_like(splats.quats)
    scales_out = torch.empty_like(splats.scales)
    rest_out = torch.empty_like(splats.features_rest)
    # Counts stay on the device until the end: no host synchronisation per chunk.
    det_nonpositive = torch.zeros((), dtype=torch.int64, device=device)
    nonfinite_out = torch.zeros((), dtype=torch.int64, device=device)
    chunk = REFERENCE_CUDA_CHUNK if device.type == "cuda" else settings.gaussian_chunk
    for start in range(0, n, chunk):
        sl = slice(start, min(n, start + chunk))
        good = good_all[sl]
        mu = splats.means[sl].to(f64)
        mu_d = field.deformed_means[sl].to(device=device, dtype=f64)
        jac = lerp_jacobian(field.jacobian[sl].to(device=device, dtype=f64), lam)
        means = torch.lerp(mu, mu_d, lam)
        det_nonpositive += (good & (det3(jac) <= 0)).sum()
        quats, scales = splats.quats[sl].to(f64), splats.scales[sl].to(f64)
        if settings.covariance == "jacobian":
            quats, scales = update_covariance(quats, scales, jac, settings.min_scale)
        rest = splats.features_rest[sl].to(f64)
        if settings.rotates_sh and rest.shape[1] > 0:
            rest = rotate_sh(rest, polar_rotation(jac), NUM_DIRECTIONS)
        outs = (means, quats, scales, rest)
        srcs = (splats.means[sl], splats.quats[sl], splats.scales[sl], splats.features_rest[sl])
        dests = (means_out, quats_out, scales_out, rest_out)
        for new, src, dest in zip(outs, srcs, dests, strict=True):
            shape = (-1,) + (1,) * (src.dim() - 1)
            value = torch.where(good.view(shape), new.to(src.dtype), src)
            nonfinite_out += (good & ~torch.isfinite(value.flatten(1)).all(-1)).sum()
            dest[sl] = value
    out = Splats(
        means=means_out,
        quats=quats_out,
        scales=scales_out,
        opacities=splats.opacities,
        features_dc=splats.features_dc,
        features_rest=rest_out,
    )
    num_outside = field.num_outside
    stats = {
        "lambda": lam,
        "det_nonpositive": int(det_nonpositive),
        "nonfinite_inputs": int((~good_all).sum()),
        "nonfinite_outputs": int(nonfinite_out),
        "num_outside": num_outside,
        "fraction_outside": num_outside / n if n else 0.0,
    }
    return out, stats


@torch.no_grad()
def apply_deformation_fast(
    splats: Splats,
    deformed_means: Tensor,
    jacobian: Tensor,
    lam: float,
    settings: DeformSettings | None = None,
) -> Splats:
    """:func:`apply_deformation` in the working dtype, for interactive λ (the viewer slider).

    Same semantics; the maths runs in ``splats.means``' dtype (float32 on GPU): the covariance
    update and the polar rotation use a branch-free batched Jacobi SVD, the SH rotation
    12 sample directions. Against the float64 path (tested) float32 keeps the means to 1e-6 and
    the covariances to 2e-5 relative (the thin scales too: :mod:`cagegs_ns.ops.covariance`),
    float64 inputs the covariances to 1e-9. Most of its time goes to kernel launches, so repeated
    updates of the same Gaussians replay it as a CUDA graph with :class:`FastDeformGraph`; its
    speed is in ``benchmarks/bench_slider.py``.

    Args:
        splats: N source Gaussians (float32 or float64, any device).
        deformed_means: [N, 3] μ' at λ = 1 (e.g. ``DeformField.deformed_means`` cast to float32).
        jacobian: [N, 3, 3] J at λ = 1.
        lam: λ, finite.
        settings: uses ``covariance``, ``rotate_sh``, ``min_scale`` and, off CUDA, ``gaussian_chunk``
            (on CUDA the chunk is :data:`FAST_CUDA_CHUNK`).

    Returns:
        Deformed Gaussians in the input's dtypes and device (non-finite Gaussians untouched).
    """
    settings = settings or DeformSettings()
    lam = check_lambda(lam)
    _check_field(splats, deformed_means, jacobian)
    return _fast_core(splats, deformed_means, jacobian, lam, settings, _nonfinite_mask(splats))


def _nonfinite_mask(splats: Splats) -> Tensor | None:
    """:func:`_finite_rows` for :func:`_fast_core`: None when every Gaussian is finite (one sync)."""
    good = _finite_rows(splats)
    return None if bool(good.all()) else good


def _fast_core(
    splats: Splats,
    deformed_means: Tensor,
    jacobian: Tensor,
    lam: float | Tensor,
    settings: DeformSettings,
    good: Tensor | None,
) -> Splats:
    """The maths of :func:`apply_deformation_fast`, free of host syncs (so a CUDA graph can hold it).

    ``lam`` is a float or a 0-d tensor of ``splats.means``' dtype and device; ``good`` is the [N]
    mask of finite Gaussians, or None when all are finite.
    """
    n = splats.num
    dtype = splats.means.dtype
    device = splats.means.device
    means_out = torch.lerp(splats.means, deformed_means.to(device=device, dtype=dtype), lam)
    quats_out, scales_out, rest_out = splats.quats, splats.scales, splats.features_rest
    do_cov = settings.covariance == "jacobian"
    do_sh = settings.rotates_sh and splats.features_rest.shape[1] > 0
    if do_cov:
        quats_out, scales_out = torch.empty_like(splats.quats), torch.empty_like(splats.scales)
    if do_sh:
        rest_out = torch.empty_like(splats.features_rest)
    chunk = FAST_CUDA_CHUNK if device.type == "cuda" else settings.gaussian_chunk
    if do_cov or do_sh:
        for start in range(0, n, chunk):
            sl = slice(start, min(n, start + chunk))
            jac = lerp_jacobian(jacobian[sl].to(device=device, dtype=dtype), lam)
            if do_cov:
                q, s = update_covariance_fast(splats.quats[sl], splats.scales[sl], jac, settings.min_scale)
                quats_out[sl] = q.to(splats.quats.dtype)
                scales_out[sl] = s.to(splats.scales.dtype)
            if do_sh:
                rest_out[sl] = rotate_sh(
                    splats.features_rest[sl], polar_rotation_fast(jac), NUM_DIRECTIONS_FAST
                )
    if good is not None:
        means_out = torch.where(good[:, None], means_out, splats.means)
        quats_out = torch.where(good[:, None], quats_out, splats.quats)
        scales_out = torch.where(good[:, None], scales_out, splats.scales)
        rest_out = torch.where(good[:, None, None], rest_out, splats.features_rest)
    return Splats(
        means=means_out,
        quats=quats_out,
        scales=scales_out,
        opacities=splats.opacities,
        features_dc=splats.features_dc,
        features_rest=rest_out,
    )


class FastDeformGraph:
    """:func:`apply_deformation_fast` of fixed Gaussians at any λ, captured once as a CUDA graph.

    The eager update launches thousands of small kernels (two batched Jacobi SVDs and the SH
    rotation), so for interactive λ the launches, not the arithmetic, set the time. This class
    runs the update twice to warm up, captures it once with λ as a device scalar, and each call
    then writes λ and replays the graph: the same kernels on the same memory, no Python between
    them. The inputs must stay where they are (same storage, same values or updated in place);
    :meth:`matches` tells a caller whether its tensors are still the captured ones.

    Args:
        splats: N source Gaussians on a CUDA device (the working dtype, e.g. float32).
        deformed_means: [N, 3] μ' at λ = 1, same dtype and device.
        jacobian: [N, 3, 3] J at λ = 1, same dtype and device.
        settings: as for :func:`apply_deformation_fast`.

    Raises:
        ValueError: if the inputs are not on CUDA, or their shapes or dtypes disagree.
    """

    def __init__(
        self,
        splats: Splats,
        deformed_means: Tensor,
        jacobian: Tensor,
        settings: DeformSettings | None = None,
    ) -> None:
        device = splats.means.device
        if device.type != "cuda":
            raise ValueError(f"FastDeformGraph needs CUDA tensors, got {device}")
        _check_field(splats, deformed_means, jacobian)
        dtype = splats.means.dtype
        for name, t in (("deformed_means", deformed_means), ("jacobian", jacobian)):
            if t.dtype != dtype or t.device != device:
                raise ValueError(f"{name} must be {dtype} on {device}, got {t.dtype} on {t.device}")
        self._inputs = (*splats.as_dict().values(), deformed_means, jacobian)  # kept alive
        self._key = self._key_of(splats, deformed_means, jacobian)
        settings = settings or DeformSettings()
        good = _nonfinite_mask(splats)
        self._lam = torch.zeros((), dtype=dtype, device=device)

        def run() -> Splats:
            return _fast_core(splats, deformed_means, jacobian, self._lam, settings, good)

        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            for _ in range(2):  # fills the SH projector cache and the allocator before capture
                run()
        torch.cuda.current_stream(device).wait_stream(side)
        self._graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self._graph, capture_error_mode="thread_local"):
            self._out = run()

    @staticmethod
    def _key_of(
        splats: Splats, deformed_means: Tensor, jacobian: Tensor
    ) -> tuple[tuple[int, tuple[int, ...], torch.dtype], ...]:
        tensors = (*splats.as_dict().values(), deformed_means, jacobian)
        return tuple((t.data_ptr(), tuple(t.shape), t.dtype) for t in tensors)

    def matches(self, splats: Splats, deformed_means: Tensor, jacobian: Tensor) -> bool:
        """Whether these are the captured tensors (same storage, shapes and dtypes)."""
        return self._key == self._key_of(splats, deformed_means, jacobian)

    def __call__(self, lam: float) -> Splats:
        """The Gaussians at ``lam``. The returned tensors are the graph's own outputs: the next
        call overwrites them, so copy what must outlive it.

        Raises:
            ValueError: if ``lam`` is NaN or infinite.
        """
        self._lam.fill_(check_lambda(lam))
        self._graph.replay()
        return self._out


def deform_splats(
    splats: Splats,
    cage_src: Cage,
    cage_dst: Cage,
    settings: DeformSettings | None = None,
    progress: Progress | None = None,
    seed: int = 0,
) -> tuple[Splats, DeformField, dict[str, Any]]:
    """Deform Gaussians by a cage pair at ``settings.interpolation`` (both stages, timed).

    Args:
        splats: N source Gaussians.
        cage_src: source cage C enclosing them (outward winding).
        cage_dst: deformed cage C' (same faces).
        settings: options (defaults if None).
        progress: optional ``progress(done, total)`` callback of the MVC/Jacobian stage.
        seed: seed of the sampled Jacobian scheme.

    Returns:
        splats: the deformed Gaussians (input dtypes and device).
        field: the λ = 1 deformation of the centres (reuse it for other λ).
        stats: the field's and the update's stats, plus ``timings`` in seconds
            (``mvc_jacobian``, ``covariance_sh``, ``total``).
    """
    settings = settings or DeformSettings()
    device = splats.means.device
    _sync(device)
    t0 = time.perf_counter()
    field_ = compute_deformation(splats.means, cage_src, cage_dst, settings, progress, seed)
    _sync(device)
    t1 = time.perf_counter()
    out, apply_stats = apply_deformation(splats, field_, settings.interpolation, settings)
    _sync(device)
    t2 = time.perf_counter()
    stats = {**field_.stats, **apply_stats}
    stats["timings"] = {"mvc_jacobian": t1 - t0, "covariance_sh": t2 - t1, "total": t2 - t0}
    return out, field_, stats


def deform_at_lambda(
    lam: float,
    source: Splats,
    deformed_means: Tensor,
    jacobian: Tensor,
    fast: bool = False,
    rotate_sh: bool = True,
) -> Splats:
    """Gaussians deformed by the λ-interpolated cage map, from the map at λ = 1.

    μ(λ) = λ·μ' + (1−λ)·μ and J(λ) = λ·J + (1−λ)·I; quats and scales from the SVD of J(λ)·R·S, SH
    rotated by the polar rotation of J(λ); opacities and features_dc unchanged.

    Args:
        lam: interpolation weight (0 = source, 1 = deformed; others extrapolate).
        source: the N source Gaussians.
        deformed_means: [N, 3] deformed centres μ' at λ = 1.
        jacobian: [N, 3, 3] J = ∂μ'/∂μ at λ = 1.
        fast: :func:`apply_deformation_fast` (maths in the inputs' dtype: Jacobi SVD, 12 SH directions)
            instead of the float64 reference `apply_deformation`.
        rotate_sh: rotate features_rest by the polar rotation of J(λ) (False keeps the source's).

    Returns:
        The Gaussians at λ, in the dtypes and on the device of `source`.
    """
    settings = DeformSettings(rotate_sh=rotate_sh)
    if fast:
        return apply_deformation_fast(source, deformed_means, jacobian, lam, settings)
    every = torch.ones(source.num, dtype=torch.bool, device=source.means.device)
    field = DeformField(deformed_means=deformed_means, jacobian=jacobian, inside=every, finite=every)
    return apply_deformation(source, field, lam, settings)[0]
