"""`fuse --osc`: every bundle read back by python-osc (its server and its parser) on 127.0.0.1
equals the fused frame written beside it; events, the split of a frame too big for a datagram,
an absent receiver, a network that is down (a network namespace without one) and bad
addresses."""

from __future__ import annotations

import os
import shutil
import socket
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from kinfuse.bridges.osc import MAX_DATAGRAM, OscBridge
from kinfuse.bridges.sinks import Bridges, Pacer
from kinfuse.io.fused import FusedFrame, FusedReader
from kinfuse.skeleton import K4ABT32

pytest.importorskip("pythonosc")
from pythonosc.dispatcher import Dispatcher  # noqa: E402
from pythonosc.osc_bundle import OscBundle  # noqa: E402
from pythonosc.osc_message_builder import OscMessageBuilder  # noqa: E402
from pythonosc.osc_server import ThreadingOSCUDPServer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
J = K4ABT32.n_joints


def _trimmed_sample(tmp_path: Path, frames: int = 60) -> list[str]:
    """sample_data's body streams cut to their first `frames` frames (2 s): few enough bundles
    that a receiver's socket buffer holds them all, however slowly the test reads."""
    out = []
    for p in sorted((ROOT / "sample_data").glob("*.bodies.jsonl")):
        lines = p.read_text().splitlines(keepends=True)
        q = tmp_path / p.name
        q.write_text("".join(lines[:frames + 1]))
        out.append(str(q))
    return out


class Receiver:
    """Raw datagrams on 127.0.0.1 (a port the OS picks), read as they come by a thread (a
    socket buffer left unread drops datagrams), parsed with python-osc afterwards."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []
        self.quiet = threading.Event()  # set while nothing came for a while
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        idle = 0
        while not self.stopped.is_set():
            try:
                self.got.append(self.sock.recv(70000))
                idle = 0
                self.quiet.clear()
            except TimeoutError:
                idle += 1
                if idle >= 6:  # 0.3 s without a datagram
                    self.quiet.set()

    def drain(self) -> list[bytes]:
        """Everything received once the sender has been quiet for 0.3 s."""
        self.quiet.clear()
        assert self.quiet.wait(30)
        self.stopped.set()
        self.thread.join()
        self.sock.close()
        return self.got


def _fused_frames(path) -> dict[int, FusedFrame]:
    with FusedReader(path) as r:
        return {f.timestamp_usec: f for f in r}


def _bundles(datagrams: list[bytes]) -> list[list]:
    """Each datagram as python-osc reads it: a bundle (timetag checked) of (address, params)."""
    out = []
    for d in datagrams:
        assert OscBundle.dgram_is_bundle(d)
        b = OscBundle(d)
        assert b.timestamp == 0  # python-osc's IMMEDIATELY: "now", never held back
        out.append([(m.address, m.params) for m in b])
    return out


@pytest.mark.parametrize("units,scale", [("mm", 1.0), ("m", 1000.0)])
def test_every_bundle_equals_the_fused_frame(tmp_path, units, scale):
    from kinfuse.fuse import fuse_streams

    rx = Receiver()
    out = tmp_path / "fused.jsonl"
    bridges = Bridges(osc=f"127.0.0.1:{rx.port}", osc_units=units, speed=0,
                      up=np.array([0, 0, 1.0]))
    fuse_streams(_trimmed_sample(tmp_path), ROOT / "sample_data" / "truth" / "extrinsics.json",
                 out, sink_factory=bridges.open, lookahead_s=0.5)
    fused = _fused_frames(out)
    bundles = _bundles(rx.drain())
    assert len(bundles) == len(fused) + 1  # one per frame, then everyone left
    people_seen = set()
    for b in bundles[:-1]:
        msgs = dict(b)
        assert b[0][0] == "/kinfuse/frame"
        sec, usec = msgs["/kinfuse/time"]
        f = fused[sec * 1_000_000 + usec]
        assert msgs["/kinfuse/frame"][1] == f.n_people
        assert sorted(msgs.get("/kinfuse/people", [])) == sorted(f.ids.tolist())
        for i, pid in enumerate(f.ids.tolist()):
            joints = np.array(msgs[f"/kinfuse/person/{pid}/joints"]).reshape(J, 3) * scale
            assert np.abs(joints - f.positions_mm[i]).max() <= 0.06  # JSONL keeps 0.1 mm
            assert msgs[f"/kinfuse/person/{pid}/confidence"] == f.confidence[i].tolist()
            pelvis = np.array(msgs[f"/kinfuse/person/{pid}/pelvis"]) * scale
            assert np.abs(pelvis - f.positions_mm[i, 0]).max() <= 0.06
            facing = np.array(msgs[f"/kinfuse/person/{pid}/facing"])
            assert abs(np.linalg.norm(facing) - 1) < 1e-5 and abs(facing[2]) < 1e-6
        entered = [a[0] for addr, a in b if addr == "/kinfuse/event/person_entered"]
        assert set(entered) == set(f.ids.tolist()) - people_seen
        people_seen |= set(f.ids.tolist())
    assert sorted(a[0] for _, a in bundles[-1]) == sorted(people_seen)
    assert {addr for addr, _ in bundles[-1]} == {"/kinfuse/event/person_left"}


def test_the_encoding_is_python_oscs_byte_for_byte():
    rng = np.random.default_rng(3)
    pos = rng.normal(0, 1000, (2, J, 3))
    frame = FusedFrame(123_456_789, np.array([7, 3]), pos, np.zeros((2, J, 4)),
                       rng.integers(0, 4, (2, J)).astype(np.uint8), [[], []],
                       np.zeros(2, bool), np.zeros(2, bool))
    bridge = OscBridge("127.0.0.1", 9, K4ABT32)
    try:
        head, people = bridge.frame_messages(frame)
    finally:
        bridge.sock.close()
    b = OscMessageBuilder("/kinfuse/person/3/joints")
    for v in pos[1].ravel().astype(np.float32).tolist():
        b.add_arg(v, "f")
    assert people[0][0] == b.build().dgram  # ids ascending: 3 first
    b = OscMessageBuilder("/kinfuse/person/3/confidence")
    for v in frame.confidence[1].tolist():
        b.add_arg(int(v), "i")
    assert people[0][1] == b.build().dgram
    b = OscMessageBuilder("/kinfuse/frame")
    for v, t in ((0, "i"), (2, "i"), (0.0, "f")):
        b.add_arg(v, t)
    assert head[0] == b.build().dgram


def _frame(t_usec, ids, rng):
    n = len(ids)
    return FusedFrame(t_usec, np.array(ids, np.int64), rng.normal(0, 1000, (n, J, 3)),
                      np.zeros((n, J, 4)), np.full((n, J), 2, np.uint8), [[]] * n,
                      np.zeros(n, bool), np.zeros(n, bool))


def test_events_enter_and_leave_after_a_second_away():
    rng = np.random.default_rng(1)
    rx = Receiver()
    bridge = OscBridge("127.0.0.1", rx.port, K4ABT32)
    # 1 from the start; 2 from frame 5; 1 away for frames 10-19 (0.33 s: no leaving), gone from
    # frame 30 on (left once a second has passed without them)
    for k in range(80):
        ids = [i for i in (1, 2) if (i == 1 and (k < 10 or 20 <= k < 30)) or (i == 2 and k >= 5)]
        bridge.send(_frame(k * 33_333, ids, rng))
    bridge.close()
    events = [(k, addr.rsplit("/", 1)[1], args[0]) for k, b in enumerate(_bundles(rx.drain()))
              for addr, args in b if addr.startswith("/kinfuse/event/")]
    left_at = 30 + int(np.ceil(1_000_000 / 33_333)) - 1  # the first frame a second after 29
    assert events == [(0, "person_entered", 1), (5, "person_entered", 2),
                      (left_at, "person_left", 1), (80, "person_left", 2)]
    assert bridge.events == 4


def test_a_frame_too_big_for_a_datagram_goes_per_person():
    rng = np.random.default_rng(2)
    rx = Receiver()
    bridge = OscBridge("127.0.0.1", rx.port, K4ABT32)
    ids = list(range(100))  # ~750 bytes a person: 75 kB in all
    bridge.send(_frame(1_000_000, ids, rng))
    bridge.sock.close()
    datagrams = rx.drain()
    assert all(len(d) <= MAX_DATAGRAM for d in datagrams)
    bundles = _bundles(datagrams)
    assert len(bundles) == 1 + len(ids)
    assert bundles[0][0][0] == "/kinfuse/frame" and len(bundles[0][2][1]) == len(ids)
    for pid, b in zip(ids, bundles[1:], strict=True):
        assert [a for a, _ in b] == [f"/kinfuse/person/{pid}/{k}" for k in
                                      ("joints", "confidence", "pelvis", "facing")]


def test_an_absent_receiver_costs_nothing(tmp_path):
    closed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()  # nothing listens there now
    r = _fuse_cli(tmp_path, "--osc", f"127.0.0.1:{port}", "--speed", "0")
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr and "OSC to 127.0.0.1" in r.stderr
    assert "failed" not in r.stderr.split("OSC to", 1)[1].split("\n", 1)[0]


def _fuse_cli(tmp_path, *args, prefix=()):
    streams = _trimmed_sample(tmp_path)
    return subprocess.run([*prefix, sys.executable, "-m", "kinfuse", "fuse", *streams, "-e",
                           str(ROOT / "sample_data" / "truth" / "extrinsics.json"), "-o",
                           str(tmp_path / "f.jsonl"), *args], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)


def _no_network() -> tuple[str, ...]:
    """A command prefix running in a network namespace of its own, with no network up (not
    even loopback): sending fails at once, and nothing leaves this machine."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare (util-linux) is not installed")
    for prefix in (("unshare", "-n"), ("unshare", "-rn")):
        if subprocess.run([*prefix, "true"], capture_output=True).returncode == 0:
            return prefix
    pytest.skip("no network namespace can be made here (unshare -n / -rn refused)")


def test_a_broken_network_is_one_warning_and_the_fuse_goes_on(tmp_path):
    r = _fuse_cli(tmp_path, "--osc", "127.0.0.1:9000", "--speed", "0", prefix=_no_network())
    assert r.returncode == 0, r.stderr
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "cannot send" in warnings[0]
    assert (tmp_path / "f.jsonl").exists()
    with FusedReader(tmp_path / "f.jsonl") as reader:
        n = sum(1 for _ in reader)
    # every frame's bundle and the last one (everyone left) failed, and were counted
    assert f"{n} frames in 0 bundles" in r.stderr and f"{n + 1} failed" in r.stderr


@pytest.mark.parametrize("target,says", [("127.0.0.1:70000", "port 1-65535"),
                                         ("127.0.0.1", "HOST:PORT"), (":9000", "HOST:PORT"),
                                         ("127.0.0.1:0", "port 1-65535")])
def test_a_bad_address_is_one_line_and_exit_2(tmp_path, target, says):
    r = _fuse_cli(tmp_path, "--osc", target)
    assert r.returncode == 2 and says in r.stderr and r.stderr.strip().count("\n") == 0
    assert not (tmp_path / "f.jsonl").exists()


def test_a_host_that_does_not_resolve_is_exit_2(tmp_path):
    # in a namespace without network: the name lookup fails at once and sends nothing
    r = _fuse_cli(tmp_path, "--osc", "no-such-host.invalid:9000", prefix=_no_network())
    assert r.returncode == 2 and "cannot resolve" in r.stderr
    assert r.stderr.strip().count("\n") == 0 and not (tmp_path / "f.jsonl").exists()


def test_the_python_osc_server_dispatches_every_frame(tmp_path):
    """python-osc's own server (what a Python app would run) gets every frame's joints."""
    from kinfuse.fuse import fuse_streams

    got, lock = [], threading.Lock()

    def on_joints(address, *args):
        with lock:
            got.append((address, len(args)))

    d = Dispatcher()
    d.map("/kinfuse/person/*/joints", on_joints)
    server = ThreadingOSCUDPServer(("127.0.0.1", 0), d)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        out = tmp_path / "fused.jsonl"
        bridges = Bridges(osc=f"127.0.0.1:{server.server_address[1]}", speed=0)
        fuse_streams(_trimmed_sample(tmp_path), ROOT / "sample_data" / "truth" /
                     "extrinsics.json", out, sink_factory=bridges.open)
        expected = sum(f.n_people for f in _fused_frames(out).values())
        # wait for the server thread to have handled every datagram sent (an event, no sleep)
        done = threading.Event()

        def on_end(address, *args):
            done.set()

        d.map("/kinfuse/end", on_end)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"/kinfuse/end\x00\x00\x00\x00,\x00\x00\x00", server.server_address)
        assert done.wait(10)
    finally:
        server.shutdown()
        server.server_close()
    assert len(got) == expected > 0 and all(n == 3 * J for _, n in got)


def test_pacing_sends_frames_at_their_times_from_the_first_on():
    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    pacer = Pacer(2.0, clock=lambda: now[0], sleep=sleep)
    sent = []
    for t in (5_000_000, 5_033_333, 5_066_667, 5_500_000, 30_000_000, 30_033_333):
        pacer.wait(t)
        sent.append(now[0])
    # at twice the speed: 16.7 ms apart, 0.25 s after the first for 5.5 s; 30 s is a skipped
    # stretch of the output (more than REBASE_USEC): not waited out
    assert sent[0] == 100.0
    assert sent[1] - 100.0 == pytest.approx(0.0166665, abs=1e-6)
    assert sent[3] - 100.0 == pytest.approx(0.25, abs=1e-6)
    assert sent[4] == sent[3] and sent[5] - sent[4] == pytest.approx(0.0166665, abs=1e-6)
    assert max(slept) <= 0.1 + 1e-12  # steps short enough to notice a stop()
    stopped = Pacer(1.0, stop=lambda: True, clock=lambda: now[0], sleep=sleep)
    stopped.wait(0)
    before = now[0]
    stopped.wait(60_000_000)  # a stop() asked: no wait
    assert now[0] == before


def test_speed_without_a_bridge_and_bridge_options_alone_are_exit_2(tmp_path):
    for args, says in ((("--speed", "0"), "--speed is for the bridges"),
                       (("--osc-units", "m"), "--osc-units"),
                       (("--osc", "127.0.0.1:9", "--osc-units", "km"), "mm or m"),
                       (("--osc", "127.0.0.1:9", "--speed", "-1"), "--speed")):
        r = _fuse_cli(tmp_path, *args)
        assert r.returncode == 2 and says in r.stderr, (args, r.stderr)


def test_frames_counter_and_time_are_int32():
    bridge = OscBridge("127.0.0.1", 9, K4ABT32)
    try:
        head, _ = bridge.frame_messages(_frame(1_766_000_123_456_789, [], np.random.default_rng()))
    finally:
        bridge.sock.close()
    sec, usec = struct.unpack(">ii", head[1][-8:])
    assert (sec, usec) == (1_766_000_123, 456_789)


@pytest.mark.live
def test_a_live_rig_goes_out_as_osc_beside_foxglove(tmp_path):
    """`fuse --subscribe RIG --osc ... --foxglove ...`: both sinks get the live frames; every
    OSC bundle is a frame of the live output (processes on 127.0.0.1 only, bounded, killed)."""
    pytest.importorskip("foxglove")
    from tests.live_procs import (
        EXTRINSICS,
        STREAMS,
        Procs,
        endpoint,
        free_port,
        listening,
        wait_for,
    )

    rx = Receiver()
    zport, fport = free_port(), free_port()
    out = tmp_path / "live.jsonl"
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "oscrig", "-e", EXTRINSICS, "-o", out,
                            "--listen", endpoint(zport), "--foxglove", f"127.0.0.1:{fport}",
                            "--osc", f"127.0.0.1:{rx.port}", "--seconds", "4")
        assert wait_for(lambda: listening(zport) and listening(fport), 30)
        pub = procs.start("publish", *STREAMS, "--rig", "oscrig", "--speed", "2", "--connect",
                          endpoint(zport))
        code, err = procs.wait(fuser, 60)
        assert code == 0, err
        procs.interrupt(pub)
    assert "OSC to 127.0.0.1" in err
    fused = _fused_frames(out)
    bundles = _bundles(rx.drain())
    frames = [dict(b) for b in bundles if b[0][0] == "/kinfuse/frame"]
    assert len(frames) == len(fused) > 0
    with_people = 0
    for msgs in frames:
        sec, usec = msgs["/kinfuse/time"]
        f = fused[sec * 1_000_000 + usec]
        for i, pid in enumerate(f.ids.tolist()):
            joints = np.array(msgs[f"/kinfuse/person/{pid}/joints"]).reshape(J, 3)
            assert np.abs(joints - f.positions_mm[i]).max() <= 0.06
            with_people += 1
    assert with_people > 0


def test_facing_is_the_fusers_torso_facing():
    """/facing is kinfuse.fuse.sides.torso_facing's direction (written out for speed)."""
    from kinfuse.fuse.sides import torso_facing

    rng = np.random.default_rng(5)
    bridge = OscBridge("127.0.0.1", 9, K4ABT32)
    try:
        for _ in range(20):
            pos = rng.normal(0, 500, (3, J, 3))
            up = rng.normal(size=3)
            up /= np.linalg.norm(up)
            assert np.allclose(bridge._facing(pos, up), torso_facing(pos, up, K4ABT32))
    finally:
        bridge.sock.close()
