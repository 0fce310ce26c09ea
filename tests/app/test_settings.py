"""Service settings that shape the engine: the registrar's confirmation rule and gate, the detector threshold."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.service import registrar_config
from app.settings import Settings
from engine.classes import CLASSES


def test_registrar_settings_reach_every_class_policy(monkeypatch: pytest.MonkeyPatch) -> None:
    assert registrar_config(Settings()) is None  # the per-class defaults
    monkeypatch.setenv("SEMMAP_REGISTRAR_CONFIRM", "5/8")
    monkeypatch.setenv("SEMMAP_REGISTRAR_GATE_M", "0.5")
    cfg = registrar_config(Settings())
    assert cfg is not None
    for c in CLASSES:
        p = cfg.policy(c)
        assert (p.confirm_hits, p.confirm_window, p.gate_m) == (5, 8, 0.5)
    # per-class values the settings do not name stay as they were
    assert cfg.policy("bench").max_length_m != cfg.policy("fire_extinguisher").max_length_m


def test_bad_registrar_or_detector_settings_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SEMMAP_REGISTRAR_CONFIRM", "five")
    with pytest.raises(ValidationError, match="registrar_confirm"):
        Settings()
    monkeypatch.setenv("SEMMAP_REGISTRAR_CONFIRM", "6/5")
    with pytest.raises(ValidationError, match="1 <= N <= M"):
        Settings()
    monkeypatch.delenv("SEMMAP_REGISTRAR_CONFIRM")
    monkeypatch.setenv("SEMMAP_DETECTOR_CONF", "1.5")
    with pytest.raises(ValidationError, match="detector_conf"):
        Settings()
