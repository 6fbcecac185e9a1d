"""Lab streaming layer (pylsl): a Mocap stream of the fused people and a marker stream of events,
so that LabRecorder stores them beside EEG, eye trackers and the rest of a study's devices.

Mocap stream `NAME` (type "Mocap", float32, nominal rate the fused rate, default 30 Hz):
`slots` persons x J joints x (x, y, z) channels in metres (LSL's mocap meta-data conventions
strongly prefer metres), the fused world's axes; channel k = (slot * J + joint) * 3 + axis. The
XML description carries per channel `label` (`P<slot>_<JOINT>_<X|Y|Z>`), `marker` (the joint),
`object` (`person<slot>`), `type` (PositionX/Y/Z) and `unit` (meters), the markers under
setup/markers, and a `kinfuse` element (joint set, slots, frame, how slots are given). A
channel count is fixed for the life of a stream, so people take slots: a person entering takes
the lowest free slot and keeps it until they have left (not seen for a second, as for OSC);
a slot without a person is NaN. Someone entering while every slot is taken is left out of the
Mocap stream (counted, one warning; raise `slots`), never in another person's slot.

Marker stream `NAME-events` (type "Markers", irregular rate, one string channel): JSON per
event, `{"event": "person_entered", "id": 3, "slot": 0, "timestamp_usec": ...}` (slot -1 when
none was free), `person_left` likewise; everyone still present leaves when the run ends.

Sample times: LSL's local_clock() when sent; in live fusion (wall_clock=True, the fused
timestamps being the fuser's wall clock), minus how long ago the fused instant was, so the
latency of fusing is not in the time stamps. Configuration: liblsl reads the file named by
the LSLAPICFG environment variable (docs/bridges.md: the machine-only one the tests use).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import orjson

from kinfuse.bridges.osc import LEFT_AFTER_USEC
from kinfuse.errors import DependencyError, UsageError
from kinfuse.io.fused import FusedFrame
from kinfuse.skeleton import JointSet

MAX_SLOTS = 64


def _pylsl():
    try:
        import pylsl
    except ImportError:
        raise DependencyError("--lsl needs pylsl: pip install 'kinfuse[bridges]'") from None
    except RuntimeError as e:  # the wheel without a usable liblsl for this machine
        raise DependencyError(f"--lsl: pylsl cannot load liblsl ({e})") from None
    return pylsl


class LslBridge:
    """A fused-frame sink (kinfuse.io.sink) pushing to two LSL outlets (module doc)."""

    def __init__(self, name: str, joint_set: JointSet, slots: int = 4, rate_hz: float = 30.0,
                 wall_clock: bool = False, warn: Callable[[str], None] | None = None):
        if not name or not name.strip():
            raise UsageError("--lsl needs a stream name")
        if not 1 <= slots <= MAX_SLOTS:
            raise UsageError(f"--lsl-slots must be 1 to {MAX_SLOTS}, got {slots}")
        pylsl = _pylsl()
        self.pylsl = pylsl
        self.name, self.js, self.slots = name, joint_set, slots
        self.wall_clock = wall_clock
        self.warn = warn
        J = joint_set.n_joints
        info = pylsl.StreamInfo(name, "Mocap", slots * J * 3, float(rate_hz), pylsl.cf_float32,
                                f"kinfuse-{name}-mocap")
        describe(info, joint_set, slots)
        self.outlet = pylsl.StreamOutlet(info)
        events = pylsl.StreamInfo(f"{name}-events", "Markers", 1, pylsl.IRREGULAR_RATE,
                                  pylsl.cf_string, f"kinfuse-{name}-events")
        events.desc().append_child_value("kinfuse", "person_entered / person_left as JSON")
        self.markers = pylsl.StreamOutlet(events)
        self.sample = np.full((1, slots * J * 3), np.nan, np.float32)
        self.slot_of: dict[int, int] = {}
        self.last_seen: dict[int, int] = {}
        self.samples = self.events = self.left_out = 0
        self.warnings: list[str] = []

    def _stamp(self, t_usec: int) -> float:
        now = self.pylsl.local_clock()
        if self.wall_clock:
            return now - max(0.0, time.time() - t_usec / 1e6)
        return now

    def _event(self, kind: str, pid: int, slot: int, t_usec: int, stamp: float) -> None:
        self.markers.push_sample([orjson.dumps({"event": kind, "id": pid, "slot": slot,
                                                "timestamp_usec": int(t_usec)}).decode()], stamp)
        self.events += 1

    def send(self, frame: FusedFrame) -> None:
        t = int(frame.timestamp_usec)
        stamp = self._stamp(t)
        J3 = self.js.n_joints * 3
        ids = frame.ids.tolist()
        for pid in ids:
            if pid not in self.last_seen:
                free = sorted(set(range(self.slots)) - set(self.slot_of.values()))
                slot = free[0] if free else -1
                if slot >= 0:
                    self.slot_of[pid] = slot
                else:
                    self.left_out += 1
                    if self.left_out == 1:
                        text = (f"--lsl {self.name}: person {pid} entered with all "
                                f"{self.slots} slots taken; left out of the Mocap stream "
                                "(raise --lsl-slots)")
                        self.warnings.append(text)
                        if self.warn is not None:
                            self.warn(text)
                self._event("person_entered", pid, slot, t, stamp)
            self.last_seen[pid] = t
        for pid, last in list(self.last_seen.items()):
            if t - last >= LEFT_AFTER_USEC:
                self._leave(pid, t, stamp)
        self.sample.fill(np.nan)
        for i, pid in enumerate(ids):
            slot = self.slot_of.get(pid)
            if slot is not None:
                self.sample[0, slot * J3:(slot + 1) * J3] = frame.positions_mm[i].ravel() / 1000.0
        self.outlet.push_chunk(self.sample, stamp)
        self.samples += 1

    def _leave(self, pid: int, t: int, stamp: float) -> None:
        del self.last_seen[pid]
        self._event("person_left", pid, self.slot_of.pop(pid, -1), t, stamp)

    def report(self) -> str:
        out = (f"LSL {self.name}: {self.samples} Mocap samples ({self.slots} slots x "
               f"{self.js.n_joints} joints x xyz, metres), {self.events} events on "
               f"{self.name}-events")
        return out + (f", {self.left_out} people left out (slots full)" if self.left_out else "")

    def close(self) -> None:
        stamp = self.pylsl.local_clock()
        for pid in sorted(self.last_seen):
            self._leave(pid, max(self.last_seen.values()), stamp)
        # the outlets go with their objects (liblsl closes them); drop ours now
        self.outlet = self.markers = None


def describe(info, js: JointSet, slots: int) -> None:
    """The Mocap stream's XML description (LSL's mocap meta-data conventions)."""
    desc = info.desc()
    channels = desc.append_child("channels")
    for s in range(slots):
        for name in js.joint_names:
            for axis in "XYZ":
                ch = channels.append_child("channel")
                ch.append_child_value("label", f"P{s}_{name}_{axis}")
                ch.append_child_value("marker", name)
                ch.append_child_value("object", f"person{s}")
                ch.append_child_value("type", f"Position{axis}")
                ch.append_child_value("unit", "meters")
    acq = desc.append_child("acquisition")
    acq.append_child_value("manufacturer", "kinfuse")
    acq.append_child_value("model", "fused multi-sensor body tracking (Azure Kinect)")
    setup = desc.append_child("setup")
    markers = setup.append_child("markers")
    for name in js.joint_names:
        markers.append_child("marker").append_child_value("label", name)
    k = desc.append_child("kinfuse")
    k.append_child_value("joint_set", js.name)
    k.append_child_value("slots", str(slots))
    k.append_child_value("frame", "world")
    k.append_child_value("layout", "channel = (slot * joints + joint) * 3 + axis")
    k.append_child_value("slots_rule", "a person entering takes the lowest free slot until "
                         "they leave (unseen for 1 s); an empty slot is NaN; ids and slots on "
                         "the events stream")
