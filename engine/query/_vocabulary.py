"""The words operators use for the landmark classes: data, extendable per deployment.

:data:`DEFAULT_SYNONYMS` maps each class of :data:`engine.classes.CLASSES` to the phrases that name it
(singular; plurals are derived). A deployment adds its own words with ``Vocabulary(extra={...})``
(for example ``{"rubbish_bin": ["wheelie bin"], "door": ["portal"]}``); a phrase may name one class only.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from engine.classes import CLASSES
from engine.errors import InputError
from engine.query._fuzzy import edit_distance, typo_budget

DEFAULT_SYNONYMS: dict[str, tuple[str, ...]] = {
    "door": (
        "door", "doorway", "exit", "entrance", "entry", "exit door", "fire door", "emergency exit",
        "lift door", "elevator door", "fire exit",
    ),
    "rubbish_bin": (
        "rubbish bin", "bin", "trash can", "trash bin", "trashcan", "garbage bin", "garbage can", "waste bin",
        "waste basket", "wastebasket", "litter bin", "dustbin", "recycling bin", "rubbish", "trash", "garbage",
    ),
    "bench": ("bench", "seat", "seating", "bench seat"),
    "fire_extinguisher": ("fire extinguisher", "extinguisher"),
    "fire_hydrant": (
        "fire hydrant", "hydrant", "hose reel", "fire hose", "fire hose reel", "fire hose cabinet", "hose cabinet",
        "hydrant cabinet", "fire hydrant cabinet",
    ),
    "evacuation_box": (
        "evacuation box", "evacuation equipment box", "evacuation equipment", "evacuation kit", "emergency kit",
        "emergency box", "emergency equipment", "emergency equipment box", "escape kit",
    ),
}  # fmt: skip

# Words that name "any landmark" (``all landmarks``, ``how many objects``).
ANY_CLASS_WORDS = ("landmark", "landmarks", "object", "objects", "thing", "things", "item", "items")

_UNCOUNTABLE = frozenset({"equipment", "rubbish", "trash", "garbage", "seating"})


def plural(word: str) -> str:
    """English plural of one word (enough for the vocabulary's nouns)."""
    if word in _UNCOUNTABLE:
        return word
    if word.endswith(("s", "x", "ch", "sh", "z")):
        return word + "es"
    if word.endswith("y") and len(word) > 1 and word[-2] not in "aeiou":
        return word[:-1] + "ies"
    return word + "s"


def _norm_phrase(phrase: str) -> str:
    return " ".join(phrase.lower().replace("_", " ").replace("-", " ").split())


@dataclass(frozen=True)
class PhraseMatch:
    """A class phrase found in the words: ``class_name`` and whether it was written as a plural."""

    class_name: str
    plural: bool


class Vocabulary:
    """Phrases (normalised, space-separated) -> class, with derived plurals and run-together forms."""

    def __init__(
        self,
        synonyms: Mapping[str, Iterable[str]] | None = None,
        extra: Mapping[str, Iterable[str]] | None = None,
        classes: Iterable[str] = CLASSES,
    ) -> None:
        self.classes: tuple[str, ...] = tuple(classes)
        base = DEFAULT_SYNONYMS if synonyms is None else synonyms
        self.synonyms: dict[str, tuple[str, ...]] = {}
        for source in (base, extra or {}):
            for cls, phrases in source.items():
                if cls not in self.classes:
                    raise InputError(f"vocabulary names class {cls!r}; known classes: {', '.join(self.classes)}")
                self.synonyms[cls] = (*self.synonyms.get(cls, ()), *phrases)
        self.phrases: dict[str, PhraseMatch] = {}
        for cls in self.classes:
            for phrase in (cls, *self.synonyms.get(cls, ())):
                words = _norm_phrase(phrase).split()
                if not words:
                    continue
                plural_words = [*words[:-1], plural(words[-1])]
                for form, is_plural in ((words, False), (plural_words, True)):
                    for key in (" ".join(form), "".join(form)):
                        self._add(key, PhraseMatch(cls, is_plural and form != words))
        self.max_words = max(len(p.split()) for p in self.phrases)
        self.words: frozenset[str] = frozenset(w for p in self.phrases for w in p.split())

    def _add(self, key: str, match: PhraseMatch) -> None:
        old = self.phrases.get(key)
        if old is not None and old.class_name != match.class_name:
            raise InputError(f"phrase {key!r} names both {old.class_name} and {match.class_name}")
        if old is None or (old.plural and not match.plural):
            self.phrases[key] = match

    def lookup(self, words: Iterable[str]) -> PhraseMatch | None:
        """The class an exact phrase names, or None."""
        return self.phrases.get(" ".join(words))

    def suggestions(self, words: str, n: int = 3) -> list[str]:
        """Up to ``n`` classes whose phrases are closest to ``words`` by edit distance (normalised)."""
        target = _norm_phrase(words)
        if not target:
            return []
        best: dict[str, float] = {}
        for phrase, m in self.phrases.items():
            candidates = [phrase, *phrase.split()]
            score = min(edit_distance(target, c) / max(len(target), len(c)) for c in candidates)
            for w in target.split():
                score = min(score, *(edit_distance(w, c) / max(len(w), len(c)) for c in candidates))
            best[m.class_name] = min(best.get(m.class_name, 1.0), score)
        ranked = sorted((s, c) for c, s in best.items() if s <= 0.4)
        return [c for _, c in ranked[:n]]


def correct_word(word: str, lexicon: Iterable[str]) -> str | None:
    """The lexicon word nearest to ``word`` within its typo budget (:func:`typo_budget`), else None."""
    budget = typo_budget(word)
    if budget == 0:
        return None
    best_d, best = budget + 1, []
    for cand in lexicon:
        if abs(len(cand) - len(word)) > budget or (cand[0] != word[0] and budget < 2):
            continue
        d = edit_distance(word, cand, budget)
        if d < best_d:
            best_d, best = d, [cand]
        elif d == best_d:
            best.append(cand)
    if best_d > budget:
        return None
    # ties ("benchs": bench / benches) go to the closest length, then the alphabetically first
    return min(best, key=lambda c: (abs(len(c) - len(word)), c))
