"""GPU smoke test: gsplat rasterisation and our MVC on CUDA, with timings."""

import time

import torch
from gsplat import rasterization

dev = torch.device("cuda")
n = 200_000
g = torch.Generator(device=dev).manual_seed(0)
means = torch.randn(n, 3, device=dev, generator=g) * 0.5
quats = torch.nn.functional.normalize(torch.randn(n, 4, device=dev, generator=g), dim=-1)
scales = torch.rand(n, 3, device=dev, generator=g) * 0.02
opac = torch.rand(n, device=dev, generator=g)
colors = torch.rand(n, 3, device=dev, generator=g)
viewmat = torch.eye(4, device=dev)[None]
viewmat[0, 2, 3] = 3.0
K = torch.tensor([[[300.0, 0, 200], [0, 300.0, 200], [0, 0, 1]]], device=dev)
for _ in range(3):
    torch.cuda.synchronize()
    t = time.perf_counter()
    img, alpha, _ = rasterization(means, quats, scales, opac, colors, viewmat, K, 400, 400)
    torch.cuda.synchronize()
    print(
        f"rasterization 200k -> {tuple(img.shape)} {1e3 * (time.perf_counter() - t):.1f} ms, alpha mean {alpha.mean():.3f}"
    )

import trimesh  # noqa: E402

from cagegs_ns.ops.mvc import mean_value_coordinates_chunked  # noqa: E402

m = trimesh.creation.icosphere(1)
v = torch.tensor(m.vertices, device=dev, dtype=torch.float64)
f = torch.tensor(m.faces, device=dev)
x = (torch.rand(1_000_000, 3, device=dev, dtype=torch.float64) * 2 - 1) * 0.5
for ce in [4_000_000, 16_000_000, 64_000_000]:
    torch.cuda.synchronize()
    t = time.perf_counter()
    phi, w = mean_value_coordinates_chunked(x, v, f, ce)
    torch.cuda.synchronize()
    print(
        f"MVC 1M x 80 faces f64 chunk {ce}: {time.perf_counter() - t:.3f} s, peak {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB"
    )
