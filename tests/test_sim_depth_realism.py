"""What real time-of-flight depth has and the basic model lacks (DepthModel.realistic): multipath
near concave junctions, mixed flying pixels along depth edges, and non-planar objects."""

import numpy as np
import pytest

from kinfuse.record.sim import simulate
from kinfuse.record.sim.depth import DepthModel, render
from kinfuse.record.sim.rig import VirtualSensor, factory_calibration, look_at
from kinfuse.record.sim.scene import Box, Chair, Cylinder, Room, RoundedBox, raycaster

BIN = Cylinder((3000.0, 2300.0), 200.0, 700.0, "bin")
ROOM = Room(6000, 6000, 2700, (Box((3000.0, 3700.0), (600.0, 600.0, 800.0)),),
            objects=(BIN, RoundedBox((3000.0, 4400.0), (500.0, 500.0, 450.0), 120.0),
                     Chair((2900.0, 1500.0), 30.0)))


@pytest.fixture(scope="module")
def renders():
    raw, cal = factory_calibration()
    sensor = VirtualSensor(0, look_at([500, 3000, 1800], [3500, 3000, 500]), cal, raw)
    scene = raycaster(ROOM.mesh(), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    out = {}
    for name, model in (("basic", DepthModel()), ("real", DepthModel.realistic())):
        out[name], _ = render(scene, sensor, np.random.default_rng(0), model, False, ROOM,
                              np.random.default_rng(1))
    hit = scene.cast_rays(sensor.pixel_rays_tensor)
    t = np.full(sensor.fov_mask.shape, np.inf, np.float32)
    t[sensor.fov_mask] = hit["t_hit"].numpy()
    rays = sensor.intrinsics.ray_table() @ sensor.sensor_to_world[:3, :3].T
    points = sensor.position_mm + t[..., None] * rays  # true surface point of every pixel
    return sensor, out, t, points


def test_multipath_reads_too_far_near_junctions_and_fades_away_from_them(renders):
    _, out, t, points = renders
    both = (out["basic"] > 0) & (out["real"] > 0)
    # Same noise draws: the difference is the multipath alone.
    extra = out["real"].astype(int) - out["basic"].astype(int)
    d = ROOM.junction_distance_mm(points[both].reshape(-1, 3)).min(axis=1)
    e = extra[both]
    close, far = e[d < 60], e[d > 1000]
    assert len(close) > 200 and len(far) > 2000
    assert 6 <= np.median(close) <= 30  # mm to cm, always too far
    assert np.all(e >= 0)
    assert np.abs(np.median(far)) <= 1 and np.percentile(far, 99) <= 2
    mid = e[(d > 200) & (d < 300)]
    assert np.median(far) < np.median(mid) < np.median(close)  # fades with the distance


def test_some_edge_pixels_report_a_depth_between_foreground_and_background(renders):
    _, out, t, _ = renders
    new = (out["real"] > 0) & (out["basic"] == 0) & np.isfinite(t)
    assert new.sum() > 50
    near = np.full_like(t, np.inf)  # nearest 4-neighbour's true depth: the foreground
    near[1:] = np.minimum(near[1:], t[:-1])
    near[:-1] = np.minimum(near[:-1], t[1:])
    near[:, 1:] = np.minimum(near[:, 1:], t[:, :-1])
    near[:, :-1] = np.minimum(near[:, :-1], t[:, 1:])
    z, fg, bg = out["real"][new].astype(float), near[new], t[new]
    assert np.all(bg - fg > 40)  # they sit on a real depth edge ...
    inside = (z > fg + 0.1 * (bg - fg)) & (z < bg - 0.1 * (bg - fg))
    assert inside.mean() > 0.95  # ... with a depth between its two sides
    # The basic model drops them all.
    assert not np.any(out["basic"][new])


def test_the_bin_is_round_not_a_plane(renders):
    sensor, out, t, _ = renders
    depth = out["real"].astype(float)
    rays = sensor.intrinsics.ray_table() @ sensor.sensor_to_world[:3, :3].T
    p = sensor.position_mm + depth[..., None] * rays
    r = np.linalg.norm(p[..., :2] - np.asarray(BIN.center_xy), axis=-1)
    on = (depth > 0) & (r < BIN.radius_mm + 40) & (p[..., 2] > 100) & (p[..., 2] < 650)
    pts = p[on]
    assert len(pts) > 300
    assert np.median(np.abs(r[on] - BIN.radius_mm)) < 10
    c = pts - pts.mean(axis=0)
    plane_rms = np.sqrt(np.linalg.eigvalsh(c.T @ c / len(c))[0])
    assert plane_rms > 20  # a plane fits it badly


def test_objects_block_walkers_and_the_realistic_scenes_are_deterministic():
    free = ROOM.is_free(np.array([[3000.0, 2300.0], [3000.0, 2550.0], [3000.0, 2800.0]]), 100.0)
    assert free.tolist() == [False, False, True]
    kw = dict(seed=2, seconds=0.07, depth_fps=30.0, ir=False, people=1,
              depth_model="realistic")
    a, b = simulate("exercise", **kw), simulate("exercise", **kw)
    for ca, cb in zip(a.captures, b.captures, strict=True):
        assert np.array_equal(ca.depth, cb.depth)
    assert a.backend.depth_model == DepthModel.realistic()
