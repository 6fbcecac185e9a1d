"""Live rigs end to end: `kinfuse publish` and `kinfuse fuse --subscribe` as separate processes
talking Zenoh on 127.0.0.1 only (explicit endpoints: no multicast scouting), each bounded in
time and killed in the end. Timing bounds are loose (two cores shared by every process): the
strict latency figures are benchmarks/bench_live.py's."""

from __future__ import annotations

import json
import time

import numpy as np
import orjson
import pytest

from tests.live_procs import (
    EXTRINSICS,
    STREAMS,
    Procs,
    endpoint,
    free_port,
    listening,
    wait_for,
)

pytestmark = pytest.mark.live


def _frames(lines) -> list[dict]:
    return [orjson.loads(x) for _, x in lines[1:]] if lines else []


def _people(frames):
    return [f for f in frames if f["bodies"]]


def test_a_replay_fused_live_matches_fuse_of_the_files(tmp_path):
    """Two sensors of sample_data replayed at twice real time: the live output is the file
    fuse's, frame for frame once people appear (same ids, positions within 2 mm)."""
    port = free_port()
    files_out = tmp_path / "files.jsonl"
    stats = tmp_path / "stats.json"
    from kinfuse.transport.session import open_session

    with Procs() as procs:
        # live fusion writes each instant at once: so must the file fuse it is compared with
        files = procs.start("fuse", *STREAMS, "-e", EXTRINSICS, "-o", files_out, "-q",
                            "--lookahead", "0")
        fuser, lines = procs.start_reading(
            "fuse", "--subscribe", "lab", "-e", EXTRINSICS, "-o", "-", "--listen",
            endpoint(port), "--seconds", "3.5", "--max-wait-ms", "400", "--stats", stats,
            "--publish-fused")
        assert wait_for(lambda: listening(port), 30)  # the publisher connects to the fuser
        with open_session(connect=[endpoint(port)]) as session:
            published = []
            sub = session.declare_subscriber("kinfuse/lab/fused", lambda s: published.append(
                s.payload.to_bytes()))
            pub = procs.start("publish", *STREAMS, "--rig", "lab", "--speed", "2", "--connect",
                              endpoint(port))
            assert wait_for(lambda: len(published) > 20, 60)
            fused_header = [r.ok.payload.to_bytes() for r in
                            session.get("kinfuse/lab/fused/header", timeout=5.0) if r.ok]
            code, err = procs.wait(fuser, 60)
            assert code == 0, err
            sub.undeclare()
        procs.interrupt(pub)
        assert procs.wait(files, 120)[0] == 0
    # --publish-fused: the same lines on kinfuse/lab/fused, the header answered as a query
    assert fused_header and orjson.loads(fused_header[0]) == orjson.loads(lines[0][1])
    stdout = [x.rstrip(b"\n") for _, x in lines[1:]]
    first = stdout.index(published[0])  # joined a little late, may miss the very last one
    assert published == stdout[first:first + len(published)]
    live = _frames(lines)
    header = orjson.loads(lines[0][1])
    assert header["kinfuse"] == "fused" and header["rig"] == "lab"
    want = [orjson.loads(x) for x in files_out.read_bytes().splitlines()[1:]]
    i0 = next(i for i, f in enumerate(want) if f["bodies"])
    j0 = next(j for j, f in enumerate(live) if f["bodies"])
    pairs = list(zip(want[i0:], live[j0:-1], strict=False))  # the last may be cut by --seconds
    assert len(pairs) > 60  # 3.5 s at 2x: ~210 instants, bodies from the 45th frame
    figures = json.loads(stats.read_text())
    for n, (a, b) in enumerate(pairs):
        why = f"frame {n} of {len(pairs)} ({a['timestamp_usec']}): {figures['sensors']}"
        assert [p["id"] for p in a["bodies"]] == [p["id"] for p in b["bodies"]], why
        for p, q in zip(a["bodies"], b["bodies"], strict=True):
            d = np.abs(np.subtract(p["joint_positions"], q["joint_positions"])).max()
            assert d <= 2.0, (d, why, [s["sensor"] for s in p["sources"]],
                              [s["sensor"] for s in q["sources"]])
    ts = np.diff([f["timestamp_usec"] for f in live])
    assert ts.min() > 0  # never reordered
    for s in ("sensor0", "sensor1"):
        info = figures["sensors"][s]
        assert info["used"] > 150
        # the first instant waited for both sensors' warm-up, whose frames are fused too
        assert info.get("warmup", 0) == 0, info
        spans = info["fused_spans_device_usec"]
        assert sum(n for _, _, n in spans) == info["used"]  # every fused frame in a span
        assert all(a <= b for a, b, _ in spans)
        assert abs(figures["sensors"]["sensor1"]["offset_usec"] - 160) < 5000


def test_a_killed_publisher_is_dropped_and_taken_back_with_ids_kept(tmp_path):
    port = free_port()
    stats = tmp_path / "stats.json"
    # the restarted sensor PC: the same recording from 7 s on, on a new device clock (+50 s)
    lines = STREAMS[1].read_bytes().splitlines()
    later = [lines[0]] + [ln for ln in lines[1:] if orjson.loads(ln)["timestamp_usec"] >= 7_000_000]
    restarted = tmp_path / "sensor1.bodies.jsonl"
    restarted.write_bytes(b"\n".join(
        orjson.dumps({**orjson.loads(ln), "timestamp_usec": orjson.loads(ln)["timestamp_usec"]
                      + 50_000_000}) if i else ln for i, ln in enumerate(later)) + b"\n")
    with Procs() as procs:
        fuser, out = procs.start_reading("fuse", "--subscribe", "lab", "-e", EXTRINSICS, "-o",
                                         "-", "--listen", endpoint(port), "--stats", stats)
        assert wait_for(lambda: listening(port), 30)
        a = procs.start("publish", STREAMS[0], "--rig", "lab", "--connect", endpoint(port))
        b = procs.start("publish", STREAMS[1], "--rig", "lab", "--connect", endpoint(port))

        def both_fused():
            return any(len(f["bodies"]) and len({s["sensor"] for p in f["bodies"]
                                                 for s in p["sources"]}) == 2
                       for f in _frames(out[-5:] if len(out) > 5 else out))
        assert wait_for(both_fused, 30), "never fused both sensors"
        b.kill()
        killed = time.monotonic()
        b.wait(10)
        time.sleep(1.0)
        b2 = procs.start("publish", restarted, "--rig", "lab", "--connect", endpoint(port))
        restarted_at = time.monotonic()
        assert wait_for(lambda: any(
            t > restarted_at and "sensor1" in {s["sensor"] for p in orjson.loads(x)["bodies"]
                                               for s in p["sources"]}
            for t, x in out[1:]), 30), "sensor1 never came back"
        time.sleep(0.5)
        code, err = procs.interrupt(fuser)
        assert code == 130, err
        procs.interrupt(a)
        procs.interrupt(b2)
    stamped = [(t, orjson.loads(x)) for t, x in out[1:]]
    gap = [f for t, f in stamped if killed + 0.3 < t < restarted_at]
    assert len(gap) > 10  # fusion went on with sensor0 alone
    assert all({s["sensor"] for p in f["bodies"] for s in p["sources"]} <= {"sensor0"}
               for f in gap[3:])
    before = {p["id"] for t, f in stamped if t < killed for p in f["bodies"]
              if any(s["sensor"] == "sensor0" for s in p["sources"])}
    after = {p["id"] for t, f in stamped if t > restarted_at for p in f["bodies"]}
    assert before & after  # the person sensor0 kept seeing kept their id
    times = [f["timestamp_usec"] for _, f in stamped]
    assert np.diff(times).min() > 0
    figures = json.loads(stats.read_text())
    s1 = figures["sensors"]["sensor1"]
    assert s1["vanished"] >= 1 and s1["restarts"] >= 1


def test_a_late_subscriber_learns_the_header_by_query(tmp_path):
    """The publisher put its header before anyone listened: the fuser (and any program) gets
    it from the queryable."""
    import zenoh

    from kinfuse.transport.session import open_session

    port = free_port()
    with Procs() as procs:
        pub = procs.start("publish", STREAMS[0], "--rig", "late", "--loop", "--listen",
                          endpoint(port))
        assert wait_for(lambda: listening(port), 30)
        with open_session(connect=[endpoint(port)]) as session:
            replies = []
            assert wait_for(lambda: replies.extend(
                r.ok for r in session.get("kinfuse/late/*/header", timeout=2.0)
                if r.ok is not None) or replies, 20)
            header = orjson.loads(replies[0].payload.to_bytes())
            assert str(replies[0].key_expr) == "kinfuse/late/sensor0/header"
            assert header["kinfuse"] == "bodies" and header["sensor"] == "sensor0"
            assert header["joint_set"] == "k4abt32" and header["host"]
            assert header["publisher_start_utc"].endswith("Z")
            got = []
            sub = session.declare_subscriber("kinfuse/late/sensor0/bodies",
                                             lambda s: got.append(s.payload.to_bytes()))
            assert wait_for(lambda: got, 10)
            sub.undeclare()
            frame = orjson.loads(got[0])  # exactly a body-stream frame line
            assert set(frame) == {"timestamp_usec", "frame_id", "bodies"}
            assert isinstance(zenoh.Session, type)
        fuser, out = procs.start_reading("fuse", "--subscribe", "late", "-e", EXTRINSICS, "-o",
                                         "-", "--connect", endpoint(port), "--seconds", "1.5",
                                         "--stats", tmp_path / "stats.json")
        code, err = procs.wait(fuser, 40)
        assert code == 0, err
        code, err = procs.interrupt(pub)
        # Ctrl-C is how a --loop ends: its summary, not an error
        assert code == 130 and "error" not in err and "stopped by SIGINT" in err, err
    assert len(out) > 20  # header line + ~45 instants
    s0 = json.loads((tmp_path / "stats.json").read_text())["sensors"]["sensor0"]
    assert s0["used"] > 20


def test_bad_names_and_endpoints_are_one_line_and_exit_2():
    busy = free_port()
    import socket

    holder = socket.socket()
    holder.bind(("127.0.0.1", busy))
    holder.listen()
    cases = {
        "rig /": ["publish", STREAMS[0], "--rig", "a/b"],
        "rig *": ["fuse", "--subscribe", "x*", "-e", EXTRINSICS],
        "rig $": ["publish", STREAMS[0], "--rig", "$x"],
        "empty rig": ["publish", STREAMS[0], "--rig", ""],
        "endpoint": ["publish", STREAMS[0], "--rig", "r", "--listen", "nonsense"],
        "port": ["publish", STREAMS[0], "--rig", "r", "--connect", "tcp/127.0.0.1:70000"],
        "in use": ["fuse", "--subscribe", "r", "-e", EXTRINSICS, "--listen", endpoint(busy)],
        "unreachable": ["publish", STREAMS[0], "--rig", "r", "--connect",
                        endpoint(free_port())],
        "offset value": ["publish", STREAMS[0], "--rig", "r", "--time-offset", "sensor0=soon"],
        "offset sensor": ["publish", STREAMS[0], "--rig", "r", "--time-offset", "nobody=5"],
        "offset size": ["publish", STREAMS[0], "--rig", "r", "--time-offset", "sensor0=1e30"],
    }
    try:
        with Procs() as procs:
            running = {name: procs.start(*args) for name, args in cases.items()}
            for name, p in running.items():
                code, err = procs.wait(p, 60)
                lines = [x for x in err.splitlines() if x.strip()]
                assert code == 2, (name, err)
                assert len(lines) == 1 and lines[0].startswith("error:"), (name, err)
                assert "Traceback" not in err
    finally:
        holder.close()


def test_bad_messages_are_counted_per_sensor_and_never_stop_the_fuser(tmp_path):
    """Malformed and schema-violating frames, a sensor not in the extrinsics, a second
    publisher of one sensor, a joint set that differs, a header that never comes and time
    going backwards: counted, reported, and the good frames still fused."""
    from kinfuse.io.bodies_jsonl import header_record
    from kinfuse.skeleton import KINECT_V2_25
    from kinfuse.transport import keys, wire
    from kinfuse.transport.session import open_session

    port = free_port()
    stats = tmp_path / "stats.json"
    ext = json.loads(EXTRINSICS.read_text())
    ext["sensors"]["sensor2"] = {"sensor_to_world": np.eye(4).tolist()}
    (tmp_path / "ext.json").write_text(json.dumps(ext))
    with Procs() as procs:
        fuser, out = procs.start_reading("fuse", "--subscribe", "bad", "-e", tmp_path / "ext.json", "-o",
                                         "-", "--listen", endpoint(port), "--stats", stats)
        assert wait_for(lambda: listening(port), 30)
        with open_session(connect=[endpoint(port)]) as session:
            me, other = "aaaa", "bbbb"
            token = session.liveliness().declare_token(keys.token_key("bad", "sensor0", me))
            t2 = session.liveliness().declare_token(keys.token_key("bad", "sensor0", other))
            good = orjson.dumps(header_record("sensor0"))
            session.put(keys.header_key("bad", "sensor0"),
                        wire.header_payload(orjson.loads(good), "test", me, "2026-01-01T00:00:00Z"))
            session.put(keys.header_key("bad", "sensor1"), orjson.dumps(
                header_record("sensor1", KINECT_V2_25)))
            session.put(keys.header_key("bad", "sensor1"), b"{not a header")
            time.sleep(0.5)
            key0 = keys.bodies_key("bad", "sensor0")
            t0 = 1_000_000
            for i in range(60):
                mine = wire.attachment(me, time.time_ns() // 1000)
                line = orjson.dumps({"timestamp_usec": t0 + i * 33_333, "frame_id": i,
                                     "bodies": []})
                session.put(key0, line, attachment=mine)
                if i % 10 == 3:
                    session.put(key0, b"{broken", attachment=mine)
                if i % 10 == 5:
                    session.put(key0, b'{"timestamp_usec": 5, "bodies": "x"}', attachment=mine)
                if i % 10 == 6:
                    session.put(key0, line, attachment=wire.attachment(other, 0))
                if i == 40:
                    session.put(key0, orjson.dumps({"timestamp_usec": t0, "frame_id": 0,
                                                    "bodies": []}), attachment=mine)
                session.put(keys.bodies_key("bad", "ghost"), line)
                session.put(keys.bodies_key("bad", "sensor1"), line)
                session.put(keys.bodies_key("bad", "sensor2"), line)
                time.sleep(1 / 30)
            time.sleep(0.5)
            code, err = procs.interrupt(fuser)
            token.undeclare()
            t2.undeclare()
    assert code == 130, err
    assert "Traceback" not in err
    s = json.loads(stats.read_text())["sensors"]
    assert s["sensor0"]["malformed"] == 12  # 6 not JSON + 6 with bodies not a list
    assert s["sensor0"]["other_publisher"] >= 6
    assert s["sensor0"]["backwards"] == 1
    assert s["sensor0"]["used"] > 30
    assert s["ghost"]["not_in_extrinsics"] == 60
    assert s["sensor1"]["joint_set"] == 60
    assert s["sensor1"]["bad_header"] == 1
    assert s["sensor2"]["no_header"] == 60
    assert "kinfuse/bad/sensor2/header" in err
    assert len(out) > 30


def test_record_publish_no_files_feeds_a_fuser(tmp_path):
    """The simulated rig published as it is tracked, at its real pace, nothing written."""
    port = free_port()
    stats = tmp_path / "stats.json"
    with Procs() as procs:
        fuser, out = procs.start_reading("fuse", "--subscribe", "sim", "-e", EXTRINSICS, "-o",
                                         "-", "--listen", endpoint(port), "--stats", stats)
        assert wait_for(lambda: listening(port), 30)
        rec = procs.start("record", "--scene", "paper", "-s", "3", "--no-depth", "--publish",
                          "sim", "--no-files", "-c", endpoint(port), "-q")
        code, err = procs.wait(rec, 90)
        assert code == 0, err
        time.sleep(0.5)
        code, err = procs.interrupt(fuser)
        assert code == 130, err
    assert list(tmp_path.iterdir()) == [stats]  # --no-files: no session anywhere here
    s = json.loads(stats.read_text())["sensors"]
    assert s["sensor0"]["used"] > 60 and s["sensor1"]["used"] > 60
    both = [f for f in _frames(out) if any(len(p["sources"]) == 2 for p in f["bodies"])]
    assert both  # the simulated person, seen by both sensors, fused


def test_record_publish_writes_the_session_and_publishes_what_it_writes(tmp_path):
    from kinfuse.record.publish import RigPublisher
    from kinfuse.record.session import record_session
    from kinfuse.record.sim import SimBackend
    from kinfuse.transport.session import open_session

    port = free_port()
    got: dict[str, list] = {}
    with open_session(listen=[endpoint(port)]) as session:
        sub = session.declare_subscriber("kinfuse/rec/*/bodies", lambda s: got.setdefault(
            str(s.key_expr), []).append(s.payload.to_bytes()))
        with RigPublisher("rec", connect=[endpoint(port)], paced=False) as pub:
            time.sleep(0.3)
            summary = record_session(SimBackend(scene="paper", seconds=1.0, depth=False),
                                     tmp_path / "s", publish=pub)
        time.sleep(0.3)
        sub.undeclare()
    for sensor in ("sensor0", "sensor1"):
        written = (tmp_path / "s" / f"{sensor}.bodies.jsonl").read_bytes().splitlines()[1:]
        assert got[f"kinfuse/rec/{sensor}/bodies"] == written  # the same lines, all of them
        assert summary.sensors[sensor]["body_frames"] == len(written) > 20
