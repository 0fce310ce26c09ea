"""docs/protocol.md and app/protocol.py list the same messages with the same fields."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from app.protocol import (
    PROTOCOL_VERSION,
    ROBOT_MESSAGES,
    SERVER_MESSAGES,
    Ack,
    AckStatus,
    Bye,
    ErrorMsg,
    FrameMsg,
    Hello,
    TFEdge,
    TfMsg,
    Welcome,
    encode_depth_blob,
    wire_fields,
)
from engine.camera import CameraIntrinsics

PAGE = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
HEADING = re.compile(r"^### `(\w+)`\s*$")
ROW = re.compile(r"^\| `(\w+)` \|")


def documented_fields(text: str) -> dict[str, set[str]]:
    """Each ``### `type``` section's table rows (the first column's field names), up to the next heading."""
    out: dict[str, set[str]] = {}
    current: set[str] | None = None
    for line in text.splitlines():
        heading = HEADING.match(line)
        if heading:
            current = out.setdefault(heading.group(1), set())
        elif line.startswith("#"):
            current = None
        elif current is not None and (row := ROW.match(line)):
            current.add(row.group(1))
    return out


def test_the_page_documents_every_message_and_nothing_else() -> None:
    documented = documented_fields(PAGE.read_text(encoding="utf-8"))
    messages = {**ROBOT_MESSAGES, **SERVER_MESSAGES}
    assert set(documented) == set(messages)


@pytest.mark.parametrize("kind", [*ROBOT_MESSAGES, *SERVER_MESSAGES])
def test_each_messages_documented_fields_are_its_dataclass_fields(kind: str) -> None:
    documented = documented_fields(PAGE.read_text(encoding="utf-8"))[kind]
    cls = {**ROBOT_MESSAGES, **SERVER_MESSAGES}[kind]
    fields = set(wire_fields(cls))
    assert fields - documented == set(), f"{kind}: fields of {cls.__name__} missing from docs/protocol.md"
    assert documented - fields == set(), f"{kind}: docs/protocol.md documents fields {cls.__name__} lacks"


def test_the_check_sees_a_field_one_side_lacks() -> None:
    page = "### `bye`\n\n| field | type | meaning |\n| --- | --- | --- |\n| `reason` | str | why |\n\n## Next\n| `x` |"
    assert documented_fields(page) == {"bye": {"reason"}}
    assert set(wire_fields(Bye)) != documented_fields(page)["bye"]


def _samples() -> list[object]:
    K = CameraIntrinsics.from_fov(64, 48, 1.0)
    edge = TFEdge("odom", "base_link", 5, np.eye(4))
    depth = encode_depth_blob(np.zeros((48, 64), np.uint16), "raw")
    detection = {"class": "bench", "score": 0.5, "box": [0.0, 0.0, 1.0, 1.0], "rle": [3072]}
    return [
        Hello("floor", K, "camera_optical", "base_link", "map", np.eye(4), "16UC1", "test", 7),
        FrameMsg(3, 9, depth, {"format": "png", "data": b"x"}, [edge.to_json()], np.eye(4), [detection]),  # type: ignore[list-item]
        TfMsg([edge]),
        Bye(),
        Welcome(1, 2, -1, False, 8, "edge"),
        Ack(4, AckStatus.ACCEPTED, "", [], 0, {}, [], 1.5),
        ErrorMsg("bad_tf", "tf must be a list of edges", 4),
    ]


@pytest.mark.parametrize("message", _samples(), ids=lambda m: type(m).__name__)
def test_a_full_messages_keys_are_its_fields(message: object) -> None:
    msg = message.to_json()  # type: ignore[attr-defined]
    assert (msg["type"], msg["v"]) == (type(message).TYPE, PROTOCOL_VERSION)  # type: ignore[attr-defined]
    assert set(msg) - {"type", "v"} == set(wire_fields(type(message)))


def test_replies_read_back_as_they_were_sent() -> None:
    for reply in _samples()[4:]:
        assert type(reply).from_json(reply.to_json()) == reply  # type: ignore[attr-defined]
    assert Ack.from_json(Ack.dropped(3).to_json()) == Ack(3, AckStatus.DROPPED, "queue_full")
