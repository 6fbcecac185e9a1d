"""`--method planes`: the skeleton pose refined on planar faces (walls, box sides, the floor)
found in each sensor's static depth and matched across sensors as infinite planes, with the
pair's pose and its 6x6 information. This is kinfuse's own method, not the paper's (the paper
runs ICP on clouds cropped around the reference person: icp.py).

Why planes and not nearest points: a sensor sees only the near parts of a room's walls (depth
range), so two sensors rarely see the same patch of a wall, but both patches lie on one plane;
matched as planes they fix yaw over the whole distance between the patches. A plane fitted to a
few thousand points also has a precise, honest covariance (least squares on independent depth
noise), where nearest-point correspondences carry the errors of estimated normals.

The refinement (refine_planes), each part with an honest uncertainty:
1. each sensor's floor (RANSAC on its static depth): roll, pitch and height;
2. vertical planar faces found in each sensor's static depth and matched between the two as
   infinite planes: yaw and the position across the faces, even when the two saw different
   parts of a wall;
3. the reference person as both sensors saw them at the same instant (and people who stood
   still long enough to be in the static depth): point-to-plane on their body surfaces,
   translation only, where both sensors see the surface squarely (Surfaces).
One Gauss-Newton on SE(3) over these (and a weak pull to the start) gives the pair's pose; the
faces and people alone give the pose-graph edge (their 6x6 information), the floors go to the
graph as floor factors, and the skeleton edge stays beside it, so directions that no face fixes
(faces all facing one way, as with boxes in a line) come from the skeletons, weighted by how
well each is known. The result is accepted only if it converged, stayed plausibly close to the
skeleton start and does not contradict the skeletons; otherwise the floor alignment alone is
kept (roll, pitch, height), or the skeleton result when there is no floor.

Conventions: planes are n . p + d = 0 in their sensor's frame (mm), n oriented towards the
sensor that saw them (both sensors see the same side of a face), `tilt_cov_rad2` the 2x2
covariance of n along `tangents`, `offset_sigma_mm` that of the plane at its `centroid_mm`
(uncorrelated with the tilt there). Pose information follows graph.INFORMATION_CONVENTION.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.geometry import make_transform, se3_exp, se3_log, skew, tangents, transform_error

VOXEL_MM = 20.0
NORMAL_RADIUS_MM = 60.0
MAX_CURVATURE = 0.02
VERTICAL_TILT_DEG = 30.0  # a face is vertical when its normal is within this of horizontal
INLIER_MM = 15.0
INLIER_DEG = 15.0
MIN_PLANE_POINTS = 80  # at VOXEL_MM: about 0.03 m^2
MAX_PLANES = 24
HYPOTHESES = 300
PERSON_RADIUS_MM = 300.0  # around where people stood: bodies are not planes
MATCH_DEG = 6.0  # skeleton starts are within ~1 degree; faces of one box differ by 90
MATCH_MM = 120.0  # and within ~50 mm; parallel faces of a box are >= 250 mm apart
MIN_TILT_DEG = 0.01  # no fit is taken as better than this ...
MIN_OFFSET_MM = 0.3  # ... and this (depth has systematic errors of this order)


@dataclass
class Plane:
    normal: np.ndarray
    d_mm: float
    centroid_mm: np.ndarray
    tangents: np.ndarray  # (2, 3)
    tilt_cov_rad2: np.ndarray  # (2, 2)
    offset_sigma_mm: float
    n_points: int = 0
    rms_mm: float = float("nan")
    sensor: str = ""
    points_mm: np.ndarray | None = field(default=None, repr=False)  # the inliers (for reports)

    @property
    def height_sigma_mm(self) -> float:  # graph.FloorObservation's name for the offset sigma
        return self.offset_sigma_mm

    @property
    def inliers(self) -> int:
        return self.n_points

    @classmethod
    def from_points(cls, points_mm: np.ndarray, normal_hint=None, sensor: str = "",
                    min_tilt_deg: float = MIN_TILT_DEG, min_offset_mm: float = MIN_OFFSET_MM,
                    keep_points: bool = False, weights: np.ndarray | None = None) -> Plane:
        """Least-squares plane of points (optionally weighted, e.g. by the inverse variance of
        their depth noise) with the covariance of its normal and offset."""
        P = np.asarray(points_mm, float)
        w = np.ones(len(P)) if weights is None else np.asarray(weights, float)
        w = w / w.mean()
        c = (w[:, None] * P).sum(0) / w.sum()
        _, ev, Vt = np.linalg.svd((P - c) * np.sqrt(w)[:, None], full_matrices=False)
        n = Vt[2]
        hint = -c if normal_hint is None else np.asarray(normal_hint, float)
        n = n * (1.0 if n @ hint >= 0 else -1.0)
        B = tangents(n)
        r = (P - c) @ n
        s2 = float(np.sum(w * r * r) / len(P))  # variance of a unit-weight point
        u = (P - c) @ B.T
        tilt = s2 * np.linalg.inv((u * w[:, None]).T @ u + np.eye(2) * 1e-9)
        tilt = tilt + np.eye(2) * np.radians(min_tilt_deg) ** 2
        off = max(float(np.sqrt(s2 / w.sum())), min_offset_mm)
        return cls(n, float(-(n @ c)), c, B, tilt, off, len(P), float(np.sqrt(s2)), sensor,
                   P if keep_points else None)

    def transformed(self, T: np.ndarray) -> Plane:
        """The same plane expressed in another frame (T: other <- this)."""
        R = T[:3, :3]
        n, c = R @ self.normal, R @ self.centroid_mm + T[:3, 3]
        B = R @ self.tangents.T
        return Plane(n, float(-(n @ c)), c, B.T, self.tilt_cov_rad2, self.offset_sigma_mm,
                     self.n_points, self.rms_mm, self.sensor)


def _planar_points(points_mm: np.ndarray):
    """Voxel-downsampled points with normals oriented to the sensor, locally planar only."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_mm, float)))
    pc = pc.voxel_down_sample(VOXEL_MM)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_MM, max_nn=30)
    pc.estimate_normals(search)
    pc.estimate_covariances(search)
    P, N = np.asarray(pc.points), np.asarray(pc.normals)
    ev = np.linalg.eigvalsh(np.asarray(pc.covariances))
    keep = ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-12) < MAX_CURVATURE
    N = N * np.where(np.sum(N * P, axis=1) > 0, -1.0, 1.0)[:, None]  # towards the origin
    return P[keep], N[keep]


def vertical_planes(points_mm: np.ndarray, up: np.ndarray, people_mm: np.ndarray | None = None,
                    rng=None, sensor: str = "") -> list[Plane]:
    """The vertical faces of a static cloud (sensor frame), largest first.

    Greedy one-point RANSAC on oriented normals (a point and its normal propose a plane; its
    support is the points within INLIER_MM and INLIER_DEG), refitted by least squares. Points
    within PERSON_RADIUS_MM (horizontally) of `people_mm` (where bodies were) are left out.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    up = np.asarray(up, float) / np.linalg.norm(up)
    P, N = _planar_points(points_mm)
    vert = np.abs(N @ up) < np.sin(np.radians(VERTICAL_TILT_DEG))
    P, N = P[vert], N[vert]
    if people_mm is not None and len(people_mm) and len(P):
        from scipy.spatial import cKDTree

        flat = lambda X: X - np.outer(X @ up, up)  # noqa: E731 - horizontal part
        d, _ = cKDTree(flat(np.asarray(people_mm, float))).query(flat(P))
        P, N = P[d > PERSON_RADIUS_MM], N[d > PERSON_RADIUS_MM]
    planes: list[Plane] = []
    cos_in = np.cos(np.radians(INLIER_DEG))
    while len(P) >= MIN_PLANE_POINTS and len(planes) < MAX_PLANES:
        k = rng.choice(len(P), min(HYPOTHESES, len(P)), replace=False)
        n0, p0 = N[k], P[k]
        dist = np.abs(n0 @ P.T - np.sum(n0 * p0, axis=1)[:, None])  # (hypotheses, points)
        support = (dist < INLIER_MM) & (n0 @ N.T > cos_in)
        best = int(np.argmax(support.sum(axis=1)))
        inl = support[best]
        if inl.sum() < MIN_PLANE_POINTS:
            break
        for _ in range(2):  # refit, then gather the support of the refitted plane
            pl = Plane.from_points(P[inl], N[inl].mean(axis=0), sensor)
            inl = (np.abs(P @ pl.normal + pl.d_mm) < INLIER_MM) & (N @ pl.normal > cos_in)
        if inl.sum() >= MIN_PLANE_POINTS:
            planes.append(Plane.from_points(P[inl], pl.normal, sensor, keep_points=True))
        P, N = P[~inl], N[~inl]
    return planes


@dataclass
class PlaneMatch:
    src: int
    dst: int
    offset_mm: float  # src centroid's distance from the dst plane under the pose
    angle_deg: float


def match_planes(src: list[Plane], dst: list[Plane], T: np.ndarray,
                 max_deg: float = MATCH_DEG, max_mm: float = MATCH_MM) -> list[PlaneMatch]:
    """Pairs of the same infinite plane under T (dst <- src): oriented normals within max_deg,
    each centroid within max_mm of the other plane; each plane in at most one pair (closest)."""
    cands = []
    for i, ps in enumerate(src):
        q = ps.transformed(T)
        for j, pd in enumerate(dst):
            ang = np.degrees(np.arccos(np.clip(q.normal @ pd.normal, -1, 1)))
            if ang > max_deg:
                continue
            off_s = q.centroid_mm @ pd.normal + pd.d_mm
            off_d = pd.centroid_mm @ q.normal + q.d_mm
            if max(abs(off_s), abs(off_d)) > max_mm:
                continue
            cands.append((abs(off_s) + abs(off_d) + 10.0 * ang, i, j, float(off_s), float(ang)))
    used_s, used_d, out = set(), set(), []
    for _, i, j, off, ang in sorted(cands):
        if i in used_s or j in used_d:
            continue
        used_s.add(i)
        used_d.add(j)
        out.append(PlaneMatch(i, j, off, ang))
    return out


def plane_pair_terms(ps: Plane, pd: Plane, T: np.ndarray):
    """Residual (3: tilt along pd's tangents, offset of ps's centroid from pd), its 6-column
    Jacobian in graph.INFORMATION_CONVENTION, and its 3x3 covariance (both planes' errors)."""
    q = ps.transformed(T)
    x, n = q.centroid_mm, q.normal
    B = pd.tangents
    e = np.array([B[0] @ n, B[1] @ n, pd.normal @ x + pd.d_mm])
    J = np.zeros((3, 6))
    J[:2, :3] = -B @ skew(n)  # d n = omega x n
    J[2, :3] = np.cross(x, pd.normal)  # d (n_d . x) = n_d . (omega x x + v)
    J[2, 3:] = pd.normal
    # errors of dst: its tilt moves both rows (the offset row through the lever from its
    # centroid), its offset the last; errors of src: its tilt (seen in dst's basis) and offset
    lever = B @ (x - pd.centroid_mm)
    Jd = np.zeros((3, 3))
    Jd[:2, :2] = -np.eye(2)
    Jd[2, :2] = -lever
    Jd[2, 2] = -1.0
    Cd = np.zeros((3, 3))
    Cd[:2, :2], Cd[2, 2] = pd.tilt_cov_rad2, pd.offset_sigma_mm**2
    M = B @ q.tangents.T  # src tangent coordinates -> dst tangent coordinates
    Cs = np.zeros((3, 3))
    Cs[:2, :2], Cs[2, 2] = M @ ps.tilt_cov_rad2 @ M.T, ps.offset_sigma_mm**2
    return e, J, Jd @ Cd @ Jd.T + Cs


def plane_information(src: list[Plane], dst: list[Plane], matches: list[PlaneMatch],
                      T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, g) of the matched planes at T: the 6x6 information and the gradient of
    1/2 sum e' C^-1 e (graph.INFORMATION_CONVENTION)."""
    H, g = np.zeros((6, 6)), np.zeros(6)
    for m in matches:
        e, J, C = plane_pair_terms(src[m.src], dst[m.dst], T)
        Ci = np.linalg.inv(C)
        H += J.T @ Ci @ J
        g += J.T @ Ci @ e
    return H, g


FROZEN_ITERATIONS = 4  # the last Gauss-Newton steps keep the surface pairs fixed
PRIOR_DEG = 0.5  # a weak pull to the start: only directions no plane fixes keep it
PRIOR_MM = 25.0
LEVER_MM = 3000.0


@dataclass
class PlaneFit:
    """The pair's pose from its planes: T (dst <- src) from the vertical faces, the floors and
    the weak prior; `T_faces` and `information` the vertical faces' own measurement (what the
    pose graph adds beside the skeleton edge and the floor factors)."""

    T: np.ndarray
    T_faces: np.ndarray
    information: np.ndarray  # 6x6 of the vertical faces alone
    matches: list[PlaneMatch]
    iterations: int = 0
    last_step: tuple = (np.inf, np.inf)  # (deg, mm)
    fitness: float = 0.0  # share of the source's face points on matched faces
    rmse_mm: float = float("nan")  # of those points from the matched destination planes
    spread: float = 0.0  # weaker / stronger horizontal direction the faces fix
    src_points: int = 0
    # the faces without the people seen at once: what the stated uncertainty rests on (their
    # nearest-point pairs on round bodies, silhouettes and clothing have errors their residuals
    # do not show; they weigh the estimate, they do not vouch for it)
    faces_information: np.ndarray | None = None


def _truncated_solve(H: np.ndarray, g: np.ndarray, rel: float = 1e-6) -> np.ndarray:
    """-H^+ g over the directions H determines (rotation scaled by a room lever)."""
    S = np.diag([LEVER_MM] * 3 + [1.0] * 3)
    Hs = np.linalg.inv(S) @ H @ np.linalg.inv(S)
    w, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    keep = w > rel * max(w.max(), 1e-300)
    step = -(V[:, keep] / w[keep]) @ (V[:, keep].T @ (np.linalg.inv(S) @ g))
    return np.linalg.inv(S) @ step


def horizontal_spread(H: np.ndarray, up: np.ndarray) -> float:
    """Weaker / stronger horizontal translation information of H (0: faces all one way)."""
    B = tangents(np.asarray(up, float))
    Ht = B @ H[3:, 3:] @ B.T
    ev = np.linalg.eigvalsh(Ht)
    return float(ev[0] / ev[1]) if ev[1] > 0 else 0.0


SURFACE_VOXEL_MM = 15.0
SURFACE_NORMAL_MM = 70.0  # people are round: ~1/4 of a torso's curvature radius or more
SURFACE_DIST_MM = 40.0
SURFACE_NORMAL_DEG = 30.0
SURFACE_VIEW_DEG = 60.0  # a surface point counts when both sensors see it this squarely
SURFACE_CELL_MM = 100.0  # points closer than this share their errors (one patch of a body)
# Nearest-point pairs on a round body seen from two sides also share errors the sandwich cannot
# see (sampling, the silhouettes): measured against the simulator's truth, the sandwich
# information was ~20x too confident per 3 degrees of freedom (median chi2 20 for the person
# seen by two sensors at once, benchmarks: paper, room4); scaled so that the graph weighs it
# about honestly against the skeletons and the faces.
SURFACE_INFO_SCALE = 0.1


class Surfaces:
    """Point-to-plane terms on free-form surfaces both sensors saw at the same instant (people),
    with a cluster-robust information: errors of neighbouring points (normals, sampling, the
    body's shape) are shared, so a patch counts once, not once per point."""

    def __init__(self, src_mm: np.ndarray, dst_mm: np.ndarray):
        import open3d as o3d
        from scipy.spatial import cKDTree

        def cloud(P):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, float)))
            return pc.voxel_down_sample(SURFACE_VOXEL_MM)

        def with_normals(P):
            if len(P) == 0:
                return np.zeros((0, 3)), np.zeros((0, 3))
            pc = cloud(P)
            if len(pc.points) < 10:
                return np.zeros((0, 3)), np.zeros((0, 3))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(SURFACE_NORMAL_MM, 40))
            X, N = np.asarray(pc.points), np.asarray(pc.normals)
            return X, N * np.where(np.sum(N * X, axis=1) > 0, -1.0, 1.0)[:, None]

        self.src, self.src_n = with_normals(src_mm)
        self.dst, self.dst_n = with_normals(dst_mm)
        self.tree = cKDTree(self.dst) if len(self.dst) else None
        self.n_used, self.rmse_mm = 0, float("nan")
        self.frozen = None  # (src indices, dst indices) once the pairs are held fixed

    def freeze(self, T: np.ndarray) -> None:
        """Hold the current pairs fixed: nearest points re-chosen from noisy samples keep the
        last steps jittering; with fixed pairs Gauss-Newton converges."""
        self.frozen = self._pairs(T) if self.tree is not None and len(self.src) >= 10 else None

    def _pairs(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(src indices, dst indices) of nearest points on surface both sensors see squarely:
        near either one's silhouette, where the other sees more of the body, nearest points
        are not the same point."""
        p = self.src @ T[:3, :3].T + T[:3, 3]
        ns = self.src_n @ T[:3, :3].T
        d, j = self.tree.query(p, distance_upper_bound=SURFACE_DIST_MM)
        ok = np.isfinite(d)
        j = np.where(ok, j, 0)
        cos_v = np.cos(np.radians(SURFACE_VIEW_DEG))
        to_dst = -p / np.linalg.norm(p, axis=1, keepdims=True)
        to_src = T[:3, 3] - p
        to_src /= np.linalg.norm(to_src, axis=1, keepdims=True)
        nd = self.dst_n[j]
        ok &= (np.sum(ns * to_dst, 1) > cos_v) & (np.sum(ns * to_src, 1) > cos_v)
        ok &= (np.sum(nd * to_dst, 1) > cos_v) & (np.sum(nd * to_src, 1) > cos_v)
        ok &= np.sum(ns * nd, 1) > np.cos(np.radians(SURFACE_NORMAL_DEG))
        return np.nonzero(ok)[0], j[ok]

    def terms(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(information, gradient) of the pairs at T, about the origin (INFORMATION_CONVENTION):
        translation only, at the surfaces' centroid (a body is too small to hold a rotation: its
        rotational information is weak and biased by its shape; floor and faces hold those),
        cluster-robust H S^-1 H over SURFACE_CELL_MM cells, scaled by SURFACE_INFO_SCALE."""
        H0, g0 = np.zeros((6, 6)), np.zeros(6)
        if self.tree is None or len(self.src) < 10:
            return H0, g0
        i, j = self.frozen if self.frozen is not None else self._pairs(T)
        p = self.src[i] @ T[:3, :3].T + T[:3, 3]
        q, n = self.dst[j], self.dst_n[j]
        if len(p) < 30:
            self.n_used = 0
            return H0, g0
        r = np.sum((p - q) * n, axis=1)
        k = SURFACE_DIST_MM / 2
        w = np.where(np.abs(r) < k, (1 - (r / k) ** 2) ** 2, 0.0)
        self.n_used = int((w > 0).sum())
        self.rmse_mm = float(np.sqrt(np.mean(r[w > 0] ** 2))) if self.n_used else float("nan")
        s2 = max(self.rmse_mm, 2.0) ** 2
        c = (w[:, None] * p).sum(0) / max(w.sum(), 1e-12)
        J = n
        H = (J * w[:, None]).T @ J / s2
        gi = J * (w * r)[:, None] / s2
        _, inv = np.unique(np.floor(p / SURFACE_CELL_MM).astype(np.int64), axis=0,
                           return_inverse=True)
        G = np.zeros((int(inv.max()) + 1, 3))
        np.add.at(G, inv.ravel(), gi)
        S = G.T @ G + 0.25 * H
        A = H @ np.linalg.pinv(S)
        info_c, g_c = np.zeros((6, 6)), np.zeros(6)
        info_c[3:, 3:] = 0.5 * (A @ H + (A @ H).T) * SURFACE_INFO_SCALE
        g_c[3:] = A @ gi.sum(axis=0) * SURFACE_INFO_SCALE
        # about the origin: xi_c = (omega, v + omega x c), i.e. xi_c = M^-1 xi
        M = np.eye(6)
        M[3:, :3] = skew(c)
        Mi = np.linalg.inv(M)
        return Mi.T @ info_c @ Mi, Mi.T @ g_c


def align_planes(src: list[Plane], dst: list[Plane], T_start: np.ndarray, src_floor=None,
                 dst_floor=None, iterations: int = 20, surfaces: Surfaces | None = None
                 ) -> PlaneFit:
    """Gauss-Newton on SE(3) over matched vertical faces, the two floors, free-form surfaces
    seen at the same instant and a weak prior, re-matching the faces after each step."""
    T = np.array(T_start, float)
    if surfaces is not None:
        surfaces.frozen = None  # re-chosen from this start
    prior = np.diag([np.radians(PRIOR_DEG) ** -2] * 3 + [PRIOR_MM**-2] * 3)
    floors = src_floor is not None and dst_floor is not None
    matches: list[PlaneMatch] = []
    step = np.full(6, np.inf)
    it = 0
    while it < iterations:
        it += 1
        if surfaces is not None and it == iterations - FROZEN_ITERATIONS + 1:
            surfaces.freeze(T)
        matches = match_planes(src, dst, T)
        H, g = plane_information(src, dst, matches, T)
        if surfaces is not None:
            Hs, gs = surfaces.terms(T)
            H, g = H + Hs, g + gs
        if floors:
            e, J, C = plane_pair_terms(src_floor, dst_floor, T)
            Ci = np.linalg.inv(C)
            H, g = H + J.T @ Ci @ J, g + J.T @ Ci @ e
        g = g + prior @ se3_log(T @ np.linalg.inv(T_start))
        step = -np.linalg.solve(H + prior, g)
        T = se3_exp(step) @ T
        if np.degrees(np.abs(step[:3]).max()) < 1e-3 and np.abs(step[3:]).max() < 0.05:
            if surfaces is None or surfaces.frozen is not None:
                break
            it = max(it, iterations - FROZEN_ITERATIONS)  # settled: hold the pairs, finish
    matches = match_planes(src, dst, T)
    H, g = plane_information(src, dst, matches, T)
    H_faces = H.copy()
    if surfaces is not None:
        Hs, gs = surfaces.terms(T)
        H, g = H + Hs, g + gs
    T_faces = se3_exp(_truncated_solve(H, g)) @ T if H.any() else T.copy()
    fit = PlaneFit(T, T_faces, H, matches, it,
                   (float(np.degrees(np.linalg.norm(step[:3]))), float(np.linalg.norm(step[3:]))))
    fit.faces_information = H_faces
    total = sum(p.n_points for p in src)
    used = [m for m in matches if src[m.src].points_mm is not None]
    if used:
        d = np.concatenate([src[m.src].points_mm @ T[:3, :3].T @ dst[m.dst].normal
                            + T[:3, 3] @ dst[m.dst].normal + dst[m.dst].d_mm for m in used])
        fit.rmse_mm = float(np.sqrt(np.mean(d * d)))
    fit.src_points = sum(src[m.src].n_points for m in matches)
    fit.fitness = fit.src_points / total if total else 0.0
    if dst_floor is not None:
        fit.spread = horizontal_spread(H, dst_floor.normal)
    return fit


# --- the pair's refinement: floors, faces and people -----------------------------------

MIN_FITNESS = 0.05  # share of the source's face points on matched faces
MAX_INLIER_RMSE_MM = 20.0
MAX_MOVE_DEG = 4.0  # farther than this from the skeleton start is implausible
MAX_MOVE_MM = 200.0
CONVERGED_DEG = 0.01  # the last Gauss-Newton step must be smaller than this
CONVERGED_MM = 0.3
MIN_POINTS = 500
MIN_PERSON_POINTS = 300  # with no shared face, the people must give at least this many pairs
MIN_SPREAD = 0.15  # weaker horizontal direction / stronger the faces fix: below, say so
MIN_FLOOR_TILT_DEG = 0.02  # a floor plane is never taken as better than this (measured: 0.02 rms)
MIN_FLOOR_MM = 0.5  # ... and this (real depth has systematic errors of this order)
FLOOR_TOLERANCE_DEG = 10.0  # a sensor's floor must be within this of the skeleton's up


@dataclass
class PlanesResult:
    T: np.ndarray  # dst <- src, the refined transform (or the start when rejected)
    accepted: bool
    T_fit: np.ndarray | None = None  # what the refinement reached, accepted or not
    fitness: float = 0.0
    inlier_rmse_mm: float = float("nan")
    src_points: int = 0
    dst_points: int = 0
    frames: int = 0
    moved_deg: float = 0.0
    moved_mm: float = 0.0
    floor_aligned: bool = False
    reason: str = ""
    spread: float = 0.0  # weaker / stronger horizontal face direction seen by both
    note: str = ""  # accepted, with a caveat
    scales: list = field(default_factory=list)
    # the vertical faces' own measurement for the pose graph: T_faces with its 6x6 information
    # (graph.INFORMATION_CONVENTION)
    information: np.ndarray | None = None
    T_faces: np.ndarray | None = None
    faces: int = 0  # vertical faces matched
    faces_information: np.ndarray | None = None  # PlaneFit.faces_information
    person_points: int = 0  # points of people seen by both at once that were used


def floor_observation(sensor: str, points: np.ndarray, up_hint: np.ndarray):
    """The floor plane of a sensor's static depth with its uncertainty (a pose-graph floor
    factor, graph.FloorObservation), or None."""
    from kinfuse.calibrate.world import ransac_plane

    found = ransac_plane(points, up_hint)
    if found is None or found[2].sum() < 1000:
        return None
    P = np.asarray(points, float)
    # depth noise grows with the square of the distance: far floor points weigh less, and
    # each point is an inlier within 3 of its own sigmas (the foot of a wall or box, within
    # the RANSAC band, tilts an unweighted fit by a few hundredths of a degree)
    sigma = 1.5 + 1.5 * (np.linalg.norm(P, axis=1) / 1000.0) ** 2
    n, d = found[0], found[1]
    inl = found[2]
    for _ in range(3):
        pl = Plane.from_points(P[inl], n, sensor, weights=1.0 / sigma[inl] ** 2)
        n, d = pl.normal, pl.d_mm
        scale = np.sqrt(np.mean(((P[inl] @ n + d) / sigma[inl]) ** 2))
        inl = np.abs(P @ n + d) < np.maximum(3.0 * scale * sigma, 2.0)
        if inl.sum() < 1000:
            return None
    return Plane.from_points(P[inl], n, sensor, min_tilt_deg=MIN_FLOOR_TILT_DEG,
                             min_offset_mm=MIN_FLOOR_MM, weights=1.0 / sigma[inl] ** 2)


def align_floors(T: np.ndarray, src_floor, dst_floor) -> np.ndarray:
    """T corrected so that src's floor lands exactly on dst's (the smallest rotation that
    brings the normals together, about the point under the source, then the height)."""
    from scipy.spatial.transform import Rotation

    n_s = T[:3, :3] @ src_floor[0]
    n_d = dst_floor[0]
    axis = np.cross(n_s, n_d)
    angle = np.arctan2(np.linalg.norm(axis), n_s @ n_d)
    Rc = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle).as_matrix()
    pivot = T[:3, 3]  # the source sensor's centre: keep it in place while tilting
    T1 = make_transform(Rc @ T[:3, :3], Rc @ (T[:3, 3] - pivot) + pivot)
    # src floor in dst: n_d . p + d' = 0 with d' = d_s - n_d . t (rotation maps n_s to n_d)
    d_prime = src_floor[1] - n_d @ T1[:3, 3]
    T1[:3, 3] += (d_prime - dst_floor[1]) * n_d
    return T1


def as_plane(floor, sensor: str = ""):
    """A floor given as planes.Plane or as an (up normal, d) pair (then with the default
    floor uncertainty)."""
    if floor is None or isinstance(floor, Plane):
        return floor
    n, d = np.asarray(floor[0], float), float(floor[1])
    tilt = np.eye(2) * np.radians(MIN_FLOOR_TILT_DEG) ** 2
    return Plane(n, d, -d * n, tangents(n), tilt, MIN_FLOOR_MM, 0, float("nan"), sensor)


def refine_planes(src_pts: np.ndarray, dst_pts: np.ndarray, T_start: np.ndarray,
                  src_floor=None, dst_floor=None,
                  src_planes=None, dst_planes=None, src_person=None, dst_person=None,
                  surfaces=None) -> PlanesResult:
    """Refine `T_start` (dst <- src) on the two static clouds (see the module docstring).

    src_floor/dst_floor: each sensor's floor (planes.Plane or (up normal, d)) or None;
    src_planes/dst_planes: their vertical faces (planes.vertical_planes; found in the clouds
    when not given); src_person/dst_person: points of people both saw at the same instants
    (or `surfaces`, a Surfaces built from them earlier).
    """
    T_start = np.array(T_start, dtype=float)
    if len(src_pts) < MIN_POINTS or len(dst_pts) < MIN_POINTS:
        return PlanesResult(T_start, False, src_points=len(src_pts), dst_points=len(dst_pts),
                            reason=f"too few depth points near the person ({len(src_pts)} and "
                                f"{len(dst_pts)}, need {MIN_POINTS})")
    src_floor, dst_floor = as_plane(src_floor), as_plane(dst_floor)
    floors = src_floor is not None and dst_floor is not None
    if floors:
        tilt = np.degrees(np.arccos(np.clip((T_start[:3, :3] @ src_floor.normal)
                                            @ dst_floor.normal, -1, 1)))
        floors = tilt <= FLOOR_TOLERANCE_DEG
    if not floors:
        return PlanesResult(T_start, False, T_start.copy(),
                            reason="no common floor in the two sensors' depth to align on")
    if src_planes is None:
        src_planes = vertical_planes(src_pts, src_floor.normal)
    if dst_planes is None:
        dst_planes = vertical_planes(dst_pts, dst_floor.normal)
    T_floor = align_floors(T_start, (src_floor.normal, src_floor.d_mm),
                           (dst_floor.normal, dst_floor.d_mm))
    if (surfaces is None and src_person is not None and dst_person is not None
            and len(src_person) and len(dst_person)):
        surfaces = Surfaces(src_person, dst_person)
    fit = align_planes(src_planes, dst_planes, T_floor, src_floor, dst_floor,
                       surfaces=surfaces)
    res = PlanesResult(fit.T, True, fit.T.copy(), fit.fitness, fit.rmse_mm, fit.src_points,
                       sum(p.n_points for p in dst_planes), floor_aligned=True,
                       information=fit.information, spread=fit.spread)
    res.T_faces = fit.T_faces
    res.faces = len(fit.matches)
    res.faces_information = fit.faces_information
    last_deg, last_mm = fit.last_step
    converged = last_deg <= CONVERGED_DEG and last_mm <= CONVERGED_MM
    reason = None
    res.person_points = surfaces.n_used if surfaces is not None else 0
    if not fit.matches and res.person_points < MIN_PERSON_POINTS:
        reason = ("no vertical face (wall, box side) seen by both; put a few boxes where both "
                  "sensors see them")
    res = _judge(res, T_start, converged, last_deg, last_mm, 1.0 if reason is None else 0.0,
                 fit.rmse_mm, reason)
    if res.accepted and fit.spread < MIN_SPREAD:
        res.note = ("the faces both sensors see all face one way: the position along them "
                    "rests on the skeletons and on people both saw at once; objects with faces "
                    "at different angles help")
    if not res.accepted:
        res.T = T_floor  # the floor alignment alone: roll, pitch and height from depth
        res.information = None
    return res


def _judge(res, T_start, converged, last_deg, last_mm, fitness, rmse, reason):
    res.moved_deg, res.moved_mm = transform_error(res.T, T_start)
    if reason:
        res.reason = reason
    elif not np.all(np.isfinite(res.T)):
        res.reason = "the plane fit diverged (non-finite transform)"
    elif not converged:
        res.reason = (f"the plane fit did not converge (last step still moved {last_deg:.3f} deg, "
                      f"{last_mm:.2f} mm)")
    elif fitness < MIN_FITNESS:
        res.reason = f"too little overlap between the clouds (fitness {fitness:.2f} < {MIN_FITNESS})"
    elif not rmse <= MAX_INLIER_RMSE_MM:
        res.reason = f"inlier RMSE {rmse:.1f} mm > {MAX_INLIER_RMSE_MM:.0f} mm"
    elif res.moved_deg > MAX_MOVE_DEG or res.moved_mm > MAX_MOVE_MM:
        res.reason = (f"the plane fit moved implausibly far from the skeleton result "
                      f"({res.moved_deg:.1f} deg, {res.moved_mm:.0f} mm)")
    if res.reason:
        res.accepted = False
        res.T = np.array(T_start, dtype=float)
    return res
