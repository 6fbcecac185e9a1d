"""Interactive surfaces (issue 23): the surfaces file, ray geometry, the 1-euro filter, and the
per-body fields and events of `fuse --surfaces` on the simulated display scene."""

from __future__ import annotations

import json

import numpy as np
import orjson
import pytest
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.errors import FormatError
from kinfuse.surfaces.geometry import Planes
from kinfuse.surfaces.model import fit_rectangle, read_surfaces, write_surfaces
from kinfuse.surfaces.smoothing import OneEuro
from tests.support import write_body_streams

WALL = [[2000.0, 5950.0, 2025.0], [4000.0, 5950.0, 2025.0], [4000.0, 5950.0, 900.0],
        [2000.0, 5950.0, 900.0]]


def _doc(**surfaces):
    return {"kinfuse": "surfaces", "version": 1, "units": "mm", "frame": "world",
            "surfaces": surfaces}


def _write(tmp_path, doc, name="surfaces.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


# -- the file ---------------------------------------------------------------------------------

def test_surfaces_round_trip(tmp_path):
    p = _write(tmp_path, _doc(wall={"corners": WALL, "pixels": [3840, 2160]}))
    s = read_surfaces(p)["wall"]
    assert s.width_mm == pytest.approx(2000.0) and s.height_mm == pytest.approx(1125.0)
    assert np.allclose(s.normal, [0, -1, 0])  # toward the room: the corners read clockwise
    out = tmp_path / "again.json"
    write_surfaces(out, {"wall": s})
    again = read_surfaces(out)["wall"]
    assert np.allclose(again.rectangle(), s.rectangle())


@pytest.mark.parametrize("corners, pixels, defect", [
    ([[2000, 5950, 2025], [4000, 5950, 2025], [4000, 5700, 900], [2000, 5950, 900]],
     [3840, 2160], "bottom-right"),  # one corner 25 cm off the wall's plane
    ([[2000, 5950, 2025], [4000, 5950, 2025], [3600, 5950, 900], [2000, 5950, 900]],
     [3840, 2160], "not rectangular"),  # a trapezoid
    ([[2000, 5950, 2025], [2000, 5950, 2025], [2000, 5950, 2025], [2000, 5950, 2025]],
     [3840, 2160], "degenerate"),
    ([[2000, 5950, 2025], [4000, 5950, 2025], [4000, 5950, 900], [2000, 5950, None]],
     [3840, 2160], "NaN"),
    (WALL, [3840, 0], "positive"),
    (WALL, [-5, 2160], "positive"),
])
def test_bad_surface_is_one_line_naming_it(tmp_path, corners, pixels, defect):
    p = _write(tmp_path, _doc(ok={"corners": WALL, "pixels": [10, 10]},
                              wall={"corners": corners, "pixels": pixels}))
    with pytest.raises(FormatError) as e:
        read_surfaces(p)
    msg = str(e.value)
    assert "surface 'wall'" in msg and defect in msg and "\n" not in msg


def test_duplicate_ids_and_size_limit(tmp_path):
    one = json.dumps({"corners": WALL, "pixels": [3840, 2160]})
    text = '{"kinfuse": "surfaces", "version": 1, "surfaces": {"wall": ' + one + ', "wall": ' \
        + one + "}}"
    with pytest.raises(FormatError, match="'wall' appears twice"):
        read_surfaces(_write(tmp_path, text))
    big = _write(tmp_path, " " * (2 << 20), "big.json")
    with pytest.raises(FormatError, match="too large for a surfaces file"):
        read_surfaces(big)


def test_a_tape_measured_rectangle_passes(tmp_path):
    noisy = np.array(WALL) + np.random.default_rng(0).normal(0, 3.0, (4, 3))
    s = fit_rectangle("wall", noisy, [3840, 2160])
    assert abs(s.width_mm - 2000) < 10 and abs(s.height_mm - 1125) < 10


# -- geometry ---------------------------------------------------------------------------------

def test_ray_hits_in_pixels_nearest_wins():
    near = fit_rectangle("near", np.array(WALL) - [0, 1000, 0], [100, 100])
    far = fit_rectangle("far", WALL, [3840, 2160])
    planes = Planes.of({"far": far, "near": near})
    # from (3000, 0, 1462.5) straight at the wall's centre: both are hit, near wins
    idx, mm, t, _, _ = planes.cast(np.array([[3000.0, 0, 1462.5], [2500.0, 0, 2000.0]]),
                                   np.array([[0, 1.0, 0], [0, 1.0, 0]]))
    assert planes.ids[idx[0]] == "near" and t[0] == pytest.approx(4950.0)
    assert np.allclose(planes.to_px(idx[:1], mm[:1]), [[50, 50]])
    # the second ray: 500 mm right of the top-left, 25 mm down: px (960, 48)
    idx2, mm2, *_ = Planes.of({"far": far}).cast(np.array([[2500.0, 0, 2000.0]]),
                                                 np.array([[0, 1.0, 0]]))
    assert np.allclose(Planes.of({"far": far}).to_px(idx2, mm2), [[960, 48]])
    miss, *_ = planes.cast(np.array([[3000.0, 0, 1462.5]]), np.array([[0, -1.0, 0]]))
    assert miss[0] == -1  # behind the ray's origin is no hit


# -- the filter -------------------------------------------------------------------------------

def test_one_euro_is_causal_and_follows_a_move():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 10, (60, 1, 3))
    b = a.copy()
    b[40:] += 500.0  # a different future
    fa, fb = OneEuro(), OneEuro()
    out_a = [fa(k * 33_333, a[k]) for k in range(60)]
    out_b = [fb(k * 33_333, b[k]) for k in range(60)]
    assert all(np.array_equal(out_a[k], out_b[k]) for k in range(40))
    assert np.std([o[0, 0] for o in out_a[10:40]]) < 0.5 * np.std(a[10:40, 0, 0])
    assert abs(out_b[-1][0, 0] - b[-1, 0, 0]) < 60.0  # it has followed the jump


# -- fuse --surfaces on the display scene -------------------------------------------------------

@pytest.fixture(scope="module")
def display(tmp_path_factory):
    from kinfuse.io.extrinsics import write_extrinsics
    from kinfuse.record.sim import display as disp
    from kinfuse.record.sim import simulate

    d = tmp_path_factory.mktemp("display")
    sim = simulate("display", seed=2, depth=False)
    paths = write_body_streams(sim, d)
    write_extrinsics(d / "extrinsics.json", sim.extrinsics)
    write_surfaces(d / "surfaces.json", {"display": fit_rectangle(
        "display", disp.DISPLAY_CORNERS, list(disp.DISPLAY_PIXELS))})
    truth = {f.timestamp_usec: t[0] for f, t in zip(sim.truth, sim.backend.setup.script.truth,
                                                     strict=True)}
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(d / "extrinsics.json"),
                                   "-o", str(d / "fused.jsonl"), "--surfaces",
                                   str(d / "surfaces.json"), "--events",
                                   str(d / "events.jsonl")])
    assert res.exit_code == 0, res.output
    lines = (d / "fused.jsonl").read_bytes().splitlines()
    frames = {}
    for line in lines[1:]:
        rec = orjson.loads(line)
        frames[rec["timestamp_usec"]] = rec["bodies"]
    events = [orjson.loads(x) for x in (d / "events.jsonl").read_bytes().splitlines()]
    return d, paths, truth, frames, events, orjson.loads(lines[0])


def test_every_body_carries_the_fields(display):
    _, _, truth, frames, _, header = display
    assert "display" in header["surfaces"]
    bodies = [b for bs in frames.values() for b in bs]
    assert bodies and all({"pointing", "looking", "touching", "distance_mm", "zone"} <= set(b)
                          for b in bodies)
    for t, bs in frames.items():
        if bs:
            d = truth[t]["distance_mm"]
            assert abs(bs[0]["distance_mm"]["display"] - d) < 150
            zone = bs[0]["zone"]["display"]
            assert zone == ("intimate" if d < 400 else "personal" if d < 1150 else "social"
                            if d < 3550 else "public") or min(abs(d - e) for e in
                                                              (450, 1200, 3600)) < 200


def test_held_pointing_is_reported_with_its_hand_and_near_its_hit(display):
    _, _, truth, frames, _, _ = display
    held = [(t, tr["pointing"]) for t, tr in truth.items()
            if tr["pointing"] and tr["pointing"]["hold_frame"] >= 6 and frames.get(t)]
    assert len(held) > 100
    got = [(frames[t][0]["pointing"], p) for t, p in held]
    hits = [(g, p) for g, p in got if g and g["surface"] == "display" and g["px"]]
    assert len(hits) >= 0.9 * len(held)
    assert all(g["hand"] == p["hand"] for g, p in hits)
    err_mm = [np.linalg.norm(np.subtract(g["px"], p["hit_px"])) * 2000 / 3840 for g, p in hits]
    assert np.median(err_mm) < 100
    g = hits[0][0]
    assert set(g) == {"surface", "hand", "px", "mm", "ray", "confidence"}
    assert 0 < g["confidence"] <= 1 and np.isclose(np.linalg.norm(g["ray"]["direction"]), 1,
                                                   atol=1e-4)


def test_gestures_that_are_not_pointing_do_not_point(display):
    _, _, truth, frames, _, _ = display
    for kind in ("wave", "scratch", "hips"):
        ts = [t for t, tr in truth.items() if tr["gesture"] == kind and frames.get(t)]
        assert len(ts) > 30
        assert sum(frames[t][0]["pointing"] is not None for t in ts) <= 0.02 * len(ts), kind
    walking = [t for t, tr in truth.items() if tr["walking"] and frames.get(t)]
    assert len(walking) > 60
    assert not any(frames[t][0]["pointing"] for t in walking)


def test_touches_are_found_on_the_surface(display):
    _, _, truth, frames, events, _ = display
    ts = [t for t, tr in truth.items() if tr["touch"] and tr["touch"]["hold_frame"] >= 3
          and frames.get(t)]
    assert len(ts) > 20
    got = [frames[t][0]["touching"] for t in ts]
    assert sum(g is not None and g["surface"] == "display" for g in got) >= 0.9 * len(ts)
    assert [e["hand"] for e in events if e["event"] == "touch"] == ["right", "left"]


def test_events_vocabulary_and_order(display):
    _, _, _, _, events, _ = display
    names = [e["event"] for e in events]
    assert names[0] == "person_entered"
    assert {"pointing_start", "pointing_end", "touch", "zone_entered", "zone_left"} <= set(names)
    assert all(e["event"] in ("person_entered", "person_left", "pointing_start", "pointing_end",
                              "touch", "dwell", "zone_entered", "zone_left") for e in events)
    ts = [e["timestamp_usec"] for e in events]
    assert ts == sorted(ts)
    starts, ends = names.count("pointing_start"), names.count("pointing_end")
    assert starts == ends and 4 <= starts <= 8  # six pointing holds, no flicker
    end = next(e for e in events if e["event"] == "pointing_end")
    assert end["surface"] == "display" and len(end["px"]) == 2 and len(end["spread_px"]) == 2


def test_output_unchanged_without_surfaces(display, tmp_path):
    d, paths, _, _, _, _ = display
    plain = tmp_path / "plain.jsonl"
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(d / "extrinsics.json"),
                                   "-o", str(plain)])
    assert res.exit_code == 0, res.output
    text = plain.read_bytes()
    assert b"pointing" not in text and b"surfaces" not in text.splitlines()[0]
    with_s = (d / "fused.jsonl").read_bytes().splitlines()
    for a, b in zip(text.splitlines()[1:50], with_s[1:50], strict=True):
        ra, rb = orjson.loads(a), orjson.loads(b)
        for ba, bb in zip(ra["bodies"], rb["bodies"], strict=True):
            assert ba == {k: v for k, v in bb.items() if k not in (
                "pointing", "looking", "touching", "distance_mm", "zone")}


@pytest.mark.parametrize("surfaces, extra, message", [
    ({"wall": {"corners": [[0, 0, 0], [1000, 0, 0], [1000, 0, -500], [0, 400, -500]],
               "pixels": [10, 10]}}, [], "surface 'wall'"),
    ({"wall": {"corners": WALL, "pixels": [0, 10]}}, [], "pixels must be positive"),
    # the corners mirrored (read from behind the wall): every sensor is behind it
    ({"wall": {"corners": [WALL[1], WALL[0], WALL[3], WALL[2]], "pixels": [10, 10]}}, [],
     "every sensor is behind it"),
    ({"wall": {"corners": WALL, "pixels": [10, 10]}}, ["--events", "/nonexistent/dir/e.jsonl"],
     "does not exist"),
    ({"wall": {"corners": WALL, "pixels": [10, 10]}}, ["--zones", "1200,450,3600"], "--zones"),
])
def test_bad_input_is_one_line_exit_2(display, tmp_path, surfaces, extra, message):
    d, paths, _, _, _, _ = display
    p = _write(tmp_path, _doc(**surfaces))
    out = tmp_path / "out.jsonl"
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(d / "extrinsics.json"),
                                   "-o", str(out), "--surfaces", str(p), *extra])
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not out.exists()


def test_events_need_surfaces(display, tmp_path):
    d, paths, _, _, _, _ = display
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(d / "extrinsics.json"),
                                   "-o", str(tmp_path / "o.jsonl"), "--events",
                                   str(tmp_path / "e.jsonl")])
    assert res.exit_code == 2 and "--events needs --surfaces" in res.output


def test_a_surface_nobody_stands_in_front_of_is_a_warning(display, tmp_path):
    d, paths, _, _, _, _ = display
    # facing the sensor behind the people (y = 1100), while everyone stays at y > 1300
    wall = [[c[0], 1200.0, c[2]] for c in WALL]
    p = _write(tmp_path, _doc(elsewhere={"corners": wall, "pixels": [10, 10]}))
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(d / "extrinsics.json"),
                                   "-o", str(tmp_path / "o.jsonl"), "--surfaces", str(p)])
    assert res.exit_code == 0, res.output
    assert "nobody was ever in front of any surface" in " ".join(res.output.split())


def test_inspect_surfaces_file_and_fused_against_it(display, tmp_path):
    d, _, _, _, _, _ = display
    png = tmp_path / "s.png"
    res = CliRunner().invoke(app, ["inspect", str(d / "surfaces.json"), "-e",
                                   str(d / "extrinsics.json"), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    assert "2000x1125" in res.output and "sensor2" in res.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    png2 = tmp_path / "r.png"
    res = CliRunner().invoke(app, ["inspect", str(d / "fused.jsonl"), "--json", "--surfaces",
                                   str(d / "surfaces.json"), "--plot", str(png2)])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output.splitlines()[0])
    (person,) = rep["people"].values()
    assert 4 <= len(person["pointing"]) <= 8
    assert {e["hand"] for e in person["pointing"]} == {"left", "right"}
    assert person["looking_s"]["display"] > 10
    assert png2.read_bytes()[:4] == b"\x89PNG"


def test_the_room_sample_worked_example(tmp_path):
    """README's worked example on sample_data/room (a display, a person who points, looks and
    touches): the events say so, in time order."""
    from pathlib import Path

    room = Path(__file__).resolve().parents[1] / "sample_data" / "room"
    ev = tmp_path / "events.jsonl"
    res = CliRunner().invoke(app, ["fuse", *sorted(map(str, room.glob("*.bodies.jsonl"))), "-e",
                                   str(room / "truth" / "extrinsics.json"), "--surfaces",
                                   str(room / "surfaces.json"), "--events", str(ev), "-o",
                                   str(tmp_path / "fused.jsonl")])
    assert res.exit_code == 0, res.output
    events = [orjson.loads(x) for x in ev.read_bytes().splitlines()]
    names = [e["event"] for e in events]
    assert names.count("pointing_start") == 6 and names.count("touch") == 2
    assert "dwell" in names
    ts = [e["timestamp_usec"] for e in events]
    assert ts == sorted(ts)
