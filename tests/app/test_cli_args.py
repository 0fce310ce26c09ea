"""The command line's shared argument types and its one meaning of ``--json``."""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import pytest

from app.cli import args as types
from app.cli import main


@pytest.mark.parametrize(("text", "size"), [("320x240", (320, 240)), ("64X48", (64, 48)), ("640x480", (640, 480))])
def test_a_resolution_is_width_by_height(text: str, size: tuple[int, int]) -> None:
    assert types.resolution(text) == size


@pytest.mark.parametrize(
    ("text", "message"),
    [("300x300", "4:3"), ("32x24", "at least 64x48"), ("0x0", "4:3"), ("640", "WIDTHxHEIGHT"), ("axb", "WIDTHxHEIGHT"),
     ("640x480x3", "WIDTHxHEIGHT")],
)  # fmt: skip
def test_a_resolution_that_is_not_4_to_3_or_too_small_is_refused(text: str, message: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError, match=message):
        types.resolution(text)


def test_a_rate_is_a_positive_finite_number_or_max() -> None:
    assert types.rate("max") is None
    assert types.rate("10") == 10.0 and types.rate("0.5") == 0.5
    for bad in ("0", "-1", "inf", "nan", "fast", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="positive number or 'max'"):
            types.rate(bad)
    assert types.rate_text(None) == "max" and types.rate(types.rate_text(2.5)) == 2.5


def test_every_rate_and_resolution_option_uses_the_one_rule(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, message in [
        (["robot", "sim", "--url", "ws://x", "--resolution", "300x300"], "4:3"),
        (["sim", "record", "--out", "x", "--resolution", "100x100"], "4:3"),
        (["sim", "dataset", "--out", "x", "--images", "1", "--resolution", "32x24"], "at least 64x48"),
        (["eval", "--resolution", "300x300"], "4:3"),
        (["robot", "sim", "--url", "ws://x", "--rate", "0"], "positive number or 'max'"),
        (["demo", "--rate", "inf"], "positive number or 'max'"),
        (["replay", "bag", "--rate", "-2"], "positive number or 'max'"),
    ]:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err, argv


def test_list_types_say_what_they_expected() -> None:
    assert types.score_list("0.3,0.7") == (0.3, 0.7)
    assert types.seeds("1, 2,3") == (1, 2, 3)
    assert types.robot_counts("1,2,4") == (1, 2, 4)
    assert types.on_off_list("off,on") == (False, True)
    assert types.confirm("5/8") == (5, 8)
    assert types.xy("1.5,-2") == (1.5, -2.0)
    for parse, text, message in [
        (types.score_list, "0.3,1.5", "scores in [0, 1]"),
        (types.positive_list, "0.3,-1", "positive numbers"),
        (types.cos_list, "1", "cosines in [-1, 1)"),
        (types.seeds, "1,x", "comma-separated integers"),
        (types.robot_counts, "0", "from 1 to 64"),
        (types.on_off_list, "on,on", "on, off or on,off"),
        (types.confirm, "6/5", "1 <= N <= M"),
        (types.score, "nan", "one score in [0, 1]"),
        (types.xy, "1", "X,Y"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(message)):
            parse(text)
    assert math.isclose(types.score("1"), 1.0)


def test_json_dash_puts_only_the_json_on_stdout(fixtures: Path, capsys: pytest.CaptureFixture[str]) -> None:
    yaml = str(fixtures / "paper-map1" / "map.yaml")
    assert main(["map", "info", yaml, "--json", "-"]) == 0
    out, err = capsys.readouterr()
    info = json.loads(out)
    assert info["width"] > 0 and set(info["cells"]) == {"free", "occupied", "unknown"}
    assert "cells @" in err  # the text report, moved out of the JSON's way
    assert main(["map", "info", yaml]) == 0
    out, err = capsys.readouterr()
    assert "cells @" in out and not err


def test_json_path_writes_the_same_report_and_says_where(
    fixtures: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    yaml = str(fixtures / "paper-map1" / "map.yaml")
    path = tmp_path / "new" / "info.json"
    assert main(["map", "info", yaml, "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"wrote {path}" in out and "cells @" in out
    assert main(["map", "info", yaml, "--json", "-"]) == 0
    assert json.loads(path.read_text()) == json.loads(capsys.readouterr().out)


def test_json_is_an_option_with_a_value_everywhere() -> None:
    """No command takes a bare ``--json``: each takes PATH (or -)."""
    from app.cli import build_parser

    def walk(p: argparse.ArgumentParser, name: str) -> list[tuple[str, argparse.Action]]:
        found = [(name, a) for a in p._actions if "--json" in a.option_strings]
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub_name, sub in a.choices.items():
                    found += walk(sub, f"{name} {sub_name}")
        return found

    options = walk(build_parser(), "semmap")
    assert len(options) >= 10
    for name, action in options:
        assert action.nargs is None and action.const is None and action.metavar == "PATH", name
