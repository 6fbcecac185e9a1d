"""Re-identification: telling people apart by their body proportions when they reappear.

Once a person has been hidden from every sensor for seconds, where they were last seen says
little about who a reappearing body is (they may have walked anywhere). Their proportions do not
change: each track accumulates bone lengths measured while it is tracked (left and right bones
averaged, so a body reported mirrored measures the same), and a reappearing body is scored
against every lost track by how far its bone lengths fall from the track's, in units of the
measurement noise (estimated online from the residuals, per bone).

Bones: every bone whose child joint has children of its own (leaf bones, fingers, feet, face,
are too noisy), plus the shoulder and hip widths. State lives in arrays over tracks (rows), kept
in step with the matcher's rows.
"""

from __future__ import annotations

import numpy as np

from kinfuse.skeleton import Confidence, JointSet


class BoneLengths:
    """Symmetric bone lengths (N, G) of skeletons from their confident joints."""

    def __init__(self, joint_set: JointSet, min_confidence: int = Confidence.MEDIUM):
        bones = joint_set.bones
        has_child = np.zeros(joint_set.n_joints, bool)
        has_child[joint_set.parents[joint_set.parents >= 0]] = True
        bones = bones[has_child[bones[:, 1]]]
        mirror = joint_set.mirror
        torso = joint_set.torso_indices
        widths = np.array([(j, mirror[j]) for j in torso if mirror[j] > j], np.int64)
        bones = np.concatenate([bones, widths.reshape(-1, 2)])
        # Group a bone with its mirror image (same joints once relabelled).
        key = [tuple(sorted((min(a, mirror[a]), min(b, mirror[b])))) for a, b in bones.tolist()]
        names = sorted(set(key))
        self.group = np.array([names.index(k) for k in key])
        self.n_groups = len(names)
        self.a, self.b = bones[:, 0], bones[:, 1]
        self.min_confidence = min_confidence
        # (B, G) 0/1: bone -> group, so groups come out of one matrix product.
        self._to_group = np.zeros((len(bones), self.n_groups))
        self._to_group[np.arange(len(bones)), self.group] = 1.0

    def measure(self, pos_mm: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per skeleton (N, J, 3) / (N, J): group mean lengths (N, G) mm and how many bones of
        each group were measured (N, G) (0: unknown, the length is then 0)."""
        d = pos_mm[:, self.a] - pos_mm[:, self.b]
        length = np.sqrt(np.einsum("nbi,nbi->nb", d, d))
        ok = np.minimum(conf[:, self.a], conf[:, self.b]) >= self.min_confidence
        w = ok @ self._to_group
        return np.where(ok, length, 0.0) @ self._to_group / np.maximum(w, 1.0), w


class DescriptorBank:
    """Per-track robust means of bone lengths, the measurement noise, and identity costs.

    A track's mean is a running average whose steps are clipped at `clip` noise sigmas once it
    has `warmup` samples (a mismatched frame cannot drag it), and which forgets slowly after
    `memory` samples. Bone lengths are not independent, neither in their errors (bones that
    share a joint err in opposite directions) nor between people (tall people have long bones):
    the noise covariance (per bone, of one body's measurement) is a slow average of clipped
    residual products over all tracks; the population covariance comes from the tracks' means,
    pulled towards a prior (everyone's bones scaled by one height factor, plus a little each)
    while there are few tracks to tell.
    """

    def __init__(self, n_groups: int, sigma0_mm: float = 20.0, warmup: int = 5,
                 memory: int = 300, clip: float = 2.5, rate: float = 0.02,
                 track_corr: float = 10.0, height_spread: float = 0.045,
                 bone_spread: float = 0.03, prior_people: float = 3.0, min_samples: int = 5,
                 shrink: float = 0.3):
        self.G = n_groups
        self.mean = np.zeros((0, n_groups))
        self.n = np.zeros((0, n_groups))
        self.w = np.zeros((0, n_groups))  # bones measured per body, on average
        self.cov = np.eye(n_groups) * sigma0_mm**2  # noise of one bone of one body
        self.warmup = warmup
        self.memory = memory
        self.clip = clip
        self.rate = rate
        self.track_corr = track_corr  # samples this many apart are about independent
        self.height_spread = height_spread
        self.bone_spread = bone_spread
        self.prior_people = prior_people
        self.min_samples = min_samples
        self.shrink = shrink

    @property
    def var(self) -> np.ndarray:
        return np.diag(self.cov)

    # rows, in step with the matcher's
    def append(self, k: int) -> None:
        self.mean = np.concatenate([self.mean, np.zeros((k, self.G))])
        self.n = np.concatenate([self.n, np.zeros((k, self.G))])
        self.w = np.concatenate([self.w, np.zeros((k, self.G))])

    def keep(self, mask: np.ndarray) -> None:
        self.mean, self.n, self.w = self.mean[mask], self.n[mask], self.w[mask]

    def update(self, rows: np.ndarray, x: np.ndarray, w: np.ndarray) -> None:
        """Add the measurements x (M, G) (w (M, G) bones measured) of bodies of tracks rows
        (M,), any order, repeats allowed (several sensors, several frames)."""
        if len(rows) > 1 and (np.diff(rows) < 0).any():
            order = np.argsort(rows, kind="stable")
            rows, x, w = rows[order], x[order], w[order]
        hf = (w > 0).astype(float)
        mu, n = self.mean[rows], self.n[rows]
        r = x - mu
        settled = n >= self.warmup
        sw = hf * settled
        if sw.any():  # the noise, from bodies of tracks that know their mean, per bone
            sigma = np.sqrt(self.var)
            rn = np.clip(r, -3.0 * sigma, 3.0 * sigma) * np.sqrt(w) * sw
            k = sw.T @ sw
            seen = k > 0
            a = np.minimum(1.0, self.rate * k[seen])
            self.cov[seen] += a * ((rn.T @ rn)[seen] / k[seen] - self.cov[seen])
        lim = self.clip * np.sqrt(self.var)
        step = np.where(settled, np.clip(r, -lim, lim), r) * hf
        # Per track and bone: the sum of the steps of its bodies, how many, bones measured.
        u, start = np.unique(rows, return_index=True)
        if len(u) < len(rows):
            S, C, Wg = np.split(np.add.reduceat(np.concatenate([step, hf, w], 1), start, axis=0),
                                3, axis=1)
        else:
            S, C, Wg = step, hf, w
        n = self.n[u]
        n_new = np.minimum(n + C, self.memory)
        denom = np.maximum(np.maximum(n_new, C), 1.0)
        self.mean[u] += S / denom
        self.w[u] += np.where(C > 0, (Wg - C * self.w[u]) / denom, 0.0)
        self.n[u] = n_new

    def query(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tracks' means as candidates for `cost`, with how many independent measurements
        they are worth: about half the noise is white, half drifts slowly (shared by a short
        run of samples)."""
        n = np.maximum(self.n[rows], 1.0)
        return self.mean[rows], np.where(self.n[rows] > 0, self.w[rows] / (0.5 + 0.5 / n), 0.0)

    def population(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean (G,) and covariance (G, G) of bone lengths over people (NaN mean: unknown)."""
        known = self.n >= self.min_samples
        kf = known.astype(float)
        k = kf.sum(0)
        mean = np.where(k > 0, (self.mean * kf).sum(0) / np.maximum(k, 1.0), np.nan)
        m0 = np.nan_to_num(mean)
        dev = (self.mean - m0) * kf
        pairs = kf.T @ kf
        prior = self.height_spread**2 * np.outer(m0, m0) + np.diag((self.bone_spread * m0) ** 2)
        k0 = self.prior_people
        return mean, (dev.T @ dev + k0 * prior) / (np.maximum(pairs - 1.0, 0.0) + k0)

    def cost(self, rows: np.ndarray, x: np.ndarray, w: np.ndarray):
        """(R, C) identity cost of candidates x (C, G) (w (C, G) bones measured) against tracks
        rows (R,): the log-likelihood ratio, over the bones both know, of "someone of the
        population" over "this track's person" (negative: fits the track better than a
        stranger would; about 0 when either knows little; the track's Mahalanobis term is
        capped so a few bad bones cannot veto). Also the number of bones compared (R, C)."""
        R, C = len(rows), len(x)
        out = np.zeros((R, C))
        count = np.zeros((R, C), np.int64)
        if not R or not C:
            return out, count
        pop_mean, pop_cov = self.population()
        mu, n = self.mean[rows], self.n[rows]
        known = (n >= self.min_samples) & np.isfinite(pop_mean)
        sw = 1.0 / np.sqrt(np.maximum(w, 1.0))  # (C, G)
        sn = np.sqrt(self.track_corr / np.maximum(n, 1.0))  # (R, G)
        # Correlations shrunk towards none: estimated ones can make a direction look precise.
        noise = (1.0 - self.shrink) * self.cov + self.shrink * np.diag(self.var)
        pop_cov = (1.0 - self.shrink) * pop_cov + self.shrink * np.diag(np.diag(pop_cov))
        for c in range(C):
            Q = noise * np.outer(sw[c], sw[c])  # the candidate's own noise
            B_full = pop_cov + Q
            for r in range(R):
                g = np.nonzero(known[r] & (w[c] > 0))[0]
                if not len(g):
                    continue
                A = (Q + noise * np.outer(sn[r], sn[r]))[np.ix_(g, g)]
                B = B_full[np.ix_(g, g)]
                # Winsorised at 4 sigma per bone: one wild bone shifts, never decides.
                lim_a = 4.0 * np.sqrt(np.diag(A))
                lim_b = 4.0 * np.sqrt(np.diag(B))
                d = np.clip(x[c, g] - mu[r, g], -lim_a, lim_a)
                e = np.clip(x[c, g] - pop_mean[g], -lim_b, lim_b)
                da = float(d @ np.linalg.solve(A, d))
                db = float(e @ np.linalg.solve(B, e))
                out[r, c] = 0.5 * (da + np.linalg.slogdet(A)[1] - db - np.linalg.slogdet(B)[1])
                count[r, c] = len(g)
        return out, count
