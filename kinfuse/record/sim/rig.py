"""Virtual Azure Kinects: where they hang, what each depth pixel looks along, sync and IMU.

A sensor's pose is `sensor_to_world` (4x4, mm) of its depth camera frame (x right, y down,
z forward). All virtual sensors share the real factory calibration shipped next to this module
(NFOV unbinned, 640x576); they differ in serial number, pose and wired-sync role: sensor 0 is
MASTER, sensor i > 0 SUBORDINATE with a delay of 160 * i microseconds, and all of them stamp
captures with the master's clock (capture time = master frame time + delay), unless a
`clock_offset_usec` shifts one sensor's device clock (a rig whose clocks are not synchronised).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from kinfuse.camera import CameraCalibration
from kinfuse.geometry import invert_transform, make_transform
from kinfuse.record.backend import SensorSpec
from kinfuse.record.sim.scene import Room

CALIBRATION_PATH = Path(__file__).with_name("factory_calibration.json")
DEPTH_MODE = "NFOV_UNBINNED"
FPS = 30
SUBORDINATE_STEP_USEC = 160
START_USEC = 200_000  # device time of the first capture, as a device a moment after start
GRAVITY_M_S2 = 9.80665


@lru_cache(maxsize=1)
def factory_calibration() -> tuple[bytes, CameraCalibration]:
    """The shipped calibration (bytes) and its model; shared, so its ray table is built once."""
    raw = CALIBRATION_PATH.read_bytes()
    return raw, CameraCalibration.from_json(raw, depth_mode=DEPTH_MODE)


def frame_time_usec(k: int) -> int:
    """Master-clock time of body frame k (30 Hz, rounded to whole microseconds)."""
    return START_USEC + (k * 1_000_000 + FPS // 2) // FPS


def look_at(position_mm, target_mm, roll_deg: float = 0.0) -> np.ndarray:
    """sensor_to_world of a depth camera at `position_mm` looking at `target_mm`, z up world."""
    p = np.asarray(position_mm, float)
    z = np.asarray(target_mm, float) - p
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # points down-ish: the image's rows grow towards the floor
    R = np.stack([x, y, z], axis=1)
    r = np.radians(roll_deg)
    roll = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return make_transform(R @ roll, p)


def wall_mounts(room: Room, angles_deg, center_xy, rng: np.random.Generator,
                height_mm: float = 1800.0, target_z_mm: float = 900.0, inset_mm: float = 250.0,
                jitter: bool = True, aim_xy=None) -> list[np.ndarray]:
    """Sensors on the walls: for each angle, where a ray from `center_xy` meets the walls (inset),
    looking at `aim_xy` (default the centre) at `target_z_mm`. With `jitter`, heights vary
    +-100 mm, the aim point +-150 mm, roll +-1 degree."""
    cx, cy = center_xy
    poses = []
    for ang in np.radians(np.asarray(angles_deg, float)):
        d = np.array([np.cos(ang), np.sin(ang)])
        # Distance along d to the first wall, then clamp into the inset rectangle.
        with np.errstate(divide="ignore"):
            tx = np.where(d[0] > 0, (room.width_mm - cx) / d[0],
                          np.where(d[0] < 0, -cx / d[0], np.inf))
            ty = np.where(d[1] > 0, (room.depth_mm - cy) / d[1],
                          np.where(d[1] < 0, -cy / d[1], np.inf))
        xy = np.array([cx, cy]) + d * min(float(tx), float(ty))
        xy = np.clip(xy, inset_mm, [room.width_mm - inset_mm, room.depth_mm - inset_mm])
        ax, ay = (cx, cy) if aim_xy is None else aim_xy
        h, aim, roll = height_mm, np.array([ax, ay, target_z_mm]), 0.0
        if jitter:
            h += rng.uniform(-100.0, 100.0)
            aim = aim + np.r_[rng.uniform(-150.0, 150.0, 2), rng.uniform(-100.0, 100.0)]
            roll = rng.uniform(-1.0, 1.0)
        poses.append(look_at([xy[0], xy[1], h], aim, roll))
    return poses


@dataclass(eq=False)
class VirtualSensor:
    """One simulated device: identity, pose, timing and its depth camera model."""

    index: int
    sensor_to_world: np.ndarray
    calibration: CameraCalibration
    calibration_json: bytes
    seed: int = 0
    # Added to every device timestamp and not declared anywhere (an unsynchronised clock).
    clock_offset_usec: int = 0
    id: str = field(init=False)
    serial: str = field(init=False)

    def __post_init__(self):
        self.id = f"sensor{self.index}"
        # Twelve digits like a real Azure Kinect serial; distinct per index.
        self.serial = f"{900000 + self.index:06d}{self.seed % 1_000_000:06d}"

    @property
    def delay_usec(self) -> int:
        return SUBORDINATE_STEP_USEC * self.index

    @property
    def intrinsics(self):
        return self.calibration.depth

    @cached_property
    def world_to_sensor(self) -> np.ndarray:
        return invert_transform(self.sensor_to_world)

    @property
    def position_mm(self) -> np.ndarray:
        return self.sensor_to_world[:3, 3]

    def spec(self) -> SensorSpec:
        return SensorSpec(
            id=self.id, serial=self.serial, calibration_json=self.calibration_json,
            depth_mode=DEPTH_MODE, color_mode="OFF", fps=FPS,
            wired_sync_mode="MASTER" if self.index == 0 else "SUBORDINATE",
            subordinate_delay_usec=self.delay_usec, depth_delay_usec=0,
            start_offset_usec=START_USEC + self.delay_usec + self.clock_offset_usec,
            body_tracking=True,
        )

    @cached_property
    def fov_mask(self) -> np.ndarray:
        """(H, W) pixels the NFOV depth camera measures: inside the lens model, corners cut off
        (the real NFOV image is a hexagon-like window; this is an approximation of it)."""
        K = self.intrinsics
        rays = K.ray_table()
        vv, uu = np.mgrid[0:K.height, 0:K.width]
        u = (uu - (K.width - 1) / 2) / (K.width / 2)
        v = (vv - (K.height - 1) / 2) / (K.height / 2)
        return np.isfinite(rays[..., 0]) & (np.abs(u) + np.abs(v) <= 1.5)

    @cached_property
    def pixel_rays_world(self) -> np.ndarray:
        """(M, 6) float32 origin + direction per measured pixel (row-major over `fov_mask`);
        directions are the camera rays (x/z, y/z, 1) turned into the world, so a hit's distance
        parameter is the pixel's depth value."""
        rays = self.intrinsics.ray_table()[self.fov_mask]
        R = self.sensor_to_world[:3, :3]
        dirs = rays @ R.T
        origin = np.broadcast_to(self.position_mm, dirs.shape)
        return np.ascontiguousarray(np.concatenate([origin, dirs], axis=1), dtype=np.float32)

    @cached_property
    def pixel_rays_tensor(self):
        """`pixel_rays_world` as an Open3D tensor, made once (the copy costs ~5 ms a frame)."""
        import open3d as o3d

        return o3d.core.Tensor(self.pixel_rays_world)

    @cached_property
    def pixel_ray_inv_norm(self) -> np.ndarray:
        """(M,) float32 1 / length of each pixel ray (depth -> distance along the ray)."""
        return (1.0 / np.linalg.norm(self.pixel_rays_world[:, 3:].astype(np.float64), axis=1)
                ).astype(np.float32)

    def to_sensor(self, points_world_mm: np.ndarray) -> np.ndarray:
        T = self.world_to_sensor
        return points_world_mm @ T[:3, :3].T + T[:3, 3]

    def in_view(self, points_sensor_mm: np.ndarray) -> np.ndarray:
        """(...,) True where a point in this sensor's frame projects into a measured pixel."""
        K = self.intrinsics
        pix, ok = K.project(points_sensor_mm)
        ok &= K.in_image(pix)
        col = np.clip(np.rint(pix[..., 0]).astype(int), 0, K.width - 1)
        row = np.clip(np.rint(pix[..., 1]).astype(int), 0, K.height - 1)
        return ok & self.fov_mask[row, col]

    def imu_sample(self, timestamp_usec: int, rng: np.random.Generator) -> np.ndarray:
        """(1, 8) IMU sample of a sensor at rest: the accelerometer reads the reaction to gravity
        (up, +9.81 m/s^2) in its own axes, the gyroscope ~0; small white noise on both."""
        up_depth = self.world_to_sensor[:3, :3] @ np.array([0.0, 0.0, GRAVITY_M_S2])
        cal = self.calibration
        if cal.accel_to_depth is not None:
            acc = cal.accel_to_depth[:3, :3].T @ up_depth
        else:
            acc = up_depth
        acc = acc + rng.normal(0.0, 0.01, 3)
        gyro = rng.normal(0.0, 0.001, 3)
        ts_ns = float(timestamp_usec) * 1000.0
        return np.array([[ts_ns, *acc, ts_ns, *gyro]])
