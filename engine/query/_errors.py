"""Errors of the query layer: all are :class:`engine.errors.InputError` (the caller's input is wrong)."""

from __future__ import annotations

from collections.abc import Sequence

from engine.errors import InputError


class QueryError(InputError):
    """A query cannot be answered as asked (base of the query errors)."""


class UnknownClassError(QueryError):
    """The words name no known landmark class; ``known`` and ``suggestions`` list what would work."""

    def __init__(self, text: str, words: str, known: Sequence[str], suggestions: Sequence[str]) -> None:
        hint = f" (did you mean {' or '.join(suggestions)}?)" if suggestions else ""
        what = f"{words!r} is not a landmark class" if words else "no landmark class named"
        super().__init__(f"in {text!r}: {what}{hint}; known classes: {', '.join(known)}")
        self.text = text
        self.words = words
        self.known = tuple(known)
        self.suggestions = tuple(suggestions)


class UnknownLandmarkError(QueryError, LookupError):
    """A landmark id named in the query is not among the landmarks given."""


class UnknownRobotError(QueryError, LookupError):
    """A robot named in the query (or by the caller) has no known pose."""


class StartError(QueryError):
    """The start position is outside the map, inside an obstacle, or in unknown space."""


__all__ = ["QueryError", "StartError", "UnknownClassError", "UnknownLandmarkError", "UnknownRobotError"]
