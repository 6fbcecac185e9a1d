"""calibrate: the pose graph with 6x6 information matrices, floor factors, planar faces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_calibrate_synth import look_at

from kinfuse.calibrate import graph
from kinfuse.calibrate.estimate import PairEstimate
from kinfuse.calibrate.planes import Plane, align_planes, match_planes, vertical_planes
from kinfuse.geometry import (
    adjoint,
    invert_transform,
    make_transform,
    se3_exp,
    se3_log,
    transform_error,
)


def _rel(poses, src, dst):
    return invert_transform(poses[dst]) @ poses[src]


def _info(rot_sigma_deg, trans_sigma_mm):
    """Diagonal information in the dst frame (inf sigma: that direction is not measured)."""
    s = np.r_[np.radians(rot_sigma_deg), trans_sigma_mm]
    return np.diag(np.where(np.isfinite(s), 1.0 / s**2, 0.0))


def _moved(T, rot_deg=(0, 0, 0), trans_mm=(0, 0, 0)):
    """T moved on the left (in its dst frame) by small rotation / translation."""
    D = make_transform(Rotation.from_rotvec(np.radians(rot_deg)).as_matrix(), trans_mm)
    return D @ T


def test_edges_that_fix_different_directions_are_combined():
    # sensor b in a's frame, measured by two "face" edges that each fix one horizontal
    # direction (in a's frame) and are 40 mm wrong in the other, and one weak, biased skeleton
    poses = {"a": look_at((0, 0, 1800), (3000, 0, 900)), "b": look_at((0, 3000, 1800), (3000, 0, 900))}
    T = _rel(poses, "b", "a")
    inf = np.inf
    fx = PairEstimate("b", "a", _moved(T, trans_mm=(0, 40, 0)), "icp",
                      information=_info((0.01, 0.01, 0.01), (0.5, inf, 0.5)))
    # the second given the other way round (a <- b measured as b <- a): its information must
    # be carried over to the other frame
    fy_T = _moved(T, trans_mm=(40, 0, 0))
    A = adjoint(fy_T)
    fy = PairEstimate("a", "b", invert_transform(fy_T), "icp",
                      information=A.T @ _info((0.01, 0.01, 0.01), (inf, 0.5, 0.5)) @ A)
    skel = PairEstimate("b", "a", _moved(T, (0.3, 0, 0.2), (30, -25, 20)), "skeleton",
                        information=_info((0.3, 0.3, 0.3), (20, 20, 20)))
    sol = graph.solve(["a", "b"], "a", [skel, fx, fy])
    rot, trans = transform_error(sol.sensor_to_ref["b"], T)
    assert rot < 0.02 and trans < 2.0  # each face edge fixes what the other leaves free
    only_one = graph.solve(["a", "b"], "a", [skel, fx])
    rot1, trans1 = transform_error(only_one.sensor_to_ref["b"], T)
    assert 15 < trans1 < 40  # y from the skeleton alone
    assert only_one.sigmas["b"]["trans_mm"] > 10 > sol.sigmas["b"]["trans_mm"]
    chi2 = {e["method"]: e["chi2"] for e in sol.edge_errors}
    assert chi2["skeleton"] > 3 and chi2["icp"] < 1  # the skeleton is what disagrees


def test_floor_factors_fix_tilt_and_height_between_sensors():
    rng = np.random.default_rng(3)
    poses = {"a": look_at((0, 0, 1800), (3000, 0, 0)), "b": look_at((0, 3000, 1500), (3000, 0, 0))}
    floors = []
    for s, T in poses.items():
        world = np.c_[rng.uniform(1000, 4000, 3000), rng.uniform(-1500, 1500, 3000),
                      rng.normal(0, 2.0, 3000)]
        pts = world @ invert_transform(T)[:3, :3].T + invert_transform(T)[:3, 3]
        floors.append(Plane.from_points(pts, T[:3, :3].T @ np.array([0, 0, 1.0]), s))
    T = _rel(poses, "b", "a")
    # a skeleton edge 1 degree tilted and 50 mm high: the floors put both right
    skel = PairEstimate("b", "a", _moved(T, (1.0, 0, 0), (0, 0, 50)), "skeleton",
                        information=_info((2, 2, 2), (50, 50, 50)))
    sol = graph.solve(["a", "b"], "a", [skel], floors=floors)
    R = sol.sensor_to_ref["b"][:3, :3] @ T[:3, :3].T
    up_b = T[:3, :3] @ floors[1].normal
    tilt = np.degrees(np.arccos(np.clip((R @ up_b) @ up_b, -1, 1)))
    assert tilt < 0.05
    height = floors[0].normal @ (sol.sensor_to_ref["b"][:3, 3] - T[:3, 3])
    assert abs(height) < 2.0
    assert len(sol.floor_errors) == 2 and max(f["height_mm"] for f in sol.floor_errors) < 2


def _wall_points(rng, p0, p1, z0=200, z1=2400, n=4000, noise=2.0):
    """Points on the vertical wall segment p0-p1 (world, mm)."""
    u, z = rng.uniform(0, 1, n), rng.uniform(z0, z1, n)
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    xy = p0 + u[:, None] * (p1 - p0)
    d = p1 - p0
    nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    xy = xy + rng.normal(0, noise, n)[:, None] * nrm
    return np.c_[xy, z]


def test_walls_seen_in_different_places_are_matched_as_planes():
    rng = np.random.default_rng(5)
    poses = {"a": look_at((4800, 4800, 1800), (2500, 2500, 900)),
             "b": look_at((200, 4800, 1800), (2500, 2500, 900))}
    # both see the wall y = 0, but a sees x in 3400-4100 and b x in 1000-1600; each also sees
    # a wall of its own and a box face at another angle, the box face seen by both
    seen = {"a": [_wall_points(rng, (3400, 0), (4100, 0)), _wall_points(rng, (0, 3600), (0, 4100)),
                  _wall_points(rng, (2300, 2300), (2650, 2100), 0, 800)],
            "b": [_wall_points(rng, (1000, 0), (1600, 0)), _wall_points(rng, (5000, 3500), (5000, 4200)),
                  _wall_points(rng, (2300, 2300), (2650, 2100), 0, 800)]}
    planes, floors = {}, {}
    for s, parts in seen.items():
        W2S = invert_transform(poses[s])
        pts = np.vstack(parts) @ W2S[:3, :3].T + W2S[:3, 3]
        up = W2S[:3, :3] @ np.array([0, 0, 1.0])
        planes[s] = vertical_planes(pts, up, sensor=s)
        assert len(planes[s]) == 3
        floor = np.c_[rng.uniform(1000, 4000, (3000, 2)), rng.normal(0, 2, 3000)]
        floors[s] = Plane.from_points(floor @ W2S[:3, :3].T + W2S[:3, 3], up, s)
    T = _rel(poses, "b", "a")
    start = _moved(T, (0, 0.5, 0), (30, -20, 0))  # a skeleton-like start
    matches = match_planes(planes["b"], planes["a"], start)
    assert len(matches) == 2  # the shared wall and the box face; the others have no partner
    fit = align_planes(planes["b"], planes["a"], start, floors["b"], floors["a"])
    rot, trans = transform_error(fit.T, T)
    assert rot < 0.05 and trans < 3
    # the faces' own measurement: honest about what they fix (two face directions: rank 5)
    w = np.linalg.eigvalsh(fit.information)
    assert (w > 1e-9 * w.max()).sum() == 5
    xi = se3_log(T @ invert_transform(fit.T_faces))
    assert xi @ fit.information @ xi < 25


def test_a_reversed_edge_carries_its_information():
    poses = {"a": look_at((0, 0, 1800), (3000, 0, 900)), "b": look_at((0, 3000, 1800), (3000, 0, 900))}
    T = _rel(poses, "b", "a")
    info = _info((0.05, 0.1, 0.2), (1.0, 5.0, 30.0))
    e = PairEstimate("b", "a", T, "icp", information=info)
    Tr, info_r = graph._oriented_to(e, "a", "b")
    np.testing.assert_allclose(Tr, invert_transform(T), atol=1e-9)
    # a small perturbation of the edge, seen from both sides, has the same chi2
    xi = np.r_[np.radians([0.02, -0.05, 0.1]), [0.5, -3.0, 10.0]]
    T2 = se3_exp(xi) @ T
    xi_r = se3_log(invert_transform(T2) @ invert_transform(Tr))
    assert xi_r @ info_r @ xi_r == pytest.approx(xi @ info @ xi, rel=1e-2)  # to first order


def test_the_joint_solve_reaches_the_least_squares_optimum_from_any_start():
    # three sensors, inconsistent edges (a loop that does not close) and floor factors: the
    # solve (scipy's least_squares) must end where no small move of any pose lowers the cost,
    # and at the same poses from a tree solution several degrees and 200 mm off
    rng = np.random.default_rng(11)
    poses = {"a": look_at((0, 0, 1800), (3000, 0, 0)), "b": look_at((0, 3000, 1500), (3000, 0, 0)),
             "c": look_at((4500, 2500, 2000), (1500, 500, 0))}
    floors = []
    for s, T in poses.items():
        world = np.c_[rng.uniform(1000, 4000, 2000), rng.uniform(-1500, 1500, 2000),
                      rng.normal(0, 2.0, 2000)]
        pts = world @ invert_transform(T)[:3, :3].T + invert_transform(T)[:3, 3]
        floors.append(Plane.from_points(pts, T[:3, :3].T @ np.array([0, 0, 1.0]), s))
    edges = []
    for src, dst, rot, trans in [("b", "a", (0.4, -0.2, 0.1), (20, -15, 30)),
                                 ("c", "a", (-0.3, 0.2, 0.3), (-25, 10, 5)),
                                 ("c", "b", (0.2, 0.3, -0.4), (15, 30, -20))]:
        edges.append(PairEstimate(src, dst, _moved(_rel(poses, src, dst), rot, trans), "skeleton",
                                  information=_info((0.3, 0.2, 0.4), (20, 30, 15))))
    sol = graph.solve(["a", "b", "c"], "a", edges, floors=floors)

    def cost(P):
        out = 0.0
        for e in edges:
            r = se3_log(invert_transform(P[e.dst]) @ P[e.src] @ invert_transform(e.T))
            out += r @ e.information @ r
        return out

    # the edges' part of the cost: stationary in the directions the floors leave free (yaw
    # and horizontal position of b and c, about the reference's up)
    P = sol.sensor_to_ref
    up = P["a"][:3, :3] @ floors[0].normal
    h1 = np.cross(up, [0, 0, 1.0])
    h1 /= np.linalg.norm(h1)
    for s in ("b", "c"):
        for xi in (np.r_[np.radians(0.01) * up, 0, 0, 0], np.r_[0, 0, 0, 0.5 * h1],
                   np.r_[0, 0, 0, 0.5 * np.cross(up, h1)]):
            up_c, down_c = (cost({**P, s: se3_exp(k * xi) @ P[s]}) for k in (1, -1))
            assert (up_c - down_c) / 2 == pytest.approx(0, abs=1e-3 * cost(P) + 1e-6)
    tree = graph.spanning_tree(["a", "b", "c"], "a", edges)
    tree.sensor_to_ref = {s: (se3_exp(np.r_[np.radians([3, -2, 4]), 200, -150, 100]) @ T
                              if s != "a" else T) for s, T in tree.sensor_to_ref.items()}
    far = graph.refine(tree, edges, floors)
    for s in ("b", "c"):
        rot, trans = transform_error(far.sensor_to_ref[s], P[s])
        assert rot < 1e-4 and trans < 1e-2
