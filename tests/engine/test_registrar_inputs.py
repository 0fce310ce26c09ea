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
