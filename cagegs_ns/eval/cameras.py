"""The package's cameras now live in :mod:`cagegs_ns.cameras`; this module keeps the names that
were imported from here working."""

from cagegs_ns.cameras import (
    DATAPARSER_TRANSFORMS,
    GL_TO_CV,
    GOLDEN_ANGLE,
    CameraSet,
    PinholeCamera,
    focal_from_fov,
    framing_distance,
    gl_projection,
    look_at,
    orbit_cameras,
    orbit_directions,
    project_points,
    read_dataparser_transform,
    read_transforms,
    write_transforms,
)

__all__ = [
    "DATAPARSER_TRANSFORMS",
    "GL_TO_CV",
    "GOLDEN_ANGLE",
    "CameraSet",
    "PinholeCamera",
    "focal_from_fov",
    "framing_distance",
    "gl_projection",
    "look_at",
    "orbit_cameras",
    "orbit_directions",
    "project_points",
    "read_dataparser_transform",
    "read_transforms",
    "write_transforms",
]
