"""cagegs_ns: cage-based deformation of trained splatfacto (3DGS) models.

The library entry point is a job description and :func:`run`::

    from cagegs_ns import Job, Source, Target, run

    job = Job.from_preset("default", source=Source(config="outputs/chair/splatfacto/2024-01-01_000000/config.yml"),
                          target=Target(path="chair.obj"))
    outcome = run(job)          # outcome.config_path, outcome.report, outcome.splats, outcome.timings

A job is a tree of small dataclasses (:class:`Source`, :class:`Target` or :class:`ManualCages`,
:class:`SelectionSpec`, :class:`CageLearnConfig`, :class:`DeformSettings`, :class:`ProxySettings`,
:class:`Output`, :class:`Runtime`); :func:`run` calls the stages of :mod:`cagegs_ns.job` in order, each of which can
also be called alone. ``ns-cage-deform`` builds the same job from its flags.

Importing this package never imports nerfstudio; only :mod:`cagegs_ns.ns` (the nerfstudio glue)
and the command-line tools do.
"""

from cagegs_ns._version import __version__
from cagegs_ns.cage.learn import CageLearnConfig
from cagegs_ns.image.fit import SilhouetteFitConfig
from cagegs_ns.job import (
    Job,
    ManualCages,
    Outcome,
    Output,
    Report,
    Runtime,
    Selection,
    SelectionSpec,
    Source,
    Target,
    run,
)
from cagegs_ns.ops.deform import DeformSettings
from cagegs_ns.presets import preset_descriptions, preset_names
from cagegs_ns.proxy import ProxySettings
from cagegs_ns.types import Cage, Splats

__all__ = [
    "Cage",
    "CageLearnConfig",
    "DeformSettings",
    "Job",
    "ManualCages",
    "Outcome",
    "Output",
    "ProxySettings",
    "Report",
    "Runtime",
    "Selection",
    "SelectionSpec",
    "SilhouetteFitConfig",
    "Source",
    "Splats",
    "Target",
    "__version__",
    "preset_descriptions",
    "preset_names",
    "run",
]
