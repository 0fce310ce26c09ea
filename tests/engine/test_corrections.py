"""Operator corrections in the registrar: relabel, verify, delete, merge, split, and that they hold."""

from __future__ import annotations

import pytest

from engine import Registrar
from engine.errors import InputError
from engine.synthetic import Box
from tests.engine.scene import WALL, arc, bin_at, drive


def _two_bins() -> tuple[Registrar, list[Box]]:
    world = [WALL, bin_at(3.0, -0.6, 1), bin_at(3.0, 0.6, 2)]
    reg = Registrar()
    drive(reg, world, arc(8))
    assert len(reg.landmarks()) == 2
    return reg, world


def test_deleted_landmark_is_not_registered_again() -> None:
    reg, world = _two_bins()
    lid = reg.landmarks()[0].id
    event = reg.delete(lid)
    assert event.reason == "deleted" and event.landmark.state.value == "deleted"
    drive(reg, world, arc(12), start_ns=10**9)
    assert [lm.id for lm in reg.landmarks()] == [2]
    assert reg.stats["suppressed"] >= 1
    # ... and that holds across a restart.
    again = Registrar.from_state(reg.export_state())
    drive(again, world, arc(12), start_ns=3 * 10**9)
    assert [lm.id for lm in again.landmarks()] == [2]


def test_relabel_keeps_association_on_the_detected_class() -> None:
    reg, world = _two_bins()
    reg.relabel(1, "fire_hydrant")
    drive(reg, world, arc(12), start_ns=10**9)
    lms = {lm.id: lm for lm in reg.landmarks()}
    assert set(lms) == {1, 2}, "the relabelled object was registered a second time"
    assert lms[1].class_name == "fire_hydrant" and lms[1].detected_class == "rubbish_bin"
    assert Registrar.from_state(reg.export_state()).landmarks()[0].class_name == "fire_hydrant"
    with pytest.raises(InputError, match="unknown class 'sofa'"):
        reg.relabel(1, "sofa")


def test_verified_landmark_is_never_retired() -> None:
    reg, _world = _two_bins()
    reg.verify(1)
    drive(reg, [WALL], arc(25), start_ns=10**9)  # both bins gone
    assert [lm.id for lm in reg.landmarks()] == [1]
    assert reg.landmarks()[0].verified


def test_merge_and_split() -> None:
    reg, _ = _two_bins()
    n1, n2 = (lm.n_observations for lm in reg.landmarks())
    events = reg.merge(1, 2)
    assert [e.reason for e in events] == ["merged:2", "merged_into:1"]
    (one,) = reg.landmarks()
    assert one.id == 1 and one.n_observations == n1 + n2 and one.footprint.length > 1.0
    events = reg.split(1)
    created = [e.landmark for e in events if e.kind.value == "created"]
    assert len(created) == 2 and reg.landmarks() == sorted(created, key=lambda lm: lm.id)
    ys = sorted(lm.footprint.cy for lm in created)
    assert ys[0] == pytest.approx(-0.6, abs=0.15) and ys[1] == pytest.approx(0.6, abs=0.15)
    with pytest.raises(InputError, match="not on this map"):
        reg.merge(1, 99)
