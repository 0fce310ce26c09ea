from __future__ import annotations

import numpy as np
import pytest

from engine import InputError, Registrar, RegistrarConfig, observation_from_points
from engine.registration import ClassPolicy


def _obs(x: float, y: float, stamp: int = 0):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, 200) + x, rng.uniform(-0.2, 0.2, 200) + y, rng.uniform(0, 0.7, 200)])
    return observation_from_points("rubbish_bin", pts, stamp)


def test_malformed_state_is_refused_with_the_reason() -> None:
    with pytest.raises(InputError, match="version"):
        Registrar.from_state({"version": 99})
    with pytest.raises(InputError, match="malformed"):
        Registrar.from_state({"version": 1, "next_landmark_id": 1})
    state = {
        "version": 1,
        "next_landmark_id": 2,
        "landmarks": [{"id": 1, "class_name": "sofa", "first_seen_ns": 0, "points": [[0, 0, 0]]}],
    }
    with pytest.raises(InputError, match="unknown class"):
        Registrar.from_state(state)
    state["landmarks"][0].update(class_name="door", points=[[np.nan, 0, 0]])  # type: ignore[index]
    with pytest.raises(InputError, match="finite points"):
        Registrar.from_state(state)


def test_bad_configuration_is_refused() -> None:
    with pytest.raises(InputError, match="confirm_hits"):
        ClassPolicy(confirm_hits=6, confirm_window=5)
    with pytest.raises(InputError, match="unknown class"):
        RegistrarConfig().with_policy("sofa", confirm_hits=2)
    with pytest.raises(InputError, match="lacks classes"):
        RegistrarConfig(policies={})


def test_ids_are_never_reused_after_restore() -> None:
    reg = Registrar()
    for k in range(3):
        reg.step(k, [_obs(0, 0, k), _obs(5, 0, k)])
    assert [lm.id for lm in reg.landmarks()] == [1, 2]
    state = reg.export_state()
    state["landmarks"] = [lm for lm in state["landmarks"] if lm["id"] == 2]  # landmark 1 deleted elsewhere
    restored = Registrar.from_state(state)
    for k in range(3):
        restored.step(10 + k, [_obs(10, 0, 10 + k)])
    assert [lm.id for lm in restored.landmarks()] == [2, 3]


def test_unknown_observation_class_is_refused() -> None:
    o = _obs(0, 0)
    object.__setattr__(o, "class_name", "sofa")
    with pytest.raises(InputError, match="unknown"):
        Registrar().step(0, [o])


def _jamb(x: float, stamp: int):  # type: ignore[no-untyped-def]
    """A door jamb: 0.1 m along a wall on y = 0 (through its 0.19 m depth), 2 m high."""
    rng = np.random.default_rng(stamp)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, 300) + x, rng.uniform(-0.095, 0.095, 300), rng.uniform(0, 2, 300)])
    return observation_from_points("door", pts, stamp)


def test_a_door_with_a_minimum_length_waits_for_the_rest_of_its_doorway() -> None:
    assert RegistrarConfig().policy("door").min_length_m == 0.7  # the default since session 11
    plain = Registrar(RegistrarConfig().with_policy("door", min_length_m=0.0))
    waiting = Registrar()
    for r in (plain, waiting):
        for k in range(6):  # only the west jamb is in view: a misplaced landmark, or a track that waits
            r.step(k, [_jamb(0.0, k)])
    assert [lm.footprint.length < 0.3 for lm in plain.landmarks()] == [True]
    assert waiting.landmarks() == [] and len(waiting.tentative()) == 1
    for k in range(6, 9):  # then the east jamb of the 1 m doorway: it joins the same track (door gate 1.2 m)
        waiting.step(k, [_jamb(1.0, k)])
    (door,) = waiting.landmarks()
    assert door.footprint.length > 0.9 and abs(door.footprint.cx - 0.5) < 0.1
    with pytest.raises(InputError, match="min_length_m"):
        ClassPolicy(min_length_m=3.5, max_length_m=3.0)


def _seat(x: float, length: float, stamp: int):  # type: ignore[no-untyped-def]
    """A seat ``length`` m along a wall on y = 0, 0.45 m deep and high."""
    rng = np.random.default_rng(stamp)
    n = 400
    along = rng.uniform(-length / 2, length / 2, n) + x
    pts = np.column_stack([along, rng.uniform(0.05, 0.5, n), rng.uniform(0, 0.45, n)])
    return observation_from_points("bench", pts, stamp)


def test_a_chair_sized_bench_is_never_confirmed_a_bench_sized_one_is() -> None:
    assert RegistrarConfig().policy("bench").min_length_m == 0.8
    reg = Registrar()
    for k in range(10):
        reg.step(k, [_seat(0.0, 0.45, k), _seat(5.0, 1.5, k)])
    (bench,) = reg.landmarks()
    assert abs(bench.footprint.cx - 5.0) < 0.1 and bench.footprint.length > 1.3
    assert [t.footprint.length < 0.6 for t in reg.tentative()] == [True]  # the chair waits, off the map
    plain = Registrar(RegistrarConfig().with_policy("bench", min_length_m=0.0))
    for k in range(10):
        plain.step(k, [_seat(0.0, 0.45, k)])
    assert len(plain.landmarks()) == 1
