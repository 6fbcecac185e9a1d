"""OSC 1.0 over UDP: one bundle per fused frame for TouchDesigner, Max, Unity, Unreal...

Address space (docs/bridges.md is the reference), every frame one bundle, timetag 1
("immediately": receivers such as python-osc hold a bundle whose time is in the future back, and
the fused clock is not the receiver's), in this order:
  /kinfuse/frame  i frame  i people  f seconds      frame: count from 0; seconds since the first
  /kinfuse/time   i sec  i usec                      the fused timestamp_usec, split in two int32
  /kinfuse/people i id ...                           the ids in this frame (no arguments: nobody)
  /kinfuse/event/person_entered i id                 events, as their own messages
  /kinfuse/event/person_left    i id               (a last bundle of these when the run ends)
then per person (ids ascending)
  /kinfuse/person/<id>/joints     f x y z per joint, k4abt order (96 floats), world axes
  /kinfuse/person/<id>/confidence i level per joint (0 NONE .. 3 HIGH)
  /kinfuse/person/<id>/pelvis     f x y z
  /kinfuse/person/<id>/facing     f x y z: horizontal unit vector the torso faces
Positions in mm (default) or m (units="m"). A frame whose bundle would not fit one UDP datagram
(65,507 bytes: about 75 people) goes as one bundle with the frame messages and one bundle per
person. Plain float32 / int32 arguments and literal addresses.

The messages are encoded here, vectorised (numpy's big-endian float32 for the joints), not with
python-osc's builder: it packs argument by argument, ~0.35 ms for one person's joints, which at
30 fused frames a second of a crowd is a visible share of a fuse (benchmarks/DECISIONS.md). The
tests read every bundle back with python-osc's parser and server. The socket is non-blocking
and connectionless: a receiver that is absent costs nothing, a full send buffer drops the frame
(counted), and an error from the network (unreachable, no route) is counted, said once in a
warning, and never stops the fuse.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Callable

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.fuse.sides import side_joints
from kinfuse.fuse.up import UpDirection
from kinfuse.io.fused import FusedFrame
from kinfuse.skeleton import JointSet

MAX_DATAGRAM = 65_507  # the largest UDP payload over IPv4
IMMEDIATELY = b"\x00\x00\x00\x00\x00\x00\x00\x01"
UNITS = {"mm": 1.0, "m": 1e-3}
# A person is gone when the fused output has not had them for this long: the tracked matcher
# keeps a person's id through shorter absences (hidden behind someone, a sensor's dropout), so
# a frame or two without them is no leaving.
LEFT_AFTER_USEC = 1_000_000


def parse_target(text: str, option: str = "--osc") -> tuple[str, int]:
    """HOST:PORT (HOST a name, an IPv4 address or [IPv6]) -> (host, port), checked (UsageError)."""
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UsageError(f"{option} {text!r}: expected HOST:PORT with a port 1-65535 (like "
                         "127.0.0.1:9000)")
    return host, int(port)


def resolve(host: str, port: int, option: str = "--osc") -> tuple:
    """The socket address to send to (resolved once: a name is not looked up per frame)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as e:
        raise UsageError(f"{option} {host}:{port}: cannot resolve {host!r} "
                         f"({getattr(e, 'strerror', None) or e})") from None
    family, _, _, _, address = infos[0]
    return family, address


def osc_string(text: str) -> bytes:
    raw = text.encode()
    return raw + b"\x00" * (4 - len(raw) % 4)


def message(address: str, tags: str, payload: bytes) -> bytes:
    """One OSC message: address, type tags (without the comma), the arguments' bytes."""
    return osc_string(address) + osc_string("," + tags) + payload


def bundle(messages: list[bytes]) -> bytes:
    return b"#bundle\x00" + IMMEDIATELY + b"".join(
        struct.pack(">i", len(m)) + m for m in messages)


class OscBridge:
    """A fused-frame sink (kinfuse.io.sink) sending the address space above to host:port."""

    def __init__(self, host: str, port: int, joint_set: JointSet, units: str = "mm",
                 up: np.ndarray | None = None, warn: Callable[[str], None] | None = None):
        if units not in UNITS:
            raise UsageError(f"--osc-units must be mm or m, got {units!r}")
        family, self.address = resolve(host, port)
        self.target = f"{host}:{port}"
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if family == socket.AF_INET:  # a subnet's broadcast address is a common OSC target
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        self.js = joint_set
        self.scale = UNITS[units]
        self.units = units
        self.up = None if up is None else np.asarray(up, float)
        self._up_est = None
        self._sides = None
        self.warn = warn
        J = joint_set.n_joints
        self._joint_tags = osc_string("," + "f" * (3 * J))
        self._conf_tags = osc_string("," + "i" * J)
        self._addresses: dict[int, tuple[bytes, ...]] = {}
        self.present: dict[int, int] = {}  # id -> last frame time seen
        self.frames = self.bundles = self.messages = self.bytes = 0
        self.events = 0
        self.dropped = self.failed = 0
        self.warnings: list[str] = []
        self._first_usec: int | None = None

    def _person_addresses(self, pid: int) -> tuple[bytes, ...]:
        a = self._addresses.get(pid)
        if a is None:
            base = f"/kinfuse/person/{pid}/"
            a = self._addresses[pid] = tuple(osc_string(base + k) for k in
                                             ("joints", "confidence", "pelvis", "facing"))
        return a

    def _up(self, frame: FusedFrame) -> np.ndarray:
        if self.up is not None:
            return self.up
        if self._up_est is None:
            self._up_est = UpDirection(self.js)
        self._up_est.update(frame.positions_mm, frame.confidence)
        return self._up_est.vector if self._up_est.vector is not None else np.array([0, 0, 1.0])

    def _facing(self, pos: np.ndarray, up: np.ndarray) -> np.ndarray:
        """(P, 3) horizontal unit vectors the torsos face: hips and shoulders right to left,
        crossed with up (kinfuse.fuse.sides.torso_facing's rule, as two matrix products: np.cross
        and that function's cache cost ~80 us a frame, more than the rest of a bundle)."""
        if self._sides is None:  # +1 at the left hip and shoulder, -1 at the right ones
            j = side_joints(self.js)
            w = np.zeros(self.js.n_joints)
            w[j["left"]], w[j["right"]] = 1.0, -1.0
            self._sides = w
        x, y, z = up.tolist()
        cross_up = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])  # a @ it = a x up
        f = (self._sides @ pos) @ cross_up
        n = np.sqrt(np.einsum("ij,ij->i", f, f))[:, None]
        return np.divide(f, n, out=np.zeros_like(f), where=n > 1e-9)

    def frame_messages(self, frame: FusedFrame) -> tuple[list[bytes], list[list[bytes]]]:
        """The frame's own messages and, per person, theirs (ids ascending)."""
        t = int(frame.timestamp_usec)
        if self._first_usec is None:
            self._first_usec = t
        ids = frame.ids.tolist()
        events = []
        for pid in ids:
            if pid not in self.present:
                events.append(message("/kinfuse/event/person_entered", "i",
                                      struct.pack(">i", pid)))
            self.present[pid] = t
        for pid, last in list(self.present.items()):
            if t - last >= LEFT_AFTER_USEC:
                del self.present[pid]
                events.append(message("/kinfuse/event/person_left", "i", struct.pack(">i", pid)))
        self.events += len(events)
        head = [
            message("/kinfuse/frame", "iif", struct.pack(">iif", self.frames % 2**31, len(ids),
                                                         (t - self._first_usec) / 1e6)),
            message("/kinfuse/time", "ii", struct.pack(">ii", t // 1_000_000, t % 1_000_000)),
            message("/kinfuse/people", "i" * len(ids), np.asarray(ids, ">i4").tobytes()),
            *events,
        ]
        people = []
        if ids:
            order = np.argsort(frame.ids, kind="stable")
            pos = frame.positions_mm[order]
            pos = (pos if self.scale == 1.0 else pos * self.scale).astype(">f4")
            conf = frame.confidence[order].astype(np.int32).byteswap()  # big-endian bytes
            facing = self._facing(frame.positions_mm[order], self._up(frame)).astype(">f4")
            pelvis = pos[:, self.js.pelvis_index]
            for k, i in enumerate(order.tolist()):
                a_joints, a_conf, a_pelvis, a_facing = self._person_addresses(ids[i])
                people.append([
                    a_joints + self._joint_tags + pos[k].tobytes(),
                    a_conf + self._conf_tags + conf[k].tobytes(),
                    a_pelvis + b",fff\x00\x00\x00\x00" + pelvis[k].tobytes(),
                    a_facing + b",fff\x00\x00\x00\x00" + facing[k].tobytes(),
                ])
        return head, people

    def send(self, frame: FusedFrame) -> None:
        head, people = self.frame_messages(frame)
        whole = bundle(head + [m for p in people for m in p])
        if len(whole) <= MAX_DATAGRAM:
            self._send(whole, len(head) + 4 * len(people))
        else:  # one bundle for the frame, one per person
            self._send(bundle(head), len(head))
            for p in people:
                self._send(bundle(p), len(p))
        self.frames += 1

    def _send(self, data: bytes, n_messages: int) -> None:
        try:
            self.sock.sendto(data, self.address)
        except BlockingIOError:  # the send buffer is full: this bundle is dropped, never waited
            self.dropped += 1
            return
        except OSError as e:
            self.failed += 1
            if self.failed == 1:
                text = (f"--osc {self.target}: cannot send ({e.strerror or e}); the fuse goes "
                        "on and counts the bundles lost")
                self.warnings.append(text)
                if self.warn is not None:
                    self.warn(text)
            return
        self.bundles += 1
        self.messages += n_messages
        self.bytes += len(data)

    def report(self) -> str:
        lost = f", {self.dropped} dropped (send buffer full)" if self.dropped else ""
        lost += f", {self.failed} failed (network)" if self.failed else ""
        return (f"OSC to {self.target}: {self.frames} frames in {self.bundles} bundles "
                f"({self.messages} messages, {self.events} events, {self.bytes / 1e6:.2f} MB, "
                f"{self.units}){lost}")

    def close(self) -> None:
        """The run ends: everyone still present leaves (one last bundle), then the socket."""
        if self.present:
            left = [message("/kinfuse/event/person_left", "i", struct.pack(">i", pid))
                    for pid in sorted(self.present)]
            self.present.clear()
            self.events += len(left)
            self._send(bundle(left), len(left))
        self.sock.close()
