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
    monkeypatch.delenv("SEMMAP_DETECTOR_CONF")
    assert Settings().detector_weak_conf == 0.2  # the registrar's WEAK_CONF
    monkeypatch.setenv("SEMMAP_DETECTOR_WEAK_CONF", "1")
    assert Settings().detector_weak_conf == 1.0  # none
    monkeypatch.setenv("SEMMAP_DETECTOR_WEAK_CONF", "0")  # every candidate through NMS: refused
    with pytest.raises(ValidationError, match="detector_weak_conf"):
        Settings()


def test_detector_threading_settings_reach_onnxruntime(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.service import load_detector

    monkeypatch.setenv("SEMMAP_DETECTOR", "model")
    assert (Settings().detector_threads, Settings().detector_spin) == (1, False)  # leave a core to mapping
    monkeypatch.setenv("SEMMAP_DETECTOR_THREADS", "2")
    monkeypatch.setenv("SEMMAP_DETECTOR_SPIN", "1")
    s = Settings()
    assert (s.detector_threads, s.detector_spin) == (2, True)
    detect = load_detector(s)
    assert detect is not None
    so = detect.model.session.get_session_options()
    assert so.intra_op_num_threads == 2 and so.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    assert so.get_session_config_entry("session.force_spinning_stop") == "1"  # no busy-wait between frames
    monkeypatch.setenv("SEMMAP_DETECTOR_THREADS", "0")
    with pytest.raises(ValidationError, match="detector_threads"):
        Settings()


def test_detector_slices_reach_the_server_detector_and_a_bad_spec_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.service import load_detector

    monkeypatch.setenv("SEMMAP_DETECTOR", "model")
    assert Settings().detector_slices == "off"
    detect = load_detector(Settings())
    assert detect is not None and detect.model.slicing is None
    monkeypatch.setenv("SEMMAP_DETECTOR_SLICES", "3x0.5")
    detect = load_detector(Settings())
    assert detect is not None and detect.model.slicing is not None
    assert (detect.model.slicing.grid, detect.model.slicing.tile, detect.model.slicing.passes) == (3, 0.5, 10)
    monkeypatch.setenv("SEMMAP_DETECTOR_SLICES", "3 by 0.5")
    with pytest.raises(ValidationError, match="detector_slices"):
        Settings()


def test_one_blas_thread_unless_the_user_sets_it() -> None:
    import os
    import subprocess
    import sys

    code = "import app, numpy, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2"


def test_a_detector_s_tuned_rules_apply_unless_the_settings_name_one(monkeypatch: pytest.MonkeyPatch) -> None:
    tuned = {"door": (5, 8)}
    cfg = registrar_config(Settings(), tuned)
    assert cfg is not None
    assert (cfg.policy("door").confirm_hits, cfg.policy("door").confirm_window) == (5, 8)
    assert (cfg.policy("bench").confirm_hits, cfg.policy("bench").confirm_window) == (3, 5)
    monkeypatch.setenv("SEMMAP_REGISTRAR_GATE_M", "0.4")
    cfg = registrar_config(Settings(), tuned)
    assert cfg is not None and cfg.policy("door").confirm_hits == 5 and cfg.policy("bench").gate_m == 0.4
    monkeypatch.setenv("SEMMAP_REGISTRAR_CONFIRM", "2/4")
    cfg = registrar_config(Settings(), tuned)
    assert cfg is not None and all(cfg.policy(c).confirm_hits == 2 for c in CLASSES)


def test_decode_limits_reach_the_service_and_bad_values_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.protocol import DEFAULT_LIMITS, Limits

    s = Settings()
    defaults = (s.max_detections, s.max_mask_megapixels, s.max_camera_width, s.max_camera_height)
    assert defaults == (256, 100.0, 4096, 4096)
    assert Limits(*defaults) == DEFAULT_LIMITS
    monkeypatch.setenv("SEMMAP_MAX_DETECTIONS", "32")
    monkeypatch.setenv("SEMMAP_MAX_MASK_MEGAPIXELS", "20")
    monkeypatch.setenv("SEMMAP_MAX_CAMERA_WIDTH", "1920")
    monkeypatch.setenv("SEMMAP_MAX_CAMERA_HEIGHT", "1080")
    monkeypatch.setenv("SEMMAP_DATABASE_URL", "sqlite:///:memory:")
    from app.service import Service

    svc = Service(Settings())
    try:
        assert svc.limits == Limits(32, 20.0, 1920, 1080)
    finally:
        svc.close()
    for name in ("SEMMAP_MAX_DETECTIONS", "SEMMAP_MAX_CAMERA_WIDTH", "SEMMAP_MAX_MASK_MEGAPIXELS"):
        monkeypatch.setenv(name, "0")
        with pytest.raises(ValidationError, match=name.removeprefix("SEMMAP_").lower()):
            Settings()
        monkeypatch.setenv(name, "1")
