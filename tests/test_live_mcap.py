"""A live fuse into MCAP: every frame flushed as it is written (a reader of a FIFO gets it at
once), and a complete, valid file when the run ends by --seconds or by Ctrl-C. Processes on
127.0.0.1 only (explicit endpoints), bounded in time and killed in the end."""

from __future__ import annotations

import os
import threading
import time

import pytest

from tests.live_procs import EXTRINSICS, STREAMS, Procs, endpoint, free_port, listening, wait_for

pytestmark = pytest.mark.live


def _read_stream(path, got: list, end: dict) -> None:
    """MCAP records from a FIFO as they come: (when, topic) per message; the footer's time."""
    from mcap.records import Channel, Footer, Message
    from mcap.stream_reader import StreamReader

    topics = {}
    with open(path, "rb") as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                got.append((time.monotonic(), topics[rec.channel_id]))
            elif isinstance(rec, Footer):
                end["footer"] = time.monotonic()


def test_a_live_mcap_reaches_a_fifo_frame_by_frame_and_ends_complete(tmp_path):
    fifo = tmp_path / "live.mcap"
    os.mkfifo(fifo)
    got: list = []
    end: dict = {}
    reader = threading.Thread(target=_read_stream, args=(fifo, got, end), daemon=True)
    reader.start()
    port = free_port()
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "lab", "-e", EXTRINSICS, "-o", fifo,
                            "--listen", endpoint(port), "--seconds", "4", "-q")
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "lab", "--connect", endpoint(port))
        code, err = procs.wait(fuser, 60)
        ended = time.monotonic()
        assert code == 0, err
        procs.interrupt(pub)
    reader.join(10)
    bodies = [t for t, topic in got if topic == "/fused/bodies"]
    assert len(bodies) > 90, len(bodies)  # 4 s at 30 Hz
    # frames were readable as they were fused, not at the end (a chunk holds ~1 MiB: 20 s of
    # this output would have come out in one piece at the end)
    assert bodies[0] < ended - 2.0
    assert sum(1 for t in bodies if t < ended - 1.0) > 30
    assert "footer" in end  # complete: summary and footer written at --seconds' end


def test_a_live_mcap_interrupted_is_a_valid_file(tmp_path):
    out = tmp_path / "live.mcap"
    port = free_port()
    with Procs() as procs:
        fuser, lines = procs.start_reading("fuse", "--subscribe", "lab", "-e", EXTRINSICS,
                                           "-o", out, "--listen", endpoint(port))
        assert wait_for(lambda: listening(port), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "lab", "--speed", "2", "--connect",
                          endpoint(port))
        time.sleep(4.0)
        code, err = procs.interrupt(fuser)
        assert code == 130, err
        procs.interrupt(pub)
        check = procs.start("inspect", out, stdout=__import__("subprocess").PIPE)
        code, cerr = procs.wait(check, 60)
        assert code == 0, cerr
        text = check.stdout.read().decode()
    assert "fused" in text
    frames = int(next(x.split()[-1] for x in text.splitlines() if x.split()[:1] == ["frames"]))
    assert frames > 30
    # its clock record says what the payloads hold: the fuser's UTC clock, as the log times
    import orjson
    from mcap.reader import make_reader

    from kinfuse.score import score_fused
    from tests.live_procs import SAMPLE

    with open(out, "rb") as f:
        r = make_reader(f)
        clock = next(m.metadata for m in r.iter_metadata() if m.name == "kinfuse.clock")
        msgs = [(m.log_time, orjson.loads(m.data)) for _, _, m in
                r.iter_messages(topics=["/fused/bodies"])]
    assert clock["log_time"] == "utc" and clock["payload_time"] == "utc", clock
    for log_ns, rec in msgs:
        assert rec["timestamp_usec"] * 1000 == log_ns
        assert set(rec["device_usec"]) <= {"sensor0", "sensor1"} and rec["device_usec"]
    assert score_fused(out, SAMPLE)["person_frames"] > 0  # lined up by its device times
