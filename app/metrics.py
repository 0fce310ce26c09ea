"""Prometheus metrics (served at ``/metrics``), one registry per service instance.

Frame counts and the number of connected robots are not kept here: they are read, on each scrape, from
the service that owns them (each robot's :class:`app.robot_stream.StreamStats`), so there is one count to trust.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily
from prometheus_client.registry import Collector

_LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.033, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.5)
_STAGE_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5)

FrameCounts = Callable[[], Iterable[tuple[str, Mapping[str, int]]]]
"""``(robot id, {outcome: frames})`` for each robot."""


class _Frames(Collector):
    """``semmap_frames{robot, status}``, read from the robots' counters at each scrape. An outcome a robot
    never had is left out, as a counter not yet counted is."""

    def __init__(self, counts: FrameCounts) -> None:
        self.counts = counts

    def _family(self) -> CounterMetricFamily:
        return CounterMetricFamily("semmap_frames", "Robot frames by outcome", labels=["robot", "status"])

    def describe(self) -> Iterator[CounterMetricFamily]:
        yield self._family()

    def collect(self) -> Iterator[CounterMetricFamily]:
        family = self._family()
        for robot, counts in self.counts():
            for status, n in counts.items():
                if n:
                    family.add_metric([robot, status], n)
        yield family


class Metrics:
    def __init__(self, frame_counts: FrameCounts, robots_connected: Callable[[], int]) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        r.register(_Frames(frame_counts))
        self.detections = Counter("semmap_detections", "Raw detections registered", registry=r)
        self.latency = Histogram(
            "semmap_frame_latency_seconds", "Receipt to ack, per frame", buckets=_LATENCY_BUCKETS, registry=r
        )
        self.stage = Histogram(
            "semmap_stage_seconds", "Time per frame in each stage", ["stage"], buckets=_STAGE_BUCKETS, registry=r
        )
        self.robots = Gauge("semmap_robots_connected", "Robots streaming now", registry=r)
        self.robots.set_function(lambda: float(robots_connected()))
        self.errors = Counter("semmap_stream_errors", "Error messages sent to robots", ["code"], registry=r)
        self.http_errors = Counter("semmap_http_errors", "HTTP error responses", ["status"], registry=r)

    def render(self) -> bytes:
        out: bytes = generate_latest(self.registry)
        return out
