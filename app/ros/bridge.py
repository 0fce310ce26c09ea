"""The live ROS 2 bridge (``semmap ros2 bridge``): camera + TF in, frames to the service, landmarks out.

A thin rclpy shell (:func:`run_bridge`, which alone imports rclpy and ROS 2 message packages) around
:class:`BridgeCore`, which is plain Python: it turns ROS 2 messages into protocol messages with the
bag reader's conversion and pairing code (:class:`app.ros.FrameAssembler`), so it is tested by
feeding it a bag's messages through rosbags' classes (the same field names as rclpy's). The shell
subscribes with sensor-data QoS (best effort, keep last 5) to the images and camera info, reliable
to ``/tf`` and transient-local to ``/tf_static``; streams with :class:`app.client.RobotClient`
(the newest frame wins when the link is slow); polls the map's landmarks and republishes them as
``visualization_msgs/MarkerArray`` and ``vision_msgs/Detection3DArray``; with ``--goal-query`` it
asks the service and sends the answer's goal to Nav2's ``NavigateToPose``.
It has not been run against a live ROS 2 system (see the README).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from app.protocol import hello_message, tf_fields
from app.ros._bag import FrameAssembler, StaticCamera
from app.ros._convert import TFSample, intrinsics_from_camera_info, tf_samples
from app.ros._export import detection3d_array, marker_array
from app.ros._replay import protocol_frame
from engine.camera import CameraIntrinsics
from engine.transforms import compose

log = logging.getLogger("semmap.ros2")


class BridgeCore:
    """ROS 2 messages in, protocol messages out; no ROS imports. Depth images before the first
    CameraInfo and the camera's static TF are counted in ``waiting`` and not sent."""

    def __init__(
        self,
        map_name: str,
        fixed_frame: str = "map",
        slop_s: float = 0.02,
        wait_s: float = 0.1,
        use_detections: bool = False,
        depth_encoding: str | None = None,
        client: str = "semmap ros2 bridge",
    ) -> None:
        self.map_name = map_name
        self.client = client
        self.fixed_frame = fixed_frame
        self.slop_ns, self.wait_ns = int(slop_s * 1e9), int(wait_s * 1e9)
        self.use_detections = use_detections
        self.depth_encoding = depth_encoding
        self.intrinsics: CameraIntrinsics | None = None
        self.camera_frame = ""
        self.static: dict[str, TFSample] = {}
        self.assembler: FrameAssembler | None = None
        self.waiting = 0
        self._carry: list[dict[str, Any]] = []
        self._early_tf: deque[Any] = deque(maxlen=5000)  # /tf before the camera is known (about 10 s at 500 Hz)

    def on_camera_info(self, msg: Any) -> None:
        if self.intrinsics is None:
            self.intrinsics = intrinsics_from_camera_info(msg)
            self.camera_frame = str(msg.header.frame_id).lstrip("/")

    def on_tf_static(self, msg: Any) -> None:
        for s in tf_samples(msg, static=True):
            self.static[s.child] = s
            if self.assembler is not None:
                self.assembler.add_static(s)

    def static_camera(self) -> StaticCamera | None:
        frame, T = self.camera_frame, np.eye(4)
        while frame in self.static:
            T = compose(self.static[frame].T, T)
            frame = self.static[frame].parent
        return StaticCamera(frame, self.camera_frame, T) if frame != self.camera_frame else None

    def hello(self) -> dict[str, Any] | None:
        """The ``hello`` once camera info, the camera's static TF and the depth encoding are known."""
        cam = self.static_camera() if self.intrinsics is not None else None
        if cam is None or self.intrinsics is None or self.depth_encoding is None:
            return None
        return hello_message(
            self.map_name,
            self.intrinsics,
            cam.T_base_camera,
            camera_frame=cam.camera,
            base_frame=cam.base,
            fixed_frame=self.fixed_frame,
            depth_encoding=self.depth_encoding,
            client=self.client,
        )

    def _ready(self) -> FrameAssembler | None:
        if self.assembler is None and self.intrinsics is not None and self.static_camera() is not None:
            self.assembler = FrameAssembler(
                self.intrinsics,
                self.fixed_frame,
                self.camera_frame,
                list(self.static.values()),
                self.slop_ns,
                self.wait_ns,
                use_detections=self.use_detections,
            )
            for msg in self._early_tf:
                self.assembler.push("tf", msg)
            self._early_tf.clear()
        return self.assembler

    def push(self, name: str, msg: Any) -> list[dict[str, Any]]:
        """``name`` is "depth", "color", "detections", "tf", "tf_static" or "camera_info"; returns the
        ``frame`` messages now ready (posed; frames without a pose are skipped, their TF carried on)."""
        if name == "camera_info":
            self.on_camera_info(msg)
            return []
        if name == "tf_static":
            self.on_tf_static(msg)
            return []
        if name == "depth" and self.depth_encoding is None:
            enc = str(getattr(msg, "format", None) or msg.encoding)
            self.depth_encoding = "32FC1" if enc.startswith("32FC1") else "16UC1"
        asm = self._ready()
        if asm is None:
            if name == "tf":
                self._early_tf.append(msg)
            self.waiting += name == "depth"
            return []
        return self._posed(asm.push(name, msg))

    def flush(self) -> list[dict[str, Any]]:
        """The frames still waiting for TF (at shutdown, or the end of a recording)."""
        return self._posed(self.assembler.flush()) if self.assembler is not None else []

    def _posed(self, frames: list[Any]) -> list[dict[str, Any]]:
        out = []
        for f in frames:
            self._carry += [tf_fields(s.parent, s.child, s.stamp_ns, s.T) for s in f.tf]
            if f.T_map_camera is None:
                continue
            assert self.depth_encoding is not None
            out.append(protocol_frame(f, self.depth_encoding, self._carry))
            self._carry = []
        return out


def goal_pose_fields(answer: Mapping[str, Any]) -> dict[str, Any] | None:
    """``geometry_msgs/PoseStamped`` fields (no stamp) of a query answer's PoseStamped-shaped ``goal``."""
    goal = answer.get("goal")
    if not isinstance(goal, Mapping) or "pose" not in goal:
        return None
    header = dict(goal.get("header") or {})
    header.setdefault("frame_id", "map")
    pose = goal["pose"]
    return {
        "header": {"frame_id": str(header["frame_id"])},
        "pose": {
            "position": {k: float(pose["position"].get(k, 0.0)) for k in ("x", "y", "z")},
            "orientation": {k: float(pose["orientation"][k]) for k in ("x", "y", "z", "w")},
        },
    }


def navigate_goal_fields(answer: Mapping[str, Any]) -> dict[str, Any] | None:
    """``nav2_msgs/action/NavigateToPose`` goal fields from a query answer's PoseStamped-shaped ``goal``."""
    pose = goal_pose_fields(answer)
    return None if pose is None else {"pose": pose, "behavior_tree": ""}


def query_answer(url: str, map_name: str, query: str, robot_id: str, api_key: str | None) -> dict[str, Any]:
    """The service's answer to ``query``, starting at ``robot_id``'s live pose."""
    import urllib.parse

    from app.client import rest

    q = urllib.parse.urlencode({"q": query, "robot_id": robot_id})
    answer: dict[str, Any] = rest(url, "GET", f"/api/v1/maps/{map_name}/query?{q}", api_key)
    return answer


def landmark_messages(
    url: str, map_name: str, api_key: str | None, frame_id: str, stamp_ns: int
) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, Any]]:
    """The map's landmark records and, made from them, the ``MarkerArray`` (a DELETEALL first: the whole set
    is republished) and ``Detection3DArray`` field dicts both bridges publish."""
    from app.client import rest

    records: list[dict[str, Any]] = rest(url, "GET", f"/api/v1/maps/{map_name}/landmarks", api_key)
    return (
        records,
        marker_array(records, frame_id, stamp_ns, clear=True),
        detection3d_array(records, frame_id, stamp_ns),
    )


class _Sender:
    """A thread with its own event loop: connects when ``hello`` is known, sends queued frames with a
    window of unacknowledged ones, reconnects with backoff; the newest frame wins a full queue."""

    def __init__(self, url: str, robot_id: str, api_key: str | None, window: int = 4, maxsize: int = 4) -> None:
        self.url, self.robot_id, self.api_key, self.window = url, robot_id, api_key, window
        self.frames: queue.Queue[dict[str, Any]] = queue.Queue(maxsize)
        self.hello: dict[str, Any] | None = None
        self.dropped = 0
        self.stop = threading.Event()
        self.closing = threading.Event()
        self.client: Any = None
        """The :class:`app.client.RobotClient` once connected (its ``stats``: sent, accepted, dropped...)."""
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True, name="semmap-sender")

    def finish(self, timeout: float = 60.0) -> None:
        """Send what is queued, wait for its acks, say bye (``stop`` instead drops the queue)."""
        self.closing.set()
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(10.0)

    def put(self, frame: dict[str, Any]) -> None:
        while True:
            try:
                self.frames.put_nowait(frame)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self.frames.get_nowait()
                    self.dropped += 1

    async def _run(self) -> None:
        from app.client import ClientError, RobotClient, reconnect

        while self.hello is None and not self.stop.is_set() and not self.closing.is_set():
            await asyncio.sleep(0.1)
        if self.hello is None:
            return
        client = RobotClient(self.url, self.robot_id, self.hello, self.api_key)
        self.client = client
        await reconnect(client, 3600.0, RuntimeError("starting"))
        loop = asyncio.get_running_loop()
        while not self.stop.is_set():
            try:
                frame = await loop.run_in_executor(None, lambda: self.frames.get(timeout=0.5))
            except queue.Empty:
                if self.closing.is_set():
                    break
                continue
            try:
                await client.wait_window(self.window)
                if not client.connected:
                    raise ConnectionError("connection lost")
                await client.send(frame)
            except (ConnectionError, ClientError, OSError) as exc:
                await reconnect(client, 3600.0, exc)
        await client.close()


def run_bridge(args: Any) -> int:  # pragma: no cover - needs a ROS 2 installation
    """The node: ``args`` as parsed by ``semmap ros2 bridge``."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from rosidl_runtime_py.set_message import set_message_fields
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from std_msgs.msg import String
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import MarkerArray

    from app.client import ClientError
    from app.ros._replay import ensure_server_map

    try:
        from vision_msgs.msg import Detection3DArray
    except ImportError:
        Detection3DArray = None
    logging.basicConfig(level=logging.INFO)
    ensure_server_map(args.url, args.map, args.api_key)
    core = BridgeCore(args.map, args.fixed_frame, args.slop, use_detections=args.detections_topic is not None)
    sender = _Sender(args.url, args.robot_id, args.api_key)
    sender.thread.start()
    lock = threading.Lock()
    rclpy.init()
    node = Node("semmap_bridge")

    def handler(name: str) -> Any:
        def on_msg(msg: Any) -> None:
            with lock:
                frames = core.push(name, msg)
                if sender.hello is None:
                    sender.hello = core.hello()
            for f in frames:
                sender.put(f)

        return on_msg

    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(
        CompressedImage if args.depth_compressed else Image, args.depth_topic, handler("depth"), qos_profile_sensor_data
    )
    if not args.no_color:
        node.create_subscription(
            CompressedImage if args.color_compressed else Image,
            args.color_topic,
            handler("color"),
            qos_profile_sensor_data,
        )
    node.create_subscription(CameraInfo, args.camera_info_topic, handler("camera_info"), qos_profile_sensor_data)
    node.create_subscription(TFMessage, "/tf", handler("tf"), reliable)
    node.create_subscription(TFMessage, "/tf_static", handler("tf_static"), latched)
    if args.detections_topic:
        node.create_subscription(String, args.detections_topic, handler("detections"), reliable)
    pub_markers = node.create_publisher(MarkerArray, "/semmap/landmarks/markers", latched)
    pub_dets = (
        node.create_publisher(Detection3DArray, "/semmap/landmarks/detections", latched) if Detection3DArray else None
    )
    if pub_dets is None:
        node.get_logger().warning("vision_msgs is not installed: Detection3DArray is not published")

    def publish_loop() -> None:
        goal_sent = False
        while not sender.stop.is_set():
            try:
                records, markers, dets = landmark_messages(
                    args.url, args.map, args.api_key, args.fixed_frame, time.time_ns()
                )
                m = MarkerArray()
                set_message_fields(m, markers)
                pub_markers.publish(m)
                if pub_dets is not None:
                    d = Detection3DArray()
                    set_message_fields(d, dets)
                    pub_dets.publish(d)
                if args.goal_query and not goal_sent and records:
                    goal_sent = _send_goal(node, args)
            except (ClientError, OSError) as exc:
                node.get_logger().warning(f"landmarks: {exc}")
            sender.stop.wait(args.publish_period)

    threading.Thread(target=publish_loop, daemon=True, name="semmap-publish").start()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        sender.stop.set()
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"frames dropped on the robot (the link was slower than the camera): {sender.dropped}")
    return 0


def _send_goal(node: Any, args: Any) -> bool:  # pragma: no cover - needs a ROS 2 installation
    """Ask the service ``--goal-query`` and send the goal to Nav2 (once)."""
    from nav2_msgs.action import NavigateToPose
    from rclpy.action import ActionClient
    from rosidl_runtime_py.set_message import set_message_fields

    answer = query_answer(args.url, args.map, args.goal_query, args.robot_id, args.api_key)
    fields = navigate_goal_fields(answer)
    if fields is None:
        node.get_logger().warning(f"query {args.goal_query!r} gave no goal: {answer.get('message', answer)}")
        return False
    client = ActionClient(node, NavigateToPose, args.nav2_action)
    if not client.wait_for_server(timeout_sec=5.0):
        node.get_logger().warning(f"Nav2 action server {args.nav2_action!r} is not up")
        return False
    goal = NavigateToPose.Goal()
    set_message_fields(goal, fields)
    goal.pose.header.stamp = node.get_clock().now().to_msg()
    client.send_goal_async(goal)
    node.get_logger().info(f"sent {args.goal_query!r} goal to {args.nav2_action}: {fields['pose']['pose']}")
    return True
