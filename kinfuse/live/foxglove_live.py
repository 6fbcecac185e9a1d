"""`fuse --foxglove`: the fused scene served live to Foxglove over its WebSocket protocol.

foxglove-sdk's server (the maintained implementation of Foxglove's protocol) on HOST:PORT, with
the topics of the fused MCAP so one layout shows a file and a live rig alike:
/fused/scene (foxglove.SceneUpdate, kinfuse.io.fused.fused_scene), /world/sensors
(foxglove.FrameTransforms, world -> each sensor) and /fused/bodies (the fused JSONL frame
objects). JSON messages with JSON schemas, as in the MCAP. Live messages are stamped with the
wall clock at sending (log time and the Foxglove timestamps alike): Foxglove's live view runs on
the messages' log times, and a person's 200 ms lifetime counts on that clock; each entity's
metadata keeps the frame's kinfuse time ("timestamp_usec").

foxglove is imported here only, and this module only by the command given --foxglove.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import orjson

from kinfuse.errors import UsageError
from kinfuse.io.fused import (
    FRAME_TRANSFORMS_SCHEMA,
    FUSED_FRAME_SCHEMA,
    SCENE_UPDATE_SCHEMA,
    FusedFrame,
    frame_line,
    frame_transforms,
    fused_scene,
    header_record,
)
from kinfuse.skeleton import JointSet
from kinfuse.skeleton import joint_set as lookup_joint_set

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
TOPIC_SCENE = "/fused/scene"
TOPIC_SENSORS = "/world/sensors"
TOPIC_BODIES = "/fused/bodies"
# Foxglove keeps a transform history; the sensor poses do not move, so resending them once a
# second (and after each new subscription) is enough for a viewer that joins at any time.
_TF_EVERY_NS = 1_000_000_000


def parse_address(text: str, option: str = "--foxglove") -> tuple[str, int]:
    """`[HOST:]PORT` (HOST may be `[v6]`) -> (host, port); 127.0.0.1 unless a host is given."""
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]") or DEFAULT_HOST
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise UsageError(f"{option} {text!r}: expected [HOST:]PORT with a port 1-65535")
    return host, int(port)


def _subscriptions_listener(base):
    """A foxglove ServerListener counting subscribers per channel id (called on the server's
    thread): nothing is serialised for a topic nobody watches."""

    class Subscriptions(base):
        def __init__(self):
            self.lock = threading.Lock()
            self.count: dict[int, int] = {}
            self.joined = 0  # subscriptions so far: a new one gets the transforms at once

        def on_subscribe(self, client, channel):
            with self.lock:
                self.count[channel.id] = self.count.get(channel.id, 0) + 1
                self.joined += 1

        def on_unsubscribe(self, client, channel):
            with self.lock:
                self.count[channel.id] = max(0, self.count.get(channel.id, 0) - 1)

        def watched(self, channel_id: int) -> bool:
            return self.count.get(channel_id, 0) > 0

    return Subscriptions()


class FoxgloveLive:
    """A Foxglove WebSocket server showing fused frames as they come: `send(frame)` per frame,
    `close()` at the end. A port in use (or a host that cannot be bound) is a UsageError."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 sensor_to_world: dict[str, np.ndarray] | None = None,
                 joint_set: JointSet | str = "k4abt32", name: str = "kinfuse fuse"):
        import foxglove
        from foxglove.websocket import ServerListener

        self.js = lookup_joint_set(joint_set) if isinstance(joint_set, str) else joint_set
        self.poses = {s: np.asarray(T, float) for s, T in (sensor_to_world or {}).items()}
        self.sensors = list(self.poses)
        self.frames_sent = 0
        # an own context: these channels reach this server only (not an MCAP sink elsewhere)
        self._ctx = foxglove.Context()

        def channel(topic, schema, **meta):
            return foxglove.Channel(topic, schema=foxglove.Schema(
                name=schema["title"], encoding="jsonschema", data=orjson.dumps(schema)),
                message_encoding="json", context=self._ctx, metadata=meta or None)

        header = orjson.dumps(header_record(self.js, self.sensors)).decode()
        self._scene = channel(TOPIC_SCENE, SCENE_UPDATE_SCHEMA)
        self._tf = channel(TOPIC_SENSORS, FRAME_TRANSFORMS_SCHEMA)
        self._bodies = channel(TOPIC_BODIES, FUSED_FRAME_SCHEMA, header=header)
        self._subs = _subscriptions_listener(ServerListener)
        self._tf_sent_ns = None
        self._tf_joined = 0
        try:
            self._server = foxglove.start_server(name=name, host=host, port=int(port),
                                                 context=self._ctx, server_listener=self._subs)
        except RuntimeError as e:  # foxglove-sdk's bind failures ("Address already in use")
            reason = str(e).split(": ", 1)[-1]
            raise UsageError(f"--foxglove {host}:{port}: cannot serve there ({reason})") from None
        self.host, self.port = host, self._server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def subscribers(self, topic: str = TOPIC_SCENE) -> int:
        """How many clients watch `topic` now (the fuse summary may report viewers)."""
        ch = {TOPIC_SCENE: self._scene, TOPIC_SENSORS: self._tf, TOPIC_BODIES: self._bodies}[topic]
        return self._subs.count.get(ch.id(), 0)

    def send(self, frame: FusedFrame) -> None:
        """Show one fused frame (people as spheres and bones, the sensors' poses)."""
        now_ns = time.time_ns()
        stamp_usec = now_ns // 1000
        subs = self._subs
        if subs.watched(self._tf.id()) and (
                self._tf_sent_ns is None or subs.joined != self._tf_joined
                or now_ns - self._tf_sent_ns >= _TF_EVERY_NS):
            self._tf_joined = subs.joined
            self._tf_sent_ns = now_ns
            self._tf.log(orjson.dumps(frame_transforms(self.poses, self.sensors, stamp_usec)),
                         log_time=now_ns)
        if subs.watched(self._scene.id()):
            scene = fused_scene(frame, self.js, stamp_usec)
            tag = [{"key": "timestamp_usec", "value": str(int(frame.timestamp_usec))}]
            for entity in scene["entities"]:
                entity["metadata"] = tag
            self._scene.log(orjson.dumps(scene), log_time=now_ns)
        if subs.watched(self._bodies.id()):
            self._bodies.log(frame_line(frame)[:-1], log_time=now_ns)
        self.frames_sent += 1

    def close(self) -> None:
        server, self._server = getattr(self, "_server", None), None
        if server is not None:
            server.stop()
        for ch in (self._scene, self._tf, self._bodies):
            ch.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
