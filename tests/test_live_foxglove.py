"""`fuse --subscribe RIG --foxglove PORT`: a Foxglove WebSocket client on 127.0.0.1 watching a
live rig is advertised the fused scene and the sensors' transforms and decodes people from the
frames of the publishers (processes on 127.0.0.1 only, bounded, killed in the end)."""

from __future__ import annotations

import asyncio

import pytest

from tests.live_procs import EXTRINSICS, STREAMS, Procs, endpoint, free_port, listening, wait_for

pytest.importorskip("foxglove")
pytest.importorskip("websockets.asyncio.client")

from tests.test_foxglove_live import Client, _connect, _people, _wait  # noqa: E402

pytestmark = pytest.mark.live


def test_a_foxglove_client_watches_the_live_rig():
    zport, fport = free_port(), free_port()
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "fox", "-e", EXTRINSICS, "-o", "/dev/null",
                            "--listen", endpoint(zport), "--foxglove", f"127.0.0.1:{fport}")
        assert wait_for(lambda: listening(zport) and listening(fport), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "fox", "--speed", "2", "--connect",
                          endpoint(zport))

        async def watch():
            async with _connect(fport) as ws:
                client = Client(ws)
                await client.advertised(["/fused/scene", "/world/sensors"])
                assert client.channels["/fused/scene"]["schemaName"] == "foxglove.SceneUpdate"
                await client.subscribe(["/fused/scene", "/world/sensors"])
                task = asyncio.ensure_future(client.until(lambda: False))
                try:
                    await _wait(lambda: any(_people(m) for _, m in
                                            client.messages.get("/fused/scene", [])),
                                "a fused scene with people")
                    await _wait(lambda: client.messages.get("/world/sensors"), "transforms")
                finally:
                    task.cancel()
                return client

        client = asyncio.run(watch())
        code, err = procs.interrupt(fuser)
        assert code == 130, err
        procs.interrupt(pub)
    people = [p for _, m in client.messages["/fused/scene"] for p in _people(m).values()]
    assert people and all(p.shape == (32, 3) for p in people)
    tf = client.messages["/world/sensors"][0][1]
    assert {t["child_frame_id"] for t in tf["transforms"]} >= {"sensor0", "sensor1"}
