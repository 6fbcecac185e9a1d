"""fuse --foxglove: a WebSocket client on 127.0.0.1 speaking Foxglove's protocol (the
subprotocol foxglove-sdk's server selects) is advertised the fused scene and the sensors'
transforms, subscribes, and decodes the people of the real fused frames sent."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
from pathlib import Path

import numpy as np
import pytest

from kinfuse.errors import UsageError
from kinfuse.geometry import quat_to_matrix
from kinfuse.io.extrinsics import read_extrinsics
from kinfuse.io.fused import FusedReader
from kinfuse.skeleton import Confidence

pytest.importorskip("foxglove")
websockets_client = pytest.importorskip("websockets.asyncio.client")

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
# Foxglove's WebSocket subprotocols: the SDK's and the original ws-protocol's
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
TIMEOUT_S = 30  # loose: two cores shared by every process


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    """sample_data fused for real (true extrinsics): 40 frames with two people, and the poses."""
    from kinfuse.fuse import fuse_streams

    out = tmp_path_factory.mktemp("fox") / "fused.jsonl"
    ext = SAMPLE / "truth" / "extrinsics.json"
    fuse_streams([str(p) for p in sorted(SAMPLE.glob("*.bodies.jsonl"))], ext, str(out))
    with FusedReader(out) as r:
        frames = [f for f in r if f.n_people >= 2][:40]
        js = r.info.joint_set
    assert len(frames) == 40
    return frames, read_extrinsics(ext).sensor_to_world, js


class Client:
    """The protocol's client side: JSON ops as text, Message Data as binary (opcode 0x01,
    uint32 subscription id, uint64 log time ns, payload; little-endian)."""

    def __init__(self, ws):
        self.ws = ws
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.by_sub: dict[int, str] = {}
        self.messages: dict[str, list[tuple[int, dict]]] = {}
        self.server_info = None

    async def advertised(self, topics) -> None:
        while not set(topics) <= set(self.channels):
            await self._one()

    async def subscribe(self, topics) -> None:
        subs = []
        for k, topic in enumerate(topics):
            self.by_sub[100 + k] = topic
            subs.append({"id": 100 + k, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def until(self, done) -> None:
        while not done():
            await self._one()

    async def _one(self) -> None:
        msg = await self.ws.recv()
        if isinstance(msg, str):
            op = json.loads(msg)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})
            return
        assert msg[0] == 0x01, f"unexpected binary opcode {msg[0]}"
        sub, log_ns = struct.unpack_from("<IQ", msg, 1)
        topic = self.by_sub[sub]
        assert self.channels[topic]["encoding"] == "json"
        self.messages.setdefault(topic, []).append((log_ns, json.loads(msg[13:])))


async def _wait(cond, what: str) -> None:
    for _ in range(TIMEOUT_S * 100):
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def _connect(port: int):
    return websockets_client.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                     open_timeout=TIMEOUT_S, max_size=None)


def _people(scene: dict) -> dict[int, np.ndarray]:
    """id -> the joint spheres' positions (mm) of a decoded foxglove.SceneUpdate."""
    out = {}
    for e in scene["entities"]:
        assert e["frame_id"] == "world" and e["id"].startswith("person/")
        out[int(e["id"].split("/", 1)[1])] = np.array(
            [[s["pose"]["position"][k] for k in "xyz"] for s in e["spheres"]]) * 1000.0
    return out


def test_a_foxglove_client_decodes_the_people_and_the_sensors_sent(fused):
    from kinfuse.live.foxglove_live import FoxgloveLive

    frames, poses, js = fused
    port = _free_port()

    async def session():
        async with _connect(port) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            client = Client(ws)
            await asyncio.wait_for(client.advertised(["/fused/scene", "/world/sensors"]),
                                   TIMEOUT_S)
            assert client.server_info is not None
            scene_ch, tf_ch = client.channels["/fused/scene"], client.channels["/world/sensors"]
            assert scene_ch["schemaName"] == "foxglove.SceneUpdate"
            assert tf_ch["schemaName"] == "foxglove.FrameTransforms"
            assert scene_ch["schemaEncoding"] == tf_ch["schemaEncoding"] == "jsonschema"
            assert json.loads(scene_ch["schema"])["title"] == "foxglove.SceneUpdate"
            await client.subscribe(["/fused/scene", "/world/sensors"])
            await _wait(lambda: live.subscribers("/fused/scene") == 1
                        and live.subscribers("/world/sensors") == 1, "the subscriptions")
            for f in frames:
                live.send(f)
                await asyncio.sleep(0.002)
            await asyncio.wait_for(client.until(
                lambda: len(client.messages.get("/fused/scene", [])) == len(frames)
                and client.messages.get("/world/sensors")), TIMEOUT_S)
            return client

    live = FoxgloveLive("127.0.0.1", port, sensor_to_world=poses, joint_set=js)
    try:
        assert live.url == f"ws://127.0.0.1:{port}"
        client = asyncio.run(asyncio.wait_for(session(), 2 * TIMEOUT_S))
    finally:
        live.close()

    scenes = client.messages["/fused/scene"]
    assert [t for t, _ in scenes] == sorted(t for t, _ in scenes)  # in order, on one clock
    for f, (log_ns, scene) in zip(frames, scenes, strict=True):
        people = _people(scene)
        assert sorted(people) == sorted(f.ids.tolist())
        for i, pid in enumerate(f.ids.tolist()):
            seen = f.confidence[i] > Confidence.NONE
            np.testing.assert_allclose(people[pid], f.positions_mm[i][seen], atol=0.06)
        for e in scene["entities"]:
            assert {"key": "timestamp_usec", "value": str(f.timestamp_usec)} in e["metadata"]
            # the entity's stamp is the message's log time: a 200 ms lifetime counts from it
            assert abs(e["timestamp"]["sec"] * 10**9 + e["timestamp"]["nsec"] - log_ns) < 10**6
            bones = e["lines"][0]
            assert bones["type"] == 2 and len(bones["points"]) % 2 == 0 and bones["points"]
    tfs = client.messages["/world/sensors"][0][1]["transforms"]
    assert sorted(t["child_frame_id"] for t in tfs) == sorted(poses)
    for t in tfs:
        T = poses[t["child_frame_id"]]
        assert t["parent_frame_id"] == "world"
        np.testing.assert_allclose([t["translation"][k] * 1000 for k in "xyz"], T[:3, 3], atol=1e-6)
        q = np.array([t["rotation"][k] for k in "wxyz"])
        np.testing.assert_allclose(quat_to_matrix(q), T[:3, :3], atol=1e-6)


def test_a_viewer_joining_late_gets_the_transforms_at_the_next_frame(fused):
    from kinfuse.live.foxglove_live import FoxgloveLive

    frames, poses, js = fused
    port = _free_port()

    async def session():
        async with _connect(port) as first:
            one = Client(first)
            await asyncio.wait_for(one.advertised(["/world/sensors"]), TIMEOUT_S)
            await one.subscribe(["/world/sensors"])
            await _wait(lambda: live.subscribers("/world/sensors") == 1, "the first viewer")
            live.send(frames[0])
            await asyncio.wait_for(one.until(lambda: one.messages.get("/world/sensors")),
                                   TIMEOUT_S)
            async with _connect(port) as second:
                two = Client(second)
                await asyncio.wait_for(two.advertised(["/world/sensors"]), TIMEOUT_S)
                await two.subscribe(["/world/sensors"])
                await _wait(lambda: live.subscribers("/world/sensors") == 2, "the second viewer")
                live.send(frames[1])  # well within the 1 s resend period
                await asyncio.wait_for(two.until(lambda: two.messages.get("/world/sensors")),
                                       TIMEOUT_S)
                return two

    live = FoxgloveLive("127.0.0.1", port, sensor_to_world=poses, joint_set=js)
    try:
        two = asyncio.run(asyncio.wait_for(session(), 2 * TIMEOUT_S))
    finally:
        live.close()
    assert "/fused/scene" not in two.messages  # not subscribed: nothing sent to it
    assert sorted(t["child_frame_id"] for t in two.messages["/world/sensors"][0][1]["transforms"]) \
        == sorted(poses)


def test_a_port_in_use_is_one_usage_error_naming_it():
    from kinfuse.live.foxglove_live import FoxgloveLive

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(UsageError) as e:
            FoxgloveLive("127.0.0.1", port, sensor_to_world={}, joint_set="k4abt32")
    assert e.value.exit_code == 2
    text = str(e.value)
    assert f"127.0.0.1:{port}" in text and "\n" not in text and "in use" in text


@pytest.mark.parametrize("text,expected", [
    ("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
    ("[::1]:8766", ("::1", 8766)), (":8767", ("127.0.0.1", 8767)),
])
def test_foxglove_addresses(text, expected):
    from kinfuse.live.foxglove_live import parse_address

    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["", "host", "host:", "1:2:x", "70000", "0"])
def test_bad_foxglove_addresses_are_usage_errors(text):
    from kinfuse.live.foxglove_live import parse_address

    with pytest.raises(UsageError, match="--foxglove"):
        parse_address(text)
