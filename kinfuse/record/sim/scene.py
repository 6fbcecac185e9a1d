"""The static room: floor, walls, ceiling and boxes as triangle meshes, plus 2D obstacle queries.

World frame: the floor is z = 0, z up, millimetres; the room spans [0, width] x [0, depth]. Every
mesh here is in millimetres (Open3D ray casting is unit-free), triangles wound so that normals
point into the free space.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Box:
    """An upright box standing on the floor: centre (x, y) mm, size (sx, sy, sz) mm, yaw degrees."""

    center_xy: tuple[float, float]
    size_mm: tuple[float, float, float]
    yaw_deg: float = 0.0
    name: str = "box"

    def corners_xy(self) -> np.ndarray:
        """(4, 2) footprint corners, counter-clockwise."""
        hx, hy = self.size_mm[0] / 2, self.size_mm[1] / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        return local @ _rot2(self.yaw_deg).T + np.asarray(self.center_xy)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(8, 3) vertices and (12, 3) triangles, outward normals."""
        c = self.corners_xy()
        v = np.concatenate([np.c_[c, np.zeros(4)], np.c_[c, np.full(4, self.size_mm[2])]])
        tris = np.array([
            [0, 2, 1], [0, 3, 2],  # bottom (faces down)
            [4, 5, 6], [4, 6, 7],  # top
            [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
            [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
        ])  # fmt: skip
        return v, tris


@dataclass(frozen=True)
class Room:
    """A rectangular room with boxes standing in it."""

    width_mm: float = 6000.0  # along x
    depth_mm: float = 6000.0  # along y
    height_mm: float = 2700.0
    boxes: tuple[Box, ...] = field(default_factory=tuple)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """All static geometry as one triangle mesh (vertices (V, 3) float64, triangles (T, 3))."""
        w, d, h = self.width_mm, self.depth_mm, self.height_mm
        v = np.array([[0, 0, 0], [w, 0, 0], [w, d, 0], [0, d, 0],
                      [0, 0, h], [w, 0, h], [w, d, h], [0, d, h]], dtype=float)
        # Normals point inwards: the room is seen from inside.
        t = np.array([
            [0, 1, 2], [0, 2, 3],  # floor, normal +z
            [4, 6, 5], [4, 7, 6],  # ceiling, normal -z
            [0, 4, 5], [0, 5, 1],  # wall y = 0, normal +y
            [1, 5, 6], [1, 6, 2],  # wall x = w, normal -x
            [2, 6, 7], [2, 7, 3],  # wall y = d, normal -y
            [3, 7, 4], [3, 4, 0],  # wall x = 0, normal +x
        ])  # fmt: skip
        verts, tris = [v], [t]
        offset = len(v)
        for box in self.boxes:
            bv, bt = box.mesh()
            verts.append(bv)
            tris.append(bt + offset)
            offset += len(bv)
        return np.concatenate(verts), np.concatenate(tris)

    def obstacle_push(self, xy: np.ndarray, radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """For points (P, 2): the clearance (P, K) to each wall and box, and unit push-away
        directions (P, K, 2). Clearance is distance minus `radius_mm`, negative when inside."""
        xy = np.asarray(xy, dtype=float)
        walls_d = np.stack([xy[:, 0], self.width_mm - xy[:, 0],
                            xy[:, 1], self.depth_mm - xy[:, 1]], axis=1)
        walls_n = np.broadcast_to(np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], float),
                                  (len(xy), 4, 2))
        dists, dirs = [walls_d], [walls_n]
        for box in self.boxes:
            d, n = _box_distance(box, xy)
            dists.append(d[:, None])
            dirs.append(n[:, None])
        return np.concatenate(dists, axis=1) - radius_mm, np.concatenate(dirs, axis=1)

    def is_free(self, xy: np.ndarray, clearance_mm: float) -> np.ndarray:
        """(P,) True where a disc of `clearance_mm` at each point touches no wall or box."""
        clear, _ = self.obstacle_push(np.atleast_2d(xy), clearance_mm)
        return np.all(clear > 0, axis=1)

    def random_free_point(self, rng: np.random.Generator, clearance_mm: float = 500.0,
                          region: tuple[float, float, float, float] | None = None) -> np.ndarray:
        """A uniformly drawn free floor point, optionally inside region (x0, y0, x1, y1)."""
        x0, y0, x1, y1 = region or (0.0, 0.0, self.width_mm, self.depth_mm)
        for _ in range(1000):
            p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if self.is_free(p, clearance_mm)[0]:
                return p
        raise ValueError("no free floor space in the room for a waypoint")


def _rot2(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _box_distance(box: Box, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (P,) from points to a box footprint and the outward unit direction (P, 2)."""
    R = _rot2(box.yaw_deg)
    local = (xy - np.asarray(box.center_xy)) @ R  # into the box's axes
    half = np.array(box.size_mm[:2]) / 2
    q = np.abs(local) - half
    outside = np.maximum(q, 0.0)
    out_len = np.linalg.norm(outside, axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    dist = out_len + inside
    # Outward direction: towards the point from the nearest footprint point (or the nearest face).
    n_out = np.sign(local) * outside / np.where(out_len > 0, out_len, 1.0)[:, None]
    face = np.argmax(q, axis=1)
    n_in = np.zeros_like(local)
    n_in[np.arange(len(local)), face] = np.sign(local[np.arange(len(local)), face])
    n = np.where((out_len > 0)[:, None], n_out, n_in)
    return dist, n @ R.T


def raycaster(static_mesh, people_vertices: np.ndarray, people_triangles: np.ndarray):
    """An Open3D RaycastingScene of the room (geometry id 0) and person p (id p + 1).

    static_mesh: (vertices, triangles) of the room; people_vertices (P, V, 3), shared triangles.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    v, t = static_mesh
    scene.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)),
                        o3d.core.Tensor(np.asarray(t, np.uint32)))
    tris = o3d.core.Tensor(np.ascontiguousarray(people_triangles, dtype=np.uint32))
    for verts in people_vertices:
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts, dtype=np.float32)), tris)
    return scene
