"""semmap's mapping engine: RGB-D frames and poses in, unique semantic landmarks out.

A pure library -- no web, database or viewer imports (a test enforces it). Data flow, one module
per stage::

    depth.decode_depth ─┐
    camera.CameraIntrinsics ─┼─▶ observation.extract_observations ─▶ registration.Registrar ─▶ Landmark events
    tf.TransformBuffer ─┘        (Detections ─▶ Observation)            (tracks ─▶ landmarks)
    occupancy.LogOddsGrid ◀── depth + pose;  occupancy.OccupancyMap ◀─▶ map_server YAML + PGM

``engine.sim`` (simulated buildings, robot, sensors; needs ``embreex``) and ``engine.eval`` (scoring
against its ground truth) sit beside the pipeline: they use it, it never imports them.

Conventions (every geometry module follows them):

- Frames follow REP-103/REP-105: ``map`` (z up) → ``odom`` → ``base_link`` (x forward, y left,
  z up) → camera optical frame (x right, y down, z forward, as OpenCV). Right-handed; SI units:
  metres, radians; stamps are integer nanoseconds inside, ``{sec, nanosec}`` or float s at edges.
- A transform is a 4x4 float64 matrix named ``T_<target>_<source>``: ``p_map = T_map_camera @
  p_camera`` and ``T_map_camera = T_map_base @ T_base_camera``. Transforms are active.
- Quaternions are ``(x, y, z, w)`` (ROS field order) wherever they cross an edge; poses at the
  edge use ROS field names (``position {x,y,z}``, ``orientation {x,y,z,w}``).
- Points are ``(N, 3)`` arrays named by frame (``points_map``); pixels are ``(u, v)`` = (column, row).
- Depth is planar (z along the optical axis), float32 metres once decoded, 0 = no reading.
- Footprints are rotated rectangles in map x-y, ``length >= width``, ``yaw`` of the long side.
"""

from engine.camera import CameraIntrinsics
from engine.classes import CLASSES, canonical_class
from engine.depth import DepthEncoding, DepthRange, decode_depth, encode_depth
from engine.detections import Detections
from engine.errors import (
    CalibrationError,
    DepthError,
    ExtrapolationError,
    FramesNotConnectedError,
    InputError,
    MapFormatError,
    ObservationRejected,
    RejectReason,
    SemmapError,
    TransformError,
    TransformLookupError,
)
from engine.footprint import Footprint
from engine.observation import (
    Observation,
    ObservationConfig,
    Rejection,
    extract_observations,
    observation_from_points,
    observe_instance,
)
from engine.occupancy import GridConfig, LogOddsGrid, MapMode, OccupancyMap
from engine.registration import (
    ClassPolicy,
    EventKind,
    Landmark,
    LandmarkEvent,
    LandmarkState,
    Registrar,
    RegistrarConfig,
    View,
)
from engine.stamps import to_ns, to_ros_time, to_seconds
from engine.tf import TransformBuffer

__all__ = [
    "CLASSES",
    "CalibrationError",
    "CameraIntrinsics",
    "ClassPolicy",
    "DepthEncoding",
    "DepthError",
    "DepthRange",
    "Detections",
    "EventKind",
    "ExtrapolationError",
    "Footprint",
    "FramesNotConnectedError",
    "GridConfig",
    "InputError",
    "Landmark",
    "LandmarkEvent",
    "LandmarkState",
    "LogOddsGrid",
    "MapFormatError",
    "MapMode",
    "Observation",
    "ObservationConfig",
    "ObservationRejected",
    "OccupancyMap",
    "Registrar",
    "RegistrarConfig",
    "RejectReason",
    "Rejection",
    "SemmapError",
    "TransformBuffer",
    "TransformError",
    "TransformLookupError",
    "View",
    "canonical_class",
    "decode_depth",
    "encode_depth",
    "extract_observations",
    "observation_from_points",
    "observe_instance",
    "to_ns",
    "to_ros_time",
    "to_seconds",
]
