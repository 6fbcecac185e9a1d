"""The two depth refinements side by side: `--method icp` (the paper's ICP on clouds cropped
around the reference person) and `--method planes` (floor + matched planar faces + people seen
at once), from the same skeleton start, against the simulator's truth; and which of them
`--method auto` should be (the reasons go to RESULTS.md as notes).

Scenes (kinfuse.record.sim): paper (the paper's set-up, boxes in line near the person), walk
(one person walking, a single box, poor overlap), and, when the simulator has them, the
depth-realism scenes (multipath, flying pixels, non-planar objects). One seed each: ~90 s.
Errors are of the non-reference sensor's pose relative to the reference (worst sensor).
"""

from __future__ import annotations

import time

from benchmarks.bench_calibrate import _errors, _inputs, _row
from kinfuse.calibrate import calibrate

METHODS = ("skeleton", "icp", "planes")
SCENES = ("paper", "walk")


def _scenes(quick: bool) -> list[str]:
    from kinfuse.record.sim import SCENES as KNOWN

    # depth-realism scenes of the simulator, when present (names containing "tof")
    extra = [s for s in KNOWN if "tof" in s]
    return list(SCENES) + (extra[:1] if quick else extra)


def run(quick: bool = False) -> list[dict]:
    from kinfuse.record.sim.simulate import simulate

    rows, table = [], {}
    for scene in _scenes(quick):
        sim = simulate(scene, seed=1, seconds=20.0, depth=True, depth_fps=2.0)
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
