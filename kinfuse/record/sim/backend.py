"""SimBackend: the simulated rig behind the record Backend interface, plus ground truth.

Per master-clock frame (30 Hz): the crowd steps, bodies are posed, their meshes and the room go
into one ray-casting scene; then for every sensor (at its subordinate delay) the tracker model
turns the true joints into a body frame, and on depth frames the sensor's depth and IR images
are rendered. Every random stream is spawned from the seed, one per purpose and sensor, so the
body streams do not change when depth is switched off or its rate changed.
"""

from __future__ import annotations

import pickle
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from kinfuse.errors import UsageError
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.io.truth import TruthFrame, TruthWriter
from kinfuse.record.backend import Backend, Capture
from kinfuse.record.sim.body import BodyShapes, body_axes, joint_frames, meshes, mirrored, pose
from kinfuse.record.sim.depth import DepthModel, render
from kinfuse.record.sim.rig import FPS, VirtualSensor, factory_calibration, frame_time_usec
from kinfuse.record.sim.scene import Room, raycaster
from kinfuse.record.sim.scenes import build_scene
from kinfuse.record.sim.tracking import SensorTracker, TrackingModel, joint_visibility
from kinfuse.record.sim.walkers import Crowd, PersonSpec
from kinfuse.skeleton import K4ABT32

WORLD = {"frame": "floor", "up": "z", "units": "mm"}
_STREAMS_PER_SENSOR = 3  # tracking, depth, imu
_STREAMS_SHARED = 3  # scene, crowd, bodies
_EXTRA_TRACKING_STREAM = 10_000  # + sensor index: the realistic tracking effects' draws
_EXTRA_DEPTH_STREAM = 20_000  # + sensor index: the realistic depth effects' draws
_NOISE_TRACKING_STREAM = 30_000  # + sensor index: the real-like tracking noise's draws


class SimBackend(Backend):
    """A simulated multi-Kinect rig. See kinfuse.record.sim for the scenes and the models.

    depth: render depth (and IR when `ir`) every `30 / depth_fps`-th frame, starting with frame
    0, skipping those before `depth_from_s` (e.g. only once the paper scene's person stands by
    the boxes, to keep a session small); body frames and an IMU sample come with every capture.
    `tracking` (a TrackingModel, or "basic" / "realistic"; default: the scene's) and
    `depth_model` (likewise) replace the error models' parameters, `room` the scene's room.

    clock_offsets: sensor id -> microseconds added to that sensor's device timestamps (bodies,
    depth, IMU, the MKV start offset) with nothing in the files saying so, as a rig with
    unsynchronised clocks or a wrong time offset records; the truth keeps the true alignment
    (master time). With a negative offset every clock starts later by as much, so no device
    time is negative.
    """

    name = "sim"

    def __init__(self, scene: str = "paper", seed: int = 0,
                 sensors: int | Sequence[np.ndarray] | None = None,
                 people: int | Sequence[PersonSpec] | None = None, seconds: float | None = None,
                 depth: bool = True, depth_fps: float = 2.0, ir: bool = True,
                 depth_from_s: float = 0.0,
                 tracking: TrackingModel | str | None = None, depth_model: DepthModel | str | None = None,
                 room: Room | None = None, clock_offsets: dict[str, int] | None = None):
        if depth and not 0 < depth_fps <= FPS:
            raise UsageError(f"depth_fps must be in (0, {FPS}], got {depth_fps}")
        self.scene_name, self.seed = scene, int(seed)
        self.depth, self.depth_fps, self.ir = bool(depth), float(depth_fps), bool(ir)
        self.depth_from_frame = int(np.ceil(float(depth_from_s) * FPS - 1e-9))
        self._seeds = np.random.SeedSequence(self.seed)
        rng_scene = self._rng(0)
        self.setup = build_scene(scene, rng_scene, sensors, people, seconds, room)
        if tracking is None or isinstance(tracking, str):
            try:
                tracking = TrackingModel.preset(tracking or self.setup.tracking)
            except ValueError as e:
                raise UsageError(str(e)) from None
        self.tracking = tracking
        if depth_model is None or isinstance(depth_model, str):
            try:
                depth_model = DepthModel.preset(depth_model or self.setup.depth)
            except ValueError as e:
                raise UsageError(str(e)) from None
        self.depth_model = depth_model
        raw, cal = factory_calibration()
        offsets = {str(k): int(v) for k, v in (clock_offsets or {}).items()}
        ids = [f"sensor{i}" for i in range(len(self.setup.sensor_poses))]
        unknown = sorted(set(offsets) - set(ids))
        if unknown:
            raise UsageError(f"clock offset for unknown sensor(s) {', '.join(unknown)} "
                             f"(this rig has {', '.join(ids)})")
        self.clock_base_usec = max([0] + [-v for v in offsets.values()])
        self.clock_offsets = offsets
        self.rig = [VirtualSensor(i, T, cal, raw, self.seed,
                                  offsets.get(ids[i], 0) + self.clock_base_usec)
                    for i, T in enumerate(self.setup.sensor_poses)]
        self.sensors = [s.spec() for s in self.rig]
        self.person_ids = list(range(1, len(self.setup.people) + 1))
        self.n_frames = int(round(self.setup.seconds * FPS))
        self.length_s = self.n_frames / FPS
        self.depth_every = max(1, int(round(FPS / self.depth_fps)))
        self._truth_tmp = None
        self._truth_frames = 0

    def _rng(self, k: int) -> np.random.Generator:
        # SeedSequence children are keyed by index, so stream k never depends on how many exist.
        return np.random.default_rng(np.random.SeedSequence(self._seeds.entropy, spawn_key=(k,)))

    def _sensor_rng(self, i: int, purpose: int) -> np.random.Generator:
        return self._rng(_STREAMS_SHARED + _STREAMS_PER_SENSOR * i + purpose)

    @property
    def sensor_to_world(self) -> dict[str, np.ndarray]:
        return {s.id: s.sensor_to_world.copy() for s in self.rig}

    def session_info(self) -> dict:
        info = {"scene": self.scene_name, "seed": self.seed, "people": len(self.person_ids),
                "seconds": self.setup.seconds, "depth_fps": self.depth_fps if self.depth else 0}
        if self.depth and self.depth_from_frame:
            info["depth_from_s"] = self.depth_from_frame / FPS
        return info

    # -- the simulation --------------------------------------------------------------------------

    def frames(self, stop: Callable[[], bool] = lambda: False) -> Iterator[
            tuple[list[Capture], TruthFrame]]:
        """Per master frame: every sensor's capture (in time order) and the ground truth."""
        setup, rig, P = self.setup, self.rig, len(self.setup.people)
        shapes = BodyShapes.draw([p.height_mm for p in setup.people], self._rng(2))
        crowd = Crowd(setup.room, setup.people, self._rng(1), dt_s=1 / FPS,
                      stride_mm=shapes.stride_mm, seconds=setup.seconds)
        trackers = [SensorTracker(P, self._sensor_rng(i, 0), self.tracking, 1 / FPS,
                                  self._rng(_EXTRA_TRACKING_STREAM + i),
                                  self._rng(_NOISE_TRACKING_STREAM + i), i)
                    for i in range(len(rig))]
        depth_rngs = [self._sensor_rng(i, 1) for i in range(len(rig))]
        depth_extra = [self._rng(_EXTRA_DEPTH_STREAM + i) for i in range(len(rig))]
        imu_rngs = [self._sensor_rng(i, 2) for i in range(len(rig))]
        static = setup.room.mesh()
        own_depth = shapes.joint_radius_mm
        ids = np.array(self.person_ids, np.int64)
        prev = None
        for k in range(self.n_frames):
            if stop():
                return
            script = setup.script  # the display scene: scripted people, their truth kept
            state = crowd.step() if script is None else script.state(k, shapes)
            joints = pose(state, shapes)
            if script is not None:
                joints = script.pose(k, joints, shapes)
            vel = np.zeros_like(joints) if prev is None else (joints - prev) * FPS
            prev = joints
            rot_w = joint_frames(joints, state.heading_rad)
            mirror_w, mirror_rot_w = mirrored(joints, state.heading_rad)
            verts, tris = meshes(joints, state.heading_rad, shapes)
            scene = raycaster(static, verts, tris)
            fwd, _ = body_axes(state.heading_rad)
            t_master = frame_time_usec(k) + self.clock_base_usec
            render_depth = (self.depth and k % self.depth_every == 0
                            and k >= self.depth_from_frame)
            captures = []
            sources: list[dict[str, int]] = [{} for _ in range(P)]
            flipped: list[list[str]] = [[] for _ in range(P)]
            for i, s in enumerate(rig):
                ts = t_master + s.delay_usec + s.clock_offset_usec - self.clock_base_usec
                lead = vel * (s.delay_usec * 1e-6)  # where everyone is at this sensor's instant
                jw = joints + lead
                R = s.world_to_sensor[:3, :3]
                if P:
                    occluded = joint_visibility(scene, s.position_mm, jw, own_depth, self.tracking)
                else:
                    occluded = np.zeros((0, K4ABT32.n_joints), bool)
                js = s.to_sensor(jw)
                to_sensor = s.position_mm[:2] - state.xy_mm
                to_sensor /= np.maximum(np.linalg.norm(to_sensor, axis=1, keepdims=True), 1e-9)
                facing = np.sum(fwd[:, :2] * to_sensor, axis=1)
                report = trackers[i].step(
                    ts, k, js, R @ rot_w, s.to_sensor(mirror_w + lead[:, K4ABT32.mirror]),
                    R @ mirror_rot_w, s.in_view(js), occluded, facing)
                for n, p in enumerate(report.person_index):
                    sources[p][s.id] = int(report.frame.ids[n])
                    if report.flipped[n]:
                        flipped[p].append(s.id)
                depth = ir = None
                if render_depth:
                    depth, ir = render(scene, s, depth_rngs[i], self.depth_model, self.ir,
                                       setup.room, depth_extra[i])
                captures.append(Capture(s.id, ts, depth, ir, report.frame,
                                        s.imu_sample(ts, imu_rngs[i])))
            yield captures, TruthFrame(t_master, ids, joints, sources, flipped)

    # -- Backend ---------------------------------------------------------------------------------

    def captures(self, stop: Callable[[], bool]) -> Iterator[Capture]:
        """Captures in time order; the truth of each frame is kept (in an anonymous temporary
        file, so memory stays flat) until `finish` writes it next to the session."""
        if self._truth_tmp is not None:
            self._truth_tmp.close()
        self._truth_tmp = tempfile.TemporaryFile()
        self._truth_frames = 0
        for captures, truth in self.frames(stop):
            pickle.dump(truth, self._truth_tmp, protocol=pickle.HIGHEST_PROTOCOL)
            self._truth_frames += 1
            yield from captures

    def finish(self, session_dir) -> dict:
        """Write truth/extrinsics.json and truth/people.jsonl; return their session paths."""
        out = Path(session_dir)
        (out / "truth").mkdir(parents=True, exist_ok=True)  # outputs never create directories
        write_extrinsics(out / "truth" / "extrinsics.json", self.extrinsics())
        with TruthWriter(out / "truth" / "people.jsonl", [s.id for s in self.rig],
                         self.person_ids) as writer:
            if self._truth_tmp is not None:
                tmp, self._truth_tmp = self._truth_tmp, None
                tmp.seek(0)
                for _ in range(self._truth_frames):
                    writer.write(pickle.load(tmp))
                tmp.close()
        written = {"extrinsics": "truth/extrinsics.json", "people": "truth/people.jsonl"}
        script = self.setup.script
        if script is not None:  # the display scene: the display and what the person did
            written.update(script.write_truth(out, [frame_time_usec(k) + self.clock_base_usec
                                                    for k in range(len(script.truth))]))
        return written

    def extrinsics(self) -> Extrinsics:
        return Extrinsics(self.sensor_to_world, dict(WORLD),
                          {s.id: {"serial": s.serial} for s in self.rig})
