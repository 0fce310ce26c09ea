"""Door landmarks placed at the doorway the occupancy map shows (engine.registration.doorways)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from engine import InputError, Registrar, RegistrarConfig, observation_from_points
from engine.footprint import Footprint
from engine.registration.doorways import DoorwayConfig, Doorways
from tests.engine.helpers import door_jamb, doorway_map


@pytest.fixture(scope="module")
def doorways() -> Doorways:
    return Doorways(doorway_map())


def _near(fp: Footprint | None, x: float, y: float, tol: float = 0.08) -> bool:
    return fp is not None and math.hypot(fp.cx - x, fp.cy - y) <= tol


def test_a_jamb_a_swung_leaf_and_a_frame_with_wall_all_go_to_the_doorway(doorways: Doorways) -> None:
    west_jamb = Footprint(2.95, 0.0, 0.19, 0.1, math.pi / 2)
    east_jamb = Footprint(4.05, 0.0, 0.19, 0.1, math.pi / 2)
    leaf = Footprint(3.03, 0.55, 0.9, 0.05, math.pi / 2)  # hinged at the west jamb, swung into y > 0
    jamb_and_wall = Footprint(4.4, 0.0, 0.9, 0.19, 0.0)  # east jamb and 0.8 m of the wall beside it
    for fp in (west_jamb, east_jamb, leaf, jamb_and_wall):
        place = doorways.doorway(fp)
        assert _near(place, 3.5, 0.0), (fp, place)
        assert place is not None and abs(place.length - 1.0) <= 0.1 and abs(math.sin(place.yaw)) < 0.1


def test_no_doorway_at_a_closed_door_a_plain_wall_or_a_gap_between_bins(doorways: Doorways) -> None:
    assert doorways.doorway(Footprint(6.5, 0.0, 1.0, 0.1, 0.0)) is None  # the closed door itself
    assert doorway_map().data[38:42, 130].tolist() == [0, 100, 100, 0]  # (its leaf is thinner than the wall)
    # with lines along the wall's faces allowed, its recess would pass for a doorway
    faces = Doorways(doorway_map(), DoorwayConfig(wall_fraction=0.5))
    assert _near(faces.doorway(Footprint(6.5, 0.0, 1.0, 0.1, 0.0)), 6.5, 0)
    assert doorways.doorway(Footprint(5.0, 0.0, 0.3, 0.15, 0.0)) is None  # wall, the doorways > 0.9 m away
    # 0.5 m in front of the wall, between two bins 1 m apart: the wall line is the more occupied one
    assert doorways.doorway(Footprint(1.5, 0.65, 0.3, 0.2, 0.0)) is None
    # far from any wall: nothing to snap to
    assert doorways.doorway(Footprint(3.5, 1.8, 0.5, 0.2, 0.0)) is None


def test_a_doorway_further_than_the_limit_is_another_door(doorways: Doorways) -> None:
    fp = Footprint(2.3, 0.0, 0.2, 0.15, 0.0)  # wall, 1.2 m from the doorway's centre
    assert doorways.doorway(fp) is None
    assert _near(Doorways(doorway_map(), DoorwayConfig(max_shift_m=1.3, touch_m=0.8)).doorway(fp), 3.5, 0.0)


def test_bad_config_is_refused() -> None:
    with pytest.raises(InputError, match="min_width_m"):
        DoorwayConfig(min_width_m=2.5, max_width_m=2.0)
    with pytest.raises(InputError):
        DoorwayConfig(flank_fraction=0.0)


def test_the_registrar_places_doors_at_the_doorway_and_joins_its_two_jambs(doorways: Doorways) -> None:
    # A door gate too small to join the jambs: without the map and with no minimum length each becomes a landmark
    # half a doorway off; with the default minimum (0.7 m) neither is confirmed; at the doorway both are one door.
    cfg = RegistrarConfig().with_policy("door", gate_m=0.3)
    plain, waiting = Registrar(cfg.with_policy("door", min_length_m=0.0)), Registrar(cfg)
    placed = Registrar(cfg, doorways)
    created = []
    for k in range(6):
        plain.step(k, [door_jamb(2.95, k)])
        waiting.step(k, [door_jamb(2.95, k)])
        created += [e for e in placed.step(k, [door_jamb(2.95, k)]) if e.kind.value == "created"]
    for k in range(6, 12):
        plain.step(k, [door_jamb(4.05, k)])
        waiting.step(k, [door_jamb(4.05, k)])
        placed.step(k, [door_jamb(4.05, k)])
    assert np.allclose(sorted(lm.footprint.cx for lm in plain.landmarks()), [2.95, 4.05], atol=0.03)
    assert waiting.landmarks() == []
    (door,) = placed.landmarks()
    assert _near(door.footprint, 3.5, 0.0) and door.centroid[:2] == (door.footprint.cx, door.footprint.cy)
    assert len(created) == 1 and _near(created[0].landmark.footprint, 3.5, 0.0)  # the event carries it too
    assert placed.stats["merged"] == 1
    # the stored points stay where they were seen; a restored registrar places the door again
    assert not np.any(np.abs(placed.landmark_points(door.id)[:, 0] - 3.5) < 0.4)
    again = Registrar.from_state(placed.export_state(), cfg, doorways)
    assert _near(again.landmarks()[0].footprint, 3.5, 0.0)


def test_other_classes_are_never_moved(doorways: Doorways) -> None:
    rng = np.random.default_rng(0)
    reg = Registrar(None, doorways)
    for k in range(5):  # a bin standing in the doorway's jamb corner
        pts = np.column_stack([rng.uniform(4.1, 4.4, 200), rng.uniform(0.1, 0.4, 200), rng.uniform(0, 0.6, 200)])
        reg.step(k, [observation_from_points("rubbish_bin", pts, k)])
    (lm,) = reg.landmarks()
    assert abs(lm.footprint.cx - 4.25) < 0.05 and abs(lm.footprint.cy - 0.25) < 0.05


def test_a_deleted_false_door_does_not_suppress_the_real_one_at_its_doorway(doorways: Doorways) -> None:
    cfg = RegistrarConfig().with_policy("door", gate_m=0.3)
    reg = Registrar(cfg, doorways)
    for k in range(6):
        reg.step(k, [door_jamb(2.95, k)])
    (first,) = reg.landmarks()
    reg.delete(first.id)  # the operator calls it a false door
    for k in range(6, 12):  # the east jamb, 1.1 m away: placed at the same doorway, but another track's points
        reg.step(k, [door_jamb(4.05, k)])
    (door,) = reg.landmarks()
    assert door.id != first.id and _near(door.footprint, 3.5, 0.0)


def test_placement_follows_the_operators_label(doorways: Doorways) -> None:
    reg = Registrar(RegistrarConfig().with_policy("door", gate_m=0.3), doorways)
    for k in range(6):
        jamb = door_jamb(2.95, k)
        reg.step(k, [observation_from_points("fire_hydrant", jamb.points_map, k)])
    assert not _near(reg.landmarks()[0].footprint, 3.5, 0.0)
    reg.relabel(1, "door")
    assert _near(reg.landmarks()[0].footprint, 3.5, 0.0)


def _panel(x0: float, x1: float, stamp: int):  # type: ignore[no-untyped-def]
    """Something door-like on the wall y = 0 from x0 to x1, 2 m high (an open door's leaf beside its doorway)."""
    rng = np.random.default_rng(100 + stamp)
    pts = np.column_stack([rng.uniform(x0, x1, 400), rng.uniform(-0.09, 0.09, 400), rng.uniform(0, 2, 400)])
    return observation_from_points("door", pts, stamp)


def test_a_door_at_no_doorway_beside_a_placed_door_is_its_leaf(doorways: Doorways) -> None:
    """A panel on the wall 0.4 m short of the doorway (beyond the door's 0.3 m gate from the jamb), whose centre lies
    too far from it to be placed there: with door_leaf_gap_m 0.5 it is taken for the leaf of the door at that
    doorway, whichever was confirmed first; without the rule it stays. A panel 1.5 m from the doorway is another
    door either way."""
    assert doorways.doorway(_panel(1.7, 2.6, 0).footprint) is None
    assert RegistrarConfig().door_leaf_gap_m == 0.3  # on by default
    cfg = replace(RegistrarConfig().with_policy("door", gate_m=0.3), door_leaf_gap_m=0.0)
    rule = replace(cfg, door_leaf_gap_m=0.5)
    off, leaf_last, leaf_first, far = (Registrar(c, doorways) for c in (cfg, rule, rule, rule))
    retired: dict[int, list] = {id(r): [] for r in (off, leaf_last, leaf_first, far)}

    created: dict[int, list] = {id(r): [] for r in (off, leaf_last, leaf_first, far)}

    def feed(reg: Registrar, k: int, obs: list) -> None:  # type: ignore[type-arg]
        events = reg.step(k, obs)
        retired[id(reg)] += [e for e in events if e.kind.value == "retired"]
        created[id(reg)] += [e for e in events if e.kind.value == "created"]

    for k in range(6):  # the door: its west jamb, placed at the doorway
        for reg in (off, leaf_last, far):
            feed(reg, k, [door_jamb(2.95, k)])
        feed(leaf_first, k, [_panel(1.7, 2.6, k)])
    for k in range(6, 12):
        for reg in (off, leaf_last):
            feed(reg, k, [door_jamb(2.95, k), _panel(1.7, 2.6, k)])
        feed(far, k, [door_jamb(2.95, k), _panel(0.6, 1.5, k)])
        feed(leaf_first, k, [door_jamb(2.95, k)])
    assert len(off.landmarks()) == 2 and retired[id(off)] == []
    for reg in (leaf_last, leaf_first):
        (door,) = reg.landmarks()
        assert _near(door.footprint, 3.5, 0.0)
        assert reg.stats["door_leaves"] >= 1
    # seen after its door: never mapped, no event at all
    assert retired[id(leaf_last)] == [] and len(created[id(leaf_last)]) == 1
    # mapped before its door: retired once, when the door is
    (gone,) = retired[id(leaf_first)]
    assert gone.reason == "door_leaf" and abs(gone.landmark.footprint.cx - 2.15) < 0.05
    assert len(far.landmarks()) == 2 and far.stats["door_leaves"] == 0
    with pytest.raises(InputError, match="door_leaf_gap_m"):
        replace(cfg, door_leaf_gap_m=-1.0)
