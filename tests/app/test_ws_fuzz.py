"""Websocket fuzz: a second robot ("fuzzer") sends several hundred mutated messages while a good robot
streams the recorded patrol (the real RobotClient, at 15 Hz) to a real ``semmap serve``; the server answers
every message, stays up and small, and the good robot's map is what a solo run makes.

What the fuzzer sends (one fixed seed, so a failure replays; about 900 messages on some 50 connections):
every field of hello and of frame with every wrong value of ZOO (two shuffled decks, sent in full), and
valid messages built from the recorded patrol's own frames and hello, then mutated (2**64 - 1,
2**63 and -2**63 (msgpack has no 2**64; it goes as the float 2.0**64), negative sizes, NaN and Inf in
intrinsics, TF, poses and polygons, empty and oversized lists, out-of-order and duplicate seqs, TF edges
closing a cycle or giving a frame a second parent, unknown message types, random and truncated bytes,
32FC1 depth with NaN / Inf / negative metres), text frames, one message over the size limit, and once,
mid-stream, a REST DELETE of the fuzzer's own map (a second import of the building: the good robot's
map is never touched).

What "answered" means here, from app/protocol.py and app/api/stream.py:

* ``hello`` before the session is open: one ``welcome`` or one ``error``; the connection stays open
  (a bad hello is an error reply, not a close). Any other message before it: one ``hello_required``
  error carrying the message's own ``seq``.
* a ``frame`` whose ``seq`` is an integer in [0, 2^53): exactly one ``ack`` for that seq (accepted,
  dropped, rejected or duplicate), possibly after one ``error`` for the same seq (then the ack is
  ``rejected``). An integer seq >= 2^53: one error and one rejected ack for it. A negative one: one error
  (it is "not above the last mapped", so no ack). Any other seq: one error with ``seq`` nil.
* ``tf``: an ``error`` when refused, nothing when taken; the fuzzer follows every tf message whose fate it
  cannot know (a valid edge may meet an edge an earlier mutant added) with a marker message of an unknown
  type, so that the in-order replies say which it was.
* every other message (unknown type, hello again, junk bytes): one ``error`` with ``seq`` nil.
* the server closes a connection only for a text message (1003), a message over the size limit (1009,
  refused before it is read), a bad key (4401/4403, not used here), or after ``bye`` (1000). A close at
  any other point fails the test; the fuzzer reconnects after the ones it provokes and goes on.

The replies that carry no integer seq come from the server's receive loop, in message order, so they
are checked in order (with their error codes); the ones with an integer seq are counted per seq. Before
a connection ends, the fuzzer waits (generous timeout, no sleeps) until every expected reply is in (a
frame still waiting for TF when its connection goes is left unanswered by design, for the robot to
resend); then nothing more may arrive. A mutated hello the server takes (an odd client string, say) is
followed by bye and a new connection. The server's peak RSS may grow by at most 150 MB, its log has no Traceback and
no internal_error, and the good robot's landmarks equal the offline engine's on the same messages.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import math
import random
import threading
import time
import urllib.request
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import websockets
import zstandard

from app.client import ClientError, RobotClient, rest, stream_frames
from app.protocol import (
    MAX_SEQ,
    ProtocolError,
    encode_color_blob,
    encode_depth_blob,
    pack,
    parse_tf_edges,
    tf_fields,
    unpack,
)
from app.simrobot import ensure_map
from tests.app.helpers import messages, offline_landmarks

pytestmark = pytest.mark.slow

SEED = 20240917
EPISODES = 14
"""Connections the fuzzer opens (one more after the map deletion)."""
DELETE_IN = 4
"""The episode in which the fuzzer's map is deleted (refused mid-stream, done after it)."""
FUZZ_MAP = "fuzz-floor"
MAX_MESSAGE_MB = 8
ANSWER_TIMEOUT_S = 90.0
GOOD_RATE_HZ = 15.0
"""The good robot streams at a camera's rate, so that the fuzz runs while it streams."""
RSS_GROWTH_MB = 150.0

NAN, INF = math.nan, math.inf
ZOO: list[Any] = [
    None, True, False, 0, -1, 2**64 - 1, 2**63, -(2**63), 2.0**64, 1.5, NAN, INF, -INF, "", "x" * 300,
    "\u2603\x00", b"", b"\x00\xff", [], [1, 2, 3], [None], [b"\x00"], [NAN, INF], {}, {"a": 1}, {1: 2, "k": 3},
    {b"k": b"v"}, [[[]]], [[1, 2], [3]],
]  # fmt: skip
"""Wrong values for any field: every msgpack type, huge and negative ints, NaN/Inf, nested odd shapes."""
ZOO_SMALL: list[Any] = [None, True, 2**64 - 1, -(2**63), NAN, b"\x00\xff", [b"\x00"], {1: 2, "k": 3}, {b"k": 1}, ""]
"""A few of them, for the fields whose every wrong value takes the same path."""


FRAME_FIELDS = {"seq": ZOO, "stamp_ns": ZOO, "tf": ZOO, "T_map_camera": ZOO, "detections": ZOO,
                "depth": ZOO_SMALL, "color": ZOO_SMALL, "type": ZOO_SMALL, "v": ZOO_SMALL}  # fmt: skip
MUTANT_KINDS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 5, 7)
"""Frame mutation kinds in turn (see Fuzzer.mutate_frame): TF (5) and detections (7) twice."""
HELLO_FULL_ZOO = ("map", "camera_info", "T_base_camera", "session_id")
"""hello fields that get every value of ZOO; the others get ZOO_SMALL"""


def stream_at(url: str, hello: dict[str, Any], frames: list[dict[str, Any]], rate_hz: float) -> Any:
    """tests.app.helpers.stream at a camera's rate (the map is there already): the real client, window 4."""

    async def go() -> Any:
        async with RobotClient(url, "good", hello) as client:
            return await stream_frames(client, frames, rate_hz=rate_hz, window=4)

    return asyncio.run(go())


def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM in /proc/PID/status")


def _is_int(v: Any) -> bool:
    return type(v) is int


# ------------------------------------------------------------------ expected replies
WELCOME_OR_ERROR = "welcome|error"


@dataclass
class Expect:
    """The replies one message must get (see the module docstring)."""

    ordered: list[tuple[str, str | None]] = field(default_factory=list)
    """seq-less replies in order: ("one", code), ("maybe_tf", None), ("marker", name)"""
    int_errors: list[int] = field(default_factory=list)
    acks: list[int] = field(default_factory=list)
    optional_errors: list[int] = field(default_factory=list)
    closes: int | None = None
    """the close code this message makes the server close with"""


def predict(data: bytes, stream_open: bool, structural_bad_tf: bool = False) -> Expect:
    """What the server must answer to these bytes (by the rules of the module docstring)."""
    try:
        msg = unpack(data)
    except ProtocolError as exc:
        if exc.seq is None:
            return Expect(ordered=[("one", exc.code)])
        assert not (stream_open and 0 <= exc.seq < MAX_SEQ), "the generator must not make a bad-version frame"
        return Expect(int_errors=[exc.seq])
    kind = msg["type"]
    if not stream_open:
        if kind == "hello":
            return Expect(ordered=[("one", WELCOME_OR_ERROR)])
        raw = msg.get("seq")
        return Expect(int_errors=[raw]) if _is_int(raw) else Expect(ordered=[("one", "hello_required")])
    if kind == "hello":
        return Expect(ordered=[("one", "hello_again")])
    if kind == "frame":
        s = msg.get("seq")
        if _is_int(s) and 0 <= s < MAX_SEQ:
            return Expect(acks=[s], optional_errors=[s])
        if _is_int(s) and s >= MAX_SEQ:
            return Expect(int_errors=[s], acks=[s])
        if _is_int(s):
            return Expect(int_errors=[s])
        return Expect(ordered=[("one", "bad_frame")])
    if kind == "tf":
        try:
            parse_tf_edges(msg.get("edges"))
        except ProtocolError as exc:
            return Expect(ordered=[("one", exc.code)])
        return Expect(ordered=[("one", "bad_tf")] if structural_bad_tf else [("maybe_tf", None)])
    if kind == "bye":
        return Expect(closes=1000)
    return Expect(ordered=[("one", "unknown_type")])


class Conn:
    """One fuzzer connection: what it sent and was answered, checked against the expectations."""

    def __init__(self, url: str, tally: Counter[str], during: Callable[[], bool]) -> None:
        self.url = url
        self.tally = tally
        self.during = during
        """whether the good robot is streaming now"""
        self.ordered: list[tuple[str, str | None, str]] = []  # (rule, code/name, what was sent)
        self.int_errors: Counter[int] = Counter()
        self.acks: Counter[int] = Counter()
        self.optional_errors: Counter[int] = Counter()
        self.got_ordered: list[dict[str, Any]] = []
        self.got_acks: Counter[int] = Counter()
        self.got_rejected: Counter[int] = Counter()
        self.got_int_errors: Counter[int] = Counter()
        self.welcome: dict[str, Any] | None = None
        self.expected_close: int | None = None
        self.close_code: int | None = None
        self.changed = asyncio.Event()
        self.ws: Any = None
        self.task: asyncio.Task[None] | None = None
        self.markers = 0
        self.sent = 0
        self.failure: BaseException | None = None

    async def open(self) -> Conn:
        self.ws = await websockets.connect(self.url, max_size=None, compression=None, open_timeout=30)
        self.task = asyncio.create_task(self._receive())
        return self

    async def _receive(self) -> None:
        try:
            async for raw in self.ws:
                if not isinstance(raw, bytes):
                    raise AssertionError(f"the server sent a text message: {raw!r}")
                msg = unpack(raw)
                self.tally[f"reply {msg['type']}"] += 1
                if msg["type"] == "error":
                    self.tally[f"error {msg.get('code')}"] += 1
                if msg["type"] == "ack":
                    self.tally[f"ack {msg.get('status')}"] += 1
                seq = msg.get("seq")
                if msg["type"] == "ack":
                    assert _is_int(seq), msg
                    self.got_acks[seq] += 1
                    if msg.get("status") == "rejected":
                        self.got_rejected[seq] += 1
                elif _is_int(seq):
                    assert msg["type"] == "error", msg
                    self.got_int_errors[seq] += 1
                else:
                    self.got_ordered.append(msg)
                    if msg["type"] == "welcome":
                        self.welcome = msg
                self.changed.set()
        except websockets.ConnectionClosed:
            pass
        except BaseException as exc:  # reported by the fuzzer's next check
            self.failure = exc
        finally:
            self.close_code = self.ws.close_code
            self.changed.set()

    @property
    def closed(self) -> bool:
        return self.task is not None and self.task.done()

    @property
    def stream_open(self) -> bool:
        return self.welcome is not None

    def _match_ordered(self) -> tuple[bool, int]:
        """(all ordered replies in, how many were consumed); raises AssertionError on a wrong one."""
        got, j = self.got_ordered, 0
        for i, (rule, code, what) in enumerate(self.ordered):
            if rule == "maybe_tf":
                if j >= len(got):
                    return False, j
                marker = self.ordered[i + 1][1]
                if f"'{marker}'" in str(got[j].get("message")):
                    continue  # the tf was taken: no reply
                assert got[j].get("code") == "bad_tf", f"reply {got[j]} to {what}"
                j += 1
                continue
            if j >= len(got):
                return False, j
            reply = got[j]
            j += 1
            if rule == "marker":
                assert reply.get("code") == "unknown_type" and f"'{code}'" in reply.get("message", ""), (
                    f"reply {reply} to marker {code}"
                )
            elif code == WELCOME_OR_ERROR:
                assert reply["type"] in ("welcome", "error"), f"reply {reply} to {what}"
            else:
                assert reply["type"] == "error" and reply.get("code") == code, (
                    f"reply {reply} to {what}: expected error {code}"
                )
            assert reply.get("code") != "internal_error", f"{what}: {reply}"
        return True, j

    def answered(self) -> bool:
        done, _ = self._match_ordered()
        return (
            done
            and all(self.got_acks[s] >= n for s, n in self.acks.items())
            and all(self.got_int_errors[s] >= n for s, n in self.int_errors.items())
        )

    def missing(self) -> str:
        done, j = self._match_ordered()
        acks = {s: n - self.got_acks[s] for s, n in self.acks.items() if self.got_acks[s] < n}
        errs = {s: n - self.got_int_errors[s] for s, n in self.int_errors.items() if self.got_int_errors[s] < n}
        return f"ordered replies from #{j} of {len(self.ordered)} ({done}), acks {acks}, errors {errs}"

    async def wait_answered(self) -> None:
        deadline = time.monotonic() + ANSWER_TIMEOUT_S
        while not self.answered():
            assert self.failure is None, repr(self.failure)
            assert not self.closed, f"the server closed the connection ({self.close_code}): {self.missing()}"
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"unanswered after {ANSWER_TIMEOUT_S:.0f} s: {self.missing()}"
            self.changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.changed.wait(), remaining)

    def check_exact(self) -> None:
        """Everything answered and nothing more: exactly one ack per frame with a usable seq."""
        done, j = self._match_ordered()
        assert done and j == len(self.got_ordered), f"extra seq-less replies: {self.got_ordered[j:]} ({self.missing()})"
        assert self.got_acks == self.acks, f"acks per seq {dict(self.got_acks - self.acks)} beyond one a frame"
        extra = self.got_int_errors - self.int_errors
        for s, n in extra.items():
            assert n <= self.optional_errors[s] and n <= self.got_rejected[s], (
                f"{n} errors for seq {s} without a rejected ack each"
            )
        assert not (self.int_errors - self.got_int_errors)

    async def send(self, data: bytes | str, what: str, structural_bad_tf: bool = False) -> None:
        """Send one message and record what it must be answered with."""
        assert not self.closed, f"connection closed ({self.close_code}) before {what}"
        self.sent += 1
        self.tally["sent"] += 1
        if self.during():
            self.tally["sent while the good robot streams"] += 1
        if isinstance(data, str):
            self.tally["sent text"] += 1
            self.expected_close = 1003
            await self.ws.send(data)
            return
        if len(data) > MAX_MESSAGE_MB * 1024 * 1024:
            self.tally["sent oversized"] += 1
            self.expected_close = 1009
            with contextlib.suppress(websockets.ConnectionClosed):  # closed while it is still being sent
                await self.ws.send(data)
            return
        e = predict(data, self.stream_open, structural_bad_tf)
        self.ordered.extend((rule, code, what) for rule, code in e.ordered)
        self.int_errors.update(e.int_errors)
        self.acks.update(e.acks)
        self.optional_errors.update(e.optional_errors)
        if e.closes is not None:
            self.expected_close = e.closes
        await self.ws.send(data)
        if any(rule == "maybe_tf" for rule, _ in e.ordered):
            await self.marker()

    async def marker(self) -> None:
        self.markers += 1
        name = f"fuzz-mark-{self.markers}"
        self.ordered.append(("marker", name, name))
        self.tally["sent marker"] += 1
        await self.ws.send(pack({"type": name, "v": 1}))

    async def finish(self) -> None:
        """Wait for the close this connection's last message asked for, then check it was all answered."""
        assert self.expected_close is not None
        await asyncio.wait_for(asyncio.shield(self.task), ANSWER_TIMEOUT_S)  # type: ignore[arg-type]
        assert self.failure is None, repr(self.failure)
        assert self.close_code == self.expected_close, f"closed with {self.close_code}, expected {self.expected_close}"
        self.check_exact()


# ------------------------------------------------------------------ mutations
class Fuzzer:
    def __init__(self, hello: dict[str, Any], frames: list[dict[str, Any]], rng: random.Random) -> None:
        self.hello = hello
        self.frames = frames
        self.rng = rng
        self.cursor = 0
        self.seq = 0
        self.last_sent_seq = 0
        w, h = hello["camera_info"]["width"], hello["camera_info"]["height"]
        self.size = (w, h)
        self.last_valid: bytes | None = None
        self.turns: Counter[str] = Counter()
        self.hellos = self.hello_deck()
        self.frame_deck = [(key, value) for key, values in FRAME_FIELDS.items() for value in values]
        """every field of frame with every wrong value of ZOO"""
        rng.shuffle(self.frame_deck)

    def deck_frame(self) -> tuple[dict[str, Any], str]:
        key, value = self.frame_deck.pop()
        f = self.next_frame()
        if key == "v":
            f.pop("seq")  # a bad version with a frame's seq may be answered by an error alone
        f[key] = copy.deepcopy(value)
        return f, f"frame.{key}={value!r:.40}"

    def turn(self, what: str, n: int) -> int:
        """Mutation kinds in turn (so that every kind is sent), their values at random."""
        self.turns[what] += 1
        return (self.turns[what] - 1) % n

    def zoo(self) -> Any:
        return copy.deepcopy(self.rng.choice(ZOO))

    def next_frame(self) -> dict[str, Any]:
        f = copy.deepcopy(self.frames[self.cursor % len(self.frames)])
        self.cursor += 1
        f["seq"] = self.seq
        self.last_sent_seq = self.seq
        self.seq += 1
        return f

    # --- hello
    def hello_deck(self) -> list[tuple[dict[str, Any], str]]:
        """Every field of hello with every wrong value of ZOO, and the camera's intrinsics, size, TF,
        session id and map name with the values that break arithmetic: shuffled, sent one at a time."""
        base = {**self.hello, "map": FUZZ_MAP}
        deck: list[tuple[dict[str, Any], str]] = []

        def add(what: str, path: tuple[Any, ...], value: Any) -> None:
            h = copy.deepcopy(base)
            target = h
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = copy.deepcopy(value)
            deck.append((h, what))

        for key in [*base, "session_id", "extra"]:
            for value in ZOO if key in HELLO_FULL_ZOO else ZOO_SMALL:
                add(f"hello.{key}={value!r:.40}", (key,), value)
        add("hello with a bytes key", (b"extra",), 1)
        add("hello with an int key", (7,), "seven")
        numbers = [-320, 0, -(2**63), 2**63, 2**64 - 1, 2.0**64, NAN, INF, -INF, 1e308, -1e308, "320", 320.5]
        for key in ("width", "height"):
            for value in numbers:
                add(f"hello.camera_info.{key}={value!r}", ("camera_info", key), value)
        k = list(base["camera_info"]["k"])
        for i in (0, 2, 4, 5, 8):  # fx, cx, fy, cy and the 1 of the pinhole matrix
            for value in (NAN, INF, 0.0, -k[i] or -1.0):
                add(f"hello.camera_info.k[{i}]={value!r}", ("camera_info", "k"), [*k[:i], value, *k[i + 1 :]])
        for key, value in (
            ("k", [NAN] * 9), ("k", [1.0] * 8), ("k", [0.0] * 100_000), ("k", []), ("k", "123456789"),
            ("d", [NAN] * 5), ("d", [INF, 0, 0, 0, 0]), ("d", [0.1] * 100_000), ("d", "abc"), ("d", [[]]),
            ("distortion_model", "fisheye-ish"), ("distortion_model", 7), ("K", [NAN] * 9),
        ):  # fmt: skip
            add(f"hello.camera_info.{key}={value!r:.40}", ("camera_info", key), value)
        for other in (1, b"k", "K", 2.5):  # k under another key: an int or bytes key among the strings
            info = {key: v for key, v in base["camera_info"].items() if key != "k"}
            info[other] = k
            add(f"hello.camera_info with k under {other!r}", ("camera_info",), info)
        for part, value in (
            ("translation", [NAN, 0, 0]), ("translation", [INF, 0, 0]), ("translation", [2**64 - 1] * 3),
            ("translation", [1.0] * 4), ("translation", "xyz"), ("rotation", [0, 0, 0, 0]),
            ("rotation", [NAN, 0, 0, 1]), ("rotation", [0, 0, 0, INF]), ("rotation", [1e308] * 4),
            ("rotation", [[0]]), ("rotation", [0, 0, 0, 1, 0]),
        ):  # fmt: skip
            add(f"hello.T_base_camera.{part}={value!r:.40}", ("T_base_camera", part), value)
        for value in (2**64 - 1, 2**63, 2**63 - 1, 2**31, 2**31 - 1, -(2**63), 0, -1, 1.0, "1", 999_999):
            add(f"hello.session_id={value!r}", ("session_id",), value)
        for value in ("", "   ", "no-such-floor", "x" * 10_000, "\x00", FUZZ_MAP + " "):
            add(f"hello.map={value!r:.40}", ("map",), value)
        self.rng.shuffle(deck)
        return deck

    # --- frames
    def mutate_frame(self, f: dict[str, Any]) -> tuple[dict[str, Any], str, bool]:
        """A mutant of a valid frame: (message, what, whether a tf edge in it is structurally bad)."""
        r = self.rng
        w, h = self.size
        choice = MUTANT_KINDS[self.turn("frame", len(MUTANT_KINDS))]
        structural = False
        if choice == 0:
            key = r.choice(["stamp_ns", "depth", "color", "tf", "T_map_camera", "detections", "junk", 7])
            f[key] = self.zoo()
            what = f"frame.{key}={f[key]!r:.40}"
        elif choice == 1:
            f["seq"] = r.choice(
                [self.last_sent_seq - 1, self.last_sent_seq, max(0, self.seq - 5), -1, -(2**63), 2**53,
                 2**63 - 1, 2**64 - 1, 2.0**64, 3.0, True, None, "7", [1], NAN, self.seq + 10_000]
            )  # fmt: skip
            if f["seq"] == self.seq + 10_000:  # a jump ahead: later frames go on after it
                self.seq = f["seq"] + 1
            what = f"frame.seq={f['seq']!r}"
        elif choice == 2:
            f["stamp_ns"] = r.choice([-1, -(2**63), 2**63, 2**64 - 1, NAN, "1", 1.5, f["stamp_ns"] + 60 * 10**9])
            what = f"frame.stamp_ns={f['stamp_ns']!r}"
        elif choice == 3:
            depth = r.choice(
                [
                    {"format": "png16", "data": b"\x89PNG\r\n\x1a\n" + b"\x00" * 40},
                    encode_depth_blob(np.zeros((10, 10), np.uint16), "png16"),
                    encode_depth_blob(np.zeros((h, w + 1), np.uint16), "raw"),
                    {"format": "raw+zstd", "data": b"\x28\xb5\x2f\xfd" + bytes(r.randrange(256) for _ in range(64))},
                    {"format": "raw+zstd", "data": zstandard.ZstdCompressor().compress(b"\x00" * (w * h * 2 * 50))},
                    {"format": "raw+lz4", "data": b"\x04\x22\x4d\x18garbage"},
                    {"format": "jpeg", "data": b""},
                    {"format": "raw", "data": "text, not bytes"},
                    {"data": b"\x00" * (w * h * 2)},
                    {"format": "png16", "data": encode_color_blob(np.zeros((h, w, 3), np.uint8), "png")["data"]},
                ]
            )
            f["depth"] = depth
            what = f"frame.depth={str(depth)[:50]}"
        elif choice == 4:
            color = r.choice(
                [
                    {"format": "jpeg", "data": b"\xff\xd8\xff\xe0 not a jpeg"},
                    {"format": "jpeg", "data": f["color"]["data"][: len(f["color"]["data"]) // 3]},
                    encode_color_blob(np.zeros((h // 2, w, 3), np.uint8), "png"),
                    {"format": "gif", "data": b"GIF89a"},
                    {"format": "png", "data": 12345},
                    {"format": "png", "data": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + (2**31).to_bytes(4, "big") * 2},
                ]
            )
            f["color"] = color
            what = f"frame.color={str(color)[:50]}"
        elif choice == 5:
            edges = f["tf"]
            e = edges[r.randrange(len(edges))]
            kind = self.turn("tf", 8)
            if kind == 0:
                e["translation"] = [NAN, 0.0, 0.0]
            elif kind == 1:
                e["rotation"] = [0.0, 0.0, 0.0, INF]
            elif kind == 2:
                e["rotation"] = [0.0, 0.0, 0.0, 0.0]
            elif kind == 3:
                e["translation"] = r.choice([[1.0, 2.0], "xyz", None, [2**64 - 1] * 3, [[1.0], [2.0], [3.0]]])
            elif kind == 4:
                e["stamp_ns"] = r.choice([-1, 2**63, NAN, None, "0"])
            elif kind == 5:
                e["parent"] = r.choice([None, 3, b"map", ""])
            else:
                parent, child = r.choice(
                    [("camera_optical", "base_link"), ("odom", "camera_optical"), ("base_link", "base_link"),
                     ("base_link", "camera_optical"), ("camera_optical", "map")]
                )  # fmt: skip
                edges.append(tf_fields(parent, child, e["stamp_ns"], np.eye(4)))
                structural = True
            what = f"frame.tf mutant {kind}"
        elif choice == 6:
            f.pop("tf", None)
            T = np.eye(4)
            f["T_map_camera"] = r.choice(
                [[NAN] * 16, [INF] * 16, [1.0] * 15, [2.0] * 16, (T * 2).reshape(-1).tolist(),
                 T.reshape(-1).tolist(), "eye", [[1.0] * 4] * 4, [[1.0, 0.0], [0.0, 1.0]]]
            )  # fmt: skip
            what = f"frame.T_map_camera={str(f['T_map_camera'])[:40]}"
        elif choice == 7:
            dets = f["detections"] = f.get("detections") or [{"class": "bench", "score": 0.9, "rle": [w * h]}]
            d = dets[0]
            kind = self.turn("detections", 10)
            if kind == 0:
                d["class"] = r.choice(["sofa", None, 3, ["door"], {"door": 1}])
            elif kind == 1:
                d["score"] = r.choice([NAN, INF, -0.1, 1.5, "0.9", None, 2**64 - 1])
            elif kind == 2:
                d["box"] = r.choice([[-5.0, -5.0, -1.0, -1.0], [NAN] * 4, [], "box"])
            elif kind == 3:
                d["rle"] = r.choice(
                    [[], [-1, w * h + 1], [w * h, 1], [2**64 - 1], [-(2**63), 5], [1.5], "rle", [w * h] * 3]
                )
            elif kind == 4:
                d.pop("rle", None)
                d["polygons"] = r.choice(
                    [[[[0, 0], [10, 0], [NAN, 10]]], [[[0, 0], [1e300, 0], [0, 1e300]]], [], [[[0, 0]]], "poly",
                     [[[0, 0], [w, 0], [w, h], [0, h]]] * 500, [[[-(2**63), 0], [2**64 - 1, 0], [0, 5]]]]
                )  # fmt: skip
            elif kind == 5:
                d.pop("rle", None)
            elif kind == 6:
                f["detections"] = [copy.deepcopy(d) for _ in range(r.choice([257, 5000]))]
            elif kind == 7:
                f["detections"] = []
            elif kind == 8:
                f["detections"] = [self.zoo() for _ in range(3)]
            else:
                f["detections"] = [*dets, *copy.deepcopy(dets)]  # every detection twice
            what = f"frame.detections mutant {kind}"
        elif choice == 8:
            f["tf"] = r.choice([[], [copy.deepcopy(f["tf"][0]) for _ in range(3000)]])
            what = f"frame.tf with {len(f['tf'])} edges"
        elif choice == 9:
            f["type"] = r.choice(["Frame", "frames", "ping", "", "hello", 7, None, b"frame"])
            what = f"frame.type={f['type']!r}"
        elif choice == 10:
            f.pop("seq")
            f["v"] = r.choice([0, 2, -1, 2**64 - 1, "1", None, NAN])
            what = f"frame.v={f['v']!r} (no seq)"
        else:
            for key in r.sample(["color", "tf", "detections", "depth", "stamp_ns", "seq"], 2):
                f.pop(key, None)
            what = "frame with two fields missing"
        return f, what, structural

    def junk(self) -> tuple[bytes, str]:
        r = self.rng
        choice = self.turn("junk", 8)
        if choice == 0:
            return bytes(r.randrange(256) for _ in range(r.randrange(1, 200))), "random bytes"
        if choice == 1:
            data = pack(self.frames[0])
            return data[: r.randrange(1, len(data))], "truncated frame"
        if choice == 2:
            return pack({"type": "tf", "v": 1, "edges": [{"parent": "map"}]}) + b"\x00\x01", "trailing bytes"
        if choice == 3:
            return r.choice([b"\x93\x01\x02\x03", b"\x05", b"\xc0", msgpack.packb([{"type": "frame"}])]), "not a map"
        if choice == 4:
            return pack({"v": 1, "seq": 3}), "no type"
        if choice == 5:
            kind = r.choice(["ping", "welcome", "ack", "error", "FRAME", "x" * 1000])
            return pack({"type": kind, "v": 1}), "unknown type"
        if choice == 6:
            return pack({"type": "tf", "v": 1, "edges": self.zoo()}), "tf with odd edges"
        return pack({**self.hello, "map": FUZZ_MAP}), "hello again"

    def tf_message(self) -> tuple[bytes, str, bool]:
        r = self.rng
        src = self.frames[self.cursor % len(self.frames)]["tf"]
        if r.random() < 0.5:
            return pack({"type": "tf", "v": 1, "edges": copy.deepcopy(src)}), "tf (recorded edges)", False
        e = copy.deepcopy(src[0])
        bad = r.choice(
            [("camera_optical", "base_link"), ("odom", "camera_optical"), ("map", "map"),
             ("base_link", "camera_optical")]
        )  # fmt: skip
        edge = tf_fields(bad[0], bad[1], e["stamp_ns"], np.eye(4))
        return pack({"type": "tf", "v": 1, "edges": [e, edge]}), f"tf {bad[0]}<-{bad[1]}", True

    def float_depth_frame(self) -> tuple[dict[str, Any], str]:
        """A 32FC1 frame from the patrol's depth, with NaN, Inf, negative and huge metres in it."""
        f = self.next_frame()
        w, h = self.size
        mm = np.frombuffer(zstandard.ZstdDecompressor().decompress(f["depth"]["data"]), "<u2").reshape(h, w)
        m = mm.astype(np.float32) / 1000.0
        r = self.rng
        for value in r.sample([NAN, INF, -INF, -1.0, 1e30, 0.0], 3):
            y, x = r.randrange(h), r.randrange(w)
            m[y : y + 40, x : x + 60] = value
        f["depth"] = encode_depth_blob(m, r.choice(["raw", "raw+lz4", "raw+zstd"]))
        return f, "32FC1 frame with NaN/Inf/negative depth"


# ------------------------------------------------------------------ the fuzzer's run
async def fuzz(
    server: Any, fz: Fuzzer, tally: Counter[str], during: Callable[[], bool], good_map: str, fuzz_src: Any
) -> dict[str, Any]:
    url = f"{server.ws}/api/v1/robots/fuzzer/stream"
    rng = fz.rng
    loop = asyncio.get_running_loop()
    notes: dict[str, Any] = {"deleted_mid_stream": None, "deleted_after": None, "conns": 0}

    async def rest_async(*args: Any) -> Any:
        return await loop.run_in_executor(None, lambda: rest(*args))

    async def hello_phase(conn: Conn, n: int, encoding: str = "16UC1", map_gone: bool = False) -> tuple[Conn, str]:
        """n bad hellos (from the deck) and early frames, one at a time, then the valid hello: (the
        connection, "open" or "refused" (the map is gone)). A mutant the server takes (e.g. an odd client
        string) opens a session: that connection says bye and a new one goes on."""
        i = 0
        while i < n or (n < 0 and fz.hellos):  # n < 0: until the deck is sent
            i += 1
            if fz.hellos and rng.random() < 0.85:
                h, what = fz.hellos.pop()
                await conn.send(pack(h), what)
            else:
                f = fz.next_frame()
                key = rng.choice([*FRAME_FIELDS, None])
                if key is not None:
                    f[key] = fz.zoo()
                await conn.send(pack(f), f"frame before hello, {key}={f.get(key)!r:.40}")
            await conn.wait_answered()
            if conn.stream_open:
                tally["mutant hello welcomed"] += 1
                await conn.send(pack({"type": "bye", "v": 1}), "bye after a welcomed mutant")
                await conn.finish()
                conn = await Conn(url, tally, during).open()
                notes["conns"] += 1
        good = {**fz.hello, "map": FUZZ_MAP, "depth_encoding": encoding}
        await conn.send(pack(good), "hello")
        await conn.wait_answered()
        reply = conn.got_ordered[-1]
        if map_gone:
            assert reply["type"] == "error" and reply["code"] == "unknown_map", reply
            tally["hello to the deleted map refused"] += 1
            return conn, "refused"
        assert reply["type"] == "welcome", reply
        return conn, "open"

    async def burst(conn: Conn, n: int, encoding: str, draining: bool = False) -> None:
        for _ in range(n):
            x = rng.random()
            if encoding == "32FC1":
                f, what = fz.float_depth_frame()
                await conn.send(pack(f), what)
            elif x < 0.20:
                f = fz.next_frame()
                fz.last_valid = pack(f)
                await conn.send(fz.last_valid, f"frame {f['seq']}")
                tally["sent valid frame"] += 1
            elif x < 0.27:
                if fz.last_valid is not None and rng.random() < 0.5:
                    await conn.send(fz.last_valid, "a frame again (duplicate)")
                else:
                    a, b = fz.next_frame(), fz.next_frame()
                    await conn.send(pack(b), f"frame {b['seq']} before {a['seq']}")
                    await conn.send(pack(a), f"frame {a['seq']} after {b['seq']} (out of order)")
            elif fz.frame_deck and (x < 0.47 or draining):
                f, what = fz.deck_frame()
                await conn.send(pack(f), what)
            elif x < 0.85:
                f, what, structural = fz.mutate_frame(fz.next_frame())
                await conn.send(pack(f), what, structural)
            elif x < 0.92:
                data, what, structural = fz.tf_message()
                await conn.send(data, what, structural)
            else:
                data, what = fz.junk()
                await conn.send(data, what)

    async def delete_fuzz_map() -> int:
        m = await rest_async(server.http, "GET", f"/api/v1/maps/{FUZZ_MAP}")
        try:
            await rest_async(server.http, "DELETE", f"/api/v1/maps/{m['id']}")
            return 204
        except ClientError as exc:
            return exc.status or 0

    async def closed_by_client(conn: Conn) -> None:
        await conn.ws.close()
        await asyncio.wait_for(asyncio.shield(conn.task), ANSWER_TIMEOUT_S)  # type: ignore[arg-type]
        assert conn.failure is None, repr(conn.failure)
        conn.check_exact()

    per_episode = -(-len(fz.hellos) // EPISODES)

    async def episode(ep: int, encoding: str, ending: str) -> None:
        last = ep == EPISODES - 1
        conn = await Conn(url, tally, during).open()
        notes["conns"] += 1
        n = -1 if last else rng.randrange(per_episode, per_episode + 4)
        conn, _ = await hello_phase(conn, n, encoding)
        assert conn.welcome is not None
        fz.seq = int(conn.welcome["last_seq"]) + 1
        fz.last_valid = None  # resent on this connection only: a new session has other seqs
        b, n_bursts = 0, rng.randrange(2, 4)
        while b < n_bursts or (last and fz.frame_deck):
            b += 1
            if ep == DELETE_IN and b == 2:
                # A REST DELETE of the fuzzer's map while a burst is in flight: refused, the stream goes on.
                status, _ = await asyncio.gather(delete_fuzz_map(), burst(conn, 12, encoding))
                notes["deleted_mid_stream"] = status
                assert status == 409, f"DELETE of a map a robot streams to answered {status}"
            else:
                await burst(conn, rng.randrange(5, 11), encoding, draining=b > n_bursts)
            await conn.wait_answered()
        if ending == "close":
            await closed_by_client(conn)
            return
        if ending == "text":
            await conn.send("{'type': 'frame'}", "text frame")
        elif ending == "oversized":
            junk = b"\x00" * (MAX_MESSAGE_MB + 1) * 2**20
            await conn.send(pack({"type": "frame", "v": 1, "seq": fz.seq, "junk": junk}), "oversized")
        else:
            await conn.send(pack({"type": "bye", "v": 1}), "bye")
        await conn.finish()

    endings = ["bye"] * EPISODES
    endings[2], endings[5], endings[7], endings[9] = "text", "oversized", "close", "text"
    for ep in range(EPISODES):
        await episode(ep, "32FC1" if ep == EPISODES - 2 else "16UC1", endings[ep])
        if ep == DELETE_IN:
            # The fuzzer has left: its map can go now (the good robot's stays). A hello to it is then
            # refused with unknown_map on an open connection; the map is imported again and fuzzing goes on.
            deadline = time.monotonic() + 30
            while (status := await delete_fuzz_map()) == 409 and time.monotonic() < deadline:
                await asyncio.sleep(0.05)  # the server ends the stream as the socket closes
            notes["deleted_after"] = status
            assert status == 204, f"DELETE of the fuzzer's map after it left answered {status}"
            conn = await Conn(url, tally, during).open()
            notes["conns"] += 1
            conn, status = await hello_phase(conn, 3, map_gone=True)
            assert status == "refused"
            await conn.send(pack(fz.next_frame()), "frame after the refused hello")
            await conn.wait_answered()
            await closed_by_client(conn)
            await loop.run_in_executor(None, lambda: ensure_map(server.ws, fuzz_src, name=FUZZ_MAP))
        assert (await rest_async(server.http, "GET", f"/api/v1/maps/{good_map}"))["name"] == good_map
    return notes


def test_fuzzed_messages_are_all_answered_and_the_good_robot_maps_as_alone(
    server_factory: Any, tmp_path: Path, sequence_dir: Path
) -> None:
    t0 = time.monotonic()
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}", SEMMAP_MAX_MESSAGE_MB=str(MAX_MESSAGE_MB)).start()
    assert server.proc is not None
    pid = server.proc.pid
    src, hello, frames = messages(sequence_dir)
    ensure_map(server.ws, src)
    ensure_map(server.ws, src, name=FUZZ_MAP)
    baseline = _peak_rss_mb(pid)

    good: dict[str, Any] = {}
    streaming = threading.Event()

    def good_robot() -> None:
        t = time.monotonic()
        streaming.set()
        try:
            good["stats"] = stream_at(server.ws, hello, frames, GOOD_RATE_HZ)
        except BaseException as exc:  # reported by the main thread
            good["error"] = exc
        finally:
            streaming.clear()
            good["seconds"] = time.monotonic() - t

    tally: Counter[str] = Counter()
    fz = Fuzzer(hello, frames, random.Random(SEED))
    thread = threading.Thread(target=good_robot, name="good-robot")
    thread.start()
    t1 = time.monotonic()
    try:
        notes = asyncio.run(fuzz(server, fz, tally, streaming.is_set, src.map_name, src))
    finally:
        thread.join(300)
    fuzz_s = time.monotonic() - t1
    assert not thread.is_alive(), "the good robot never finished"
    assert "error" not in good, f"the good robot failed: {good.get('error')!r}"

    # The server is alive and well.
    assert server.proc.poll() is None, "the server died"
    with urllib.request.urlopen(server.http + "/api/v1/health", timeout=30) as r:
        assert r.status == 200
    grown = _peak_rss_mb(pid) - baseline
    print(
        f"\nfuzz: {tally['sent']} messages on {notes['conns']} connections in {fuzz_s:.1f} s (the good robot "
        f"streamed for {good['seconds']:.1f} s), peak RSS +{grown:.0f} MB, set-up {t1 - t0:.1f} s; "
        f"{dict(sorted(tally.items()))}"
    )
    log = server.log_path.read_text(errors="replace")
    assert "Traceback" not in log and "internal_error" not in log, server.log()

    # The fuzzer reached the deep paths: frames mapped, each kind of refusal, duplicates, the deletion.
    assert not fz.hellos and not fz.frame_deck, "the decks were not all sent"
    kinds = {"frame": len(MUTANT_KINDS), "tf": 8, "detections": 10, "junk": 8}
    assert all(fz.turns[k] >= n for k, n in kinds.items()), f"a mutation kind was never sent: {fz.turns}"
    assert tally["sent"] >= 300 and tally["sent while the good robot streams"] >= 200, tally
    assert tally["ack accepted"] >= 30 and tally["ack duplicate"] >= 3 and tally["ack rejected"] >= 30, tally
    for code in ("bad_hello", "bad_camera_info", "bad_transform", "hello_required", "hello_again", "bad_frame",
                 "bad_depth", "bad_color", "bad_tf", "bad_pose", "bad_detections", "too_many_detections",
                 "unknown_type", "bad_msgpack", "bad_message", "unknown_map"):  # fmt: skip
        assert tally[f"error {code}"] > 0, f"no {code} error: {tally}"
    assert notes["deleted_mid_stream"] == 409 and notes["deleted_after"] == 204, notes
    assert grown <= RSS_GROWTH_MB, f"the server's peak RSS grew by {grown:.0f} MB"

    # The good robot: every frame mapped, its landmarks those of a solo run.
    stats = good["stats"]
    assert stats.accepted == len(frames) and stats.rejected == 0 and stats.dropped == 0, stats
    assert not stats.errors, stats.errors
    expected = offline_landmarks(hello, frames, grid=src.world.occupancy())
    assert len(expected) >= 4
    served = rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks")
    assert [(lm["engine_id"], lm["class_name"]) for lm in served] == [(lm.id, lm.class_name) for lm in expected]
    for got, want in zip(served, expected, strict=True):
        fp = got["footprint"]
        assert fp["cx"] == pytest.approx(want.footprint.cx, abs=1e-9)
        assert fp["cy"] == pytest.approx(want.footprint.cy, abs=1e-9)
        assert fp["length"] == pytest.approx(want.footprint.length, abs=1e-9)
        assert fp["width"] == pytest.approx(want.footprint.width, abs=1e-9)
        assert got["n_observations"] == want.n_observations
