"""The default object finder, now :mod:`cagegs_ns.select.objects`; its names stay importable here."""

from cagegs_ns.select.objects import (
    DENSE_SHARE,
    MIN_CORE,
    OPAQUE,
    PAD,
    SCATTERED,
    SEEN_BY,
    FoundObject,
    dense_clusters,
    find_object,
    knn_spacing,
    look_at_point,
    run_cameras,
    seen_fraction,
    selection_png,
)

__all__ = [
    "DENSE_SHARE",
    "MIN_CORE",
    "OPAQUE",
    "PAD",
    "SCATTERED",
    "SEEN_BY",
    "FoundObject",
    "dense_clusters",
    "find_object",
    "knn_spacing",
    "look_at_point",
    "run_cameras",
    "seen_fraction",
    "selection_png",
]
