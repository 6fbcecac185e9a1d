"""`fuse --subscribe --surfaces --events`: the fields and the events live, on sample_data/room
replayed over Zenoh (127.0.0.1, explicit endpoints, bounded in time)."""

from __future__ import annotations

import orjson

from tests.live_procs import ROOT, Procs, endpoint, free_port, listening, wait_for

ROOM = ROOT / "sample_data" / "room"


def test_live_fields_and_events(tmp_path):
    port = free_port()
    events = tmp_path / "events.jsonl"
    streams = sorted(ROOM.glob("*.bodies.jsonl"))
    with Procs() as procs:
        fuser, lines = procs.start_reading(
            "fuse", "--subscribe", "room", "-e", ROOM / "truth" / "extrinsics.json", "-o", "-",
            "--listen", endpoint(port), "--seconds", "7", "--max-wait-ms", "400",
            "--surfaces", ROOM / "surfaces.json", "--events", events)
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *streams, "--rig", "room", "--speed", "4", "--connect",
                          endpoint(port))
        code, err = procs.wait(fuser, 90)
        assert code == 0, err
        procs.interrupt(pub)
    header = orjson.loads(lines[0][1])
    assert "display" in header["surfaces"]
    bodies = [b for _, x in lines[1:] for b in orjson.loads(x)["bodies"]]
    assert bodies and all("pointing" in b and "zone" in b for b in bodies)
    pointing = [b["pointing"] for b in bodies if b["pointing"]]
    assert len(pointing) > 20 and {p["hand"] for p in pointing} <= {"left", "right"}
    names = [orjson.loads(x)["event"] for x in events.read_bytes().splitlines()]
    assert names[0] == "person_entered" and "pointing_start" in names
    assert names.count("pointing_start") - names.count("pointing_end") in (0, 1)
