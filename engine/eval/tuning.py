"""Tuning sweeps: the grid of semmap variants a sweep runs, each class's best variant, and the per-class settings
a model file can store from a sweep's report (``semmap eval --sweep-*``, ``semmap model apply-sweep``).

A report is ``evaluate``'s: one entry per method or variant name with ``per_class`` scores (``f1``, ``precision``,
``gt_objects``), and ``_run`` with the settings the run used (``conf``, ``class_conf``, ``confirm``,
``class_confirm``, ``detector``, ``seeds``, ``weak_conf``)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from engine.classes import CLASSES
from engine.errors import InputError
from engine.eval.harness import Variant

SELECT_RULES = ("peak", "smooth")
"""How :func:`best_per_class` picks: ``peak`` (the highest F1) or ``smooth`` (the highest F1 averaged with the
neighbouring thresholds)."""


def sweep_variants(
    conf: Sequence[float] | None = None,
    confirm: Sequence[tuple[int, int]] | None = None,
    gate_m: Sequence[float] | None = None,
    door_min_m: Sequence[float] | None = None,
    bench_min_m: Sequence[float] | None = None,
    doorways: Sequence[bool] | None = None,
    miss_view_cos: Sequence[float] | None = None,
    weak_conf: Sequence[float] | None = None,
    policies: Sequence[Sequence[tuple[str, str, float]]] | None = None,
) -> tuple[Variant, ...]:
    """Every combination of the swept values (one :class:`Variant` each; a dimension not swept keeps the run's
    setting). Each entry of ``policies`` is one more dimension: the (class, field, value) changes of one
    ``--sweep-policy``. Nothing swept: no variants."""
    if not any((conf, confirm, gate_m, door_min_m, bench_min_m, doorways, miss_view_cos, weak_conf, policies)):
        return ()
    combos: list[tuple[tuple[str, str, float], ...]] = [()]
    for values in policies or []:
        combos = [(*p, v) for p in combos for v in values]
    return tuple(
        Variant(
            conf=c, confirm=nm, gate_m=g, door_min_m=d, bench_min_m=b, doorways=dw, miss_view_cos=mv, weak_conf=wk,
            policy=pol,
        )
        for c in (conf or (None,))
        for nm in (confirm or (None,))
        for g in (gate_m or (None,))
        for d in (door_min_m or (None,))
        for b in (bench_min_m or (None,))
        for dw in (doorways or (None,))
        for mv in (miss_view_cos or (None,))
        for wk in (weak_conf or (None,))
        for pol in combos
    )


def best_per_class(
    report: Mapping[str, Any], variants: Iterable[Variant], select: str = "peak"
) -> dict[str, tuple[str, float]]:
    """For each class, the sweep variant with the highest F1 (ties: higher precision, then the higher threshold,
    which keeps fewer stray detections, then the earlier one): class -> (variant name, its F1).

    ``select="smooth"`` first scores each variant by the mean F1 of itself and its neighbours on the threshold
    grid (the variants that differ from it only in threshold: the next lower and the next higher one, where they
    exist), then breaks ties as above. A threshold inside a plateau of high F1 then beats one at its edge, and a
    lone spike (one more landmark at one threshold) beats nothing: on few tuning buildings the highest threshold
    that still maps every object tends to miss some on others."""
    if select not in SELECT_RULES:
        raise ValueError(f"select must be one of {SELECT_RULES}, not {select!r}")
    variants = list(variants)
    run = report.get("_run", {})
    own = (run.get("class_conf") or {}, float(run.get("conf") or 0.0))  # what a variant without a threshold ran at
    out: dict[str, tuple[str, float]] = {}
    for cls in CLASSES:
        rows = [
            (v, v.conf if v.conf is not None else own[0].get(cls, own[1]), report[v.name]["per_class"].get(cls))
            for v in variants
        ]
        scored = [(v, c, r) for v, c, r in rows if r and r["gt_objects"]]
        if not scored:
            continue
        smooth = {v.name: r["f1"] for v, _c, r in scored}
        if select == "smooth":
            lines: dict[Variant, list[tuple[float, float]]] = {}
            for v, c, r in scored:
                lines.setdefault(replace(v, conf=None), []).append((c, r["f1"]))
            for v, c, _r in scored:
                line = sorted(lines[replace(v, conf=None)])
                i = [lc for lc, _f in line].index(c)
                window = line[max(i - 1, 0) : i + 2]
                smooth[v.name] = sum(f for _c, f in window) / len(window)
        v, _c, r = max(scored, key=lambda vcr: (round(smooth[vcr[0].name], 9), vcr[2]["f1"], vcr[2]["precision"],
                                                 vcr[1]))  # fmt: skip
        out[cls] = (v.name, float(r["f1"]))
    return out


def variant_settings(name: str) -> dict[str, Any]:
    """A sweep variant's name (``semmap@c0.55/3of5``, ``semmap@5of8``, ``semmap@default``) -> its settings, with
    the rule as ``"N/M"`` text; InputError for a name that is no variant."""
    v = Variant.from_name(name)
    return {"conf": v.conf, "confirm": "{}/{}".format(*v.confirm) if v.confirm else None, "gate_m": v.gate_m,
            "door_min_m": v.door_min_m, "bench_min_m": v.bench_min_m, "doorways": v.doorways,
            "miss_view_cos": v.miss_view_cos, "weak_conf": v.weak_conf, "policy": v.policy}  # fmt: skip


@dataclass(frozen=True)
class ClassSetting:
    """What a model file stores for one class: its score threshold and its confirmation rule."""

    conf: float
    """Score threshold in [0, 1]."""
    confirm: str | None
    """``"N/M"``: confirmed once matched in N of the last M frames (None: the registrar's default rule)."""


@dataclass(frozen=True)
class SweepChoice:
    """Each class's best sweep variant and the settings a model file stores for it."""

    best: dict[str, str]
    """Class -> the name of its best variant."""
    settings: dict[str, ClassSetting]
    """Class -> its setting, what the variant did not change taken as the sweep ran it."""
    run: Mapping[str, Any]
    """The report's ``_run``: the sweep's seeds, detector and settings."""


def choose_from_sweep(report: Any, select: str = "peak", source: str = "the sweep") -> SweepChoice:
    """The per-class settings a model file can store from a sweep's report (``source`` names it in errors).

    Each class's best is recomputed from the variants' scores (:func:`best_per_class`), so an older report whose
    stored choice predates a tie-break change gives today's answer. What a variant did not change ran with the
    run's settings: ``--conf`` / ``--confirm`` for every class if given, else the sweep detector's own per-class
    values (the registrar's defaults where it had none). InputError when the report is no sweep, holds several
    noise presets, ran the oracle detector, or a class's best changes something a model file cannot store (the
    gate, negative evidence, the doors' or benches' minimum length, door placement, another policy field)."""
    if not isinstance(report, dict):
        raise InputError(f"{source}: not a semmap eval report")
    presets = [k for k, v in report.items() if isinstance(v, dict) and "_sweep_best_per_class" in v]
    if "_sweep_best_per_class" not in report and presets:
        raise InputError(f"{source}: a report of several --noise presets ({', '.join(presets)}); tune with one "
                         "preset (the default) and apply that report")
    variants = [Variant.from_name(k) for k in report if k.startswith("semmap@")]
    best = {c: n for c, (n, _f1) in best_per_class(report, variants, select).items()} if variants else {}
    if not best:
        raise InputError(f"{source}: no sweep in it; run `semmap eval --sweep-conf ... --sweep-confirm ... "
                         "--json FILE` with one --noise preset")
    run = report.get("_run", {})
    if run.get("detector", "oracle") == "oracle":
        raise InputError(f"{source}: the sweep ran the oracle detector, whose scores say nothing about a "
                         "model's; sweep with --detector MODEL.onnx")
    run_conf = {c: float(v) for c, v in (run.get("class_conf") or {}).items()}
    run_rules: dict[str, str] = dict(run.get("class_confirm") or {})
    if run.get("confirm"):
        run_rules = {c: "{}/{}".format(*run["confirm"]) for c in best}
    settings = {}
    for cls, name in best.items():
        v = variant_settings(name)
        door_rule = v["door_min_m"] is not None or v["doorways"] is not None
        negative = v["miss_view_cos"] is not None or v["weak_conf"] is not None
        if (v["gate_m"] is not None or negative or (cls == "door" and door_rule)
                or (cls == "bench" and v["bench_min_m"] is not None)
                or any(c in (cls, "all") for c, _f, _v in v["policy"])):  # fmt: skip
            raise InputError(f"the best setting for {cls} ({name}) changes the association gate, the negative "
                             "evidence, the doors' or benches' minimum length, the doors' placement at doorways or "
                             "another registrar policy field, which a model file cannot store; sweep --sweep-conf "
                             "and --sweep-confirm only")
        settings[cls] = ClassSetting(
            conf=v["conf"] if v["conf"] is not None else run_conf.get(cls, float(run.get("conf", 0.25))),
            confirm=v["confirm"] if v["confirm"] is not None else run_rules.get(cls),
        )
    return SweepChoice(best=best, settings=settings, run=run)
