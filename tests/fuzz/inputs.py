"""Small real inputs for the fuzz and regression tests: a slice of sample_data/ (two simulated
sensors, people in view), its ground-truth extrinsics, and the outputs kinfuse writes of them."""

from __future__ import annotations

import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "sample_data"
DATA = ROOT / "tests" / "data"


def body_stream_lines(sensor: str, first: int = 290, n: int = 24) -> list[bytes]:
    """The header and n frame lines (with people in view) of a sample sensor's body stream."""
    with open(SAMPLE / f"{sensor}.bodies.jsonl", "rb") as f:
        lines = f.readlines()
    return [lines[0]] + lines[first:first + n]


def make_session(d: Path, frames: int = 24) -> dict[str, Path]:
    """A small session directory: two body streams, extrinsics, session.json, truth/."""
    d.mkdir(parents=True, exist_ok=True)
    paths = {}
    for k, sensor in enumerate(("sensor0", "sensor1")):
        p = d / f"{sensor}.bodies.jsonl"
        p.write_bytes(b"".join(body_stream_lines(sensor, n=frames)))
        paths[f"s{k}"] = p
    shutil.copytree(SAMPLE / "truth", d / "truth", dirs_exist_ok=True)
    paths["extrinsics"] = d / "truth" / "extrinsics.json"
    shutil.copy(SAMPLE / "session.json", d / "session.json")
    paths["session"] = d / "session.json"
    return paths
