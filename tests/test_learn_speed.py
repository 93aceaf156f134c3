"""Speed-motivated internals of cage learning that must not change its results."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _subprocess import repo_env

from cagegs_ns.cage import steps


def _params(seed: int) -> list[torch.nn.Parameter]:
    gen = torch.Generator().manual_seed(seed)
    return [
        torch.nn.Parameter(torch.randn(7, 5, generator=gen, dtype=torch.float64)),
        torch.nn.Parameter(torch.randn(13, generator=gen, dtype=torch.float64)),
        torch.nn.Parameter(torch.randn(3, 4, generator=gen, dtype=torch.float32)),
    ]


def test_cpu_adam_matches_torch_adam_bit_for_bit():
    ours_p, ref_p = _params(0), _params(0)
    ours = steps.CpuAdam([{"params": ours_p[:2], "lr": 1e-3, "name": "a"}, {"params": ours_p[2:], "lr": 0.0}])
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


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.cuda)])
def test_learning_does_not_import_torch_dynamo(device):
    """Building and stepping a torch optimizer imports torch._dynamo (seconds on a cold start)."""
    if device == "cuda" and not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    code = f"""
import sys, torch
from cagegs_ns.cage.learn import CageLearnConfig, learn_cages
gen = torch.Generator().manual_seed(0)
src = torch.rand(600, 3, generator=gen, dtype=torch.float64).to("{device}")
tgt = (torch.rand(600, 3, generator=gen, dtype=torch.float64) * 1.2).to("{device}")
learn_cages(src, tgt, CageLearnConfig(num_steps=3, refine_steps=2, batch_size=64, encoder_points=128,
            eval_samples=200), progress=False)
print("dynamo" if "torch._dynamo" in sys.modules else "no dynamo")
"""
    env = repo_env(OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip().splitlines()[-1] == "no dynamo"


def _graph_adam_run(device: str, monkeypatch=None):
    """25 steps of ours and of torch's capturable multi-tensor Adam (what ``torch.optim.Adam``
    runs on CUDA) on the same gradients, some of whose entries are exactly 0, with one group's
    learning rate 0 for the first ten steps (as the warm-up freezes the encoder)."""
    if monkeypatch is not None:  # torch checks that capturable parameters sit on a CUDA-like device
        import torch.optim.adam as adam_mod

        monkeypatch.setattr(adam_mod, "_get_capturable_supported_devices", lambda *a, **k: ["cpu", "cuda"])
    ours_p, ref_p = (
        [torch.nn.Parameter(p.detach().to(device)) for p in _params(0)],
        [torch.nn.Parameter(p.detach().to(device)) for p in _params(0)],
    )
    groups = lambda ps: [{"params": ps[:2], "lr": 1e-3, "name": "a"}, {"params": ps[2:], "lr": 0.0}]  # noqa: E731
    ours = steps.GraphAdam(groups(ours_p), torch.device(device))
    ref = torch.optim.Adam(groups(ref_p), capturable=True, foreach=True)
    for g in ref.param_groups:
        g["lr"] = torch.tensor(float(g["lr"]), device=device)
    gen = torch.Generator().manual_seed(1)
    frozen_before = [p.detach().clone() for p in ours_p[2:]]
    for step in range(25):
        grads = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in ours_p]
        grads = [(g * (g.abs() > 0.5)).to(device) for g in grads]  # exact zeros, as a dead ReLU's
        for opt, params in ((ours, ours_p), (ref, ref_p)):
            opt.zero_grad(set_to_none=True)
            for p, g in zip(params, grads, strict=True):
                p.grad = g.clone()
            if step == 10:  # the schedule fills the learning-rate tensors in place
                opt.param_groups[0]["lr"].fill_(1e-4)
                opt.param_groups[1]["lr"].fill_(5e-3)
            opt.step()
        if step == 9:  # learning rate 0: unchanged (not NaN where the gradients were 0)
            for p, before in zip(ours_p[2:], frozen_before, strict=True):
                assert torch.equal(p.detach(), before), f"step {step}"
        for a, b in zip(ours_p, ref_p, strict=True):
            assert torch.isfinite(a).all(), f"step {step}"
            torch.testing.assert_close(a, b, atol=0, rtol=0, msg=f"step {step}")


def test_graph_adam_matches_torch_capturable_adam_bit_for_bit_on_cpu(monkeypatch):
    """The CUDA-graph optimiser's update, op for op torch's capturable multi-tensor Adam (checked on
    the CPU)."""
    _graph_adam_run("cpu", monkeypatch)


@pytest.mark.cuda
def test_graph_adam_matches_torch_capturable_adam_on_cuda():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    _graph_adam_run("cuda")


@pytest.mark.cuda
def test_a_cuda_job_does_not_import_scipy(tmp_path):
    """On CUDA the whole job (a .ply in, a mesh target, a .ply out) runs without scipy, whose import
    costs a fresh process about half a second (the density split searches neighbours on the GPU),
    and times the CUDA context's creation as its first stage."""
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    _no_scipy_job(tmp_path, "cuda", expect_scipy=False)


def _no_scipy_job(tmp_path: Path, device: str, expect_scipy: bool) -> None:
    from cagegs_ns.example import make_procedural_splats, make_procedural_target_mesh
    from cagegs_ns.io.ply import write_gaussian_ply

    make_procedural_target_mesh().export(tmp_path / "target.obj")
    write_gaussian_ply(tmp_path / "src.ply", make_procedural_splats(n=5000, sh_degree=1, seed=0))
    code = f"""
import sys
from dataclasses import replace
from pathlib import Path
from cagegs_ns import Job, Output, Runtime, Source, Target, run
tmp = Path({str(tmp_path)!r})
job = Job.from_preset("default", source=Source(ply=tmp / "src.ply"), target=Target(path=tmp / "target.obj"),
                      output=Output(output_ply=tmp / "out.ply"), runtime=Runtime(device={device!r}, progress=False))
outcome = run(replace(job, learn=replace(job.learn, num_steps=20, refine_steps=5)))
print(next(iter(outcome.timings)), "scipy.spatial" in sys.modules)
"""
    env = repo_env(OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    # on CUDA the context's creation is timed first, as its own stage
    first = "cuda_init" if device == "cuda" else "resolve_target"
    assert res.stdout.split()[-2:] == [first, str(expect_scipy)], res.stdout[-500:]


def test_the_no_scipy_job_script_runs_on_the_cpu(tmp_path):
    """The CUDA test's job, on the CPU, where the k-d trees do import scipy (the check can fail)."""
    _no_scipy_job(tmp_path, "cpu", expect_scipy=True)
