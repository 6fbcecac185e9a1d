"""Azure Kinect camera models: mode-specific intrinsics from a factory calibration.json.

The lens model is the SDK's Brown-Conrady variant (rational radial k1..k6, tangential p1/p2,
centre of distortion codx/cody, projection valid only inside `metric_radius` of the normalised
image plane). Projection and the iterative (Gauss-Newton) unprojection follow the SDK's
intrinsic_transformation.c, vectorised with numpy in float64. Units: millimetres, pixels with
(0, 0) at the centre of the top-left pixel (OpenCV convention, as the SDK uses).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinfuse.errors import FormatError

# depth mode -> (calibration image resolution, crop offset, output resolution), from the SDK's
# mode_specific_calibration.c; the raw depth calibration is for the 1024x1024 sensor.
DEPTH_MODES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "NFOV_2X2BINNED": ((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ((1024, 1024), (0, 0), (1024, 1024)),
}
# color resolution -> same triple, for a 4:3 raw colour calibration.
COLOR_RESOLUTIONS: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "720P": ((1280, 960), (0, 120), (1280, 720)),
    "1080P": ((1920, 1440), (0, 180), (1920, 1080)),
    "1440P": ((2560, 1920), (0, 240), (2560, 1440)),
    "1536P": ((2048, 1536), (0, 0), (2048, 1536)),
    "2160P": ((3840, 2880), (0, 360), (3840, 2160)),
    "3072P": ((4096, 3072), (0, 0), (4096, 3072)),
}
DEFAULT_METRIC_RADIUS = 1.7  # the SDK's stand-in when calibration left it 0 (~120 degree FoV)
UNPROJECT_PASSES = 20  # the SDK's iteration budget
UNPROJECT_MAX_ERR_PX2 = 1e-6  # squared reprojection error above which a pixel is invalid


def normalize_depth_mode(mode: str) -> str | None:
    """'NFOV_UNBINNED', 'K4A_DEPTH_MODE_NFOV_UNBINNED' -> 'NFOV_UNBINNED'; 'OFF' -> None."""
    m = str(mode).upper().removeprefix("K4A_DEPTH_MODE_")
    if m == "OFF":
        return None
    if m not in DEPTH_MODES:
        raise ValueError(f"unknown depth mode {mode!r} (expected one of {', '.join(DEPTH_MODES)})")
    return m


def normalize_color_resolution(mode: str | None) -> str | None:
    """'720P', 'MJPG_720P' (the MKV tag), 'K4A_COLOR_RESOLUTION_720P' -> '720P'; OFF -> None."""
    if mode is None:
        return None
    m = str(mode).upper().removeprefix("K4A_COLOR_RESOLUTION_").rsplit("_", 1)[-1]
    if m == "OFF":
        return None
    if m not in COLOR_RESOLUTIONS:
        raise ValueError(f"unknown color resolution {mode!r} "
                         f"(expected one of {', '.join(COLOR_RESOLUTIONS)})")
    return m


@dataclass(eq=False)
class Intrinsics:
    """One camera at one mode, in pixel units (principal point relative to pixel centres).

    Treat as immutable: `ray_table()` is cached on first use.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: np.ndarray  # (6,) k1..k6
    p1: float
    p2: float
    codx: float = 0.0
    cody: float = 0.0
    metric_radius: float = DEFAULT_METRIC_RADIUS
    _rays: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.k = np.asarray(self.k, dtype=np.float64).reshape(6)

    # -- the lens model on normalised coordinates ----------------------------------------------

    def _distort(self, x: np.ndarray, y: np.ndarray, jacobian: bool = False):
        """Normalised undistorted (x, y) -> pixels (u, v), valid, and optionally d(u,v)/d(x,y)."""
        k1, k2, k3, k4, k5, k6 = self.k
        p1, p2 = self.p1, self.p2
        xp = x - self.codx
        yp = y - self.cody
        xp2, yp2, xyp = xp * xp, yp * yp, xp * yp
        rs = xp2 + yp2
        valid = rs <= self.metric_radius ** 2
        rss = rs * rs
        rsc = rss * rs
        a = 1.0 + k1 * rs + k2 * rss + k3 * rsc
        b = 1.0 + k4 * rs + k5 * rss + k6 * rsc
        bi = np.where(b != 0.0, 1.0 / np.where(b != 0.0, b, 1.0), 1.0)
        d = a * bi
        xp_d = xp * d + (rs + 2.0 * xp2) * p2 + 2.0 * xyp * p1
        yp_d = yp * d + (rs + 2.0 * yp2) * p1 + 2.0 * xyp * p2
        u = (xp_d + self.codx) * self.fx + self.cx
        v = (yp_d + self.cody) * self.fy + self.cy
        if not jacobian:
            return u, v, valid
        dadrs = k1 + 2.0 * k2 * rs + 3.0 * k3 * rss
        dbdrs = k4 + 2.0 * k5 * rs + 3.0 * k6 * rss
        dddrs2 = 2.0 * (dadrs * b - a * dbdrs) * bi * bi
        cross = xp * yp * dddrs2
        j00 = self.fx * (d + xp * xp * dddrs2 + 6.0 * xp * p2 + 2.0 * yp * p1)
        j01 = self.fx * (cross + 2.0 * yp * p2 + 2.0 * xp * p1)
        j10 = self.fy * (cross + 2.0 * xp * p1 + 2.0 * yp * p2)
        j11 = self.fy * (d + yp * yp * dddrs2 + 6.0 * yp * p1 + 2.0 * xp * p2)
        return u, v, valid, (j00, j01, j10, j11)

    def _undistort(self, u: np.ndarray, v: np.ndarray):
        """Pixels -> normalised undistorted (x, y) and valid, as the SDK: a closed-form first
        guess refined by up to 20 Gauss-Newton passes, keeping the best iterate."""
        k1, k2, k3, k4, k5, k6 = self.k
        p1, p2 = self.p1, self.p2
        xp_d = (u - self.cx) / self.fx - self.codx
        yp_d = (v - self.cy) / self.fy - self.cody
        rs = xp_d * xp_d + yp_d * yp_d
        rss = rs * rs
        rsc = rss * rs
        a = 1.0 + k1 * rs + k2 * rss + k3 * rsc
        b = 1.0 + k4 * rs + k5 * rss + k6 * rsc
        ai = np.where(a != 0.0, 1.0 / np.where(a != 0.0, a, 1.0), 1.0)
        x = xp_d * ai * b
        y = yp_d * ai * b
        two_xy, xx, yy = 2.0 * x * y, x * x, y * y
        # The SDK's first guess uses xx in both lines; kept so iterates match it.
        x, y = (x - ((yy + 3.0 * xx) * p2 + two_xy * p1) + self.codx,
                y - ((xx + 3.0 * xx) * p1 + two_xy * p2) + self.cody)

        n = x.shape
        best_x, best_y = x.copy(), y.copy()
        best_err = np.full(n, np.inf)
        valid = np.ones(n, dtype=bool)
        active = np.ones(n, dtype=bool)
        idx = np.flatnonzero(active)
        for step in range(UNPROJECT_PASSES):
            xi, yi = x[idx], y[idx]
            pu, pv, ok, (j00, j01, j10, j11) = self._distort(xi, yi, jacobian=True)
            ex, ey = u[idx] - pu, v[idx] - pv
            err = ex * ex + ey * ey
            worse = err >= best_err[idx]
            # Leaving the metric radius ends the search as invalid; a worse step restores the best.
            valid[idx[~ok]] = False
            stop = ~ok | worse
            x[idx[worse & ok]] = best_x[idx[worse & ok]]
            y[idx[worse & ok]] = best_y[idx[worse & ok]]
            go = ~stop
            gi = idx[go]
            best_err[gi] = err[go]
            best_x[gi], best_y[gi] = xi[go], yi[go]
            done = err[go] < 1e-22
            if step + 1 == UNPROJECT_PASSES:
                break
            det = j00[go] * j11[go] - j01[go] * j10[go]
            inv = 1.0 / np.where(det != 0.0, det, np.inf)
            dx = inv * (j11[go] * ex[go] - j01[go] * ey[go])
            dy = inv * (-j10[go] * ex[go] + j00[go] * ey[go])
            step_i = gi[~done]
            x[step_i] += dx[~done]
            y[step_i] += dy[~done]
            idx = step_i
            if idx.size == 0:
                break
        valid &= best_err <= UNPROJECT_MAX_ERR_PX2
        return x, y, valid

    # -- public API --------------------------------------------------------------------------------

    def project(self, points_mm) -> tuple[np.ndarray, np.ndarray]:
        """3D points (..., 3) in this camera's frame -> pixels (..., 2) and valid (...).

        Invalid: behind the camera (z <= 0) or outside the metric radius (the SDK's rule); a
        valid pixel may still lie outside the image, see `in_image`.
        """
        p = np.asarray(points_mm, dtype=np.float64)
        z = p[..., 2]
        front = z > 0
        zs = np.where(front, z, 1.0)
        u, v, ok = self._distort(p[..., 0] / zs, p[..., 1] / zs)
        valid = front & ok
        pix = np.stack([u, v], axis=-1)
        pix[~valid] = 0.0
        return pix, valid

    def in_image(self, pixels) -> np.ndarray:
        """True where a pixel coordinate rounds to a pixel inside the image."""
        px = np.asarray(pixels, dtype=np.float64)
        u, v = px[..., 0], px[..., 1]
        return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)

    def unproject(self, pixels, depth_mm, return_valid: bool = False):
        """Pixels (..., 2) at depths (...) mm -> 3D points (..., 3) mm, as k4a_calibration_2d_to_3d.

        Points that cannot be unprojected (depth 0, outside the lens model) are NaN; with
        `return_valid` the valid mask is returned too.
        """
        px = np.asarray(pixels, dtype=np.float64)
        depth = np.broadcast_to(np.asarray(depth_mm, dtype=np.float64), px.shape[:-1])
        shape = px.shape[:-1]
        x, y, valid = self._undistort(px[..., 0].reshape(-1).copy(), px[..., 1].reshape(-1).copy())
        x, y, valid = x.reshape(shape), y.reshape(shape), valid.reshape(shape)
        valid = valid & (depth != 0)
        pts = np.stack([x * depth, y * depth, depth.astype(np.float64)], axis=-1)
        pts[~valid] = np.nan
        return (pts, valid) if return_valid else pts

    def ray_table(self) -> np.ndarray:
        """(height, width, 3) of (x/z, y/z, 1) per pixel centre, NaN where invalid; cached.

        Multiply by a depth image to get points: points = rays * depth[..., None].
        """
        if self._rays is None:
            vv, uu = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
            x, y, valid = self._undistort(uu.reshape(-1), vv.reshape(-1))
            rays = np.stack([x, y, np.ones_like(x)], axis=-1)
            rays[~valid] = np.nan
            rays = rays.reshape(self.height, self.width, 3)
            rays.setflags(write=False)
            self._rays = rays
        return self._rays

    def to_opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K 3x3, dist [k1, k2, p1, p2, k3, k4, k5, k6]) for OpenCV's rational model.

        Exact when codx = cody = 0 (always so for Brown-Conrady calibrations); OpenCV has no
        metric radius.
        """
        K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        k1, k2, k3, k4, k5, k6 = self.k
        return K, np.array([k1, k2, self.p1, self.p2, k3, k4, k5, k6])

    @property
    def K(self) -> np.ndarray:
        return self.to_opencv()[0]


def _mode_intrinsics(params, sensor_wh, radius, mode_info) -> Intrinsics:
    """Raw normalised ModelParameters -> pixel intrinsics at one mode (the SDK's arithmetic)."""
    (bw, bh), (crop_x, crop_y), (w, h) = mode_info
    cx, cy, fx, fy = params[0:4]
    k = params[4:10]
    codx, cody, p2, p1 = params[10:14]
    return Intrinsics(
        width=w, height=h,
        fx=fx * bw, fy=fy * bh, cx=cx * bw - crop_x - 0.5, cy=cy * bh - crop_y - 0.5,
        k=np.array(k, dtype=np.float64), p1=p1, p2=p2, codx=codx, cody=cody,
        metric_radius=radius if radius > 1e-4 else DEFAULT_METRIC_RADIUS,
    )


def _rt_to_matrix(rt: dict) -> np.ndarray:
    """A calibration Rt (rotation row-major, translation in metres) -> 4x4 in mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rt["Rotation"], dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(rt["Translation"], dtype=np.float64).reshape(3) * 1000.0
    return T


def _invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _apply(T: np.ndarray, points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


@dataclass(eq=False)
class CameraCalibration:
    """A device's factory calibration at one depth mode and colour resolution."""

    depth: Intrinsics | None
    color: Intrinsics | None
    depth_to_color: np.ndarray  # 4x4, mm: p_color = depth_to_color @ p_depth
    depth_mode: str | None
    color_resolution: str | None
    raw_json: bytes
    accel_to_depth: np.ndarray | None = None  # 4x4, mm: accelerometer axes -> depth camera
    gyro_to_depth: np.ndarray | None = None
    serial: str | None = None
    path: str | None = None

    @classmethod
    def from_file(cls, path, depth_mode="NFOV_UNBINNED", color_resolution="720P"):
        try:
            data = Path(path).read_bytes()
        except OSError as e:
            raise FormatError(path, None, f"cannot read calibration: {e.strerror}") from None
        return cls.from_json(data, depth_mode, color_resolution, path=str(path))

    @classmethod
    def from_json(cls, data, depth_mode="NFOV_UNBINNED", color_resolution="720P", path=None):
        """Parse calibration.json (bytes, text, an already parsed dict, or a Path to read)."""
        if isinstance(data, os.PathLike):
            return cls.from_file(data, depth_mode, color_resolution)
        where = str(path) if path is not None else "<calibration.json>"
        if isinstance(data, dict):
            doc, raw = data, json.dumps(data).encode()
        else:
            raw = data.encode() if isinstance(data, str) else bytes(data)
            try:
                doc = json.loads(raw.rstrip(b"\x00"))  # the device's blob is NUL-terminated
            except (ValueError, UnicodeDecodeError) as e:
                raise FormatError(where, None, f"calibration is not valid JSON ({e})") from None
        try:
            dmode = normalize_depth_mode(depth_mode) if depth_mode is not None else None
            cres = normalize_color_resolution(color_resolution)
        except ValueError as e:
            raise FormatError(where, None, str(e)) from None
        try:
            info = doc["CalibrationInformation"]
            cams = {c["Location"]: c for c in info["Cameras"]}
            d0 = cams.get("CALIBRATION_CameraLocationD0")
            if d0 is None:
                raise FormatError(where, "CalibrationInformation.Cameras",
                                  "no depth camera (Location CALIBRATION_CameraLocationD0)")
            depth_T = _rt_to_matrix(d0["Rt"])
            depth = None
            if dmode is not None:
                depth = _camera_intrinsics(d0, DEPTH_MODES[dmode], where, "D0")
            pv0 = cams.get("CALIBRATION_CameraLocationPV0")
            color, depth_to_color = None, np.eye(4)
            if pv0 is not None:
                # Each camera's Rt maps the depth camera ("world") into that camera.
                depth_to_color = _rt_to_matrix(pv0["Rt"]) @ _invert(depth_T)
                if cres is not None:
                    color = _camera_intrinsics(pv0, _color_mode_info(pv0, cres, where), where,
                                               "PV0")
            imus = {s.get("SensorType"): s for s in info.get("InertialSensors", [])}
            accel = imus.get("CALIBRATION_InertialSensorType_Accelerometer")
            gyro = imus.get("CALIBRATION_InertialSensorType_Gyro")
            # The IMU Rt is depth -> IMU, like the cameras'.
            accel_to_depth = _invert(_rt_to_matrix(accel["Rt"]) @ _invert(depth_T)) if accel else None
            gyro_to_depth = _invert(_rt_to_matrix(gyro["Rt"]) @ _invert(depth_T)) if gyro else None
            serial = info.get("Metadata", {}).get("SerialId")
        except FormatError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise FormatError(where, "CalibrationInformation",
                              f"malformed calibration ({type(e).__name__}: {e})") from None
        return cls(depth=depth, color=color, depth_to_color=depth_to_color, depth_mode=dmode,
                   color_resolution=cres, raw_json=raw, accel_to_depth=accel_to_depth,
                   gyro_to_depth=gyro_to_depth, serial=serial,
                   path=str(path) if path is not None else None)

    @property
    def color_to_depth(self) -> np.ndarray:
        return _invert(self.depth_to_color)

    def color_to_depth_point(self, points_mm) -> np.ndarray:
        """Points (..., 3) mm in the colour camera frame -> depth camera frame."""
        return _apply(self.color_to_depth, points_mm)

    def depth_to_color_point(self, points_mm) -> np.ndarray:
        """Points (..., 3) mm in the depth camera frame -> colour camera frame."""
        return _apply(self.depth_to_color, points_mm)

    def accel_to_depth_vector(self, vectors) -> np.ndarray:
        """Directions (..., 3) in accelerometer axes -> depth camera axes (rotation only)."""
        if self.accel_to_depth is None:
            raise FormatError(self.path or "<calibration.json>", "InertialSensors",
                              "no accelerometer calibration")
        return np.asarray(vectors, dtype=np.float64) @ self.accel_to_depth[:3, :3].T


def _camera_intrinsics(cam: dict, mode_info, where: str, name: str) -> Intrinsics:
    intr = cam["Intrinsics"]
    params = [float(v) for v in intr["ModelParameters"]]
    if len(params) < 14:
        raise FormatError(where, f"{name}.Intrinsics.ModelParameters",
                          f"expected 14 parameters, got {len(params)}")
    model = intr.get("ModelType", "")
    if not model.endswith("BrownConrady"):
        raise FormatError(where, f"{name}.Intrinsics.ModelType",
                          f"expected CALIBRATION_LensDistortionModelBrownConrady, got {model!r}")
    if name == "D0" and (cam["SensorWidth"], cam["SensorHeight"]) != (1024, 1024):
        raise FormatError(where, f"{name}.SensorWidth",
                          "expected a 1024x1024 depth sensor calibration")
    return _mode_intrinsics(params, (cam["SensorWidth"], cam["SensorHeight"]),
                            float(cam.get("MetricRadius", 0.0)), mode_info)


def _color_mode_info(cam: dict, resolution: str, where: str):
    """Mode info for the colour camera; converts a legacy 16:9 calibration to 4:3 like the SDK."""
    w, h = int(cam["SensorWidth"]), int(cam["SensorHeight"])
    if w * 3 // 4 == h:
        return COLOR_RESOLUTIONS[resolution]
    if w * 9 // 16 == h:
        # The normalised 16:9 parameters map into 4:3 by cy' = (cy*2304 + 384)/3072,
        # fy' = fy*2304/3072; fold that into the mode's binned height and crop instead.
        (bw, bh), (cx0, cy0), out = COLOR_RESOLUTIONS[resolution]
        scale = 2304 / 3072
        return (bw, bh * scale), (cx0, cy0 - 384 / 3072 * bh), out
    raise FormatError(where, "PV0.SensorWidth", f"unexpected colour sensor size {w}x{h}")


def depth_to_points(depth, intrinsics: Intrinsics, stride: int = 1) -> np.ndarray:
    """Depth image (H, W) uint16 mm -> (M, 3) float64 mm points of the valid (non-zero) pixels,
    row-major order, every `stride`-th row and column."""
    d = np.asarray(depth)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if d.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth image is {d.shape[1]}x{d.shape[0]}, intrinsics are for "
                         f"{intrinsics.width}x{intrinsics.height}")
    rays = intrinsics.ray_table()
    if stride != 1:
        d = d[::stride, ::stride]
        rays = rays[::stride, ::stride]
    mask = d != 0
    mask &= ~np.isnan(rays[..., 0])
    z = d[mask].astype(np.float64)
    return rays[mask] * z[:, None]


__all__ = [
    "COLOR_RESOLUTIONS", "DEPTH_MODES", "CameraCalibration", "Intrinsics", "depth_to_points",
    "normalize_color_resolution", "normalize_depth_mode",
]
