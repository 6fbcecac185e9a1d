"""fuse_streams: every sensor's body stream in, one list of people per instant out, streamed.

time-align (sync) -> to world -> filter -> match (paper | tracked) -> flip repair -> merge ->
write, in one process (benchmarks/DECISIONS.md: reading and writing processes beside it did not
pay). Frames are written as they are fused; only the current and neighbouring frames of each
stream are in memory.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError, UsageError
from kinfuse.fuse.filters import BodyFilter, as_polygon, read_area
from kinfuse.fuse.flip import FlipDetector
from kinfuse.fuse.limbs import limb_chains
from kinfuse.fuse.lookahead import RevisionBuffer
from kinfuse.fuse.match_paper import PaperMatcher
from kinfuse.fuse.match_tracked import TrackedMatcher
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.offsets import Lookahead, measure_offsets
from kinfuse.fuse.sync import Clock, SensorTimeline
from kinfuse.fuse.up import up_from_world
from kinfuse.fuse.world import Observations, RigPoses, member_matrix
from kinfuse.io import detect_kind, followed_as_jsonl, open_stream, stream_sensors
from kinfuse.io.extrinsics import Extrinsics, read_extrinsics
from kinfuse.io.fused import FusedFrame, FusedJsonlWriter, FusedMcapWriter, find_wall_clock
from kinfuse.io.sink import SinkTee
from kinfuse.skeleton import BodyFrame

_log = logging.getLogger(__name__)  # -v: offsets chosen, flips repaired

MATCHERS = {"tracked": TrackedMatcher, "paper": PaperMatcher}
ISOLATED = ("include", "confirm", "drop")
EARLY_STOP_USEC = 1_000_000  # a stream ending this much before the others is worth a warning
# How long file output waits for the tracked matcher's revisions (kinfuse.fuse.lookahead): a
# newcomer's labelling, a guess at first, is settled by evidence that comes within a few seconds
# (someone turning, stepping into another sensor's view from behind, walking).
LOOKAHEAD_USEC = 3_000_000
MAX_LOOKAHEAD_S = 600.0  # frames held in memory: about 1 MB a second for a crowd of 8


@dataclass
class FuseSummary:
    """What a fuse run did: counts per sensor and overall, and the warnings it recovered from."""

    output: str
    matcher: str
    frames: int = 0
    people: int = 0  # distinct output ids
    person_frames: int = 0
    multi_source_person_frames: int = 0
    relabelled_bodies: int = 0
    held_bodies: int = 0  # tracked: bodies held out while their association was in doubt
    revived: int = 0  # tracked: people who kept their id after being hidden from every sensor
    revised_person_frames: int = 0  # tracked, files: relabelled after the fact (look-ahead)
    first_usec: int | None = None
    last_usec: int | None = None
    sensors: dict[str, dict] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    # per sensor: the offset used and what the people's motion says it is (kinfuse.fuse.offsets)
    time_offsets: dict[str, dict] = field(default_factory=dict)
    interrupted: bool = False  # stop() asked to end early; the output holds the frames so far

    @property
    def duration_s(self) -> float:
        if self.first_usec is None:
            return 0.0
        return (self.last_usec - self.first_usec) / 1e6


def session_streams(folder) -> list[str]:
    """The body streams of a session directory written by `kinfuse record` (as its session.json
    lists them), as calibrate and inspect take a session directory."""
    from kinfuse.io.session_doc import read_session

    session = read_session(folder)  # its shape checked, every path inside the folder
    if session is None:
        raise FormatError(str(folder), None, "is a directory without session.json; give a "
                          "session directory written by kinfuse record, or the body streams")
    found = [str(s.bodies) for s in session.sensors if s.bodies is not None and s.bodies.is_file()]
    if not found:
        raise FormatError(str(Path(folder) / "session.json"), "sensors",
                          "lists no body stream that exists (recorded without body tracking?)")
    return found


def _open_streams(paths, stack: contextlib.ExitStack, options: dict):
    streams = []
    expanded = []
    for entry in paths:
        if not isinstance(entry, tuple) and str(entry) != "-" and Path(entry).is_dir():
            if options["follow"]:
                raise UsageError(f"{entry}: --follow reads body stream files as they are "
                                 "written: give them, not the session directory")
            expanded += session_streams(entry)
        else:
            expanded.append(entry)
    for entry in expanded:
        path, sensor = (entry if isinstance(entry, tuple) else (entry, None))
        path = str(path)
        if sensor is None and path != "-" and not (
                options["follow"] and followed_as_jsonl(path)) and detect_kind(path) == "mcap":
            if not stream_sensors(path):
                raise FormatError(path, None, "holds no /<sensor>/bodies topic to fuse")
            for s in stream_sensors(path):
                streams.append(stack.enter_context(open_stream(path, sensor=s)))
        else:
            streams.append(stack.enter_context(open_stream(path, sensor=sensor, **options)))
    return streams


def check_options(matcher: str, paper_exact: bool, isolated: str | None, rate_hz=None,
                  max_gap_ms: float = 50.0, max_jump_s: float = 60.0,
                  min_distance_mm: float = 500.0, max_range_mm: float | None = 6000.0) -> str:
    """The fuse options checked (UsageError); returns the isolated mode to use."""
    if matcher not in MATCHERS:
        raise UsageError(f"unknown matcher {matcher!r} (choose {', '.join(MATCHERS)})")
    if paper_exact:
        if matcher != "paper":
            raise UsageError(f"--paper-exact is the paper matcher's method, not {matcher!r}'s "
                             "(use --matcher paper)")
        if isolated not in (None, "include"):
            raise UsageError(f"--paper-exact includes isolated people (the paper reports them); "
                             f"--isolated {isolated} contradicts it")
        isolated = "include"
    isolated = "confirm" if isolated is None else isolated
    if isolated not in ISOLATED:
        raise UsageError(f"--isolated must be one of {', '.join(ISOLATED)}, got {isolated!r}")
    if rate_hz is not None and not 0 < rate_hz < 1e6:
        raise UsageError(f"--rate must be a positive number of Hz, got {rate_hz}")
    for name, value, hi in (("--max-gap", max_gap_ms, 3.6e6), ("--max-jump", max_jump_s, 1e7),
                            ("--min-distance", min_distance_mm, 1e9),
                            ("--max-range", max_range_mm or 0.0, 1e9)):
        if not 0 <= value <= hi:  # NaN fails this too
            raise UsageError(f"{name} must be a number from 0 to {hi:g}, got {value}")
    return isolated


def open_writer(output, js, sensors: list[str], extrinsics: Extrinsics, header: dict,
                with_inputs: bool = False, clock=None, annotate=None):
    """The fused output for `output`: MCAP by its suffix, else JSONL (a file or "-").

    annotate: None, or a hook adding per-body fields (kinfuse.surfaces.annotate.SurfacesHook,
    handed in by the CLI): its `header` goes into the fused header and `wrap(writer, js,
    sensor_to_world, output)` wraps the writer (same interface; commit() returns warnings)."""
    if annotate is not None:
        header = {**header, **annotate.header}
    if str(output).lower().endswith(".mcap"):
        writer = FusedMcapWriter(output, js, sensors, {s: extrinsics.sensor_to_world[s]
                                                       for s in sensors}, with_inputs,
                                 clock=clock, **header)
    else:
        writer = FusedJsonlWriter(output, js, sensors, **header)
    if annotate is None:
        return writer
    try:
        return annotate.wrap(writer, js, {s: extrinsics.sensor_to_world[s] for s in sensors},
                             output)
    except BaseException:
        writer.abandon()
        raise


@dataclass
class Fusion:
    """The per-instant machinery of one run (files or live): sensor poses, the body filter, the
    matcher, flip repair and the merger, and the fused output's header fields."""

    sensors: list[str]
    joint_set: object
    poses: RigPoses
    filt: BodyFilter
    matcher: object
    flipper: FlipDetector | None
    merger: Merger
    header: dict
    swapped: set = field(default_factory=set)  # (sensor, body id) relabelled now (-v lines)


def build_fusion(extrinsics: Extrinsics, sensors: list[str], js, matcher: str, isolated: str,
                 weights, area, min_distance_mm: float, max_range_mm: float | None,
                 min_confident_joints: int = 1, matcher_options: dict | None = None,
                 paper_exact: bool = False) -> Fusion:
    """What fuse_instant needs for these sensors (in this order: observations carry their index)."""
    poses = RigPoses([extrinsics.sensor_to_world[s] for s in sensors])
    filt = BodyFilter(js.pelvis_index, len(sensors), min_distance_mm, max_range_mm, area,
                      min_confident_joints)
    options = dict(matcher_options or {})
    if matcher == "tracked":  # where the sensors stand tells which labelling can be a mirror
        options.setdefault("sensor_to_world", [extrinsics.sensor_to_world[s] for s in sensors])
        options.setdefault("up", up_from_world(extrinsics.world))  # None: from the people
    if paper_exact:
        options.setdefault("facing_check", False)
    m = MATCHERS[matcher](js, len(sensors), isolated=isolated, **options)
    m.sensor_names = list(sensors)  # log lines name the sensors
    # paper-exact: no flip repair; the paper's weighted mean (no consensus down-weighting,
    # no limb lengths held)
    flipper = None if paper_exact else FlipDetector(js, up=up_from_world(extrinsics.world))
    merger = (Merger(weights, iterations=0, ref_weight=0.0, observed_noise=False) if paper_exact
              else Merger(weights, chains=limb_chains(js)))
    # the world and poses go along so that a reader (and scoring) knows the frame
    header = {"matcher": matcher, **({"paper_exact": True} if paper_exact else {}),
              "world": extrinsics.world,
              "sensor_to_world": {s: np.round(extrinsics.sensor_to_world[s], 6).tolist()
                                  for s in sensors}}
    return Fusion(sensors, js, poses, filt, m, flipper, merger, header)


def fuse_streams(
    streams,
    extrinsics,
    output="-",
    matcher: str = "tracked",
    rate_hz: float | None = None,
    area=None,
    min_distance_mm: float = 500.0,
    max_range_mm: float | None = 6000.0,
    isolated: str | None = None,
    time_offsets: dict[str, int | str] | str | None = None,
    follow: bool = False,
    follow_timeout_s: float = 10.0,  # kinfuse.io.bodies_jsonl.FOLLOW_TIMEOUT_S
    with_inputs: bool = False,
    weights=None,
    progress: Callable | None = None,
    reference: str | None = None,
    max_gap_ms: float = 50.0,
    max_jump_s: float = 60.0,
    min_confident_joints: int = 1,
    matcher_options: dict | None = None,
    check_time: bool = True,
    stop: Callable[[], bool] | None = None,
    paper_exact: bool = False,
    lookahead_s: float | None = None,
    sink_factory: Callable | None = None,
    annotate=None,
) -> FuseSummary:
    """Fuse body streams (paths, or (path, sensor) pairs; a capture MCAP gives all its sensors)
    with `extrinsics` (an Extrinsics or its file) into `output` (fused JSONL file, "-" for
    stdout, or a .mcap). Returns a FuseSummary; raises FormatError/UsageError.

    time_offsets: per sensor, usec to add to its timestamps (instead of its header's), or
    "auto" (for one sensor, or as the whole argument for every sensor) to use the offset the
    people's motion gives. check_time (files only): estimate every offset first and warn where
    it disagrees with the one used by more than a frame. `stop()`, polled after each output
    frame (and by --follow's waits), ends the run early with a complete output
    (summary.interrupted). follow: read body stream JSONL files still being written, waiting up
    to follow_timeout_s for each next line (kinfuse.io.bodies_jsonl.BodiesJsonlReader).

    isolated: include, confirm (default) or drop. paper_exact (matcher paper): the paper's method
    as kinfuse.fuse.match_paper reads it: no flip repair, no facing check, isolated people
    included, the merge a plain confidence-weighted mean. lookahead_s (tracked): how long output
    frames wait for later evidence about a person's left/right labelling (kinfuse.fuse.lookahead;
    default LOOKAHEAD_USEC, 0 with follow: frames go out at once). sink_factory(sensor_to_world,
    joint_set), when given, makes a sink (kinfuse.io.sink: the bridges) that gets every frame
    written, after the writer. annotate: a hook adding per-body fields to the output (see
    open_writer)."""
    isolated = check_options(matcher, paper_exact, isolated, rate_hz, max_gap_ms, max_jump_s,
                             min_distance_mm, max_range_mm)
    if lookahead_s is not None and not 0 <= lookahead_s <= MAX_LOOKAHEAD_S:
        raise UsageError(f"--lookahead must be between 0 and {MAX_LOOKAHEAD_S:g} seconds, got "
                         f"{lookahead_s}")
    if not follow_timeout_s > 0:  # NaN fails this too; inf: wait as long as it takes
        raise UsageError(f"--follow-timeout must be a positive number of seconds (inf: no "
                         f"limit), got {follow_timeout_s}")
    if not streams:
        raise UsageError("no body streams given")
    ext_path = None
    if not isinstance(extrinsics, Extrinsics):
        ext_path = str(extrinsics)
        extrinsics = read_extrinsics(extrinsics)
    if area is not None:
        area = read_area(area) if isinstance(area, (str, Path)) else as_polygon(area)
    if time_offsets == "auto":
        time_offsets = {"*": "auto"}
    time_offsets = dict(time_offsets or {})
    for s, v in time_offsets.items():
        if not (v == "auto" or isinstance(v, (int, np.integer))):
            raise UsageError(f"--time-offset {s}={v!r}: expected whole microseconds or auto")
    summary = FuseSummary(output=str(output), matcher="paper-exact" if paper_exact else matcher)
    with contextlib.ExitStack() as stack:
        opened = _open_streams(streams, stack, dict(follow=follow, stop=stop,
                                                    follow_timeout_s=follow_timeout_s))
        sensors = [s.info.sensor for s in opened]
        seen = set()
        for s in opened:
            if s.info.sensor in seen:
                raise UsageError(f"{s.info.path}: sensor {s.info.sensor!r} is given twice")
            seen.add(s.info.sensor)
            if s.info.sensor not in extrinsics.sensor_to_world:
                raise UsageError(
                    f"{s.info.path}: sensor {s.info.sensor!r} is not in the extrinsics"
                    f"{' ' + ext_path if ext_path else ''} (it has {', '.join(extrinsics.sensors)})")
        unknown = sorted(set(time_offsets) - seen - {"*"})
        if unknown:
            raise UsageError(f"--time-offset names unknown sensor(s) {', '.join(unknown)} "
                             f"(streams have {', '.join(sensors)})")
        js = opened[0].info.joint_set
        for s in opened[1:]:
            if s.info.joint_set is not js:
                raise UsageError(f"{s.info.path}: joint set {s.info.joint_set.name} differs from "
                                f"{opened[0].info.path} ({js.name}); fuse streams of one joint set")
        if reference is not None and reference not in sensors:
            raise UsageError(f"reference sensor {reference!r} is not among {', '.join(sensors)}")
        offsets, sources = _time_offsets(opened, extrinsics, time_offsets,
                                         reference or sensors[0], follow, check_time, summary)
        timelines = [SensorTimeline(s, offsets[s.info.sensor], max_gap_usec=int(max_gap_ms * 1000),
                                    max_jump_usec=int(max_jump_s * 1e6))
                     for s in sources]
        fusion = build_fusion(extrinsics, sensors, js, matcher, isolated, weights, area,
                              min_distance_mm, max_range_mm, min_confident_joints,
                              matcher_options, paper_exact)
        wall = (find_wall_clock([s.info.path for s in opened], reference or sensors[0])
                if str(output).lower().endswith(".mcap") else None)
        writer = open_writer(output, js, sensors, extrinsics, fusion.header, with_inputs, wall,
                             annotate)
        try:  # from here on, any exception (a signal's too) abandons the output
            clock = Clock(timelines, sensors.index(reference) if reference else 0, rate_hz)
            ahead = None
            # A followed file is read as it grows: by default its frames go out at once.
            horizon = (0 if follow else LOOKAHEAD_USEC) if lookahead_s is None else round(
                lookahead_s * 1e6)
            if horizon > 0 and hasattr(fusion.matcher, "revisions"):
                ahead = RevisionBuffer(horizon, js.mirror)
                fusion.matcher.revisions = []
            position = None if follow or progress is None else read_position(opened)
            if position is not None:  # bytes of the inputs read / in all: done, total, time left
                report = progress

                def progress(_frames, _total, note, report=report):
                    report(*position(), note)
            J = js.n_joints
            instants = ((t, *_gather(t, timelines, fusion.poses, fusion.filt, J)) for t in clock)
            if sink_factory is not None:  # made at the first frame, in this process
                writer = SinkTee(writer, lambda: sink_factory(
                    {s: extrinsics.sensor_to_world[s] for s in sensors}, js))
            _run(instants, fusion, writer, summary, progress, with_inputs, stop, ahead)
            _finish(summary, timelines, opened, fusion.filt, sensors, fusion.matcher, clock)
            # (in the try: a commit cut short by a signal abandons the output)
            summary.warnings.extend(writer.commit() or ())  # an annotating writer's warnings
        except BaseException:
            writer.abandon()
            raise
    return summary


def read_position(opened):
    """A callable giving (bytes read, bytes in all) of the streams' files, or None when no
    stream has a file of known size (stdin): the progress display's done and total."""
    files = []
    for s in opened:
        f = getattr(s, "file", None)
        with contextlib.suppress(AttributeError, OSError, ValueError):
            if s.info.path != "-" and os.path.isfile(s.info.path):
                files.append((f.fileno(), os.path.getsize(s.info.path)))
    total = sum(size for _, size in files)
    if not total:
        return None

    def position() -> tuple[int, int]:
        done = 0
        for fd, size in files:
            with contextlib.suppress(OSError):
                done += min(os.lseek(fd, 0, os.SEEK_CUR), size)
        return done, total

    return position


def _time_offsets(opened, extrinsics, requested: dict, reference: str, follow: bool,
                  check: bool, summary: FuseSummary):
    """Each sensor's offset to use: --time-offset, else its header's; "auto" takes the estimate
    from the people's motion. Estimates (not with --follow: they read the streams' first
    seconds ahead) go into the summary, with a warning where the offset used is more than a
    frame away from one. Returns the offsets and the streams to fuse (the frames read ahead
    kept in them, kinfuse.fuse.offsets.Lookahead: every input is parsed once)."""
    every = requested.get("*")
    given = {s.info.sensor: s.info.time_offset_usec for s in opened}
    auto = set()
    for sensor in given:
        v = requested.get(sensor, every)
        if v == "auto":
            auto.add(sensor)
        elif v is not None:
            given[sensor] = int(v)
    auto.discard(reference)  # the reference's clock is the master clock
    if auto and follow:
        raise UsageError("--time-offset auto needs the streams' first seconds ahead of fusing "
                         "(not --follow): pass the offsets instead")
    if not (check or auto) or follow or len(given) < 2:
        for sensor, used in given.items():
            _log.info("%s: time offset %+.1f ms (%s; not checked against the people's motion)",
                      sensor, used / 1000, "--time-offset" if sensor in requested else "header")
        return given, opened
    sources = [Lookahead(s) for s in opened]
    estimates = measure_offsets(sources, extrinsics.sensor_to_world, given, reference)
    frame_usec = 1e6 / max(opened[0].info.rate_hz, 1.0)
    for sensor, est in estimates.items():
        used = given[sensor]
        if sensor in auto:
            if est.error_usec is None:
                summary.warnings.append(f"sensor {sensor}: --time-offset auto could not estimate "
                                        f"the offset ({est.reason}); kept {used} usec")
            else:
                used = est.estimated_usec
        elif est.error_usec is not None and abs(est.error_usec) > frame_usec:
            summary.warnings.append(
                f"sensor {sensor}: its people move as if its time offset were "
                f"{est.estimated_usec} usec, not {used} ({est.error_usec / 1000:+.0f} ms, more "
                f"than a frame; from {est.pairs} track pairs against {reference}): check the "
                f"offset, or pass --time-offset {sensor}={est.estimated_usec} or auto")
        given[sensor] = used
        summary.time_offsets[sensor] = dict(est.as_dict(), used_usec=used, auto=sensor in auto)
        _log.info("%s: time offset %+.1f ms (%s); the people's motion says %s", sensor,
                  used / 1000, "estimated" if sensor in auto and est.error_usec is not None
                  else "--time-offset" if sensor in requested else "header",
                  "nothing: it is the reference" if sensor == reference else
                  f"nothing ({est.reason})" if est.error_usec is None else
                  f"{est.estimated_usec / 1000:+.1f} ms ({est.pairs} track pairs, contrast "
                  f"{est.contrast_mm:.0f} mm)")
    return given, sources


def _gather(t: int, timelines, poses: RigPoses, filt: BodyFilter, J: int):
    """Every sensor's bodies at t, in the world, filtered; and the frames they came from."""
    frames = []
    for k, tl in enumerate(timelines):
        f = tl.at(t)
        if f is not None and f.n_bodies:
            frames.append((k, f))
    return observe(frames, poses, filt, J)


def observe(frames: list[tuple[int, BodyFrame]], poses: RigPoses, filt: BodyFilter, J: int):
    """(sensor index, frame with bodies) of one instant -> the bodies in the world, filtered
    (Observations), and the frames."""
    if not frames:
        return Observations.empty(J), frames
    if len(frames) == 1:
        k, f = frames[0]
        sensor = poses.labels(k, f.n_bodies)
        ids, conf, pos, quat = f.ids, f.confidence.copy(), f.positions_mm, f.quat_wxyz
    else:  # every body of the instant in one stack: the world transform is one call
        sensor = np.concatenate([poses.labels(k, f.n_bodies) for k, f in frames])
        ids = np.concatenate([f.ids for _, f in frames])
        conf = np.concatenate([f.confidence for _, f in frames])
        pos = np.concatenate([f.positions_mm for _, f in frames])
        quat = np.concatenate([f.quat_wxyz for _, f in frames])
    pelvis_mm = pos[:, filt.pelvis]
    world, quat = poses.stacked_to_world(sensor, pos, quat)
    keep = filt.keep(sensor, None, world, conf, pelvis_mm)
    if keep is not None:
        sensor, ids, world, quat, conf = sensor[keep], ids[keep], world[keep], quat[keep], conf[keep]
    obs = Observations(sensor, ids, world, quat, conf, np.zeros(len(sensor), bool))
    return obs, frames


def _inputs(t: int, obs: Observations, frames, sensors) -> dict[str, BodyFrame]:
    """Per sensor, its bodies of this instant in the world (copies, before flip repair)."""
    out = {}
    for k, f in frames:
        m = obs.sensor == k
        out[sensors[k]] = BodyFrame(t, f.frame_id, obs.body_id[m], obs.positions_mm[m],
                                    obs.quat_wxyz[m], obs.confidence[m])
    return out


def fuse_instant(t: int, obs: Observations, matcher, flipper: FlipDetector | None,
                 merger: Merger):
    """One instant's bodies (in the world, filtered) -> the matcher's groups and their merged
    positions (P, J, 3), orientations (P, J, 4) and confidences (P, J) (None without groups),
    flips repaired in obs first (unless flipper is None); the matcher then takes the merged
    skeletons in."""
    groups = matcher.step(t, obs)
    pos = quat = conf = None
    if groups:
        members = member_matrix(groups)
        ref, has_ref = matcher.references(t, groups)
        if flipper is not None:
            flipped = matcher.flips(obs, members, ref, has_ref, flipper)
            if flipped.any():
                flipper.relabel(obs, members[flipped])
        pos, quat, conf = merger.merge(obs, members, ref, has_ref)
    matcher.update(t, groups, obs, pos, conf)
    return groups, pos, quat, conf


def _run(instants, fusion: Fusion, writer, summary, progress, with_inputs, stop=None,
         ahead: RevisionBuffer | None = None):
    """Fuse every instant (t, observations, frames) into writer; with `ahead`, frames wait
    there for the matcher's revisions (kinfuse.fuse.lookahead) before they are written."""
    ids_seen: set[int] = set()
    used = np.zeros(len(fusion.sensors), np.int64)
    for t, obs, frames in instants:
        frame, inputs = fuse_observed(t, obs, frames, fusion, summary, ids_seen, used,
                                      with_inputs)
        if ahead is None:
            writer.write(frame, inputs)
        else:
            revisions = fusion.matcher.revisions
            if revisions:
                ahead.revise(revisions)
                revisions.clear()
            for f, i in ahead.push(frame, inputs):
                writer.write(f, i)
        if progress is not None and summary.frames % 30 == 0:
            n = frame.n_people
            progress(summary.frames, None,
                     f"{summary.frames} frames, {n} {'person' if n == 1 else 'people'}")
        if stop is not None and stop():
            summary.interrupted = True
            break
    if ahead is not None:
        for f, i in ahead.drain():
            writer.write(f, i)
        summary.revised_person_frames = ahead.revised_person_frames
        summary.relabelled_bodies += ahead.relabelled_delta
    summary.people = len(ids_seen)
    for k, s in enumerate(fusion.sensors):
        summary.sensors.setdefault(s, {})["bodies_used"] = int(used[k])


def fuse_observed(t: int, obs: Observations, frames, fusion: Fusion, summary: FuseSummary,
                  ids_seen: set, used: np.ndarray, with_inputs: bool = False):
    """One instant's observations -> its FusedFrame (and, with_inputs, every sensor's bodies in
    the world), counted into summary, ids_seen and used (bodies per sensor)."""
    inputs = _inputs(t, obs, frames, fusion.sensors) if with_inputs else None
    groups, pos, quat, conf = fuse_instant(t, obs, fusion.matcher, fusion.flipper, fusion.merger)
    if obs.n:
        used += np.bincount(obs.sensor, minlength=len(used))
    if _log.isEnabledFor(logging.DEBUG):
        _log_flips(t, obs, fusion)
    out = [i for i, g in enumerate(groups) if g.output]
    if out:
        frame = _fused_frame(t, groups, out, obs, pos, quat, conf, fusion.sensors)
        ids_seen.update(frame.ids.tolist())
        summary.person_frames += len(out)
        summary.multi_source_person_frames += len(out) - np.count_nonzero(frame.isolated)
        summary.relabelled_bodies += np.count_nonzero(frame.relabelled)
    else:
        frame = empty_frame(t, fusion.joint_set.n_joints)
    summary.frames += 1
    if summary.first_usec is None:
        summary.first_usec = t
    summary.last_usec = t
    return frame, inputs


def _log_flips(t: int, obs: Observations, fusion: Fusion) -> None:
    """-v: one line when the flip repair starts swapping a body's left and right, and one when
    that body's labels are taken as reported again (not a line per frame)."""
    keys = list(zip(obs.sensor.tolist(), obs.body_id.tolist(), strict=True))
    now = {k for k, r in zip(keys, obs.relabelled.tolist(), strict=True) if r}
    for k, b in sorted(now - fusion.swapped):
        _log.debug("%.2f s: %s body %d: left and right swapped (flip repaired)", t / 1e6,
                   fusion.sensors[k], b)
    for k, b in sorted((fusion.swapped - now) & set(keys)):
        _log.debug("%.2f s: %s body %d: left and right as reported again", t / 1e6,
                   fusion.sensors[k], b)
    fusion.swapped = now | (fusion.swapped - set(keys))


def empty_frame(t: int, J: int) -> FusedFrame:
    return FusedFrame(t, np.zeros(0, np.int64), np.zeros((0, J, 3)), np.zeros((0, J, 4)),
                      np.zeros((0, J), np.uint8), [], np.zeros(0, bool), np.zeros(0, bool))


def _fused_frame(t: int, groups, out: list[int], obs: Observations, pos, quat, conf,
                 sensors) -> FusedFrame:
    """The output frame of groups[out] (merged skeletons pos, quat, conf over all groups)."""
    names = [sensors[k] for k in obs.sensor.tolist()]
    body_of = obs.body_id.tolist()
    relabelled = obs.relabelled.tolist()
    chosen = [groups[i] for i in out]
    sources = [[(names[n], body_of[n], relabelled[n]) for n in g.members] for g in chosen]
    flags = np.array([(len(g.members) == 1, any(relabelled[n] for n in g.members))
                      for g in chosen], bool).reshape(-1, 2)
    if len(out) < len(groups):
        pos, quat, conf = pos[out], quat[out], conf[out]
    return FusedFrame(t, np.array([g.id for g in chosen], np.int64), pos, quat, conf, sources,
                      flags[:, 0], flags[:, 1])


def _finish(summary: FuseSummary, timelines, opened, filt, sensors, m, clock: Clock):
    end = max((tl.last_usec for tl in timelines if tl.last_usec is not None), default=None)
    summary.held_bodies = getattr(m, "held", 0)
    summary.revived = getattr(m, "revived", 0)
    if clock.skipped_gaps:
        summary.warnings.append(f"the output skips {clock.skipped_gaps} stretches of more than "
                                f"{clock.max_jump_usec / 1e6:g} s without any frame")
    if clock.reference_ended_usec is not None:
        summary.warnings.append(
            f"reference sensor {clock.reference.sensor} ended at "
            f"{clock.reference_ended_usec / 1e6:.2f} s; the output went on at its frame rate")
    for k, (tl, stream, s) in enumerate(zip(timelines, opened, sensors, strict=True)):
        info = summary.sensors.setdefault(s, {"bodies_used": 0})
        info.update(path=stream.info.path, frames=tl.frames, interpolated=tl.interpolated,
                    out_of_order=tl.out_of_order, duplicates=tl.duplicates,
                    first_usec=tl.first_usec, last_usec=tl.last_usec,
                    dropped=filt.counts(k))
        where = f"{stream.info.path} (sensor {s})"
        if tl.out_of_order:
            summary.warnings.append(f"{where}: dropped {tl.out_of_order} frames whose timestamp "
                                    "went backwards")
        if tl.jumped:
            summary.warnings.append(f"{where}: dropped {tl.jumped} frames more than "
                                    f"{tl.max_jump_usec / 1e6:g} s after the frame before them "
                                    "(a clock jump or corrupt timestamps; see --max-jump)")
        if tl.duplicates:
            summary.warnings.append(f"{where}: dropped {tl.duplicates} frames with a duplicated "
                                    "timestamp")
        if tl.frames == 0:
            summary.warnings.append(f"{where}: no frames")
        elif end is not None and end - tl.last_usec > EARLY_STOP_USEC:
            summary.warnings.append(
                f"{where}: stream stops {(end - tl.last_usec) / 1e6:.1f} s before the others")
        summary.warnings.extend(stream.warnings)
    if summary.frames == 0:
        summary.warnings.append("no output frames: the streams hold no frames")
