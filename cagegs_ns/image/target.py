"""Image and text targets for ``ns-cage-deform`` (the functions the job's stages call).

Three outcomes for the target options:

- ``"shape"``: a mesh / point cloud / 3DGS / config target: the normal path, nothing to do here.
- ``"proxy"``: ``--target-text PROMPT`` (generator ``--proxy-generator``, default shap-e) or one
  image ``--target`` without a camera (generator ``--image-proxy``, default
  :func:`cagegs_ns.proxy.default_image_proxy`): the generator writes a shape file, which then
  follows the normal path.
- ``"image"``: image ``--target`` file(s) with ``--target-camera N ...`` (cameras of the source
  run) or ``--target-camera-json cam.json ...``: the deformed cage is fitted to the silhouettes
  (:func:`run_silhouette_fit`); no cage network is learned.

Call order in the job's stages (all errors are :class:`cagegs_ns.errors.CageGSError`, one line):

1. ``plan``: ``kind = classify_target(...)`` (cheap checks only).
2. ``resolve_target``: ``resolved = resolve_image_or_text_target(...)``: a ``Path`` (proxy/shape:
   pass it to ``load_target`` as usual) or an :class:`ImageTargetSpec` (load masks and cameras).
3. For an :class:`ImageTargetSpec`, after loading the source: ``fit = run_silhouette_fit(splats,
   spec, ...)``; use ``fit.cage_src``, ``fit.cage_dst`` as the cage pair, put ``fit.report_json``
   into the report and ``fit.png`` into the run as ``deform_report.png``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from cagegs_ns.cameras import PinholeCamera, load_camera_json
from cagegs_ns.errors import CageGSError
from cagegs_ns.image.fit import (
    SilhouetteFitConfig,
    SilhouetteFitReport,
    SilhouetteTarget,
    fit_cage_to_silhouettes,
    object_mask_of,
)
from cagegs_ns.image.mask import IMAGE_SUFFIXES, load_mask
from cagegs_ns.proxy import ProxySettings
from cagegs_ns.types import Cage, Splats

TargetKind = Literal["shape", "image", "proxy"]

CPU_PAIR_LIMIT = 200_000_000
"""Largest number of Gaussian × pixel pairs per fit step accepted on the CPU (dense torch renderer)."""

PathLike = str | os.PathLike


def _as_list(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, (list, tuple)):
        return list(value)
    return [value]


def is_image_file(path: PathLike | None) -> bool:
    """True for a file name with an image suffix (see ``IMAGE_SUFFIXES``)."""
    return path is not None and Path(path).suffix.lower() in IMAGE_SUFFIXES


def classify_target(
    target: PathLike | Sequence[PathLike] | None,
    target_type: str = "auto",
    target_camera: int | Sequence[int] | None = None,
    target_camera_json: PathLike | Sequence[PathLike] | None = None,
    target_text: str | None = None,
    proxy_generator: str | None = None,
    source_config: PathLike | None = None,
    image_proxy: str | None = None,
) -> TargetKind:
    """Which target path the options select; cheap checks only (no nerfstudio, no rendering).

    Args:
        target: ``--target`` (one path, or several image paths).
        target_type: ``--target-type`` (``"image"`` forces image handling; ``"auto"`` detects
            images by suffix).
        target_camera: ``--target-camera`` index/indices into the source run's training cameras.
        target_camera_json: ``--target-camera-json`` file(s).
        target_text: ``--target-text``.
        proxy_generator: ``--proxy-generator`` (the generator of a text target; None: shap-e).
        source_config: the source run's config.yml (None for a ``--load-ply`` source).
        image_proxy: ``--image-proxy`` (the generator of an image target without a camera;
            None: :func:`cagegs_ns.proxy.default_image_proxy`).

    Returns:
        ``"shape"``, ``"proxy"`` or ``"image"``.

    Raises:
        CageGSError: inconsistent options, missing files, an unknown proxy generator, or camera
            and image counts that differ.
    """
    from cagegs_ns.proxy import TEXT_GENERATOR, default_image_proxy

    targets = [Path(t) for t in _as_list(target)]
    cams = [int(c) for c in _as_list(target_camera)]
    jsons = [Path(p) for p in _as_list(target_camera_json)]
    images = [t for t in targets if target_type == "image" or is_image_file(t)]
    if images and len(images) != len(targets):
        raise CageGSError("--target mixes images and shape files: give either image(s) or one shape")
    if len(targets) > 1 and not images:
        raise CageGSError(
            f"--target takes one shape file (several files are for image targets), got {len(targets)}"
        )
    for t in targets:
        if not t.exists():
            raise FileNotFoundError(f"--target not found: {t}")
    has_camera = bool(cams) or bool(jsons)

    if target_text is not None:
        if targets and not images:
            raise CageGSError("give either a shape --target or --target-text, not both")
        if len(images) > 1:
            raise CageGSError(f"a proxy generator takes one image, got {len(images)}")
        if has_camera:
            raise CageGSError(
                "--target-camera/--target-camera-json are for silhouette fitting of an image --target, "
                "not for --target-text"
            )
        if image_proxy is not None:
            raise CageGSError("--image-proxy is for an image --target; --proxy-generator chooses the text's")
        if not target_text.strip():
            raise CageGSError("--target-text is empty")
        return _ready("proxy", proxy_generator or TEXT_GENERATOR, target_text, images)
    if proxy_generator is not None:
        raise CageGSError(
            "--proxy-generator chooses the generator of --target-text; for an image --target without a "
            "camera use --image-proxy NAME"
        )

    if not images:
        if has_camera:
            raise CageGSError("--target-camera/--target-camera-json need an image --target (.png, .jpg, ...)")
        if image_proxy is not None:
            raise CageGSError("--image-proxy needs an image --target (.png, .jpg, ...)")
        return "shape"
    if not has_camera:
        if len(images) > 1:
            raise CageGSError(
                f"{len(images)} target images but no camera: several images are fitted as silhouettes "
                "(give --target-camera N per image); a proxy generator takes one image"
            )
        return _ready("proxy", image_proxy or default_image_proxy(), None, images)
    if image_proxy is not None:
        raise CageGSError(
            "give either --image-proxy (the image turned into a shape) or --target-camera/"
            "--target-camera-json (the image fitted as a silhouette), not both"
        )
    if cams and jsons:
        raise CageGSError("give either --target-camera or --target-camera-json, not both")
    if cams:
        if source_config is None:
            raise CageGSError(
                "--target-camera N needs a source run (--load-config); use --target-camera-json"
            )
        if len(cams) != len(images):
            raise CageGSError(f"{len(images)} target image(s) but {len(cams)} --target-camera index(es)")
        if any(c < 0 for c in cams):
            raise CageGSError(f"--target-camera indices must be >= 0, got {cams}")
    else:
        n_cams = sum(len(load_camera_json(p, _opt_path(source_config))) for p in jsons)
        if n_cams != len(images):
            raise CageGSError(f"{len(images)} target image(s) but {n_cams} camera(s) in --target-camera-json")
    return "image"


def _ready(kind: TargetKind, name: str, prompt: str | None, images: list[Path]) -> TargetKind:
    """Fails now, with the how-to, when no generator ``name`` is installed (whether it can run
    here is :func:`cagegs_ns.proxy.check_proxy_ready`'s question)."""
    from cagegs_ns.proxy import check_proxy_generator

    check_proxy_generator(name)
    return kind


def proxy_generator_name(
    target_text: str | None, proxy_generator: str | None, image_proxy: str | None
) -> str:
    """The generator a ``"proxy"`` target runs: ``--proxy-generator`` (default shap-e) for text,
    ``--image-proxy`` (default :func:`cagegs_ns.proxy.default_image_proxy`) for an image."""
    from cagegs_ns.proxy import TEXT_GENERATOR, default_image_proxy

    if target_text is not None:
        return proxy_generator or TEXT_GENERATOR
    return image_proxy or default_image_proxy()


def _opt_path(p: PathLike | None) -> Path | None:
    return Path(p) if p is not None else None


@dataclass
class ImageTargetSpec:
    """Image targets, ready to fit.

    Attributes:
        images: the image files.
        targets: one :class:`SilhouetteTarget` per image (mask at the image's resolution, camera
            resized to it).
        mask_methods: per image ``"alpha"`` or ``"background"``.
        notes: warnings for the report (e.g. a camera resized to the image).
    """

    images: list[Path]
    targets: list[SilhouetteTarget]
    mask_methods: list[str]
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "images": [str(p) for p in self.images],
            "mask_methods": self.mask_methods,
            "cameras": [t.camera.to_json() for t in self.targets],
            "notes": self.notes,
        }


def _fit_camera_to_image(
    cam: PinholeCamera, height: int, width: int, image: Path, notes: list[str]
) -> PinholeCamera:
    if (cam.height, cam.width) == (height, width):
        return cam
    if abs(cam.width / cam.height - width / height) > 0.01 * (width / height):
        raise CageGSError(
            f"{image.name} is {width}x{height} but its camera ({cam.name}) is {cam.width}x{cam.height}: "
            "the aspect ratios differ"
        )
    notes.append(
        f"camera {cam.name} ({cam.width}x{cam.height}) rescaled to the image {image.name} ({width}x{height})"
    )
    return cam.resized(width, height)


def load_image_targets(
    images: Sequence[PathLike],
    cameras: Sequence[PinholeCamera],
    config: SilhouetteFitConfig | None = None,
) -> ImageTargetSpec:
    """Masks of target images paired with their cameras (cameras rescaled to the image sizes).

    Args:
        images: N image files.
        cameras: N cameras, in the same order.
        config: mask settings (background, tolerance, use_alpha).

    Raises:
        CageGSError: counts differ, an image has no usable silhouette, or an aspect ratio differs.
    """
    cfg = config or SilhouetteFitConfig()
    if len(images) != len(cameras):
        raise CageGSError(f"{len(images)} target image(s) but {len(cameras)} camera(s)")
    notes: list[str] = []
    targets, methods = [], []
    for img, cam in zip(images, cameras, strict=True):
        img = Path(img)
        try:
            tm = load_mask(img, cfg.background, cfg.background_tolerance, cfg.use_alpha)
        except ValueError as e:
            raise CageGSError(str(e)) from None
        h, w = tm.mask.shape
        cam = _fit_camera_to_image(cam, h, w, img, notes)
        targets.append(SilhouetteTarget(tm.mask, cam, img.name))
        methods.append(tm.method)
    return ImageTargetSpec([Path(p) for p in images], targets, methods, notes)


def resolve_image_or_text_target(
    target: PathLike | Sequence[PathLike] | None,
    target_type: str = "auto",
    target_camera: int | Sequence[int] | None = None,
    target_camera_json: PathLike | Sequence[PathLike] | None = None,
    target_text: str | None = None,
    proxy_generator: str | None = None,
    source_config: PathLike | None = None,
    work_dir: PathLike | None = None,
    config: SilhouetteFitConfig | None = None,
    image_proxy: str | None = None,
    proxy_settings: ProxySettings | None = None,
    device: str = "cpu",
    proxy_report: dict[str, Any] | None = None,
    run_cameras: Callable[[PathLike, list[int]], list[PinholeCamera]] | None = None,
) -> Path | ImageTargetSpec:
    """Turn the target options into a shape file or image targets (the expensive part).

    Args:
        target, target_type, target_camera, target_camera_json, target_text, proxy_generator,
            source_config: as for :func:`classify_target`.
        work_dir: folder for a proxy generator's output (must exist for the whole job; e.g. a
            ``tempfile.TemporaryDirectory``); required for ``"proxy"``.
        config: mask settings for image targets.
        image_proxy: as for :func:`classify_target`.
        proxy_settings: the proxy generator's settings (seed, steps, ...).
        device: where a proxy generator runs.
        proxy_report: when given, filled with what the proxy generator reports.
        run_cameras: ``(source_config, indices) -> cameras``: the run's training cameras of those
            indices (its dataparser's split), for ``target_camera``; the job passes
            :func:`cagegs_ns.ns.cameras.cameras_from_run`'s, read by nerfstudio.

    Returns:
        A ``Path`` for shape and proxy targets (give it to ``load_target``; ``target_type`` of a
        proxy file is ``"auto"``), or an :class:`ImageTargetSpec` for image targets.
    """
    kind = classify_target(
        target,
        target_type,
        target_camera,
        target_camera_json,
        target_text,
        proxy_generator,
        source_config,
        image_proxy=image_proxy,
    )
    targets = [Path(t) for t in _as_list(target)]
    if kind == "shape":
        return targets[0]
    if kind == "proxy":
        from cagegs_ns.proxy import make_proxy_target

        if work_dir is None:
            raise CageGSError("internal: a proxy target needs a work_dir for the generator's output")
        name = proxy_generator_name(target_text, proxy_generator, image_proxy)
        return make_proxy_target(
            name,
            target_text,
            targets[0] if targets else None,
            work_dir,
            settings=proxy_settings,
            device=device,
            report=proxy_report,
        )
    jsons = _as_list(target_camera_json)
    if jsons:
        cams = [c for p in jsons for c in load_camera_json(p, _opt_path(source_config))]
    else:
        assert source_config is not None
        if run_cameras is None:
            raise CageGSError("internal: --target-camera needs the run's cameras (run_cameras)")
        cams = run_cameras(source_config, [int(i) for i in _as_list(target_camera)])
    return load_image_targets(targets, cams, config)


def source_cage_points(splats: Splats, min_opacity: float = 0.05, trim_quantile: float = 0.995) -> Tensor:
    """[P, 3] float64 points the source cage must enclose: opaque centres without far floaters.

    Args:
        splats: the source Gaussians.
        min_opacity: centres of Gaussians less opaque than this are ignored.
        trim_quantile: centres farther from the median centre than this quantile of the distances
            are ignored (floaters).
    """
    keep = torch.sigmoid(splats.opacities[:, 0].double()) >= min_opacity
    keep &= torch.isfinite(splats.means).all(1)
    pts = splats.means[keep].detach().double()
    if pts.shape[0] < 4:
        pts = splats.means[torch.isfinite(splats.means).all(1)].detach().double()
    if pts.shape[0] < 4:
        raise CageGSError(f"the source has {pts.shape[0]} usable Gaussian centres; cannot fit a cage")
    if trim_quantile < 1.0 and pts.shape[0] > 100:
        r = (pts - pts.median(0).values).norm(dim=1)
        sample = r if r.numel() <= 1_000_000 else r[torch.randperm(r.numel())[:1_000_000]]
        pts = pts[r <= torch.quantile(sample, trim_quantile)]
    return pts


@dataclass
class SilhouetteFitResult:
    """The outcome of :func:`run_silhouette_fit`.

    Attributes:
        cage_src: the source cage C (the template fitted around the source).
        cage_dst: the fitted deformed cage C'.
        report: the fit's report (with images).
        report_json: JSON-ready report (fit + targets), for ``deform_report.json``.
        png: the report PNG's bytes (for ``deform_report.png``), or None when not requested.
    """

    cage_src: Cage
    cage_dst: Cage
    report: SilhouetteFitReport
    report_json: dict[str, Any]
    png: bytes | None


def run_silhouette_fit(
    splats: Splats,
    spec: ImageTargetSpec,
    config: SilhouetteFitConfig | None = None,
    device: torch.device | str = "cpu",
    template: str | Cage = "icosphere42",
    margin: float = 0.1,
    anisotropic_template: bool = False,
    source_points: Tensor | None = None,
    progress: bool = True,
    report_png: bool = True,
    title: str = "silhouette fit",
    seed: int = 0,
    objects: Tensor | None = None,
) -> SilhouetteFitResult:
    """Fit the source cage around the source and the deformed cage to the image targets.

    Args:
        splats: the N source Gaussians (any device; moved to ``device``).
        spec: from :func:`resolve_image_or_text_target`.
        config: fit settings.
        device: where to fit (CUDA: gsplat renders; CPU: the torch renderer, small images only).
        template: cage template (``CageLearnConfig.template``).
        margin: template margin (``CageLearnConfig.margin``).
        anisotropic_template: ``CageLearnConfig.anisotropic_template``.
        source_points: [P, 3] points the source cage must enclose (e.g. the object's samples);
            default :func:`source_cage_points` of the object's Gaussians.
        progress: show a progress bar.
        report_png: also draw the report PNG.
        title: PNG title.
        seed: seed of the fit's per-step subsets.
        objects: the object's Gaussians ([N] bool mask or index set over ``splats``): only they
            are rendered and shape the cages; None: every Gaussian.
    """
    from cagegs_ns.cage.template import fit_template, resolve_template

    cfg = config or SilhouetteFitConfig()
    dev = torch.device(device)
    obj = object_mask_of(objects, splats.num)
    if obj is not None and not bool(obj.any()):
        raise CageGSError("the object selection holds no Gaussian: nothing to fit to the silhouette")
    num_rendered = splats.num if obj is None else int(obj.sum())
    if dev.type != "cuda":
        views = [t.downscaled(cfg.max_resolution) for t in spec.targets]
        pairs = num_rendered * sum(v.camera.width * v.camera.height for v in views)
        if pairs > CPU_PAIR_LIMIT:
            raise CageGSError(
                f"silhouette fitting of {num_rendered:,} Gaussians at {views[0].camera.width}x{views[0].camera.height} "
                f"on the CPU is too slow ({pairs:.1e} Gaussian-pixel pairs per step): use a CUDA device "
                "(gsplat) or a lower --silhouette.max-resolution"
            )
        spec.notes.append(
            "silhouette fit ran on the CPU with the pure-torch renderer (a CUDA device is much faster)"
        )
    if source_points is not None:
        pts = source_points
    else:
        pts = source_cage_points(splats if obj is None else splats.index(torch.nonzero(obj).squeeze(1)))
    try:
        template_cage = resolve_template(template)
        cage_src = fit_template(
            template_cage, pts.detach().double().cpu(), margin, anisotropic=anisotropic_template
        )
    except ValueError as e:
        raise CageGSError(f"could not fit the cage template around the source: {e}") from None
    cage_dst, report = fit_cage_to_silhouettes(
        splats.to(dev), cage_src, spec.targets, cfg, dev, progress, seed=seed, objects=obj
    )
    report_json = {"kind": "image", "targets": spec.to_json(), "fit": report.to_json()}
    png = None
    if report_png:
        from cagegs_ns.image.report import silhouette_report_png

        png = silhouette_report_png(report, title=title)
    return SilhouetteFitResult(cage_src, cage_dst, report, report_json, png)
