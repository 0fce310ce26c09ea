"""The product documentation stays short, free of work-period history, and its relative links resolve."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
MODEL_CARD = REPO / "models" / "weights" / "MODEL_CARD.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
MAX_LINES = 250
HISTORY = re.compile(r"\b(session|stage)\s+\d+", re.IGNORECASE)
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


@pytest.mark.parametrize("path", [README, MODEL_CARD], ids=["README", "MODEL_CARD"])
def test_short_and_without_work_periods(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    lines = text.count("\n") + (0 if text.endswith("\n") else 1)
    assert lines <= MAX_LINES, f"{path.name}: {lines} lines, at most {MAX_LINES}"
    hits = [m.group(0) for m in HISTORY.finditer(text)]
    assert not hits, f"{path.name} names work periods: {hits[:5]}"


def test_docs_exist() -> None:
    names = {p.name for p in DOCS}
    assert {"architecture.md", "protocol.md", "evaluation.md", "deployment.md", "ros2.md", "decisions.md"} <= names


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: p.name)
def test_relative_links_point_to_existing_files(path: Path) -> None:
    text = re.sub(r"```.*?```", "", path.read_text(encoding="utf-8"), flags=re.DOTALL)  # code blocks hold no links
    broken = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE) or target.startswith("#"):
            continue  # http(s), mailto, in-page anchors
        file = unquote(target.split("#", 1)[0])
        if not (path.parent / file).exists():
            broken.append(target)
    assert not broken, f"{path.name}: links to missing files {broken}"


def test_the_link_check_sees_links() -> None:
    assert LINK.findall('see [a](docs/a.md) and ![b](img.png "t") and [c](https://x.org)') == [
        "docs/a.md",
        "img.png",
        "https://x.org",
    ]
    assert HISTORY.search("Session 12 measured") and HISTORY.search("STAGE 7") and not HISTORY.search("stage5.json")
