"""Speed-motivated internals of cage learning that must not change its results."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from cagegs_ns.cage import learn


def _params(seed: int) -> list[torch.nn.Parameter]:
    gen = torch.Generator().manual_seed(seed)
    return [
        torch.nn.Parameter(torch.randn(7, 5, generator=gen, dtype=torch.float64)),
        torch.nn.Parameter(torch.randn(13, generator=gen, dtype=torch.float64)),
        torch.nn.Parameter(torch.randn(3, 4, generator=gen, dtype=torch.float32)),
    ]


def test_cpu_adam_matches_torch_adam_bit_for_bit():
    ours_p, ref_p = _params(0), _params(0)
    ours = learn._CpuAdam(
        [{"params": ours_p[:2], "lr": 1e-3, "name": "a"}, {"params": ours_p[2:], "lr": 0.0}]
    )
    ref = torch.optim.Adam([{"params": ref_p[:2], "lr": 1e-3, "name": "a"}, {"params": ref_p[2:], "lr": 0.0}])
    gen = torch.Generator().manual_seed(1)
    for step in range(25):
        grads = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in ours_p]
        for opt, params in ((ours, ours_p), (ref, ref_p)):
            opt.zero_grad(set_to_none=True)
            for p, g in zip(params, grads, strict=True):
                if not (step == 3 and p is params[1]):  # a parameter without a gradient
                    p.grad = g.clone()
            if step == 10:  # the schedule changes the learning rate in place
                opt.param_groups[0]["lr"] = 1e-4
                opt.param_groups[1]["lr"] = 5e-3
            opt.step()
        for a, b in zip(ours_p, ref_p, strict=True):
            assert torch.equal(a, b), f"step {step}"
    assert [g["name"] for g in ours.param_groups[:1]] == ["a"]


def test_cpu_learning_does_not_import_torch_dynamo():
    """Building and stepping a torch optimizer imports torch._dynamo (seconds on a cold start)."""
    code = """
import sys, torch
from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
gen = torch.Generator().manual_seed(0)
src = torch.rand(600, 3, generator=gen, dtype=torch.float64)
tgt = torch.rand(600, 3, generator=gen, dtype=torch.float64) * 1.2
learn_cages(src, tgt, CageLearnConfig(num_steps=3, refine_steps=2, batch_size=64, encoder_points=128,
            eval_samples=200), progress=False)
print("dynamo" if "torch._dynamo" in sys.modules else "no dynamo")
"""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]), "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "no dynamo"
