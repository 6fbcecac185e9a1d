"""Compiled per-frame loops of the fuse pipeline (see kinfuse.jit for why).

Each kernel does what a chain of a dozen small numpy calls did, in one pass over a few bodies;
the Python modules around them keep the decisions and the bookkeeping.
"""

from __future__ import annotations

import numpy as np

from kinfuse.jit import kernel


@kernel
def merge_groups(X, Q, C, members, weights, ref, has_ref, ref_weight, inv_sigma2, iterations,
                 pos, quat, conf):
    """Fill pos (P, J, 3), quat (P, J, 4), conf (P, J) with the merged skeleton of each group
    members[p] (indices into X (N, J, 3), Q (N, J, 4), C (N, J) uint8; padded with -1).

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
                    w0[s] = 0.0
                    continue
                n_valid += 1
                c = C[n, j]
                if c > best:
                    best = c
                w0[s] = weights[c]
                w[s] = w0[s]
            for s in range(n_valid, S):
                w[s] = 0.0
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
