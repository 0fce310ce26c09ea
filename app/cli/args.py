"""Argument types and options shared by the ``semmap`` commands: one parser, and so one rule, per kind of value.

Each type raises ``argparse.ArgumentTypeError`` with what was expected and what came, which argparse turns into
``semmap ...: error: argument --x: ...`` and exit code 2. Nothing here imports more than the standard library
at import time: ``semmap --help`` stays fast.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
"""The repository checkout (``models/`` and ``frontend/`` live beside ``app/``)."""
DEFAULT_FIXTURES = REPO.parent / "shared" / "fixtures"
"""The real data the import commands read by default."""


# ----------------------------------------------------------------------------------------------- shared options
def add_json(p: argparse.ArgumentParser, what: str = "the result") -> None:
    """``--json PATH``: write ``what`` as JSON to PATH; ``-``: to stdout, where it is then the only output (the
    text report goes to stderr; see ``app.cli.output``)."""
    p.add_argument(
        "--json", default=None, metavar="PATH", help=f"write {what} as JSON to PATH (-: to stdout, the text to stderr)"
    )


def add_database_url(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--database-url", default=None,
        help="SQLAlchemy URL (default: semmap.db in the user's data directory; SEMMAP_DATABASE_URL)",
    )  # fmt: skip


def add_server(p: argparse.ArgumentParser) -> None:
    """Where the service listens and what database it uses."""
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; SEMMAP_HOST)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000; SEMMAP_PORT)")
    add_database_url(p)


# ----------------------------------------------------------------------------------------------- images and rates
def resolution(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` of a rendered image: 4:3 (the simulated camera's aspect) and at least 64x48."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    if w < 64 or h < 48 or w * 3 != h * 4:
        raise argparse.ArgumentTypeError(f"resolution must be 4:3 and at least 64x48, got {text!r}")
    return w, h


def rate(text: str) -> float | None:
    """A positive, finite rate, or ``max`` (None: as fast as the receiver acknowledges)."""
    if text == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"rate must be a positive number or 'max', got {text!r}")
    return value


def rate_text(value: float | None) -> str:
    """The command-line form of a :func:`rate` value (to hand it to another command)."""
    return "max" if value is None else repr(value)


def xy(text: str) -> tuple[float, float]:
    """``X,Y`` in map metres."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in map metres, got {text!r}") from None
    return x, y


# ----------------------------------------------------------------------------------------------- numbers and lists
def score(text: str) -> float:
    """One score in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected one score in [0, 1], got {text!r}")
    return value


def _numbers(text: str, ok: Callable[[float], bool], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or not all(ok(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}")
    return values


def positive_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: v > 0, "positive numbers")


def nonneg_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: v >= 0, "numbers >= 0")


def cos_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: -1.0 <= v < 1.0, "cosines in [-1, 1)")


def score_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: 0.0 <= v <= 1.0, "scores in [0, 1]")


def on_off_list(text: str) -> tuple[bool, ...]:
    """``on``, ``off`` or ``on,off``."""
    words = [w.strip().lower() for w in text.split(",") if w.strip()]
    if not words or any(w not in ("on", "off") for w in words) or len(set(words)) != len(words):
        raise argparse.ArgumentTypeError(f"expected on, off or on,off, got {text!r}")
    return tuple(w == "on" for w in words)


def seeds(text: str) -> tuple[int, ...]:
    """Comma-separated building seeds."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one seed")
    return values


def _counts(text: str, lo: int, hi: int) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(not lo <= v <= hi for v in values):
        raise argparse.ArgumentTypeError(f"expected integers from {lo} to {hi}, got {text!r}")
    return values


def robot_counts(text: str) -> tuple[int, ...]:
    return _counts(text, 1, 64)


def frame_steps(text: str) -> tuple[int, ...]:
    return _counts(text, 1, 100)


# ----------------------------------------------------------------------------------------------- registrar rules
def confirm(text: str) -> tuple[int, int]:
    """``N/M``: matched in N of the last M frames."""
    from engine.registration.config import parse_confirm_rule

    try:
        return parse_confirm_rule(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{e} (matched in N of the last M frames)") from None


def confirm_list(text: str) -> tuple[tuple[int, int], ...]:
    return tuple(confirm(v.strip()) for v in text.split(",") if v.strip())


def policy_change(text: str) -> list[tuple[str, str, float]]:
    """``[CLASS.]FIELD=V1,V2,...``: one registrar policy field at each value (``engine.eval.harness``)."""
    from engine.errors import InputError
    from engine.eval.harness import parse_policy_change

    try:
        return parse_policy_change(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
