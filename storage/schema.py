"""The schemas of the store's own JSON files, written down once (docs/storage.md lists them).

* :class:`Manifest` — ``scenes/<scene>/<stage>/<key>/manifest.json``, one per artifact;
* :class:`RunDoc` — ``runs/<run_key>/run.json``, one per run;
* :class:`ReportManifest` — ``runs/<run_key>/report/manifest.json``.

Every reader validates what it reads against these models and every writer validates what it
writes, so a file that reaches a caller has these fields with these types. The models are strict
(no type coercion: ``"100"`` is not a size, ``true`` is not an integer); run.json, the report
manifest and a manifest's ``files`` entries allow no other fields, a manifest's top level does
(``ArtifactStore.save`` takes extra fields).
:func:`check` returns the problem as one line (``files.x.size: Input should be a valid integer``)
for the caller to prefix with the file's path.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from storage.keys import validate_file_name, validate_key, validate_scene_id, validate_stage

#: Bumped when the manifest's own schema changes.
MANIFEST_FORMAT = 1
MANIFEST = "manifest.json"
RUN_FIELDS = ("run_key", "created", "dataset", "profile", "config", "scenes", "report")
#: Fields a run.json may lack (written before they existed).
RUN_OPTIONAL_FIELDS = ("readings",)


def parse_timestamp(value: str) -> datetime:
    """An ISO-8601 time with a UTC offset (``2026-12-13T12:44:31.307+00:00``) as an aware datetime."""
    if not isinstance(value, str):
        raise TypeError(f"expected an ISO-8601 time string, got {type(value).__name__}")
    try:
        t = datetime.fromisoformat(value)
    except ValueError:
        raise ValueError(f"{value!r} is not an ISO-8601 time") from None
    if t.tzinfo is None:
        raise ValueError(f"{value!r} has no UTC offset")
    return t


def _timestamp(value: str) -> str:
    parse_timestamp(value)
    return value


def _payload_name(name: str) -> str:
    if validate_file_name(name) == MANIFEST:
        raise ValueError(f"payload file name {MANIFEST!r} is reserved")
    return name


def _relative_name(rel: str) -> str:
    for part in rel.split("/"):
        validate_file_name(part)
    return rel


StageName = Annotated[str, AfterValidator(validate_stage)]
SceneId = Annotated[str, AfterValidator(validate_scene_id)]
Key = Annotated[str, AfterValidator(validate_key)]
Timestamp = Annotated[str, AfterValidator(_timestamp)]
PayloadName = Annotated[str, AfterValidator(_payload_name)]
RelativeName = Annotated[str, AfterValidator(_relative_name)]


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")


class FileEntry(_Strict):
    """One payload file: its size in bytes and the sha256 of its bytes (64 lowercase hex)."""

    size: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class Inputs(BaseModel):
    """What an artifact was computed from; a stage may add facts (load: the dataset root and scene id)."""

    model_config = ConfigDict(strict=True, extra="allow")
    upstream: dict[StageName, Key] = Field(default_factory=dict)
    fingerprint: str | None = None  # the load stage's; later stages chain to it through upstream


class Manifest(_Strict):
    """An artifact's manifest.json. ``format``, ``stage``, ``scene``, ``key``, ``created`` and ``files``
    are written by :meth:`storage.ArtifactStore.save`; the optional fields are the stage's (tasks/common.py).
    Other fields a writer adds are kept unchecked (``save`` takes any extra JSON fields)."""

    model_config = ConfigDict(strict=True, extra="allow")

    format: Literal[MANIFEST_FORMAT]
    stage: StageName
    scene: SceneId
    key: Key
    created: Timestamp
    files: dict[PayloadName, FileEntry] = Field(min_length=1)
    stage_version: int | None = None
    inputs: Inputs | None = None
    config: dict[str, Any] | None = None
    code_version: dict[str, str] | None = None
    duration_s: float | None = Field(default=None, ge=0)
    summary: dict[str, Any] | None = None


class RunArtifact(_Strict):
    key: Key
    path: str


class RunScene(_Strict):
    status: Literal["completed", "failed"]
    error: str | None
    artifacts: dict[StageName, RunArtifact]

    @model_validator(mode="after")
    def _failed_has_error(self) -> RunScene:
        if self.status == "failed" and not self.error:
            raise ValueError("a failed scene needs its error text")
        return self


class RunReading(_Strict):
    """One alternative reading run beside the base (nvsgrasp.readings): its choices, the overrides that
    made it from the run's config, and its scenes' artifacts."""

    fc_mode: str
    widths: str
    real_source: str = "render"  # absent in run.json files written before detect.real_source existed
    overrides: dict[str, Any]
    scenes: dict[SceneId, RunScene]


class RunDoc(_Strict):
    """run.json: exactly these fields (``readings`` may be absent: runs before it existed have none)."""

    run_key: Key
    created: Timestamp
    dataset: str
    profile: str
    config: dict[str, Any]
    scenes: dict[SceneId, RunScene]
    readings: list[RunReading] = Field(default_factory=list)
    report: str | None


class SweepPoint(_Strict):
    """One grid point of a sweep: its M, N and strategy (``none`` for N = 0), the overrides that made its
    config from the sweep's, and its scenes' artifacts."""

    label: str
    num_real: int
    num_novel: int
    strategy: str
    overrides: dict[str, Any]
    scenes: dict[SceneId, RunScene]


class SweepDoc(_Strict):
    """sweep.json (storage.sweeps)."""

    sweep_key: Key
    created: Timestamp
    dataset: str
    profile: str
    config: dict[str, Any]
    grid: dict[str, list[Any]]
    camera_move_s: float
    branch: str
    plan: dict[str, dict[str, int]]
    points: list[SweepPoint]
    report: str | None


class ReportManifest(_Strict):
    """A run report's manifest.json, written after every report file; names are '/'-separated safe parts."""

    report_key: str | None
    files: dict[RelativeName, FileEntry]


def check(model: type[BaseModel], doc: Any) -> str | None:
    """None if ``doc`` validates against ``model``, else the first problem as one line."""
    if not isinstance(doc, Mapping):
        return f"expected a JSON object, got {type(doc).__name__}"
    if model is RunDoc and not set(RUN_FIELDS) <= set(doc) <= set(RUN_FIELDS + RUN_OPTIONAL_FIELDS):
        return (f"expected fields {sorted(RUN_FIELDS)} (and optionally {list(RUN_OPTIONAL_FIELDS)}), "
                f"got {sorted(map(str, doc))}")
    try:
        model.model_validate(doc)
    except ValidationError as exc:
        errors = exc.errors()
        first = errors[0]
        loc = ".".join(str(p) for p in first["loc"]) or "(document)"
        msg = first["msg"].removeprefix("Value error, ")
        more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
        return f"{loc}: {msg}{more}".replace("\n", " ")
    return None
