"""The engine's error hierarchy: every input problem surfaces as one of these.

Messages say what was expected and what came, so a person can act on them. Input checks never
use ``assert``; lower-level exceptions (numpy, OpenCV, YAML) are translated at the boundary.
"""

from __future__ import annotations

import enum


class SemmapError(Exception):
    """Base class of every error the engine raises on purpose."""


class InputError(SemmapError, ValueError):
    """An argument has the wrong shape, dtype or value."""


class CalibrationError(InputError):
    """Camera intrinsics are missing, uncalibrated or inconsistent."""


class DepthError(InputError):
    """A depth image has an unsupported encoding, shape or dtype."""


class TransformError(InputError):
    """A pose or transform is not a finite rigid transform."""


class TransformLookupError(SemmapError, LookupError):
    """Base of the transform-buffer lookup failures."""


class FramesNotConnectedError(TransformLookupError):
    """No chain of transforms connects the two frames."""


class ExtrapolationError(TransformLookupError):
    """The requested stamp lies outside the buffered window of an edge."""


class RejectReason(enum.StrEnum):
    """Why an instance did not become an observation (counted by the service)."""

    EMPTY_MASK = "empty_mask"
    NO_VALID_DEPTH = "no_valid_depth"
    TOO_FEW_POINTS = "too_few_points"
    DEGENERATE_EXTENT = "degenerate_extent"


class ObservationRejected(SemmapError):
    """An instance was rejected while building an observation; ``reason`` says why."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


class MapFormatError(InputError):
    """A map_server YAML/image pair or a landmark file cannot be read."""


class ModelError(SemmapError):
    """A detector model file is missing, corrupt, or not the kind of model expected."""


__all__ = [
    "CalibrationError",
    "DepthError",
    "ExtrapolationError",
    "FramesNotConnectedError",
    "InputError",
    "MapFormatError",
    "ModelError",
    "ObservationRejected",
    "RejectReason",
    "SemmapError",
    "TransformError",
    "TransformLookupError",
]
