"""A landmark as JSON: the fields every landmark object on the wire shares, in one place.

The REST API, the events websocket, query answers, the offline replay's ``landmarks.json`` and the
command line's results all start from :func:`landmark_core` and add what their context needs (database
ids, history, counters). The class is sent under both names: ``class_name`` (the REST API's and the
database's) and ``class`` (the events' and query answers' older spelling).
"""

from __future__ import annotations

from typing import Any, Protocol

from engine.footprint import Footprint


class LandmarkLike(Protocol):
    """What :func:`landmark_core` reads: an :class:`engine.registration.Landmark` has it all; a
    ground-truth object or a stored row may lack ``state``, ``z_min``/``z_max`` or ``confidence``."""

    @property
    def id(self) -> int: ...

    @property
    def class_name(self) -> str: ...

    @property
    def footprint(self) -> Footprint: ...


def footprint_json(fp: Footprint) -> dict[str, float]:
    """``{cx, cy, length, width, yaw}``: metres and radians, map frame (as :class:`Footprint`)."""
    return {
        "cx": float(fp.cx),
        "cy": float(fp.cy),
        "length": float(fp.length),
        "width": float(fp.width),
        "yaw": float(fp.yaw),
    }


def _float_or_none(v: Any) -> float | None:
    return None if v is None else float(v)


def landmark_core(lm: LandmarkLike) -> dict[str, Any]:
    """``id``, ``class_name`` and ``class`` (the same value), ``state`` (``confirmed``, ``retired``,
    ``deleted``, ``tentative``), ``footprint`` (:func:`footprint_json`), ``z_min``/``z_max`` (metres, map
    frame) and ``confidence`` (0-1). A field the object does not have is ``None``, never left out.

    ``id`` is the object's own id: the registrar's for an engine landmark, the database's for a stored one.
    """
    state = getattr(lm, "state", None)
    return {
        "id": int(lm.id),
        "class_name": lm.class_name,
        "class": lm.class_name,
        "state": getattr(state, "value", state),
        "footprint": footprint_json(lm.footprint),
        "z_min": _float_or_none(getattr(lm, "z_min", None)),
        "z_max": _float_or_none(getattr(lm, "z_max", None)),
        "confidence": _float_or_none(getattr(lm, "confidence", None)),
    }
