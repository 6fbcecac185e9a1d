"""Time sanity: each sensor's offset from the people's motion, warnings, --time-offset auto."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import make_rig, write_session

from kinfuse.errors import UsageError
from kinfuse.fuse import fuse_streams
from kinfuse.fuse.offsets import estimate_offset, mirror_free_features
from kinfuse.io import open_stream
from kinfuse.io.bodies_jsonl import BodiesJsonlWriter
from kinfuse.score import score_fused
from kinfuse.skeleton import K4ABT32, BodyFrame

FRAME_USEC = 33_334


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """2 sensors, 3 people walking circles, 12 s; each stream's header undoes its device clock."""
    d = tmp_path_factory.mktemp("offsets")
    rig = make_rig(2, 3, seed=5, room_mm=6500.0, fov_deg=110.0)
    paths = write_session(rig, d, 12.0)
    return d, paths, d / "truth" / "extrinsics.json"


def _hidden_shift(src, dst, shift_usec: int):
    """A copy of a body stream whose timestamps are shift_usec late, its header unchanged."""
    with open_stream(src) as s, BodiesJsonlWriter(dst, s.info.sensor,
                                                  time_offset_usec=s.info.time_offset_usec) as w:
        for f in s:
            f.timestamp_usec += shift_usec
            w.write(f)
    return dst


def test_right_offsets_give_no_warning_and_an_estimate_near_them(session, tmp_path):
    d, paths, ext = session
    summary = fuse_streams(paths, ext, tmp_path / "f.jsonl")
    assert not summary.warnings
    t = summary.time_offsets["s1"]
    assert t["used_usec"] == t["given_usec"] == -2_000_000 and not t["auto"]
    assert abs(t["error_usec"]) < FRAME_USEC / 2 and t["pairs"] >= 3


@pytest.mark.parametrize("wrong_usec", [200_000, 1_000_000, -200_000])
def test_a_wrong_offset_is_detected_reported_and_auto_recovers_it(session, tmp_path, wrong_usec):
    d, paths, ext = session
    shifted = _hidden_shift(paths[1], tmp_path / "s1.bodies.jsonl", wrong_usec)
    good = tmp_path / "good.jsonl"
    fuse_streams(paths, ext, good, check_time=False)
    bad = tmp_path / "bad.jsonl"
    summary = fuse_streams([paths[0], shifted], ext, bad)
    t = summary.time_offsets["s1"]
    assert abs(t["error_usec"] + wrong_usec) <= FRAME_USEC  # found within a frame
    assert [w for w in summary.warnings if "sensor s1" in w and "more than a frame" in w]
    fixed = tmp_path / "auto.jsonl"
    summary = fuse_streams([paths[0], shifted], ext, fixed, time_offsets="auto")
    t = summary.time_offsets["s1"]
    assert t["auto"] and abs(t["used_usec"] - (-2_000_000 - wrong_usec)) <= FRAME_USEC
    assert not [w for w in summary.warnings if "more than a frame" in w]
    # With the offset recovered the fusion is as good as with the right one; without, worse.
    err = {k: score_fused(p, d)["mpjpe_fused_mm"] for k, p in
           (("good", good), ("bad", bad), ("auto", fixed))}
    assert err["auto"] < err["good"] * 1.1 + 2 and err["bad"] > err["good"] + 10


def test_one_sensor_auto_and_bad_arguments(session, tmp_path):
    d, paths, ext = session
    shifted = _hidden_shift(paths[1], tmp_path / "s1.bodies.jsonl", 300_000)
    summary = fuse_streams([paths[0], shifted], ext, tmp_path / "f.jsonl",
                           time_offsets={"s1": "auto"})
    assert abs(summary.time_offsets["s1"]["used_usec"] + 2_300_000) <= FRAME_USEC
    with pytest.raises(UsageError, match="auto"):
        fuse_streams([paths[0], shifted], ext, tmp_path / "g.jsonl", time_offsets={"s1": "soon"})
    with pytest.raises(UsageError, match="unknown sensor"):
        fuse_streams(paths, ext, tmp_path / "h.jsonl", time_offsets={"nope": "auto"})


def test_still_people_give_no_estimate():
    """Nobody moves: every lag fits as well, so the motion cannot tell the offset."""
    rng = np.random.default_rng(0)
    a, _ = mirror_free_features(K4ABT32)
    t = np.arange(300) * FRAME_USEC
    base = rng.normal(0, 300, (len(a), 3))
    ref = [(t, base + rng.normal(0, 5, (len(t), len(a), 3)))]
    other = [(t + 100, base + rng.normal(0, 5, (len(t), len(a), 3)))]
    est = estimate_offset(ref, other, "b", 0, FRAME_USEC)
    assert est.error_usec is None and "motion" in est.reason


def test_synthetic_tracks_with_a_known_lag():
    """A moving feature set and the same motion stamped 0.4 s late (with noise): the offset to add
    is -0.4 s, found within a frame."""
    rng = np.random.default_rng(1)
    a, _ = mirror_free_features(K4ABT32)
    t = np.arange(600) * FRAME_USEC

    def motion(tt):
        s = tt / 1e6
        return (np.stack([300 * np.sin(2.1 * s), 200 * np.sin(1.3 * s + 1), 250 * np.cos(0.7 * s)],
                         -1)[:, None, :] + np.arange(len(a))[None, :, None] * 10.0)
    ref = [(t, motion(t) + rng.normal(0, 10, (len(t), len(a), 3)))]
    late = 400_000
    other = [(t, motion(t - late) + rng.normal(0, 10, (len(t), len(a), 3)))]
    est = estimate_offset(ref, other, "b", 1000, FRAME_USEC)
    assert abs(est.error_usec + late) <= FRAME_USEC / 2 and est.estimated_usec == 1000 + est.error_usec


def test_cli_warns_and_shows_the_estimate(session, tmp_path):
    from typer.testing import CliRunner

    from kinfuse.cli.app import app

    d, paths, ext = session
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(ext), "-o",
                                   str(tmp_path / "f.jsonl"), "--time-offset", "s1=-1000000"])
    assert res.exit_code == 0, res.output
    assert "more than a frame" in res.output and "est ms" in res.output
    assert "-2000." in res.output or "-1999." in res.output  # the estimate, in ms
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(ext), "-o",
                                   str(tmp_path / "g.jsonl"), "--time-offset", "auto"])
    assert res.exit_code == 0 and "auto" in res.output and "more than a frame" not in res.output


def _late_start(src, dst, empty_usec: int):
    """A copy of a body stream that first holds `empty_usec` of frames without anybody (people
    walk in later), the same bodies after, its header unchanged."""
    with open_stream(src) as s, BodiesJsonlWriter(dst, s.info.sensor,
                                                  time_offset_usec=s.info.time_offset_usec) as w:
        frames = list(s)
        t0 = frames[0].timestamp_usec
        for k in range(int(empty_usec // FRAME_USEC)):
            w.write(BodyFrame.empty(K4ABT32.n_joints, t0 + k * FRAME_USEC, k))
        for f in frames:
            f.timestamp_usec += empty_usec
            w.write(f)
    return dst


def test_the_sample_grows_until_two_sensors_see_someone_move(session, tmp_path):
    """Nobody in view for the first 35 s (longer than the sample, and than the 30 s main read):
    the estimate reads on until people come."""
    from kinfuse.fuse.offsets import SAMPLE_USEC

    d, paths, ext = session
    empty = 35_000_000
    assert empty > SAMPLE_USEC
    late = [_late_start(p, tmp_path / p.name, empty) for p in paths]
    shifted = _hidden_shift(late[1], tmp_path / "s1_shifted.bodies.jsonl", 300_000)
    summary = fuse_streams([late[0], shifted], ext, tmp_path / "f.jsonl", time_offsets="auto")
    t = summary.time_offsets["s1"]
    assert t["error_usec"] is not None and abs(t["error_usec"] + 300_000) <= FRAME_USEC


def test_the_check_parses_every_input_line_once(session, tmp_path, monkeypatch):
    """The frames the offset estimate reads ahead are the ones fused: no line is parsed twice."""
    from kinfuse.io.body_lines import BodyLineParser

    d, paths, ext = session
    parsed = []
    real = BodyLineParser.parse
    monkeypatch.setattr(BodyLineParser, "parse",
                        lambda self, line, fid=0: parsed.append(line) or real(self, line, fid))
    summary = fuse_streams(paths, ext, tmp_path / "f.jsonl")
    assert summary.time_offsets["s1"]["error_usec"] is not None  # the check ran
    lines = sum(len(p.read_bytes().splitlines()) - 1 for p in paths)
    assert len(parsed) == lines  # main read the first 30 s twice


def test_damage_inside_the_sample_is_reported_where_it_is(session, tmp_path):
    """A broken line the estimate reads ahead is the fuse's error, at its line, after the frames
    before it; nothing is left under the output's name."""
    from kinfuse.errors import FormatError

    d, paths, ext = session
    lines = paths[1].read_bytes().splitlines(keepends=True)
    broken = tmp_path / "s1.bodies.jsonl"
    broken.write_bytes(b"".join(lines[:100] + [b'{"timestamp_usec": oops\n'] + lines[101:]))
    out = tmp_path / "f.jsonl"
    with pytest.raises(FormatError, match="line 101"):
        fuse_streams([paths[0], broken], ext, out)
    assert not out.exists()
