"""Learn a cage pair (C_s, C_s→t) that carries a source point set onto a target.

The method: docs/design.md, "The cage pair and λ".

The network of :mod:`cagegs_ns.cage.network` is optimised for one pair (no pre-training) with
Adam on the losses of :mod:`cagegs_ns.cage.losses`. Learning happens in NeuralCage's normalised
frame (each set centred on its bounding box and divided by its largest absolute coordinate); the
cages are returned in the source's world frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields, replace

import torch
from torch import Tensor

from cagegs_ns.cage import losses as L
from cagegs_ns.cage.network import CageNetwork
from cagegs_ns.cage.steps import Lap, LossLog, Stepper, adapt, make_adam, progress_bar, set_lr
from cagegs_ns.cage.template import fit_template, resolve_template, subdivision
from cagegs_ns.cage.unfold import FoldCheck, box_points, fold_barrier, fold_check, merge_checks, unfold
from cagegs_ns.ops.chamfer import chamfer_distance, normalise_points
from cagegs_ns.ops.mvc import mean_value_coordinates, mean_value_coordinates_chunked
from cagegs_ns.ops.native import fused_kernels, fused_kernels_on
from cagegs_ns.types import Cage


@dataclass
class CageLearnConfig:
    """Settings of per-pair cage learning (defaults follow NeuralCage where it has a value)."""

    num_steps: int = 300
    """Adam steps of the network stage."""
    lr: float = 1e-3
    """Adam learning rate of the encoder, merger and deformed-cage decoder."""
    source_cage_lr_factor: float = 0.1
    """Learning-rate factor of the source-cage decoder."""
    warmup_fraction: float = 0.2
    """Fraction of the steps during which only the deformation is learned (source cage and encoder
    frozen)."""
    lr_decay_at: tuple[float, ...] = (0.8,)
    """Fractions of the steps at which the learning rate is multiplied by ``lr_decay``."""
    lr_decay: float = 0.1
    """Learning-rate factor at each ``lr_decay_at``."""
    grad_clip_value: float | None = 0.1
    """Per-element gradient clamp; None disables it."""
    batch_size: int = 1024
    """Source and target points drawn per step."""
    encoder_points: int = 2048
    """Points of each set fed to the encoder (one fixed subset for the whole run)."""
    bottleneck: int = 256
    """Encoder code size."""
    template: str = "icosphere42"
    """Cage template: ``icosphere42`` (42 vertices, 80 faces), ``icosphere<N>``, ``sphere<N>``
    (Fibonacci, exactly N vertices) or a path to a closed mesh."""
    margin: float = 0.1
    """Relative clearance of the fitted template around the source samples."""
    anisotropic_template: bool = False
    """Stretch the template to the source's bounding-box aspect before fitting."""
    chamfer_weight: float = L.NEURALCAGE_WEIGHTS["chamfer"]
    """Weight of the Chamfer alignment loss."""
    mvc_weight: float = L.NEURALCAGE_WEIGHTS["mvc"]
    """Weight of the MVC positivity loss."""
    normal_weight: float = L.NEURALCAGE_WEIGHTS["normal"]
    """Weight of the normal preservation loss."""
    p2f_weight: float = L.NEURALCAGE_WEIGHTS["p2f"]
    """Weight of the point-to-surface loss."""
    enclosure_weight: float = 10.0
    """Weight of the enclosure term that keeps source samples inside C_s while the source cage
    learns (not a NeuralCage loss; 0 disables it)."""
    enclosure_margin: float = 0.02
    """Relative clearance the enclosure term asks for."""
    ramp_shape_losses: bool = True
    """Ramp the normal and point-to-surface weights from a tenth to the full value over training."""
    symmetry: str | None = None
    """Mirror axis of the optional symmetry loss (``"x"``: the plane x = 0 of the normalised frame);
    None disables it."""
    symmetry_weight: float = L.NEURALCAGE_WEIGHTS["symmetry"]
    """Weight of the symmetry loss when enabled."""
    knn: int = L.NEURALCAGE_KNN
    """Patch size of the normal and point-to-surface terms."""
    refine_steps: int = 200
    """Steps of a second stage that optimises the deformed cage's vertices directly, the learned
    source cage fixed (0 disables it)."""
    refine_lr: float = 5e-3
    """Adam learning rate of the refinement stage."""
    refine_subdivisions: int = 0
    """Times both learned cages are split 1-to-4 at their edge midpoints before the refinement
    (coarse to fine: 42 → 162 vertices for one; the source cage keeps its surface). The returned
    cages have the finer faces; each split makes the refinement and the deformation about four
    times as costly per Gaussian (0: the refinement runs on the network's cages)."""
    fold_weight: float = 1.0
    """Weight of the refinement's fold barrier: the mean of relu(fold_margin - det J)² over the
    fold-check points (0 disables it)."""
    fold_margin: float = 0.1
    """det J below which the fold barrier acts."""
    min_det: float = 0.02
    """Smallest det J the learned cage pair may have at any fold-check point: the final projection
    (:func:`cagegs_ns.cage.unfold.unfold`) moves the deformed cage's vertices until it holds."""
    fold_check_points: int = 8192
    """Random points inside the source cage checked for folds, besides the source samples."""
    eval_samples: int = 5000
    """Points of each set used for the Chamfer before/after report."""
    cuda_graph: bool = True
    """On CUDA, capture each stage's training step once as a CUDA graph and replay it (a capture
    that fails falls back to eager steps with one warning)."""
    fused_kernels: bool = True
    """On CUDA, compute the source cage's mean value coordinates and the normal and point-to-surface
    terms, with their gradients, by the fused kernels of :mod:`cagegs_ns.ops.native` (built with
    nvcc on first use; without nvcc, PyTorch with one warning): the same formulas in a few launches
    instead of hundreds, which is most of a CUDA step's time."""


@dataclass
class LearnedCages:
    """Result of :func:`learn_cages`.

    Attributes:
        cage_src: C_s in the source's world frame.
        cage_dst: C_s→t in the source's world frame (or with the target's scale, see
            ``keep_target_scale`` of :func:`learn_cages`); same faces and vertex order as cage_src.
        losses: per step, the weighted loss terms and their sum (``"total"``).
        chamfer_before: Chamfer distance of source vs target, normalised frame.
        chamfer_after: Chamfer distance of deformed source vs target, normalised frame.
        timings: seconds per stage (``setup``, ``learn`` (both stages), ``refine`` (the second
            stage alone), ``eval``, ``total``), ``per_step`` (one network step), the set-up's
            phases (``setup.inputs``, ``setup.template``, ``setup.network``, ``setup.optimizer``,
            ``setup.subsets`` (with every step's batch), ``setup.mvc_pool``, ``setup.patches``
            (every network step's source patches)), ``refine.patches`` (the refinement steps'
            source patches, part of ``refine``) and per stage (``warmup``, ``network``,
            ``refine``) its first step (``<stage>.first_step``) and, on CUDA, the step that
            captured its graph (``<stage>.capture``).
        source_center, source_scale, target_center, target_scale: the normalisations
            (``normalised = (world - center) / scale``).
        outside_fraction: fraction of the evaluation source samples outside C_s (W <= 0).
        config: the settings used, as a dict (with ``seed`` and ``keep_target_scale``).
        cuda_graph: True when training steps were replayed from CUDA graphs and no capture failed.
        fused_kernels: True when the fused kernels of :mod:`cagegs_ns.ops.native` ran.
        unfold: what the final fold projection did (:class:`cagegs_ns.cage.unfold.UnfoldReport` as
            a dict, with ``check_points``, the number of points checked).
    """

    cage_src: Cage
    cage_dst: Cage
    losses: list[dict[str, float]]
    chamfer_before: float
    chamfer_after: float
    timings: dict[str, float]
    source_center: Tensor
    source_scale: Tensor
    target_center: Tensor
    target_scale: Tensor
    outside_fraction: float
    config: dict = field(default_factory=dict)
    cuda_graph: bool = False
    fused_kernels: bool = False
    unfold: dict = field(default_factory=dict)

    def normalised_cages(self) -> tuple[Cage, Cage]:
        """Both cages in the learning frame of the source."""
        dst_scale = self.target_scale if self.config.get("keep_target_scale") else self.source_scale
        src = (self.cage_src.verts - self.source_center) / self.source_scale
        dst = (self.cage_dst.verts - self.source_center) / dst_scale
        return Cage(src, self.cage_src.faces), Cage(dst, self.cage_dst.faces)


def _check_points(points: Tensor, name: str) -> Tensor:
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape [P, 3], got {tuple(points.shape)}")
    if points.shape[0] < 4:
        raise ValueError(f"{name} needs at least 4 points, got {points.shape[0]}")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name} contain non-finite coordinates")
    return points.detach().to(torch.float64)


def _subset(num: int, size: int, gen: torch.Generator, device: torch.device) -> Tensor:
    if size >= num:
        return torch.arange(num, device=device)
    return torch.randperm(num, generator=gen, device="cpu")[:size].to(device)


def _draw_batches(
    steps: int, num_a: int, num_b: int, size: int, gen: torch.Generator, device: torch.device
) -> tuple[Tensor, Tensor]:
    """Per-step subsets of two sets for ``steps`` steps, drawn (on the CPU generator, in the order
    a, b, a, b, ...) up front and copied to ``device`` once: no host-device copy inside the loop."""
    a, b = [], []
    for _ in range(steps):
        a.append(_subset(num_a, size, gen, torch.device("cpu")))
        b.append(_subset(num_b, size, gen, torch.device("cpu")))
    if not steps:
        empty = torch.zeros(0, 0, dtype=torch.long, device=device)
        return empty, empty
    return torch.stack(a).to(device), torch.stack(b).to(device)


def _lr_decay(cfg: CageLearnConfig, frac: float) -> float:
    """Learning-rate factor at the fraction ``frac`` of a stage: ``lr_decay`` per ``lr_decay_at`` passed."""
    return cfg.lr_decay ** sum(frac >= f for f in cfg.lr_decay_at)


def _loss_terms(
    cfg: CageLearnConfig,
    xs: Tensor,
    xt: Tensor,
    phi: Tensor,
    cage_src: Tensor,
    cage_dst: Tensor,
    faces: Tensor,
    frozen: bool,
    progress: float,
    normals: Tensor | None,
    patches: L.LocalPatches | None = None,
) -> dict[str, Tensor]:
    """The weighted loss terms of one step (normalised frame; the source bbox centre is 0).

    ``patches`` are the source patches of ``xs`` (:func:`_stage_patches`); without them they are
    searched here."""
    deformed = phi @ cage_dst
    terms: dict[str, Tensor] = {"chamfer": cfg.chamfer_weight * L.alignment_loss(deformed, xt)}
    if not frozen and cfg.mvc_weight > 0:
        terms["mvc"] = cfg.mvc_weight * L.mvc_positivity_loss(phi)
    if not frozen and cfg.enclosure_weight > 0:
        origin = torch.zeros(3, dtype=cage_src.dtype, device=cage_src.device)
        terms["enclose"] = cfg.enclosure_weight * L.enclosure_loss(
            xs, cage_src, faces, origin, cfg.enclosure_margin
        )

    def weight(w: float) -> float:
        return L.ramp_weight(w, progress) if cfg.ramp_shape_losses else w

    if cfg.normal_weight > 0 or cfg.p2f_weight > 0:
        if patches is None:
            patches = L.source_patches(xs, cfg.knn)
        if fused_kernels_on():  # both terms in one kernel
            normal, p2f = (t.mean() for t in L.fused_patch_terms(patches, deformed, normals))
        else:
            geometry = L.deformed_patches(patches, deformed)
            ref = patches if normals is None else replace(patches, normals=normals)
            normal = L.normal_loss(ref, deformed, geometry) if cfg.normal_weight > 0 else None
            p2f = (
                L.point_to_surface_loss(patches, deformed, geometry=geometry) if cfg.p2f_weight > 0 else None
            )
        if cfg.normal_weight > 0:
            terms["normal"] = weight(cfg.normal_weight) * normal
        if cfg.p2f_weight > 0:
            terms["p2f"] = weight(cfg.p2f_weight) * p2f
    if cfg.symmetry is not None and cfg.symmetry_weight > 0:
        sym = L.symmetry_loss(deformed, cfg.symmetry)
        if not frozen:
            sym = sym + L.symmetry_loss(cage_src, cfg.symmetry)
        terms["sym"] = cfg.symmetry_weight * sym
    return terms


def _stage_patches(
    cfg: CageLearnConfig, pool: Tensor, batches: Tensor, use_graph: bool
) -> L.LocalPatches | None:
    """The source patches of every step of a stage, searched before its first step: ``idx``
    [S, P, k], ``normals`` [S, P, 3], ``offsets`` [S, P] for the batches ``pool[batches[s]]``
    (None when no shape loss needs them). The same patches as a per-step
    :func:`cagegs_ns.cage.losses.source_patches`, with the eigenvectors the step's own device
    path takes (closed form for a CUDA-graphed step)."""
    if not (cfg.normal_weight > 0 or cfg.p2f_weight > 0) or batches.numel() == 0:
        return None
    with L.sync_free_3x3(use_graph):
        return L.batched_source_patches(pool[batches], cfg.knn)


_PATCH_FIELDS = tuple(f.name for f in fields(L.LocalPatches))
"""The tensors of a step's source patches, each one of the step's static inputs."""


def _patch_inputs(patches: L.LocalPatches | None) -> dict[str, Tensor]:
    """Static step inputs for one step's slice of :func:`_stage_patches` (none without patches)."""
    if patches is None:
        return {}
    return {name: torch.zeros_like(getattr(patches, name)[0]) for name in _PATCH_FIELDS}


def _patch_values(patches: L.LocalPatches | None, step: int) -> dict[str, Tensor]:
    """Step ``step``'s patches, to be copied into the inputs of :func:`_patch_inputs`."""
    if patches is None:
        return {}
    return {name: getattr(patches, name)[step] for name in _PATCH_FIELDS}


def _step_patches(inp: dict[str, Tensor]) -> L.LocalPatches | None:
    """The step's source patches from its static inputs (None: the stage has none)."""
    if _PATCH_FIELDS[0] not in inp:
        return None
    return L.LocalPatches(**{name: inp[name] for name in _PATCH_FIELDS})


FOLD_BATCH = 4096
"""Fold-check points in each refinement step's barrier (a random subset of them per step)."""


def _refine_deformed_cage(
    cfg: CageLearnConfig,
    pool: Tensor,
    pool_normals: Tensor | None,
    tgt: Tensor,
    cage_src: Tensor,
    cage_dst: Tensor,
    faces: Tensor,
    gen: torch.Generator,
    log: LossLog,
    use_graph: bool = False,
    phases: dict[str, float] | None = None,
    check: FoldCheck | None = None,
) -> tuple[Tensor, Stepper | None]:
    """Second stage: Adam on the deformed cage's vertices, C_s fixed (normalised frame), with the
    fold barrier on ``check`` (``cfg.fold_weight``).

    Returns the refined cage and the stage's stepper (None without steps), released. The search
    of the stage's source patches is timed into ``phases`` (``refine.patches``)."""
    device = pool.device
    phi_pool, _ = mean_value_coordinates_chunked(pool, cage_src, faces, chunk_elements=1 << 19)
    verts = torch.nn.Parameter(cage_dst.clone())
    optim = make_adam([{"params": [verts], "lr": cfg.refine_lr}], use_graph, device)
    batches_s, batches_t = _draw_batches(
        cfg.refine_steps, pool.shape[0], tgt.shape[0], cfg.batch_size, gen, device
    )
    if cfg.refine_steps <= 0:
        return verts.detach(), None
    laps = Lap(device, phases if phases is not None else {})
    patches = _stage_patches(cfg, pool, batches_s, use_graph)
    laps.lap("refine.patches")
    barrier = check is not None and check.num > 0 and cfg.fold_weight > 0
    batches_c = None
    if barrier:  # each step's fold-check points, drawn on a generator of their own
        gen_c = torch.Generator(device="cpu").manual_seed(int(check.num))
        batches_c, _ = _draw_batches(cfg.refine_steps, check.num, 1, FOLD_BATCH, gen_c, device)
    inputs = {
        "bi": torch.zeros_like(batches_s[0]),
        "ti": torch.zeros_like(batches_t[0]),
        **({"ci": torch.zeros_like(batches_c[0])} if barrier else {}),
        **_patch_inputs(patches),
    }
    names: list[str] = []

    def step_fn(inp: dict[str, Tensor]) -> Tensor:
        bi = inp["bi"]
        ns = None if pool_normals is None else pool_normals[bi]
        terms = _loss_terms(
            cfg,
            pool[bi],
            tgt[inp["ti"]],
            phi_pool[bi],
            cage_src,
            verts,
            faces,
            True,
            1.0,
            ns,
            _step_patches(inp),
        )
        if barrier:
            terms["fold"] = cfg.fold_weight * fold_barrier(check, verts, cfg.fold_margin, inp["ci"])
        names[:] = list(terms)
        values = torch.stack([v.to(torch.float64) for v in terms.values()])
        total = values.sum()
        total.backward()
        optim.step()
        return torch.cat([values, total[None]]).detach()

    stepper = Stepper(step_fn, inputs, lambda: optim.zero_grad(set_to_none=True), use_graph, "refine")
    for step in range(cfg.refine_steps):
        adapt(device, step)
        for g in optim.param_groups:  # the first stage's schedule
            set_lr(g, cfg.refine_lr * _lr_decay(cfg, step / max(1, cfg.refine_steps)))
        values = {"bi": batches_s[step], "ti": batches_t[step], **_patch_values(patches, step)}
        if barrier:
            values["ci"] = batches_c[step]
        log.add(names, stepper(values))
    log.flush()
    stepper.release()
    return verts.detach(), stepper


def learn_cages(
    source_points: Tensor,
    target_points: Tensor,
    config: CageLearnConfig | None = None,
    source_normals: Tensor | None = None,
    progress: bool = True,
    *,
    seed: int = 0,
    keep_target_scale: bool = False,
    check_points: Tensor | None = None,
) -> LearnedCages:
    """Learn (C_s, C_s→t) for one source/target pair, fold-free.

    Args:
        source_points: [P, 3] source samples in the source's world frame (e.g. from
            ``cagegs_ns.targets.sample_source_points``).
        target_points: [Q, 3] target samples, already brought into the source's orientation
            (``cagegs_ns.targets.load_target`` with up / yaw / transform).
        config: settings; defaults to ``CageLearnConfig()``.
        source_normals: optional [P, 3] source normals (sign free), e.g. the shortest axes of
            flat Gaussians. When given, the normal-preservation term compares the deformed
            patches' PCA normals with them instead of with the source patches' PCA normals.
        progress: show a rich progress bar with the loss terms.
        seed: seed of the network initialisation and of the per-step subsets.
        keep_target_scale: give the deformed cage the target's size instead of the source's
            (centred where the source was); the source cage always stays in the source's frame.
        check_points: optional [M, 3] more points (source world frame, e.g. Gaussian centres)
            where the deformed cage must not fold, besides the source samples and
            ``config.fold_check_points`` random points inside the source cage.

    Once the source cage is learned, det J at the fold-check points enters the refinement as a
    barrier (``fold_weight``) and a last projection (:func:`cagegs_ns.cage.unfold.unfold`) moves
    the deformed cage until det J > ``min_det`` at every one of them.

    Learning runs on the device of ``source_points``.

    Returns:
        The cages in the source's world frame, the loss curve, the Chamfer distance before and
        after (normalised frame) and timings.
    """
    cfg = config or CageLearnConfig()
    t0 = time.perf_counter()
    device = source_points.device
    src_w = _check_points(source_points, "source points").to(device)
    tgt_w = _check_points(target_points, "target points").to(device)
    if source_normals is not None:
        if source_normals.shape != source_points.shape:
            raise ValueError(
                f"source normals must have the shape of the source points {tuple(source_points.shape)}, "
                f"got {tuple(source_normals.shape)}"
            )
        source_normals = torch.nn.functional.normalize(
            source_normals.detach().to(device, torch.float64), dim=1
        )
    src, s_center, s_scale = normalise_points(src_w, "maxabs")
    tgt, t_center, t_scale = normalise_points(tgt_w, "maxabs")
    phases: dict[str, float] = {}
    laps = Lap(device, phases)
    laps.t = t0
    laps.lap("setup.inputs")
    fused = _use_fused_kernel(cfg, device)
    laps.lap("setup.kernel")
    with fused_kernels(fused):
        template = resolve_template(cfg.template).to(device)
        c0 = fit_template(template, src, cfg.margin, anisotropic=cfg.anisotropic_template).to(device)
        faces = c0.faces.to(device)
        laps.lap("setup.template")

        gen = torch.Generator(device="cpu").manual_seed(seed)
        fork_devices = [device] if device.type == "cuda" else []
        with torch.random.fork_rng(devices=fork_devices):
            torch.manual_seed(seed)
            net = CageNetwork(c0.verts, cfg.bottleneck).to(device)
        laps.lap("setup.network")

        groups = [
            {"params": list(net.encoder.parameters()), "lr": cfg.lr, "name": "encoder"},
            {"params": list(net.merger.parameters()), "lr": cfg.lr, "name": "merger"},
            {"params": list(net.deform_decoder.parameters()), "lr": cfg.lr, "name": "deform"},
            {
                "params": list(net.source_decoder.parameters()),
                "lr": cfg.lr * cfg.source_cage_lr_factor,
                "name": "source",
            },
        ]
        base_lrs = [g["lr"] for g in groups]
        use_graph = bool(cfg.cuda_graph) and device.type == "cuda"
        optim = make_adam(groups, use_graph, device)
        laps.lap("setup.optimizer")
        learn_source = cfg.source_cage_lr_factor > 0
        warmup_steps = int(round(cfg.warmup_fraction * cfg.num_steps)) if learn_source else cfg.num_steps

        # Per-step source subsets come from a pool of 8 batches; while the source cage is frozen
        # (warm-up) it is exactly C0, so the pool's coordinates are computed once.
        pool_size = min(src.shape[0], 8 * cfg.batch_size)
        pool_idx = _subset(src.shape[0], pool_size, gen, device)
        pool = src[pool_idx]
        pool_normals = None if source_normals is None else source_normals[pool_idx]
        # The encoder sees one fixed subset of each set, so the network is a deterministic function
        # of its weights and the cages returned are exactly the ones that were optimised.
        enc_src = src[_subset(src.shape[0], cfg.encoder_points, gen, device)]
        enc_tgt = tgt[_subset(tgt.shape[0], cfg.encoder_points, gen, device)]
        batches_s, batches_t = _draw_batches(
            cfg.num_steps, pool.shape[0], tgt.shape[0], cfg.batch_size, gen, device
        )
        laps.lap("setup.subsets")
        phi_pool = None
        if warmup_steps > 0:
            phi_pool, _ = mean_value_coordinates_chunked(pool, c0.verts, faces, chunk_elements=1 << 19)
        laps.lap("setup.mvc_pool")
        patches = _stage_patches(cfg, pool, batches_s, use_graph)
        laps.lap("setup.patches")
        t_setup = time.perf_counter() - t0

        history: list[dict[str, float]] = []
        t1 = time.perf_counter()
        inputs = {  # the step's inputs (a captured step reads them from these very tensors)
            "bi": torch.zeros(min(cfg.batch_size, pool.shape[0]), dtype=torch.long, device=device),
            "ti": torch.zeros(min(cfg.batch_size, tgt.shape[0]), dtype=torch.long, device=device),
            "ramp": torch.zeros((), dtype=torch.float64, device=device),
            **_patch_inputs(patches),
        }
        names: dict[bool, list[str]] = {}

        def network_step(frozen: bool):
            def step(inp: dict[str, Tensor]) -> Tensor:
                bi = inp["bi"]
                xs, xt = pool[bi], tgt[inp["ti"]]
                ns = None if pool_normals is None else pool_normals[bi]
                cage_src, cage_dst = net(enc_src, enc_tgt)
                if frozen and phi_pool is not None:
                    phi = phi_pool[bi]
                else:
                    phi, _ = mean_value_coordinates(xs, cage_src, faces)
                terms = _loss_terms(
                    cfg, xs, xt, phi, cage_src, cage_dst, faces, frozen, inp["ramp"], ns, _step_patches(inp)
                )
                names[frozen] = list(terms)
                values = torch.stack([v.to(torch.float64) for v in terms.values()])
                total = values.sum()
                total.backward()
                if cfg.grad_clip_value is not None:
                    torch.nn.utils.clip_grad_value_(net.parameters(), cfg.grad_clip_value)
                optim.step()
                return torch.cat([values, total[None]]).detach()

            return step

        def zero_grad() -> None:
            optim.zero_grad(set_to_none=True)

        stages: list[Stepper] = []  # every stage's stepper, for the report
        steppers = {
            frozen: Stepper(network_step(frozen), inputs, zero_grad, use_graph, "network")
            for frozen in (True, False)
        }
        with progress_bar(progress) as bar, L.sync_free_3x3(use_graph):
            task = bar.add_task("cage", total=cfg.num_steps + max(0, cfg.refine_steps), terms="")
            log = LossLog(history, bar, task)
            for step in range(cfg.num_steps):
                adapt(device, step)
                frac = step / max(1, cfg.num_steps)
                decay = _lr_decay(cfg, frac)
                frozen = step < warmup_steps
                for g, lr0 in zip(optim.param_groups, base_lrs, strict=True):
                    set_lr(g, lr0 * decay * (0.0 if frozen and g["name"] in ("source", "encoder") else 1.0))
                if step == warmup_steps and True in steppers:
                    steppers[True].release()  # frees the warm-up graph
                values = {
                    "bi": batches_s[step],
                    "ti": batches_t[step],
                    "ramp": frac,
                    **_patch_values(patches, step),
                }
                vals = steppers[frozen](values)
                log.add(names[frozen], vals)
            log.flush()
            for frozen, stepper in steppers.items():
                stepper.release()
                stages.append(stepper)
                for key, sec in stepper.seconds.items():
                    phases[f"{'warmup' if frozen else 'network'}.{key}"] = sec
            with torch.no_grad():
                cage_src, cage_dst = net(enc_src, enc_tgt)
                cage_src, cage_dst = cage_src.detach(), cage_dst.detach()
            t_network = time.perf_counter() - t1
            t_check = time.perf_counter()
            for _ in range(cfg.refine_subdivisions if cfg.refine_steps > 0 else 0):
                matrix, faces = subdivision(faces, cage_src.shape[0])
                matrix, faces = matrix.to(device), faces.to(device)
                cage_src, cage_dst = matrix @ cage_src, matrix @ cage_dst
            extra = None
            if check_points is not None:
                extra = (check_points.detach().to(device, torch.float64) - s_center) / s_scale
            check = _fold_check_set(cfg, pool, extra, cage_src, faces, seed)
            phases["fold_check"] = time.perf_counter() - t_check
            if cfg.refine_steps > 0:
                refine_log = LossLog(history, bar, task, extra={"stage": 2.0})
                cage_dst, refine_stepper = _refine_deformed_cage(
                    cfg,
                    pool,
                    pool_normals,
                    tgt,
                    cage_src,
                    cage_dst,
                    faces,
                    gen,
                    refine_log,
                    use_graph,
                    phases,
                    check,
                )
                stages += [refine_stepper] if refine_stepper is not None else []
                for key, sec in (refine_stepper.seconds if refine_stepper is not None else {}).items():
                    phases[f"refine.{key}"] = sec
            t_unfold = time.perf_counter()
            cage_dst, unfolded = unfold(check, cage_dst, cfg.min_det)
            phases["unfold"] = time.perf_counter() - t_unfold
        t_learn = time.perf_counter() - t1

        t2 = time.perf_counter()
        with torch.no_grad():
            ei = _subset(src.shape[0], cfg.eval_samples, gen, device)
            ej = _subset(tgt.shape[0], cfg.eval_samples, gen, device)
            phi_e, w_e = mean_value_coordinates_chunked(src[ei], cage_src, faces, chunk_elements=1 << 19)
            before = float(chamfer_distance(src[ei], tgt[ej]))
            after = float(chamfer_distance(phi_e @ cage_dst, tgt[ej]))
            outside = float((w_e <= 0).to(torch.float64).mean())
        t_eval = time.perf_counter() - t2

        dst_center, dst_scale = s_center, (t_scale if keep_target_scale else s_scale)
        world_src = Cage(cage_src * s_scale + s_center, faces)
        world_dst = Cage(cage_dst * dst_scale + dst_center, faces)
        cfg_dict = {**asdict(cfg), "seed": int(seed), "keep_target_scale": bool(keep_target_scale)}
        return LearnedCages(
            cage_src=world_src,
            cage_dst=world_dst,
            losses=history,
            chamfer_before=before,
            chamfer_after=after,
            timings={
                "setup": t_setup,
                "learn": t_learn,
                "eval": t_eval,
                "total": time.perf_counter() - t0,
                "refine": t_learn - t_network,
                "per_step": t_network / max(1, cfg.num_steps),
                **phases,
            },
            cuda_graph=any(st.replayed for st in stages) and not any(st.failed for st in stages),
            source_center=s_center,
            source_scale=s_scale,
            target_center=t_center,
            target_scale=t_scale,
            outside_fraction=outside if math.isfinite(outside) else 1.0,
            config=cfg_dict,
            fused_kernels=fused,
            unfold={**asdict(unfolded), "check_points": check.num},
        )


def _fold_check_set(
    cfg: CageLearnConfig, pool: Tensor, extra: Tensor | None, cage_src: Tensor, faces: Tensor, seed: int
) -> FoldCheck:
    """The fold-check points of the learned source cage (normalised frame): the source samples of
    the pool, ``cfg.fold_check_points`` random points inside C_s (a generator of their own, so the
    refinement's batches do not change) and the caller's ``extra`` points inside C_s."""
    gen = torch.Generator(device="cpu").manual_seed(seed + 7919)
    checks = [
        fold_check(pool, cage_src, faces),
        fold_check(box_points(cage_src, cfg.fold_check_points, gen), cage_src, faces, inside_only=True),
    ]
    if extra is not None and extra.shape[0]:
        checks.append(fold_check(extra.to(cage_src.device), cage_src, faces, inside_only=True))
    return merge_checks(checks)


def _use_fused_kernel(cfg: CageLearnConfig, device: torch.device) -> bool:
    """Whether cage learning runs the fused kernels (:func:`cagegs_ns.ops.native.fused_kernels`):
    on CUDA, unless ``cfg.fused_kernels`` is off or the kernels cannot be built (then PyTorch, with
    one warning that says why)."""
    if device.type != "cuda" or not cfg.fused_kernels:
        return False
    from cagegs_ns.ops import native

    return native.available(device)
