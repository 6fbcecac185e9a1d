"""benchmarks/fuse_same.py, the before/after check of fuse's output: positions within 0.01 mm,
orientations within 1e-6, every other field identical."""

from __future__ import annotations

import copy

import orjson

from benchmarks.fuse_same import compare_dirs, compare_frame


def _frame():
    return {"timestamp_usec": 1000, "bodies": [
        {"id": 3, "joint_positions": [[10.0, 20.0, 30.0]], "joint_orientations": [[1.0, 0, 0, 0]],
         "joint_confidences": [2], "sources": [{"sensor": "a", "body_id": 1}],
         "isolated": True, "relabelled": False}]}


def test_positions_may_move_by_rounding_not_more():
    a, b = _frame(), _frame()
    b["bodies"][0]["joint_positions"][0][1] = 20.01
    assert compare_frame(a, b) is None
    b["bodies"][0]["joint_positions"][0][1] = 20.02
    assert "joint_positions" in compare_frame(a, b)


def test_every_other_field_must_be_identical():
    for change in (("id", 4), ("isolated", False), ("joint_confidences", [1]),
                   ("sources", [{"sensor": "b", "body_id": 1}])):
        b = _frame()
        b["bodies"][0][change[0]] = change[1]
        assert change[0] in compare_frame(_frame(), b)
    b = _frame()
    b["timestamp_usec"] = 1001
    assert "timestamp_usec" in compare_frame(_frame(), b)
    b = copy.deepcopy(_frame())
    b["bodies"].append(b["bodies"][0])
    assert compare_frame(_frame(), b) == "a different number of people"


def test_directories_agree_or_say_what_differs(tmp_path, capsys):
    header = orjson.dumps({"kinfuse": "fused"}) + b"\n"
    for d, y in (("a", 20.0), ("b", 20.004), ("c", 25.0)):
        f = _frame()
        f["bodies"][0]["joint_positions"][0][1] = y
        (tmp_path / d).mkdir()
        (tmp_path / d / "x.jsonl").write_bytes(header + orjson.dumps(f) + b"\n")
    assert compare_dirs(tmp_path / "a", tmp_path / "b") == 0
    assert compare_dirs(tmp_path / "a", tmp_path / "c") == 1
    assert "frame 0" in capsys.readouterr().out
