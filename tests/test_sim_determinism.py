"""Bit for bit: a simulated recording is the same bytes every time and on every machine (the
depth does not depend on the last float32 bits of Open3D/Embree's hit distances)."""

import numpy as np
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.record.sim.depth import DepthModel, render
from kinfuse.record.sim.rig import VirtualSensor, factory_calibration, look_at
from kinfuse.record.sim.scene import Box, Cylinder, Room, raycaster

runner = CliRunner()


def _record(out, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1765497600")
    result = runner.invoke(app, ["--quiet", "record", "--device", "sim", "--scene", "paper",
                                 "--seed", "0", "--seconds", "1", "--depth-fps", "3", "--out",
                                 str(out)])
    assert result.exit_code == 0, result.output
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file()}


def test_two_recordings_are_the_same_bytes(tmp_path, monkeypatch):
    a = _record(tmp_path / "a", monkeypatch)
    b = _record(tmp_path / "b", monkeypatch)
    assert set(a) >= {"sensor0.mkv", "sensor1.mkv", "sensor0.bodies.jsonl", "session.json",
                      "truth/people.jsonl"}
    assert a.keys() == b.keys()
    for name in a:
        assert a[name] == b[name], name


class _Nudged:
    """Open3D's hits with every float32 distance moved by a few ulps, as another CPU's SIMD
    code path may compute them."""

    def __init__(self, scene, ulps):
        self.scene, self.ulps = scene, ulps

    def cast_rays(self, rays, **kw):
        hit = self.scene.cast_rays(rays, **kw)
        t = hit["t_hit"].numpy()
        nudged = t.copy()
        for _ in range(self.ulps):
            nudged = np.nextafter(nudged, np.float32(np.inf))
        arrays = {k: hit[k].numpy() for k in ("geometry_ids", "primitive_ids",
                                              "primitive_normals")}
        arrays["t_hit"] = nudged
        return {k: _Array(v) for k, v in arrays.items()}

    def exact_hits(self, hit, rays):
        return self.scene.exact_hits(hit, rays)


class _Array:
    def __init__(self, a):
        self.a = a

    def numpy(self):
        return self.a


def test_depth_does_not_depend_on_the_last_bits_of_the_ray_caster():
    raw, cal = factory_calibration()
    sensor = VirtualSensor(0, look_at([500, 3000, 1800], [3500, 3000, 600]), cal, raw)
    room = Room(6000, 6000, 2700, (Box((3000.0, 3700.0), (600.0, 600.0, 800.0), 20.0),),
                objects=(Cylinder((2500.0, 2500.0), 200.0, 700.0),))
    scene = raycaster(room.mesh(), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    model = DepthModel.realistic()
    ref, ref_ir = render(scene, sensor, np.random.default_rng(0), model, True, room,
                         np.random.default_rng(1))
    for ulps in (1, 3):
        depth, ir = render(_Nudged(scene, ulps), sensor, np.random.default_rng(0), model, True,
                           room, np.random.default_rng(1))
        assert np.array_equal(depth, ref) and np.array_equal(ir, ref_ir)
    # Rounding the float32 distances themselves would not be enough: those moved pixels.
    t = scene.cast_rays(sensor.pixel_rays_tensor)["t_hit"].numpy()
    t = t[np.isfinite(t)]
    moved = np.rint(t) != np.rint(np.nextafter(np.nextafter(t, np.float32(np.inf)),
                                                np.float32(np.inf)))
    assert moved.any()
