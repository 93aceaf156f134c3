"""The job's report (``deform_report.json``) as typed dataclasses, assembled by :func:`cagegs_ns.job.run`
from the stage results.

:meth:`Report.to_json` gives the JSON-ready dict that is written (sections that do not apply, such as
``learning`` for a manual cage, are left out); :meth:`Report.from_json` reads one back, keeping the
entries it does not own (the run writer's ``N``, ``versions``, ..., a batch's ``batch``) in
:attr:`Report.extra`. ``schema`` is the version of this layout.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Dict, List, Optional, Union

import torch

REPORT_SCHEMA = 1
"""Version of the report's layout, written as its ``schema`` entry."""

JsonValue = Union[None, bool, int, float, str, List["JsonValue"], Dict[str, "JsonValue"]]
JsonDict = Dict[str, JsonValue]


def jsonable(obj: object) -> JsonValue:
    """A JSON-ready copy of nested dataclasses, dicts, tensors and paths (non-finite floats as text)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


@dataclass
class TargetFrame:
    """How the target was turned into the source's frame (``target.frame``)."""

    up: Optional[str]
    """The target's up axis (None: as read)."""
    source_up: str
    """The source's up axis the target was turned onto."""
    yaw_deg: Union[float, str]
    """Turn about the up axis in degrees (the yaw search's choice with ``--target-yaw auto``)."""
    transform: Optional[List[float]]
    """The row-major 4x4 matrix applied after up and yaw."""


@dataclass
class YawSearch:
    """What ``--target-yaw auto`` tried (``target.yaw_search``)."""

    chosen_deg: float
    """The yaw kept."""
    chamfer_by_yaw_deg: Dict[str, float]
    """Chamfer distance of source and turned target per yaw tried (degrees as text)."""


@dataclass
class TargetReport:
    """The target shape the cage was learned against (``target``)."""

    path: str
    """The shape file read (a proxy generator's output for text targets)."""
    kind: str
    """What it was read as (mesh, points, gaussians)."""
    points: int
    """Target samples drawn."""
    frame: TargetFrame
    """How it was turned into the source's frame."""
    yaw_search: Optional[YawSearch] = None
    """With ``--target-yaw auto``: the search's scores."""


@dataclass
class LearningReport:
    """How the cage was learned (``learning``)."""

    chamfer_before: float
    """Chamfer distance of source and target samples before learning (normalised frame)."""
    chamfer_after: float
    """The same after learning."""
    losses: List[Dict[str, float]]
    """Per step, the weighted loss terms and their sum."""
    outside_fraction_of_samples: float
    """Share of the source samples outside the source cage."""
    unfold: JsonDict
    """What the final fold projection did."""
    timings: Dict[str, float]
    """Seconds per learning stage."""
    cuda_graph: bool
    """Whether the training steps were replayed from CUDA graphs."""


@dataclass
class Report:
    """``deform_report.json`` of a job, in the order its entries are written.

    Entries that are None are not written (they do not apply to the job)."""

    cagegs_ns_version: str
    """The cagegs_ns version that ran the job."""
    device: str
    """Where the maths ran."""
    threads: int
    """CPU threads PyTorch used."""
    preset: str
    """The preset the job started from."""
    proxy_target: Optional[JsonDict] = None
    """A text or image target's proxy: generator, prompt, the file written."""
    target: Optional[TargetReport] = None
    """A shape target (also a proxy's): file, samples, frame."""
    num_gaussians: int = 0
    """Gaussians of the source."""
    sh_degree: int = 0
    """SH degree of the source."""
    source: str = ""
    """The checkpoint or .ply read."""
    step: int = 0
    """The source checkpoint's step (0 for a .ply)."""
    source_density: Optional[JsonDict] = None
    """The density check of the cage's source samples."""
    selection: Optional[JsonDict] = None
    """With an object in its scene: the box's content, support, base and fades."""
    object: Optional[JsonDict] = None
    """The object the default selection found."""
    learning: Optional[LearningReport] = None
    """A learned cage: Chamfer before and after, losses."""
    image_target: Optional[JsonDict] = None
    """Image targets: the silhouette fit."""
    fold_repairs: Optional[List[JsonDict]] = None
    """The repairs of a made cage that folded some Gaussians."""
    deformation: JsonDict = field(default_factory=dict)
    """Counts and timings of the deformation."""
    outside_source_cage: int = 0
    """Gaussians outside the source cage."""
    guard: JsonDict = field(default_factory=dict)
    """The result guard's numbers and findings."""
    warnings: List[str] = field(default_factory=list)
    """Warnings shown to the user."""
    settings: JsonDict = field(default_factory=dict)
    """The whole job, as run."""
    timings: Dict[str, float] = field(default_factory=dict)
    """Seconds per stage."""
    peak_gpu_memory_bytes: Optional[int] = None
    """On a GPU: the peak memory the job allocated (not in the written file, which precedes it)."""
    extra: JsonDict = field(default_factory=dict)
    """Entries the job does not own: the caller's (a batch's ``batch``), and in a read report the run
    writer's (``N``, ``versions``, ...)."""
    schema: int = REPORT_SCHEMA
    """Version of this layout."""

    def to_json(self) -> JsonDict:
        """The JSON-ready dict that ``deform_report.json`` holds: ``schema`` first, then the header,
        the caller's entries and the stages' sections in order; None entries left out."""
        out: JsonDict = {"schema": self.schema}
        names = [f.name for f in fields(self) if f.name not in ("schema", "extra")]
        head = names.index("proxy_target")
        for name in names[:head]:
            out[name] = jsonable(getattr(self, name))
        out.update({k: jsonable(v) for k, v in self.extra.items()})
        for name in names[head:]:
            value = getattr(self, name)
            if value is not None:
                out[name] = _json_section(value)
        return out

    @classmethod
    def from_json(cls, data: JsonDict) -> Report:
        """The report of a ``deform_report.json`` (as loaded); ``to_json()`` gives ``data`` back.

        Raises:
            ValueError: written by a newer layout (a ``schema`` above :data:`REPORT_SCHEMA`).
        """
        schema = int(data.get("schema", REPORT_SCHEMA))  # a report from before the schema entry
        if schema > REPORT_SCHEMA:
            raise ValueError(f"report schema {schema} is newer than this cagegs_ns reads ({REPORT_SCHEMA})")
        own = {f.name for f in fields(cls)} - {"extra", "schema"}
        kwargs: dict[str, object] = {k: v for k, v in data.items() if k in own}
        if isinstance(kwargs.get("target"), dict):
            t = dict(kwargs["target"])
            t["frame"] = TargetFrame(**t["frame"])
            if t.get("yaw_search") is not None:
                t["yaw_search"] = YawSearch(**t["yaw_search"])
            kwargs["target"] = TargetReport(**t)
        if isinstance(kwargs.get("learning"), dict):
            kwargs["learning"] = LearningReport(**kwargs["learning"])
        extra = {k: v for k, v in data.items() if k not in own and k != "schema"}
        return cls(**kwargs, extra=extra, schema=schema)


def _json_section(value: object) -> JsonValue:
    """A section as JSON: a dataclass without its optional fields that are None (those whose default
    is None), anything else by :func:`jsonable`."""
    if is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _json_section(getattr(value, f.name))
            for f in fields(value)
            if getattr(value, f.name) is not None or f.default is not None
        }
    return jsonable(value)


def sections(**entries: object) -> JsonDict:
    """The report entries of a stage result that are not None, as JSON."""
    return {k: _json_section(v) for k, v in entries.items() if v is not None}
