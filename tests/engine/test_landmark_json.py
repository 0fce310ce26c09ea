"""The one landmark JSON every place builds on, and the class palettes."""

from __future__ import annotations

import json
from dataclasses import dataclass

from engine import Registrar
from engine.classes import CLASS_COLORS, CLASSES, RVIZ_CLASS_COLORS, class_color_hex
from engine.footprint import Footprint
from engine.registration.serialize import landmark_core
from tests.engine.scene import WALL, arc, bin_at, drive

CORE = {"id", "class_name", "class", "state", "footprint", "z_min", "z_max", "confidence"}


def test_a_registered_landmark_becomes_plain_json_with_both_class_spellings() -> None:
    reg = Registrar()
    drive(reg, [WALL, bin_at(3.0, 0.0, 1)], arc(8))
    (lm,) = reg.landmarks()
    out = landmark_core(lm)
    assert set(out) == CORE
    assert out["class_name"] == out["class"] == "rubbish_bin" and out["state"] == "confirmed"
    assert out["footprint"] == {"cx": lm.footprint.cx, "cy": lm.footprint.cy, "length": lm.footprint.length,
                                "width": lm.footprint.width, "yaw": lm.footprint.yaw}  # fmt: skip
    assert (out["z_min"], out["z_max"], out["confidence"]) == (lm.z_min, lm.z_max, lm.confidence)
    assert json.loads(json.dumps(out)) == out  # only JSON types


def test_a_landmark_like_object_gets_null_for_what_it_lacks() -> None:
    @dataclass
    class GroundTruth:
        id: int
        class_name: str
        footprint: Footprint

    out = landmark_core(GroundTruth(7, "door", Footprint(1.0, 2.0, 0.9, 0.1, 0.0)))
    assert set(out) == CORE and out["id"] == 7 and out["class"] == "door"
    assert out["state"] is None and out["z_min"] is None and out["z_max"] is None and out["confidence"] is None


def test_every_class_has_a_colour_in_both_palettes() -> None:
    assert set(CLASS_COLORS) == set(RVIZ_CLASS_COLORS) == set(CLASSES)
    assert all(0 <= v <= 255 for rgb in CLASS_COLORS.values() for v in rgb)
    assert all(0.0 <= v <= 1.0 for rgb in RVIZ_CLASS_COLORS.values() for v in rgb)
    assert class_color_hex("door") == "#4285f4"
