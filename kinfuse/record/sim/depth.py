"""Depth and IR images by ray casting each measured pixel into the scene, with the sensor's errors.

Depth is the z coordinate in the depth camera frame (what an Azure Kinect reports), uint16 mm.
Basic error model: white noise with sigma = sigma0 + k * depth_m^2; 0 (invalid) where nothing is
hit, outside the camera's range, at grazing incidence, on the far side of depth discontinuities
(flying pixels) and outside the NFOV window. IR is a plausible active-IR brightness
(albedo x cos(incidence) / distance^2 with shot noise), not a radiometric model.

`DepthModel.realistic()` (the exercise-rig scenes' default) adds what real time-of-flight depth
has and the basic model lacks:
- multipath: light that bounced off a neighbouring surface arrives late, so surfaces near a
  concave junction (floor and wall, two walls, the floor around furniture) read too far, by up
  to a few cm at the junction and fading over ~20 cm (the known ToF corner error);
- flying pixels: a share of the pixels along a depth edge report a depth between the
  foreground and the background (the pixel saw both) instead of being dropped.
Both are deterministic: multipath is a function of the geometry, the mixing weights come from
their own generator (`rng_extra`), so the basic model's draws stay as they were.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinfuse.record.sim.rig import VirtualSensor


@dataclass(frozen=True)
class DepthModel:
    min_mm: float = 500.0  # NFOV unbinned operating range
    max_mm: float = 3860.0
    sigma0_mm: float = 1.5
    sigma_per_m2_mm: float = 1.5
    max_incidence_deg: float = 80.0
    edge_rel: float = 0.04  # a neighbour this much closer (fraction of depth) ...
    edge_abs_mm: float = 40.0  # ... and at least this much closer marks a flying pixel
    ir_gain: float = 3000.0
    albedo_room: float = 0.7
    albedo_people: float = 0.5
    multipath_mm: float = 0.0  # extra range at a concave junction (0: off) ...
    multipath_scale_mm: float = 200.0  # ... fading with the distance from it
    multipath_max_mm: float = 30.0  # where several junctions meet (room corners)
    flying_mix: float = 0.0  # share of edge pixels with a mixed depth instead of none

    @classmethod
    def realistic(cls, **overrides) -> DepthModel:
        """The basic model plus multipath and mixed flying pixels (module docstring)."""
        return cls(**{"multipath_mm": 12.0, "flying_mix": 0.35, **overrides})

    @classmethod
    def preset(cls, name: str) -> DepthModel:
        if name == "basic":
            return cls()
        if name == "realistic":
            return cls.realistic()
        raise ValueError(f"unknown depth model {name!r} (known: basic, realistic)")

    def sigma_mm(self, depth_mm) -> np.ndarray:
        z_m = np.asarray(depth_mm, float) / 1000.0
        return self.sigma0_mm + self.sigma_per_m2_mm * z_m * z_m


def render(scene, sensor: VirtualSensor, rng: np.random.Generator,
           model: DepthModel = DepthModel(), ir: bool = True, room=None,
           rng_extra: np.random.Generator | None = None):
    """Depth (H, W) uint16 mm and IR (H, W) uint16 (None unless `ir`) of one sensor.

    `scene` is a CastScene from scene.raycaster (geometry 0 the room, others people);
    `room` (scene.Room) is needed for multipath. Draws exactly two fixed-shape noise arrays
    from `rng` (one without IR), and one from `rng_extra` when flying pixels are mixed.
    """
    K = sensor.intrinsics
    mask = sensor.fov_mask
    hit = scene.cast_rays(sensor.pixel_rays_tensor)
    # Depth = t, the rays have camera z = 1; measured again in float64 from the hit triangle
    # (scene.CastScene.exact_hits), so that the files are the same on every machine.
    t64, normals = scene.exact_hits(hit, sensor.pixel_rays_world)
    t = t64.astype(np.float32)
    d = sensor.pixel_rays_world[:, 3:].astype(np.float64)
    cos_inc = (np.abs(np.einsum("ij,ij->i", normals, d))
               * sensor.pixel_ray_inv_norm).astype(np.float32)
    found = np.isfinite(t)

    z = np.full((K.height, K.width), np.inf, np.float32)
    z[mask] = t
    flying = _far_side_of_edges(z, model)[mask]
    if model.flying_mix > 0:  # some edge pixels saw both sides: a depth in between
        near = _nearest_neighbour_depth(z)[mask]
        u = (rng_extra or np.random.default_rng(0)).random((2,) + t.shape, dtype=np.float32)
        mixed = flying & (u[0] < np.float32(model.flying_mix))
        w = np.float32(0.15) + np.float32(0.7) * u[1]
        t = np.where(mixed, near + w * (t - near), t)
        flying &= ~mixed
    if model.multipath_mm > 0 and room is not None:
        t = t + _multipath_mm(hit["geometry_ids"].numpy(), t, found, sensor, room, model)
    valid = (found & (t >= model.min_mm) & (t <= model.max_mm) & ~flying
             & (cos_inc >= np.float32(np.cos(np.radians(model.max_incidence_deg)))))
    noise = rng.standard_normal(t.shape, dtype=np.float32)
    tv = np.where(valid, t, np.float32(0.0))
    z_m = tv * np.float32(1e-3)
    sigma = np.float32(model.sigma0_mm) + np.float32(model.sigma_per_m2_mm) * z_m * z_m
    noisy = np.rint(tv + sigma * noise)
    depth = np.zeros((K.height, K.width), np.uint16)
    depth[mask] = np.where(valid, np.clip(noisy, 1, 65535), 0).astype(np.uint16)

    if not ir:
        return depth, None
    albedo = np.where(hit["geometry_ids"].numpy() == 0, np.float32(model.albedo_room),
                      np.float32(model.albedo_people))
    dist_m = np.where(found, t, np.float32(np.inf)) / (sensor.pixel_ray_inv_norm * 1000.0)
    bright = np.float32(model.ir_gain) * albedo * cos_inc / np.maximum(dist_m, 0.3) ** 2
    bright = np.where(found, bright, np.float32(0.0))
    bright += np.sqrt(bright) * rng.standard_normal(t.shape, dtype=np.float32)
    image = np.zeros((K.height, K.width), np.uint16)
    image[mask] = np.clip(np.rint(bright), 0, 65535).astype(np.uint16)
    return depth, image


def _multipath_mm(geometry_ids, t, found, sensor: VirtualSensor, room, model: DepthModel):
    """(M,) float32 extra depth of static-surface pixels near concave junctions."""
    static = found & (geometry_ids == 0)
    extra = np.zeros(t.shape, np.float32)
    if not static.any():
        return extra
    rays = sensor.pixel_rays_world[static].astype(np.float64)
    points = rays[:, :3] + t[static, None].astype(np.float64) * rays[:, 3:]
    reach = 5.0 * model.multipath_scale_mm  # beyond, exp(-5) < 1 %: skip the exp
    fade = np.zeros(len(points))
    for d in room.junction_distances(points, reach_mm=reach):
        near = np.flatnonzero(d < reach)
        fade[near] += np.exp(-d[near] / model.multipath_scale_mm)
    rng_mm = model.multipath_mm * fade
    rng_mm = np.minimum(rng_mm, model.multipath_max_mm)  # along the ray ...
    extra[static] = (rng_mm * sensor.pixel_ray_inv_norm[static]).astype(np.float32)  # ... as z
    return extra


def _nearest_neighbour_depth(z: np.ndarray) -> np.ndarray:
    """(H, W) the smallest depth among each pixel's 4 neighbours (inf where none)."""
    near = np.full_like(z, np.inf)
    near[1:] = np.minimum(near[1:], z[:-1])
    near[:-1] = np.minimum(near[:-1], z[1:])
    near[:, 1:] = np.minimum(near[:, 1:], z[:, :-1])
    near[:, :-1] = np.minimum(near[:, :-1], z[:, 1:])
    return near


def _far_side_of_edges(z: np.ndarray, model: DepthModel) -> np.ndarray:
    """(H, W) True where a 4-neighbour is closer by more than the edge threshold."""
    near = _nearest_neighbour_depth(z)
    with np.errstate(invalid="ignore"):  # inf - inf where nothing is hit: not an edge
        jump = z - near
        return (jump > np.maximum(np.float32(model.edge_rel) * z, np.float32(model.edge_abs_mm))) \
            & np.isfinite(jump)
