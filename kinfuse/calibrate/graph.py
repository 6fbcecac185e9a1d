"""N sensors: pairwise estimates -> spanning tree from the reference -> joint least squares.

Every edge measures one transform dst <- src with a 6x6 information matrix that says which
directions it fixes and how well: a skeleton fit is a little uncertain in every direction, an ICP
alignment on faces that all face one way fixes yaw and the position across the faces but not
along them. Convention (INFORMATION_CONVENTION): xi = (omega rad, v mm) perturbs T on the left in
the dst frame, T_true = [Exp(omega) | v] @ T, so a point p of dst moves by omega x p + v.
Sensors that see the floor add a floor factor each: their floor planes are one plane (a
landmark solved with the poses), which fixes roll, pitch and height between them.

1. The edges of each sensor pair are fused into one full-rank pair estimate; the spanning tree
   takes the most certain chain of those from the reference (Dijkstra) to start.
2. scipy.optimize.least_squares (MINPACK's Levenberg-Marquardt) on SE(3), every pose perturbed
   on the left in the reference frame, minimises sum_e r_e' Omega_e r_e over all edges and
   floor factors jointly, so that different edges fix different directions. It replaced a
   hand-written loop with the same solution (benchmarks/DECISIONS.md has the comparison).
3. Reported: the loop-closure disagreement (how far the tree's chain of pair estimates is from
   each redundant pair's own estimate: an honest, ground-truth-free measure), every edge's
   residual after the joint solve with its chi2 = r' Omega r, and each pose's 1-sigma
   uncertainty from the inverse of the solved system (as good as the edges' information).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field, replace

import numpy as np

from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.planes import Plane
from kinfuse.errors import CalibrationError
from kinfuse.geometry import (
    adjoint,
    invert_transform,
    se3_exp,
    se3_log,
    skew,
    tangents,
    transform_error,
)

INFORMATION_CONVENTION = "left perturbation in the dst frame: xi = (omega rad, v mm)"
LEVER_MM = 3000.0  # a rotation error of 1 rad moves a point at room distance by this much


# one sensor's floor plane in its own frame, with its covariance (planes.Plane, `sensor` set)
FloorObservation = Plane


@dataclass
class GraphSolution:
    """Every sensor's pose in the reference frame (ref <- sensor) and what the loops said."""

    reference: str
    sensor_to_ref: dict[str, np.ndarray]
    tree_edges: list[tuple[str, str]] = field(default_factory=list)
    edge_errors: list[dict] = field(default_factory=list)  # per edge, after the joint solve
    loop_closure: list[dict] = field(default_factory=list)  # per redundant pair, tree solution
    sigmas: dict[str, dict] = field(default_factory=dict)  # per sensor, 1-sigma of the solve
    floor_errors: list[dict] = field(default_factory=list)  # per floor factor, after the solve
    iterations: int = 0

    @property
    def max_loop_rot_deg(self) -> float:
        return max((e["rot_deg"] for e in self.loop_closure), default=0.0)

    @property
    def max_loop_trans_mm(self) -> float:
        return max((e["trans_mm"] for e in self.loop_closure), default=0.0)


def sigma_information(rot_sigma_deg: float, trans_sigma_mm: float) -> np.ndarray:
    """Isotropic information from rough 1-sigma values (for edges that carry no matrix)."""
    rot = np.radians(rot_sigma_deg if np.isfinite(rot_sigma_deg) and rot_sigma_deg > 0 else 1.0)
    trans = trans_sigma_mm if np.isfinite(trans_sigma_mm) and trans_sigma_mm > 0 else 20.0
    return np.diag([rot**-2] * 3 + [trans**-2] * 3)


def edge_information(e: PairEstimate) -> np.ndarray:
    info = getattr(e, "information", None)
    if info is None:
        return sigma_information(e.rot_sigma_deg, e.trans_sigma_mm)
    return 0.5 * (np.asarray(info, float) + np.asarray(info, float).T)


def _sqrt_info(info: np.ndarray) -> np.ndarray:
    """L' with L' L = info (for whitened residuals), robust to a singular (rank-deficient) info."""
    w, V = np.linalg.eigh(0.5 * (info + info.T))
    return (V * np.sqrt(np.clip(w, 0, None))).T


def _position_cov(cov6: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """3x3 covariance of a sensor's origin at t_mm whose pose has left-perturbation cov6."""
    J = np.hstack([-skew(t_mm), np.eye(3)])  # the origin moves by omega x t + v
    return J @ cov6 @ J.T


def _position_sigma(cov6: np.ndarray, t_mm: np.ndarray) -> tuple[float, float]:
    """(rotation deg, position mm) 1-sigma (largest axis) of a pose whose left perturbation has
    covariance cov6; the position is that of the sensor's origin at t_mm."""
    pos = _position_cov(cov6, t_mm)
    rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov6[:3, :3])[-1], 0.0))))
    return rot, float(np.sqrt(max(np.linalg.eigvalsh(pos)[-1], 0.0)))


def rms_sigma(cov6: np.ndarray, t_mm: np.ndarray) -> tuple[float, float]:
    """(rotation deg, position mm): the RMS of the rotation angle error and of the norm of the
    position error of the sensor's origin at t_mm (sqrt of the covariance's trace), the meaning
    of extrinsics.json's sigma_rot_deg / sigma_trans_mm (docs/extrinsics.md)."""
    rot = float(np.degrees(np.sqrt(max(np.trace(cov6[:3, :3]), 0.0))))
    return rot, float(np.sqrt(max(np.trace(_position_cov(cov6, t_mm)), 0.0)))


# --- fusing the edges of one pair ----------------------------------------------------------------


@dataclass
class _Pair:
    src: str
    dst: str
    T: np.ndarray  # dst <- src, the information-weighted fusion of the pair's edges
    info: np.ndarray
    edges: list[PairEstimate]


def fuse_pair(edges: list[PairEstimate], src: str, dst: str) -> _Pair:
    """One dst <- src estimate from several edges of the same pair (information-weighted)."""
    meas = [_oriented_to(e, src, dst) for e in edges]
    T = meas[int(np.argmax([np.trace(i[3:, 3:]) for _, i in meas]))][0].copy()
    info_sum = sum(i for _, i in meas)
    if len(meas) > 1:
        for _ in range(10):  # the sum is quadratic near the solution: a step or two
            g = np.zeros(6)
            for Tm, info in meas:
                g += info @ se3_log(T @ invert_transform(Tm))
            step = -np.linalg.lstsq(info_sum, g, rcond=1e-12)[0]
            T = se3_exp(step) @ T
            if np.abs(step).max() < 1e-9:
                break
    return _Pair(src, dst, T, info_sum, edges)


def _oriented_to(e: PairEstimate, src: str, dst: str) -> tuple[np.ndarray, np.ndarray]:
    if e.src == src:
        return e.T, edge_information(e)
    # e measures src <- dst: invert it; its information moves from the src frame to dst's
    # (Exp(xi) T)^-1 = T^-1 Exp(-xi) = Exp(-Ad(T)^-1 xi) T^-1: the perturbation of the inverse
    # is xi' = -Ad(T)^-1 xi, so xi = -Ad(T) xi' and info' = Ad(T)' info Ad(T)
    A = adjoint(e.T)
    return invert_transform(e.T), A.T @ edge_information(e) @ A


def _pairs(edges: list[PairEstimate]) -> dict[frozenset, _Pair]:
    groups: dict[frozenset, list[PairEstimate]] = {}
    for e in edges:
        groups.setdefault(frozenset((e.src, e.dst)), []).append(e)
    return {k: fuse_pair(v, v[0].src, v[0].dst) for k, v in groups.items()}


def _pair_cost(p: _Pair) -> float:
    cov = np.linalg.inv(p.info + 1e-12 * np.eye(6))
    rot, pos = _position_sigma(cov, p.T[:3, 3])
    return float(np.radians(rot) * LEVER_MM + pos) + 1e-6


# --- the spanning tree ---------------------------------------------------------------------------


def spanning_tree(sensors: list[str], reference: str, edges: list[PairEstimate],
                  reasons: dict[str, str] | None = None) -> GraphSolution:
    """Poses by the cheapest (most certain) chain of pair estimates from the reference."""
    pairs = _pairs(edges)
    adj: dict[str, list[_Pair]] = {s: [] for s in sensors}
    for p in pairs.values():
        adj[p.src].append(p)
        adj[p.dst].append(p)
    pose = {reference: np.eye(4)}
    best = {reference: 0.0}
    tree: list[tuple[str, str]] = []
    heap = [(0.0, 0, reference, "")]
    done: set[str] = set()
    tick = 0
    while heap:
        cost, _, s, parent = heapq.heappop(heap)
        if s in done:
            continue
        done.add(s)
        if parent:
            tree.append((parent, s))
        for p in adj[s]:
            other = p.dst if p.src == s else p.src
            T_other_s = p.T if p.src == s else invert_transform(p.T)
            c = cost + _pair_cost(p)
            if other not in done and c < best.get(other, np.inf):
                best[other] = c
                pose[other] = pose[s] @ invert_transform(T_other_s)  # ref <- s <- other
                tick += 1
                heapq.heappush(heap, (c, tick, other, s))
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
    for key, p in pairs.items():
        if key not in in_tree:
            predicted = invert_transform(sol.sensor_to_ref[p.dst]) @ sol.sensor_to_ref[p.src]
            rot, trans = transform_error(predicted, p.T)
            sol.loop_closure.append({"src": p.src, "dst": p.dst,
                                     "method": "+".join(sorted({e.method for e in p.edges})),
                                     "rot_deg": rot, "trans_mm": trans})
    return sol


# --- the joint solve -----------------------------------------------------------------------------


def _edge_residual(e: PairEstimate, P: dict[str, np.ndarray]) -> np.ndarray:
    predicted = invert_transform(P[e.dst]) @ P[e.src]
    return se3_log(predicted @ invert_transform(e.T))


def _floor_residual(f: FloorObservation, P: np.ndarray, n_w: np.ndarray, d_w: float,
                    basis: np.ndarray) -> np.ndarray:
    """(tilt along the landmark's tangents (2), height of the sensor's floor centroid above the
    landmark plane) for one sensor's floor seen from the reference frame."""
    n = P[:3, :3] @ f.normal
    c = P[:3, :3] @ f.centroid_mm + P[:3, 3]
    return np.array([basis[0] @ n, basis[1] @ n, n_w @ c + d_w])


def _floor_sqrt_info(f: FloorObservation, P: np.ndarray, basis: np.ndarray) -> np.ndarray:
    # the sensor's tilt covariance, rotated into the reference frame and onto the landmark basis
    Bt = basis @ P[:3, :3] @ f.tangents.T  # (2, 2)
    cov = np.zeros((3, 3))
    cov[:2, :2] = Bt @ f.tilt_cov_rad2 @ Bt.T
    cov[2, 2] = f.height_sigma_mm**2
    return _sqrt_info(np.linalg.inv(cov))


def refine(sol: GraphSolution, edges: list[PairEstimate],
           floors: list[FloorObservation] | None = None) -> GraphSolution:
    """Joint least squares over all edges (and floor factors), from the tree solution."""
    from scipy.spatial.transform import Rotation

    free = [s for s in sol.sensor_to_ref if s != sol.reference]
    floors = [f for f in (floors or []) if f.sensor in sol.sensor_to_ref]
    if len({f.sensor for f in floors}) < 2:
        floors = []
    col = {s: 6 * i for i, s in enumerate(free)}
    n_x = 6 * len(free) + (3 if floors else 0)
    P = {s: T.copy() for s, T in sol.sensor_to_ref.items()}
    ref_floor = next((f for f in floors if f.sensor == sol.reference), floors[0] if floors else None)
    if ref_floor is not None:
        T0 = P[ref_floor.sensor]
        n_w = T0[:3, :3] @ ref_floor.normal
        d_w = float(-(n_w @ (T0[:3, :3] @ ref_floor.centroid_mm + T0[:3, 3])))
    else:
        n_w, d_w = np.zeros(3), 0.0
    infos = [_sqrt_info(edge_information(e)) for e in edges]
    eps = np.array([1e-6] * 3 + [1e-3] * 3)

    def whitened(P, n_w, d_w):
        out = [L @ _edge_residual(e, P) for e, L in zip(edges, infos, strict=True)]
        basis = tangents(n_w) if floors else None
        out += [_floor_sqrt_info(f, P[f.sensor], basis)
                @ _floor_residual(f, P[f.sensor], n_w, d_w, basis) for f in floors]
        return np.concatenate(out) if out else np.zeros(0)

    def perturbed(P, n_w, d_w, dx):
        Q = dict(P)
        for s, c in col.items():
            Q[s] = se3_exp(dx[c:c + 6]) @ P[s]
        if floors:
            basis = tangents(n_w)
            a = dx[-3:]
            n2 = Rotation.from_rotvec(a[0] * basis[0] + a[1] * basis[1]).apply(n_w)
            return Q, n2, d_w + a[2]
        return Q, n_w, d_w

    def jacobian(P, n_w, d_w, r0):
        # numerical, per variable block; cheap for the handful of sensors a rig has
        J = np.zeros((len(r0), n_x))
        steps = np.concatenate([np.tile(eps, len(free))] + ([[1e-6, 1e-6, 1e-3]] if floors else []))
        for k in range(n_x):
            dx = np.zeros(n_x)
            dx[k] = steps[k]
            J[:, k] = (whitened(*perturbed(P, n_w, d_w, dx)) - r0) / steps[k]
        return J

    if n_x:
        from scipy.optimize import least_squares  # imported by the solve only (~0.5 s)

        # the variables perturb the tree solution on the left; rad and mm: scaled by the
        # Jacobian's columns. "lm" (MINPACK) needs as many residuals as variables, which a
        # connected graph has (6 per edge); "trf" otherwise.
        def res(dx):
            return whitened(*perturbed(P, n_w, d_w, dx))

        def jac(dx):  # perturbations about the current poses: the optimum is the same
            Q = perturbed(P, n_w, d_w, dx)
            return jacobian(*Q, whitened(*Q))

        m = len(whitened(P, n_w, d_w))
        fit = least_squares(res, np.zeros(n_x), jac=jac, method="lm" if m >= n_x else "trf",
                            x_scale="jac", ftol=1e-10, xtol=1e-10, gtol=1e-10)
        P, n_w, d_w = perturbed(P, n_w, d_w, fit.x)
        iterations = int(fit.nfev)
        J = jacobian(P, n_w, d_w, whitened(P, n_w, d_w))  # about the solution, for the sigmas
        H = J.T @ J
    else:
        iterations, H = 0, np.eye(0)
    out = GraphSolution(sol.reference, P, sol.tree_edges, loop_closure=sol.loop_closure,
                        iterations=iterations)
    for e in edges:
        err = _edge_error(e, P)
        res = _edge_residual(e, P)
        err["chi2"] = float(res @ edge_information(e) @ res)
        out.edge_errors.append(err)
    if floors:
        basis = tangents(n_w)
        for f in floors:
            res = _floor_residual(f, P[f.sensor], n_w, d_w, basis)
            out.floor_errors.append({"sensor": f.sensor,
                                     "tilt_deg": float(np.degrees(np.hypot(res[0], res[1]))),
                                     "height_mm": float(res[2])})
    if n_x:
        cov = np.linalg.pinv(H)
        for s, c in col.items():
            c6 = cov[c:c + 6, c:c + 6]
            rot, pos = rms_sigma(c6, P[s][:3, 3])
            out.sigmas[s] = {
                "rot_deg": rot, "trans_mm": pos,
                "rot_deg_xyz": np.degrees(np.sqrt(np.clip(np.diag(c6[:3, :3]), 0, None))),
                "trans_mm_xyz": np.sqrt(np.clip(np.diag(_position_cov(c6, P[s][:3, 3])), 0, None))}
    return out


def _edge_error(e: PairEstimate, poses: dict[str, np.ndarray]) -> dict:
    predicted = invert_transform(poses[e.dst]) @ poses[e.src]  # dst <- src
    rot, trans = transform_error(predicted, e.T)
    return {"src": e.src, "dst": e.dst, "method": e.method, "rot_deg": rot, "trans_mm": trans}


def solve(sensors: list[str], reference: str, edges: list[PairEstimate],
          reasons: dict[str, str] | None = None,
          floors: list[FloorObservation] | None = None) -> GraphSolution:
    """The joint solve. Each pose's sigmas are the larger of the joint solve's and those of the
    tree's pairs alone (see tree_sigmas), both with each edge's stated_information where it
    has one (the part of its measurement that vouches for its accuracy)."""
    sol = refine(spanning_tree(sensors, reference, edges, reasons), edges, floors)
    stated = [replace(e, information=e.stated_information)
              if e.stated_information is not None else e for e in edges]
    candidates = [tree_sigmas(sol, stated, floors)]
    if any(e.stated_information is not None for e in edges):
        start = GraphSolution(sol.reference, dict(sol.sensor_to_ref), sol.tree_edges)
        candidates.append(refine(start, stated, floors).sigmas)
    for cand in candidates:
        for s, sig in cand.items():
            if s in sol.sigmas:  # each figure the larger
                sol.sigmas[s] = {k: np.maximum(v, sig[k]) for k, v in sol.sigmas[s].items()}
    return sol


def tree_sigmas(sol: GraphSolution, edges: list[PairEstimate],
                floors: list[FloorObservation] | None = None) -> dict[str, dict]:
    """Each pose's sigmas from the spanning tree's pairs only (with the floors).

    The redundant pairs of a rig are not independent measurements: every pair that involves a
    sensor rests on the same body tracks of that sensor (the same person seen at once), so the
    tracker's per-body offset in them is one error, not several. The joint solve's covariance
    treats them as independent and shrinks with every redundant pair; the chain of pairs from
    the reference does not."""
    tree = {frozenset(t) for t in sol.tree_edges}
    kept = [e for e in edges if frozenset((e.src, e.dst)) in tree]
    if len(kept) == len(edges):
        return {}
    start = GraphSolution(sol.reference, dict(sol.sensor_to_ref), sol.tree_edges)
    return refine(start, kept, floors).sigmas
