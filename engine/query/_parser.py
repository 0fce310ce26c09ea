"""Plain words -> :class:`ParsedQuery` (pure: no map, no landmarks, no I/O).

Understood (case, punctuation and small typos do not matter):

- nearest: "nearest fire extinguisher", "closest trash can to robot 2", "take me to a bench", "3 nearest doors"
- where: "where is the evacuation box", "where are the benches"
- list: "all doors", "benches on this floor", "list landmarks"
- count: "how many fire hydrants", "count the bins"
- relative: "the bin next to the bench", "extinguisher near door 12" (a class, then a relation word, then a
  class with or without a landmark id)
- by id: "go to landmark 42", "door 12"

A robot is named as "robot 2" / "robot r1" anywhere ("from robot r1", "to robot 2"): its pose is the start.
"""

from __future__ import annotations

import enum
import itertools
import re
from dataclasses import dataclass, field
from typing import Any

from engine.query._errors import UnknownClassError
from engine.query._vocabulary import ANY_CLASS_WORDS, PhraseMatch, Vocabulary, correct_word


class Intent(enum.StrEnum):
    NEAREST = "nearest"
    WHERE = "where"
    LIST = "list"
    COUNT = "count"
    RELATIVE = "relative"
    BY_ID = "by_id"


class ReferenceKind(enum.StrEnum):
    ROBOT = "robot"
    """Distances are measured from this robot's pose."""
    LANDMARK = "landmark"
    """One landmark by id (``go to landmark 42``, ``near door 12``)."""
    CLASS = "class"
    """Any landmark of a class (``the bin next to the bench``)."""


@dataclass(frozen=True)
class Reference:
    """What the query is relative to: a robot, a landmark id (maybe with its class), or a class."""

    kind: ReferenceKind
    robot_id: str | None = None
    landmark_id: int | None = None
    class_name: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind.value,
            "robot_id": self.robot_id,
            "landmark_id": self.landmark_id,
            "class": self.class_name,
        }


@dataclass(frozen=True)
class ParsedQuery:
    """How the words were understood.

    ``class_name`` is a class of the vocabulary, or None for "any landmark" (``all landmarks``,
    ``go to landmark 42``). ``count`` is how many results were asked for (``3 nearest doors`` -> 3,
    a singular nearest -> 1, None = all). ``reference`` is what the query is relative to (for
    ``relative`` and ``by_id`` a landmark or class, otherwise the robot if one is named); ``robot_id``
    is the robot whose pose is the start, when the words name one. ``corrections`` lists the typo fixes
    made (``("extingusher", "extinguisher")``).
    """

    text: str
    intent: Intent
    class_name: str | None
    count: int | None
    reference: Reference | None = None
    robot_id: str | None = None
    plural: bool = False
    corrections: tuple[tuple[str, str], ...] = field(default=())

    def to_dict(self) -> dict[str, Any]:
        return {
            "text": self.text,
            "intent": self.intent.value,
            "class": self.class_name,
            "count": self.count,
            "reference": None if self.reference is None else self.reference.to_dict(),
            "robot_id": self.robot_id,
            "plural": self.plural,
            "corrections": [list(c) for c in self.corrections],
        }


NUMBER_WORDS = {
    "one": 1, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8, "nine": 9, "ten": 10,
}  # fmt: skip
NEAREST_WORDS = frozenset({
    "nearest", "closest", "nearer", "closer", "go", "goto", "take", "bring", "navigate", "drive", "head", "guide",
    "lead", "route", "path", "way", "get", "find", "reach",
})  # fmt: skip
LIST_WORDS = frozenset({"all", "list", "every", "each", "show", "display", "which"})
WHERE_WORDS = frozenset({"where", "locate", "whereabouts"})
RELATION_WORDS = frozenset({
    "near", "nearby", "beside", "besides", "by", "next", "close", "closest", "nearest", "adjacent", "around",
    "opposite", "front", "alongside", "neighbouring", "neighboring",
})  # fmt: skip
FILLER_WORDS = frozenset({
    "me", "us", "to", "from", "for", "of", "the", "a", "an", "any", "is", "are", "there", "here", "on", "in", "at",
    "this", "that", "floor", "level", "building", "please", "and", "with", "i", "my", "you", "can", "could", "would",
    "s", "top", "first", "how", "many", "count", "number", "what", "id", "robot", "robots", "it", "its", "our",
    "need", "want", "give", "tell", "one", "ones", "do", "we", "have", "left", "current", "currently", "position",
    "pose", "map", "im", "am", "be", "should", "now", "then", "so", "just", "some", "them", "those", "these",
})  # fmt: skip
FUNCTION_WORDS = NEAREST_WORDS | LIST_WORDS | WHERE_WORDS | RELATION_WORDS | FILLER_WORDS | frozenset(NUMBER_WORDS)

_NOT_CONTENT = FUNCTION_WORDS | frozenset(ANY_CLASS_WORDS)
_PUNCT = re.compile(r"[^a-z0-9]+")


def normalise(text: str) -> list[str]:
    """Lower-case words and numbers; punctuation, '#' and underscores are separators."""
    return [t for t in _PUNCT.split(text.lower().replace("'s ", " ")) if t]


@dataclass
class _Span:
    start: int
    end: int
    match: PhraseMatch | None  # None: "landmark(s)" / "object(s)": any class
    landmark_id: int | None = None


def _number(tok: str) -> int | None:
    if tok.isdigit():
        return int(tok)
    return NUMBER_WORDS.get(tok)


class QueryParser:
    """Parses plain words with a :class:`Vocabulary` (the default one unless given)."""

    def __init__(self, vocabulary: Vocabulary | None = None) -> None:
        self.vocabulary = vocabulary or Vocabulary()
        self._lexicon = sorted(self.vocabulary.words | FUNCTION_WORDS | frozenset(ANY_CLASS_WORDS))
        self._known = frozenset(self._lexicon)

    def parse(self, text: str) -> ParsedQuery:
        """The structured reading of ``text``; raises :class:`UnknownClassError` when no class is named."""
        tokens = normalise(text)
        consumed = [False] * len(tokens)
        robot_id = self._robot(tokens, consumed)
        corrections = self._correct(tokens, consumed)
        spans = self._spans(tokens, consumed)
        for s in spans:
            if s.end < len(tokens) and not consumed[s.end] and tokens[s.end].isdigit():
                s.landmark_id = int(tokens[s.end])
                consumed[s.end] = True
                s.end += 1
        for i, tok in enumerate(tokens[:-1]):  # "id 42", "number 42" without a class word
            if tok in ("id", "number") and not consumed[i + 1] and tokens[i + 1].isdigit():
                spans.append(_Span(i, i + 2, None, int(tokens[i + 1])))
                consumed[i] = consumed[i + 1] = True
        spans.sort(key=lambda s: s.start)
        words = set(tokens)
        intent = self._intent(tokens, words, spans)
        reference: Reference | None = None
        target = spans[0] if spans else None
        if len(spans) >= 2 and self._related(tokens, spans[0], spans[1]):
            ref = spans[1]
            ref_class = None if ref.match is None else ref.match.class_name
            if ref.landmark_id is not None:
                reference = Reference(ReferenceKind.LANDMARK, landmark_id=ref.landmark_id, class_name=ref_class)
            elif ref_class is not None:
                reference = Reference(ReferenceKind.CLASS, class_name=ref_class)
            if reference is not None and intent in (Intent.NEAREST, Intent.BY_ID):
                intent = Intent.RELATIVE
        if intent is Intent.BY_ID:
            target = next(s for s in spans if s.landmark_id is not None)
            reference = Reference(
                ReferenceKind.LANDMARK,
                landmark_id=target.landmark_id,
                class_name=None if target.match is None else target.match.class_name,
            )
        if target is None:
            content = [t for i, t in enumerate(tokens) if not consumed[i] and t not in _NOT_CONTENT and not t.isdigit()]
            if intent in (Intent.LIST, Intent.COUNT) and not content:
                target = _Span(0, 0, None)
            else:
                phrase = " ".join(content)
                raise UnknownClassError(
                    text, phrase, self.vocabulary.classes, self.vocabulary.suggestions(phrase) if phrase else []
                )
        class_name = None if target.match is None else target.match.class_name
        plural = bool(target.match and target.match.plural) or (
            target.match is None and target.start < len(tokens) and tokens[target.start].endswith("s")
        )
        if reference is None and robot_id is not None:
            reference = Reference(ReferenceKind.ROBOT, robot_id=robot_id)
        return ParsedQuery(
            text=text,
            intent=intent,
            class_name=class_name,
            count=self._count(tokens, consumed, spans, intent, plural),
            reference=reference,
            robot_id=robot_id,
            plural=plural,
            corrections=tuple(corrections),
        )

    # ------------------------------------------------------------------ steps
    def _robot(self, tokens: list[str], consumed: list[bool]) -> str | None:
        for i, tok in enumerate(tokens[:-1]):
            nxt = tokens[i + 1]
            if tok in ("robot", "robots") and (nxt not in FUNCTION_WORDS or nxt.isdigit()):
                consumed[i] = consumed[i + 1] = True
                return nxt
        return None

    def _correct(self, tokens: list[str], consumed: list[bool]) -> list[tuple[str, str]]:
        fixes = []
        for i, tok in enumerate(tokens):
            if consumed[i] or tok in self._known or not tok.isalpha():
                continue
            fixed = correct_word(tok, self._lexicon)
            if fixed is not None:
                fixes.append((tok, fixed))
                tokens[i] = fixed
        return fixes

    def _spans(self, tokens: list[str], consumed: list[bool]) -> list[_Span]:
        spans: list[_Span] = []
        i = 0
        while i < len(tokens):
            found = None
            for n in range(min(self.vocabulary.max_words, len(tokens) - i), 0, -1):
                if any(consumed[i : i + n]):
                    continue
                m = self.vocabulary.lookup(tokens[i : i + n])
                if m is not None:
                    found = _Span(i, i + n, m)
                    break
            if found is None and not consumed[i] and tokens[i] in ANY_CLASS_WORDS:
                found = _Span(i, i + 1, None)
            if found is None:
                i += 1
                continue
            for k in range(found.start, found.end):
                consumed[k] = True
            spans.append(found)
            i = found.end
        return spans

    @staticmethod
    def _related(tokens: list[str], a: _Span, b: _Span) -> bool:
        """Whether span ``b`` is the reference of span ``a``: "bin next to the bench", "nearest bench to door 3"."""
        between = tokens[a.end : b.start]
        if any(t in RELATION_WORDS for t in between):
            return True
        return "to" in between and any(t in ("nearest", "closest", "nearer", "closer") for t in tokens[: a.start])

    @staticmethod
    def _intent(tokens: list[str], words: set[str], spans: list[_Span]) -> Intent:
        pairs = set(itertools.pairwise(tokens))
        if ("how", "many") in pairs or "count" in words or ("number", "of") in pairs:
            return Intent.COUNT
        if words & WHERE_WORDS:
            return Intent.WHERE
        if any(s.landmark_id is not None for s in spans):
            return Intent.BY_ID
        if words & NEAREST_WORDS:
            return Intent.NEAREST
        first = spans[0] if spans else None
        plural = first is not None and (
            (first.match is not None and first.match.plural)
            or (first.match is None and tokens[first.start].endswith("s"))
        )
        if words & LIST_WORDS or plural:
            return Intent.LIST
        return Intent.NEAREST

    @staticmethod
    def _count(tokens: list[str], consumed: list[bool], spans: list[_Span], intent: Intent, plural: bool) -> int | None:
        first = spans[0].start if spans else len(tokens)
        for i in range(first):
            n = _number(tokens[i])
            if n is not None and not consumed[i] and n > 0:
                return n
        if intent in (Intent.NEAREST, Intent.BY_ID) or (intent is Intent.RELATIVE and not plural):
            return 3 if plural and intent is Intent.NEAREST else 1
        return None
