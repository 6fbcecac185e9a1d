"""Live offsets and pace, end to end on 127.0.0.1 (explicit endpoints, no multicast scouting):
the arrival-based offset refined by the people's motion, and a replay as fast as possible.
Processes bounded in time and killed in the end; loose timing bounds (two shared cores)."""

from __future__ import annotations

import json
import re

import numpy as np
import orjson
import pytest

from tests.live_procs import EXTRINSICS, STREAMS, Procs, endpoint, free_port, listening, wait_for

pytestmark = pytest.mark.live

FRAME_USEC = 33_333
TRUE_USEC = 160  # sample_data's sensor1 timestamps run 0.16 ms after sensor0's (subordinate delay)


def _fused(path) -> list[dict]:
    return [orjson.loads(x) for x in path.read_bytes().splitlines()[1:]]


def test_a_sensor_coming_100_ms_late_is_put_right_by_the_peoples_motion(tmp_path):
    """sensor1 paced 100 ms late (`publish --time-offset sensor1=100000`, as a PC whose body
    tracking lags): its arrival-based offset reads +100 ms; the people's motion says where it
    really is (+0.16 ms) within a frame, and the fuser applies that (its frames, 50 ms late at
    twice real time, are waited for: --max-wait-ms 200)."""
    port = free_port()
    stats = tmp_path / "stats.json"
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "lab", "-e", EXTRINSICS, "-o",
                            tmp_path / "live.jsonl", "--listen", endpoint(port), "--seconds", "12",
                            "--max-wait-ms", "200", "--stats", stats)
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "lab", "--speed", "2", "--time-offset",
                          "sensor1=100000", "--connect", endpoint(port))
        code, err = procs.wait(fuser, 90)
        assert code == 0, err
        procs.interrupt(pub)
    figures = json.loads(stats.read_text())
    assert figures["anchor"] == "sensor0", figures  # sensor1 comes 50 ms (wall) later
    s1 = figures["sensors"]["sensor1"]
    assert abs(s1["offset_usec"] - (100_000 + TRUE_USEC)) < 10_000, s1  # from arrivals
    motion = s1["motion"]
    assert motion["confident"] and motion["estimates"] >= 2, motion
    assert abs(motion["offset_usec"] - TRUE_USEC) < FRAME_USEC, motion  # within a frame
    assert abs(motion["applied_usec"] + 100_000) < FRAME_USEC, motion
    assert s1["motion_corrections"] >= 1
    # the summary shows both, and what was applied
    assert re.search(r"off ms by the people.s motion: sensor1 [+-]\d", " ".join(err.split())), err
    assert "(applied: -" in err
    assert s1["used"] > 450, s1  # --max-wait-ms covers its lag: fused on its true instants


def test_no_correction_where_arrivals_already_put_a_sensor_right(tmp_path):
    """Both sensors on time: the motion's estimate is reported, and nothing is applied (the
    arrival-based offset is the more precise within a frame)."""
    port = free_port()
    stats = tmp_path / "stats.json"
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "lab", "-e", EXTRINSICS, "-o",
                            tmp_path / "live.jsonl", "--listen", endpoint(port), "--seconds", "6",
                            "--stats", stats, "-q")
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "lab", "--speed", "2", "--connect",
                          endpoint(port))
        code, err = procs.wait(fuser, 90)
        assert code == 0, err
        procs.interrupt(pub)
    figures = json.loads(stats.read_text())
    other = next(s for s in figures["sensors"] if s != figures["anchor"])
    info = figures["sensors"][other]
    assert abs(abs(info["offset_usec"]) - TRUE_USEC) < 5_000, info
    assert info["motion"]["estimates"] >= 1
    assert info["motion"]["applied_usec"] == 0 and not info.get("motion_corrections"), info


def test_publish_as_fast_as_possible_is_fused_as_the_files(tmp_path):
    """`publish --speed 0`: the whole recording in a burst; the live output is the file fuse's,
    instant for instant (same ids, positions within 2 mm), nothing late."""
    port = free_port()
    stats = tmp_path / "stats.json"
    files_out = tmp_path / "files.jsonl"
    with Procs() as procs:
        # live fusion writes each instant at once: so must the file fuse it is compared with
        files = procs.start("fuse", *STREAMS, "-e", EXTRINSICS, "-o", files_out, "-q",
                            "--lookahead", "0")
        fuser, lines = procs.start_reading("fuse", "--subscribe", "lab", "-e", EXTRINSICS,
                                           "-o", "-", "--listen", endpoint(port), "--stats",
                                           stats, "-q")
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "lab", "--speed", "0", "--connect",
                          endpoint(port), "-q")
        assert procs.wait(pub, 120)[0] == 0
        wait_for(lambda: len(lines) > 600, 60)  # the header and 600 instants, however loaded
        code, err = procs.interrupt(fuser)
        assert code == 130, err
        assert procs.wait(files, 120)[0] == 0
    figures = json.loads(stats.read_text())
    for s in ("sensor0", "sensor1"):
        info = {k: v for k, v in figures["sensors"][s].items()
                if k != "fused_spans_device_usec"}
        # a publisher's liveliness token may reach the fuser before its last frames (another
        # Zenoh channel): those few are then late, as a sensor that went away
        assert info["received"] == 600 and info["used"] >= 590, info
    live = [orjson.loads(x) for _, x in lines[1:]]
    want = _fused(files_out)
    assert len(live) == len(want) == 600
    assert np.diff([f["timestamp_usec"] for f in live]).min() > 0
    steps = np.diff([f["timestamp_usec"] for f in live])  # device pace, not the burst's
    assert abs(np.median(steps) - FRAME_USEC) <= 1
    people = 0
    for n, (a, b) in enumerate(zip(want[:-10], live[:-10], strict=True)):
        assert [p["id"] for p in a["bodies"]] == [p["id"] for p in b["bodies"]], n
        for p, q in zip(a["bodies"], b["bodies"], strict=True):
            people += 1
            d = np.abs(np.subtract(p["joint_positions"], q["joint_positions"])).max()
            assert d <= 2.0, (n, d)
    assert people > 500
