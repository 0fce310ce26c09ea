"""The landmark classes semmap maps, in the detector's output order, and their colours."""

from __future__ import annotations

from engine.errors import InputError

CLASSES: tuple[str, ...] = (
    "door",
    "rubbish_bin",
    "bench",
    "fire_extinguisher",
    "fire_hydrant",
    "evacuation_box",
)

# Names other systems use for the same classes (the source paper numbers its second door "door_1").
_ALIASES = {"door_1": "door", "trash_can": "rubbish_bin", "bin": "rubbish_bin", "hydrant": "fire_hydrant"}


def canonical_class(name: str) -> str:
    """The semmap class name for ``name`` (case-insensitive; known aliases mapped)."""
    key = name.strip().lower().replace(" ", "_").replace("-", "_")
    key = _ALIASES.get(key, key)
    if key not in CLASSES:
        raise InputError(f"unknown class {name!r}; known classes: {', '.join(CLASSES)}")
    return key


# Two palettes, on purpose: the dashboard and the 3D view share one (CLASS_COLORS), and RViz markers keep
# the source paper's (RVIZ_CLASS_COLORS), so exported markers look like the paper's figures.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "door": (66, 133, 244),
    "rubbish_bin": (120, 144, 156),
    "bench": (141, 110, 99),
    "fire_extinguisher": (229, 57, 53),
    "fire_hydrant": (255, 112, 67),
    "evacuation_box": (67, 160, 71),
}
"""The display palette: the dashboard, the 3D view and ``GET /api/v1/classes``."""

RVIZ_CLASS_COLORS: dict[str, tuple[float, float, float]] = {
    "door": (1.0, 0.0, 1.0),
    "rubbish_bin": (1.0, 1.0, 0.0),
    "bench": (0.6, 0.4, 0.2),
    "fire_extinguisher": (0.0, 1.0, 0.0),
    "fire_hydrant": (0.0, 0.0, 1.0),
    "evacuation_box": (1.0, 0.0, 0.0),
}
"""RViz marker colours, 0-1 RGB: the source paper's palette, so exported markers look like its figures."""


def class_color_hex(name: str) -> str:
    """``#rrggbb`` of a class's display colour (``CLASS_COLORS``)."""
    return "#{:02x}{:02x}{:02x}".format(*CLASS_COLORS[name])
