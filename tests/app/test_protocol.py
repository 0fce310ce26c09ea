"""The wire format, without a server: round trips and the errors bad messages get."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from app.protocol import (
    IncomingFrame,
    ProtocolError,
    decode_frame,
    detections_fields,
    encode_color_blob,
    encode_depth_blob,
    frame_message,
    hello_message,
    pack,
    parse_hello,
    tf_fields,
    unpack,
)
from engine.camera import CameraIntrinsics
from engine.detections import Detections
from engine.masks import polygon_mask, rle_decode, rle_encode
from engine.transforms import transform_from_xyz_rpy

K = CameraIntrinsics.from_fov(64, 48, math.radians(60))
T_BC = transform_from_xyz_rpy(0.05, 0, 1.1, 0, 0.15, 0)


def _hello(**kw: object) -> object:
    return parse_hello(unpack(pack({**hello_message("floor", K, T_BC), **kw})))


def _depth_mm() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(300, 6000, size=(48, 64)).astype(np.uint16)


@given(arrays(np.bool_, st.tuples(st.integers(1, 20), st.integers(1, 20))))
@settings(max_examples=200, deadline=None)
def test_rle_round_trip(mask: np.ndarray) -> None:
    counts = rle_encode(mask)
    assert sum(counts) == mask.size
    assert np.array_equal(rle_decode(counts, *mask.shape), mask)


def test_rle_rejects_runs_that_do_not_cover_the_image() -> None:
    with pytest.raises(Exception, match="runs cover 5 pixels, the image has 2x3=6"):
        rle_decode([2, 3], 2, 3)


def test_polygon_mask_fills_inside() -> None:
    m = polygon_mask([[[2, 2], [8, 2], [8, 6], [2, 6]]], 10, 12)
    assert m[4, 5] and not m[0, 0] and m.sum() == 7 * 5


@pytest.mark.parametrize("fmt", ["png16", "raw", "raw+zstd", "raw+lz4"])
def test_depth_formats_round_trip_exactly(fmt: str) -> None:
    mm = _depth_mm()
    msg = frame_message(3, 10, encode_depth_blob(mm, fmt))
    f = decode_frame(unpack(pack(msg)), _hello())
    assert np.array_equal(np.round(f.depth_m * 1000).astype(np.uint16), mm)


def test_float_depth_raw() -> None:
    m = (_depth_mm() / 1000).astype(np.float32)
    f = decode_frame(
        unpack(pack(frame_message(0, 1, encode_depth_blob(m, "raw+zstd")))), _hello(depth_encoding="32FC1")
    )
    assert np.array_equal(f.depth_m, m)


def test_frame_carries_detections_tf_and_colour() -> None:
    mask = np.zeros((48, 64), bool)
    mask[10:20, 5:30] = True
    det = Detections.from_masks(["bench"], [0.9], mask[None])
    color = np.full((48, 64, 3), 120, np.uint8)
    msg = frame_message(
        1, 5, encode_depth_blob(_depth_mm()), encode_color_blob(color, "png"),
        [tf_fields("map", "odom", 4, np.eye(4))], None, detections_fields(det),
    )  # fmt: skip
    incoming = IncomingFrame.from_json(unpack(pack(msg)))
    assert incoming.seq == 1
    assert incoming.tf[0].parent == "map" and np.allclose(incoming.tf[0].T, np.eye(4))
    f = incoming.decode(_hello())  # type: ignore[arg-type]
    assert f.detections is not None and f.detections.class_names == ("bench",)
    assert np.array_equal(f.detections.masks[0], mask)
    assert f.color is not None and np.array_equal(f.color, color)


@pytest.mark.parametrize(
    ("mutate", "code", "text"),
    [
        (lambda m: m.update(v=2), "unsupported_version", "protocol version 2 is not supported"),
        (lambda m: m["depth"].update(data=b"\x00" * 10), "bad_depth", "raw depth has 10 bytes; 64x48 16UC1 needs 6144"),
        (lambda m: m.update(color={"format": "jpeg", "data": b"\xff\xd8garbage"}), "bad_color", "is corrupt"),
        (lambda m: m.update(T_map_camera=[math.nan] * 16), "bad_pose", "NaN or Inf"),
        (
            lambda m: m.update(tf=[{**tf_fields("map", "odom", 1, np.eye(4)), "translation": [0, math.nan, 0]}]),
            "bad_transform",
            "NaN or Inf",
        ),
        (
            lambda m: m.update(detections=[{"class": "sofa", "score": 0.5, "rle": [3072]}]),
            "bad_detections",
            "'sofa' unknown",
        ),
        (lambda m: m.update(seq=-1), "bad_frame", r"seq must be an integer in \[0, 2\^53\)"),
        (lambda m: m.update(depth={"format": "tiff", "data": b""}), "bad_depth", "format 'tiff' unknown"),
    ],
)
def test_bad_frames_get_clear_errors(mutate: object, code: str, text: str) -> None:
    msg = frame_message(7, 9, encode_depth_blob(_depth_mm(), "raw"))
    mutate(msg)  # type: ignore[operator]
    with pytest.raises(ProtocolError, match=text) as info:
        decode_frame(unpack(pack(msg)), _hello())
    assert info.value.code == code


def test_wrong_size_png_depth() -> None:
    _ok, buf = cv2.imencode(".png", np.zeros((10, 10), np.uint16))
    msg = frame_message(0, 0, {"format": "png16", "data": buf.tobytes()})
    with pytest.raises(ProtocolError, match="depth image is 10x10, camera_info says 64x48"):
        decode_frame(unpack(pack(msg)), _hello())


def test_truncated_msgpack() -> None:
    data = pack(frame_message(0, 0, encode_depth_blob(_depth_mm(), "raw")))
    with pytest.raises(ProtocolError, match="not valid msgpack") as info:
        unpack(data[: len(data) // 2])
    assert info.value.code == "bad_msgpack"


def test_bad_hellos() -> None:
    with pytest.raises(ProtocolError, match="depth_encoding must be"):
        _hello(depth_encoding="rgb8")
    with pytest.raises(ProtocolError, match="camera_info"):
        _hello(camera_info={"width": 64, "height": 48, "k": [0] * 9})
    with pytest.raises(ProtocolError, match="quaternion has norm"):
        _hello(T_base_camera={"translation": [0, 0, 0], "rotation": [0, 0, 0, 3]})


def _camera_info(**kw: object) -> dict[object, object]:
    info: dict[object, object] = dict(hello_message("floor", K, T_BC)["camera_info"])
    info.update(kw)
    return info


@pytest.mark.parametrize(
    "info, text",
    [
        ({**{k: v for k, v in _camera_info().items() if k != "k"}, b"k": [1.0] * 9}, "field names must be strings"),
        ({**_camera_info(k=3), 1: 2}, "field names must be strings"),
        (_camera_info(width=math.inf), "cannot convert float infinity to integer"),
        (_camera_info(height=-math.inf), "cannot convert float infinity to integer"),
    ],
)
def test_camera_info_that_broke_the_server_is_a_bad_camera_info(info: dict[object, object], text: str) -> None:
    """Found by tests/app/test_ws_fuzz.py: a non-string key in camera_info (the engine's error message sorts
    the keys) and an infinite width or height (int(inf)) were internal errors."""
    with pytest.raises(ProtocolError, match=text) as exc:
        _hello(camera_info=info)
    assert exc.value.code == "bad_camera_info"


@pytest.mark.parametrize("session_id", [2**63, 2**64 - 1, 0, -(2**63)])
def test_session_ids_beyond_the_database_are_a_bad_hello(session_id: int) -> None:
    """Found by the fuzz test: a session_id >= 2^63 reached SQLite, which cannot bind it (an internal error)."""
    with pytest.raises(ProtocolError, match=r"session_id must be an integer in \[1, 2\^63\)") as exc:
        _hello(session_id=session_id)
    assert exc.value.code == "bad_hello"
    assert _hello(session_id=2**63 - 1).session_id == 2**63 - 1  # type: ignore[attr-defined]


def test_hello_fields_json_cannot_hold_are_not_kept_with_the_session() -> None:
    """Found by the fuzz test: a hello field with bytes in it (client=[b"..."], a bytes key) made the session's
    JSON column fail (an internal error). The hello is taken; such fields are left out of ``raw``."""
    import json

    hello = _hello(client=[b"\x00"], extra={b"k": b"v"}, nan=[math.nan], ok={"a": [1, 2]}, **{"odd": {1: 2}})
    raw = hello.raw  # type: ignore[attr-defined]
    assert "client" not in raw and "extra" not in raw and "nan" not in raw
    assert raw["ok"] == {"a": [1, 2]} and raw["odd"] == {1: 2}
    json.dumps(raw, allow_nan=False)
    assert hello.client == "[b'\\x00']"  # type: ignore[attr-defined]
    keyed = parse_hello(unpack(pack({**hello_message("floor", K, T_BC), b"junk": 1, 7: "seven"})))
    assert b"junk" not in keyed.raw and 7 not in keyed.raw
    json.dumps(keyed.raw, allow_nan=False)


@pytest.mark.parametrize("fmt", ["raw+zstd", "raw+lz4"])
def test_decompression_bomb_is_refused_without_expanding(fmt: str) -> None:
    import tracemalloc

    big = np.zeros(64 * 1024 * 1024, np.uint8)  # 64 MiB of zeros compresses to a few kB
    blob = encode_depth_blob(big, fmt)
    assert len(blob["data"]) < 2 * 1024 * 1024
    tracemalloc.start()
    with pytest.raises(ProtocolError, match="needs 6144"):
        decode_frame(unpack(pack(frame_message(0, 0, blob))), _hello())
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 8 * 1024 * 1024, f"decoding expanded {peak / 2**20:.0f} MiB"


def test_images_declaring_another_size_are_refused_before_decoding() -> None:
    _ok, png = cv2.imencode(".png", np.zeros((480, 640), np.uint16))
    msg = frame_message(0, 0, {"format": "png16", "data": png.tobytes()})
    with pytest.raises(ProtocolError, match="depth image is 640x480, camera_info says 64x48"):
        decode_frame(unpack(pack(msg)), _hello())
    _ok, jpg = cv2.imencode(".jpg", np.zeros((100, 200, 3), np.uint8))
    msg = frame_message(0, 0, encode_depth_blob(_depth_mm()), {"format": "jpeg", "data": jpg.tobytes()})
    with pytest.raises(ProtocolError, match="colour image is 200x100") as info:
        decode_frame(unpack(pack(msg)), _hello())
    assert info.value.code == "bad_color"


@pytest.mark.parametrize("seq", [2**53, 2**63 - 1, 2**63])
def test_sequence_numbers_beyond_2_to_the_53_are_refused(seq: int) -> None:
    msg = frame_message(0, 0, encode_depth_blob(_depth_mm()))
    msg["seq"] = seq
    with pytest.raises(ProtocolError, match=r"\[0, 2\^53\)"):
        decode_frame(unpack(pack(msg)), _hello())
    msg["seq"] = 2**53 - 1
    assert decode_frame(unpack(pack(msg)), _hello()).seq == 2**53 - 1


def test_simulated_robot_sends_colour_in_opencv_order() -> None:
    """The renderer makes RGB; the wire (OpenCV JPEG) carries BGR, and the server's detector flips it back."""
    from app.simrobot import frame_messages, live_source

    src = live_source(1, "none", (160, 120), 1)
    frames = list(src.frames)
    src.frames = frames
    msg = next(frame_messages(src))
    f = decode_frame(unpack(pack(msg)), parse_hello(unpack(pack(src.hello()))))
    assert f.color is not None
    rgb = frames[0].color.astype(int)
    assert np.abs(f.color[..., ::-1].astype(int) - rgb).mean() < 6
    if np.abs(rgb[..., 0] - rgb[..., 2]).mean() > 5:  # the check can only fail on a colourful image
        assert np.abs(f.color.astype(int) - rgb).mean() > np.abs(f.color[..., ::-1].astype(int) - rgb).mean()


def test_hypothesis_runs_without_deadlines() -> None:
    """The suite's profile (tests/conftest.py): property tests never fail for being slow."""
    from hypothesis import HealthCheck

    assert settings.default.deadline is None
    assert HealthCheck.too_slow in settings.default.suppress_health_check


def _frame_with(detections: list[dict[str, object]]) -> dict[str, object]:
    return unpack(pack(frame_message(4, 9, encode_depth_blob(_depth_mm(), "raw+zstd"), detections=detections)))


def test_detections_beyond_the_cap_are_refused_before_any_mask_is_decoded() -> None:
    import tracemalloc

    from app.protocol import Limits

    empty = {"class": "bench", "score": 0.5, "rle": [64 * 48]}
    f = decode_frame(_frame_with([empty] * 256), _hello())  # the default cap: 256
    assert f.detections is not None and len(f.detections) == 256
    tracemalloc.start()
    with pytest.raises(ProtocolError, match="257 detections; this server takes at most 256") as info:
        decode_frame(_frame_with([empty] * 257), _hello())
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert info.value.code == "too_many_detections" and info.value.seq == 4
    assert peak < 2 * 64 * 48 * 257, f"{peak} bytes allocated for a refused frame"
    with pytest.raises(ProtocolError, match="at most 3 per frame") as info:
        decode_frame(_frame_with([empty] * 4), _hello(), Limits(max_detections=3))
    # The masks' pixels are bounded too: 64x48 x 4 masks = 0.012 million pixels.
    with pytest.raises(ProtocolError, match=r"0\.0123 million mask pixels.*at most 0\.01 million") as info:
        decode_frame(_frame_with([empty] * 4), _hello(), Limits(max_mask_megapixels=0.01))
    assert info.value.code == "too_many_detections"


@pytest.mark.parametrize(
    ("counts", "text"),
    [
        ([2**62, 2**62, 2**62, 2**62 + 64 * 48], "each must be a non-negative length of at most"),  # sum wraps to 3072
        ([2**64 - 1], "each must be a non-negative length"),  # wraps to -1 as int64
        ([1536.0, 1536.0], "integer run lengths"),
        ([1] * (64 * 48 + 2), "3074 runs"),
        ([3071], "runs cover 3071 pixels"),
    ],
)
def test_rle_runs_that_cannot_cover_the_image_are_refused_without_allocating(counts: list[int], text: str) -> None:
    with pytest.raises(ProtocolError, match=text) as info:
        decode_frame(_frame_with([{"class": "bench", "score": 0.5, "rle": counts}]), _hello())
    assert info.value.code == "bad_detections"


def test_camera_size_is_bounded_in_the_hello() -> None:
    from app.protocol import Limits

    big = CameraIntrinsics.from_fov(4096, 4096, math.radians(60))
    assert parse_hello(unpack(pack(hello_message("floor", big, T_BC)))).intrinsics.width == 4096
    for w, h in ((4097, 480), (640, 100_000)):
        msg = hello_message("floor", CameraIntrinsics.from_fov(w, h, math.radians(60)), T_BC)
        with pytest.raises(ProtocolError, match=f"a {w}x{h} image is larger than this server takes") as info:
            parse_hello(unpack(pack(msg)))
        assert info.value.code == "bad_camera_info"
    with pytest.raises(ProtocolError, match=r"\(320x240"):
        parse_hello(unpack(pack(hello_message("floor", big, T_BC))), Limits(max_width=320, max_height=240))


def test_images_in_another_format_are_refused_before_decoding() -> None:
    """OpenCV decodes any format it knows whatever the frame says; only PNG and JPEG headers are checked."""
    _ok, bmp = cv2.imencode(".bmp", np.zeros((48, 64, 3), np.uint8))
    msg = frame_message(0, 0, encode_depth_blob(_depth_mm()), {"format": "png", "data": bmp.tobytes()})
    with pytest.raises(ProtocolError, match="no PNG or JPEG header") as info:
        decode_frame(unpack(pack(msg)), _hello())
    assert info.value.code == "bad_color"
    _ok, tiff = cv2.imencode(".tiff", _depth_mm())
    with pytest.raises(ProtocolError, match="no PNG or JPEG header") as info:
        decode_frame(unpack(pack(frame_message(0, 0, {"format": "png16", "data": tiff.tobytes()}))), _hello())
    assert info.value.code == "bad_depth"
