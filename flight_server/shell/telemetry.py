"""Live Foxglove WebSocket view (foxglove-sdk), optional: enabled in [telemetry].

Publishes, throttled to `rate_hz`: /tick (the flight-log row, JSON with an inferred JSON
schema), /status (about 1 Hz) and /tf (a FrameTransform world -> robot from the estimate,
for the 3-D panel). Publishing is a few microseconds on the loop thread; the server itself
runs in the SDK's native threads. Any failure disables the view and never the flight.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from protocol import Section, encode_json, json_schema_of

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelemetryConfig:
    """enabled: start the view. host/port: WebSocket bind (loopback by default).
    rate_hz: /tick messages per second (the flight log keeps every tick)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 50.0

    @classmethod
    def from_section(cls, s: Section) -> TelemetryConfig:
        s.unknown_keys(["enabled", "host", "port", "rate_hz"])
        return cls(enabled=s.bool("enabled", False), host=s.str("host", "127.0.0.1"),
                   port=s.int("port", 8765, lo=0, hi=65535),
                   rate_hz=s.float("rate_hz", 50.0, lo=0.1, hi=1000.0))


class LiveView:
    """Foxglove WebSocket server and its channels."""

    def __init__(self, cfg: TelemetryConfig) -> None:
        self.cfg = cfg
        self._server: Any = None
        self._tick: Any = None
        self._status: Any = None
        self._tf: Any = None
        self._next = 0.0
        self.published = 0
        self.failed = False

    def start(self) -> bool:
        try:
            import foxglove  # foxglove: the optional viz extra, only with [telemetry] enabled

            self._server = foxglove.start_server(name="flight-server", host=self.cfg.host,
                                                 port=self.cfg.port)
        except Exception as exc:  # missing package, port in use, ...
            log.warning("Foxglove live view not started: %s", exc)
            self.failed = True
            return False
        log.info("Foxglove live view on ws://%s:%d", self.cfg.host, self._server.port)
        return True

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.port)

    def publish(self, now: float, row: dict[str, Any], log_time_ns: int | None = None) -> None:
        """Publish a tick row if the rate allows (now: monotonic s)."""
        if self._server is None or self.failed or now < self._next:
            return
        self._next = now + 1.0 / self.cfg.rate_hz
        try:
            import foxglove  # foxglove: the optional viz extra, only with [telemetry] enabled

            if self._tick is None:
                self._tick = foxglove.Channel("/tick", schema=json_schema_of(row))
            self._tick.log(encode_json(row), log_time=log_time_ns)
            self._publish_tf(row, log_time_ns)
            self.published += 1
        except Exception as exc:
            log.warning("Foxglove live view stopped: %s", exc)
            self.failed = True

    def _publish_tf(self, row: dict[str, Any], log_time_ns: int | None) -> None:
        est = row.get("estimate")
        if not isinstance(est, dict) or "p" not in est or "q" not in est:
            return
        from foxglove.channels import FrameTransformChannel  # foxglove: the optional viz extra
        from foxglove.messages import FrameTransform, Quaternion, Vector3  # foxglove: likewise

        p = [float(x) for x in est["p"]]
        q = [float(x) for x in est["q"]]  # [w, x, y, z]
        if self._tf is None:
            self._tf = FrameTransformChannel("/tf")
        self._tf.log(FrameTransform(parent_frame_id="world", child_frame_id="robot",
                                    translation=Vector3(x=p[0], y=p[1], z=p[2]),
                                    rotation=Quaternion(x=q[1], y=q[2], z=q[3], w=q[0])),
                     log_time=log_time_ns)

    def publish_status(self, status: dict[str, Any]) -> None:
        if self._server is None or self.failed:
            return
        try:
            import foxglove  # foxglove: the optional viz extra, only with [telemetry] enabled

            if self._status is None:
                self._status = foxglove.Channel("/status", schema=json_schema_of(status))
            self._status.log(encode_json(status))
        except Exception as exc:
            log.warning("Foxglove status channel failed: %s", exc)

    def stop(self) -> None:
        if self._server is not None:
            try:
                self._server.stop()
            finally:
                self._server = None
