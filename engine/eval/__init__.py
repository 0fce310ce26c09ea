"""Evaluation: score mapping methods against the simulator's ground truth (``semmap eval``)."""

from engine.eval.harness import EvalConfig, Variant, evaluate, format_table, run_building
from engine.eval.methods import METHODS, DistanceMethod, MappedObject, NaiveMethod, PaperMethod, SemmapMethod
from engine.eval.metrics import match, score

__all__ = [
    "METHODS",
    "DistanceMethod",
    "EvalConfig",
    "MappedObject",
    "NaiveMethod",
    "PaperMethod",
    "SemmapMethod",
    "Variant",
    "evaluate",
    "format_table",
    "match",
    "run_building",
    "score",
]
