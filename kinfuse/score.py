"""Score fused output against a simulated session's ground truth; gates for CI.

Fused bodies are tied to true people through their sources: the truth says which (sensor,
body_id) shows which person at each instant. Per fused frame (matched to the nearest truth
instant) and per person seen by at least one sensor:
- duplicate: the person appears in two or more fused bodies;
- missed: in none;
- wrong merge: their fused body also holds another person's source;
- merge recall: for people seen by two or more sensors, one fused body holds all their sources;
- id switch: the fused id that carries the person changes (per person-minute seen);
- MPJPE: mean joint error of the fused body against the true joints, over joints with
  confidence above NONE, next to the same figure for every sensor's own bodies (placed in the
  world with the true extrinsics, so calibration error is not held against a single sensor);
- flips: of the sources the truth marks as mirrored, how many fuse relabelled (recall), and how
  many relabellings were right (precision); mirrored_rate: fused bodies (one per person-frame)
  closer to the mirrored truth than to the truth, next to the same rate of every sensor's own
  bodies (mirrored_single_rate: how often the trackers themselves swap left and right);
- bone stability: per true person, the standard deviation over time of the shin (knee-ankle)
  and forearm (elbow-wrist) lengths, left and right, over frames where both joints are above
  NONE, of the fused body and of each sensor's own bodies (people-weighted by frames);
  `shin_std_ratio` / `forearm_std_ratio`: the fused std over the steadier sensor's, the worse
  side (<= 1: fused limbs are no less stable than the best single view);
- jitter: mean |second difference| (mm) of the wrist and ankle positions of a person over
  three consecutive frames (each step one frame period), fused and per sensor;
  `jitter_ratio`: the fused jitter over the smoothest sensor's (< 1: smoother than any sensor).
"""

from __future__ import annotations

import math
import operator
import re
from collections import Counter
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError, ScoreError, UsageError
from kinfuse.geometry import apply_transform, invert_transform
from kinfuse.io import open_stream
from kinfuse.io.extrinsics import read_extrinsics
from kinfuse.io.fused import FusedReader
from kinfuse.io.session_doc import read_session
from kinfuse.io.truth import TruthReader
from kinfuse.skeleton import Confidence

TIME_TOLERANCE_USEC = 17_000  # half a 30 Hz frame

# Bones whose length must not vary (rigid limbs) and the joints whose jitter is scored, by the
# names of either joint set.
_BONES = {"shin": (("KNEE", "ANKLE"), ("Knee", "Ankle")),
          "forearm": (("ELBOW", "WRIST"), ("Elbow", "Wrist"))}
_JITTER = (("WRIST", "ANKLE"), ("Wrist", "Ankle"))


def _limb_joints(joint_set) -> tuple[dict[str, tuple[int, int]], list[int]]:
    """{"shin_left": (knee, ankle), ...} and the wrist and ankle indices of a joint set."""
    names = joint_set.joint_names
    upper = "KNEE_LEFT" in names
    bones = {}
    for bone, (caps, camel) in _BONES.items():
        a, b = caps if upper else camel
        for side, suffix in (("left", "_LEFT" if upper else "Left"),
                             ("right", "_RIGHT" if upper else "Right")):
            if a + suffix in names and b + suffix in names:
                bones[f"{bone}_{side}"] = (joint_set.index(a + suffix), joint_set.index(b + suffix))
    jitter = [joint_set.index(n + sfx) for n in (_JITTER[0] if upper else _JITTER[1])
              for sfx in (("_LEFT", "_RIGHT") if upper else ("Left", "Right")) if n + sfx in names]
    return bones, jitter


class _Limbs:
    """Per (source, true person): times, bone lengths (NaN where a joint is NONE) and the jitter
    joints' positions and confidences, gathered frame by frame, then summarised."""

    def __init__(self, joint_set):
        self.bones, self.jitter = _limb_joints(joint_set)
        self._a = np.array([a for a, _ in self.bones.values()], np.int64)
        self._b = np.array([b for _, b in self.bones.values()], np.int64)
        self.rows: dict[tuple[str, int], list] = {}

    def add(self, source: str, person: int, t_usec: int, pos: np.ndarray, conf: np.ndarray):
        ok = (conf[self._a] > Confidence.NONE) & (conf[self._b] > Confidence.NONE)
        length = np.where(ok, np.linalg.norm(pos[self._a] - pos[self._b], axis=1), np.nan)
        jit = np.where((conf[self.jitter] > Confidence.NONE)[:, None], pos[self.jitter], np.nan)
        self.rows.setdefault((source, person), []).append((t_usec, length, jit))

    def summary(self, frame_usec: float) -> dict:
        """{"bone_std_mm": {bone: {source: std}}, "jitter_mm": {source: mean}}."""
        std_num: dict = {}
        std_den: dict = {}
        jit_sum: dict = {}
        jit_n: dict = {}
        for (source, _), rows in self.rows.items():
            rows.sort(key=lambda r: r[0])
            t = np.array([r[0] for r in rows], np.int64)
            L = np.stack([r[1] for r in rows])  # (n, bones)
            for k, bone in enumerate(self.bones):
                x = L[:, k][~np.isnan(L[:, k])]
                if len(x) >= 10:
                    key = (bone, source)
                    std_num[key] = std_num.get(key, 0.0) + float(x.std()) * len(x)
                    std_den[key] = std_den.get(key, 0) + len(x)
            if len(t) >= 3:
                X = np.stack([r[2] for r in rows])  # (n, K, 3)
                dt = np.diff(t)
                steady = (np.abs(dt[:-1] - frame_usec) < 0.25 * frame_usec) & (
                    np.abs(dt[1:] - frame_usec) < 0.25 * frame_usec)
                d2 = np.linalg.norm(X[2:] - 2 * X[1:-1] + X[:-2], axis=2)[steady]  # (m, K)
                d2 = d2[~np.isnan(d2)]
                jit_sum[source] = jit_sum.get(source, 0.0) + float(d2.sum())
                jit_n[source] = jit_n.get(source, 0) + len(d2)
        bone_std: dict[str, dict[str, float]] = {}
        for (bone, source), n in std_den.items():
            bone_std.setdefault(bone, {})[source] = round(std_num[bone, source] / n, 2)
        jitter = {s: round(jit_sum[s] / n, 2) for s, n in jit_n.items() if n}
        return {"bone_std_mm": bone_std, "jitter_mm": jitter}


def _ratio_to_best(per_source: dict, fused_key: str = "fused") -> float:
    """The fused figure over the smallest single-sensor one (NaN when either is missing)."""
    fused = per_source.get(fused_key)
    singles = [v for k, v in per_source.items() if k != fused_key and v == v]
    if fused is None or not singles or min(singles) <= 0:
        return math.nan
    return round(fused / min(singles), 4)


def session_files(session_dir) -> dict:
    """Paths of a simulated session: truth people and extrinsics, and body streams per sensor."""
    d = Path(session_dir)
    if not d.is_dir():
        raise FormatError(d, None, "not a session directory")
    session = read_session(d)
    truth = session.truth if session else {}
    people = truth.get("people", d / "truth" / "people.jsonl")
    extrinsics = truth.get("extrinsics", d / "truth" / "extrinsics.json")
    if not people.is_file():
        raise FormatError(d, None, f"no ground truth ({people.relative_to(d)} missing): "
                                   "is this a simulated session?")
    streams = {s.id: s.bodies for s in session.sensors if s.bodies} if session else {}
    if not streams:
        streams = {p.name.split(".", 1)[0]: p for p in sorted(d.glob("*.bodies.jsonl"))}
    return {"people": people, "extrinsics": extrinsics, "streams": streams}


def _nearest(truth_iter, items, key, tol_usec):
    """Pair each item (time-sorted) with the nearest truth frame within tol; yields (item, tf)."""
    prev = cur = None
    it = iter(truth_iter)
    cur = next(it, None)
    for item in items:
        t = key(item)
        while cur is not None and cur.timestamp_usec < t:
            prev, cur = cur, next(it, None)
        best = None
        for cand in (prev, cur):
            if cand is not None and abs(cand.timestamp_usec - t) <= tol_usec and (
                    best is None or abs(cand.timestamp_usec - t) < abs(best.timestamp_usec - t)):
                best = cand
        yield item, best


def _joint_error(pos: np.ndarray, conf: np.ndarray, truth: np.ndarray) -> float:
    ok = conf > Confidence.NONE
    if not ok.any():
        return math.nan
    return float(np.linalg.norm(pos[ok] - truth[ok], axis=1).mean())


def world_alignment(fused_header: dict, truth_extrinsics) -> np.ndarray | None:
    """The transform from the fused file's world to the truth's world, through the reference
    sensor (the poses the fuse run used are in its header); None when they are the same frame.

    A calibrated world (floor below the reference sensor, say) differs from the simulator's by a
    rigid motion; mapping through the reference keeps the other sensors' calibration error in the
    fused error, as it should be.
    """
    poses = fused_header.get("sensor_to_world") or {}
    common = [s for s in poses if s in truth_extrinsics.sensor_to_world]
    if not common:
        return None
    ref = (fused_header.get("world") or {}).get("reference")
    ref = ref if ref in common else common[0]
    T = truth_extrinsics.pose(ref) @ invert_transform(np.asarray(poses[ref], dtype=float))
    return None if np.allclose(T, np.eye(4), atol=1e-6) else T


def score_fused(fused_path, session_dir, streams: dict | None = None,
                tolerance_usec: int = TIME_TOLERANCE_USEC) -> dict:
    """The quality figures of a fused file against the session's truth (see module doc)."""
    files = session_files(session_dir)
    if streams is not None:
        files["streams"] = {s: Path(p) for s, p in streams.items()}
    c = Counter()
    err_fused: list[float] = []
    last_id: dict[int, int] = {}
    period = []
    t_first = t_last = None
    with FusedReader(fused_path) as fused, TruthReader(files["people"]) as truth:
        mirror = truth.joint_set.mirror
        limbs = _Limbs(truth.joint_set)
        if fused.info.joint_set is not truth.joint_set:
            raise FormatError(fused_path, "line 1", f"joint set {fused.info.joint_set.name} "
                              f"differs from the truth's {truth.joint_set.name}")
        align = world_alignment(fused.info.header, read_extrinsics(files["extrinsics"]))
        prev_t = None
        frames = _on_truth_clock(fused, fused.info, files["streams"], c)
        for frame, tf in _nearest(truth, frames, lambda f: f.timestamp_usec, tolerance_usec):
            c["frames"] += 1
            if align is not None:
                frame.positions_mm = apply_transform(align, frame.positions_mm)
            if tf is None:
                c["frames_without_truth"] += 1
                continue
            if prev_t is not None:
                period.append(tf.timestamp_usec - prev_t)
            prev_t = tf.timestamp_usec
            t_first = tf.timestamp_usec if t_first is None else t_first
            t_last = tf.timestamp_usec
            _score_frame(frame, tf, mirror, c, err_fused, last_id, limbs)
    compared = c["frames"] - c["frames_without_truth"]
    if not compared:
        why = (f"{c['frames_without_device_time']} live frames carry no device time "
               "(written before kinfuse recorded it)" if c["frames_without_device_time"] else
               "no fused frame within "
               f"{tolerance_usec / 1000:g} ms of a truth instant (of {c['frames']} frames)"
               if c["frames"] else "the fused file holds no frames")
        raise ScoreError(f"{fused_path}: nothing to compare with the truth of {session_dir}: "
                         f"{why}")
    frame_s = (float(np.median(period)) if period else 33_333) / 1e6
    mirrored_single: Counter = Counter()
    single = _single_sensor_errors(files, t_first, t_last, tolerance_usec, limbs, mirror,
                                   mirrored_single)
    stability = limbs.summary(frame_s * 1e6)
    bone_ratios = {bone: _ratio_to_best(v) for bone, v in stability["bone_std_mm"].items()}
    seen = c["person_frames"]
    multi = c["multi_person_frames"]
    person_minutes = seen * frame_s / 60
    all_single = [e for errs in single.values() for e in errs]
    fused_mm = float(np.nanmean(err_fused)) if err_fused else math.nan
    single_mm = float(np.nanmean(all_single)) if all_single else math.nan

    def rate(n, d):
        return n / d if d else 0.0

    return {
        "frames": c["frames"],
        "frames_without_truth": c["frames_without_truth"],
        "person_frames": seen,
        "multi_sensor_person_frames": multi,
        "person_minutes": round(person_minutes, 3),
        "duplicate_rate": rate(c["duplicates"], seen),
        "missed_rate": rate(c["missed"], seen),
        "wrong_merge_rate": rate(c["wrong_merges"], seen),
        "merge_recall": rate(c["fully_merged"], multi) if multi else 1.0,
        "id_switches": c["id_switches"],
        "id_switches_per_person_minute": rate(c["id_switches"], person_minutes),
        "mpjpe_fused_mm": round(fused_mm, 2),
        "mpjpe_single_mm": round(single_mm, 2),
        "mpjpe_ratio": round(fused_mm / single_mm, 4) if single_mm and single_mm > 0 else math.nan,
        "mpjpe_single_per_sensor_mm": {s: round(float(np.nanmean(e)), 2) if e else math.nan
                                       for s, e in single.items()},
        "flipped_sources": c["flipped_sources"],
        "flip_recall": rate(c["flips_repaired"], c["flipped_sources"]) if c["flipped_sources"] else 1.0,
        "flip_precision": rate(c["flips_repaired"], c["relabelled_sources"])
        if c["relabelled_sources"] else 1.0,
        "mirrored_rate": rate(c["mirrored"], c["scored_bodies"]),
        "mirrored_single_rate": {s: round(rate(mirrored_single[s], mirrored_single[s, "n"]), 4)
                                 for s in single},
        "shin_std_ratio": _worst_ratio(bone_ratios, "shin"),
        "forearm_std_ratio": _worst_ratio(bone_ratios, "forearm"),
        "bone_std_mm": stability["bone_std_mm"],
        "jitter_fused_mm": stability["jitter_mm"].get("fused", math.nan),
        "jitter_single_mm": {s: v for s, v in stability["jitter_mm"].items() if s != "fused"},
        "jitter_ratio": _ratio_to_best(stability["jitter_mm"]),
        "unknown_sources": c["unknown_sources"],
    }


def _on_truth_clock(fused, info, streams: dict, c: Counter):
    """The fused frames with timestamp_usec on the truth's clock (the session's master clock:
    device time plus each stream's time_offset_usec). A file fuse's timestamps are that clock
    already; a live output's are the fuser's, and each frame names the device timestamps of
    the sensors fused into it (device_usec): the first of those in the header's order, plus
    its stream's offset, dates the frame. Live frames without device_usec are skipped."""
    live = info.header.get("clock") == "fuser"
    order = list(info.sensors)
    offsets: dict[str, int] = {}
    if live:
        for sensor, path in streams.items():
            try:
                with open_stream(path, sensor=sensor) as stream:
                    offsets[sensor] = int(stream.info.time_offset_usec or 0)
            except (OSError, FormatError):
                offsets[sensor] = 0  # scored against its device time as it is
    for frame in fused:
        if frame.device_usec:
            sensor = next((s for s in order if s in frame.device_usec), None) or min(
                frame.device_usec)
            frame.timestamp_usec = frame.device_usec[sensor] + offsets.get(sensor, 0)
        elif live:
            c["frames"] += 1
            c["frames_without_truth"] += 1
            c["frames_without_device_time"] += 1
            continue
        yield frame


def _worst_ratio(ratios: dict, bone: str) -> float:
    found = [v for k, v in ratios.items() if k.startswith(bone + "_") and v == v]
    return max(found) if found else math.nan


def _score_frame(frame, tf, mirror, c: Counter, err_fused: list, last_id: dict, limbs: _Limbs):
    owner_of: dict[tuple[str, int], int] = {}
    truth_sources: dict[int, set] = {}
    flipped: set[tuple[str, int]] = set()
    row_of = {}
    for i, pid in enumerate(tf.person_ids.tolist()):
        row_of[pid] = i
        srcs = {(s, b) for s, b in tf.sources[i].items()}
        truth_sources[pid] = srcs
        for key in srcs:
            owner_of[key] = pid
        if tf.flipped and tf.flipped[i]:
            flipped.update((s, tf.sources[i][s]) for s in tf.flipped[i] if s in tf.sources[i])
    carriers: dict[int, list[tuple[int, int]]] = {}  # person -> [(body index, sources of them)]
    owners: dict[int, list[tuple[int, int]]] = {}  # person -> bodies mostly made of them
    for b, sources in enumerate(frame.sources):
        people = Counter()
        for s, bid, relabelled in sources:
            pid = owner_of.get((s, bid))
            if pid is None:
                c["unknown_sources"] += 1
                continue
            people[pid] += 1
            if relabelled:
                c["relabelled_sources"] += 1
            if (s, bid) in flipped:
                c["flipped_sources"] += 1
                c["flips_repaired"] += relabelled
        for pid, n in people.items():
            carriers.setdefault(pid, []).append((b, n))
        if len(people) > 1:
            c["wrong_merge_bodies"] += 1
        if people:
            owner, n_owner = people.most_common(1)[0]
            owners.setdefault(owner, []).append((n_owner, b))
            truth_pos = tf.positions_mm[row_of[owner]]
            e = _joint_error(frame.positions_mm[b], frame.confidence[b], truth_pos)
            em = _joint_error(frame.positions_mm[b], frame.confidence[b], truth_pos[mirror])
            err_fused.append(e)
            c["scored_bodies"] += 1
            c["mirrored"] += em < e
    for pid, srcs in truth_sources.items():
        if not srcs:
            continue
        c["person_frames"] += 1
        mine = carriers.get(pid, [])
        if not mine:
            c["missed"] += 1
            continue
        if len(mine) > 1:
            c["duplicates"] += 1
        if any(len(_people_of(frame.sources[b], owner_of)) > 1 for b, _ in mine):
            c["wrong_merges"] += 1
        if len(srcs) > 1:
            c["multi_person_frames"] += 1
            if any({(s, bid) for s, bid, _ in frame.sources[b]} >= srcs for b, _ in mine):
                c["fully_merged"] += 1
        if pid in owners:  # the id of the body that is mostly this person (kept if a duplicate)
            ranked = sorted((-n, int(frame.ids[b]), b) for n, b in owners[pid])  # most sources,
            ids = [fid for _, fid, _ in ranked]  # then the oldest (smallest) id
            b = ranked[0][2]
            limbs.add("fused", pid, int(frame.timestamp_usec), frame.positions_mm[b],
                      frame.confidence[b])
            if pid in last_id and last_id[pid] not in ids:
                c["id_switches"] += 1
                last_id[pid] = ids[0]
            elif pid not in last_id:
                last_id[pid] = ids[0]


def _people_of(sources, owner_of) -> set:
    return {owner_of[(s, b)] for s, b, _ in sources if (s, b) in owner_of}


def _frames_between(stream, lo_usec: int, hi_usec: int):
    """(master time, frame) of a body stream's frames between two master times."""
    offset = stream.info.time_offset_usec
    for f in stream:
        t = f.timestamp_usec + offset
        if t > hi_usec:
            return
        if t >= lo_usec:
            yield t, f


def _single_sensor_errors(files, t_first, t_last, tol, limbs: _Limbs, mirror: np.ndarray,
                          mirrored: Counter) -> dict[str, list[float]]:
    """Per sensor, the joint error of each of its bodies the truth ties to a person (their limbs
    go to `limbs`; mirrored[sensor] counts bodies closer to the mirrored truth, of
    mirrored[sensor, "n"])."""
    out: dict[str, list[float]] = {}
    if t_first is None or not files["extrinsics"].exists():
        return out
    ext = read_extrinsics(files["extrinsics"])
    for sensor, path in files["streams"].items():
        if sensor not in ext.sensor_to_world or not Path(path).exists():
            continue
        T = ext.sensor_to_world[sensor]
        errs = out.setdefault(sensor, [])
        with open_stream(path, sensor=sensor) as stream, TruthReader(files["people"]) as truth:
            frames = _frames_between(stream, t_first - tol, t_last + tol)
            for (t, f), tf in _nearest(truth, frames, lambda x: x[0], tol):
                if tf is None or not f.n_bodies:
                    continue
                person_of = {tf.sources[i].get(sensor): i for i in range(len(tf.person_ids))}
                world = apply_transform(T, f.positions_mm)
                for k, bid in enumerate(f.ids.tolist()):
                    row = person_of.get(bid)
                    if row is not None:
                        truth_pos = tf.positions_mm[row]
                        e = _joint_error(world[k], f.confidence[k], truth_pos)
                        errs.append(e)
                        mirrored[sensor, "n"] += 1
                        mirrored[sensor] += _joint_error(world[k], f.confidence[k],
                                                         truth_pos[mirror]) < e
                        limbs.add(sensor, int(tf.person_ids[row]), int(t), world[k],
                                  f.confidence[k])
    return out


_GATE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|!=|<|>)\s*([-+0-9.eE]+)\s*$")
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge,
        "==": operator.eq, "!=": operator.ne}


def check_gates(figures: dict, gates: list[str]) -> list[str]:
    """The gates (like "duplicate_rate>0.005", meaning fail if so) that hold for `figures`,
    each as "gate (name = value)". A malformed gate or unknown figure is a UsageError."""
    failed = []
    for gate in gates:
        m = _GATE.match(gate)
        if not m:
            raise UsageError(f"bad gate {gate!r}: expected NAME OP NUMBER, like duplicate_rate>0.005")
        name, op, value = m.groups()
        if name not in figures or not isinstance(figures[name], (int, float)):
            numeric = [k for k, v in figures.items() if isinstance(v, (int, float))]
            raise UsageError(f"bad gate {gate!r}: unknown figure {name!r} (known: {', '.join(numeric)})")
        try:
            threshold = float(value)
        except ValueError:
            raise UsageError(f"bad gate {gate!r}: {value!r} is not a number") from None
        actual = figures[name]
        if isinstance(actual, float) and math.isnan(actual) or _OPS[op](actual, threshold):
            failed.append(f"{gate.strip()} ({name} = {actual:.6g})")
    return failed
