"""Helpers for the live tests: kinfuse commands as processes on 127.0.0.1 only (explicit
endpoints, so Zenoh's multicast scouting is off), each bounded in time and killed in the end."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_data"
EXTRINSICS = SAMPLE / "truth" / "extrinsics.json"
STREAMS = [SAMPLE / "sensor0.bodies.jsonl", SAMPLE / "sensor1.bodies.jsonl"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONFAULTHANDLER"] = "1"
    return e


class Procs:
    """Started processes, every one killed (by its own pid) when the block ends."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, *args, stdout=subprocess.DEVNULL) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-m", "kinfuse", *map(str, args)], env=env(),
                             stdout=stdout, stderr=subprocess.PIPE, cwd=ROOT)
        self.procs.append(p)
        return p

    def start_reading(self, *args) -> tuple[subprocess.Popen, list]:
        """A process whose stdout lines are collected as they come: (arrival, line) pairs."""
        p = self.start(*args, stdout=subprocess.PIPE)
        lines: list = []

        def read():
            for line in p.stdout:
                lines.append((time.monotonic(), line))

        threading.Thread(target=read, daemon=True).start()
        return p, lines

    def interrupt(self, p: subprocess.Popen, timeout: float = 20.0) -> tuple[int, str]:
        """SIGINT, then the exit status and stderr (killed if it does not end in `timeout`)."""
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        return self.wait(p, timeout)

    def wait(self, p: subprocess.Popen, timeout: float) -> tuple[int, str]:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGABRT)  # faulthandler prints where every thread is
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            err = p.stderr.read()
            raise AssertionError(f"{p.args[3:]} did not end within {timeout} s: "
                                 f"{err.decode(errors='replace')[-6000:]}") from None
        return p.returncode, p.stderr.read().decode(errors="replace")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            with contextlib.suppress(Exception):
                p.wait(timeout=10)
            for f in (p.stdout, p.stderr):
                if f is not None:
                    f.close()


def wait_for(predicate, timeout: float, poll: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(poll)
    return False


def fused_lines(path: Path) -> list[bytes]:
    try:
        return path.read_bytes().splitlines()
    except FileNotFoundError:
        return []


def listening(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:port (a process is up)."""
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0
