"""The simulated rig: a room, people walking, N virtual Azure Kinects, and ground truth.

Two ways in:

- `SimBackend(scene="paper", seed=0, sensors=None, people=None, seconds=None, depth=True,
  depth_fps=2.0, ir=True, depth_from_s=0.0)` is a record Backend (`kinfuse record --device sim`): `.sensors`,
  `captures(stop)`, `session_info()`, and `finish(session_dir)`, which writes
  `truth/extrinsics.json` (true sensor_to_world; world = floor frame, z up, mm) and
  `truth/people.jsonl` (kinfuse.io.truth: per master frame every person's true joints in world
  mm, `sources` sensor -> body_id for each sensor reporting them, `flipped` sensors reporting
  them mirrored). `backend.frames()` yields (captures of one instant, TruthFrame) directly.
- `simulate(scene, seed, **options) -> Simulation` runs a backend to the end in memory:
  `.captures` (time order), `.truth` (TruthFrames), `.extrinsics`, `.bodies(sensor)`,
  `.depth_captures(sensor)`, `.info`. For tests and benchmarks, e.g.
  `sim = simulate("crowd", seed=1, seconds=3, depth=False)`.

Scenes (scenes.py): paper, crowd, facing, room4, walk, and the real exercise rig's exercise,
standing, exercise2, stepback (exercise.py moves people in place); `sensors`/`people` take a count or
explicit poses / walkers.PersonSpec lists, `seconds` the duration. The run is deterministic:
one seed gives byte-identical streams and truth; body streams are the same with or without depth.

Timing: 30 Hz master clock; sensor 0 is MASTER, sensor i SUBORDINATE captures 160 * i us later
(its device timestamps are master time + delay); `clock_offsets={sensor: usec}` shifts a sensor's
device clock without declaring it. Bodies come with every capture, an IMU sample
(accelerometer reading gravity in the sensor's accelerometer axes) too, depth and IR every
`30 / depth_fps`-th frame.

Modules: scene (room meshes, obstacles), walkers (paths, pauses, social force), exercise
(activities in place: exercising, standing, stepping back), body
(proportions, gait, joint frames, meshes), rig (virtual sensors, sync, IMU), tracking (body
tracker error model), depth (ray-cast depth and IR), scenes (named set-ups), backend, simulate.
"""

from kinfuse.record.sim.backend import SimBackend
from kinfuse.record.sim.scenes import SCENES
from kinfuse.record.sim.simulate import Simulation, simulate
from kinfuse.record.sim.walkers import PersonSpec, Waypoint

__all__ = ["SCENES", "PersonSpec", "SimBackend", "Simulation", "Waypoint", "simulate"]
