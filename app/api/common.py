"""What every route shares: the error shape, the request and response models, reading a request's key.

The dependencies a route declares (service, session, role) are in :mod:`app.api.deps`.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from engine.classes import CLASSES


def _utc(at: datetime) -> datetime:
    """Timestamps are UTC; SQLite hands them back without a zone, PostgreSQL and the process with one."""
    return at.replace(tzinfo=UTC) if at.tzinfo is None else at.astimezone(UTC)


UtcDatetime = Annotated[datetime, AfterValidator(_utc)]
"""A date-time always sent with its zone (``Z``), as the OpenAPI ``date-time`` format requires."""

_CLASS = "|".join(CLASSES)
CLASS_LIST_PATTERN = f"^({_CLASS})(,({_CLASS}))*$"
"""``?class=`` values: one class or several, comma-separated."""
STATE_PATTERN = "^(confirmed|retired|deleted|all)$"


class ApiError(Exception):
    """An error a person can act on: ``status`` 4xx, a machine-readable ``code`` and a message."""

    def __init__(self, status: int, code: str, message: str, detail: Any = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.detail = detail


class ErrorBody(BaseModel):
    code: str = Field(description="machine-readable, e.g. not_found, invalid_input, unauthorized")
    message: str = Field(description="what went wrong and what to do about it")
    detail: Any = None


class ErrorOut(BaseModel):
    error: ErrorBody


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    text = {
        400: "Bad input",
        401: "Missing or unknown API key",
        403: "The key's role does not allow this",
        404: "Not found",
        409: "Conflicts with the current state",
        413: "Upload too large",
        422: "Request failed validation",
        503: "Not ready",
    }
    return {s: {"model": ErrorOut, "description": text.get(s, "Error")} for s in (401, 403, 422, *statuses)}


# ------------------------------------------------------------------ models
class Footprint(BaseModel):
    cx: float = Field(description="centre x, metres, map frame")
    cy: float
    length: float = Field(description="long side, metres")
    width: float = Field(description="short side, metres")
    yaw: float = Field(description="direction of the long side, radians")


class MapCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error, not a no-op

    name: str = Field(min_length=1, max_length=120, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\- ]*$")
    description: str = ""


class MapOut(BaseModel):
    id: int
    name: str
    description: str
    frame_id: str
    resolution: float | None
    origin: list[float] = Field(description="[x, y, yaw] of the lower-left cell, map_server convention")
    width: int
    height: int
    has_grid: bool
    landmarks: int = Field(description="confirmed landmarks")
    created_at: UtcDatetime
    updated_at: UtcDatetime


class HistoryOut(BaseModel):
    id: int
    at: UtcDatetime
    stamp_ns: int
    kind: str
    actor: str
    session_id: int | None
    detail: dict[str, Any]


class LandmarkOut(BaseModel):
    id: int
    map_id: int
    engine_id: int
    class_name: str
    detected_class: str
    state: str
    verified: bool
    drawn: bool = Field(description="the box is the one an operator drew (added or reshaped), not fitted to points")
    footprint: Footprint
    z_min: float
    z_max: float
    height: float
    confidence: float
    mean_score: float
    n_observations: int
    n_missed: int
    first_seen_ns: int
    last_seen_ns: int
    notes: str
    session_id: int | None
    created_at: UtcDatetime
    updated_at: UtcDatetime


class LandmarkDetail(LandmarkOut):
    history: list[HistoryOut]


class EvidenceOut(BaseModel):
    """A camera crop of one of the landmark's best observations (best first)."""

    n: int = Field(description="the crop's id: its JPEG is at ``url``")
    stamp_ns: int = Field(description="the frame's stamp (ns)")
    robot_id: str = Field(description="the robot that took the frame")
    score: float = Field(description="the detection's score")
    weight: float = Field(description="the observation's quality weight, what ranks the crops")
    width: int
    height: int
    created_at: UtcDatetime
    url: str = Field(description="the JPEG (image/jpeg), with the same read access as the landmark")


class LandmarkPatch(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error, not a no-op

    class_name: str | None = Field(default=None, description="relabel: one of the known classes")
    verified: bool | None = Field(default=None, description="pin as verified (never retired automatically)")
    footprint: Footprint | None = Field(
        default=None, description="move or resize: the box's rectangle as drawn (it stands until redrawn)"
    )
    z_min: float | None = Field(default=None, ge=-5, le=10, description="with a new box: its bottom (default: kept)")
    z_max: float | None = Field(default=None, ge=-5, le=10, description="with a new box: its top (default: kept)")
    notes: str | None = Field(default=None, max_length=2000)
    note: str | None = Field(
        default=None, max_length=2000, description="why this correction is made (kept in the landmark's history)"
    )


class LandmarkCreate(BaseModel):
    """An object the detector missed, drawn by an operator: a verified landmark with this box."""

    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error, not a no-op

    class_name: str = Field(description="one of the known classes")
    footprint: Footprint = Field(description="the rectangle on the map (metres, radians, map frame)")
    z_min: float = Field(default=0.0, ge=-5, le=10, description="bottom of the box, metres above the floor")
    z_max: float = Field(ge=-5, le=10, description="top of the box, metres above the floor")
    notes: str | None = Field(default=None, max_length=2000)
    note: str | None = Field(default=None, max_length=2000, description="why (kept in the landmark's history)")


class MergeIn(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error, not a no-op

    other: int = Field(ge=1, le=2**63 - 1, description="id of the landmark to merge into this one (it leaves the map)")
    note: str | None = Field(default=None, max_length=2000, description="why (kept in the landmark's history)")


class EventOut(BaseModel):
    kind: str
    id: int | None
    engine_id: int
    map_id: int
    class_: str = Field(alias="class")
    state: str
    reason: str
    footprint: Footprint
    z_min: float
    z_max: float
    confidence: float


class LatencyOut(BaseModel):
    p50: float | None
    p95: float | None
    p99: float | None


class RobotOut(BaseModel):
    id: str
    name: str
    connected: bool
    last_seen_at: UtcDatetime | None
    map_id: int | None = None
    session_id: int | None = None
    queued: int | None = None
    frames_received: int = 0
    frames_processed: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    frames_duplicate: int = 0
    detections: int = 0
    observations: int = 0
    landmark_events: int = 0
    fps: float = 0.0
    latency_ms: LatencyOut | None = None
    stage_ms_p50: dict[str, float] = {}
    pose: list[float] | None = Field(default=None, description="[x, y, yaw] of the camera, map frame")
    last_frame_at: float | None = Field(
        default=None, description="when its last frame was mapped, seconds since the epoch (server clock)"
    )


class SessionOut(BaseModel):
    id: int
    robot_id: str
    map_id: int
    started_at: UtcDatetime
    ended_at: UtcDatetime | None
    last_seq: int
    frames_received: int
    frames_processed: int
    frames_dropped: int
    frames_rejected: int
    detections: int
    landmarks_created: int
    raw_detections_per_landmark: float | None = Field(
        description="detections / landmarks created (how much the registrar condenses the raw stream)"
    )


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a misspelt field is an error, not a no-op

    name: str = Field(min_length=1, max_length=100)
    role: str = Field(pattern="^(robot|operator|admin)$")
    robot_id: str | None = Field(default=None, min_length=1, max_length=64)
    map_id: int | None = Field(
        default=None, ge=1, le=2**31 - 1, description="limit the key to this map (a robot key needs one, or any_map)"
    )
    any_map: bool = Field(default=False, description="a robot key without map_id: may stream to every map")


class KeyOut(BaseModel):
    id: int
    name: str
    role: str
    robot_id: str | None
    map_id: int | None
    created_at: UtcDatetime
    revoked_at: UtcDatetime | None


class KeyCreated(KeyOut):
    key: str = Field(description="the key itself: shown this once, store it now")


class Health(BaseModel):
    status: str
    version: str
    uptime_s: float


class Ready(BaseModel):
    ready: bool
    database: str | None = Field(default=None, description="only for a caller with a key")
    schema_revision: str | None = Field(default=None, description="only for a caller with a key")
    detector: str | None = Field(default=None, description="only for a caller with a key")
    robots_connected: int | None = Field(default=None, description="only for a caller with a key")
    dev_mode: bool | None = Field(default=None, description="only for a caller with a key")


class ViewerOut(BaseModel):
    enabled: bool
    url: str | None
    port: int | None
    map_id: int | None = Field(default=None, description="the map the 3D view shows")
    landmark_id: int | None = Field(default=None, description="the landmark it highlights")


class ViewerFocusIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    map: Annotated[str, Field(min_length=1, max_length=200)] | Annotated[int, Field(ge=1, le=2**63 - 1)] = Field(
        description="the map to show: its id, or its name"
    )
    landmark_id: int | None = Field(
        default=None, ge=1, le=2**63 - 1, description="the landmark to highlight (one of the map's); null for none"
    )


# ------------------------------------------------------------------ request helpers
def api_key_of(headers: Any, query: Any) -> str | None:
    """The API key a request or websocket sends: ``Authorization: Bearer KEY``, ``X-API-Key`` or ``?api_key=``."""
    auth = headers.get("authorization")
    if auth and auth.lower().startswith("bearer "):
        return str(auth[7:].strip())
    key = headers.get("x-api-key") or query.get("api_key")
    return str(key) if key else None


def one_robot(robot_id: str | None, robot: str | None) -> str | None:
    """``robot_id`` (the name every answer uses), or its older spelling ``robot``; both must agree."""
    if robot_id is not None and robot is not None and robot_id != robot:
        raise ApiError(400, "invalid_input", f"robot_id {robot_id!r} and robot {robot!r} disagree; give robot_id only")
    return robot_id if robot_id is not None else robot
