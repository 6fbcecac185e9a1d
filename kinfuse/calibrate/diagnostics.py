"""Step 3 of body calibration: the per-pair rows and the per-sensor diagnostics written to
extrinsics.json (the pair that places each sensor in the pose graph's tree, its residuals,
ICP figures, the pose graph's 1-sigma per axis, the self-checks' figures, its warnings)."""

from __future__ import annotations

import re

import numpy as np

from kinfuse.calibrate.estimate import PairEstimate

COPIED_INFO = ("flipped_frames", "median_residual_mm", "joint_spread_mm", "halves_rot_deg",
               "halves_trans_mm", "held_out_inflation", "joints_trimmed", "orientations_used")


def pair_rows(edges: list[PairEstimate], icp_results: dict, method: str, floor_sensors: set,
              sol) -> list[dict]:
    """One row per skeleton pair, with the depth refinement's figures where it ran."""
    in_tree = {frozenset(t) for t in sol.tree_edges}
    rows = []
    for e in edges:
        icp = icp_results.get((e.src, e.dst))
        pair_method = e.method
        if icp is not None:
            pair_method = method if icp.accepted else (
                "planes-floor" if method == "planes" and {e.src, e.dst} <= floor_sensors
                else e.method)
        row = {"src": e.src, "dst": e.dst, "method": pair_method, "frames": e.frames_used,
               "points": e.points_used, "residual_rms_mm": e.residual_rms_mm,
               "in_tree": frozenset((e.src, e.dst)) in in_tree,
               "body_pairs": e.info.get("body_pairs", [])}
        if icp is not None:
            row.update(icp_fitness=icp.fitness, icp_inlier_rmse_mm=icp.inlier_rmse_mm,
                       icp_accepted=icp.accepted, icp_moved_deg=icp.moved_deg,
                       icp_moved_mm=icp.moved_mm, icp_points=icp.src_points,
                       icp_frames=icp.frames, icp_reason=icp.reason,
                       icp_floor_aligned=icp.floor_aligned, icp_face_spread=icp.spread)
        rows.append(row)
    return rows


def sensor_diagnostics(order: list[str], reference: str, bodies: dict,
                       edges: list[PairEstimate], rows: list[dict], sol,
                       warnings: list[str]) -> dict[str, dict]:
    """Per sensor, from the pair that places it in the tree (its parent)."""
    parent = {child: par for par, child in sol.tree_edges}
    diagnostics = {}
    for s in order:
        if s == reference:
            diagnostics[s] = {"method": "reference", "frames": bodies[s].frames}
            continue
        row = next(r for r in rows if {r["src"], r["dst"]} == {s, parent[s]})
        d = {"method": row["method"], "relative_to": parent[s], "frames_used": row["frames"],
             "points_used": row["points"], "residual_rms_mm": round(row["residual_rms_mm"], 2)}
        if "icp_fitness" in row:
            d.update(icp_fitness=round(row["icp_fitness"], 4),
                     icp_inlier_rmse_mm=round(row["icp_inlier_rmse_mm"], 3)
                     if np.isfinite(row["icp_inlier_rmse_mm"]) else None,
                     icp_points=row["icp_points"], icp_frames=row["icp_frames"])
        if s in sol.sigmas:  # what the edges' information says about this pose (1 sigma)
            sig = sol.sigmas[s]
            d["sigma_rot_deg"] = round(sig["rot_deg"], 4)
            d["sigma_trans_mm"] = round(sig["trans_mm"], 2)
            # per axis of the reference sensor's frame (x right, y down, z forward)
            d["sigma_rot_deg_xyz"] = [round(float(v), 4) for v in sig["rot_deg_xyz"]]
            d["sigma_trans_mm_xyz"] = [round(float(v), 2) for v in sig["trans_mm_xyz"]]
        d["warnings"] = [w for w in warnings
                         if re.search(rf"(^|[^\w-]){re.escape(s)}([^\w-]|$)", w)]
        info = next(x for x in edges if {x.src, x.dst} == {s, parent[s]}).info
        for key in COPIED_INFO:
            if key in info:
                d[key] = round(info[key], 2) if isinstance(info[key], float) else info[key]
        diagnostics[s] = d
    return diagnostics
