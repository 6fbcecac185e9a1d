"""Interactive surfaces (issue 23): pointing, looking, touching and distance accuracy on the
simulated display scene (kinfuse.record.sim.display), and what --surfaces costs a fuse.

Scored as the issue defines:
- a held pointing frame is one from the 7th frame (200 ms) of a hold on; there the reported px
  on the right surface is compared with the true skeleton's eye-fingertip hit (mm on the
  surface): median <= 50, p90 <= 120; recall (held frames with a px on the right surface)
  >= 0.95; the reported hand is the pointing hand in >= 98 % of them;
- false pointing / false touch: on frames at least 10 frames (1/3 s) away from any arm movement
  into or out of a point or a touch (raising, lowering: the script knows them) where the truth
  is not pointing / not touching; walking, waving, scratching the head and hands on hips are
  all in them: <= 2 % and <= 1 %;
- looking: frames where the person does not walk and the true head ray (eyes' midpoint along
  ears' midpoint -> nose) meets the display: right surface >= 85 %, median <= 300 mm;
- distance: pelvis to the display's plane, median error <= 30 mm;
- touch, from the 4th frame of a touch on: recall >= 0.9, median <= 40 mm from the touched point;
- baseline: a plain per-frame eye-fingertip ray (eyes' midpoint through HANDTIP of the fused
  skeleton, the true pointing hand, no detection, no filtering) on the same held frames;
- latency: the lag of the live (1-euro) hit behind the unfiltered one, in frames, where the
  lag minimises their mean distance (pointing hits; looking hits);
- cost: fuse wall time with --surfaces (and --events) over without, median of repeated runs.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

from tests.support import write_body_streams

SCENE = "display"
SURFACE = "display"
AIM_BIAS = "(pitch, yaw) = (-1.5, +2.0)"


def _session(seed: int, d: Path, sensors: int = 3, scene: str = SCENE):
    from kinfuse.record.sim import display as disp
    from kinfuse.record.sim import simulate
    from kinfuse.surfaces.model import fit_rectangle, write_surfaces

    sim = simulate(scene, seed=seed, depth=False, sensors=sensors)
    paths = write_body_streams(sim, d)
    surf = d / "surfaces.json"
    write_surfaces(surf, {SURFACE: fit_rectangle(SURFACE, disp.DISPLAY_CORNERS,
                                                 list(disp.DISPLAY_PIXELS))})
    truth = {f.timestamp_usec: t[0] for f, t in zip(sim.truth, sim.backend.setup.script.truth,
                                                     strict=True)}
    return sim, paths, surf, truth


def _fuse(paths, extrinsics, out: Path, surf=None, events=None, smoothing="live"):
    from kinfuse.fuse import fuse_streams
    from kinfuse.surfaces.annotate import SurfacesHook
    from kinfuse.surfaces.fields import FieldOptions

    hook = None if surf is None else SurfacesHook(str(surf), events,
                                                  FieldOptions(smoothing=smoothing))
    t = time.perf_counter()
    fuse_streams([str(p) for p in paths], extrinsics, str(out), annotate=hook, check_time=False)
    return time.perf_counter() - t


def _fields_cpu(fused: Path, surf_path) -> tuple[float, int]:
    """CPU seconds SurfaceFields takes over a fused file's frames (batches of 32, as files
    are), and the body-frames."""
    from kinfuse.io.fused import FusedReader
    from kinfuse.surfaces.fields import SurfaceFields
    from kinfuse.surfaces.model import read_surfaces

    with FusedReader(fused) as r:
        frames = [(f.timestamp_usec, f.ids, f.positions_mm, f.confidence) for f in r]
        js = r.info.joint_set
    fields = SurfaceFields(read_surfaces(surf_path), js)
    t = time.process_time()
    for k in range(0, len(frames), 32):
        fields.steps(frames[k:k + 32])
    return time.process_time() - t, sum(len(f[1]) for f in frames)


def _frames(path: Path) -> dict[int, dict]:
    out = {}
    with open(path, "rb") as f:
        f.readline()
        for line in f:
            rec = orjson.loads(line)
            if rec["bodies"]:
                out[rec["timestamp_usec"]] = rec["bodies"][0]
    return out


def _moving_distance(truth: dict) -> dict[int, int]:
    """Frames to the nearest arm movement (raise/lower of a point or touch), per timestamp."""
    ts = sorted(truth)
    moving = np.array([truth[t]["arm_moving"] for t in ts])
    idx = np.nonzero(moving)[0]
    dist = np.full(len(ts), 10**6)
    if len(idx):
        k = np.arange(len(ts))
        pos = np.searchsorted(idx, k)
        lo = idx[np.clip(pos - 1, 0, len(idx) - 1)]
        hi = idx[np.clip(pos, 0, len(idx) - 1)]
        dist = np.minimum(np.abs(k - lo), np.abs(k - hi))
    return dict(zip(ts, dist.tolist(), strict=True))


def _mm(px, surf):
    return np.asarray(px, float) / surf.px_per_mm


def score(fused: dict[int, dict], truth: dict, surf, js) -> dict:
    away = _moving_distance(truth)
    held_err, held_n, held_hit, hand_ok, base_err = [], 0, 0, 0, []
    fp_n = fp = ft_n = ft = 0
    look_n = look_ok = 0
    look_err, dist_err, touch_err = [], [], []
    touch_n = touch_hit = 0
    eyes = [js.index("EYE_LEFT"), js.index("EYE_RIGHT")]
    for t, tr in truth.items():
        b = fused.get(t)
        p = tr["pointing"]
        if p is not None and p["hold_frame"] >= 6 and p["hit_mm"] is not None:
            held_n += 1
            rp = b and b.get("pointing")
            if rp and rp["surface"] == SURFACE and rp["px"] is not None:
                held_hit += 1
                true_mm = _mm(_px_of(p["hit_mm"], surf), surf)
                held_err.append(float(np.linalg.norm(_mm(rp["px"], surf) - true_mm)))
                hand_ok += rp["hand"] == p["hand"]
            if b is not None:  # the plain eye-fingertip ray on the fused skeleton
                pos = np.array(b["joint_positions"])
                eye = pos[eyes].mean(axis=0)
                tip = pos[js.index("HANDTIP_" + p["hand"].upper())]
                from kinfuse.surfaces.geometry import Planes

                planes = Planes.of({SURFACE: surf})
                d = (tip - eye) / np.linalg.norm(tip - eye)
                idx, mm, *_ = planes.cast(eye[None], d[None])
                if idx[0] >= 0:
                    base_err.append(float(np.linalg.norm(mm[0] - _mm(_px_of(p["hit_mm"], surf),
                                                                        surf))))
                else:
                    base_err.append(float("inf"))
        if away[t] >= 10 and b is not None:
            if p is None:
                fp_n += 1
                fp += b.get("pointing") is not None
            if tr["touch"] is None:
                ft_n += 1
                ft += b.get("touching") is not None
        if not tr["walking"] and tr["head_px"] is not None and b is not None:
            look_n += 1
            lk = b.get("looking")
            if lk and lk["surface"] == SURFACE:
                look_ok += 1
                look_err.append(float(np.linalg.norm(_mm(lk["px"], surf)
                                                     - _mm(tr["head_px"], surf))))
        if b is not None and "distance_mm" in b:
            dist_err.append(abs(b["distance_mm"][SURFACE] - tr["distance_mm"]))
        tt = tr["touch"]
        if tt is not None and tt["hold_frame"] >= 3:
            touch_n += 1
            tb = b and b.get("touching")
            if tb and tb["surface"] == SURFACE:
                touch_hit += 1
                touch_err.append(float(np.linalg.norm(_mm(tb["px"], surf) - _mm(tt["px"], surf))))

    def med(x):
        return float(np.median(x)) if len(x) else float("nan")

    def p90(x):
        return float(np.percentile(x, 90)) if len(x) else float("nan")

    return {"held_n": held_n, "held_median_mm": med(held_err), "held_p90_mm": p90(held_err),
            "recall": held_hit / max(held_n, 1), "hand": hand_ok / max(held_hit, 1),
            "baseline_median_mm": med(base_err), "baseline_p90_mm": p90(base_err),
            "false_pointing": fp / max(fp_n, 1), "false_pointing_frames": fp_n,
            "false_touch": ft / max(ft_n, 1),
            "looking_right": look_ok / max(look_n, 1), "looking_median_mm": med(look_err),
            "distance_median_mm": med(dist_err), "touch_recall": touch_hit / max(touch_n, 1),
            "touch_median_mm": med(touch_err), "touch_n": touch_n, "_held_err": held_err,
            "_base_err": base_err, "_look_err": look_err, "_dist_err": dist_err,
            "_touch_err": touch_err}


def _px_of(mm_world, surf):
    d = np.asarray(mm_world, float) - surf.origin_mm
    return np.array([d @ surf.u, d @ surf.v]) * surf.px_per_mm


def lag_frames(filtered: list, raw: list, max_lag: float = 5.0, moving_px: float = 150.0
               ) -> float:
    """The shift (frames, in steps of 0.1) of `raw` that best matches `filtered` (both lists of
    points or None per frame), on the frames where the raw hit moves (more than moving_px over
    4 frames, and 3 frames either side): a still hit says nothing about lag. NaN without any."""
    f = np.array([np.nan * np.ones(2) if x is None else x for x in filtered], float)
    r = np.array([np.nan * np.ones(2) if x is None else x for x in raw], float)
    k = np.arange(len(r))
    step = np.full(len(r), 0.0)
    step[2:-2] = np.linalg.norm(r[4:] - r[:-4], axis=1)
    moving = np.convolve(np.nan_to_num(step) > moving_px, np.ones(7), "same") > 0
    if moving.sum() < 10:
        return float("nan")
    best, best_lag = np.inf, 0.0
    for lag in np.arange(0.0, max_lag + 1e-9, 0.1):
        shifted = np.stack([np.interp(k - lag, k, r[:, i]) for i in range(2)], axis=1)
        e = np.nanmean(np.linalg.norm(f - shifted, axis=1)[moving])
        if e < best:
            best, best_lag = e, float(lag)
    return best_lag


def offset_correction(seed: int) -> tuple[list[float], list[float], tuple[float, float]]:
    """Mayer et al.'s correction on the simulator's aiming errors: a person with a systematic
    offset (display.AIM_BIAS_DEG) calibrates by pointing (display-point-biased, `surfaces fit
    --point`); the offset fitted there is taken off their pointing in the display scene
    (display-biased). Per held frame the miss of the target itself (mm), without and with it."""
    from kinfuse.fuse import fuse_streams
    from kinfuse.io.extrinsics import write_extrinsics
    from kinfuse.io.fused import FusedReader
    from kinfuse.record.sim import display as disp
    from kinfuse.skeleton import K4ABT32
    from kinfuse.surfaces.fit import fit_point
    from kinfuse.surfaces.model import read_surfaces

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "cal").mkdir()
        sim, paths, _, _ = _session(seed, d / "cal", scene="display-point-biased")
        write_extrinsics(d / "e.json", sim.extrinsics)
        fuse_streams([str(p) for p in paths], d / "e.json", str(d / "cal.jsonl"),
                     check_time=False)
        with FusedReader(d / "cal.jsonl") as r:
            frames = list(r)
        (d / "use").mkdir()
        sim, paths, surf_path, truth = _session(seed, d / "use", scene="display-biased")
        surf = read_surfaces(surf_path)[SURFACE]
        # the targets on the display as measured (its true corners: surfaces fit --point
        # --offset --offset-against surfaces.json)
        fit = fit_point(SURFACE, frames, K4ABT32, disp.CAL_PX, disp.DISPLAY_PIXELS, known=surf)
        out = []
        for offset in (None, fit.pointing_offset):
            from kinfuse.surfaces.annotate import SurfacesHook
            from kinfuse.surfaces.fields import FieldOptions

            hook = SurfacesHook(str(surf_path), None, FieldOptions(pointing_offset_deg=offset))
            fuse_streams([str(p) for p in paths], d / "e.json", str(d / "o.jsonl"),
                         annotate=hook, check_time=False)
            fused = _frames(d / "o.jsonl")
            err = []
            for t, tr in truth.items():
                p, b = tr["pointing"], fused.get(t)
                if p is None or p["hold_frame"] < 6 or b is None:
                    continue
                rp = b.get("pointing")
                if rp and rp["px"] is not None:
                    err.append(float(np.linalg.norm(_mm(rp["px"], surf)
                                                    - _mm(p["target_px"], surf))))
            out.append(err)
        return out[0], out[1], fit.pointing_offset


def run(quick: bool = False) -> list[dict]:
    from kinfuse.io.extrinsics import write_extrinsics
    from kinfuse.skeleton import K4ABT32
    from kinfuse.surfaces.model import read_surfaces

    seeds = [1] if quick else [1, 2, 3]
    pooled: dict[str, list] = {}
    lags_point, lags_look, costs, cpu_share, per_body = [], [], [], [], []
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            sim, paths, surf_path, truth = _session(seed, d)
            ext = d / "extrinsics.json"
            write_extrinsics(ext, sim.extrinsics)
            surf = read_surfaces(surf_path)[SURFACE]
            _fuse(paths, ext, d / "live.jsonl", surf_path, d / "events.jsonl")
            _fuse(paths, ext, d / "raw.jsonl", surf_path, None, smoothing="none")
            live, raw = _frames(d / "live.jsonl"), _frames(d / "raw.jsonl")
            s = score(live, truth, surf, K4ABT32)
            for k, v in s.items():
                if k.startswith("_"):
                    pooled.setdefault(k, []).extend(v)
                else:
                    pooled.setdefault(k, []).append(v)
            ts = sorted(live)
            lags_point.append(lag_frames(
                [live[t]["pointing"]["px"] if live[t]["pointing"] and raw.get(t, {}).get(
                    "pointing") and live[t]["pointing"]["px"] and raw[t]["pointing"]["px"]
                 else None for t in ts],
                [raw[t]["pointing"]["px"] if raw.get(t, {}).get("pointing")
                 and raw[t]["pointing"]["px"] else None for t in ts]))
            lags_look.append(lag_frames(
                [live[t]["looking"]["px"] if live[t]["looking"] else None for t in ts],
                [raw[t]["looking"]["px"] if raw.get(t, {}).get("looking") else None
                 for t in ts]))
            # cost: wall time with and without --surfaces, alternated, median of 3 each (fuse
            # runs in one process); and the fields' CPU over fuse's
            plain, with_s, fuse_cpu = [], [], []
            for _ in range(1 if quick else 3):
                c = time.process_time()
                plain.append(_fuse(paths, ext, d / "plain.jsonl"))
                fuse_cpu.append(time.process_time() - c)
                with_s.append(_fuse(paths, ext, d / "s.jsonl", surf_path, d / "e.jsonl"))
            costs.append(float(np.median(with_s) / np.median(plain)))
            cpu, n = _fields_cpu(d / "plain.jsonl", surf_path)
            cpu_share.append(cpu / float(np.median(fuse_cpu)))
            per_body.append(cpu / max(n, 1) * 1e6)
    p = pooled

    def med(x):
        return float(np.median(x)) if x else float("nan")

    def add(name, value, unit, target=None, ok=None, note=None):
        row = {"name": name, "value": round(value, 3) if isinstance(value, float) else value,
               "unit": unit}
        if target is not None:
            row.update(target=target, ok=bool(ok))
        if note:
            row["note"] = note
        rows.append(row)

    held = p["_held_err"]
    hm, h90 = med(held), float(np.percentile(held, 90)) if held else float("nan")
    bm = med(p["_base_err"])
    b90 = float(np.percentile(p["_base_err"], 90)) if p["_base_err"] else float("nan")
    recall = float(np.mean(p["recall"]))
    add("pointing: held frames scored", int(sum(p["held_n"])), "frames",
        note=f"seeds {seeds}, 3 sensors")
    add("pointing: median error on the surface", hm, "mm", "<= 50", hm <= 50)
    add("pointing: p90 error on the surface", h90, "mm", "<= 120", h90 <= 120)
    add("pointing: baseline (plain eye-fingertip ray) median", bm, "mm")
    add("pointing: baseline p90", b90, "mm")
    add("pointing: recall (held frames with a px on the right surface)", recall, "ratio",
        ">= 0.95", recall >= 0.95)
    hand = float(np.mean(p["hand"]))
    add("pointing: right hand reported", hand, "ratio", ">= 0.98", hand >= 0.98)
    fp = float(np.mean(p["false_pointing"]))
    add("false pointing (walking, waving, scratching, hips, standing)", fp, "ratio", "<= 0.02",
        fp <= 0.02)
    ft = float(np.mean(p["false_touch"]))
    add("false touch", ft, "ratio", "<= 0.01", ft <= 0.01)
    lr = float(np.mean(p["looking_right"]))
    add("looking: right surface", lr, "ratio", ">= 0.85", lr >= 0.85)
    lm = med(p["_look_err"])
    add("looking: median error", lm, "mm", "<= 300", lm <= 300)
    dm = med(p["_dist_err"])
    add("distance: median error", dm, "mm", "<= 30", dm <= 30)
    tr_ = float(np.mean(p["touch_recall"]))
    add("touch: recall (from the 4th frame)", tr_, "ratio", ">= 0.9", tr_ >= 0.9)
    tm = med(p["_touch_err"])
    add("touch: median error", tm, "mm", "<= 40", tm <= 40)
    lp = float(np.nanmax(lags_point))
    add("live 1-euro lag behind the unfiltered pointing hit (worst seed)", lp, "frames", "<= 1",
        lp <= 1)
    ll = float(np.nanmax(lags_look))
    add("live 1-euro lag behind the unfiltered looking hit (worst seed)", ll, "frames", "<= 1",
        ll <= 1, note="lag: the shift of the unfiltered hit that best matches the filtered one "
        "on frames where the hit moves (150 px in 4 frames)")
    if not quick:
        before, after, offsets = [], [], []
        for seed in seeds:
            b, a, off = offset_correction(seed)
            before += b
            after += a
            offsets.append(off)
        mb, ma = med(before), med(after)
        add("offset correction: median miss of the target without", mb, "mm",
            note=f"Mayer et al.'s constant term fitted from surfaces fit --point on "
                 f"display-point-biased, taken off in display-biased (a person {AIM_BIAS} deg "
                 f"off, plus 1 deg per hold); fitted pitch/yaw per seed: "
                 + ", ".join(f"{p:+.2f}/{y:+.2f}" for p, y in offsets))
        add("offset correction: median miss of the target with", ma, "mm")
        add("offset correction: share of the miss removed", 1 - ma / mb, "ratio",
            note="Mayer et al. (CHI 2015): 37 % on people; here the offset is constant by "
                 "construction")
    cost = med(costs)
    add("--surfaces --events: fuse wall time over plain", cost, "ratio", "<= 1.10",
        cost <= 1.10, note="median over seeds of the median of alternated runs (in process)")
    share = med(cpu_share)
    add("surfaces fields CPU over fuse CPU (one process)", share, "ratio", "<= 0.10",
        share <= 0.10)
    add("surfaces fields CPU per body-frame", med(per_body), "us")
    return rows


if __name__ == "__main__":
    import sys

    for r in run(quick="--quick" in sys.argv):
        print(r)
