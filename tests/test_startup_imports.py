"""Commands import only what they use: the modules a subcommand loads, checked in a fresh
interpreter (what they cost is benchmarks/bench_startup.py's business)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.skeleton import BodyFrame

_RUN = """
import json, sys
sys.argv = ["kinfuse"] + json.loads(sys.argv[1])
from kinfuse.cli.app import main
try:
    main()
except SystemExit:
    pass
heavy = ("numpy", "scipy", "scipy.optimize", "scipy.spatial", "numba", "matplotlib", "open3d",
         "cv2", "av", "mcap", "pydantic", "simdjson", "ezc3d", "bvhio", "glm", "pylsl",
         "pythonosc", "opensim")
sys.stderr.write("\\nLOADED " + json.dumps([m for m in heavy if m in sys.modules]) + "\\n")
"""


def _loaded(*args) -> set[str]:
    out = subprocess.run([sys.executable, "-c", _RUN, json.dumps([str(a) for a in args])],
                         capture_output=True, text=True, check=True)
    return set(json.loads(out.stderr.rsplit("LOADED ", 1)[1]))


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["fuse", "--help"],
                                  ["export", "--help"]])
def test_help_and_version_load_no_numerics(args):
    assert _loaded(*args) == set()


def _stream(path, sensor, frames=3):
    import numpy as np

    with BodiesJsonlWriter(path, sensor) as w:
        for i in range(frames):
            pos = np.zeros((1, 32, 3)) + [0.0, 2500.0, 900.0]
            w.write(BodyFrame(1_000_000 + i * 33_333, i, np.array([1]), pos,
                              np.tile([1.0, 0, 0, 0], (1, 32, 1)), np.full((1, 32), 2, np.uint8)))
    return path


def test_inspect_of_a_body_stream_loads_numpy_and_simdjson_only(tmp_path):
    loaded = _loaded("inspect", _stream(tmp_path / "a.bodies.jsonl", "a"))
    assert loaded == {"numpy", "simdjson"}


def test_fuse_loads_neither_scipy_optimize_nor_scipy_spatial(tmp_path):
    a, b = _stream(tmp_path / "a.bodies.jsonl", "a"), _stream(tmp_path / "b.bodies.jsonl", "b")
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    ext = tmp_path / "extrinsics.json"
    ext.write_text(json.dumps({"kinfuse": "extrinsics", "version": 1, "sensors": {
        "a": {"sensor_to_world": eye}, "b": {"sensor_to_world": eye}}}))
    loaded = _loaded("--quiet", "fuse", a, b, "-e", ext, "-o", tmp_path / "f.jsonl")
    assert (tmp_path / "f.jsonl").exists()
    assert not loaded & {"scipy.optimize", "scipy.spatial", "numba", "matplotlib", "open3d"}


def _extrinsics(tmp_path):
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    ext = tmp_path / "extrinsics.json"
    ext.write_text(json.dumps({"kinfuse": "extrinsics", "version": 1, "sensors": {
        "a": {"sensor_to_world": eye}, "b": {"sensor_to_world": eye}}}))
    return ext


def test_the_bridges_load_only_their_own_library(tmp_path):
    """--osc encodes OSC itself (no python-osc at run time) and no bridge library loads for
    another; export --to csv loads neither ezc3d nor bvhio."""
    import socket

    a, b = _stream(tmp_path / "a.bodies.jsonl", "a"), _stream(tmp_path / "b.bodies.jsonl", "b")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        loaded = _loaded("--quiet", "fuse", a, b, "-e", _extrinsics(tmp_path), "-o",
                         tmp_path / "f.jsonl", "--osc", f"127.0.0.1:{rx.getsockname()[1]}",
                         "--speed", "0")
    assert (tmp_path / "f.jsonl").exists()
    assert not loaded & {"pylsl", "pythonosc", "ezc3d", "bvhio", "glm", "opensim"}
    import numpy as np

    from kinfuse.io.fused import FusedFrame, FusedJsonlWriter
    from kinfuse.skeleton import K4ABT32

    w = FusedJsonlWriter(tmp_path / "p.jsonl", K4ABT32, ["a"])
    w.write(FusedFrame(0, np.array([1]), np.zeros((1, 32, 3)), np.zeros((1, 32, 4)),
                       np.full((1, 32), 2, np.uint8), [[("a", 1, False)]], np.zeros(1, bool),
                       np.zeros(1, bool)))
    w.commit()
    loaded = _loaded("--quiet", "export", tmp_path / "p.jsonl", "--to", "csv", "-o",
                     tmp_path / "p.csv")
    assert (tmp_path / "p.csv").exists()
    assert not loaded & {"pylsl", "pythonosc", "ezc3d", "bvhio", "glm", "opensim",
                         "scipy.optimize", "scipy.spatial", "matplotlib", "open3d"}
