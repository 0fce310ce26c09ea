"""Registration: the continuous-frame dynamic constraint that turns observations into landmarks."""

from engine.registration.config import DEFAULT_POLICIES, ClassPolicy, RegistrarConfig
from engine.registration.landmark import EventKind, Landmark, LandmarkEvent, LandmarkState
from engine.registration.registrar import Registrar, View

__all__ = [
    "DEFAULT_POLICIES",
    "ClassPolicy",
    "EventKind",
    "Landmark",
    "LandmarkEvent",
    "LandmarkState",
    "Registrar",
    "RegistrarConfig",
    "View",
]
