"""The landmark classes semmap maps, in the detector's output order."""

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
