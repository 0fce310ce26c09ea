"""Play a bag over DDS the way a camera driver and a TF broadcaster publish: ``python -m tests.ros.dds_player BAG``.

One writer per topic of the bag, with ROS 2's topic name (``rt/...``), DDS type name and QoS: images and camera
info with sensor-data QoS (best effort, volatile, keep last 5), ``/tf`` as tf2's broadcaster (reliable, volatile,
keep last 100), ``/tf_static`` as its static broadcaster (reliable, transient local, keep last 1), a
``std_msgs/String`` with rclcpp's default (reliable, keep last 10). Each message is the bag's own CDR read into
the IDL struct. Prints ``matched`` once every writer has a subscriber, waits for a line ``go`` on stdin, plays in
bag order at ``--rate`` times the recorded pace, waits for the reliable writers' acks and prints ``played N``.
Cyclone DDS takes its configuration from ``CYCLONEDDS_URI``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _kind(topic: str, msgtype: str) -> tuple[str, int]:
    if msgtype == "tf2_msgs/msg/TFMessage":
        return ("latched", 1) if topic.rstrip("/").endswith("tf_static") else ("reliable", 100)
    if msgtype.startswith("sensor_msgs/"):
        return "sensor", 5
    return "reliable", 10


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("bag", type=Path)
    p.add_argument("--domain", type=int, required=True)
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--match-timeout", type=float, default=120.0)
    args = p.parse_args(argv)

    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration
    from rosbags.highlevel import AnyReader

    from app.ros._idl import IDL_TYPES, dds_topic
    from app.ros._types import typestore
    from app.ros.dds import qos

    dp = DomainParticipant(args.domain)
    writers: dict[str, tuple[type, object, str]] = {}
    with AnyReader([args.bag], default_typestore=typestore()) as reader:
        for c in reader.connections:
            if c.topic not in writers:
                cls = IDL_TYPES[c.msgtype]
                kind, depth = _kind(c.topic, c.msgtype)
                topic = Topic(dp, dds_topic(c.topic), cls)
                writers[c.topic] = (cls, DataWriter(dp, topic, qos=qos(kind, depth, reader=False)), kind)
        deadline = time.monotonic() + args.match_timeout
        while not all(w.get_matched_subscriptions() for _, w, _ in writers.values()):  # type: ignore[attr-defined]
            if time.monotonic() > deadline:
                lonely = [t for t, (_, w, _) in writers.items() if not w.get_matched_subscriptions()]  # type: ignore[attr-defined]
                print(f"no subscriber for {lonely}", flush=True)
                return 1
            time.sleep(0.02)
        print(f"matched {len(writers)}", flush=True)
        if sys.stdin.readline().strip() != "go":
            return 1
        n = 0
        start, first = time.monotonic(), None
        for conn, t, raw in reader.messages():
            first = t if first is None else first
            delay = start + (t - first) / 1e9 / args.rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            cls, w, _ = writers[conn.topic]
            w.write(cls.deserialize(bytes(raw)))  # type: ignore[attr-defined]
            n += 1
    for _, w, kind in writers.values():
        if kind != "sensor":
            w.wait_for_acks(duration(seconds=30))  # type: ignore[attr-defined]
    print(f"played {n}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
