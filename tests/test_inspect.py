import numpy as np
import orjson
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.geometry import make_transform
from kinfuse.inspect import inspect_path, timing_stats
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.io.extrinsics import Extrinsics, write_extrinsics
from kinfuse.skeleton import BodyFrame

runner = CliRunner()


def _write_stream(path, timestamps, sensor="a", bodies=1):
    rng = np.random.default_rng(0)
    with BodiesJsonlWriter(path, sensor) as w:
        for i, t in enumerate(timestamps):
            pos = rng.normal(size=(bodies, 32, 3)) * 100 + [0, 0, 2000]
            quat = np.tile([1.0, 0, 0, 0], (bodies, 32, 1))
            conf = np.full((bodies, 32), 2, np.uint8)
            conf[:, 0] = 1
            w.write(BodyFrame(int(t), i, np.arange(bodies), pos, quat, conf))


def test_timing_stats_counts_gaps_drops_and_disorder():
    t = np.arange(0, 30) * 33333
    t = np.delete(t, [10, 11, 20])  # two drops then one
    t = np.append(t, [t[-1], t[-1] - 10])  # one duplicate, one step back
    s = timing_stats(t)
    assert s["gaps"] == 2
    assert s["dropped_frames"] == 3
    assert s["duplicate_timestamps"] == 1
    assert s["out_of_order"] == 1
    assert abs(s["frame_period_usec"] - 33333) < 1


def test_stream_summary_histograms(tmp_path):
    p = tmp_path / "a.bodies.jsonl"
    _write_stream(p, np.arange(60) * 33333, bodies=2)
    (s,) = inspect_path(p)
    assert s["sensor"] == "a" and s["frames"] == 60
    assert s["bodies_per_frame"] == {"2": 60}
    assert s["joint_confidence"]["LOW"] == 120 and s["joint_confidence"]["MEDIUM"] == 60 * 2 * 31
    assert abs(s["mean_fps"] - 30.0) < 0.01


def test_cli_json_lines_parse_back(tmp_path):
    a, b = tmp_path / "a.bodies.jsonl", tmp_path / "b.bodies.jsonl"
    _write_stream(a, np.arange(10) * 33333, "a")
    _write_stream(b, np.arange(5) * 33333, "b")
    result = runner.invoke(app, ["inspect", str(a), str(b), "--json"])
    assert result.exit_code == 0, result.output
    lines = [orjson.loads(x) for x in result.stdout.splitlines()]
    assert [x["sensor"] for x in lines] == ["a", "b"]
    assert [x["frames"] for x in lines] == [10, 5]


def test_cli_table_and_plot(tmp_path):
    a = tmp_path / "a.bodies.jsonl"
    _write_stream(a, np.arange(30) * 33333, "a")
    ext = tmp_path / "extrinsics.json"
    write_extrinsics(ext, Extrinsics({"a": np.eye(4), "b": make_transform(np.eye(3), [3000, 0, 0])}))
    png = tmp_path / "top.png"
    result = runner.invoke(app, ["inspect", str(a), str(ext), "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert "3000.0 mm apart" in result.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "x.bodies.jsonl"
    bad.write_text('{"kinfuse": "bodies", "version": 1, "sensor": "x"}\n{"timestamp_usec": 1, "bodies": [}\n{}\n')
    result = runner.invoke(app, ["inspect", str(bad)])
    assert result.exit_code == 2
    assert "line 2" in result.output and "Traceback" not in result.output
    missing = runner.invoke(app, ["inspect", str(tmp_path / "nope.mkv")])
    assert missing.exit_code == 2


def test_cli_inspects_the_real_recording(data_dir):
    result = runner.invoke(app, ["inspect", str(data_dir / "recording.mkv"), "--json"])
    assert result.exit_code == 0, result.output
    s = orjson.loads(result.stdout)
    assert s["serial"] == "001514394512" and s["depth_mode"] == "NFOV_UNBINNED"
    assert s["wired_sync_mode"] == "STANDALONE" and s["start_offset_usec"] == 336277
    assert s["depth_intrinsics"]["fx"] == 504.6076 and s["depth_intrinsics"]["cy"] == 348.8297
    assert [t["name"] for t in s["tracks"]] == ["COLOR", "DEPTH", "IR", "IMU"]
    table = runner.invoke(app, ["inspect", str(data_dir / "recording.mkv")])
    assert "track DEPTH" in table.stdout and "b16g 640x576" in table.stdout
