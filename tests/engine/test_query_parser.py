"""The query parser: phrasings, synonyms, plurals, typos, robots, ids, and words it must refuse."""

from __future__ import annotations

import pytest

from engine.classes import CLASSES
from engine.errors import InputError
from engine.query import Intent, QueryParser, ReferenceKind, UnknownClassError, Vocabulary, parse_query

# text, intent, class, count
TABLE = [
    ("nearest fire extinguisher", Intent.NEAREST, "fire_extinguisher", 1),
    ("Nearest FIRE-extinguisher?!", Intent.NEAREST, "fire_extinguisher", 1),
    ("closest trash can to robot 2", Intent.NEAREST, "rubbish_bin", 1),
    ("take me to the nearest garbage bin", Intent.NEAREST, "rubbish_bin", 1),
    ("nearest waste bin", Intent.NEAREST, "rubbish_bin", 1),
    ("closest litter bin", Intent.NEAREST, "rubbish_bin", 1),
    ("closest trashcan", Intent.NEAREST, "rubbish_bin", 1),
    ("nearest hose reel from robot r1", Intent.NEAREST, "fire_hydrant", 1),
    ("closest fire hose cabinet", Intent.NEAREST, "fire_hydrant", 1),
    ("nearest hydrant", Intent.NEAREST, "fire_hydrant", 1),
    ("nearest emergency kit", Intent.NEAREST, "evacuation_box", 1),
    ("closest evacuation equipment box", Intent.NEAREST, "evacuation_box", 1),
    ("extinguisher", Intent.NEAREST, "fire_extinguisher", 1),
    ("take me to an exit", Intent.NEAREST, "door", 1),
    ("nearest doorway", Intent.NEAREST, "door", 1),
    ("find a seat", Intent.NEAREST, "bench", 1),
    ("3 nearest doors", Intent.NEAREST, "door", 3),
    ("three closest seats", Intent.NEAREST, "bench", 3),
    ("closest garbage bins", Intent.NEAREST, "rubbish_bin", 3),
    ("where is the evacuation box", Intent.WHERE, "evacuation_box", None),
    ("Where's the emergency kit?", Intent.WHERE, "evacuation_box", None),
    ("where are the benches", Intent.WHERE, "bench", None),
    ("all doors", Intent.LIST, "door", None),
    ("benches on this floor", Intent.LIST, "bench", None),
    ("show me the fire hydrants", Intent.LIST, "fire_hydrant", None),
    ("list all landmarks", Intent.LIST, None, None),
    ("how many fire hydrants", Intent.COUNT, "fire_hydrant", None),
    ("How many hose reels are there?", Intent.COUNT, "fire_hydrant", None),
    ("count the trash cans", Intent.COUNT, "rubbish_bin", None),
    ("number of evacuation boxes", Intent.COUNT, "evacuation_box", None),
    ("how many landmarks", Intent.COUNT, None, None),
    ("the bin next to the bench", Intent.RELATIVE, "rubbish_bin", 1),
    ("extinguisher near door 12", Intent.RELATIVE, "fire_extinguisher", 1),
    ("the nearest bench to door 3", Intent.RELATIVE, "bench", 1),
    ("hydrant beside the evacuation box", Intent.RELATIVE, "fire_hydrant", 1),
    ("go to landmark 42", Intent.BY_ID, None, 1),
    ("navigate to landmark #42", Intent.BY_ID, None, 1),
    ("go to door 12", Intent.BY_ID, "door", 1),
    # typos
    ("nearst fire extingusher", Intent.NEAREST, "fire_extinguisher", 1),
    ("closest fire extinguiser", Intent.NEAREST, "fire_extinguisher", 1),
    ("nearest evacuaton box", Intent.NEAREST, "evacuation_box", 1),
    ("whre is the hydrnat", Intent.WHERE, "fire_hydrant", None),
    ("closest benchs", Intent.NEAREST, "bench", 1),
    ("all dors", Intent.LIST, "door", None),
    ("closest rubish bin", Intent.NEAREST, "rubbish_bin", 1),
]


@pytest.mark.parametrize(("text", "intent", "class_name", "count"), TABLE)
def test_phrasings_synonyms_plurals_and_typos_parse_to_the_expected_reading(
    text: str, intent: Intent, class_name: str | None, count: int | None
) -> None:
    q = parse_query(text)
    assert (q.intent, q.class_name, q.count) == (intent, class_name, count), q.to_dict()
    d = q.to_dict()
    assert d["intent"] == intent.value and d["class"] == class_name and d["count"] == count and d["text"] == text


def test_every_class_name_itself_and_its_plural_parse() -> None:
    for cls in CLASSES:
        words = cls.replace("_", " ")
        assert parse_query(f"nearest {words}").class_name == cls
        assert parse_query(f"all {words}s" if not words.endswith(("x", "ch")) else f"all {words}es").class_name == cls


def test_robot_references_are_parsed_as_robot_ids() -> None:
    q = parse_query("closest trash can to robot 2")
    assert q.robot_id == "2" and q.reference is not None and q.reference.kind is ReferenceKind.ROBOT
    assert parse_query("nearest bench from robot r1").robot_id == "r1"
    assert parse_query("nearest bench from Robot_R1").robot_id == "r1"
    assert parse_query("nearest bench").robot_id is None


def test_relative_and_id_references_name_the_anchor() -> None:
    q = parse_query("extinguisher near door 12")
    assert q.reference is not None
    assert (q.reference.kind, q.reference.landmark_id, q.reference.class_name) == (ReferenceKind.LANDMARK, 12, "door")
    q = parse_query("the bin next to the bench")
    assert q.reference is not None and (q.reference.kind, q.reference.class_name) == (ReferenceKind.CLASS, "bench")
    q = parse_query("go to landmark 42")
    assert q.reference is not None and (q.reference.kind, q.reference.landmark_id) == (ReferenceKind.LANDMARK, 42)


def test_typo_fixes_are_reported_in_the_parse() -> None:
    q = parse_query("nearst fire extingusher")
    assert ("extingusher", "extinguisher") in q.corrections and ("nearst", "nearest") in q.corrections
    assert parse_query("nearest fire extinguisher").corrections == ()


@pytest.mark.parametrize("text", ["nearest toilet", "where is the printer", "closest chair", "how many sofas"])
def test_unknown_words_get_an_error_listing_the_known_classes(text: str) -> None:
    with pytest.raises(UnknownClassError) as info:
        parse_query(text)
    assert isinstance(info.value, InputError)
    msg = str(info.value)
    for cls in CLASSES:
        assert cls in msg
    assert text.split()[-1] in msg


def test_an_ambiguous_or_misspelled_unknown_word_gets_suggestions() -> None:
    with pytest.raises(UnknownClassError) as info:
        parse_query("nearest fire")
    assert {"fire_extinguisher", "fire_hydrant"} <= set(info.value.suggestions)
    with pytest.raises(UnknownClassError) as info:
        parse_query("nearest extinqxxsheq")  # too far for a silent fix, close enough to suggest
    assert info.value.suggestions[:1] == ("fire_extinguisher",)


def test_no_class_at_all_is_an_error_for_nearest() -> None:
    with pytest.raises(UnknownClassError, match="no landmark class named"):
        parse_query("nearest")


def test_short_words_are_not_silently_corrected_into_classes() -> None:
    with pytest.raises(UnknownClassError):
        parse_query("nearest pin")  # 'bin' is one edit away, but three letters leave no room for typos


def test_the_vocabulary_extends_per_deployment() -> None:
    with pytest.raises(UnknownClassError):
        parse_query("nearest skip")  # not a word of the default vocabulary
    parser = QueryParser(Vocabulary(extra={"rubbish_bin": ["wheelie bin", "skip"], "door": ["portal"]}))
    assert parser.parse("nearest skip").class_name == "rubbish_bin"
    assert parser.parse("all portals").class_name == "door"
    assert parser.parse("all portals").intent is Intent.LIST
    with pytest.raises(InputError, match="known classes"):
        Vocabulary(extra={"sofa": ["couch"]})
    with pytest.raises(InputError, match="names both"):
        Vocabulary(extra={"door": ["bench"]})
