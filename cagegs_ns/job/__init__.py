"""A deformation job: its input (:mod:`cagegs_ns.job.spec`), its stages (:mod:`cagegs_ns.job.stages`,
:mod:`~cagegs_ns.job.select_stage`, :mod:`~cagegs_ns.job.cage_stage`,
:mod:`~cagegs_ns.job.deform_stage`) with their typed results (:mod:`cagegs_ns.job.results`), and
:func:`run` (:mod:`cagegs_ns.job.run`), which runs them in order and writes the typed report
(:mod:`cagegs_ns.job.report`).

The names below are re-exported here: ``from cagegs_ns.job import Job, Source, Target, run``.
"""

from cagegs_ns.job.cage_stage import (
    FOLD_REPAIRS,
    INVERTED_FRACTION,
    fold_free,
    fold_hint,
    folded_gaussians,
    learn_cage,
    learn_cage_in_scene,
    manual_cage,
    repair_folds,
    silhouette_cage,
)
from cagegs_ns.job.deform_stage import deform, deform_in_scene, guard_result, report_files
from cagegs_ns.job.report import REPORT_SCHEMA, Report, jsonable
from cagegs_ns.job.results import (
    CageResult,
    DeformResult,
    Outcome,
    Plan,
    SelectionResult,
    SourceResult,
    TargetResult,
    WriteResult,
)
from cagegs_ns.job.run import run
from cagegs_ns.job.select_stage import (
    ALL_IN_BOX,
    find_source_object,
    select,
    select_object_in_scene,
    selected_objects,
    selection_figure,
)
from cagegs_ns.job.spec import Job, ManualCages, Output, Runtime, Selection, SelectionSpec, Source, Target
from cagegs_ns.job.stages import load_source, pick_device, plan, read_manual_cages, resolve_target, write

__all__ = [
    "ALL_IN_BOX",
    "FOLD_REPAIRS",
    "INVERTED_FRACTION",
    "REPORT_SCHEMA",
    "CageResult",
    "DeformResult",
    "Job",
    "ManualCages",
    "Outcome",
    "Output",
    "Plan",
    "Report",
    "Runtime",
    "Selection",
    "SelectionResult",
    "SelectionSpec",
    "Source",
    "SourceResult",
    "Target",
    "TargetResult",
    "WriteResult",
    "deform",
    "deform_in_scene",
    "find_source_object",
    "fold_free",
    "fold_hint",
    "folded_gaussians",
    "guard_result",
    "jsonable",
    "learn_cage",
    "learn_cage_in_scene",
    "load_source",
    "manual_cage",
    "pick_device",
    "plan",
    "read_manual_cages",
    "repair_folds",
    "report_files",
    "resolve_target",
    "run",
    "select",
    "select_object_in_scene",
    "selected_objects",
    "selection_figure",
    "silhouette_cage",
    "write",
]
