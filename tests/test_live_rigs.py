"""Live fusion against a publisher the project did not write (tests/indie_rig.py: the
documented wire format over zenoh alone), compared frame by frame with `kinfuse fuse` of the
same streams (issue 20 item 1), and the wire's optional parts left out (issue 26 item 5).
127.0.0.1 only, explicit endpoints, scouting off, free ports; every process bounded in time.
Latency is benchmarks/bench_live.py's (timings are not asserted here)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from kinfuse.fuse.live_motion import ARRIVALS, Mapping, decide
from kinfuse.fuse.offsets import OffsetEstimate
from tests.indie_rig import compare_live_with_files, published_streams
from tests.live_procs import (
    EXTRINSICS,
    ROOT,
    STREAMS,
    Procs,
    endpoint,
    env,
    free_port,
    listening,
    wait_for,
)

pytestmark = pytest.mark.live
FRAME = 33_333.3


@pytest.fixture(scope="module")
def walkers(tmp_path_factory):
    """A hardware-synchronised simulated rig: 2 sensors x 6 people walking, 30 Hz, 20 s, the
    subordinate's timestamps 160 us after the master's."""
    d = tmp_path_factory.mktemp("walkers") / "session"
    subprocess.run([sys.executable, "-m", "kinfuse", "record", "--device", "sim", "--scene",
                    "walk", "--sensors", "2", "--people", "6", "-s", "20", "--no-depth", "-q",
                    "-o", d], check=True, env=env(), cwd=ROOT, timeout=300)
    return {s: str(d / f"{s}.bodies.jsonl") for s in ("sensor0", "sensor1")}, \
        d / "truth" / "extrinsics.json"


def _indie(port: int, rig: str, streams: dict, *extra) -> list[str]:
    args = [sys.executable, "-m", "tests.indie_rig", "--connect", endpoint(port), "--rig", rig]
    for sensor, path in streams.items():
        args += ["--stream", f"{sensor}={path}"]
    return args + [str(x) for x in extra]


def _live_vs_files(tmp_path, streams, extrinsics, max_wait_ms: str, *publisher_args):
    """The independent rig fused live, then the streams as published fused as files."""
    port = free_port()
    out, stats = tmp_path / "live.jsonl", tmp_path / "stats.json"
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "indie", "-e", extrinsics, "-o", out,
                            "--listen", endpoint(port), "--seconds", "22", "--max-wait-ms",
                            max_wait_ms, "--stats", stats, "-q")
        assert wait_for(lambda: listening(port), 60)
        pub = subprocess.run(_indie(port, "indie", streams, "--silent", "sensor1=10:3",
                                    *publisher_args), env=env(), cwd=ROOT, capture_output=True,
                             timeout=120)
        assert pub.returncode == 0, pub.stderr.decode()[-3000:]
        code, err = procs.wait(fuser, 60)
        assert code == 0, err
    handed = json.loads(pub.stdout)["handed"]
    files = tmp_path / "files.jsonl"
    subprocess.run([sys.executable, "-m", "kinfuse", "fuse",
                    *published_streams(streams, handed, tmp_path / "published"), "-e",
                    extrinsics, "-o", files, "-q", "--lookahead", "0"], check=True, env=env(),
                   cwd=ROOT, timeout=300)
    result = compare_live_with_files(out.read_bytes().splitlines(),
                                     files.read_bytes().splitlines(), "sensor0")
    return result, json.loads(stats.read_text())


def _assert_equal(result: dict, figures: dict) -> None:
    why = {k: v for k, v in result.items() if k not in ("missing", "ids_differ")}
    sensors = {s: {k: v for k, v in i.items() if k != "fused_spans_device_usec"}
               for s, i in figures["sensors"].items()}
    assert result["instants"] > 250, (why, sensors)  # 10 s at 30 Hz, less the end margin
    assert not result["missing"], (result["missing"][:10], why, sensors)  # every instant fused
    assert not result["ids_differ"], (result["ids_differ"][:10], why, sensors)
    assert result["within_2mm"] >= 0.95, (why, sensors)


def test_a_synchronised_rig_is_fused_as_its_files(tmp_path, walkers):
    """Paced exactly, 160 us apart, sensor1 silent for 3 s after 10 s: from 10 s on the live
    output is the file fuse's (every instant, same ids, 95% within 2 mm), and no correction
    moved sensor1 off the instants its arrivals and device clock agree on."""
    result, figures = _live_vs_files(tmp_path, *walkers, "50")
    _assert_equal(result, figures)
    s1 = figures["sensors"]["sensor1"]
    assert abs(s1["offset_usec"]) < 2_000, s1
    assert abs((s1.get("motion") or {}).get("applied_usec", 0)) < 1_000, s1


def test_a_sensor_handed_over_200_ms_late_is_fused_as_its_files(tmp_path, walkers):
    """sensor1's frames handed over 200 ms after their instant (a PC whose tracker lags),
    --max-wait-ms 300: the people's motion confirms the headers' device clocks, the fusion is
    rebuilt on them, and from 10 s on the live output is the file fuse's."""
    result, figures = _live_vs_files(tmp_path, *walkers, "300", "--late", "sensor1=200000")
    _assert_equal(result, figures)
    s1 = figures["sensors"]["sensor1"]
    assert abs(s1["offset_usec"] - 200_000) < 5_000, s1  # the arrivals see the lag
    assert s1["motion"]["mapping"] == "device", s1
    assert abs(s1["motion"]["applied_usec"] + 200_000) < 2_000, s1
    assert figures["rebuilds"] >= 1


@pytest.mark.parametrize("leave_out", [[], ["--no-attachment"], ["--no-token"],
                                       ["--bare-header"],
                                       ["--no-attachment", "--no-token", "--bare-header"]],
                         ids=["all", "no-attachment", "no-token", "bare-header", "none"])
def test_the_wire_s_optional_parts_may_be_left_out(tmp_path, leave_out):
    """A publisher that sends frames without the attachment, without a liveliness token or
    with the body-stream header alone (each optional in docs/live.md) is fused all the same."""
    port = free_port()
    stats = tmp_path / "stats.json"
    streams = {s.name.split(".")[0]: str(s) for s in STREAMS}
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "opt", "-e", EXTRINSICS, "-o",
                            tmp_path / "live.jsonl", "--listen", endpoint(port), "--stats",
                            stats, "-q", "--seconds", "30")
        assert wait_for(lambda: listening(port), 60)
        pub = subprocess.run(_indie(port, "opt", streams, "--seconds", "3", *leave_out),
                             env=env(), cwd=ROOT, capture_output=True, timeout=120)
        assert pub.returncode == 0, pub.stderr.decode()[-3000:]
        code, err = procs.interrupt(fuser)
        assert code == 130 and "error:" not in err and "Traceback" not in err, err
    sensors = json.loads(stats.read_text())["sensors"]
    for s in ("sensor0", "sensor1"):
        info = {k: v for k, v in sensors[s].items() if k != "fused_spans_device_usec"}
        assert info["received"] > 80 and info["used"] > 80, (leave_out, info)
        assert not info.get("other_publisher") and not info.get("no_header"), (leave_out, info)


# --- the decision, without a network ----------------------------------------------------------


def _est(err_usec, contrast=80.0, pairs=3):
    return OffsetEstimate("sensor1", 0, err_usec, pairs, contrast)


def test_motion_never_moves_a_sensor_whose_arrivals_and_device_clock_agree():
    """The issue's run: two confident estimates of +63 ms on a synchronised rig (arrivals and
    the headers' clocks agree to 0.03 ms): nothing is applied."""
    m = decide(_est(63_333), _est(60_000), ARRIVALS, 30.0, FRAME)
    assert m == ARRIVALS


def test_a_correction_against_both_the_arrivals_and_the_latest_estimate_goes():
    applied = Mapping("motion", 63_333.0)
    assert decide(_est(-3_238), _est(63_000), applied, None, FRAME) == ARRIVALS  # within a frame
    assert decide(_est(-60_000), _est(63_000), applied, None, FRAME) == ARRIVALS  # against both
    assert decide(_est(63_000, contrast=5.0), _est(63_000), applied, None, FRAME) == applied


def test_motion_that_confirms_the_device_clocks_gives_them_exactly():
    m = decide(_est(-183_331), None, ARRIVALS, -199_870.0, FRAME)
    assert m == Mapping("device", -199_870.0)
    # a lag that the device clocks do not explain (PCs' clocks unrelated): two estimates in a row
    assert decide(_est(-183_331), None, ARRIVALS, 5e6, FRAME) == ARRIVALS
    assert decide(_est(-183_331), _est(-190_000), ARRIVALS, 5e6, FRAME) == Mapping(
        "motion", -183_331.0)
    # within a frame of the arrivals: the sensor keeps its instants
    assert decide(_est(-20_000), _est(-20_000), ARRIVALS, 5e6, FRAME) == ARRIVALS


# --- what the live commands say at their end (issue 21 items 1 and 10) -------------------------


def test_a_fuser_that_heard_nothing_names_no_file_and_ends_without_error(tmp_path):
    port = free_port()
    out = tmp_path / "live.jsonl"
    with Procs() as procs:
        fuser = procs.start("fuse", "--subscribe", "nobody", "-e", EXTRINSICS, "-o", out,
                            "--listen", endpoint(port))
        assert wait_for(lambda: listening(port), 60)
        code, err = procs.interrupt(fuser)
    assert code == 130, err
    assert "error:" not in err and "Traceback" not in err, err
    assert "nothing heard" in err and "not written" in err, err
    assert "holds them" not in err and "wrote" not in err, err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_a_publisher_nobody_heard_says_so(tmp_path):
    port = free_port()
    with Procs() as procs:
        pub = procs.start("publish", STREAMS[0], "--rig", "alone", "--speed", "10", "--listen",
                          endpoint(port))
        code, err = procs.wait(pub, 90)
    assert code == 0, err
    warning = " ".join(err.split())
    assert "warning: nobody subscribed to rig 'alone'" in warning, err
    assert f"a fuser must --connect to {endpoint(port)}" in warning, err
