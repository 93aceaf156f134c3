"""The cameras of image targets now live in :mod:`cagegs_ns.cameras` (a source run's cameras read
through nerfstudio: :func:`cagegs_ns.ns.cameras.cameras_from_run`); this module keeps the names
that were imported from here working."""

from cagegs_ns.cameras import PinholeCamera, camera_from_dict, load_camera_json, look_at_camera
from cagegs_ns.cameras import circle_cameras as orbit_cameras

__all__ = ["PinholeCamera", "camera_from_dict", "load_camera_json", "look_at_camera", "orbit_cameras"]
