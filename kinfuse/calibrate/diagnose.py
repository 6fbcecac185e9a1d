"""Why a skeleton fit does not fit: a time offset between the streams, mirrored streams, or two
different people paired. Each is tested, not guessed:

- time offset: body shape signals that no rigid transform changes (each joint's distance to the
  pelvis, left and right summed so that a flip does not change them, and the pelvis speed) are
  cross-correlated between the two tracks over every lag up to MAX_LAG_S; the best lags are then
  re-fitted with the source shifted. A lag whose fit is much better names the offset. Real
  recordings with a 1 s offset gave a 182 mm residual where aligned ones fit to a few tens.
- mirrored streams: a fit that may reflect (det -1) explains a stream whose x axis was flipped by
  its writer; a rotation cannot.
- otherwise the bodies paired are not the same person (or not one rigid scene).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.calibrate.bodies import SensorBodies, interpolate_track
from kinfuse.calibrate.fit import centre_joints, fit_rigid, residuals_mm, resolve_flips
from kinfuse.skeleton import Confidence

GRID_USEC = 33_333  # the tracker's 30 Hz: the finest lag the streams can tell apart
MAX_LAG_S = 15.0  # a clock left unset differs by far more; a forgotten offset by seconds
MIN_OVERLAP = 60  # grid samples (2 s) of both tracks at a lag to compare them there
MIN_OVERLAP_FRACTION = 0.4  # ... and this much of the shorter track: short overlaps are noise
SPEED_SPAN = 6
MIN_LAG_USEC = 100_000  # a wired-sync delay (160 us steps) or a frame or two is not an offset
BETTER_RATIO = 0.6  # the shifted (or mirrored) fit must cut the residual to this fraction
PLAUSIBLE_MM = 80.0  # ... and fit like the same person does (associate.SEED_RESIDUAL_MM)


@dataclass
class Misfit:
    """What a re-fit found: the residual as paired, and what explains it better, if anything."""

    residual_mm: float
    lag_usec: int = 0  # src + lag = dst (the source's clock is behind by this much)
    lag_residual_mm: float = float("nan")
    mirrored_residual_mm: float = float("nan")

    @property
    def offset(self) -> bool:
        return (abs(self.lag_usec) >= MIN_LAG_USEC and self.lag_residual_mm <= PLAUSIBLE_MM
                and self.lag_residual_mm < BETTER_RATIO * self.residual_mm
                and not self.lag_residual_mm > self.mirrored_residual_mm)

    @property
    def mirrored(self) -> bool:
        return (self.mirrored_residual_mm <= PLAUSIBLE_MM
                and self.mirrored_residual_mm < BETTER_RATIO * self.residual_mm)


def _signals(b: SensorBodies, rows: slice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(grid index (N,), signals (N, K), valid (N, K)) of one track on the 30 Hz grid: per
    left/right joint pair the sum and the absolute difference of their distances to the pelvis
    (a flip swaps the two, a rigid transform changes neither), and the pelvis speed over 6
    frames (the tracker's ~10 mm jitter swamps a frame-to-frame speed)."""
    js = b.joint_set
    P = b.positions_mm[rows]
    C = b.confidence[rows] >= Confidence.MEDIUM
    pel = js.pelvis_index
    d = np.linalg.norm(P - P[:, pel:pel + 1], axis=-1)  # (N, J)
    ok = C & C[:, pel:pel + 1]
    side = np.nonzero(js.mirror > np.arange(js.n_joints))[0]  # one of each left/right pair
    dl, dr = d[:, side], d[:, js.mirror[side]]
    pair_ok = ok[:, side] & ok[:, js.mirror[side]]
    k = np.rint(b.t_usec[rows] / GRID_USEC).astype(np.int64)
    speed = np.zeros(len(k))
    speed_ok = np.zeros(len(k), bool)
    h = SPEED_SPAN // 2
    if len(k) > SPEED_SPAN:
        dk = np.maximum(k[2 * h:] - k[:-2 * h], 1)
        speed[h:-h] = np.linalg.norm(P[2 * h:, pel] - P[:-2 * h, pel], axis=-1) / dk
        speed_ok[h:-h] = C[2 * h:, pel] & C[:-2 * h, pel] & (dk <= 2 * SPEED_SPAN)
    sig = np.column_stack([dl + dr, np.abs(dl - dr), speed])
    valid = np.column_stack([pair_ok, pair_ok, speed_ok])
    return k, sig, valid


def _gridded(k, sig, valid, k0, n):
    x = np.zeros((n, sig.shape[1]))
    m = np.zeros((n, sig.shape[1]))
    idx = k - k0
    x[idx] = np.where(valid, sig, 0.0)
    m[idx] = valid
    for j in range(sig.shape[1]):  # standardise each signal over its valid samples
        v = m[:, j] > 0
        if v.sum() > 2:
            mu, sd = x[v, j].mean(), x[v, j].std()
            x[:, j] = np.where(v, (x[:, j] - mu) / max(sd, 1e-6), 0.0)
    return x, m


def _xcorr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_i a[i] b[i + s] for every s from -(len(a) - 1) to len(b) - 1, over columns summed."""
    n = len(a) + len(b) - 1
    size = 1 << int(np.ceil(np.log2(max(n, 2))))
    fa = np.fft.rfft(a[::-1], size, axis=0)
    fb = np.fft.rfft(b, size, axis=0)
    return np.fft.irfft(fa * fb, size, axis=0)[:n].sum(axis=1)


def candidate_lags(src: SensorBodies, src_rows: slice, dst: SensorBodies, dst_rows: slice,
                   n_best: int = 3) -> list[int]:
    """The lags (usec, src + lag = dst) at which the two tracks' body shape signals agree best."""
    ks, ss, vs = _signals(src, src_rows)
    kd, sd, vd = _signals(dst, dst_rows)
    if len(ks) < MIN_OVERLAP or len(kd) < MIN_OVERLAP:
        return []
    a, ma = _gridded(ks, ss, vs, ks.min(), int(ks.max() - ks.min()) + 1)
    b, mb = _gridded(kd, sd, vd, kd.min(), int(kd.max() - kd.min()) + 1)
    num = _xcorr(a, b)
    cnt = _xcorr(ma, mb)
    shifts = np.arange(-(len(a) - 1), len(b)) + (kd.min() - ks.min())  # in grid steps
    samples = _xcorr(ma[:, :1] > 0, mb[:, :1] > 0)
    max_lag = MAX_LAG_S * 1e6 / GRID_USEC
    need = max(MIN_OVERLAP, MIN_OVERLAP_FRACTION * min(len(ks), len(kd)))
    ok = (samples >= need) & (np.abs(shifts) <= max_lag) & (cnt > 0)
    if not ok.any():
        return []
    score = np.where(ok, num / np.maximum(cnt, 1), -np.inf)
    out = []
    for i in np.argsort(-score):
        if not np.isfinite(score[i]) or len(out) >= n_best:
            break
        if all(abs(shifts[i] - o) > 5 for o in out):  # distinct peaks, not one peak's shoulders
            out.append(int(shifts[i]))
    return [s * GRID_USEC for s in out]


def pair_residual(src: SensorBodies, src_rows: slice, dst: SensorBodies, dst_rows: slice,
                  lag_usec: int = 0, reflect: bool = False, smooth: bool = False) -> float:
    """Median joint residual (mm) of the best rigid fit of src's track, shifted by `lag_usec`,
    onto dst's at dst's times (left/right relabelled per frame where that fits better). With
    `reflect` the source is mirrored (x -> -x) first. With `smooth`, the mean square of the
    residuals clipped at 3 medians instead (mm^2): noise^2 + (speed x lag error)^2, a parabola
    in the lag, for _refine_lag."""
    js = dst.joint_set
    td = dst.t_usec[dst_rows]
    valid, pos, _q, conf = interpolate_track(src, src_rows, td - lag_usec)
    if valid.sum() < MIN_OVERLAP // 2:
        return float("inf")
    if reflect:
        pos = pos * np.array([-1.0, 1.0, 1.0])
    d_pos = dst.positions_mm[dst_rows][valid]
    w = ((conf[valid] >= Confidence.MEDIUM)
         & (dst.confidence[dst_rows][valid] >= Confidence.MEDIUM)).astype(float)
    pos = pos[valid]
    centre = centre_joints(js)
    try:
        T0, _ = fit_rigid(pos[:, centre], d_pos[:, centre], w[:, centre], iterations=4)
        s2, w2, _ = resolve_flips(T0, pos, d_pos, w, js.mirror)
        T, _ = fit_rigid(s2, d_pos, w2, iterations=4)
    except Exception:  # too few joints: nothing fits
        return float("inf")
    r = residuals_mm(T, s2, d_pos)[w2 > 0]
    if not len(r):
        return float("inf")
    med = float(np.median(r))
    return float(np.mean(np.minimum(r, 3 * med) ** 2)) if smooth else med


def _refine_lag(src, src_rows, dst, dst_rows, residual: float, lag: int) -> tuple[float, int]:
    """The lag to a few ms: residuals a whole frame apart around the grid's best, and the
    vertex of the parabola through them. Whole frames: at a fraction
    of a frame the interpolation averages two noisy samples, which lowers the residual there
    and would pull every estimate to half a frame."""
    step = GRID_USEC
    lags = lag + step * np.arange(-2, 3)
    res = np.array([pair_residual(src, src_rows, dst, dst_rows, int(x), smooth=True)
                    for x in lags])
    i = int(np.argmin(res))
    best = int(lags[i])
    if 0 < i < len(lags) - 1:  # least-squares parabola through all five: steadier than three
        a, b, _c = np.polyfit((lags - lag) / step, res, 2)
        if a > 0:
            best = int(round(lag + np.clip(-b / (2 * a), -2, 2) * step))
    return pair_residual(src, src_rows, dst, dst_rows, best), best


def diagnose(src: SensorBodies, src_rows: slice, dst: SensorBodies, dst_rows: slice,
             residual_mm: float | None = None, mirror: bool = True) -> Misfit:
    """Re-fit one track pair at its best lags and (with `mirror`) mirrored; see the module
    docstring."""
    base = pair_residual(src, src_rows, dst, dst_rows) if residual_mm is None else residual_mm
    m = Misfit(base)
    best = (float("inf"), 0)
    for lag in candidate_lags(src, src_rows, dst, dst_rows):
        if abs(lag) < MIN_LAG_USEC:
            continue
        best = min(best, (pair_residual(src, src_rows, dst, dst_rows, lag), lag))
    if best[0] <= PLAUSIBLE_MM and best[0] < BETTER_RATIO * base:  # worth knowing to a few ms
        best = _refine_lag(src, src_rows, dst, dst_rows, *best)
    if np.isfinite(best[0]):
        m.lag_residual_mm, m.lag_usec = best
    if mirror:
        m.mirrored_residual_mm = pair_residual(src, src_rows, dst, dst_rows, reflect=True)
    return m


def explain(m: Misfit, pair: str, src: SensorBodies | None = None) -> str:
    """One line: what the misfit looks like and what to fix (`src`: the shifted stream)."""
    if m.offset:
        s = m.lag_usec / 1e6
        name = src.sensor if src is not None else "SENSOR"
        fix = (src.time_offset_usec if src is not None else 0) + m.lag_usec
        return (f"{pair}: the streams look {abs(s):.2f} s apart ({name}'s skeletons fit with a "
                f"median residual of {m.lag_residual_mm:.0f} mm shifted by {s:+.2f} s, "
                f"{m.residual_mm:.0f} mm as recorded): pass --time-offset {name}={fix} to "
                "calibrate and fuse, or fix the clocks (wired sync)")
    if m.mirrored:
        return (f"{pair}: the streams look mirrored (a reflected fit leaves "
                f"{m.mirrored_residual_mm:.0f} mm, a rigid one {m.residual_mm:.0f} mm): one "
                "writer flipped the x axis (left/right); re-export it in the camera's frame")
    return (f"{pair}: the bodies paired do not move as one person (median residual "
            f"{m.residual_mm:.0f} mm at any time offset, mirrored or not): they may be two "
            "different people; pick the person with --body SENSOR=ID, or record one person "
            "alone in the shared area")
