"""Service settings: environment variables with the ``SEMMAP_`` prefix (or a ``.env`` file)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from engine.registration.config import WEAK_CONF, parse_confirm_rule


def default_database_url() -> str:
    """A SQLite file in the per-user data directory, so every command finds the same database from any folder."""
    import platformdirs

    return f"sqlite:///{platformdirs.user_data_path('semmap') / 'semmap.db'}"


def default_record_dir() -> Path:
    import platformdirs

    return Path(platformdirs.user_data_path("semmap")) / "recordings"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SEMMAP_", env_file=".env", extra="ignore")

    database_url: str = Field(
        default_factory=lambda: default_database_url(),
        description="SQLAlchemy URL; sqlite:///PATH (WAL mode) or postgresql+psycopg://USER@HOST/DB (default: "
        "semmap.db in the user's data directory, e.g. ~/.local/share/semmap/, whatever the working directory)",
    )
    host: str = "127.0.0.1"
    port: int = 8000
    detector: str = Field(
        default="edge",
        description="'edge': robots send their own detections (the simulator's oracle does); 'model': the shipped "
        "MS-YOLO INT8 (models/weights/); or the path "
        "of an MS-YOLO ONNX model run by the server",
    )
    detector_threads: int = Field(default=1, ge=1, le=64, description="onnxruntime threads of the server's detector")
    detect_workers: int = Field(
        default=2,
        ge=1,
        le=16,
        description="frames of one robot decoded and detected at once (each on its own thread, with detector_threads "
        "onnxruntime threads); registration takes them in order. 2 uses both cores of a 2-core machine",
    )
    detector_spin: bool = Field(
        default=False,
        description="let the detector's onnxruntime threads busy-wait while a frame is detected (they stop when it "
        "is done; with detector_threads 2: MS-YOLO INT8 about 1.4x faster per frame, but during detection the "
        "spinning thread holds the core that mapping would use)",
    )
    detector_slices: str = Field(
        default="off",
        description="'off', or GRIDxTILE such as '2x0.6': the server's detector also runs on GRIDxGRID overlapping "
        "tiles of TILE of the frame's side, for small and distant objects (engine.detect.slicing; 1 + GRID^2 "
        "passes per frame: measured about 5x the detection time at 2x0.6, see the model card)",
    )
    detector_conf: float | None = Field(
        default=None,
        ge=0,
        le=1,
        description="score threshold of the server's detector (default: the model's tuned semmap_conf, else 0.25)",
    )
    detector_weak_conf: float = Field(
        default=WEAK_CONF,
        gt=0,
        le=1,
        description="the server's detector also reports detections from this score up to their class's threshold "
        "as weak evidence: a confirmed landmark of their class within its gate is not counted as missed then (a "
        "detector's score falls as a robot comes close or sees an object at an angle; 1: none; chosen with `semmap "
        "eval --sweep-weak-conf`, engine.registration.config.WEAK_CONF). Detections sent by the robot (edge) are "
        "used as they come",
    )
    registrar_confirm: str | None = Field(
        default=None,
        pattern=r"^\d+/\d+$",
        description="N/M: a landmark is confirmed once matched in N of the last M frames, every class (default: "
        "the server detector's tuned semmap_confirm rules, else the per-class defaults, 3/5); tune it for a "
        "detector with `semmap eval --sweep-confirm`",
    )
    registrar_gate_m: float | None = Field(
        default=None, gt=0, description="association gate in metres, every class (default: 0.30)"
    )
    registrar_doorways: bool = Field(
        default=True,
        description="place door landmarks at the doorway the map's occupancy grid shows (the gap in the wall "
        "their points touch); a door seen only by one jamb or its swung leaf is otherwise half a doorway off",
    )
    queue_frames: int = Field(default=8, ge=1, le=1024, description="unprocessed frames kept per robot")
    max_message_mb: float = Field(default=32.0, gt=0, description="websocket messages larger than this are refused")
    max_detections: int = Field(
        default=256, ge=1, description="edge detections per frame; a frame with more is refused (an error reply)"
    )
    max_mask_megapixels: float = Field(
        default=100.0,
        gt=0,
        description="edge-detection masks one frame may decode to, in millions of pixels (detections x width x "
        "height: 100 is 325 masks at 640x480, 24 at 2048x2048); a frame with more is refused",
    )
    max_camera_width: int = Field(default=4096, ge=1, description="widest camera image a robot's hello may declare")
    max_camera_height: int = Field(default=4096, ge=1, description="tallest camera image a robot's hello may declare")
    landmark_flush_s: float = Field(default=2.0, ge=0, description="how often a landmark's fused points are saved")
    viewer: bool = Field(default=True, description="start the viser 3D view (its own port, see viewer_port)")
    viewer_port: int = 8081
    viewer_host: str | None = Field(
        default=None,
        description="where viser's own port listens (default 127.0.0.1: viser has no authentication, and the "
        "dashboard reaches it through the service under /viewer/, behind the keys); another address exposes it "
        "without authentication",
    )
    allow_dev_mode: bool = Field(
        default=False,
        description="on loopback, fall back to local development mode (every request admin) when no API key is "
        "active although keys existed (all revoked); without it such a service refuses every request until "
        "`semmap keys create` makes a key. A database that never held a key runs in development mode on loopback "
        "either way",
    )
    advertise_url: str | None = Field(
        default=None,
        description="where robots and other replicas reach this server (http(s)://HOST:PORT): a replica that "
        "does not own a map sends robots there, and forwards operator corrections there (default: "
        "http://HOST:PORT from host and port, with this machine's name for 0.0.0.0)",
    )
    lease_s: float = Field(
        default=10.0,
        gt=0.5,
        le=600,
        description="PostgreSQL with several replicas: how long a map's lease outlives its owner's last "
        "heartbeat (renewed every third of it); after a replica dies, another takes its maps over this long "
        "after its last renewal at most",
    )
    record: str = Field(
        default="off",
        description="keep the frames robots map as ROS 2 bags (MCAP), for `semmap model autolabel` and `semmap "
        "replay`: 'off', 'all', or map names and robot ids, comma-separated (app/recorder.py)",
    )
    record_dir: str | None = Field(
        default=None,
        description="where recordings go: RECORD_DIR/<map>/<robot>-session<id>/chunk-NNNNN/ (default: recordings/ "
        "in the user's data directory, beside the default database)",
    )
    record_max_mb: float = Field(
        default=20000.0,
        gt=0,
        description="the most the recordings may take on disk, MB; past it the oldest closed chunks are deleted "
        "first (measured 173 kB a frame at 320x240; 640x480 at 10 Hz is about 25 GB an hour)",
    )
    record_chunk_frames: int = Field(
        default=300,
        ge=1,
        description="frames per recorded bag: a chunk is complete once closed, so a crash loses at most this many",
    )
    log_level: str = "info"

    @field_validator("registrar_confirm")
    @classmethod
    def _confirm_n_of_m(cls, v: str | None) -> str | None:
        if v is not None:
            parse_confirm_rule(v)  # ValueError: pydantic reports it against the field
        return v

    @field_validator("advertise_url")
    @classmethod
    def _advertise(cls, v: str | None) -> str | None:
        if v is not None:
            scheme, sep, rest = v.partition("://")
            if scheme not in ("http", "https") or not sep or not rest.strip("/"):
                raise ValueError(f"{v!r}: give http://HOST:PORT or https://HOST:PORT")
            if len(v.encode()) > 120:  # it travels as a websocket close reason (at most 123 bytes)
                raise ValueError("at most 120 bytes")
        return v

    @field_validator("detector_slices")
    @classmethod
    def _slices(cls, v: str) -> str:
        from engine.detect.slicing import Slicing

        Slicing.parse(v)  # InputError is a ValueError: pydantic reports it against the field
        return v

    def viewer_bind_host(self) -> str:
        """Where viser's own port listens: ``viewer_host``, else loopback (the app serves it under /viewer/)."""
        return self.viewer_host or "127.0.0.1"

    def public_url(self) -> str:
        """``advertise_url``, else http://HOST:PORT (this machine's name for a wildcard host)."""
        if self.advertise_url:
            return self.advertise_url.rstrip("/")
        import socket

        host = socket.gethostname() if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}"

    def sqlite_path(self) -> Path | None:
        prefix = "sqlite:///"
        if self.database_url.startswith(prefix) and self.database_url != "sqlite:///:memory:":
            return Path(self.database_url[len(prefix) :])
        return None
