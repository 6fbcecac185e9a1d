"""Depth and IR images by ray casting each measured pixel into the scene, with the sensor's errors.

Depth is the z coordinate in the depth camera frame (what an Azure Kinect reports), uint16 mm.
Error model, multipath-free: white noise with sigma = sigma0 + k * depth_m^2; 0 (invalid) where
nothing is hit, outside the camera's range, at grazing incidence, on the far side of depth
discontinuities (flying pixels) and outside the NFOV window. IR is a plausible active-IR
brightness (albedo x cos(incidence) / distance^2 with shot noise), not a radiometric model.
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

    def sigma_mm(self, depth_mm) -> np.ndarray:
        z_m = np.asarray(depth_mm, float) / 1000.0
        return self.sigma0_mm + self.sigma_per_m2_mm * z_m * z_m


def render(scene, sensor: VirtualSensor, rng: np.random.Generator,
           model: DepthModel = DepthModel(), ir: bool = True):
    """Depth (H, W) uint16 mm and IR (H, W) uint16 (None unless `ir`) of one sensor.

    `scene` is a RaycastingScene from scene.raycaster (geometry 0 the room, others people).
    Draws exactly two fixed-shape noise arrays from `rng` (one without IR).
    """
    K = sensor.intrinsics
    mask = sensor.fov_mask
    hit = scene.cast_rays(sensor.pixel_rays_tensor)
    t = hit["t_hit"].numpy()  # = depth, the rays have camera z = 1 (float32, inf on a miss)
    d = sensor.pixel_rays_world[:, 3:]
    cos_inc = np.abs(np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), d))
    cos_inc *= sensor.pixel_ray_inv_norm
    found = np.isfinite(t)

    z = np.full((K.height, K.width), np.inf, np.float32)
    z[mask] = t
    flying = _far_side_of_edges(z, model)[mask]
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


def _far_side_of_edges(z: np.ndarray, model: DepthModel) -> np.ndarray:
    """(H, W) True where a 4-neighbour is closer by more than the edge threshold."""
    near = np.full_like(z, np.inf)
    near[1:] = np.minimum(near[1:], z[:-1])
    near[:-1] = np.minimum(near[:-1], z[1:])
    near[:, 1:] = np.minimum(near[:, 1:], z[:, :-1])
    near[:, :-1] = np.minimum(near[:, :-1], z[:, 1:])
    with np.errstate(invalid="ignore"):  # inf - inf where nothing is hit: not an edge
        jump = z - near
        return (jump > np.maximum(np.float32(model.edge_rel) * z, np.float32(model.edge_abs_mm))) \
            & np.isfinite(jump)
