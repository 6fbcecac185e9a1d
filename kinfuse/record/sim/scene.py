"""The static room: floor, walls, ceiling, boxes and rounder things as triangle meshes, plus 2D
obstacle queries.

Besides upright boxes a room can hold `objects`: cylinders (a bin, a pillar), rounded boxes
(upholstered furniture) and chairs (legs, seat, backrest); real rooms are not all planes, and
plane-based registration must not be judged on planes alone (issue 9). Every object stands on the
floor and answers `mesh()` and `footprint(xy) -> (distance, outward direction)`.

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


def _prism(outline_xy: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """A vertical prism over a counter-clockwise outline (N, 2) from z0 to z1, outward normals,
    capped (fan triangulation: the outline must be convex)."""
    n = len(outline_xy)
    v = np.concatenate([np.c_[outline_xy, np.full(n, z0)], np.c_[outline_xy, np.full(n, z1)]])
    i = np.arange(n)
    j = (i + 1) % n
    sides = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    fan = np.arange(1, n - 1)
    bottom = np.stack([np.zeros(n - 2, int), fan + 1, fan], 1)
    top = np.stack([np.full(n - 2, n), n + fan, n + fan + 1], 1)
    return v, np.concatenate([sides, bottom, top])


def _rounded_rect_distance(center_xy, half, radius, yaw_deg, xy):
    """Signed distance (P,) from points to a rectangle (half sizes `half`, corners rounded by
    `radius`, turned `yaw_deg`) and the outward unit direction (P, 2)."""
    R = _rot2(yaw_deg)
    local = (np.asarray(xy, float) - np.asarray(center_xy)) @ R
    q = np.abs(local) - (np.asarray(half) - radius)
    outside = np.maximum(q, 0.0)
    out_len = np.linalg.norm(outside, axis=1)
    dist = out_len + np.minimum(np.max(q, axis=1), 0.0) - radius
    face = np.argmax(q, axis=1)
    rows = np.arange(len(local))
    n_in = np.zeros_like(local)
    n_in[rows, face] = np.sign(local[rows, face])
    n = np.where((out_len > 0)[:, None],
                 np.sign(local) * outside / np.maximum(out_len, 1e-9)[:, None], n_in)
    return dist, n @ R.T


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder on the floor (a bin, a pillar): centre, radius, height (mm)."""

    center_xy: tuple[float, float]
    radius_mm: float
    height_mm: float
    name: str = "cylinder"
    sides: int = 32

    def outline(self) -> np.ndarray:
        a = 2 * np.pi * np.arange(self.sides) / self.sides
        return np.asarray(self.center_xy) + self.radius_mm * np.c_[np.cos(a), np.sin(a)]

    def mesh(self):
        return _prism(self.outline(), 0.0, self.height_mm)

    def footprint(self, xy):
        d = np.asarray(xy, float) - np.asarray(self.center_xy)
        r = np.linalg.norm(d, axis=1)
        n = np.where((r > 1e-9)[:, None], d / np.maximum(r, 1e-9)[:, None], [1.0, 0.0])
        return r - self.radius_mm, n


@dataclass(frozen=True)
class RoundedBox:
    """An upright box with rounded vertical edges (a sofa arm, a padded stool)."""

    center_xy: tuple[float, float]
    size_mm: tuple[float, float, float]
    corner_mm: float = 80.0
    yaw_deg: float = 0.0
    name: str = "rounded box"
    arc_steps: int = 6

    def outline(self) -> np.ndarray:
        hx, hy, r = self.size_mm[0] / 2, self.size_mm[1] / 2, self.corner_mm
        pts = []
        for cx, cy, a0 in ((hx - r, hy - r, 0.0), (-hx + r, hy - r, 90.0),
                           (-hx + r, -hy + r, 180.0), (hx - r, -hy + r, 270.0)):
            a = np.radians(a0 + np.linspace(0.0, 90.0, self.arc_steps + 1))
            pts.append(np.c_[cx + r * np.cos(a), cy + r * np.sin(a)])
        local = np.concatenate(pts)
        return local @ _rot2(self.yaw_deg).T + np.asarray(self.center_xy)

    def mesh(self):
        return _prism(self.outline(), 0.0, self.size_mm[2])

    def footprint(self, xy):
        half = np.array(self.size_mm[:2]) / 2
        return _rounded_rect_distance(self.center_xy, half, self.corner_mm, self.yaw_deg, xy)


@dataclass(frozen=True)
class Chair:
    """A chair: four round legs, a seat slab at 450 mm, a backrest on the back edge."""

    center_xy: tuple[float, float]
    yaw_deg: float = 0.0
    name: str = "chair"
    junction = False  # legs and an open seat: no floor corner for light to bounce in
    width_mm: float = 450.0
    seat_mm: float = 450.0
    back_mm: float = 900.0

    def _parts(self):
        w, h = self.width_mm / 2, self.seat_mm
        R = _rot2(self.yaw_deg)
        c = np.asarray(self.center_xy)
        legs = [Cylinder(tuple(c + R @ np.array([sx * (w - 30), sy * (w - 30)])), 18.0, h - 30.0,
                         sides=8) for sx in (-1, 1) for sy in (-1, 1)]
        seat = np.array([[-w, -w], [w, -w], [w, w], [-w, w]]) @ R.T + c
        back = np.array([[-w, w - 30], [w, w - 30], [w, w], [-w, w]]) @ R.T + c
        return legs, seat, back

    def mesh(self):
        legs, seat, back = self._parts()
        parts = [leg.mesh() for leg in legs]
        parts += [_prism(seat, self.seat_mm - 30.0, self.seat_mm),
                  _prism(back, self.seat_mm, self.back_mm)]
        verts, tris, off = [], [], 0
        for v, t in parts:
            verts.append(v)
            tris.append(t + off)
            off += len(v)
        return np.concatenate(verts), np.concatenate(tris)

    def footprint(self, xy):
        half = np.full(2, self.width_mm / 2)
        return _rounded_rect_distance(self.center_xy, half, 0.0, self.yaw_deg, xy)


@dataclass(frozen=True)
class Room:
    """A rectangular room with boxes standing in it."""

    width_mm: float = 6000.0  # along x
    depth_mm: float = 6000.0  # along y
    height_mm: float = 2700.0
    boxes: tuple[Box, ...] = field(default_factory=tuple)
    objects: tuple = field(default_factory=tuple)  # Cylinder, RoundedBox, Chair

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
        for box in self.boxes + tuple(self.objects):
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
        for obj in self.objects:
            d, n = obj.footprint(xy)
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


    def junction_distance_mm(self, points: np.ndarray, reach_mm: float = 1000.0) -> np.ndarray:
        """(M, K) distance of points (M, 3) on the static surfaces to each concave junction,
        where two surfaces meet at an inside angle and light bounces between them: floor and
        each wall, neighbouring walls, and the floor around every box and object (inf for
        points more than `reach_mm` beyond an object's size)."""
        return np.stack(list(self.junction_distances(points, reach_mm)), axis=1)

    def junction_distances(self, points: np.ndarray, reach_mm: float = 1000.0):
        """The columns of `junction_distance_mm`, one (M,) array at a time."""
        p = np.asarray(points, float)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        z2 = z * z  # sqrt of squares: np.hypot is ~30x slower on these many pixels
        walls = [np.maximum(w, 0.0) for w in (x, self.width_mm - x, y, self.depth_mm - y)]
        for w in walls:
            yield np.sqrt(z2 + w * w)
        for a, b in ((0, 2), (0, 3), (1, 2), (1, 3)):
            yield np.sqrt(walls[a] * walls[a] + walls[b] * walls[b])
        for obj in self.boxes + tuple(o for o in self.objects if getattr(o, "junction", True)):
            center, half, radius, yaw = _footprint_shape(obj)
            # Only points within reach (far ones stay at inf: no multipath from there).
            near = np.flatnonzero((x - center[0]) ** 2 + (y - center[1]) ** 2
                                  < (float(np.hypot(*half)) + reach_mm) ** 2)
            col = np.full(len(p), np.inf)
            if len(near):
                d = np.maximum(_rounded_rect_sdf(center, half, radius, yaw, p[near, :2]), 0.0)
                col[near] = np.sqrt(z2[near] + d * d)
            yield col


def _footprint_shape(obj) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(centre, half sizes, corner radius, yaw) of a box's, object's or chair's footprint."""
    c = np.asarray(obj.center_xy, float)
    if isinstance(obj, Cylinder):
        return c, np.full(2, obj.radius_mm), obj.radius_mm, 0.0
    if isinstance(obj, Chair):
        return c, np.full(2, obj.width_mm / 2), 0.0, obj.yaw_deg
    radius = obj.corner_mm if isinstance(obj, RoundedBox) else 0.0
    return c, np.asarray(obj.size_mm[:2], float) / 2, radius, obj.yaw_deg


def _rounded_rect_sdf(center, half, radius, yaw_deg, xy) -> np.ndarray:
    """Signed distance (P,) from points to a rounded rectangle (distance only: the lean twin of
    _rounded_rect_distance for the multipath model's many pixels)."""
    a = np.radians(yaw_deg)
    c, s = np.cos(a), np.sin(a)
    dx, dy = xy[:, 0] - center[0], xy[:, 1] - center[1]
    qx = np.abs(c * dx + s * dy) - (half[0] - radius)
    qy = np.abs(-s * dx + c * dy) - (half[1] - radius)
    ox, oy = np.maximum(qx, 0.0), np.maximum(qy, 0.0)
    return np.sqrt(ox * ox + oy * oy) + np.minimum(np.maximum(qx, qy), 0.0) - radius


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


class CastScene:
    """An Open3D RaycastingScene with the triangles it holds, so that hits can be measured again
    in float64 (`exact_hits`): Embree's float32 hit distances differ by an ulp or so between
    CPUs (its SIMD code paths), which is enough to turn a rounded depth by 1 mm."""

    def __init__(self, o3d_scene, triangles: list[np.ndarray]):
        self.o3d = o3d_scene
        tri = np.concatenate(triangles) if triangles else np.zeros((0, 3, 3))
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self._normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self._offsets = np.einsum("ij,ij->i", self._normals, tri[:, 0])  # plane n.x = offset
        counts = [len(t) for t in triangles]
        self._first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)

    def cast_rays(self, rays, **kwargs):
        return self.o3d.cast_rays(rays, **kwargs)

    def exact_hits(self, hit, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(t (M,) float64, unit normals (M, 3) float64) of `hit` = cast_rays(rays), from the
        hit triangle's plane: the same on every machine as long as the same triangle is hit
        (inf and 0 where nothing is)."""
        t = hit["t_hit"].numpy()
        found = np.isfinite(t)
        out_t = np.full(t.shape, np.inf)
        normals = np.zeros(t.shape + (3,))
        if found.any():
            gid = hit["geometry_ids"].numpy()[found].astype(np.int64)
            pid = hit["primitive_ids"].numpy()[found].astype(np.int64)
            k = self._first[gid] + pid
            n = self._normals[k]
            r = np.asarray(rays, np.float64)[found]
            out_t[found] = (self._offsets[k] - np.einsum("ij,ij->i", n, r[:, :3])) \
                / np.einsum("ij,ij->i", n, r[:, 3:])
            normals[found] = n
        return out_t, normals


def raycaster(static_mesh, people_vertices: np.ndarray, people_triangles: np.ndarray):
    """A CastScene of the room (geometry id 0) and person p (id p + 1).

    static_mesh: (vertices, triangles) of the room; people_vertices (P, V, 3), shared triangles.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    v, t = static_mesh
    v32 = np.asarray(v, np.float32)
    t32 = np.asarray(t, np.uint32)
    scene.add_triangles(o3d.core.Tensor(v32), o3d.core.Tensor(t32))
    triangles = [v32.astype(np.float64)[t32.astype(np.int64)]]  # what Embree holds, in float64
    tris = np.ascontiguousarray(people_triangles, dtype=np.uint32)
    tris_t = o3d.core.Tensor(tris)
    for verts in people_vertices:
        verts32 = np.ascontiguousarray(verts, dtype=np.float32)
        scene.add_triangles(o3d.core.Tensor(verts32), tris_t)
        triangles.append(verts32.astype(np.float64)[tris.astype(np.int64)])
    return CastScene(scene, triangles)
