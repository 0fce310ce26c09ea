"""Prometheus metrics (served at ``/metrics``), one registry per service instance."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

_LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.033, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.5)
_STAGE_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames = Counter("semmap_frames", "Robot frames by outcome", ["robot", "status"], registry=r)
        self.detections = Counter("semmap_detections", "Raw detections registered", registry=r)
        self.latency = Histogram(
            "semmap_frame_latency_seconds", "Receipt to ack, per frame", buckets=_LATENCY_BUCKETS, registry=r
        )
        self.stage = Histogram(
            "semmap_stage_seconds", "Time per frame in each stage", ["stage"], buckets=_STAGE_BUCKETS, registry=r
        )
        self.robots = Gauge("semmap_robots_connected", "Robots streaming now", registry=r)
        self.errors = Counter("semmap_stream_errors", "Error messages sent to robots", ["code"], registry=r)
        self.http_errors = Counter("semmap_http_errors", "HTTP error responses", ["status"], registry=r)

    def render(self) -> bytes:
        out: bytes = generate_latest(self.registry)
        return out
