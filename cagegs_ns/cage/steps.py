"""The training-step machinery of cage learning (:mod:`cagegs_ns.cage.learn`): Adam without
``torch.optim``, a step run eagerly or as a replayed CUDA graph, the loss log, the progress bar and
timing laps.
"""

from __future__ import annotations

import time
import warnings

import torch
from torch import Tensor

from cagegs_ns.threads import adapt_threads

LOG_EVERY = 10
"""Steps between reads of the loss values (each read waits for the GPU; the history keeps every step)."""


class LossLog:
    """Per-step loss terms kept as tensors and turned into floats every ``LOG_EVERY`` steps, so a
    CUDA loop is not synchronised at every step; also drives the progress bar."""

    def __init__(self, history: list[dict[str, float]], bar, task, extra: dict[str, float] | None = None):
        self.history, self.bar, self.task, self.extra = history, bar, task, extra or {}
        self.pending: list[tuple[list[str], Tensor]] = []

    def add(self, names: list[str], values: Tensor) -> None:
        """One step: the loss terms ``names`` and a 1-D tensor of their values with the total last."""
        self.pending.append((names, values))
        if len(self.pending) >= LOG_EVERY:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        flat = torch.cat([values for _, values in self.pending]).tolist()
        i = 0
        for names, values in self.pending:
            record = dict(zip([*names, "total"], flat[i : i + values.numel()], strict=True))
            i += values.numel()
            record.update(self.extra)
            self.history.append(record)
        self.pending = []
        last = {k: v for k, v in self.history[-1].items() if k != "stage"}
        self.bar.update(
            self.task, completed=len(self.history), terms=" ".join(f"{k} {v:.3g}" for k, v in last.items())
        )


ADAPT_EVERY = 20
"""CPU steps between revisions of a thread count chosen from the load (:func:`cagegs_ns.threads.adapt_threads`)."""


def adapt(device: torch.device, step: int) -> None:
    if device.type == "cpu" and step % ADAPT_EVERY == 0:
        adapt_threads()


GRAPH_WARMUP = 3
"""Eager steps of a stage (on a side stream) before its step is captured as a CUDA graph."""


def sync(cuda: bool) -> None:
    if cuda:
        torch.cuda.synchronize()


class Lap:
    """Seconds between successive ``lap`` calls, CUDA-synchronised on a GPU (set-up phases only)."""

    def __init__(self, device: torch.device, seconds: dict[str, float]) -> None:
        self.cuda, self.seconds = device.type == "cuda", seconds
        sync(self.cuda)
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        sync(self.cuda)
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self.t
        self.t = now


class Stepper:
    """Runs one stage's training step, eagerly or as a replayed CUDA graph.

    ``step_fn(inputs)`` does forward, backward and optimiser step on the static ``inputs`` (device
    tensors that the caller's values are copied into) and returns a 1-D tensor of loss values.
    On CUDA with ``use_graph``, the first ``GRAPH_WARMUP`` calls run eagerly on a side stream (as
    capture needs: optimiser state and lazy library handles exist before it), the next one
    captures the step and replays it, and every later call only copies its values in and replays.
    """

    def __init__(self, step_fn, inputs: dict[str, Tensor], zero_grad, use_graph: bool, name: str) -> None:
        self.step_fn, self.inputs, self.zero_grad, self.name = step_fn, inputs, zero_grad, name
        self.use_graph = use_graph
        self.graph = None
        self.out: Tensor | None = None
        self.calls = 0
        self.failed: str | None = None
        self.replayed = False
        self.seconds: dict[str, float] = {}
        """Wall seconds of the first call (``first_step``) and of the capturing one (``capture``)."""

    def release(self) -> None:
        """Frees the captured graph and its memory (the stage is over)."""
        self.graph, self.out = None, None

    def __call__(self, values: dict[str, Tensor | float]) -> Tensor:
        timed = self.calls == 0 or (self.use_graph and self.calls == GRAPH_WARMUP and self.graph is None)
        if not timed:
            return self._call(values)
        label = "first_step" if self.calls == 0 else "capture"
        sync(self.use_graph)
        t0 = time.perf_counter()
        out = self._call(values)
        sync(self.use_graph)
        self.seconds[label] = time.perf_counter() - t0
        return out

    def _call(self, values: dict[str, Tensor | float]) -> Tensor:
        for key, value in values.items():
            if isinstance(value, Tensor):
                self.inputs[key].copy_(value)
            else:
                self.inputs[key].fill_(value)
        self.calls += 1
        if self.graph is not None:
            self.graph.replay()
            return self.out.clone()
        if not self.use_graph:
            self.zero_grad()
            return self.step_fn(self.inputs)
        if self.calls <= GRAPH_WARMUP:
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                self.zero_grad()
                out = self.step_fn(self.inputs)
            torch.cuda.current_stream().wait_stream(side)
            return out
        try:
            graph = torch.cuda.CUDAGraph()
            self.zero_grad()
            with torch.cuda.graph(graph):
                self.out = self.step_fn(self.inputs)
        except Exception as exc:  # capture refused: run this and every later step eagerly
            self.failed = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            warnings.warn(
                f"cage learning ({self.name}): CUDA graph capture failed, running eager steps ({self.failed})",
                RuntimeWarning,
                stacklevel=2,
            )
            self.use_graph, self.out = False, None
            torch.cuda.synchronize()
            self.zero_grad()
            return self.step_fn(self.inputs)
        self.graph, self.replayed = graph, True
        graph.replay()
        return self.out.clone()


class SilentBar:
    """Stand-in for a rich progress bar when ``progress=False`` (rich is not imported)."""

    def __enter__(self) -> SilentBar:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def add_task(self, *args, **kwargs) -> int:
        return 0

    def update(self, *args, **kwargs) -> None:
        return None


def progress_bar(enabled: bool):
    if not enabled:
        return SilentBar()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]cage[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[terms]}"),
    )


class CpuAdam:
    """``torch.optim.Adam`` with its default settings on CPU parameters: the same single-tensor
    update, op for op (so the same bits), without ``torch.optim``, whose optimizers import
    ``torch._dynamo`` when they are built and at every step (seconds on a cold start)."""

    def __init__(self, groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.param_groups = [{**g, "params": list(g["params"])} for g in groups]
        self.betas, self.eps = betas, eps
        self.state: dict[Tensor, dict[str, Tensor]] = {}

    def _with_grads(self):
        """(learning rate, parameter) of every parameter that has a gradient, group by group."""
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is not None:
                    yield group["lr"], p

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if set_to_none:
                    p.grad = None
                elif p.grad is not None:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        for lr, p in self._with_grads():
            state = self.state.get(p)
            if state is None:
                state = self.state[p] = _adam_state(p, torch.device("cpu"))
            grad, exp_avg, exp_avg_sq = p.grad, state["exp_avg"], state["exp_avg_sq"]
            state["step"] += 1
            exp_avg.lerp_(grad, 1 - beta1)
            exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            step = state["step"].item()
            bias_correction1 = 1 - beta1**step
            bias_correction2 = 1 - beta2**step
            step_size = lr / bias_correction1
            bias_correction2_sqrt = bias_correction2**0.5
            denom = (exp_avg_sq.sqrt() / bias_correction2_sqrt).add_(self.eps)
            p.addcdiv_(exp_avg, denom, value=-step_size)


class GraphAdam(CpuAdam):
    """``torch.optim.Adam(capturable=True)`` for a CUDA-graphed step, as torch runs it on CUDA: its
    multi-tensor (``foreach``) capturable update, op for op (step counter, learning rate and bias
    corrections stay on the device, nothing is read back), state allocated when the optimiser is
    built, without ``torch.optim`` and so without the ``torch._dynamo`` import it costs (seconds on
    a cold start). Each group's ``lr`` is a device tensor, set in place by the schedule.

    The multi-tensor order matters: it adds ``eps`` before dividing by the step size, so a group
    whose learning rate is 0 (the encoder and source cage while the warm-up freezes them) leaves
    its parameters as they are. The single-tensor capturable update divides ``sqrt(v)`` by the step
    size first, which is 0 / 0 = NaN wherever a gradient has been exactly 0 (a dead ReLU's weights)."""

    def __init__(self, groups: list[dict], device: torch.device, **kwargs) -> None:
        super().__init__(groups, **kwargs)
        for group in self.param_groups:
            group["lr"] = torch.tensor(float(group["lr"]), device=device)
            for p in group["params"]:
                self.state[p] = _adam_state(p, device)

    @torch.no_grad()
    def step(self) -> None:
        """One update of every parameter with a gradient, all groups in one multi-tensor pass (each
        parameter's learning rate its group's device tensor): per element the same operations as
        torch's per-group passes, in a quarter of the launches for the network's four groups."""
        beta1, beta2 = self.betas
        with_grads = list(self._with_grads())
        if not with_grads:
            return
        lrs = [lr for lr, _ in with_grads]
        params = [p for _, p in with_grads]
        states = [self.state[p] for p in params]
        grads = [p.grad for p in params]
        exp_avgs = [s["exp_avg"] for s in states]
        exp_avg_sqs = [s["exp_avg_sq"] for s in states]
        steps = [s["step"] for s in states]
        torch._foreach_add_(steps, 1)
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
        torch._foreach_mul_(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, 1 - beta2)
        bias_correction1 = torch._foreach_pow(beta1, steps)
        bias_correction2 = torch._foreach_pow(beta2, steps)
        torch._foreach_sub_(bias_correction1, 1)
        torch._foreach_sub_(bias_correction2, 1)
        torch._foreach_neg_(bias_correction2)
        torch._foreach_div_(bias_correction1, lrs)
        torch._foreach_reciprocal_(bias_correction1)  # -lr / (1 - beta1^t)
        torch._foreach_sqrt_(bias_correction2)
        denom = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denom, bias_correction2)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_div_(denom, bias_correction1)
        torch._foreach_addcdiv_(params, exp_avgs, denom)


def _adam_state(p: Tensor, device: torch.device) -> dict[str, Tensor]:
    """Adam's state of one parameter: the step counter (on ``device``) and both moments."""
    return {
        "step": torch.zeros((), dtype=_scalar_dtype(), device=device),
        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
    }


def _scalar_dtype() -> torch.dtype:
    """The dtype of Adam's step counter (``torch.optim.optimizer._get_scalar_dtype``)."""
    return torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32


def make_adam(groups: list[dict], use_graph: bool, device: torch.device):
    """Adam: on the CPU :class:`CpuAdam`; for a CUDA-graphed step :class:`GraphAdam` (capturable,
    each group's learning rate a device tensor, so that the schedule reaches the replayed step);
    eagerly on another device ``torch.optim.Adam``."""
    if use_graph:
        return GraphAdam(groups, device)
    if device.type == "cpu":
        return CpuAdam(groups)
    return torch.optim.Adam(groups)


def set_lr(group: dict, value: float) -> None:
    if isinstance(group["lr"], Tensor):
        group["lr"].fill_(value)
    else:
        group["lr"] = value
