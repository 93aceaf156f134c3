"""Picking one object out of a scene: a box, the support under the object, and a scene-safe field.

A trained capture holds a room, a table, a garden; the user deforms one object in it. This package
decides which Gaussians move and how, on plain tensors (no nerfstudio), one module per step:

1. **The box** (:mod:`~cagegs_ns.select.boxes`). :class:`OrientedBox` is ``ns-export
   gaussian-splat``'s ``--obb-*`` box (the values of ``ns-viewer``'s crop controls), computed as
   nerfstudio does; :class:`AxisBox` is ``--crop-box``. Everything outside the box is left bitwise
   as it is. By default the box comes from :func:`cagegs_ns.select.objects.find_object`, which
   finds the object of a capture (:mod:`~cagegs_ns.select.objects`).
2. **The support** (:mod:`~cagegs_ns.select.support`). :func:`fit_support_plane` finds the plane
   the object stands on (floor, table top, mattress); Gaussians on or under it never move.
3. **The object** (:mod:`~cagegs_ns.select.selection`). :func:`select_object` splits the model into
   untouched, support and moving Gaussians; the cage is learned from the object's dense core, in
   the object's frame (:class:`ObjectFrame`: y along the support's normal).
4. **The base** (:mod:`~cagegs_ns.select.scene`). :func:`pin_base` translates the learned deformed
   cage along the support normal so that the deformed object's lowest point stays where the
   source's was.
5. **No seam** (:mod:`~cagegs_ns.select.fade`). :func:`scene_weights` fades the move to zero over a
   thin band above the support and inside each box face; :func:`blend_field` applies it with its
   exact Jacobian, and :func:`deform_scene` deforms the object's Gaussians with it.

The settings and their allowed values are in :mod:`~cagegs_ns.select.settings`.

Conventions: N Gaussians, P samples; all geometry in float64 except the box test, which follows
nerfstudio's arithmetic in the means' dtype.
"""

from cagegs_ns.select.boxes import (
    AxisBox,
    Box,
    OrientedBox,
    box_local,
    buffers_of,
    matrix_to_rpy,
    rpy_to_matrix,
)
from cagegs_ns.select.fade import blend_field, fade_widths, scene_weights
from cagegs_ns.select.scene import (
    BasePin,
    SceneDeformation,
    deform_scene,
    lowest_point_report,
    pin_base,
    place_cages,
    scatter_splats,
    seam_metric,
)
from cagegs_ns.select.selection import (
    SUPPORT_PASSES,
    SUPPORT_THICKER,
    ObjectFrame,
    Selection,
    object_frame,
    object_samples,
    select_object,
)
from cagegs_ns.select.settings import (
    UP_CHOICES,
    BaseMode,
    SelectionSettings,
    SelectMode,
    SourceFilter,
    SupportMode,
    SupportUp,
    check_choice,
    sample_filter,
)
from cagegs_ns.select.support import SupportPlane, fit_support_plane

__all__ = [
    "SUPPORT_PASSES",
    "SUPPORT_THICKER",
    "UP_CHOICES",
    "AxisBox",
    "BaseMode",
    "BasePin",
    "Box",
    "ObjectFrame",
    "OrientedBox",
    "SceneDeformation",
    "SelectMode",
    "Selection",
    "SelectionSettings",
    "SourceFilter",
    "SupportMode",
    "SupportPlane",
    "SupportUp",
    "blend_field",
    "box_local",
    "buffers_of",
    "check_choice",
    "deform_scene",
    "fade_widths",
    "fit_support_plane",
    "lowest_point_report",
    "matrix_to_rpy",
    "object_frame",
    "object_samples",
    "pin_base",
    "place_cages",
    "rpy_to_matrix",
    "sample_filter",
    "scatter_splats",
    "scene_weights",
    "seam_metric",
    "select_object",
]
