"""Weak evidence extracted lazily: a weak detection becomes an observation only where a track of its class is near
enough to match it, and the registrar's results are exactly those of extracting every weak detection."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from engine import extract_observations
from engine.classes import CLASSES
from engine.footprint import Footprint
from engine.observation import weak_detections
from engine.registration import Registrar, RegistrarConfig, View
from engine.registration.registrar import _gate_distance, _may_reach
from engine.sim import RobotConfig, generate_world, make_run, noise_preset
from engine.sim.noise import oracle_detect
from engine.tf import TransformBuffer


def _frames(n: int):  # type: ignore[no-untyped-def]
    """Building 1 at 320x240 with the default sensor, pose and detector noise: (detections, depth, T, stamp)."""
    world = generate_world(1)
    noise = noise_preset("default")
    run = make_run(world, RobotConfig(width=320, height=240), noise, 1)
    classes = {o.id: o.kind for o in world.objects if o.detectable}
    distractors = {o.id for o in world.objects if not o.detectable}
    buf = TransformBuffer(cache_ns=30_000_000_000)
    buf.add("base_link", "camera_optical", 0, run.T_base_camera, static=True)
    rng = np.random.default_rng(3)
    for f in run.frames(shade=False, max_frames=n):
        for e in f.tf:
            buf.add(e.parent, e.child, e.stamp_ns, e.T)
        T = buf.lookup("map", "camera_optical", f.stamp_ns)
        det = oracle_detect(f.instance_ids, classes, noise.detector, rng, distractors)
        yield run.intrinsics, det, f.depth_m, T, f.stamp_ns


def _state(reg: Registrar) -> list[tuple[object, ...]]:
    out = []
    for lm in [*reg.landmarks(), *reg.tentative()]:
        fp = lm.footprint
        out.append((lm.id, lm.class_name, lm.state.value, lm.n_observations, lm.n_missed, fp.cx, fp.cy, fp.length,
                    fp.width, fp.yaw, lm.z_min, lm.z_max, lm.confidence))  # fmt: skip
    return sorted(out, key=repr)


@pytest.mark.slow
@pytest.mark.parametrize("sparse", [False, True])
def test_lazy_weak_evidence_registers_exactly_what_eager_extraction_does(sparse: bool) -> None:
    """Every third detection of a frame, and every detection of every fifth frame, given as weak evidence only
    (below its class's threshold), on 360 noisy frames: the same landmarks, tracks and counters, to the last bit,
    whether every weak detection is extracted first or only those near a track; and most are never extracted."""
    cfg = RegistrarConfig()
    if sparse:  # weak sightings then also keep tentative tracks alive (sparse confirmation)
        for name in CLASSES:
            cfg = cfg.with_policy(name, confirm_total=4)
    eager, lazy = Registrar(cfg), Registrar(cfg)
    asked = extracted = 0
    for k, (K, det, depth, T, stamp) in enumerate(_frames(360)):
        weak_idx = np.arange(len(det)) if k % 5 == 0 else np.arange(len(det))[::3]
        strong = det[np.setdiff1d(np.arange(len(det)), weak_idx)]
        weak = det[weak_idx]
        obs, _ = extract_observations(strong, depth, K, T, stamp)
        view = View(K, T, depth)
        ev_e = eager.step(stamp, obs, view, weak=extract_observations(weak, depth, K, T, stamp)[0])
        lazies = weak_detections(weak, depth, K, T, stamp)
        ev_l = lazy.step(stamp, obs, view, weak=lazies)
        asked += len(lazies)
        extracted += sum(w._done for w in lazies)
        assert [(e.kind, e.landmark.id, e.reason) for e in ev_e] == [(e.kind, e.landmark.id, e.reason) for e in ev_l]
    assert _state(lazy) == _state(eager)
    assert lazy.stats == eager.stats
    assert len(eager.landmarks()) >= 4
    assert asked >= 150 and extracted < 0.7 * asked, (asked, extracted)


@pytest.mark.slow
@pytest.mark.parametrize("distorted", [False, True])
def test_a_weak_detections_disc_bounds_its_observation(distorted: bool) -> None:
    """On noisy frames: every point of each weak detection's observation lies in its disc, and every track its
    observation would match passes the cheap test (random tracks around it, of every size); also through a lens
    with strong barrel distortion, where rays are no longer straight in the pixel grid."""
    rng = np.random.default_rng(0)
    checked = matched = 0
    for K, det, depth, T, stamp in _frames(100):
        if distorted:
            K = dataclasses.replace(K, distortion=(-0.35, 0.12, 0.001, -0.002, 0.0), _cache={})
        for w in weak_detections(det, depth, K, T, stamp):
            real = w.observation()
            if real is None:
                continue
            (cx, cy), r = w.centre_xy, w.radius_m
            d = np.hypot(real.points_map[:, 0] - cx, real.points_map[:, 1] - cy)
            assert d.max() <= r + 1e-4
            for _ in range(20):
                ang, dist = rng.uniform(0, 2 * math.pi), rng.uniform(0, 3.0)
                fp = Footprint(cx + dist * math.cos(ang), cy + dist * math.sin(ang), rng.uniform(0.05, 2.0),
                               rng.uniform(0.05, 1.0), rng.uniform(-1.5, 1.5))  # fmt: skip
                track = _FakeTrack(fp, np.array([fp.cx + rng.normal(0, 0.1), fp.cy + rng.normal(0, 0.1), 1.0]))
                gate = float(rng.uniform(0.1, 1.0))
                if _gate_distance(real, track) <= gate:  # type: ignore[arg-type]
                    matched += 1
                    assert _may_reach(w, track, gate)  # type: ignore[arg-type]
            checked += 1
    assert checked >= 60 and matched >= 60


class _FakeTrack:
    """What the gate reads of a track: its gate footprint and centroid."""

    def __init__(self, fp: Footprint, centroid: np.ndarray) -> None:
        self.gate_fp = fp
        self.centroid = centroid


def test_a_weak_detection_without_depth_is_dropped_and_a_rejected_one_extracts_to_none() -> None:
    """No pixel with depth: no weak detection (extraction would reject it). A few pixels with depth: a weak
    detection whose extraction rejects it (too few points), so it matches nothing."""
    K, det, depth, T, stamp = next(
        f for f in _frames(200) if len(f[1]) and extract_observations(f[1][[0]], f[2], f[0], f[3], f[4])[0]
    )
    assert weak_detections(det, np.zeros_like(depth), K, T, stamp) == []
    sparse = np.zeros_like(depth)
    vs, us = np.nonzero(det.masks[0])
    sparse[vs[:5], us[:5]] = depth[vs[:5], us[:5]] + 1.0
    (w, *_rest) = weak_detections(det[[0]], sparse, K, T, stamp)
    assert w.observation() is None and w.observation() is None  # extracted once, rejected
    reg = Registrar()
    reg.step(stamp, extract_observations(det[[0]], depth, K, T, stamp)[0], View(K, T, depth))
    (track,) = reg._tracks
    assert reg._weakly_seen(w, track.state) == []
    (good,) = weak_detections(det[[0]], depth, K, T, stamp)
    assert reg._weakly_seen(good, track.state) == [track]
