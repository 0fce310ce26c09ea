"""Scoring landmarks against ground truth: one-to-one matching, then the numbers DESIGN.md asks for."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from engine.classes import CLASSES
from engine.eval.methods import MappedObject
from engine.footprint import Footprint
from engine.sim.world import GroundTruthObject

MATCH_M = 0.5


def match(
    landmarks: Sequence[MappedObject], gt: Sequence[GroundTruthObject], radius: float = MATCH_M
) -> list[tuple[int, int, float]]:
    """Hungarian one-to-one matching, same class, footprint centres within ``radius``: (lm, gt, distance)."""
    if not landmarks or not gt:
        return []
    L = np.array([[lm.footprint.cx, lm.footprint.cy] for lm in landmarks])
    G = np.array([[g.footprint.cx, g.footprint.cy] for g in gt])
    d = np.linalg.norm(L[:, None, :] - G[None, :, :], axis=2)
    same = np.array([[lm.class_name == g.class_name for g in gt] for lm in landmarks])
    cost = np.where(same & (d <= radius), d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c), float(d[r, c])) for r, c in zip(rows, cols, strict=True) if cost[r, c] < 1e6]


def oversegmented(landmarks: Sequence[MappedObject], gt: Sequence[GroundTruthObject]) -> int:
    """Ground-truth objects that are the nearest same-class object, within 0.5 m, of 2+ landmarks.

    (Counting every landmark within 0.5 m would call two correctly mapped extinguishers 0.3 m apart
    over-segmented; each landmark is charged to the one object it is nearest to.)
    """
    owners: dict[int, int] = {}
    for lm in landmarks:
        best, best_d = -1, MATCH_M
        for j, g in enumerate(gt):
            if g.class_name != lm.class_name:
                continue
            d = math.hypot(lm.footprint.cx - g.footprint.cx, lm.footprint.cy - g.footprint.cy)
            if d <= best_d:
                best, best_d = j, d
        if best >= 0:
            owners[best] = owners.get(best, 0) + 1
    return sum(1 for n in owners.values() if n > 1)


def score(landmarks: Sequence[MappedObject], gt: Sequence[GroundTruthObject], raw_detections: int) -> dict[str, Any]:
    """Counts and rates for one set of landmarks (one method, one building or a pooled set)."""
    pairs = match(landmarks, gt)
    errors = [d for _, _, d in pairs]
    ious = [landmarks[i].footprint.iou(gt[j].footprint) for i, j, _ in pairs]
    return _summary(raw_detections, len(landmarks), len(gt), len(pairs), oversegmented(landmarks, gt), errors, ious)


def _summary(
    raw: int, n_lm: int, n_gt: int, tp: int, over: int, errors: list[float], ious: list[float]
) -> dict[str, Any]:
    precision = tp / n_lm if n_lm else 0.0
    recall = tp / n_gt if n_gt else 0.0
    return {
        "raw_detections": raw,
        "landmarks": n_lm,
        "gt_objects": n_gt,
        "true_positives": tp,
        "rer": (raw - n_lm) / raw if raw else 0.0,
        "precision": precision,
        "recall": recall,
        "f1": 2 * precision * recall / (precision + recall) if precision + recall else 0.0,
        "oversegmented": over,
        "position_error_median_m": float(np.median(errors)) if errors else None,
        "position_error_p95_m": float(np.percentile(errors, 95)) if errors else None,
        "footprint_iou_median": float(np.median(ious)) if ious else None,
        "_errors": errors,
        "_ious": ious,
    }


def score_by_class(
    landmarks: Sequence[MappedObject], gt: Sequence[GroundTruthObject], raw_by_class: dict[str, int]
) -> dict[str, dict[str, Any]]:
    out = {}
    for name in CLASSES:
        lms = [lm for lm in landmarks if lm.class_name == name]
        gts = [g for g in gt if g.class_name == name]
        if lms or gts or raw_by_class.get(name):
            out[name] = score(lms, gts, raw_by_class.get(name, 0))
    return out


def pool(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Combine per-building scores: sums of counts, rates recomputed, medians over all matched pairs."""
    return _summary(
        sum(p["raw_detections"] for p in parts),
        sum(p["landmarks"] for p in parts),
        sum(p["gt_objects"] for p in parts),
        sum(p["true_positives"] for p in parts),
        sum(p["oversegmented"] for p in parts),
        [e for p in parts for e in p["_errors"]],
        [i for p in parts for i in p["_ious"]],
    )


def public(result: dict[str, Any]) -> dict[str, Any]:
    """Drop the private per-pair lists."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


NEAR_M = 1.0
"""How far :func:`explain_errors` looks for the object a wrong landmark was meant to be (and back)."""


def explain_errors(
    landmarks: Sequence[MappedObject],
    gt: Sequence[GroundTruthObject],
    others: Sequence[GroundTruthObject] = (),
    radius: float = MATCH_M,
    seen: dict[int, int] | None = None,
    detected: dict[int, int] | None = None,
    retired: Sequence[MappedObject] = (),
) -> dict[str, list[dict[str, Any]]]:
    """Every wrong landmark and every missed object, with the likeliest cause (a diagnostic, ``--errors``).

    A landmark without a match is a ``duplicate`` (a same-class object within ``radius`` is matched to
    another landmark), ``misplaced`` (an unmatched same-class object within 1 m), ``offset duplicate`` (a
    matched one within 1 m), ``wrong class`` (an
    object of another class within ``radius``), ``distractor <kind>`` (one of ``others``, the world's
    undetectable things such as a door's swung leaf, within ``radius``) or ``nothing there``. A missed
    object is ``misplaced`` (an unmatched same-class landmark within 1 m) or ``not mapped``; given
    ``detected`` (object id -> frames in which a detection of its class lay mostly on it) that is split into
    ``not detected`` and ``detected, not mapped``; an object that a same-class landmark among ``retired`` (taken
    off the map by negative evidence) lies within ``radius`` of is ``mapped, then retired``. ``seen`` (id ->
    frames in view) and ``detected`` are reported with each missed object.
    """
    pairs = match(landmarks, gt, radius)
    lm_done = {i for i, _, _ in pairs}
    gt_done = {j for _, j, _ in pairs}

    def dist(a: Footprint, b: Footprint) -> float:
        return math.hypot(a.cx - b.cx, a.cy - b.cy)

    def shape(f: Footprint) -> dict[str, float]:
        return {"x": round(f.cx, 3), "y": round(f.cy, 3), "length": round(f.length, 3), "width": round(f.width, 3)}

    def nearest(f: Footprint, pool: Sequence[Any], among: Iterable[int]) -> tuple[int, float]:
        """The closest of ``pool[k]`` for k in ``among`` to ``f``: (index, distance), (-1, inf) if none."""
        return min(((k, dist(f, pool[k].footprint)) for k in among), key=lambda kd: kd[1], default=(-1, math.inf))

    wrong = []
    for i, lm in enumerate(landmarks):
        if i in lm_done:
            continue
        f = lm.footprint
        same = lm.class_name
        kin = [j for j, g in enumerate(gt) if g.class_name == same]
        j_taken, d_taken = nearest(f, gt, (j for j in kin if j in gt_done))
        j_free, d_free = nearest(f, gt, (j for j in kin if j not in gt_done))
        j_cls, d_cls = nearest(f, gt, (j for j, g in enumerate(gt) if g.class_name != same))
        k_oth, d_oth = nearest(f, others, range(len(others)))
        if d_taken <= radius:
            cause, near, d = "duplicate", gt[j_taken], d_taken
        elif d_free <= NEAR_M:
            cause, near, d = "misplaced", gt[j_free], d_free
        elif d_taken <= NEAR_M:  # e.g. one jamb of a door that is mapped (as well) elsewhere
            cause, near, d = "offset duplicate", gt[j_taken], d_taken
        elif d_cls <= radius:
            cause, near, d = "wrong class", gt[j_cls], d_cls
        elif d_oth <= radius:
            cause, near, d = f"distractor {others[k_oth].class_name}", others[k_oth], d_oth
        else:
            cause, near, d = "nothing there", None, min(d_taken, d_free, d_cls, d_oth)
        wrong.append({
            "class": same, "cause": cause, **shape(f),
            "near": None if near is None else {"id": near.id, "class": near.class_name, **shape(near.footprint)},
            "distance_m": None if math.isinf(d) else round(d, 3),
        })  # fmt: skip
    missed = []
    for j, g in enumerate(gt):
        if j in gt_done:
            continue
        free = (i for i, lm in enumerate(landmarks) if lm.class_name == g.class_name and i not in lm_done)
        i, d = nearest(g.footprint, landmarks, free)
        close = d <= NEAR_M
        _, d_ret = nearest(g.footprint, retired, (k for k, r in enumerate(retired) if r.class_name == g.class_name))
        if close:
            cause = "misplaced"
        elif d_ret <= radius:
            cause = "mapped, then retired"
        elif detected is None:
            cause = "not mapped"
        else:
            cause = "detected, not mapped" if detected.get(g.id, 0) else "not detected"
        missed.append({
            "class": g.class_name, "id": g.id, "cause": cause, **shape(g.footprint),
            "near": shape(landmarks[i].footprint) if close else None,
            "distance_m": None if math.isinf(d) else round(d, 3),
            **({"seen_frames": seen.get(g.id, 0)} if seen is not None else {}),
            **({"detected_frames": detected.get(g.id, 0)} if detected is not None else {}),
        })  # fmt: skip
    return {"wrong_landmarks": wrong, "missed_objects": missed}


def error_causes(errors: Sequence[dict[str, list[dict[str, Any]]]]) -> dict[str, dict[str, dict[str, int]]]:
    """Counts of :func:`explain_errors` causes, pooled: {"wrong_landmarks"|"missed_objects": {class: {cause: n}}}."""
    out: dict[str, dict[str, dict[str, int]]] = {"wrong_landmarks": {}, "missed_objects": {}}
    for e in errors:
        for kind in out:
            for r in e.get(kind, ()):
                per = out[kind].setdefault(r["class"], {})
                per[r["cause"]] = per.get(r["cause"], 0) + 1
    return out
