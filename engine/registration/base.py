"""What the registrar's parts share: its track lists and the look-ups over them.

:class:`~engine.registration.registrar.Registrar` is assembled from this base, :class:`Persistence` (state export
and restore, ``engine.registration.persistence``) and :class:`Corrections` (operator corrections,
``engine.registration.corrections``); the frame step lives in ``registrar.py``.
"""

from __future__ import annotations

from engine.errors import InputError
from engine.registration.config import RegistrarConfig
from engine.registration.landmark import Landmark, LandmarkState, Track


class TrackLists:
    """The registrar's tracks: live (tentative and confirmed), retired, deleted by an operator."""

    config: RegistrarConfig
    frame_index: int
    stats: dict[str, int]
    _tracks: list[Track]
    _retired: list[Track]
    _deleted: list[Track]
    _next_track_id: int
    _next_landmark_id: int

    def _snapshot(self, track: Track) -> Landmark:
        """The track as the map shows it (the registrar places doors at their doorways)."""
        raise NotImplementedError

    def _list_for(self, state: LandmarkState) -> list[Track]:
        if state is LandmarkState.RETIRED:
            return self._retired
        if state is LandmarkState.DELETED:
            return self._deleted
        return self._tracks

    def _find(self, landmark_id: int, *, deleted: bool = False) -> Track:
        pool = self._tracks + self._retired + (self._deleted if deleted else [])
        for t in pool:
            if t.landmark_id == landmark_id and t.state is not LandmarkState.TENTATIVE:
                return t
        raise InputError(f"landmark {landmark_id} is not on this map")
