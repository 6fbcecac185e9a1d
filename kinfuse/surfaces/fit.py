"""Making a surfaces file (`kinfuse surfaces fit`): from measured corners, from a person touching
known pixel points, or from a person pointing at known pixel points from two or more places.

Each method ends in the same rectangle fit: 3D points with the pixels they are at give the
surface's origin, axes and (unless the physical size is known) scale, by a least-squares
similarity (Umeyama 1991); every point's residual is reported, and points that do not determine
a rectangle (fewer than 3, on one line, rays from one place) are refused.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from kinfuse.errors import FormatError, UsageError
from kinfuse.surfaces.model import Surface, fit_rectangle, surfaces_from_doc

MIN_SPREAD = 0.05  # smallest / largest spread of the pixel points: less is one line
MIN_RAY_ANGLE_DEG = 5.0  # rays at one target closer than this are from one place
DWELL_FRAMES = 15  # a touching fingertip held 0.5 s at 30 Hz
DWELL_SPREAD_MM = 35.0  # RMS spread of a held fingertip (3D tracker jitter ~15-25 mm RMS); a
# moving hand covers hundreds of mm in 0.5 s
MERGE_MM = 100.0  # two still runs of one hand this close are one touch
AWAY_FROM_SPINE_MM = 350.0  # a hanging hand is ~200-250 mm from the spine, a reaching one more


@dataclass
class Fit:
    surface: Surface
    residuals_mm: list[float]  # per point, in the order given
    points_mm: np.ndarray  # (N, 3) the 3D points the fit used
    notes: list[str]
    pointing_offset: tuple[float, float] | None = None  # --point: (pitch, yaw) degrees


def _pixels(pixels) -> tuple[float, float]:
    try:
        w, h = (float(x) for x in pixels)
    except (TypeError, ValueError):
        raise UsageError(f"pixels must be WIDTH,HEIGHT, got {pixels!r}") from None
    if not (w > 0 and h > 0 and math.isfinite(w) and math.isfinite(h)):
        raise UsageError(f"pixels must be positive, got {pixels!r}")
    return w, h


def fit_points(sid: str, points_mm, px, pixels, size_mm=None, aspect: float | None = None
               ) -> Fit:
    """The rectangle through 3D points (N, 3) seen at pixels px (N, 2): size_mm (W, H) known,
    or the physical aspect W/H (default: square pixels), the scale then fitted."""
    X = np.asarray(points_mm, float)
    P = np.asarray(px, float)
    pw, ph = _pixels(pixels)
    if len(X) != len(P) or len(X) < 3:
        raise UsageError(f"surface {sid!r}: {len(X)} points with {len(P)} pixel positions; a "
                         "rectangle needs 3 or more of each, in the same order")
    if not (np.isfinite(X).all() and np.isfinite(P).all()):
        raise UsageError(f"surface {sid!r}: a point or pixel position is not a number")
    if size_mm is not None:
        W, H = (float(v) for v in size_mm)
        if not (W > 0 and H > 0):
            raise UsageError(f"surface {sid!r}: size must be positive mm, got {size_mm}")
        r, known = (H / ph) / (W / pw), W / pw
    else:
        a = (pw / ph) if aspect is None else float(aspect)
        if not a > 0:
            raise UsageError(f"surface {sid!r}: aspect must be positive, got {aspect}")
        r, known = (pw / ph) / a, None
    Q = np.c_[P[:, 0], P[:, 1] * r, np.zeros(len(P))]  # pixels in x-mm-per-px units
    qc, xc = Q - Q.mean(0), X - X.mean(0)
    sv = np.linalg.svd(qc[:, :2], compute_uv=False)
    if sv[0] <= 0 or sv[1] / sv[0] < MIN_SPREAD:
        raise UsageError(f"surface {sid!r}: the pixel points lie on one line; they do not "
                         "determine a rectangle (give 3 or more not in a line, e.g. corners)")
    U, S, Vt = np.linalg.svd(xc.T @ qc)  # X ~ s R Q + t
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = known if known is not None else float(np.trace(np.diag(S) @ D) / (qc ** 2).sum())
    if not s > 0:
        raise UsageError(f"surface {sid!r}: the points do not determine a scale")
    t = X.mean(0) - s * R @ Q.mean(0)
    model = (s * (R @ Q.T)).T + t
    res = np.linalg.norm(X - model, axis=1)
    u, v = R[:, 0], R[:, 1]
    W, H = s * pw, s * r * ph
    corners = [t, t + W * u, t + W * u + H * v, t + H * v]
    try:
        surface = fit_rectangle(sid, corners, [pixels[0], pixels[1]])
    except ValueError as e:
        raise UsageError(f"surface {sid!r}: {e}") from None
    return Fit(surface, res.round(1).tolist(), X, [])


# -- 1. measured corners ------------------------------------------------------------------------

def fit_corners(path, extrinsics) -> list[Fit]:
    """Surfaces from a corners file (YAML or JSON): {"frame": "world" or a sensor id, "units":
    "mm", "surfaces": {ID: {"corners": [TL, TR, BR, BL], "pixels": [W, H]}}}; a sensor's frame
    (a tape measure from that sensor) is taken to the world with the extrinsics."""
    path = os.fspath(path)
    try:
        text = open(path, "rb").read(1 << 20)
    except FileNotFoundError:
        raise FormatError(path, None, "file not found") from None
    except OSError as e:
        raise FormatError(path, None, f"cannot read ({e.strerror})") from None
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise FormatError(path, None, f"not YAML or JSON ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("surfaces"), dict):
        raise FormatError(path, None, "expected {frame: world or SENSOR, surfaces: {ID: "
                          "{corners: [TL, TR, BR, BL], pixels: [W, H]}}}")
    frame = str(doc.get("frame", "world"))
    if doc.get("units", "mm") != "mm":
        raise FormatError(path, None, "units must be mm")
    T = np.eye(4)
    if frame != "world":
        if frame not in extrinsics.sensor_to_world:
            raise FormatError(path, "frame", f"{frame!r} is neither world nor a sensor of the "
                              f"extrinsics ({', '.join(extrinsics.sensors)})")
        T = extrinsics.sensor_to_world[frame]
    world = {}
    for sid, s in doc["surfaces"].items():
        s = dict(s) if isinstance(s, dict) else s
        if isinstance(s, dict) and isinstance(s.get("corners"), list):
            try:
                c = np.array(s["corners"], float)
            except (TypeError, ValueError):
                raise FormatError(path, f"surface {sid!r}", "corners must be numbers") from None
            if c.shape == (4, 3):
                s["corners"] = (c @ T[:3, :3].T + T[:3, 3]).tolist()
        world[str(sid)] = s
    surfaces = surfaces_from_doc({"kinfuse": "surfaces", "version": 1, "surfaces": world}, path)
    fits = []
    for s in surfaces.values():
        res = np.linalg.norm(s.corners_mm - s.rectangle(), axis=1)
        fits.append(Fit(s, res.round(1).tolist(), s.corners_mm,
                        [] if frame == "world" else [f"corners measured in {frame}'s frame"]))
    return fits


# -- 2. touching known points ---------------------------------------------------------------------

def _main_person(frames) -> int | None:
    counts: dict[int, int] = {}
    for f in frames:
        for pid in f.ids.tolist():
            counts[pid] = counts.get(pid, 0) + 1
    return max(counts, key=counts.get) if counts else None


def touch_points(frames, js) -> list[np.ndarray]:
    """The places a fingertip was held still, away from the body and above the hips (a display
    is mounted above hip height; a hand hanging still is below them), in time order (one per
    touch): median tip over each run of DWELL_FRAMES or more still frames."""
    from kinfuse.surfaces.fields import straight_tips

    pid = _main_person(frames)
    if pid is None:
        return []
    ix = {n: js.index(n) for n in ("PELVIS", "NECK")}
    series = {k: [] for k in ("LEFT", "RIGHT")}
    for f in frames:
        hit = np.nonzero(f.ids == pid)[0]
        if not len(hit):
            continue
        pos = f.positions_mm[hit[0]]
        pelvis, neck = pos[ix["PELVIS"]], pos[ix["NECK"]]
        axis = (neck - pelvis) / max(np.linalg.norm(neck - pelvis), 1e-9)
        for side in series:
            e, w, h, t = (pos[js.index(f"{n}_{side}")] for n in ("ELBOW", "WRIST", "HAND",
                                                                  "HANDTIP"))
            tip = straight_tips(e[None], w[None], h[None], t[None])[0]
            off = tip - pelvis
            # a hand raised to a display is above the hips; a hanging one is below them
            away = np.linalg.norm(off - (off @ axis) * axis) if off @ axis > 0 else 0.0
            series[side].append((f.timestamp_usec, tip, away))
    dwells = []
    for s in series.values():
        if len(s) < DWELL_FRAMES:
            continue
        tips = np.array([x[1] for x in s])
        away = np.array([x[2] for x in s])
        win = np.lib.stride_tricks.sliding_window_view(tips, DWELL_FRAMES, axis=0)
        spread = np.sqrt(((win - win.mean(-1, keepdims=True)) ** 2).sum(1).mean(-1))
        still = np.zeros(len(s), bool)
        for k in np.nonzero((spread <= DWELL_SPREAD_MM)
                            & (away[DWELL_FRAMES - 1:] >= AWAY_FROM_SPINE_MM))[0]:
            still[k:k + DWELL_FRAMES] = True
        k = 0
        while k < len(s):
            if not still[k]:
                k += 1
                continue
            e = k
            while e < len(s) and still[e]:
                e += 1
            p = np.median(tips[k:e], axis=0)
            if dwells and dwells[-1][2] is s and np.linalg.norm(dwells[-1][1] - p) < MERGE_MM:
                dwells[-1] = (dwells[-1][0], dwells[-1][1], s)  # one touch, a noisy frame in it
            else:
                dwells.append((s[k][0], p, s))
            k = e
    dwells.sort(key=lambda d: d[0])
    return [p for _, p, _ in dwells]


def fit_touch(sid: str, frames, js, px, pixels, size_mm=None, aspect=None) -> Fit:
    pts = touch_points(frames, js)
    if len(pts) != len(px):
        raise UsageError(f"surface {sid!r}: found {len(pts)} touches (fingertip held still "
                         f"for {DWELL_FRAMES / 30:.1f} s away from the body), expected "
                         f"{len(px)}, one per --px in order")
    fit = fit_points(sid, pts, px, pixels, size_mm, aspect)
    fit.notes.append(f"{len(pts)} touches")
    return fit


# -- 3. pointing at known points from two or more places ------------------------------------------

def pointing_rays(frames, js) -> list[tuple[np.ndarray, np.ndarray]]:
    """One ray (origin, unit direction) per pointing episode of the main person, in time order:
    the median over the episode from its 7th frame on (the arm has settled)."""
    from kinfuse.surfaces.fields import SurfaceFields

    pid = _main_person(frames)
    fields = SurfaceFields({}, js)
    rays, cur = [], []
    for f, (extra, _) in zip(frames, fields.steps([(f.timestamp_usec, f.ids, f.positions_mm,
                                                    f.confidence) for f in frames]),
                             strict=True):
        hit = np.nonzero(f.ids == pid)[0]
        p = extra[hit[0]]["pointing"] if len(hit) else None
        if p is not None:
            cur.append((p["ray"]["origin"], p["ray"]["direction"]))
        elif cur:
            rays.append(cur)
            cur = []
    if cur:
        rays.append(cur)
    out = []
    for ep in rays:
        ep = ep[6:] if len(ep) > 8 else ep
        o = np.median([x[0] for x in ep], axis=0)
        d = np.median([x[1] for x in ep], axis=0)
        out.append((o, d / np.linalg.norm(d)))
    return out


def intersect_rays(rays) -> tuple[np.ndarray, list[float], float]:
    """The point nearest to every ray (least squares), each ray's distance to it, and the
    widest angle between two of the rays (degrees)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in rays:
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ o
    X = np.linalg.lstsq(A, b, rcond=None)[0]
    miss = [float(np.linalg.norm((np.eye(3) - np.outer(d, d)) @ (X - o))) for o, d in rays]
    widest = max(float(np.degrees(np.arccos(np.clip(a[1] @ c[1], -1, 1))))
                 for i, a in enumerate(rays) for c in rays[i + 1:])
    return X, miss, widest


def fit_point(sid: str, frames, js, px, pixels, size_mm=None, aspect=None,
              known: Surface | None = None) -> Fit:
    """known: the surface the targets are on, when already known (from --corners): the pointing
    offset is then fitted against it. Against the surface fitted from the same rays, a constant
    offset is mostly absorbed (the rectangle moves to where the offset rays meet)."""
    rays = pointing_rays(frames, js)
    n = len(px)
    if n < 3 or not rays or len(rays) % n:
        raise UsageError(f"surface {sid!r}: found {len(rays)} pointing holds, expected a "
                         f"multiple of the {n} --px targets (every target, in order, from each "
                         "place)")
    places = len(rays) // n
    if places < 2:
        raise UsageError(f"surface {sid!r}: rays from one place do not determine where the "
                         "targets are: point at them again from a second place")
    points, notes = [], []
    for k in range(n):
        X, miss, widest = intersect_rays([rays[p * n + k] for p in range(places)])
        if widest < MIN_RAY_ANGLE_DEG:
            raise UsageError(f"surface {sid!r}: the rays at target {k + 1} meet at "
                             f"{widest:.1f} degrees: the places are too close together to "
                             f"determine it (need {MIN_RAY_ANGLE_DEG:g} or more)")
        points.append(X)
        notes.append(f"target {k + 1}: rays {widest:.0f} deg apart, miss "
                     + ", ".join(f"{m:.0f}" for m in miss) + " mm")
    fit = fit_points(sid, points, px, pixels, size_mm, aspect)
    fit.notes.extend(notes)
    # the systematic offset: every ray against its target on the fitted surface
    from kinfuse.surfaces.offset import fit_offset, surfaces_up

    s = fit.surface if known is None else known
    scale = np.array([s.width_mm / s.pixels[0], s.height_mm / s.pixels[1]])
    targets = [s.origin_mm + s.u * q[0] + s.v * q[1] for q in np.asarray(px, float) * scale]
    pairs = [(rays[p * n + k], targets[k]) for p in range(places) for k in range(n)]
    fit.pointing_offset = fit_offset([r[0] for r, _ in pairs], [r[1] for r, _ in pairs],
                                     [x for _, x in pairs], surfaces_up({sid: s}))
    pitch, yaw = fit.pointing_offset
    fit.notes.append(f"pointing offset (rays minus targets on the {'known' if known else 'fitted'}"
                     f" surface): pitch {pitch:+.2f}, yaw {yaw:+.2f} deg")
    return fit
