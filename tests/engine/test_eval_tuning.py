"""Tuning sweeps: the variant grid, each class's best variant, and what a model file may store from a sweep."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from engine.errors import InputError
from engine.eval import Variant
from engine.eval.tuning import ClassSetting, best_per_class, choose_from_sweep, sweep_variants

REPO = Path(__file__).resolve().parents[2]


def test_a_sweep_crosses_every_swept_dimension_and_nothing_swept_is_no_sweep() -> None:
    assert sweep_variants() == ()
    grid = sweep_variants(conf=(0.3, 0.5), confirm=((3, 5), (5, 8)), policies=[[("door", "gate_m", 0.4)]])
    assert [v.name for v in grid] == [
        "semmap@c0.3/3of5/door.gate_m=0.4", "semmap@c0.3/5of8/door.gate_m=0.4",
        "semmap@c0.5/3of5/door.gate_m=0.4", "semmap@c0.5/5of8/door.gate_m=0.4",
    ]  # fmt: skip
    two = sweep_variants(policies=[[("", "merge_overlap", 0.1), ("", "merge_overlap", 0.2)], [("all", "apart_m", 1)]])
    assert [v.policy for v in two] == [(("", "merge_overlap", 0.1), ("all", "apart_m", 1)),
                                       (("", "merge_overlap", 0.2), ("all", "apart_m", 1))]  # fmt: skip


def test_best_per_class_reproduces_the_shipped_settings_from_their_sweep() -> None:
    """Ties (equal F1 and precision) go to the higher threshold: the shipped values, from their sweep's report."""
    path = REPO / "models" / "weights" / "training" / "msyolo" / "sweep-seeds6-10-stage5.json"
    report = json.loads(path.read_text())
    confs = [0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
    variants = [Variant(conf=c, confirm=r) for c in confs for r in [(3, 5), (5, 8)]]
    assert {c: n for c, (n, _f1) in best_per_class(report, variants).items()} == {
        "door": "semmap@c0.55/3of5", "rubbish_bin": "semmap@c0.35/3of5", "bench": "semmap@c0.65/3of5",
        "fire_extinguisher": "semmap@c0.55/3of5", "fire_hydrant": "semmap@c0.65/3of5",
        "evacuation_box": "semmap@c0.6/3of5",
    }  # fmt: skip


def _sweep_report(lines: dict[tuple[int, int], dict[float, float]]) -> dict:  # type: ignore[type-arg]
    """A sweep report whose door scores F1 ``lines[rule][conf]`` (precision 1) and whose other classes are absent."""
    report: dict = {"_run": {"detector": "m.onnx", "conf": 0.25, "seeds": [6]}}  # type: ignore[type-arg]
    for (n, m), f1s in lines.items():
        for c, f1 in f1s.items():
            report[f"semmap@c{c:g}/{n}of{m}"] = {"per_class": {"door": {"f1": f1, "precision": 1.0, "gt_objects": 9}}}
    return report


def test_smooth_selection_prefers_the_inside_of_a_plateau_to_its_edge() -> None:
    line = {0.5: 0.95, 0.6: 0.95, 0.7: 0.95, 0.8: 1.0, 0.9: 0.6}
    report = _sweep_report({(3, 5): line})
    variants = [Variant(conf=c, confirm=(3, 5)) for c in line]
    assert best_per_class(report, variants) == {"door": ("semmap@c0.8/3of5", 1.0)}  # the peak, next to a cliff
    # smooth: 0.7 scores (0.95 + 0.95 + 1.0) / 3, 0.8 only (0.95 + 1.0 + 0.6) / 3
    assert best_per_class(report, variants, "smooth") == {"door": ("semmap@c0.7/3of5", 0.95)}
    # neighbours are taken along one rule's thresholds, never across rules
    other = {0.5: 0.0, 0.6: 0.0, 0.7: 0.0, 0.8: 0.97, 0.9: 0.0}
    both = _sweep_report({(3, 5): line, (5, 8): other})
    variants += [Variant(conf=c, confirm=(5, 8)) for c in other]
    assert best_per_class(both, variants, "smooth") == {"door": ("semmap@c0.7/3of5", 0.95)}
    with pytest.raises(ValueError, match="select"):
        best_per_class(report, variants, "median")


def _report(detector: str = "m.onnx", **run: Any) -> dict[str, Any]:
    report = _sweep_report({(3, 5): {0.3: 0.5, 0.6: 0.9}, (5, 8): {0.3: 0.4, 0.6: 0.8}})
    report["_run"] = {"detector": detector, "conf": 0.25, "seeds": [6], **run}
    return report


def test_a_sweeps_choice_is_each_classes_best_with_the_runs_settings_where_it_changed_none() -> None:
    choice = choose_from_sweep(_report())
    assert choice.best == {"door": "semmap@c0.6/3of5"}
    assert choice.settings == {"door": ClassSetting(conf=0.6, confirm="3/5")}
    report = _report(class_conf={"door": 0.42}, confirm=[4, 6])
    report["semmap@default"] = {"per_class": {"door": {"f1": 1.0, "precision": 1.0, "gt_objects": 9}}}
    assert choose_from_sweep(report).settings == {"door": ClassSetting(conf=0.42, confirm="4/6")}


@pytest.mark.parametrize(
    ("report", "message"),
    [
        ([1, 2], "not a semmap eval report"),
        ({"semmap": {}}, "no sweep in it"),
        ({"default": {"_sweep_best_per_class": {}}, "harsh": {"_sweep_best_per_class": {}}}, "several --noise"),
        (_report(detector="oracle"), "oracle"),
    ],
)
def test_a_report_a_model_cannot_take_its_settings_from_is_refused(report: Any, message: str) -> None:
    with pytest.raises(InputError, match=message):
        choose_from_sweep(report, source="s.json")


def test_a_best_variant_that_changes_what_a_model_cannot_store_is_refused() -> None:
    report = _report()
    report["semmap@c0.3/g0.5"] = {"per_class": {"door": {"f1": 1.0, "precision": 1.0, "gt_objects": 9}}}
    with pytest.raises(InputError, match="association gate"):
        choose_from_sweep(report)


def test_a_report_is_read_back_from_its_json() -> None:
    path = REPO / "models" / "weights" / "training" / "msyolo" / "sweep-seeds6-10-stage5.json"
    assert set(choose_from_sweep(json.loads(path.read_text())).best) == {
        "door", "rubbish_bin", "bench", "fire_extinguisher", "fire_hydrant", "evacuation_box"}  # fmt: skip
