"""The two depth refinements side by side: `--method icp` (the paper's ICP on clouds cropped
around the reference person) and `--method planes` (floor + matched planar faces + people seen
at once), from the same skeleton start, against the simulator's truth; and which of them
`--method auto` should be (the reasons go to RESULTS.md as notes).

Scenes (kinfuse.record.sim): paper (the paper's set-up, boxes in line near the person) and
exercise (the rig of issue 9's real recordings: one person exercising in place, furniture that
is not all planar, and the simulator's time-of-flight depth model where it has one: multipath,
mixed flying pixels); the full run adds walk (one person walking, one box: poor overlap) and
standing. One seed, 20 s at 1 depth frame/s each. Errors are of the non-reference sensor's
pose relative to the reference (worst sensor). On paper, also the ICP objective (fitness, inlier
RMSE of its own clouds) at the true pose and at ICP's result: a result that scores better than
the truth means the objective itself is biased, which no further iteration fixes.
"""

from __future__ import annotations

import time

from benchmarks.bench_calibrate import _errors, _inputs, _row
from kinfuse.calibrate import calibrate

METHODS = ("skeleton", "icp", "planes")
QUICK_SCENES = ("paper", "exercise")
FULL_SCENES = ("paper", "exercise", "walk", "standing")


def _objective(sim) -> dict:
    """ICP's own fitness / inlier RMSE on the pair's clouds at the truth and at its result."""
    from kinfuse.calibrate import api, icp
    from kinfuse.calibrate.associate import associate
    from kinfuse.calibrate.skeleton import estimate_skeleton
    from kinfuse.geometry import invert_transform

    sin = {i.sensor: i for i in _inputs(sim, depth=True)}
    dst, src = sim.sensor_ids[0], sim.sensor_ids[1]
    corr = associate(sin[src].bodies, sin[dst].bodies)
    est = estimate_skeleton(corr, sin[dst].bodies.joint_set)
    clouds = api._load_clouds(sin, {(src, dst): corr}, lambda *a, **k: None)
    res = icp.refine_icp(clouds[src], clouds[dst], est.T)
    sp, dp, *_ = icp.pair_clouds(clouds[src], clouds[dst])
    truth = invert_transform(sim.extrinsics.pose(dst)) @ sim.extrinsics.pose(src)
    return {"truth": icp.evaluate(sp, dp, truth), "result": icp.evaluate(sp, dp, res.T_icp)}


def run(quick: bool = False) -> list[dict]:
    from benchmarks.run import simulated

    rows, table = [], {}
    for scene in QUICK_SCENES if quick else FULL_SCENES:
        # made once per run: bench_calibrate's quick paper scene is this one
        sim = simulated(scene, seed=1, seconds=20.0, depth=True, depth_fps=1.0)
        inputs = _inputs(sim, depth=True)
        for method in METHODS:
            t0 = time.perf_counter()
            res = calibrate(inputs, method=method, world="sensor")
            dt = time.perf_counter() - t0
            rot, trans = _errors(res, sim.extrinsics)
            table[(scene, method)] = (rot, trans, dt)
            kept = [p.get("icp_reason") for p in res.pairs if p.get("icp_reason")]
            rows += [
                _row(f"{scene}, {method}: rotation error", rot, "deg",
                     note=f"{scene} {method}: {rot:.3f} deg / {trans:.1f} mm in {dt:.1f} s"
                          + (f"; kept the skeleton result: {kept[0]}" if kept else "")),
                _row(f"{scene}, {method}: translation error", trans, "mm", digits=1),
                _row(f"{scene}, {method}: time", dt, "s", digits=2),
            ]
        if scene == "paper":
            obj = _objective(sim)
            (ft, rt), (fr, rr) = obj["truth"], obj["result"]
            rows.append(_row("paper, icp objective: inlier RMSE at its result - at the truth",
                             rr - rt, "mm", digits=2,
                             note=f"paper icp objective (fitness, inlier RMSE mm): at the truth "
                                  f"{ft:.3f}, {rt:.2f}; at ICP's result {fr:.3f}, {rr:.2f}"))
    rows.append(_choice(table))
    return rows


def _choice(table) -> dict:
    """Which refinement `auto` uses: the one no worse in rotation and translation on every
    scene measured here (ties to planes, the faster); the note says what the figures showed."""
    scenes = sorted({s for s, _ in table})
    better = {m: all(table[(s, m)][0] <= table[(s, o)][0] + 0.01
                     and table[(s, m)][1] <= table[(s, o)][1] + 1.0 for s in scenes)
              for m, o in (("icp", "planes"), ("planes", "icp"))}
    pick = "icp" if better["icp"] and not better["planes"] else "planes"
    figures = "; ".join(f"{s}: icp {table[(s, 'icp')][0]:.3f} deg / {table[(s, 'icp')][1]:.1f} mm"
                        f", planes {table[(s, 'planes')][0]:.3f} deg / "
                        f"{table[(s, 'planes')][1]:.1f} mm" for s in scenes)
    from kinfuse.calibrate.api import AUTO_DEPTH_METHOD

    return _row("auto with depth: the refinement these figures pick (1 icp, 0 planes)",
                1.0 if pick == "icp" else 0.0, "",
                f"{int(AUTO_DEPTH_METHOD == 'icp')} (api.AUTO_DEPTH_METHOD)",
                pick == AUTO_DEPTH_METHOD, digits=0,
                note=f"auto: {pick} is no worse on every scene ({figures}); "
                     f"kinfuse.calibrate.api.AUTO_DEPTH_METHOD is {AUTO_DEPTH_METHOD}")
