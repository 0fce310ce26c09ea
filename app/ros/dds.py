"""The live bridge on DDS itself (``semmap ros2 dds-bridge``): ROS 2 on the wire, no ROS installation.

ROS 2 nodes talk DDS (RTPS over UDP). This bridge joins the ROS 2 domain with Cyclone DDS (the
``cyclonedds`` package from PyPI) as a plain DDS participant, with the ROS 2 topic names (``rt/...``)
and DDS type names of :mod:`app.ros._idl`, and does what the rclpy node (:mod:`app.ros.bridge`)
does, through the same :class:`~app.ros.bridge.BridgeCore` (the bag reader's conversion and pairing),
the same sender (:class:`app.client.RobotClient`, newest frame wins on a slow link) and the same
landmark messages (:func:`~app.ros.bridge.landmark_messages`):

- subscribes to the depth and colour images and both camera infos with sensor-data QoS (best
  effort, volatile, keep last ``history``), ``/tf`` as tf2's listener does (reliable, volatile,
  keep last 100) and ``/tf_static`` (reliable, transient local: the static transforms published
  before the bridge started arrive too), and to the edge detections (reliable);
- republishes the map's landmarks every ``publish_period`` as ``visualization_msgs/MarkerArray`` and
  ``vision_msgs/Detection3DArray`` (reliable, transient local, keep last 1), and with a goal query
  the answer's goal as ``geometry_msgs/PoseStamped`` on ``/semmap/goal``.

Not done: Nav2's ``NavigateToPose`` action (the ROS 2 action protocol over DDS), and the
``ros_discovery_info`` graph topic, so ``ros2 node list`` does not show the bridge (``ros2 topic
list`` shows its topics). Samples taken in one wake-up are handled in the order they were written
(source timestamp), so an image never overtakes the TF or detections published before it.
Cyclone DDS reads its configuration from ``CYCLONEDDS_URI`` (``--loopback``: this host only, see
:func:`loopback_config`) and the domain from ``ROS_DOMAIN_ID``, as a ROS 2 node on rmw_cyclonedds does.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from app.ros._export import DETECTIONS3D_TOPIC, MARKERS_TOPIC
from app.ros.bridge import BridgeCore, _Sender, goal_pose_fields, landmark_messages, query_answer
from engine.stamps import to_ros_time

log = logging.getLogger("semmap.ros2.dds")

GOAL_TOPIC = "/semmap/goal"
SENSOR_DEPTH = 5
"""rclcpp's SensorDataQoS: best effort, volatile, keep last 5."""
TF_DEPTH = 100
"""tf2_ros's DynamicListenerQoS / StaticListenerQoS depth."""


def loopback_config(max_participants: int = 32) -> str:
    """A Cyclone DDS configuration (for ``CYCLONEDDS_URI``) that keeps to this host: the loopback
    interface only, no multicast, participants found by unicast on 127.0.0.1 (each takes a free
    participant index, up to ``max_participants`` on the host and domain)."""
    return (
        '<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface name="lo"/></Interfaces>'
        "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
        f"<MaxAutoParticipantIndex>{int(max_participants)}</MaxAutoParticipantIndex>"
        '<Peers><Peer Address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>'
    )


def qos(kind: str, depth: int = SENSOR_DEPTH, reader: bool = True) -> Any:
    """The QoS ROS 2 uses for ``kind``: ``sensor`` (SensorDataQoS), ``reliable`` (rclcpp's default profile,
    volatile), ``latched`` (reliable, transient local). Writers send XCDR1 (what rmw_cyclonedds sends);
    readers take XCDR1 and XCDR2."""
    from cyclonedds.core import Policy, Qos
    from cyclonedds.util import duration

    rep = Policy.DataRepresentation(use_cdrv0_representation=True, use_xcdrv2_representation=reader)
    if kind == "sensor":
        return Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(depth), rep)
    reliable = Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100))
    if kind == "reliable":
        return Qos(reliable, Policy.Durability.Volatile, Policy.History.KeepLast(depth), rep)
    if kind == "latched":
        return Qos(reliable, Policy.Durability.TransientLocal, Policy.History.KeepLast(depth), rep)
    raise ValueError(f"unknown QoS kind {kind!r}")


def to_idl(msgtype: str, fields: Any) -> Any:
    """The IDL sample of ``msgtype`` (``visualization_msgs/msg/MarkerArray``) with ``fields`` (a dict with ROS
    field names, missing ones at their defaults), built through rosbags' message class and its CDR: the
    bytes the IDL struct then writes are the bytes rosbags would record."""
    from app.ros._idl import IDL_TYPES
    from app.ros._types import to_ros, typestore

    store = typestore()
    return IDL_TYPES[msgtype].deserialize(bytes(store.serialize_cdr(to_ros(msgtype, fields, store), msgtype)))


@dataclass
class Subscription:
    """One input of the bridge: the BridgeCore input ``name``, the ROS topic, its message type and QoS kind."""

    name: str
    topic: str
    msgtype: str
    kind: str
    depth: int


def subscriptions(args: Any) -> list[Subscription]:
    """What the bridge subscribes to, from the command's arguments."""
    image = "sensor_msgs/msg/Image"
    compressed = "sensor_msgs/msg/CompressedImage"
    info = "sensor_msgs/msg/CameraInfo"
    h = int(args.history)
    subs = [
        Subscription("tf_static", "/tf_static", "tf2_msgs/msg/TFMessage", "latched", TF_DEPTH),
        Subscription("tf", "/tf", "tf2_msgs/msg/TFMessage", "reliable", max(TF_DEPTH, h)),
        Subscription("camera_info", args.camera_info_topic, info, "sensor", h),
        Subscription("depth", args.depth_topic, compressed if args.depth_compressed else image, "sensor", h),
    ]
    if args.depth_camera_info_topic and args.depth_camera_info_topic != args.camera_info_topic:
        # the depth's own camera_info; for aligned depth the same camera model as the colour's (the first one wins)
        subs.insert(2, Subscription("camera_info", args.depth_camera_info_topic, info, "sensor", h))
    if not args.no_color:
        subs.append(
            Subscription("color", args.color_topic, compressed if args.color_compressed else image, "sensor", h)
        )
    if args.detections_topic:
        subs.append(Subscription("detections", args.detections_topic, "std_msgs/msg/String", "reliable", max(h, 10)))
    return subs


@dataclass
class BridgeStatus:
    matched: int = 0
    depth_images: int = 0
    waiting: int = 0
    posed: int = 0
    sent: int = 0
    accepted: int = 0
    dropped_on_robot: int = 0
    landmarks: int = 0
    unusable: int = 0
    dropped: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        parts = [
            f"{self.matched} publishers matched",
            f"{self.depth_images} depth images",
            f"{self.posed} frames posed",
            f"{self.sent} sent",
            f"{self.accepted} accepted",
            f"{self.dropped_on_robot} dropped on the robot",
            f"{self.landmarks} landmarks",
        ]
        if self.waiting:
            parts.append(f"{self.waiting} before camera info and /tf_static")
        if self.unusable:
            parts.append(f"{self.unusable} unusable messages")
        if self.dropped:
            parts.append("not posed: " + ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())))
        return "dds-bridge: " + ", ".join(parts)


class DdsBridge:
    """The participant, its readers and writers, and three threads: DDS in (readers -> BridgeCore ->
    sender queue), the sender (:class:`~app.ros.bridge._Sender`), the landmark publisher."""

    def __init__(self, args: Any) -> None:
        from cyclonedds.core import GuardCondition, InstanceState, ReadCondition, SampleState, ViewState, WaitSet
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from app.ros._idl import IDL_TYPES, dds_topic

        self.args = args
        self.core = BridgeCore(
            args.map, args.fixed_frame, args.slop, args.tf_wait,
            use_detections=args.detections_topic is not None, client="semmap ros2 dds-bridge",
        )  # fmt: skip
        self.sender = _Sender(args.url, args.robot_id, args.api_key, window=args.window, maxsize=args.queue)
        self.participant = DomainParticipant(int(args.domain))
        self._topics: dict[str, Any] = {}

        def topic(name: str, msgtype: str) -> Any:
            key = dds_topic(name)
            if key not in self._topics:
                self._topics[key] = Topic(self.participant, key, IDL_TYPES[msgtype])
            return self._topics[key]

        self.subs = subscriptions(args)
        self.readers: list[tuple[Subscription, Any]] = [
            (s, DataReader(self.participant, topic(s.topic, s.msgtype), qos=qos(s.kind, s.depth))) for s in self.subs
        ]
        self.waitset = WaitSet(self.participant)
        mask = SampleState.Any | ViewState.Any | InstanceState.Any
        self._conditions = [ReadCondition(r, mask) for _, r in self.readers]
        for c in self._conditions:
            self.waitset.attach(c)
        self.wake = GuardCondition(self.participant)
        self.waitset.attach(self.wake)
        latched = qos("latched", 1, reader=False)
        self.pub_markers = DataWriter(
            self.participant, topic(MARKERS_TOPIC, "visualization_msgs/msg/MarkerArray"), qos=latched
        )
        self.pub_dets = DataWriter(
            self.participant, topic(DETECTIONS3D_TOPIC, "vision_msgs/msg/Detection3DArray"), qos=latched
        )
        self.pub_goal = (
            DataWriter(self.participant, topic(args.goal_topic, "geometry_msgs/msg/PoseStamped"), qos=latched)
            if args.goal_query
            else None
        )
        self.stop = threading.Event()
        self._stop_publishing = threading.Event()
        self.unusable = 0
        self.landmarks = 0
        self.markers_published = 0
        self.goal: dict[str, Any] | None = None
        self._warned: set[str] = set()
        self._rx = threading.Thread(target=self._receive, daemon=True, name="semmap-dds-in")
        self._pub = threading.Thread(target=self._publish_loop, daemon=True, name="semmap-dds-publish")

    # ------------------------------------------------------------------ in
    def start(self) -> None:
        self.sender.thread.start()
        self._rx.start()
        self._pub.start()

    def _receive(self) -> None:
        from cyclonedds.internal import InvalidSample
        from cyclonedds.util import duration

        while not self.stop.is_set():
            self.waitset.wait(duration(milliseconds=500))
            batch: list[tuple[int, int, str, Any]] = []
            for sub, reader in self.readers:
                for s in reader.take(N=1000):
                    if not isinstance(s, InvalidSample):
                        batch.append((int(s.sample_info.source_timestamp), len(batch), sub.name, s))
            batch.sort(key=lambda b: (b[0], b[1]))  # in the order written: no image overtakes earlier TF
            for _, _, name, msg in batch:
                self._push(name, msg)

    def _push(self, name: str, msg: Any) -> None:
        try:
            frames = self.core.push(name, msg)
        except Exception as exc:  # a message semmap cannot use must not stop the bridge
            self.unusable += 1
            self._warn_once(f"unusable:{name}", f"{name}: {exc}")
            return
        if self.sender.hello is None:
            self.sender.hello = self.core.hello()
        for f in frames:
            self.sender.put(f)

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)

    # ------------------------------------------------------------------ out
    def publish_once(self) -> None:
        """Republish the map's landmarks (and the goal, when the query has one) now."""
        stamp = time.time_ns()
        records, markers, dets = landmark_messages(
            self.args.url, self.args.map, self.args.api_key, self.args.fixed_frame, stamp
        )
        self.pub_markers.write(to_idl("visualization_msgs/msg/MarkerArray", markers))
        self.pub_dets.write(to_idl("vision_msgs/msg/Detection3DArray", dets))
        self.landmarks = len(records)
        self.markers_published += 1
        if self.pub_goal is not None and records:
            answer = query_answer(self.args.url, self.args.map, self.args.goal_query, self.args.robot_id,
                                  self.args.api_key)  # fmt: skip
            goal = goal_pose_fields(answer)
            if goal is None:
                self._warn_once("goal", f"query {self.args.goal_query!r} gave no goal: {answer.get('message', '')}")
            elif goal != self.goal:
                self.goal = goal
                fields = {**goal, "header": {**goal["header"], "stamp": to_ros_time(stamp)}}
                self.pub_goal.write(to_idl("geometry_msgs/msg/PoseStamped", fields))
                log.info("goal for %r: %s", self.args.goal_query, goal["pose"])

    def _publish_loop(self) -> None:
        from app.client import ClientError

        while not self._stop_publishing.wait(self.args.publish_period):
            try:
                self.publish_once()
            except (ClientError, OSError) as exc:
                self._warn_once(f"landmarks:{exc}", f"landmarks: {exc}")

    # ------------------------------------------------------------------ status, shutdown
    def status(self) -> BridgeStatus:
        asm = self.core.assembler
        stats = self.sender.client.stats if self.sender.client is not None else None
        for sub, reader in self.readers:
            bad = reader.get_requested_incompatible_qos_status()
            if bad.total_count:
                self._warn_once(
                    f"qos:{sub.topic}", f"{sub.topic}: a publisher's QoS is incompatible with {sub.kind} QoS"
                )
        return BridgeStatus(
            matched=sum(len(r.get_matched_publications()) for _, r in self.readers),
            depth_images=(asm.stats.depth_images if asm is not None else 0) + self.core.waiting,
            waiting=self.core.waiting,
            posed=asm.stats.frames if asm is not None else 0,
            sent=stats.sent if stats is not None else 0,
            accepted=stats.accepted if stats is not None else 0,
            dropped_on_robot=self.sender.dropped,
            landmarks=self.landmarks,
            unusable=self.unusable,
            dropped=dict(asm.stats.dropped) if asm is not None else {},
        )

    def shutdown(self, timeout: float = 60.0) -> dict[str, Any]:
        """Stop reading, send the frames still waiting for TF and everything queued, publish the landmarks a
        last time and wait until the subscribers have them; returns the summary."""
        from cyclonedds.util import duration

        from app.client import ClientError

        self.stop.set()
        self.wake.set(True)
        self._rx.join(timeout)
        for f in self.core.flush():
            self.sender.put(f)
        self.sender.finish(timeout)
        self._stop_publishing.set()
        self._pub.join(timeout)
        try:
            self.publish_once()
        except (ClientError, OSError) as exc:
            log.warning("landmarks: %s", exc)
        for w in (self.pub_markers, self.pub_dets, self.pub_goal):
            if w is not None:
                with contextlib.suppress(Exception):
                    w.wait_for_acks(duration(seconds=5))
        st = self.status()
        client = self.sender.client
        return {
            "map": self.args.map,
            "domain": int(self.args.domain),
            "depth_images": st.depth_images,
            "waiting_for_camera": st.waiting,
            "frames_posed": st.posed,
            "not_posed": st.dropped,
            "sent": st.sent,
            "accepted": st.accepted,
            "dropped_by_server": client.stats.dropped if client is not None else 0,
            "rejected_by_server": client.stats.rejected if client is not None else 0,
            "dropped_on_robot": st.dropped_on_robot,
            "unusable_messages": st.unusable,
            "dds_samples_lost": sum(r.get_sample_lost_status().total_count for _, r in self.readers),
            "landmarks": st.landmarks,
            "markers_published": self.markers_published,
            "goal": self.goal,
        }


def run_dds_bridge(args: Any) -> dict[str, Any]:
    """The command: run until SIGINT/SIGTERM, print a status line when it changes (at most every
    ``args.status_period`` s), then shut down cleanly; returns the summary (also printed)."""
    from app.ros._replay import ensure_server_map

    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    if args.loopback:
        os.environ["CYCLONEDDS_URI"] = loopback_config()
    ensure_server_map(args.url, args.map, args.api_key)
    bridge = DdsBridge(args)
    stop = threading.Event()
    previous: dict[int, Any] = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        bridge.start()
        print(
            f"dds-bridge: domain {args.domain}, {len(bridge.readers)} subscriptions "
            f"({', '.join(s.topic for s in bridge.subs)}), streaming to {args.url} map {args.map!r}",
            flush=True,
        )
        last = ""
        while not stop.wait(args.status_period):
            line = bridge.status().line()
            if line != last:
                print(line, flush=True)
                last = line
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    summary = bridge.shutdown()
    print(bridge.status().line(), flush=True)
    print("dds-bridge: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in summary.items() if k != "goal"))
    return summary
