"""`kinfuse calibrate` quality bars on simulated sessions with ground truth, and its speed.

Errors are of each sensor's pose relative to the reference (rotation deg, translation mm), the
worst sensor of a session, median over seeds. Scenes are the simulator's (kinfuse.record.sim):
walk (one person walking, 2 sensors ~90 deg apart), paper (the paper's set-up with boxes in line),
room4 (4 sensors in the corners of a room). Timings include reading the files: JSONL body streams
for skeleton, MKV recordings written by the session writer for planes. The paper's ICP beside
planes: bench_icp.py.

`make bench` (quick): seed 1; the depth scenes at 1 depth frame/s for 20 s (paper's is the one
bench_icp uses, made once per run), the walk for the skeleton figures and the 40-s JSONL timing
made once, and the planes-from-MKV timing on the quick paper session written to files (the full
run records 40 s at 2 frames/s, the size of its target). The sizes are in benchmarks/run.py.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.run import quick_size, simulated
from kinfuse.calibrate import calibrate
from kinfuse.calibrate.bodies import SensorBodies
from kinfuse.calibrate.sources import SensorInput
from kinfuse.camera import CameraCalibration
from kinfuse.geometry import invert_transform, transform_error
from tests.support import ArrayDepthSource, relative_to_reference


def _inputs(sim, depth: bool) -> list[SensorInput]:
    out = []
    for s in sim.sensors:
        bodies = SensorBodies.from_frames(s.id, s.joint_set, sim.bodies(s.id))
        inp = SensorInput(s.id, bodies)
        if depth:
            cal = CameraCalibration.from_json(s.calibration_json, depth_mode=s.depth_mode)
            caps = [c for c in sim.captures if c.sensor == s.id]
            imu = np.concatenate([c.imu for c in caps[:30] if c.imu is not None])
            g = -cal.accel_to_depth_vector(imu[:, 1:4].mean(axis=0))
            frames = [(c.timestamp_usec, c.depth) for c in caps if c.depth is not None]
            inp.depth = ArrayDepthSource(s.id, frames, cal.depth, g / np.linalg.norm(g))
        out.append(inp)
    return out


def _errors(result, truth) -> tuple[float, float]:
    """Worst (rotation deg, translation mm) over the non-reference sensors."""
    ref = result.reference
    errs = [transform_error(relative_to_reference(result, s),
                            invert_transform(truth.pose(ref)) @ truth.pose(s))
            for s in result.sensors if s != ref]
    return max(e[0] for e in errs), max(e[1] for e in errs)


def _row(name, value, unit, target=None, ok=None, note=None, digits=3):
    row = {"name": name, "value": round(float(value), digits), "unit": unit}
    if target is not None:
        row["target"] = target
        row["ok"] = bool(ok)
    if note:
        row["note"] = note
    return row


def _median_errors(runs):
    return float(np.median([r[0] for r in runs])), float(np.median([r[1] for r in runs]))


def _skeleton_floor(sim) -> tuple[float, float]:
    """What the tracker's per-body bias alone costs the skeleton translation on one walk:
    (the median 3-D error its model implies, the error this walk's bias gave to an estimate
    with the true rotation). The simulator's bias is an Ornstein-Uhlenbeck process per body
    track and sensor (TrackingModel.body_bias_mm per axis, body_bias_tau_s); the pair's error
    is the difference of the two sensors' time-averaged biases, whatever the estimator: the
    mean of an OU record of duration D keeps 2 tau / D (1 - tau / D (1 - exp(-D / tau))) of its
    variance (the best linear unbiased weighting gains ~4 % here)."""
    from kinfuse.calibrate.associate import associate
    from kinfuse.calibrate.fit import centre_joints, fit_rigid, resolve_flips
    from kinfuse.calibrate.skeleton import _ou_mean_factor, _track_segments

    m = sim.backend.tracking
    inputs = {i.sensor: i for i in _inputs(sim, depth=False)}
    dst, src = sim.sensor_ids[0], sim.sensor_ids[1]
    corr = associate(inputs[src].bodies, inputs[dst].bodies)
    seg = _track_segments(corr, corr.n_frames)
    seg = np.zeros(corr.n_frames, int) if seg is None else seg
    n, var = [], []
    for g in np.unique(seg):
        t = corr.t_usec[seg == g]
        n.append((seg == g).sum())
        var.append(_ou_mean_factor(np.array((t.max() - t.min()) / 1e6), m.body_bias_tau_s))
    n = np.array(n, float)
    per_axis = np.sqrt(2 * m.body_bias_mm**2 * float((n**2 * np.array(var)).sum()) / n.sum() ** 2)
    truth = invert_transform(sim.extrinsics.pose(dst)) @ sim.extrinsics.pose(src)
    # the estimator's own frames and joints (flips relabelled, outliers trimmed)
    js = inputs[dst].bodies.joint_set
    w0 = corr.joint_weights() * 0.5
    c = centre_joints(js)
    T0, _ = fit_rigid(corr.src_mm[:, c], corr.dst_mm[:, c], w0[:, c])
    src_mm, w1, _ = resolve_flips(T0, corr.src_mm, corr.dst_mm, w0, js.mirror)
    _, inl = fit_rigid(src_mm, corr.dst_mm, w1, iterations=10, joint_weights=True,
                       centre_frames=True)
    w = inl.astype(float)
    R = truth[:3, :3]
    W = w.sum(axis=1)
    ok = W > 0
    cs = (w[..., None] * src_mm).sum(1)[ok] / W[ok, None]
    cd = (w[..., None] * corr.dst_mm).sum(1)[ok] / W[ok, None]
    t = (W[ok, None] * (cd - cs @ R.T)).sum(0) / W[ok].sum()
    return float(1.538 * per_axis), float(np.linalg.norm(t - truth[:3, 3]))  # chi(3) median


def _plain_kabsch(inputs, sim) -> tuple[float, float]:
    """One Kabsch over every joint both sensors report at MEDIUM or better at common instants
    (the association's frames; no flip repair, weights or trimming): the baseline of issue 9."""
    from kinfuse.calibrate.associate import associate
    from kinfuse.geometry import kabsch

    b = {i.sensor: i.bodies for i in inputs}
    dst, src = sim.sensor_ids[0], sim.sensor_ids[1]
    corr = associate(b[src], b[dst])
    w = corr.joint_weights() > 0
    truth = invert_transform(sim.extrinsics.pose(dst)) @ sim.extrinsics.pose(src)
    return transform_error(kabsch(corr.src_mm[w], corr.dst_mm[w]), truth)


def _uses_the_covisible_person(result, sim) -> bool:
    """Whether the reference sensor's tracks the calibration used are the exerciser (the one
    both sensors see) rather than exercise2's bystander (the scene's last person), whom only
    sensor0 sees."""
    from kinfuse.calibrate.bodies import SensorBodies
    from tests.support import truth_in_sensor

    ref = result.reference
    used = {p[1] for row in result.pairs for p in row.get("body_pairs", [])}
    b = SensorBodies.from_frames(ref, sim.sensors[0].joint_set, sim.bodies(ref))
    mid = len(sim.truth) // 2
    ids, joints = truth_in_sensor(sim, ref, mid)
    pel = b.joint_set.pelvis_index
    ok = []
    for i in used:
        rows = b.track(int(i))
        p = np.median(b.positions_mm[rows][:, pel], axis=0)
        nearest = ids[int(np.argmin(np.linalg.norm(joints[:, pel] - p, axis=1)))]
        ok.append(int(nearest) != int(ids[-1]))
    return bool(ok) and all(ok)


def _skeleton_scenes(seeds, quick: bool) -> list[dict]:
    """skeleton, skeleton-average and plain Kabsch on exercise, standing, exercise2 and walk
    (issue 9's done-when), and the clock-offset scene refused with its offset named."""
    from kinfuse.errors import CalibrationError
    from kinfuse.record.sim.simulate import simulate

    scenes = {"exercise": 20.0, "standing": 10.0, "exercise2": 15.0,
              "walk": quick_size("bench_calibrate", "walk_seconds", 40.0)}
    rows = []
    for scene, short in scenes.items():
        runs = {"skeleton": [], "skeleton-average": [], "kabsch": []}
        refused, covisible, times = [], [], []
        for seed in seeds:
            sim = (simulated(scene, seed=seed, depth=False, seconds=short) if quick
                   else simulate(scene, seed=seed, depth=False))
            inputs = _inputs(sim, depth=False)
            for method in ("skeleton", "skeleton-average"):
                t0 = time.perf_counter()
                try:
                    res = calibrate(inputs, method=method, world="sensor")
                except CalibrationError as e:
                    refused.append(f"{method} seed {seed}: {e}")
                    continue
                if method == "skeleton":
                    times.append(time.perf_counter() - t0)
                    if scene == "exercise2":
                        covisible.append(_uses_the_covisible_person(res, sim))
                runs[method].append(_errors(res, sim.extrinsics))
            runs["kabsch"].append(_plain_kabsch(inputs, sim))
            del sim, inputs
        per = {m: [(round(a, 3), round(b, 1)) for a, b in r] for m, r in runs.items()}
        length = f"{short:.0f} s" if quick else "full length"
        note = (f"{scene} ({length}), per seed (deg, mm): "
                + "; ".join(f"{m} {v}" for m, v in per.items())
                + (f"; refused: {refused}" if refused else "")
                + (f"; skeleton {np.median(times):.2f} s per calibration" if times else ""))
        r_s, t_s = _median_errors(runs["skeleton"]) if runs["skeleton"] else (np.nan, np.nan)
        r_k, t_k = _median_errors(runs["kabsch"])
        in_place = scene in ("exercise", "standing")
        rows.append(_row(f"skeleton, {scene}: rotation error", r_s, "deg",
                         "<= 0.5" if in_place else None, r_s <= 0.5, note=note))
        rows.append(_row(f"skeleton, {scene}: translation error", t_s, "mm",
                         "<= plain Kabsch" if in_place else None, t_s <= t_k, digits=1))
        rows.append(_row(f"plain Kabsch, {scene}: rotation error", r_k, "deg"))
        rows.append(_row(f"plain Kabsch, {scene}: translation error", t_k, "mm", digits=1))
        if runs["skeleton-average"]:
            r_a, t_a = _median_errors(runs["skeleton-average"])
            ratio = max(r_a / max(r_s, 0.05), t_a / max(t_s, 1.0))
            rows.append(_row(f"skeleton-average, {scene}: rotation error", r_a, "deg"))
            rows.append(_row(f"skeleton-average, {scene}: translation error", t_a, "mm",
                             digits=1))
            rows.append(_row(f"skeleton-average / skeleton, {scene}: worse of the two ratios",
                             ratio, "x", "<= 2 (or refused)" if in_place else None,
                             ratio <= 2, digits=2))
        if covisible:
            rows.append(_row("skeleton, exercise2: calibrated on the co-visible person",
                             float(np.mean(covisible)), "fraction of seeds", "1", all(covisible),
                             digits=2))
    # the clock-offset scene: refused, the offset named
    offset = 1_000_000
    named = []
    for seed in seeds:
        sim = simulate("exercise", seed=seed, depth=False, seconds=12.0 if quick else None,
                       clock_offsets={"sensor1": offset})
        try:
            calibrate(_inputs(sim, depth=False), method="skeleton", world="sensor")
            named.append((np.nan, "not refused"))
        except CalibrationError as e:
            msg = str(e)
            got = np.nan
            if "apart" in msg:
                got = float(msg.split("look ")[1].split(" s apart")[0])
            named.append((got, msg))
    got = float(np.median([g for g, _ in named]))
    rows.append(_row("skeleton, exercise with sensor1's clock 1.00 s off: offset named", got, "s",
                     "1.00 +- 0.02", abs(got - 1.0) <= 0.02, digits=3,
                     note=f"clock offset 1 s: {named[0][1]}"))
    return rows


class _Replay:
    """A finished simulation as a record backend, so that the session writer puts it in files
    without simulating it again."""

    name = "sim"

    def __init__(self, sim):
        self.sim, self.sensors = sim, list(sim.sensors)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def captures(self, stop):
        yield from self.sim.captures

    def session_info(self) -> dict:
        return dict(self.sim.info)

    def finish(self, session_dir) -> dict:
        return {}


def _depth_options(quick: bool, seconds: float, depth_fps: float = 2.0) -> dict:
    """simulate()'s options of a depth scene: the quick run's size from benchmarks/run.py."""
    if quick:
        seconds = quick_size("bench_calibrate", "depth_seconds", 20.0)
        depth_fps = quick_size("bench_calibrate", "depth_fps", 1.0)
    return {"seconds": seconds, "depth": True, "depth_fps": depth_fps}


def _size(quick: bool, seconds: float) -> str:
    o = _depth_options(quick, seconds)
    return f"{o['seconds']:.0f} s at {o['depth_fps']:g} depth frame/s"


def run(quick: bool = False) -> list[dict]:
    from kinfuse.record.sim.simulate import simulate

    if quick:  # made once per run: bench_icp and the timing below use the same ones
        simulate = simulated  # noqa: F811
    seeds = [1] if quick else [1, 2, 3]
    rows = []

    # 1. skeleton, skeleton-average and plain Kabsch on the exercise rig (issue 9) and a walk
    rows += _skeleton_scenes(seeds, quick)
    if not quick:
        walk_sim = simulate("walk", seed=seeds[0], depth=False)
        floor = _skeleton_floor(walk_sim)
        del walk_sim
        rows.append(_row(
            "skeleton, walk: translation floor of the tracker's body bias (median)",
            floor[0], "mm", digits=1,
            note="skeleton walk: the simulated tracker's per-body bias (20 mm per axis, OU 4 s) "
                 f"implies a median error of {floor[0]:.1f} mm; with the true rotation this "
                 f"walk's bias alone gives {floor[1]:.1f} mm"))

    # 2. planes on the paper's set-up, and skeleton on the same data (icp beside planes:
    # bench_icp.py)
    icp, skel_p = [], []
    for seed in seeds:
        sim = simulate("paper", seed=seed, **_depth_options(quick, 30.0))
        inputs = _inputs(sim, depth=True)
        icp.append(_errors(calibrate(inputs, method="planes", world="sensor"), sim.extrinsics))
        skel_p.append(_errors(calibrate(inputs, method="skeleton", world="sensor"),
                              sim.extrinsics))
    (r, t), (rs, ts) = _median_errors(icp), _median_errors(skel_p)
    rows += [
        _row("planes, paper set-up: rotation error", r, "deg", "<= 0.3", r <= 0.3,
             note=f"planes ({_size(quick, 30.0)}) per seed (deg, mm): {[(round(a, 3), round(b, 1)) for a, b in icp]}; "
                  f"skeleton on the same: {[(round(a, 3), round(b, 1)) for a, b in skel_p]}"),
        _row("planes, paper set-up: translation error", t, "mm", "<= 5", t <= 5, digits=1),
        _row("skeleton, paper set-up: rotation error", rs, "deg"),
        _row("skeleton, paper set-up: translation error", ts, "mm", digits=1),
    ]

    # 3. poor overlap: planes on the walk scene (no calibration objects) must not be worse
    sim = simulate("walk", seed=1, **_depth_options(quick, 30.0))
    inputs = _inputs(sim, depth=True)
    ri, ti = _errors(calibrate(inputs, method="planes", world="sensor"), sim.extrinsics)
    rs, ts = _errors(calibrate(inputs, method="skeleton", world="sensor"), sim.extrinsics)
    rows += [
        _row("planes vs skeleton, walk (poor overlap): rotation error planes - skeleton", ri - rs,
             "deg",
             "<= 0.05", ri - rs <= 0.05,
             note=f"walk with depth ({_size(quick, 30.0)}): planes {ri:.3f} deg / {ti:.1f} mm, skeleton {rs:.3f} deg / "
                  f"{ts:.1f} mm"),
        _row("planes vs skeleton, walk (poor overlap): translation error planes - skeleton",
             ti - ts,
             "mm", "<= 2", ti - ts <= 2, digits=1),
    ]

    # 4. four sensors around a room
    sim = simulate("room4", seed=1, **_depth_options(quick, 30.0))
    inputs = _inputs(sim, depth=True)
    for method in ("planes", "skeleton"):
        res = calibrate(inputs, method=method, world="sensor")
        r, t = _errors(res, sim.extrinsics)
        loop = max((e["rot_deg"] for e in res.loop_closure), default=0.0)
        rows += [
            _row(f"room4 ({method}): worst rotation error", r, "deg", "<= 0.5", r <= 0.5,
                 note=f"room4 {method} ({_size(quick, 30.0)}): worst {r:.3f} deg / {t:.1f} mm; loop closure worst "
                      f"{loop:.3f} deg"),
            _row(f"room4 ({method}): worst translation error", t, "mm", "<= 10", t <= 10,
                 digits=1),
        ]

    # 5. speed, from files: skeleton 2 x 40 s of JSONL; planes including MKV decode
    from kinfuse.record.session import record_session
    from kinfuse.record.sim.backend import SimBackend

    with tempfile.TemporaryDirectory() as tmp:
        sess = Path(tmp) / "walk"
        record_session(_Replay(simulated("walk", seed=1, depth=False, seconds=40.0)) if quick
                       else SimBackend("walk", seed=1, seconds=40.0, depth=False), sess)
        paths = sorted(str(p) for p in sess.glob("*.bodies.jsonl"))
        times = []
        for _ in range(1 if quick else 3):
            t0 = time.perf_counter()
            calibrate(paths, method="skeleton")
            times.append(time.perf_counter() - t0)
        dt = float(np.median(times))
        rows.append(_row("skeleton, 2 sensors x 40 s from JSONL: time", dt, "s", "< 5", dt < 5,
                         digits=2))
        sess = Path(tmp) / "paper"
        opts = _depth_options(quick, 40.0)
        record_session(_Replay(simulated("paper", seed=1, **opts)) if quick
                       else SimBackend("paper", seed=1, **opts), sess)
        paths = sorted(str(p) for p in sess.glob("*.bodies.jsonl")) + \
            sorted(str(p) for p in sess.glob("*.mkv"))
        t0 = time.perf_counter()
        res = calibrate(paths, method="planes")
        dt = time.perf_counter() - t0
        size = f"{opts['seconds']:.0f} s" + ("" if opts["depth_fps"] == 2.0
                                           else f" at {opts['depth_fps']:g} depth frame/s")
        note = f"planes from MKV: {res.pairs[0]['method']} " \
               f"{res.pairs[0].get('icp_reason') or 'accepted'}"
        if quick:  # the target is for 40 s at 2 depth frames/s: the full run's
            rows.append(_row(f"planes, 2 sensors x {size} incl. MKV decode: time", dt, "s",
                             note=note + "; the target (< 20 s for 40 s at 2 depth frames/s) "
                             "is the full run's", digits=2))
        else:
            rows.append(_row(f"planes, 2 sensors x {size} incl. MKV decode: time", dt, "s",
                             "< 20", dt < 20, note=note, digits=2))
    return rows
