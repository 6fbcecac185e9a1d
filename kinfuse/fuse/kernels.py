"""Compiled per-frame loops of the fuse pipeline (see kinfuse.jit for why).

Each kernel does what a chain of a dozen small numpy calls did, in one pass over a few bodies;
the Python modules around them keep the decisions and the bookkeeping.
"""

from __future__ import annotations

import numpy as np

from kinfuse.jit import kernel
from kinfuse.skeleton import Confidence

LOW = int(Confidence.LOW)  # levels go to kernels as plain ints: numba types an IntEnum slowly


@kernel
def merge_groups(X, Q, C, members, weights, ref, has_ref, ref_weight, inv_sigma2, iterations,
                 pos, quat, conf):
    """Fill pos (P, J, 3), quat (P, J, 4), conf (P, J) with the merged skeleton of each group
    members[p] (indices into X (N, J, 3), Q (N, J, 4), C (N, J) uint8; padded with -1 on the
    right).

    Per joint: weights[C] of each member, down-weighted by 1 / (1 + r^2 inv_sigma2) with r the
    distance to the consensus (the weighted mean of the members and, where has_ref[p], ref[p]
    with weight ref_weight), `iterations` times; position = weighted mean (the plain mean, with
    confidence NONE, where every weight is 0); orientation = the weighted mean of the
    quaternions sign-aligned to the first member's, normalised (the first member's if that
    vanishes); confidence = the members' highest."""
    P, S = members.shape
    J = X.shape[1]
    w0 = np.empty(S)
    w = np.empty(S)
    for p in range(P):
        rw = ref_weight if has_ref[p] else 0.0
        for j in range(J):
            best = 0
            n_valid = 0
            for s in range(S):
                n = members[p, s]
                if n < 0:
                    break  # padding is on the right
                n_valid += 1
                c = C[n, j]
                if c > best:
                    best = c
                w0[s] = weights[c]
                w[s] = w0[s]
            for _ in range(iterations):
                den = rw
                mx = rw * ref[p, j, 0]
                my = rw * ref[p, j, 1]
                mz = rw * ref[p, j, 2]
                for s in range(n_valid):
                    n = members[p, s]
                    den += w[s]
                    mx += w[s] * X[n, j, 0]
                    my += w[s] * X[n, j, 1]
                    mz += w[s] * X[n, j, 2]
                den = max(den, 1e-12)
                mx /= den
                my /= den
                mz /= den
                for s in range(n_valid):
                    n = members[p, s]
                    dx = X[n, j, 0] - mx
                    dy = X[n, j, 1] - my
                    dz = X[n, j, 2] - mz
                    w[s] = w0[s] / (1.0 + (dx * dx + dy * dy + dz * dz) * inv_sigma2)
            wn = 0.0
            sx = 0.0
            sy = 0.0
            sz = 0.0
            for s in range(n_valid):
                n = members[p, s]
                wn += w[s]
                sx += w[s] * X[n, j, 0]
                sy += w[s] * X[n, j, 1]
                sz += w[s] * X[n, j, 2]
            if wn > 0.0:
                pos[p, j, 0] = sx / wn
                pos[p, j, 1] = sy / wn
                pos[p, j, 2] = sz / wn
                conf[p, j] = best
            else:  # nobody confident: the plain mean, and say so
                sx = 0.0
                sy = 0.0
                sz = 0.0
                for s in range(n_valid):
                    n = members[p, s]
                    sx += X[n, j, 0]
                    sy += X[n, j, 1]
                    sz += X[n, j, 2]
                pos[p, j, 0] = sx / n_valid
                pos[p, j, 1] = sy / n_valid
                pos[p, j, 2] = sz / n_valid
                conf[p, j] = 0
            first = members[p, 0]
            q0 = Q[first, j, 0]
            q1 = Q[first, j, 1]
            q2 = Q[first, j, 2]
            q3 = Q[first, j, 3]
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            a3 = 0.0
            for s in range(n_valid):
                n = members[p, s]
                dot = Q[n, j, 0] * q0 + Q[n, j, 1] * q1 + Q[n, j, 2] * q2 + Q[n, j, 3] * q3
                ws = w[s] if dot >= 0.0 else -w[s]
                a0 += ws * Q[n, j, 0]
                a1 += ws * Q[n, j, 1]
                a2 += ws * Q[n, j, 2]
                a3 += ws * Q[n, j, 3]
            norm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
            if norm < 1e-12:
                a0, a1, a2, a3, norm = q0, q1, q2, q3, 1.0
            quat[p, j, 0] = a0 / norm
            quat[p, j, 1] = a1 / norm
            quat[p, j, 2] = a2 / norm
            quat[p, j, 3] = a3 / norm


@kernel
def body_costs(pred, rows, X, C, joints, mirrored, min_conf, d, dm):
    """For each body n: the mean distance between the predicted skeleton pred[rows[n]] and the
    body X[n] over `joints` confident (C >= min_conf) in the body, with the body as reported
    (d[n], joints against joints) and mirrored (dm[n], joints against mirrored); NaN where
    fewer than 2 joints are confident."""
    for n in range(len(rows)):
        r = rows[n]
        k = 0
        sd = 0.0
        sm = 0.0
        for i in range(len(joints)):
            a = joints[i]
            if C[n, a] < min_conf:
                continue
            b = mirrored[i]
            k += 1
            px = pred[r, a, 0]
            py = pred[r, a, 1]
            pz = pred[r, a, 2]
            x = X[n, a, 0] - px
            y = X[n, a, 1] - py
            z = X[n, a, 2] - pz
            sd += np.sqrt(x * x + y * y + z * z)
            x = X[n, b, 0] - px
            y = X[n, b, 1] - py
            z = X[n, b, 2] - pz
            sm += np.sqrt(x * x + y * y + z * z)
        if k >= 2:
            d[n] = sd / k
            dm[n] = sm / k
        else:
            d[n] = np.nan
            dm[n] = np.nan


@kernel
def mirror_bodies(which, mirror, X, Q, C, relabelled):
    """Swap left and right of bodies `which` in place (joint j takes joint mirror[j])."""
    J = len(mirror)
    x = np.empty((J, 3))
    q = np.empty((J, 4))
    c = np.empty(J, C.dtype)
    for n in which:
        for j in range(J):
            m = mirror[j]
            for i in range(3):
                x[j, i] = X[n, m, i]
            for i in range(4):
                q[j, i] = Q[n, m, i]
            c[j] = C[n, m]
        for j in range(J):
            for i in range(3):
                X[n, j, i] = x[j, i]
            for i in range(4):
                Q[n, j, i] = q[j, i]
            C[n, j] = c[j]
        relabelled[n] = True


@kernel
def to_world(X, Q, R, t, L, out_X, out_Q, at):
    """Bodies X (n, J, 3), Q (n, J, 4) of one sensor into rows at.. of out_X, out_Q: positions
    R x + t, orientations q_sensor_to_world * q (L is that product as a 4x4 matrix)."""
    n, J = X.shape[0], X.shape[1]
    for b in range(n):
        o = at + b
        for j in range(J):
            x, y, z = X[b, j, 0], X[b, j, 1], X[b, j, 2]
            for i in range(3):
                out_X[o, j, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i]
            q0, q1, q2, q3 = Q[b, j, 0], Q[b, j, 1], Q[b, j, 2], Q[b, j, 3]
            for i in range(4):
                out_Q[o, j, i] = L[i, 0] * q0 + L[i, 1] * q1 + L[i, 2] * q2 + L[i, 3] * q3


@kernel
def update_tracks(rows, P, C, t, pelvis, recent_usec, max_speed, pos, vel, conf, seen):
    """Take fused skeletons P (G, J, 3), C (G, J) into tracks rows (G,) (-1: not a track yet):
    velocity smoothed from the pelvis step (from rest after a hide longer than recent_usec,
    clipped to max_speed mm/usec), skeleton, confidences and time last seen."""
    J = P.shape[1]
    for g in range(len(rows)):
        r = rows[g]
        if r < 0:
            continue
        dt = t - seen[r]
        step = max(dt, 1)
        if dt > recent_usec:
            for i in range(3):
                vel[r, i] = 0.0
        else:
            s2 = 0.0
            for i in range(3):
                v = 0.7 * vel[r, i] + 0.3 * (P[g, pelvis, i] - pos[r, pelvis, i]) / step
                vel[r, i] = v
                s2 += v * v
            if s2 > max_speed * max_speed:
                f = max_speed / np.sqrt(s2)
                for i in range(3):
                    vel[r, i] *= f
        for j in range(J):
            for i in range(3):
                pos[r, j, i] = P[g, j, i]
            conf[r, j] = C[g, j]
        seen[r] = t


@kernel
def _facing(X, n, left, right, top, pelvis):
    """Horizontal facing direction (fx, fy) of skeleton X[n] in a z-up world: the cross product
    of the right-to-left axis (summed over the joint pairs left/right) with the pelvis-to-top
    direction, normalised."""
    lx = ly = lz = 0.0
    for k in range(len(left)):
        lx += X[n, left[k], 0] - X[n, right[k], 0]
        ly += X[n, left[k], 1] - X[n, right[k], 1]
        lz += X[n, left[k], 2] - X[n, right[k], 2]
    ux = X[n, top, 0] - X[n, pelvis, 0]
    uy = X[n, top, 1] - X[n, pelvis, 1]
    uz = X[n, top, 2] - X[n, pelvis, 2]
    fx = ly * uz - lz * uy
    fy = lz * ux - lx * uz
    norm = max(np.sqrt(fx * fx + fy * fy), 1e-9)
    return fx / norm, fy / norm


@kernel
def facing_xy_into(X, left, right, top, pelvis, out):
    """Facing directions out (N, 2) of skeletons X (N, J, 3) (see _facing)."""
    for n in range(X.shape[0]):
        out[n, 0], out[n, 1] = _facing(X, n, left, right, top, pelvis)


@kernel
def any_close(P, joint, gate_mm):
    """Whether two of the skeletons P (G, J, 3) have `joint` closer than gate_mm."""
    g2 = gate_mm * gate_mm
    for a in range(P.shape[0]):
        for b in range(a + 1, P.shape[0]):
            d2 = 0.0
            for i in range(3):
                d = P[a, joint, i] - P[b, joint, i]
                d2 += d * d
            if d2 < g2:
                return True
    return False


@kernel
def lateral_costs(X, C, members, ref, lateral, lateral_m, min_conf, d, dm):
    """For each member members[p, s] (-1: padding, costs 0): the mean distance between its
    lateral joints and those of the reference skeleton ref[p], over joints confident in both
    labellings, with the body as reported (d) and mirrored (dm)."""
    P, S = members.shape
    for p in range(P):
        for s in range(S):
            n = members[p, s]
            d[p, s] = 0.0
            dm[p, s] = 0.0
            if n < 0:
                continue
            k = 0
            sd = 0.0
            sm = 0.0
            for i in range(len(lateral)):
                a = lateral[i]
                b = lateral_m[i]
                if C[n, a] < min_conf or C[n, b] < min_conf:
                    continue
                k += 1
                x = X[n, a, 0] - ref[p, a, 0]
                y = X[n, a, 1] - ref[p, a, 1]
                z = X[n, a, 2] - ref[p, a, 2]
                sd += np.sqrt(x * x + y * y + z * z)
                x = X[n, b, 0] - ref[p, a, 0]
                y = X[n, b, 1] - ref[p, a, 1]
                z = X[n, b, 2] - ref[p, a, 2]
                sm += np.sqrt(x * x + y * y + z * z)
            if k:
                d[p, s] = sd / k
                dm[p, s] = sm / k


@kernel
def predict(pos, vel, seen, t, max_usec, out):
    """Where each track's skeleton pos (T, J, 3) is at time t: moved by its velocity (T, 3) for
    the time since it was seen, at most max_usec."""
    T, J = pos.shape[0], pos.shape[1]
    for r in range(T):
        dt = min(t - seen[r], max_usec)
        for j in range(J):
            for i in range(3):
                out[r, j, i] = pos[r, j, i] + vel[r, i] * dt


@kernel
def filter_codes(pelvis, conf, min_d2, max_d2, min_joints, codes):
    """Why each body (pelvis (N, 3) in its sensor's frame, confidences (N, J)) is dropped, its
    first reason: 1 too near, 2 too far, 4 fewer than min_joints confident joints; 0 kept
    (3, outside the area, is the caller's). Returns how many are dropped."""
    dropped = 0
    for n in range(pelvis.shape[0]):
        d2 = pelvis[n, 0] ** 2 + pelvis[n, 1] ** 2 + pelvis[n, 2] ** 2
        code = 0
        if d2 < min_d2:
            code = 1
        elif d2 > max_d2:
            code = 2
        else:
            k = 0
            for j in range(conf.shape[1]):
                if conf[n, j] != 0:
                    k += 1
                    if k >= min_joints:
                        break
            if k < min_joints:
                code = 4
        codes[n] = code
        dropped += code != 0
    return dropped


@kernel
def _facing_sensor_cos(X, n, left, right, top, pelvis, sx, sy):
    """Cosine between where body n faces as labelled and the direction to its sensor (sx, sy)
    on the floor (see kinfuse.fuse.flip.facing_sensor_cos)."""
    fx, fy = _facing(X, n, left, right, top, pelvis)
    tx = sx - X[n, pelvis, 0]
    ty = sy - X[n, pelvis, 1]
    return (fx * tx + fy * ty) / max(np.sqrt(tx * tx + ty * ty), 1e-9)


@kernel
def facing_sensor_cos_into(X, sensor_xy, left, right, top, pelvis, out):
    """out (N,): _facing_sensor_cos of bodies X (N, J, 3) towards sensors at sensor_xy (N, 2)."""
    for n in range(X.shape[0]):
        out[n] = _facing_sensor_cos(X, n, left, right, top, pelvis, sensor_xy[n, 0],
                                    sensor_xy[n, 1])


@kernel
def mirror_model(X, members, sensor, sensor_xy, left, right, top, pelvis, mirror_cos, flipped,
                 settled):
    """The tracker's mirror images face their sensor: a member facing away from its sensor
    (cosine <= mirror_cos) cannot be the mirrored one. Per group, when the repair's labelling
    (flipped (P, S), in place) is impossible and the turned one is not, turn it; settled[p]
    says someone facing away pins the group's labelling. Returns how many groups turned."""
    P, S = members.shape
    turned = 0
    for p in range(P):
        as_is = True  # no flipped member faces away
        other = True  # no unflipped member faces away
        behind = False
        for s in range(S):
            n = members[p, s]
            if n < 0:
                continue
            k = sensor[n]
            if _facing_sensor_cos(X, n, left, right, top, pelvis, sensor_xy[k, 0],
                                  sensor_xy[k, 1]) > mirror_cos:
                continue
            behind = True
            if flipped[p, s]:
                as_is = False
            else:
                other = False
        if not as_is and other:
            for s in range(S):
                if members[p, s] >= 0:
                    flipped[p, s] = not flipped[p, s]
            turned += 1
        settled[p] = behind and (as_is or other)
    return turned


@kernel
def group_distances(pelvis, group_of, n_groups, lo, hi, label, D, previous):
    """Paper matching of bodies lo..hi against the groups formed by bodies 0..lo (group_of):
    D (hi - lo, G) distances from each body's pelvis to each group's mean pelvis; previous
    marks the groups holding a body that had the body's label (>= 0) in the previous frame."""
    G = n_groups
    centres = np.zeros((G, 3))
    counts = np.zeros(G)
    for n in range(lo):
        g = group_of[n]
        counts[g] += 1.0
        for i in range(3):
            centres[g, i] += pelvis[n, i]
    for g in range(G):
        for i in range(3):
            centres[g, i] /= counts[g]
    for b in range(hi - lo):
        n = lo + b
        for g in range(G):
            d2 = 0.0
            for i in range(3):
                d = pelvis[n, i] - centres[g, i]
                d2 += d * d
            D[b, g] = np.sqrt(d2)
            previous[b, g] = False
        if label[n] >= 0:
            for m in range(lo):
                if label[m] == label[n]:
                    previous[b, group_of[m]] = True


@kernel
def track_flips(members, d, dm, has_ref, ratio, min_gain_mm, flipped, agree):
    """Flip repair against the tracks: member n of a group with a reference is flipped when its
    torso distance as mirrored dm[n] beats the reported d[n] clearly (dm < ratio d and
    dm < d - min_gain_mm; NaN: not measured, not flipped). agree[p]: two or more members and
    none flipped. Returns how many groups have no reference and two or more members."""
    P, S = members.shape
    todo = 0
    for p in range(P):
        n_valid = 0
        any_flip = False
        for s in range(S):
            n = members[p, s]
            f = False
            if n >= 0:
                n_valid += 1
                if has_ref[p]:
                    f = dm[n] < min(ratio * d[n], d[n] - min_gain_mm)
            flipped[p, s] = f
            any_flip |= f
        agree[p] = has_ref[p] and n_valid >= 2 and not any_flip
        todo += not has_ref[p] and n_valid >= 2
    return todo
