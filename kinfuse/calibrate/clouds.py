"""A sensor's depth as point clouds around the reference person: the static scene (temporal
median of the depth frames), the person at instants both sensors captured, crops around them,
and the trimming of flying pixels at depth edges. Used by the ICP (icp.py) and the plane
matching (planes.py) refinements."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CROP_RADIUS_MM = 2000.0  # around the reference person's pelvis positions


@dataclass
class SensorCloud:
    """One sensor's static depth, in its own depth camera frame (mm)."""

    sensor: str
    points: np.ndarray  # (M, 3) float32, cropped around the reference person
    full: np.ndarray  # (K, 3) float32, the whole static scene (for the floor)
    frames: int = 0
    # the reference person per depth frame: times (K,), the depth images (every DEPTH_STRIDE-th
    # pixel, as `static_depth`), their pelvis (K, 3); `to_points(image)` unprojects an image
    person_t_usec: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    person_depth: list = field(default_factory=list, repr=False)
    person_pelvis_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    static_depth: np.ndarray | None = field(default=None, repr=False)
    to_points: object = None
    person_cache: dict = field(default_factory=dict, repr=False)
    # static points of people who stood still long enough to be in the static depth
    standing: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))

    @property
    def n_points(self) -> int:
        return len(self.points)


def static_depth(depths: list, stride: int = 2) -> np.ndarray:
    """Per-pixel temporal median of depth frames (every `stride`-th row and column), keeping
    only pixels valid and within noise of the median in at least half the frames: the static
    scene with the noise reduced and moving people gone. Returns float32 (H', W') mm, 0 invalid."""
    st = np.stack([d[::stride, ::stride] for d in depths]).astype(np.float32)
    st[st == 0] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels
            med = np.nanmedian(st, axis=0)
    z_m = np.nan_to_num(med) / 1000.0
    tol = np.maximum(30.0, 3.0 * (1.5 + 1.5 * z_m * z_m))  # ~3 sigma of Azure Kinect noise
    near = (np.abs(st - med) <= tol).sum(axis=0)
    return np.where(near >= 0.5 * len(depths), np.nan_to_num(med), 0.0).astype(np.float32)


SYNC_TOLERANCE_USEC = 20_000  # depth frames closer than this were taken at the same instant
PERSON_RADIUS_MM = 900.0  # foreground within this of the reference pelvis is that person


def foreground_depth(depth: np.ndarray, static: np.ndarray, stride: int = 2) -> np.ndarray:
    """What stood in front of the static scene in one frame (people), same layout as static."""
    d = depth[::stride, ::stride].astype(np.float32)
    z_m = d / 1000.0
    tol = np.maximum(50.0, 4.0 * (1.5 + 1.5 * z_m * z_m))
    fg = (d > 0) & ((static == 0) | (d < static - tol))
    return np.where(fg, d, 0.0).astype(np.float32)


STILL_MM = 40.0  # a person whose pelvis moved less than this between frames stood still
MIN_STILL_FRAMES = 3


def _person_points(cloud: SensorCloud, frames: list[int]) -> np.ndarray:
    """The person in some of a sensor's depth frames: one frame as it is, or the temporal median
    of frames in which they stood still (depth noise / ~sqrt(n): noisy points bias the normals
    and the nearest-point pairs of a round body)."""
    key = tuple(frames)
    cache = cloud.person_cache
    if key not in cache:  # a sensor's frames serve every pair it is in
        if len(frames) == 1:
            img = cloud.person_depth[frames[0]]
        else:  # where the person stood still every frame is valid: a plain median does
            img = np.median(np.stack([cloud.person_depth[k] for k in frames]), axis=0)
        fg = foreground_depth(img, cloud.static_depth, stride=1)
        pts = cloud.to_points(fg)
        cache[key] = crop_frame(pts, cloud.person_pelvis_mm[frames], PERSON_RADIUS_MM)
    return cache[key]


def synchronised_frames(src: SensorCloud, dst: SensorCloud,
                        tolerance_usec: int = SYNC_TOLERANCE_USEC) -> list[tuple[int, int]]:
    """(src frame, dst frame) index pairs of the reference person's depth frames that the two
    sensors took at the same instant (so both hold the same physical surfaces), in time order;
    each dst frame in at most one pair."""
    if not len(src.person_t_usec) or not len(dst.person_t_usec):
        return []
    j = np.searchsorted(dst.person_t_usec, src.person_t_usec)
    synced, used = [], set()
    for i, t in enumerate(src.person_t_usec):
        cand = [k for k in (j[i] - 1, j[i]) if 0 <= k < len(dst.person_t_usec)]
        if not cand:
            continue
        k = min(cand, key=lambda k: abs(int(dst.person_t_usec[k]) - int(t)))
        if abs(int(dst.person_t_usec[k]) - int(t)) <= tolerance_usec and k not in used:
            used.add(k)
            synced.append((i, k))
    return synced


def synchronised_person(src: SensorCloud, dst: SensorCloud,
                        tolerance_usec: int = SYNC_TOLERANCE_USEC):
    """The reference person from depth frames both sensors took at the same instant (the same
    physical surfaces in both), stacked: stretches where they stood still in both as one
    temporal median each, the other frames one by one. Returns (src points, dst points,
    number of synchronised frames)."""
    empty = np.zeros((0, 3))
    if src.to_points is None:
        return empty, empty, 0
    synced = synchronised_frames(src, dst, tolerance_usec)
    if not synced:
        return empty, empty, 0
    groups = [[synced[0]]]
    for i, k in synced[1:]:
        i0, k0 = groups[-1][0]
        still = (np.linalg.norm(src.person_pelvis_mm[i] - src.person_pelvis_mm[i0]) < STILL_MM
                 and np.linalg.norm(dst.person_pelvis_mm[k] - dst.person_pelvis_mm[k0])
                 < STILL_MM)
        if still:
            groups[-1].append((i, k))
        else:
            groups.append([(i, k)])
    sp, dp = [], []
    for g in groups:
        parts = [g] if len(g) >= MIN_STILL_FRAMES else [[f] for f in g]
        for part in parts:
            sp.append(_person_points(src, [i for i, _ in part]))
            dp.append(_person_points(dst, [k for _, k in part]))
    return np.concatenate(sp).astype(float), np.concatenate(dp).astype(float), len(synced)


STANDING_RADIUS_MM = 400.0  # horizontally around where someone stood: their body


def crop_standing(points_mm: np.ndarray, standing_mm: np.ndarray, up: np.ndarray,
                  radius_mm: float = STANDING_RADIUS_MM) -> np.ndarray:
    """Points within `radius_mm` horizontally of where people stood (their static bodies)."""
    from scipy.spatial import cKDTree

    if len(points_mm) == 0 or len(standing_mm) == 0:
        return points_mm[:0]
    up = np.asarray(up, float) / np.linalg.norm(up)
    flat = lambda X: X - np.outer(X @ up, up)  # noqa: E731
    d, _ = cKDTree(flat(np.asarray(standing_mm, float))).query(
        flat(np.asarray(points_mm, float)), distance_upper_bound=radius_mm)
    return points_mm[np.isfinite(d)]


def crop_frame(points_mm: np.ndarray, centres_mm: np.ndarray,
               radius_mm: float = CROP_RADIUS_MM) -> np.ndarray:
    """Points within `radius_mm` of any of the centres (K, 3) (the reference person's path)."""
    from scipy.spatial import cKDTree

    if len(points_mm) == 0 or len(centres_mm) == 0:
        return points_mm[:0]
    d, _ = cKDTree(np.atleast_2d(centres_mm)).query(points_mm, distance_upper_bound=radius_mm)
    return points_mm[np.isfinite(d)]


EDGE_JUMP_MM = 50.0  # a neighbour this much nearer or farther (or 3 % of the depth) is an edge
EDGE_JUMP_SHARE = 0.03


def trim_depth_edges(depth: np.ndarray) -> np.ndarray:
    """The depth image with every pixel at a depth discontinuity set to 0 (invalid).

    Time-of-flight pixels whose footprint straddles a silhouette (a person against the wall, a
    box edge) mix the two returns and read a depth in between: "flying pixels" that float in
    the air between foreground and background. They sit where a neighbour's depth jumps, so
    both sides of every jump larger than EDGE_JUMP_MM or EDGE_JUMP_SHARE of the depth are
    dropped (the band of mixed pixels with them), and so are pixels next to invalid ones (the
    sensor invalidates only some of the mixed pixels). A mixed pixel in a smaller jump is at
    most that far off a real surface. A floor seen at a grazing angle changes by under 3 % of
    its depth between neighbouring pixels (NFOV 2x2 binned, every other pixel: ~0.007 rad
    apart, 2.6 % at 5.5 m from a sensor 1.5 m high), so it is kept."""
    d = np.asarray(depth, np.float32)
    valid = d > 0
    edge = np.zeros(d.shape, bool)
    thr = np.maximum(EDGE_JUMP_MM, EDGE_JUMP_SHARE * d)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        a, b = tuple(a), tuple(b)
        jump = (np.abs(d[a] - d[b]) > np.minimum(thr[a], thr[b])) | (valid[a] != valid[b])
        edge[a] |= jump
        edge[b] |= jump
    return np.where(edge, 0, depth).astype(np.asarray(depth).dtype)
