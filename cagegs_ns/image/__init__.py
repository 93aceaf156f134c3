"""Image targets: cameras, silhouette masks, differentiable alpha rendering and the cage fit.

Importing this package imports neither nerfstudio nor gsplat nor matplotlib (each is imported
inside the function that needs it).
"""

from cagegs_ns.cameras import PinholeCamera, camera_from_dict, load_camera_json, look_at_camera
from cagegs_ns.cameras import circle_cameras as orbit_cameras
from cagegs_ns.image.fit import (
    SilhouetteFitConfig,
    SilhouetteFitReport,
    SilhouetteTarget,
    fit_cage_to_silhouettes,
    relative_cage_error,
    render_silhouettes,
)
from cagegs_ns.image.linear_deform import LinearCageDeformer, mvc_gradients
from cagegs_ns.image.mask import TargetMask, extract_mask, load_mask
from cagegs_ns.image.render import project_gaussians, render_alpha
from cagegs_ns.image.target import (
    ImageTargetSpec,
    SilhouetteFitResult,
    classify_target,
    resolve_image_or_text_target,
    run_silhouette_fit,
)

__all__ = [
    "ImageTargetSpec",
    "LinearCageDeformer",
    "PinholeCamera",
    "SilhouetteFitConfig",
    "SilhouetteFitReport",
    "SilhouetteFitResult",
    "SilhouetteTarget",
    "TargetMask",
    "camera_from_dict",
    "classify_target",
    "extract_mask",
    "fit_cage_to_silhouettes",
    "load_camera_json",
    "load_mask",
    "look_at_camera",
    "mvc_gradients",
    "orbit_cameras",
    "project_gaussians",
    "relative_cage_error",
    "render_alpha",
    "render_silhouettes",
    "resolve_image_or_text_target",
    "run_silhouette_fit",
]
