"""Operator corrections in the registrar: relabel, verify, delete, merge, split, and that they hold."""

from __future__ import annotations

import pytest

from engine import Registrar
from engine.errors import InputError
from engine.footprint import Footprint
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


def test_added_landmark_keeps_its_box_and_absorbs_sightings() -> None:
    """What the detector missed, drawn by the operator: sightings join it (no second landmark), its box stands,
    and both hold across a restart."""
    world = [WALL, bin_at(3.0, -0.6, 1)]
    reg = Registrar()
    drawn = Footprint(3.02, -0.58, 0.42, 0.41, 0.0)
    event = reg.add("rubbish_bin", drawn, 0.0, 0.72)
    assert event.reason == "added" and event.landmark.verified and event.landmark.drawn
    lid = event.landmark.id
    drive(reg, world, arc(12))
    (lm,) = reg.landmarks()
    assert lm.id == lid and lm.n_observations > 0, "the object was registered beside the operator's box"
    assert (lm.footprint.cx, lm.footprint.cy, lm.z_max) == pytest.approx((3.02, -0.58, 0.72))
    again = Registrar.from_state(reg.export_state())
    drive(again, world, arc(12), start_ns=2 * 10**9)
    (after,) = again.landmarks()
    assert after.id == lid and after.drawn and after.footprint.cx == pytest.approx(3.02)


def test_added_landmark_is_never_retired_where_nothing_is_seen() -> None:
    reg = Registrar()
    lid = reg.add("bench", Footprint(3.0, 0.0, 1.2, 0.4, 0.0), 0.0, 0.5).landmark.id
    drive(reg, [WALL], arc(25))  # the camera looks at the place and sees no bench
    assert [lm.id for lm in reg.landmarks()] == [lid]


def test_reshape_moves_a_landmark_and_association_follows() -> None:
    """A landmark redrawn 0.2 m off its fused points, larger: its box is the drawn one, and the object seen again
    joins it instead of becoming a second landmark."""
    reg, world = _two_bins()
    ev = reg.reshape(1, Footprint(3.0, -0.75, 0.5, 0.6, 0.0), 0.0, 0.9)
    assert ev.reason == "reshaped" and ev.landmark.drawn and ev.landmark.z_max == pytest.approx(0.9)
    drive(reg, world, arc(12), start_ns=10**9)
    lms = {lm.id: lm for lm in reg.landmarks()}
    assert set(lms) == {1, 2}, "the object was registered again beside its redrawn box"
    assert lms[1].n_observations > ev.landmark.n_observations
    assert lms[1].z_max == pytest.approx(0.9) and lms[1].footprint.cy == pytest.approx(-0.75)
    # a box drawn across (width > length) is turned, not refused; a degenerate one is refused
    turned = reg.reshape(2, Footprint(3.0, 0.6, 0.3, 0.5, 0.0), 0.0, 0.7).landmark.footprint
    assert turned.length == pytest.approx(0.5) and turned.width == pytest.approx(0.3)
    with pytest.raises(InputError, match="z_min < z_max"):
        reg.reshape(2, Footprint(3.0, 0.6, 0.3, 0.5, 0.0), 0.7, 0.7)
    with pytest.raises(InputError, match="sides"):
        reg.add("rubbish_bin", Footprint(3.0, 0.6, 0.0, 0.5, 0.0), 0.0, 0.7)
    with pytest.raises(InputError, match="unknown class"):
        reg.add("sofa", Footprint(3.0, 0.6, 0.3, 0.5, 0.0), 0.0, 0.7)


def test_a_drawn_box_survives_split_and_merge() -> None:
    reg = Registrar()
    bench = reg.add("bench", Footprint(3.0, 0.0, 1.2, 0.4, 0.0), 0.0, 0.5).landmark.id
    events = reg.split(bench)
    parts = sorted((e.landmark for e in events if e.reason == "split" and e.kind.value == "created"),
                   key=lambda lm: lm.footprint.cx)  # fmt: skip
    assert [p.drawn for p in parts] == [True, True]
    assert [round(p.footprint.cx, 3) for p in parts] == [2.7, 3.3]
    assert all(p.footprint.length == pytest.approx(0.6) and p.footprint.width == pytest.approx(0.4) for p in parts)
    # Merged into a landmark without a box of its own, the operator's box stands for both.
    world = [WALL, bin_at(3.0, -0.6, 1)]
    reg = Registrar()
    drive(reg, world, arc(8))
    (seen,) = reg.landmarks()
    drawn = reg.add("rubbish_bin", Footprint(3.0, -0.6, 0.45, 0.45, 0.0), 0.0, 0.75).landmark.id
    reg.merge(seen.id, drawn)
    (kept,) = reg.landmarks()
    assert kept.id == seen.id and kept.drawn and kept.z_max == pytest.approx(0.75)
    # A redrawn landmark is verified: it keeps its box through a restart (state rounded or not).
    with pytest.raises(InputError, match="sides"):
        reg.reshape(kept.id, Footprint(3.0, -0.6, 0.45, 1e-5, 0.0), 0.0, 0.75)
    assert reg.reshape(kept.id, Footprint(3.0, -0.6, 0.45, 0.45, 0.0), 0.0, 0.8).landmark.verified
    assert Registrar.from_state(reg.export_state()).landmarks()[0].z_max == pytest.approx(0.8)
