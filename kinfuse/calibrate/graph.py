"""N sensors: pairwise estimates -> spanning tree from the reference -> least-squares pose graph.

Edges carry rough 1-sigma uncertainties; the tree takes the most certain path to each sensor,
the refinement spreads the disagreement of redundant edges (loops) by their uncertainty, and the
loop-closure disagreement (how far the tree's chain of transforms is from each redundant edge)
is reported because it is an honest, ground-truth-free measure of calibration quality.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np

from kinfuse.calibrate.skeleton import PairEstimate
from kinfuse.errors import CalibrationError
from kinfuse.geometry import invert_transform, make_transform, transform_error

LEVER_MM = 3000.0  # a rotation error of 1 rad moves a point at room distance by this much


@dataclass
class GraphSolution:
    """Every sensor's pose in the reference frame (ref <- sensor) and what the loops said."""

    reference: str
    sensor_to_ref: dict[str, np.ndarray]
    tree_edges: list[tuple[str, str]] = field(default_factory=list)
    edge_errors: list[dict] = field(default_factory=list)  # per edge, after refinement
    loop_closure: list[dict] = field(default_factory=list)  # per redundant edge, tree solution

    @property
    def max_loop_rot_deg(self) -> float:
        return max((e["rot_deg"] for e in self.loop_closure), default=0.0)

    @property
    def max_loop_trans_mm(self) -> float:
        return max((e["trans_mm"] for e in self.loop_closure), default=0.0)


def _cost(e: PairEstimate) -> float:
    rot = e.rot_sigma_deg if np.isfinite(e.rot_sigma_deg) else 1.0
    trans = e.trans_sigma_mm if np.isfinite(e.trans_sigma_mm) else 20.0
    return float(np.radians(rot) * LEVER_MM + trans) + 1e-6


def _relative(e: PairEstimate, frm: str) -> tuple[str, np.ndarray]:
    """(other sensor, T other <- frm)."""
    return (e.dst, e.T) if e.src == frm else (e.src, invert_transform(e.T))


def spanning_tree(sensors: list[str], reference: str, edges: list[PairEstimate],
                  reasons: dict[str, str] | None = None) -> GraphSolution:
    """Poses by the cheapest (most certain) chain of edges from the reference (Dijkstra)."""
    adj: dict[str, list[PairEstimate]] = {s: [] for s in sensors}
    for e in edges:
        adj[e.src].append(e)
        adj[e.dst].append(e)
    pose = {reference: np.eye(4)}
    best = {reference: 0.0}
    tree: list[tuple[str, str]] = []
    heap = [(0.0, reference, "", -1)]
    done: set[str] = set()
    while heap:
        cost, s, parent, _ = heapq.heappop(heap)
        if s in done:
            continue
        done.add(s)
        if parent:
            tree.append((parent, s))
        for k, e in enumerate(adj[s]):
            other, T_other_s = _relative(e, s)
            c = cost + _cost(e)
            if other not in done and c < best.get(other, np.inf):
                best[other] = c
                pose[other] = pose[s] @ invert_transform(T_other_s)  # ref <- s <- other
                heapq.heappush(heap, (c, other, s, k))
    missing = [s for s in sensors if s not in done]
    if missing:
        lines = []
        for s in missing:
            why = (reasons or {}).get(s)
            lines.append(f"sensor {s} overlaps none of the others" + (f" ({why})" if why else ""))
        raise CalibrationError(
            "; ".join(lines) + ": record a person walking where it and at least one other sensor "
            "both see them")
    sol = GraphSolution(reference, {s: pose[s] for s in sensors}, tree)
    in_tree = {frozenset(t) for t in tree}
    for e in edges:
        if frozenset((e.src, e.dst)) not in in_tree:
            sol.loop_closure.append(_edge_error(e, sol.sensor_to_ref))
    return sol


def _edge_error(e: PairEstimate, poses: dict[str, np.ndarray]) -> dict:
    predicted = invert_transform(poses[e.dst]) @ poses[e.src]  # dst <- src
    rot, trans = transform_error(predicted, e.T)
    return {"src": e.src, "dst": e.dst, "method": e.method, "rot_deg": rot, "trans_mm": trans}


def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(v).as_matrix()


def refine(sol: GraphSolution, edges: list[PairEstimate]) -> GraphSolution:
    """Least-squares pose graph: minimise every edge's disagreement weighted by its sigmas."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    free = [s for s in sol.sensor_to_ref if s != sol.reference]
    if len(edges) <= len(free):  # a tree: nothing to spread
        sol.edge_errors = [_edge_error(e, sol.sensor_to_ref) for e in edges]
        return sol
    index = {s: i for i, s in enumerate(free)}
    x0 = np.concatenate([np.concatenate([Rotation.from_matrix(sol.sensor_to_ref[s][:3, :3])
                                         .as_rotvec(), sol.sensor_to_ref[s][:3, 3]])
                         for s in free])
    inv_meas = [invert_transform(e.T) for e in edges]
    sig = np.array([[np.radians(max(e.rot_sigma_deg, 1e-3)) if np.isfinite(e.rot_sigma_deg)
                     else np.radians(1.0),
                     max(e.trans_sigma_mm, 0.1) if np.isfinite(e.trans_sigma_mm) else 20.0]
                    for e in edges])

    def poses(x):
        out = {sol.reference: np.eye(4)}
        for s, i in index.items():
            out[s] = make_transform(_rotvec_to_matrix(x[6 * i:6 * i + 3]), x[6 * i + 3:6 * i + 6])
        return out

    def residual(x):
        P = poses(x)
        res = []
        for k, e in enumerate(edges):
            E = inv_meas[k] @ invert_transform(P[e.dst]) @ P[e.src]
            res.append(Rotation.from_matrix(E[:3, :3]).as_rotvec() / sig[k, 0])
            res.append(E[:3, 3] / sig[k, 1])
        return np.concatenate(res)

    fit = least_squares(residual, x0, method="lm" if len(x0) <= 6 * len(edges) else "trf")
    refined = poses(fit.x)
    out = GraphSolution(sol.reference, refined, sol.tree_edges, loop_closure=sol.loop_closure)
    out.edge_errors = [_edge_error(e, refined) for e in edges]
    return out


def solve(sensors: list[str], reference: str, edges: list[PairEstimate],
          reasons: dict[str, str] | None = None) -> GraphSolution:
    return refine(spanning_tree(sensors, reference, edges, reasons), edges)
