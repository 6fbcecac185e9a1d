"""Time sanity: each sensor's clock offset estimated from how the people it sees move.

The same person moves the same way in every sensor at the same instant. For each sensor against
the reference, every pair of tracks (one body id of each, placed in the world with the
extrinsics) is compared over candidate lags: the other track is resampled (linear interpolation)
at the reference's instants shifted by the lag, and the cost is the mean distance between the
two, over features that do not change when a tracker swaps left and right (midline joints and
the midpoints of each left/right pair: real trackers mirror people seen from behind, DESIGN.md).
The lag that minimises the pooled cost of the pairs that look like one person, refined to
2 ms, is the sensor's offset error; the estimate is trusted only where the cost curve has
a clear minimum (someone standing still gives a flat curve and no estimate). It reads a
bounded sample, the streams' first 20 s (longer only while the motion cannot tell yet; see
SAMPLE_USEC), and keeps those frames for fusing, so every input is parsed once.

Real behaviour relied on: hardware-synchronised Azure Kinects share a clock up to a constant
offset (the header's, or --time-offset), so one lag per sensor explains the whole recording; a
wrong offset shows as the same motion arriving early or late (1 s wrong merged silently,
200 ms wrong put the fused wrist 43 mm off the master's).

Hand-written: scipy.signal.correlate needs uniformly sampled, gap-free, single-channel series;
body tracks have gaps, id restarts and 3-D multi-joint samples, so the cost is computed directly
(a few hundred lags x a few track pairs, vectorised over blocks of lags, time and joints).
"""

from __future__ import annotations

import collections
import warnings
from dataclasses import dataclass

import numpy as np

from kinfuse.errors import FormatError
from kinfuse.skeleton import Confidence, JointSet

# The sample the estimate reads: the first SAMPLE_USEC of each stream, doubled while the motion
# cannot tell the offset yet, up to MAX_SAMPLE_USEC; the frames read are kept for fusing
# (Lookahead), so no input is parsed twice. Real behaviour relied on: the lag search needs track
# pairs that overlap MIN_OVERLAP (2 s) at every lag up to DEFAULT_MAX_LAG_USEC (3 s), and the
# minimum must rest on several movements, not one: people in a tracked room walk a few steps
# before turning and repeat an exercise every 2-4 s, so 20 s holds several of either per pair.
# Where the first seconds hold nobody two sensors see, or only people standing still (a
# session's start: people walk in and wait), the sample grows until someone moves in view of
# two sensors; nobody doing so for two minutes gives no estimate from motion at any length.
SAMPLE_USEC = 20_000_000
MAX_SAMPLE_USEC = 120_000_000
DEFAULT_MAX_LAG_USEC = 3_000_000  # offsets beyond 3 s are not a wrong constant, they are a bug
MIN_OVERLAP = 60  # samples (2 s at 30 Hz) a track pair must share to be compared
PAIR_GATE_MM = 250.0  # one person in two calibrated sensors: midline features this close
SMOOTH_SAMPLES = 5  # 1/6 s at 30 Hz: keeps squats and steps, drops per-frame tracker noise
CLIP_MM = 500.0  # per-instant distances are clipped: one bad instant cannot dominate
MIN_CONTRAST_MM = 15.0  # the cost at the best lag must be this far below the typical lag's
# A sample stops growing once every sensor's best lag stands out this clearly (twice the least
# contrast trusted at all): a margin against a short sample's noise deciding the minimum.
CONFIDENT_CONTRAST_MM = 2 * MIN_CONTRAST_MM
CONFIDENT_PAIRS = 2  # ... from two track pairs at least: one pair can be two people who met


@dataclass
class OffsetEstimate:
    """What the motion says about one sensor's offset against the reference.

    given_usec: the offset the streams/--time-offset gave; error_usec: what to add to it (None
    when the motion could not tell); pairs: track pairs that were one person; contrast_mm: how
    far the best lag's cost is below the median lag's; cost_mm at the best lag."""

    sensor: str
    given_usec: int
    error_usec: int | None = None
    pairs: int = 0
    contrast_mm: float = 0.0
    cost_mm: float = float("nan")
    reason: str = ""

    @property
    def estimated_usec(self) -> int | None:
        return None if self.error_usec is None else self.given_usec + self.error_usec

    def as_dict(self) -> dict:
        return {"given_usec": self.given_usec, "estimated_usec": self.estimated_usec,
                "error_usec": self.error_usec, "pairs": self.pairs,
                "contrast_mm": round(self.contrast_mm, 1),
                "cost_mm": None if np.isnan(self.cost_mm) else round(self.cost_mm, 1),
                "reason": self.reason}


# The joints that move most in squats, lunges, arm raises and steps, and the trunk (hands,
# feet and face add little motion and most of the tracker's noise).
_FEATURE_WORDS = ("pelvis", "spinebase", "spinechest", "spineshoulder", "neck", "head", "wrist",
                  "elbow", "knee", "ankle", "shoulder", "hip")


def mirror_free_features(joint_set: JointSet) -> tuple[np.ndarray, np.ndarray]:
    """Joint index pairs (a, b) whose midpoint is the same whichever way left and right are
    labelled: midline joints with themselves, left/right pairs once (the joints of
    _FEATURE_WORDS where the joint set has them, else all)."""
    j = np.arange(joint_set.n_joints)
    m = joint_set.mirror
    keep = j <= m
    names = [n.lower().replace("_", "") for n in joint_set.joint_names]
    chosen = keep & np.array([any(w in n for w in _FEATURE_WORDS) for n in names])
    if chosen.sum() >= 4:
        keep = chosen
    return j[keep], m[keep]


class TrackRecorder:
    """Collects, per body id, master times and mirror-free features (in the world) of one
    sensor's first `window_usec` of frames.

    Frames are kept as they come (references, no copy) and turned into features a block of
    BLOCK_FRAMES at a time: a few numpy calls per block instead of per frame."""

    BLOCK_FRAMES = 64

    def __init__(self, joint_set: JointSet, sensor_to_world: np.ndarray,
                 window_usec: int = SAMPLE_USEC):
        self.a, self.b = mirror_free_features(joint_set)
        T = np.asarray(sensor_to_world, float)
        self.R, self.t = T[:3, :3], T[:3, 3]
        self.window_usec = window_usec
        self.first: int | None = None
        self._chunks: dict[int, list] = {}  # body id -> [(times (n,), features (n, F, 3))]
        self._block: list = []  # frames with bodies not yet in _chunks
        self.frames = 0

    def add(self, t_usec: int, ids: np.ndarray, positions_mm: np.ndarray,
            confidence: np.ndarray) -> bool:
        """Take one frame (times on the master clock); False once past the window."""
        if self.first is None:
            self.first = t_usec
        if t_usec - self.first > self.window_usec:
            return False
        self.frames += 1
        if len(ids):
            self._block.append((t_usec, ids, positions_mm, confidence))
            if len(self._block) >= self.BLOCK_FRAMES:
                self._flush()
        return True

    def _flush(self) -> None:
        """The block's frames -> per body id, its times and features (sensor frame, NaN where
        a joint of the pair is not confident), in frame order."""
        block, self._block = self._block, []
        if not block:
            return
        counts = [len(ids) for _, ids, _, _ in block]
        t = np.repeat(np.array([b[0] for b in block], np.int64), counts)
        ids = np.concatenate([b[1] for b in block])
        pos = np.concatenate([b[2] for b in block])
        conf = np.concatenate([b[3] for b in block])
        ok = (conf[:, self.a] >= Confidence.LOW) & (conf[:, self.b] >= Confidence.LOW)
        mid = 0.5 * (pos[:, self.a] + pos[:, self.b])
        mid[~ok] = np.nan  # to the world in one product per track, in tracks()
        order = np.argsort(ids, kind="stable")  # per id, frame order kept
        ids_sorted = ids[order]
        starts = np.flatnonzero(np.r_[True, ids_sorted[1:] != ids_sorted[:-1]])
        ends = np.r_[starts[1:], len(ids)]
        # ids new to the recorder go in by first appearance, as frame-by-frame adding would
        for g in np.argsort(order[starts], kind="stable").tolist():
            rows = order[starts[g]:ends[g]]
            self._chunks.setdefault(int(ids_sorted[starts[g]]), []).append((t[rows], mid[rows]))

    def tracks(self, min_samples: int = MIN_OVERLAP) -> list[tuple[np.ndarray, np.ndarray]]:
        """(times (n,), features (n, F, 3)) per body id seen at least min_samples times."""
        self._flush()
        out = []
        for chunks in self._chunks.values():
            if sum(len(c[0]) for c in chunks) >= min_samples:
                world = np.concatenate([c[1] for c in chunks]) @ self.R.T + self.t
                out.append((np.concatenate([c[0] for c in chunks]), _smooth(world)))
        return out


def _smooth(X: np.ndarray, width: int = SMOOTH_SAMPLES) -> np.ndarray:
    """Box-filtered features (NaN-aware) over `width` samples. Both sides are smoothed alike, so
    interpolating one of them between samples (a lag of part of a frame) no longer averages its
    noise away more than the other's: without it the best lag leans to half a frame."""
    ok = ~np.isnan(X)
    k = np.ones(width)
    # one np.convolve per feature coordinate (a few dozen), as columns of (n, F*3)
    vals = np.where(ok, X, 0.0).reshape(len(X), -1).T
    mask = ok.astype(float).reshape(len(X), -1).T
    num = np.stack([np.convolve(c, k, "same") for c in vals], -1).reshape(X.shape)
    den = np.stack([np.convolve(c, k, "same") for c in mask], -1).reshape(X.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def _resample(t: np.ndarray, X: np.ndarray, q: np.ndarray, max_gap_usec: float,
              dX: np.ndarray | None = None) -> np.ndarray:
    """X (n, F, 3) sampled at times t (increasing), linearly interpolated at q (any shape);
    NaN outside the track or across gaps longer than max_gap_usec. dX: X[1:] - X[:-1] when the
    caller has it (one gather less per call)."""
    if len(t) < 2:
        return np.full(np.shape(q) + X.shape[1:], np.nan)
    i = np.searchsorted(t, q, side="right")
    inside = (i > 0) & (i < len(t))
    i = np.clip(i, 1, len(t) - 1) - 1
    t0, t1 = t[i], t[i + 1]
    inside &= (t1 - t0) <= max_gap_usec
    w = ((q - t0) / np.maximum(t1 - t0, 1))[..., None, None]
    if dX is None:
        dX = X[1:] - X[:-1]
    out = X[i] + w * dX[i]
    out[~inside] = np.nan
    return out


def _distance(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """|A - B| over the last axis (3): the squares added one coordinate at a time, the same
    numbers as ((A - B) ** 2).sum(-1) at a fifth of its time (numpy's reduction over an axis
    of 3 is slow)."""
    D = A - B
    return np.sqrt(D[..., 0] ** 2 + D[..., 1] ** 2 + D[..., 2] ** 2)


# Lags of one _pair_cost block: its arrays stay near a million numbers (8 MB) whatever the
# sample's length.
_BLOCK_VALUES = 1 << 20


def _pair_cost(ref, other, lags: np.ndarray, max_gap_usec: float, decimate: int = 1):
    """Per lag: mean clipped feature distance between the reference track (every `decimate`-th
    sample) and the other track shifted by the lag (other's time t - lag against reference time
    t), and how many reference samples that covers. Vectorised over blocks of lags."""
    tr, Xr = ref
    to, Xo = other
    cost = np.full(len(lags), np.nan)
    used = np.zeros(len(lags), np.int64)
    lo, hi = to[0] + lags.min(), to[-1] + lags.max()
    sel = (tr >= lo) & (tr <= hi)
    if sel.sum() < MIN_OVERLAP:
        return cost, used
    tr, Xr = tr[sel][::decimate], Xr[sel][::decimate]
    need = max(MIN_OVERLAP // decimate, 2)
    step = max(1, _BLOCK_VALUES // max(Xr.size, 1))
    dXo = np.diff(Xo, axis=0)
    for k0 in range(0, len(lags), step):
        block = lags[k0:k0 + step]
        Y = _resample(to, Xo, tr[None, :] - block[:, None], max_gap_usec, dXo)  # (L, n, F, 3)
        d = _distance(Xr, Y)  # (L, n, F), NaN where either is missing
        ok = ~np.isnan(d)
        cnt = ok.sum(-1)
        good = cnt > 0
        n = good.sum(-1)
        per_t = np.minimum(np.where(ok, d, 0.0).sum(-1) / np.maximum(cnt, 1), CLIP_MM)
        for k in np.flatnonzero(n >= need).tolist():
            cost[k0 + k] = per_t[k][good[k]].mean()  # the mean of those instants alone
            used[k0 + k] = n[k] * decimate
    return cost, used


def _centroid(track) -> tuple[np.ndarray, np.ndarray]:
    """(times, mean of the features per sample (n, 1, 3), NaN where none is confident)."""
    t, X = track
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: nothing confident
        return t, (np.nanmean(X, axis=1, keepdims=True) if X.size else X)


def _rough_min(ref, other, lags: np.ndarray, max_gap_usec: float) -> float:
    """The smallest mean distance between two tracks' centroids (_centroid; every 10th
    reference instant) over the lags, all lags at once: a cheap test of whether they can be one
    person."""
    tr, cr = ref
    to, co = other
    tr, cr = tr[::10], cr[::10]
    Y = _resample(to, co, tr[None] - lags[:, None], max_gap_usec)  # (L, n, 1, 3)
    d = _distance(cr[None], Y)[..., 0]  # (L, n)
    ok = ~np.isnan(d)
    n = ok.sum(1)
    m = np.where(n >= max(MIN_OVERLAP // 10, 2),
                 np.minimum(np.where(ok, d, 0.0), CLIP_MM).sum(1) / np.maximum(n, 1), np.inf)
    return float(m.min()) if len(m) else np.inf


def estimate_offset(ref_tracks, other_tracks, sensor: str, given_usec: int, period_usec: float,
                    max_lag_usec: float = DEFAULT_MAX_LAG_USEC) -> OffsetEstimate:
    """The lag (usec, to add to the other sensor's offset) that best lines up its tracks with the
    reference's: a coarse search every frame over +-max_lag, then 2 ms steps around the best."""
    est = OffsetEstimate(sensor, int(given_usec))
    if not ref_tracks or not other_tracks:
        est.reason = "no tracks long enough in both sensors"
        return est
    max_gap = 2.5 * period_usec
    step = period_usec  # smoothed tracks: the cost changes little within a frame
    n = int(max_lag_usec // step)
    coarse = np.arange(-n, n + 1) * step
    curves = []  # per plausible pair: (cost over the coarse lags, weight)
    pairs = []
    rough = coarse[::6]  # every 3 frames: a person moves < 0.1 m in between
    ref_centroids = [_centroid(a) for a in ref_tracks]
    other_centroids = [_centroid(b) for b in other_tracks]
    for a, ca in zip(ref_tracks, ref_centroids, strict=True):
        for b, cb in zip(other_tracks, other_centroids, strict=True):
            if _rough_min(ca, cb, rough, max_gap) > PAIR_GATE_MM + 100.0:
                continue  # never near each other at any lag: two different people
            c, used = _pair_cost(a, b, coarse, max_gap, decimate=4)
            if np.isnan(c).all() or np.nanmin(c) > PAIR_GATE_MM:
                continue
            curves.append((c, used))
            pairs.append((a, b))
    if not curves:
        est.reason = "no track pair close enough to be one person at any lag"
        return est
    pooled = _pool(curves)
    if np.isnan(pooled).all():
        est.reason = "no lag where the pairs overlap"
        return est
    k = int(np.nanargmin(pooled))
    est.contrast_mm = float(np.nanmedian(pooled) - pooled[k])
    est.pairs = len(pairs)
    if est.contrast_mm < MIN_CONTRAST_MM:
        est.reason = "too little motion to tell (the cost hardly changes with the lag)"
        est.cost_mm = float(pooled[k])
        return est
    fine = coarse[k] + np.arange(-step, step + 1, 2000.0)
    fc = _pool([_pair_cost(a, b, fine, max_gap) for a, b in pairs])
    if np.isnan(fc).all():
        best = coarse[k]
        est.cost_mm = float(pooled[k])
    else:
        i = int(np.nanargmin(fc))
        best = fine[i]
        est.cost_mm = float(fc[i])
    est.error_usec = int(round(best))
    return est


def _pool(curves) -> np.ndarray:
    """Pairs' cost curves into one: per lag the sample-weighted mean over the pairs defined
    there, each pair's cost capped at the pair gate (a wrong pair adds a constant, not a dip)."""
    num = np.zeros(len(curves[0][0]))
    den = np.zeros_like(num)
    for c, used in curves:
        ok = ~np.isnan(c)
        num[ok] += np.minimum(c[ok], PAIR_GATE_MM) * used[ok]
        den[ok] += used[ok]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def estimate_offsets(recorders: dict[str, TrackRecorder], given: dict[str, int], reference: str,
                     period_usec: float,
                     max_lag_usec: float = DEFAULT_MAX_LAG_USEC) -> dict[str, OffsetEstimate]:
    """Every sensor's estimate against the reference (whose own error is 0 by definition)."""
    ref_tracks = recorders[reference].tracks()
    out = {reference: OffsetEstimate(reference, int(given.get(reference, 0)), 0,
                                     reason="reference")}
    for s, rec in recorders.items():
        if s == reference:
            continue
        out[s] = estimate_offset(ref_tracks, rec.tracks(), s, int(given.get(s, 0)), period_usec,
                                 max_lag_usec)
    return out


class Lookahead:
    """A body stream whose first frames are read ahead (by the offset estimate) and kept, then
    iterated from its first frame again: the file is read and parsed once. A reader's error
    while reading ahead is raised again where it happened, after the frames before it."""

    def __init__(self, stream):
        self.stream = stream
        self.info = stream.info
        self._it = iter(stream)
        self._kept: collections.deque = collections.deque()
        self._error: Exception | None = None
        self._done = False

    def read(self):
        """The next frame (kept for the iteration), or None at the end or at damage."""
        if self._done:
            return None
        try:
            frame = next(self._it)
        except StopIteration:
            self._done = True
            return None
        except FormatError as e:  # the frames before still count; fusing reports the damage
            self._done, self._error = True, e
            return None
        self._kept.append(frame)
        return frame

    def __iter__(self):
        kept = self._kept
        while kept:
            yield kept.popleft()
        if self._error is not None:
            raise self._error
        if not self._done:
            yield from self._it


def measure_offsets(streams, sensor_to_world: dict, given: dict[str, int], reference: str,
                    sample_usec: int = SAMPLE_USEC, max_sample_usec: int = MAX_SAMPLE_USEC,
                    max_lag_usec: float = DEFAULT_MAX_LAG_USEC) -> dict[str, OffsetEstimate]:
    """Estimate every sensor's offset error against `reference` from the first `sample_usec`
    of each body stream (Lookahead, or any fresh stream), on the master clock with the `given`
    offsets; the sample doubles, up to `max_sample_usec`, until every estimate is confident
    (CONFIDENT_CONTRAST_MM) or the streams end."""
    readers = []
    recorders: dict[str, TrackRecorder] = {}
    for stream in streams:
        info = stream.info
        rec = recorders[info.sensor] = TrackRecorder(info.joint_set,
                                                     sensor_to_world[info.sensor], sample_usec)
        it = stream.read if isinstance(stream, Lookahead) else _reader(stream)
        readers.append(_Sampler(rec, it, int(given.get(info.sensor, 0)), info))
    window = sample_usec
    while True:
        for r in readers:
            r.fill(window)
        ref = next(r for r in readers if r.info.sensor == reference)
        period = ((ref.last - ref.first) / (ref.rec.frames - 1) if ref.rec.frames > 1
                  else 1e6 / 30.0)
        if not period > 0:
            period = 1e6 / 30.0
        estimates = estimate_offsets(recorders, given, reference, period, max_lag_usec)
        confident = all(e.error_usec is not None and e.contrast_mm >= CONFIDENT_CONTRAST_MM
                        and e.pairs >= CONFIDENT_PAIRS
                        for s, e in estimates.items() if s != reference)
        if confident or window >= max_sample_usec or all(r.ended for r in readers):
            return estimates
        window = min(2 * window, max_sample_usec)


def _reader(stream):
    it = iter(stream)

    def read():
        try:
            return next(it, None)
        except FormatError:
            return None
    return read


class _Sampler:
    """Feeds one stream's frames, on the master clock, to its TrackRecorder up to a window."""

    def __init__(self, rec: TrackRecorder, read, offset_usec: int, info):
        self.rec, self.read, self.offset, self.info = rec, read, offset_usec, info
        self.step = 1e6 / info.rate_hz
        self.index = 0
        self.pending = None  # the first frame past the window so far: (t, frame)
        self.ended = False
        self.first = self.last = None

    def fill(self, window_usec: int) -> None:
        self.rec.window_usec = window_usec
        while not self.ended:
            if self.pending is None:
                f = self.read()
                if f is None:
                    self.ended = True
                    return
                t = (int(f.timestamp_usec) if self.info.has_timestamps
                     else int(round(self.index * self.step))) + self.offset
                self.index += 1
                self.pending = (t, f)
            t, f = self.pending
            if not self.rec.add(t, f.ids, f.positions_mm, f.confidence):
                return  # past the window: kept for a longer one
            self.pending = None
            self.first = t if self.first is None else self.first
            self.last = t
