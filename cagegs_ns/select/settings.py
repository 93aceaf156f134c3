"""The selection's settings: their allowed values as ``Literal`` types, and one check for each.

Every choice of the selection (``--select``, ``--source-filter``, ``--support``, ``--support-up``,
``--base``) is a ``Literal`` type here; :func:`check_choice` reads the allowed values from that type,
so that a value outside it (``"Density"``, ``"ALL"``) is one :class:`CageGSError` naming the allowed
values instead of quietly behaving as another one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

from cagegs_ns.errors import CageGSError

SelectMode = Literal["auto", "all"]
"""Which Gaussians move: the object found in the scene (auto) or every one (all)."""
SourceFilter = Literal["auto", "none", "density"]
"""Whether scattered Gaussians shape the cage (see ``Selection.source_filter`` of the job)."""
SupportMode = Literal["auto", "none"]
"""Whether a support plane is looked for in the box."""
SupportUp = Literal["auto", "x", "y", "z", "-x", "-y", "-z"]
"""The box axis the support's normal follows."""
BaseMode = Literal["pin", "free"]
"""Whether the deformed object's base is kept on the support."""

UP_CHOICES: tuple[str, ...] = get_args(SupportUp)


def check_choice(value: Any, choices: Any, flag: str) -> None:
    """Raises unless ``value`` is one of the values of the ``Literal`` type ``choices``.

    Args:
        value: the setting's value.
        choices: a ``Literal[...]`` type (e.g. :data:`SourceFilter`).
        flag: the setting's command-line name, for the message (``--source-filter``).

    Raises:
        CageGSError: ``value`` is not one of them (the message names them all).
    """
    allowed = get_args(choices)
    if not (isinstance(value, str) and value in allowed):
        raise CageGSError(f"{flag} must be one of {', '.join(map(str, allowed))}, got {value!r}")


def sample_filter(source_filter: SourceFilter, in_scene: bool) -> Literal["none", "density"]:
    """What ``--source-filter`` does to the cage's samples.

    Args:
        source_filter: the setting.
        in_scene: the samples come from an object's box (an oriented box or the object found by
            default) rather than the whole model or a crop box.

    Returns:
        ``"density"`` (leave the scattered Gaussians out) or ``"none"`` (keep every sample); ``auto``
        is ``density`` in an object's box, ``none`` elsewhere.
    """
    check_choice(source_filter, SourceFilter, "--source-filter")
    if source_filter == "auto":
        return "density" if in_scene else "none"
    return source_filter


@dataclass
class SelectionSettings:
    """Which Gaussians of a scene are the object, and how the deformation meets the rest."""

    support: SupportMode = "auto"
    """auto: find the plane the object stands on in the box (floor, table, mattress) and keep it and
    everything under it in place; none: every Gaussian in the box belongs to the object."""
    support_up: SupportUp = "auto"
    """The box axis the support's normal follows (auto: the axis with the densest support layer)."""
    base: BaseMode = "pin"
    """pin: translate the deformed object along the support's normal so its lowest point stays on
    the support; free: leave the cage's placement as learned (the object's body may then rise or
    sink; the contact fade still holds its lowest layer at the support, --support none frees it)."""
    contact_band: float = 0.05
    """Height above the support layer, as a fraction of the object's height, over which the
    deformation fades in from zero (no seam where the object meets its support); 0: a hard edge."""
    face_band: float = 0.05
    """Depth inside each box face, as a fraction of the box's edge along that axis, over which the
    deformation fades out to zero (no seam at the box); 0: a hard edge."""
    plane_threshold: float = 0.015
    """RANSAC inlier distance of the support plane, as a fraction of the box's extent along its axis
    (2, 4 and 6 times it are tried in turn when no plane is found: a soft support is a thick layer)."""
    min_gaussians: int = 50
    """Fewest Gaussians of the object (in the box, above the support) to deform."""
    scattered_ratio: float = 6.0
    """The box is rejected as holding only scattered Gaussians when their k-NN spacing (among all of
    the model's Gaussians) is at least this many times the model's typical spacing."""
    cut_fraction: float = 0.02
    """Warn that the box cuts through the object when more than this fraction of the object's dense
    Gaussians lie within ``face_band`` of a side or top face."""
    max_fade_stretch: float = 3.0
    """The fade bands widen until no Gaussian in them is stretched more than this many times (the
    largest singular value of the faded map's Jacobian) beyond what the cage itself does."""

    def __post_init__(self) -> None:
        for name in ("contact_band", "face_band", "plane_threshold", "cut_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v < 0.5):
                raise CageGSError(f"selection {name.replace('_', '-')} must be in [0, 0.5), got {v}")
        if not (math.isfinite(self.max_fade_stretch) and self.max_fade_stretch > 1):
            raise CageGSError(f"selection max-fade-stretch must be > 1, got {self.max_fade_stretch}")
        if not (math.isfinite(self.scattered_ratio) and self.scattered_ratio > 1):
            raise CageGSError(f"selection scattered-ratio must be > 1, got {self.scattered_ratio}")
        if not (isinstance(self.min_gaussians, int) and self.min_gaussians >= 1):
            raise CageGSError(
                f"selection min-gaussians must be a whole number >= 1, got {self.min_gaussians}"
            )
        check_choice(self.support, SupportMode, "--support")
        check_choice(self.support_up, SupportUp, "--support-up")
        check_choice(self.base, BaseMode, "--base")
