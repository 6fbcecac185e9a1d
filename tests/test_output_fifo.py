"""An MCAP written into a FIFO: the target has no position to tell, so the mcap Writer's index
offsets are the bytes written (this was a traceback, OSError Illegal seek)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STREAMS = [ROOT / "sample_data" / f"sensor{i}.bodies.jsonl" for i in (0, 1)]
EXTRINSICS = ROOT / "sample_data" / "truth" / "extrinsics.json"


def _fuse(out) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kinfuse", "fuse", *map(str, STREAMS), "-e",
                           str(EXTRINSICS), "-o", str(out), "-q"], capture_output=True,
                          timeout=300, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def test_an_mcap_into_a_fifo_is_the_file_byte_for_byte(tmp_path):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    copy = tmp_path / "copy.mcap"
    with open(copy, "wb") as sink:
        reader = subprocess.Popen(["cat", str(fifo)], stdout=sink)
        try:
            done = _fuse(fifo)
            assert done.returncode == 0, done.stderr.decode()
            reader.wait(timeout=60)
        finally:
            if reader.poll() is None:
                reader.kill()
                reader.wait()
    assert _fuse(tmp_path / "file.mcap").returncode == 0
    assert copy.read_bytes() == (tmp_path / "file.mcap").read_bytes()
