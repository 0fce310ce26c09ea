"""The REST API under ``/api/v1``, one router per resource: ``health`` (liveness, readiness, the 3D view's
address, the classes), ``maps`` (maps, occupancy grids, map_server import and export), ``landmarks`` (listing,
GeoJSON, operator corrections), ``query`` (plain-words questions), ``robots`` (robots and mapping sessions) and
``keys`` (API keys). ``app.main`` includes them; what they share is in ``app.api.deps`` and ``app.api.common``.
"""
