"""Scoring and the baseline methods, on hand-made inputs and one short simulated run."""

from __future__ import annotations

import numpy as np
import pytest

from engine import Footprint, InputError, observation_from_points
from engine.classes import CLASSES
from engine.eval import (
    DistanceMethod,
    EvalConfig,
    MappedObject,
    NaiveMethod,
    PaperMethod,
    Variant,
    run_building,
    score,
)
from engine.eval.harness import parse_policy_change
from engine.eval.metrics import error_causes, explain_errors, oversegmented
from engine.registration import RegistrarConfig
from engine.sim.world import GroundTruthObject


def _gt(i: int, x: float, y: float, name: str = "rubbish_bin") -> GroundTruthObject:
    return GroundTruthObject(i, name, Footprint(x, y, 0.4, 0.4, 0.0), 0.0, 0.7, 0.0)


def _lm(x: float, y: float, name: str = "rubbish_bin") -> MappedObject:
    return MappedObject(name, Footprint(x, y, 0.4, 0.4, 0.0), 0.0, 0.7)


def _obs(x: float, y: float, stamp: int, name: str = "rubbish_bin"):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(stamp)
    pts = np.column_stack([rng.uniform(-0.2, 0.2, 100) + x, rng.uniform(-0.2, 0.2, 100) + y, rng.uniform(0, 0.7, 100)])
    return observation_from_points(name, pts, stamp)


def test_perfect_map_scores_one_and_rer_counts_detections() -> None:
    gt = [_gt(1, 0, 0), _gt(2, 3, 0)]
    s = score([_lm(0.05, 0), _lm(3, 0.02)], gt, raw_detections=100)
    assert (s["precision"], s["recall"], s["f1"], s["rer"]) == (1.0, 1.0, 1.0, 0.98)
    assert s["position_error_median_m"] == pytest.approx(0.035)
    assert 0.8 < s["footprint_iou_median"] < 0.9  # 5 cm and 2 cm shifts of 0.4 m squares


def test_matching_is_one_to_one_same_class_within_half_a_metre() -> None:
    gt = [_gt(1, 0, 0)]
    assert score([_lm(0.6, 0)], gt, 10)["true_positives"] == 0  # too far
    assert score([_lm(0, 0, "bench")], gt, 10)["true_positives"] == 0  # wrong class
    s = score([_lm(0, 0), _lm(0.1, 0)], gt, 10)
    assert s["true_positives"] == 1 and s["precision"] == 0.5 and s["oversegmented"] == 1


def test_close_neighbours_mapped_once_each_are_not_oversegmented() -> None:
    gt = [_gt(1, 0, 0), _gt(2, 0.3, 0)]  # two bins 0.3 m apart
    assert oversegmented([_lm(0, 0), _lm(0.3, 0)], gt) == 0
    assert oversegmented([_lm(0, 0), _lm(0.05, 0), _lm(0.3, 0)], gt) == 1


def test_errors_are_listed_with_their_likeliest_cause() -> None:
    gt = [_gt(1, 0, 0, "door"), _gt(2, 5, 0), _gt(3, 10, 0, "bench"), _gt(4, 40, 0, "fire_hydrant")]
    others = [_gt(99, 20.3, 0, "door_leaf")]
    lms = [
        _lm(0.7, 0, "door"),  # 0.7 m from the door: misplaced (and the door missed for it)
        _lm(5.1, 0), _lm(5.3, 0),  # the bin twice: the second is a duplicate
        _lm(10.2, 0, "fire_extinguisher"),  # where the bench is: wrong class (and the bench not mapped)
        _lm(20, 0, "door"),  # on a swung door leaf
        _lm(30, 0, "door"),  # nothing there
        _lm(5.8, 0),  # 0.8 m from the bin, which is mapped: an offset duplicate (one jamb of a door, say)
    ]
    e = explain_errors(lms, gt, others)
    wrong = {(r["class"], r["x"]): r for r in e["wrong_landmarks"]}
    assert {k: r["cause"] for k, r in wrong.items()} == {
        ("door", 0.7): "misplaced", ("rubbish_bin", 5.3): "duplicate", ("fire_extinguisher", 10.2): "wrong class",
        ("door", 20.0): "distractor door_leaf", ("door", 30.0): "nothing there",
        ("rubbish_bin", 5.8): "offset duplicate",
    }  # fmt: skip
    assert wrong[("door", 0.7)]["near"]["id"] == 1 and wrong[("door", 0.7)]["distance_m"] == pytest.approx(0.7)
    assert wrong[("rubbish_bin", 5.3)]["near"]["id"] == 2 and wrong[("door", 20.0)]["near"]["id"] == 99
    missed = {r["id"]: r for r in e["missed_objects"]}
    assert {i: r["cause"] for i, r in missed.items()} == {1: "misplaced", 3: "not mapped", 4: "not mapped"}
    assert missed[1]["near"]["x"] == 0.7 and missed[3]["near"] is None and missed[4]["distance_m"] is None
    causes = error_causes([e, e])
    assert causes["wrong_landmarks"]["door"] == {"misplaced": 2, "distractor door_leaf": 2, "nothing there": 2}
    assert causes["missed_objects"] == {"door": {"misplaced": 2}, "bench": {"not mapped": 2},
                                        "fire_hydrant": {"not mapped": 2}}  # fmt: skip
    assert explain_errors([_lm(0, 0)], [_gt(1, 0.1, 0)]) == {"wrong_landmarks": [], "missed_objects": []}
    # Given detection counts, "not mapped" tells a detector miss from a mapping one.
    e = explain_errors(lms, gt, others, seen={3: 40, 4: 12}, detected={3: 7})
    missed = {r["id"]: r for r in e["missed_objects"]}
    row = {i: (r["cause"], r["seen_frames"], r["detected_frames"]) for i, r in missed.items()}
    assert row[3] == ("detected, not mapped", 40, 7) and row[4] == ("not detected", 12, 0)
    # A landmark that negative evidence took off the map where the object stands: mapped, then retired.
    e = explain_errors(lms, gt, others, seen={3: 40, 4: 12}, detected={3: 7}, retired=[_lm(10.1, 0, "bench")])
    assert {r["id"]: r["cause"] for r in e["missed_objects"]}[3] == "mapped, then retired"


def test_baselines_behave_as_specified() -> None:
    naive, dist, paper = NaiveMethod(), DistanceMethod(), PaperMethod()
    for k in range(50):  # 5 s at 10 Hz: two bins 1.5 m apart seen in every frame
        stamp = k * 100_000_000
        obs = [_obs(0, 0, 2 * k), _obs(1.5, 0, 2 * k + 1)]
        for m in (naive, dist, paper):
            m.step(stamp, obs, None)
    assert len(naive.landmarks()) == 100  # every detection a landmark
    assert len(dist.landmarks()) == 2  # merged within 1 m, the two bins stay apart
    assert len(paper.landmarks()) == 1  # 2 m single-linkage clustering swallows the neighbour


def test_eval_config_refuses_unknown_names() -> None:
    with pytest.raises(InputError, match="unknown methods"):
        EvalConfig(methods=("semmap", "magic"))
    with pytest.raises(InputError, match="noise preset"):
        EvalConfig(noise="loud")
    with pytest.raises(InputError, match="oracle"):
        EvalConfig(detector="yolo")
    with pytest.raises(InputError, match="confirm_hits <= confirm_window"):
        EvalConfig(variants=(Variant(confirm=(6, 5)),))
    with pytest.raises(InputError, match=r"in \[0, 1\]"):
        EvalConfig(conf=1.5)
    with pytest.raises(InputError, match="gate_m"):
        EvalConfig(variants=(Variant(gate_m=-0.1),))
    with pytest.raises(InputError, match="repeat"):
        EvalConfig(variants=(Variant(conf=0.5), Variant(conf=0.5)))
    with pytest.raises(InputError, match="no methods"):
        EvalConfig(methods=())
    assert Variant(conf=0.4, confirm=(4, 6), gate_m=0.5).name == "semmap@c0.4/4of6/g0.5"


def test_sweep_variants_run_in_lockstep_with_semmap_on_the_same_detections() -> None:
    # The confirmation rules compared with one standpoint allowed (RegistrarConfig.min_baseline_m = 0): with it, a
    # one-frame false positive is never confirmed, whatever the rule.
    anywhere = (("", "min_baseline_m", 0.0),)
    variants = (
        Variant(), Variant(gate_m=0.3), Variant(conf=0.9), Variant(confirm=(1, 1), policy=anywhere),
        Variant(confirm=(5, 5), policy=anywhere),
    )
    cfg = EvalConfig(seeds=(1,), methods=("semmap",), max_frames=250, workers=1, confirm=(2, 4), variants=variants)
    r = run_building(1, cfg)
    m = {k: v["overall"] for k, v in r["methods"].items()}
    assert set(m) == {"semmap", "semmap@default", "semmap@g0.3", "semmap@c0.9", "semmap@1of1/min_baseline_m=0",
                      "semmap@5of5/min_baseline_m=0"}
    # Same frames, detections and registrar settings (the run's --confirm 2/4, the default gates): same map.
    assert m["semmap@default"] == m["semmap"]
    assert m["semmap@g0.3"]["gt_objects"] == m["semmap"]["gt_objects"]  # a gate variant maps the same frames
    assert m["semmap"]["landmarks"] >= 3
    # A higher threshold keeps fewer detections; a looser rule confirms more tracks than a stricter one.
    assert m["semmap@c0.9"]["raw_detections"] < m["semmap"]["raw_detections"]
    assert m["semmap@1of1/min_baseline_m=0"]["landmarks"] > m["semmap@5of5/min_baseline_m=0"]["landmarks"]


def test_doors_are_placed_at_the_buildings_doorways() -> None:
    # Building 6's first 600 frames (oracle): measured door F1 0.875 vs 0.750 and median centre error
    # 0.04 m vs 0.23 m with and without the occupancy map's doorways.
    cfg = EvalConfig(seeds=(6,), methods=("semmap",), max_frames=600, workers=1, variants=(Variant(doorways=False),))
    r = run_building(6, cfg)
    placed, plain = (r["methods"][k]["per_class"]["door"] for k in ("semmap", "semmap@nodoorways"))
    assert placed["position_error_median_m"] < 0.1 < 0.15 < plain["position_error_median_m"]
    assert placed["f1"] > plain["f1"] and r["doorways"] is True
    assert Variant.from_name("semmap@c0.5/nodoorways") == Variant(conf=0.5, doorways=False)
    assert Variant(doorways=True).name == "semmap@doorways"
    assert Variant.from_name("semmap@mv-1") == Variant(miss_view_cos=-1.0)
    assert Variant.from_name("semmap@c0.5/w0.3") == Variant(conf=0.5, weak_conf=0.3)
    assert Variant(weak_conf=0.3).registrar_config() is None  # weak evidence is the harness's, not the registrar's


def test_policy_variants_name_parse_and_change_one_class() -> None:
    v = Variant(conf=0.5, policy=(("rubbish_bin", "max_length_m", 0.6), ("rubbish_bin", "gate_m", 0.2)))
    assert v.name == "semmap@c0.5/rubbish_bin.max_length_m=0.6/rubbish_bin.gate_m=0.2"
    assert Variant.from_name(v.name) == v
    cfg = v.registrar_config()
    assert cfg is not None
    assert (cfg.policy("rubbish_bin").max_length_m, cfg.policy("rubbish_bin").gate_m) == (0.6, 0.2)
    assert cfg.policy("door") == RegistrarConfig().policy("door")  # other classes keep theirs
    whole = Variant.from_name("semmap@class_conflict_overlap=0.5/all.confirm_total=8")
    assert whole.policy == (("", "class_conflict_overlap", 0.5), ("all", "confirm_total", 8))
    assert whole.name == "semmap@class_conflict_overlap=0.5/all.confirm_total=8"
    assert (whole.registrar_config() or RegistrarConfig()).class_conflict_overlap == 0.5
    every = Variant.from_name("semmap@all.confirm_total=8").registrar_config()
    assert every is not None and {every.policy(c).confirm_total for c in CLASSES} == {8}
    assert parse_policy_change("bench.min_length_m=0,0.8") == [
        ("bench", "min_length_m", 0.0),
        ("bench", "min_length_m", 0.8),
    ]
    for bad, message in [
        ("sofa.gate_m=1", "unknown class 'sofa'"),
        ("bench.confirm_hits=2", "unknown policy field"),
        ("bench.gate_m=wide", "not a number"),
        ("all.confirm_total=2.5", "not a whole number"),
        ("all.confirm_total=65", "confirm_total must be"),
        ("bench.gate_m=0", "must be positive"),
        ("bench=1", "unknown registrar field 'bench'"),
        ("=1", "such as rubbish_bin"),
        ("class_conflict_ratio=0.5", "class_conflict_ratio >= 1"),
    ]:
        with pytest.raises(InputError, match=message):
            parse_policy_change(bad)
    with pytest.raises(InputError, match="not a semmap sweep variant"):
        Variant.from_name("semmap@sofa.gate_m=1")


def test_error_listing_accounts_for_every_unmatched_landmark_and_object() -> None:
    cfg = EvalConfig(seeds=(6,), methods=("semmap",), max_frames=600, workers=1, errors=True)
    r = run_building(6, cfg)
    m, e = r["methods"]["semmap"]["overall"], r["errors"]
    assert e["seed"] == 6
    assert len(e["wrong_landmarks"]) == m["landmarks"] - m["true_positives"]
    assert len(e["missed_objects"]) == m["gt_objects"] - m["true_positives"]
    assert e["missed_objects"], "building 6's first 600 frames miss some objects (a test that can fail)"
    # The oracle detects what it sees: a missed object was in view, and detected unless the noise dropped it.
    assert all(r["seen_frames"] >= cfg.min_gt_frames for r in e["missed_objects"])
    assert any(r["detected_frames"] > 0 for r in e["missed_objects"])
    with pytest.raises(InputError, match="semmap"):
        EvalConfig(methods=("paper",), errors=True)


@pytest.mark.slow
def test_short_run_semmap_beats_the_baselines() -> None:
    r = run_building(1, EvalConfig(seeds=(1,), max_frames=500, workers=1))
    m = {k: v["overall"] for k, v in r["methods"].items()}
    assert r["frames"] == 500 and m["semmap"]["gt_objects"] >= 5
    assert m["semmap"]["f1"] >= 0.9 and m["semmap"]["oversegmented"] == 0
    assert m["semmap"]["f1"] > m["paper"]["f1"] and m["semmap"]["f1"] > m["distance"]["f1"]
    assert m["semmap"]["rer"] > 0.95 and m["naive"]["rer"] < 0.5
