"""Cage deformation as a function of the deformed cage only (for fitting the deformed cage).

With the source cage C fixed, the mean value coordinates φ(μ) [V] of a Gaussian centre and their
spatial gradients ∇φ(μ) [V, 3] are constants, and the deformation is *linear* in the deformed
cage C' [V, 3]:

    μ'(C') = Σ_i φ_i C'_i              (the deformed centre)
    J(C')  = Σ_i C'_i ⊗ ∇φ_i           (its exact Jacobian ∂μ'/∂μ)
    Σ'(C') = (J R S)(J R S)ᵀ           (the deformed covariance)

So a renderer fed with μ' and Σ' passes gradients straight into C'. φ and ∇φ are computed once,
in float64, with forward-mode AD (three JVPs per chunk of points).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from cagegs_ns.ops.mvc import chunk_slices, default_chunk_elements, mean_value_coordinates
from cagegs_ns.ops.quaternion import quat_to_rotmat
from cagegs_ns.types import Cage, Splats


def mvc_gradients(
    points: Tensor,
    verts: Tensor,
    faces: Tensor,
    chunk_elements: int | None = None,
    return_wsum: bool = False,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """Mean value coordinates and their spatial gradients (forward AD, chunked, float64, no graph).

    Args:
        points: [N, 3] query points.
        verts: [V, 3] source cage vertices.
        faces: [F, 3] int64 faces, outward winding.
        chunk_elements: point-face pairs per chunk (default: the MVC default for the device, a
            quarter of it since forward AD holds about four times the memory).
        return_wsum: also return the unnormalised weight sums (the inside test).

    Returns:
        phi: [N, V] float64 coordinates (rows sum to 1).
        grad_phi: [N, V, 3] float64, ``grad_phi[n, i, b] = ∂φ_i/∂x_b`` at ``points[n]``. Rows sum
            to zero and ``Σ_i verts_i ⊗ grad_phi[n, i] = I`` (linear precision).
        wsum: [N] float64 (only with ``return_wsum``): > 0 inside the cage, < 0 outside.
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape [N, 3], got {tuple(points.shape)}")
    if verts.dim() != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape [V, 3], got {tuple(verts.shape)}")
    pts = points.detach().to(torch.float64)
    v = verts.detach().to(torch.float64).to(pts.device)
    f = faces.to(pts.device).long()
    num_v = v.shape[0]
    if pts.shape[0] == 0:
        empty = (pts.new_zeros(0, num_v), pts.new_zeros(0, num_v, 3))
        return (*empty, pts.new_zeros(0)) if return_wsum else empty
    budget = chunk_elements or max(1, default_chunk_elements(pts.device) // 4)

    def phi_of(x: Tensor) -> tuple[Tensor, Tensor]:
        return mean_value_coordinates(x, v, f)

    # The three JVPs run as one: every point is repeated three times, each copy with one unit
    # tangent, so a chunk of n points is one forward pass over 3n points.
    phis, grads, wsums = [], [], []
    with torch.no_grad(), warnings.catch_warnings():
        # torch's first forward-AD call loads decompositions through the deprecated torch.jit.script.
        warnings.filterwarnings("ignore", message=r".*torch\.jit\.script.*", category=FutureWarning)
        for sl in chunk_slices(pts.shape[0], f.shape[0], max(1, budget // 3)):
            x = pts[sl]
            n = x.shape[0]
            x3 = x.repeat(3, 1)
            tangent = torch.eye(3, dtype=x.dtype, device=x.device).repeat_interleave(n, 0)
            (phi3, wsum3), (dphi3, _) = torch.func.jvp(phi_of, (x3,), (tangent,))
            phis.append(phi3[:n])
            wsums.append(wsum3[:n])
            grads.append(dphi3.reshape(3, n, num_v).permute(1, 2, 0))
    if return_wsum:
        return torch.cat(phis), torch.cat(grads), torch.cat(wsums)
    return torch.cat(phis), torch.cat(grads)


@dataclass
class LinearCageDeformer:
    """Gaussians of a source model, ready to be deformed by any deformed cage (linear in C').

    Attributes:
        phi: [N, V] MVC coordinates of the centres w.r.t. the source cage.
        grad_phi: [N, V, 3] their spatial gradients.
        rs: [N, 3, 3] ``R diag(exp(s))`` of every Gaussian (so Σ = rs rsᵀ).
        opacities: [N] activated opacities in (0, 1).
        inside: [N] bool, True where the centre lies inside the source cage (W > 0).
        faces: [F, 3] the cage's faces.
    """

    phi: Tensor
    grad_phi: Tensor
    rs: Tensor
    opacities: Tensor
    inside: Tensor
    faces: Tensor

    @classmethod
    def from_splats(
        cls,
        splats: Splats,
        cage: Cage,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        chunk_elements: int | None = None,
    ) -> LinearCageDeformer:
        """Precompute φ, ∇φ (float64, then cast to ``dtype``) and R S for ``splats`` in ``cage``.

        Args:
            splats: N source Gaussians.
            cage: the source cage C.
            dtype: dtype of the stored tensors (float32 for gsplat, float64 for checks).
            device: where to compute and keep them (default: the splats' device).
            chunk_elements: see :func:`mvc_gradients`.
        """
        device = torch.device(device) if device is not None else splats.means.device
        phi, grad_phi, wsum = mvc_gradients(
            splats.means.to(device), cage.verts.to(device), cage.faces, chunk_elements, return_wsum=True
        )
        rot = quat_to_rotmat(splats.quats.detach().to(device, torch.float64))
        rs = rot * torch.exp(splats.scales.detach().to(device, torch.float64))[:, None, :]
        opac = torch.sigmoid(splats.opacities.detach().to(device, torch.float64)[:, 0])
        return cls(
            phi=phi.to(dtype),
            grad_phi=grad_phi.to(dtype),
            rs=rs.to(dtype),
            opacities=opac.to(dtype),
            inside=wsum > 0,
            faces=cage.faces.to(device),
        )

    @property
    def num(self) -> int:
        return int(self.phi.shape[0])

    def index(self, idx: Tensor) -> LinearCageDeformer:
        """The subset of Gaussians ``idx`` (bool mask or indices)."""
        return LinearCageDeformer(
            self.phi[idx], self.grad_phi[idx], self.rs[idx], self.opacities[idx], self.inside[idx], self.faces
        )

    def to(self, device: torch.device | str) -> LinearCageDeformer:
        """The same deformer on ``device``."""
        return LinearCageDeformer(
            *(
                t.to(device)
                for t in (self.phi, self.grad_phi, self.rs, self.opacities, self.inside, self.faces)
            )
        )

    def means(self, cage_verts: Tensor) -> Tensor:
        """[N, 3] deformed centres ``φ C'`` for deformed cage vertices ``cage_verts`` [V, 3]."""
        return self.phi @ cage_verts.to(self.phi.dtype)

    def jacobians(self, cage_verts: Tensor) -> Tensor:
        """[N, 3, 3] Jacobians ``J[n, a, b] = Σ_i C'[i, a] ∂φ_i/∂x_b`` for ``cage_verts`` [V, 3]."""
        return torch.einsum("nib,ia->nab", self.grad_phi, cage_verts.to(self.grad_phi.dtype))

    def covariances(self, cage_verts: Tensor) -> Tensor:
        """[N, 3, 3] deformed covariances ``(J R S)(J R S)ᵀ`` for ``cage_verts`` [V, 3]."""
        m = self.jacobians(cage_verts) @ self.rs
        return m @ m.transpose(-1, -2)

    def deform(self, cage_verts: Tensor) -> tuple[Tensor, Tensor]:
        """(means [N, 3], covariances [N, 3, 3]) for deformed cage vertices ``cage_verts`` [V, 3]."""
        return self.means(cage_verts), self.covariances(cage_verts)
