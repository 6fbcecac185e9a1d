"""Ray-cast depth against the scene geometry computed by hand: floor, a box face, invalid pixels."""

import numpy as np
import pytest

from kinfuse.record.sim.depth import DepthModel, render
from kinfuse.record.sim.rig import VirtualSensor, factory_calibration, look_at
from kinfuse.record.sim.scene import Box, Room, raycaster

MODEL = DepthModel()
BOX = Box((3000.0, 3700.0), (600.0, 600.0, 800.0))  # its -x face is the plane x = 2700


@pytest.fixture(scope="module")
def rendered():
    raw, cal = factory_calibration()
    sensor = VirtualSensor(0, look_at([500, 3000, 1800], [3500, 3000, 600]), cal, raw)
    room = Room(6000, 6000, 2700, (BOX,))
    scene = raycaster(room.mesh(), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    depth, ir = render(scene, sensor, np.random.default_rng(0), MODEL)
    # Each pixel's ray in the world: origin o + t * d with d the camera ray (x/z, y/z, 1).
    d = sensor.intrinsics.ray_table() @ sensor.sensor_to_world[:3, :3].T
    return sensor, depth, ir, d


def _bound(t):
    return 5.0 * MODEL.sigma_mm(t) + 1.0  # 5 sigma of the noise plus rounding


def test_floor_pixels_match_the_ray_plane_intersection(rendered):
    sensor, depth, _, d = rendered
    o = sensor.position_mm
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -o[2] / d[..., 2]  # depth where the ray meets z = 0
    hit = o + t[..., None] * d
    cos_inc = np.abs(d[..., 2]) / np.linalg.norm(d, axis=2)
    # Floor in front of the box (nothing can block it), well inside range and incidence limits.
    floor = (sensor.fov_mask & (t > 600) & (t < 3700) & (hit[..., 0] < 2600)
             & (hit[..., 1] > 300) & (hit[..., 1] < 5700) & (cos_inc > np.cos(np.radians(75))))
    assert floor.sum() > 20000
    got = depth[floor].astype(float)
    valid = got > 0
    assert valid.mean() > 0.95  # only flying-pixel rules may drop a few
    assert np.all(np.abs(got[valid] - t[floor][valid]) <= _bound(t[floor][valid]))
    # The noise is there and unbiased.
    res = got[valid] - t[floor][valid]
    assert 0.5 < res.std() < 3 * MODEL.sigma_mm(3700)
    assert abs(res.mean()) < 0.5


def test_box_face_pixels_match_the_face_plane(rendered):
    sensor, depth, _, d = rendered
    o = sensor.position_mm
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (2700.0 - o[0]) / d[..., 0]
    hit = o + t[..., None] * d
    y0, y1 = 3400, 4000  # the face's extent along y; it spans z 0..800
    # Inside the face with a margin (edges may be flying pixels); the face faces the sensor.
    face = (sensor.fov_mask & (hit[..., 1] > y0 + 30) & (hit[..., 1] < y1 - 30)
            & (hit[..., 2] > 30) & (hit[..., 2] < 770))
    assert face.sum() > 1000
    got = depth[face].astype(float)
    assert np.all(got > 0)
    assert np.all(np.abs(got - t[face]) <= _bound(t[face]))


def test_out_of_range_grazing_and_unmeasured_pixels_are_zero(rendered):
    sensor, depth, ir, d = rendered
    o = sensor.position_mm
    assert np.all(depth[~sensor.fov_mask] == 0)
    # The far wall x = 6000 is 5.5 m away: beyond the 3.86 m range wherever it is seen.
    with np.errstate(invalid="ignore", divide="ignore"):
        t_wall = (6000.0 - o[0]) / d[..., 0]
    wall_hit = o + t_wall[..., None] * d
    wall = (sensor.fov_mask & (wall_hit[..., 2] > 900) & (wall_hit[..., 2] < 2600)
            & (np.abs(wall_hit[..., 1] - 3000) < 1500))
    assert wall.sum() > 1000 and np.all(depth[wall] == 0)
    # ... but IR still sees it.
    assert np.all(ir[wall] > 0)
    assert depth.dtype == np.uint16 and ir.dtype == np.uint16
    assert depth.shape == (576, 640)


def test_floor_seen_at_grazing_incidence_is_invalid():
    # A sensor 35 cm above the floor looking level sees the floor at > 80 degrees within range.
    raw, cal = factory_calibration()
    sensor = VirtualSensor(0, look_at([500, 3000, 350], [3500, 3000, 350]), cal, raw)
    scene = raycaster(Room(6000, 6000, 2700).mesh(), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    depth, _ = render(scene, sensor, np.random.default_rng(1), MODEL, ir=False)
    d = sensor.intrinsics.ray_table() @ sensor.sensor_to_world[:3, :3].T
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -350.0 / d[..., 2]
    cos_inc = np.abs(d[..., 2]) / np.linalg.norm(d, axis=2)
    in_range = sensor.fov_mask & (t > 600) & (t < 3700)
    grazing = in_range & (cos_inc < np.cos(np.radians(81)))
    steep = in_range & (cos_inc > np.cos(np.radians(79)))
    assert grazing.sum() > 1000 and np.all(depth[grazing] == 0)
    assert steep.sum() > 1000 and (depth[steep] > 0).mean() > 0.95


def test_the_far_side_of_a_depth_edge_is_invalid(rendered):
    _, depth, _, _ = rendered
    # The box's silhouette against the floor behind it: every valid pixel next to a valid pixel
    # much closer (by the flying-pixel rule) must not exist.
    z = depth.astype(float)
    z[z == 0] = np.nan
    with np.errstate(invalid="ignore"):
        down = z[1:] - z[:-1]  # pixel below minus pixel above
        thr = np.maximum(MODEL.edge_rel * z[1:], MODEL.edge_abs_mm) + 5 * MODEL.sigma_mm(4000)
        assert not np.any(down > thr)
        up = z[:-1] - z[1:]
        assert not np.any(up > np.maximum(MODEL.edge_rel * z[:-1], MODEL.edge_abs_mm)
                          + 5 * MODEL.sigma_mm(4000))
