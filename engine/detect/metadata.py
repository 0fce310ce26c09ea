"""Tuned settings in an ONNX detector's metadata: ``semmap_conf`` (score thresholds) and ``semmap_confirm``
(the registrar's per-class confirmation rules), each with an optional ``KEY_note`` saying how it was chosen.

:class:`~engine.detect.onnx_detector.OnnxDetector` reads them; this module writes them (``semmap model set-conf``,
``set-confirm``, ``apply-sweep``). Rewriting needs the ``onnx`` package (the ``dev`` extra)."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

from engine.detect.onnx_detector import OnnxDetector
from engine.errors import InputError
from engine.registration.config import parse_confirm_rule


def _score(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = -1.0
    if not 0.0 <= x <= 1.0:
        raise InputError(f"conf must be a score in [0, 1], got {text!r}")
    return x


def parse_conf_spec(spec: str, classes: Sequence[str]) -> str:
    """``0.4`` or ``door=0.4,bench=0.3[,default=0.25]`` (``classes``: the model's) -> ``semmap_conf`` text;
    InputError for a score outside [0, 1] or a class the model lacks."""
    if "=" not in spec:
        return f"{_score(spec):g}"
    out: dict[str, float] = {}
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        k, sep, v = part.partition("=")
        k = k.strip()
        if not sep or (k != "default" and k not in classes):
            raise InputError(
                f"conf: expected CLASS=SCORE with one of the model's classes ({', '.join(classes)}) or default, "
                f"got {part!r}"
            )
        out[k] = _score(v.strip())
    return json.dumps(out)


def parse_confirm_spec(spec: str, classes: Sequence[str]) -> dict[str, str]:
    """``door=5/8,fire_hydrant=5/8`` (``classes``: the model's) -> class -> ``"N/M"``; ``none`` -> {} (no rules);
    InputError for a class named twice or not the model's, or a rule that is not 1 <= N <= M."""
    if spec.strip().lower() == "none":
        return {}
    rules: dict[str, str] = {}
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        k, sep, v = part.partition("=")
        k = k.strip()
        if not sep or k not in classes or k in rules:
            raise InputError(f"rules: expected CLASS=N/M, each class once, one of the model's classes "
                             f"({', '.join(classes)}), got {part!r}")
        try:
            n, m = parse_confirm_rule(v.strip())
        except ValueError as e:
            raise InputError(f"rules: {k}: {e}") from None
        rules[k] = f"{n}/{m}"
    if not rules:
        raise InputError("rules: expected CLASS=N/M,... or none")
    return rules


def tuned_metadata(
    before: OnnxDetector, settings: Mapping[str, tuple[float, str | None]]
) -> dict[str, str | None]:
    """``before``'s ``semmap_conf`` and ``semmap_confirm`` with ``settings`` (class -> (threshold, ``"N/M"`` or
    None: the registrar's default rule)) in place of its own for those classes; the others keep theirs."""
    conf = {c: before.class_conf.get(c, before.conf) for c in before.class_names}
    rules = {c: f"{n}/{m}" for c, (n, m) in before.class_confirm.items()}
    for cls, (threshold, rule) in settings.items():
        conf[cls] = threshold
        if rule is None:
            rules.pop(cls, None)
        else:
            rules[cls] = rule
    return {
        "semmap_conf": json.dumps({**conf, "default": before.conf}),
        "semmap_confirm": json.dumps(rules) if rules else None,
    }


def rewrite_metadata(path: str | Path, entries: Mapping[str, str | None], note: str | None = None) -> OnnxDetector:
    """Set each metadata key of ``entries`` to its text (None: remove it), with ``KEY_note`` set to ``note``; a
    key whose value changes without a note loses its old note (it described other values). The file is replaced
    only once the rewritten model loads, so a failure leaves it as it was. Returns the rewritten model's detector.
    """
    try:
        import onnx
    except ImportError:
        raise InputError("rewriting model metadata needs the onnx package (pip install -e '.[dev]')") from None
    path = Path(path)
    model = onnx.load(str(path))
    props = {p.key: p.value for p in model.metadata_props}
    for k, t in entries.items():
        if t is None or (props.get(k) != t and not note):
            props.pop(f"{k}_note", None)
        if t is None:
            props.pop(k, None)
        else:
            props[k] = t
            if note:
                props[f"{k}_note"] = note
    del model.metadata_props[:]
    for k, v in props.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        onnx.save(model, str(tmp))
        shutil.copymode(path, tmp)
        after = OnnxDetector(tmp)  # never replace a working model with one that does not load
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    return after
