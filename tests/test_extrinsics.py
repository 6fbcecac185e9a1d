"""Extrinsics JSON: round trip, validation of every pose, malformed files."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from kinfuse.errors import FormatError
from kinfuse.geometry import make_transform, quat_normalize, quat_to_matrix
from kinfuse.io.extrinsics import Extrinsics, read_extrinsics, write_extrinsics


def pose(rng, t):
    return make_transform(quat_to_matrix(quat_normalize(rng.normal(size=4))), t)


@pytest.fixture
def extrinsics():
    rng = np.random.default_rng(7)
    return Extrinsics(
        sensor_to_world={"north": np.eye(4), "south": pose(rng, [3200.5, -40.25, 1800.0])},
        world={"frame": "floor", "units": "mm", "up": [0, 0, 1]},
        diagnostics={"south": {"rms_mm": 12.5, "method": "skeleton", "pairs": 412}},
    )


def write_doc(tmp_path, doc):
    path = tmp_path / "extrinsics.json"
    path.write_bytes(orjson.dumps(doc))
    return path


def test_round_trip(tmp_path, extrinsics):
    path = tmp_path / "out" / "extrinsics.json"
    path.parent.mkdir()
    write_extrinsics(path, extrinsics)
    back = read_extrinsics(path)
    assert back.sensors == ["north", "south"]
    for s in back.sensors:
        np.testing.assert_allclose(back.pose(s), extrinsics.pose(s), atol=1e-6)
    assert back.world == extrinsics.world
    assert back.diagnostics["south"] == {"rms_mm": 12.5, "method": "skeleton", "pairs": 412}
    assert back.diagnostics["north"] == {}
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["extrinsics.json"]
    doc = orjson.loads(path.read_bytes())
    assert doc["kinfuse"] == "extrinsics" and doc["version"] == 1
    south = np.array(doc["sensors"]["south"]["sensor_to_world"])
    assert south.shape == (4, 4) and south[0, 3] == pytest.approx(3200.5)  # row-major, mm


def test_writer_refuses_a_non_rigid_pose(tmp_path, extrinsics):
    extrinsics.sensor_to_world["south"] = np.diag([2.0, 2.0, 2.0, 1.0])
    path = tmp_path / "extrinsics.json"
    with pytest.raises(ValueError, match="south"):
        write_extrinsics(path, extrinsics)
    assert not path.exists()


def doc_with(matrix):
    return {"kinfuse": "extrinsics", "version": 1, "world": {},
            "sensors": {"a": {"sensor_to_world": np.eye(4).tolist()},
                        "b": {"sensor_to_world": matrix}}}


@pytest.mark.parametrize(
    "matrix, message",
    [
        (np.diag([1.0, 1.0, -1.0, 1.0]).tolist(), "det +1"),  # a reflection
        ((np.eye(4) * [1.1, 1, 1, 1]).tolist(), "orthonormal"),
        (np.eye(3).tolist(), "4x4"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "4x4"),
        ([[1, 0, 0, None], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "NaN"),
        ("identity", "4x4"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "rigid"),
    ],
)
def test_bad_poses_name_the_sensor(tmp_path, matrix, message):
    with pytest.raises(FormatError, match="sensors.b.sensor_to_world") as e:
        read_extrinsics(write_doc(tmp_path, doc_with(matrix)))
    assert message in str(e.value)


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"kinfuse": "bodies", "version": 1}, "expected {\"kinfuse\": \"extrinsics\""),
        ([1, 2], "expected {\"kinfuse\": \"extrinsics\""),
        ({"kinfuse": "extrinsics", "version": 3, "sensors": {}}, "version 3"),
        ({"kinfuse": "extrinsics", "version": 1, "sensors": {}}, "expected an object of sensors"),
        ({"kinfuse": "extrinsics", "version": 1, "sensors": {"a": {}}}, "4x4"),
    ],
)
def test_bad_documents(tmp_path, doc, message):
    with pytest.raises(FormatError) as e:
        read_extrinsics(write_doc(tmp_path, doc))
    assert message in str(e.value)


def test_bad_json_names_the_byte(tmp_path):
    path = tmp_path / "extrinsics.json"
    path.write_bytes(b'{"kinfuse": "extrinsics", "version": 1,, }')
    with pytest.raises(FormatError, match=r"extrinsics\.json:byte 39: not valid JSON"):
        read_extrinsics(path)
    with pytest.raises(FormatError, match="file not found"):
        read_extrinsics(tmp_path / "missing.json")
