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
    """Per-track robust means of bone lengths, the per-bone noise, and identity costs.

    A track's mean is a running average whose steps are clipped at `clip` noise sigmas once it
    has `warmup` samples (a mismatched frame cannot drag it), and which forgets slowly after
    `memory` samples. The noise variance per bone is a slow average of clipped squared
    residuals of single bodies over all tracks; the population spread comes from the tracks'
    means.
    """

    def __init__(self, n_groups: int, sigma0_mm: float = 20.0, warmup: int = 5,
                 memory: int = 300, clip: float = 2.5, rate: float = 0.02,
                 track_corr: float = 10.0, prior_spread: float = 0.05):
        self.G = n_groups
        self.mean = np.zeros((0, n_groups))
        self.n = np.zeros((0, n_groups))
        self.w = np.zeros((0, n_groups))  # bones measured per body, on average
        self.var = np.full(n_groups, sigma0_mm**2)
        self.prior_spread = prior_spread
        self.warmup = warmup
        self.memory = memory
        self.clip = clip
        self.rate = rate
        self.track_corr = track_corr  # samples this many apart are about independent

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
        k = sw.sum(0)
        seen = k > 0
        if seen.any():  # the noise, from bodies of tracks that know their mean
            rc = np.minimum(r * r, 9.0 * self.var)
            self.var[seen] += self.rate * ((rc * sw).sum(0)[seen] / k[seen] - self.var[seen])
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

    def cost(self, rows: np.ndarray, x: np.ndarray, w: np.ndarray, min_samples: int = 5):
        """(R, C) identity cost of candidates x (C, G) (w (C, G) bones measured) against tracks
        rows (R,): the log-likelihood ratio, summed over the bones both know, of "someone of
        the population" over "this track's person" (negative: fits the track better than a
        stranger would; about 0 when either knows little; the track's term is clipped at
        z = 4 per bone so one bad bone cannot veto). Also the number of bones compared (R, C)."""
        mu, n = self.mean[rows], self.n[rows]
        known = n >= min_samples  # (R, G)
        has = w > 0  # (C, G)
        pop_mean, spread2 = self.population(min_samples)
        q = self.var / np.maximum(w, 1.0)  # the candidate's own noise (C, G)
        v = q[None] + (self.var * self.track_corr / np.maximum(n, 1.0))[:, None]
        vp = spread2 + q
        z2 = np.minimum((x[None] - mu[:, None]) ** 2 / v, 16.0)
        zp2 = (x - pop_mean) ** 2 / vp
        llr = 0.5 * (z2 + np.log(v) - (zp2 + np.log(vp))[None])
        both = known[:, None] & has[None] & np.isfinite(pop_mean)[None, None]
        return np.where(both, llr, 0.0).sum(-1), both.sum(-1)

    def population(self, min_samples: int = 5) -> tuple[np.ndarray, np.ndarray]:
        """Mean (G,) and variance (G,) of bone lengths over people: from the tracks' means,
        pulled towards `prior_spread` x the mean while there are few tracks to tell."""
        known = self.n >= min_samples
        k = known.sum(0)
        mean = np.where(k > 0, (self.mean * known).sum(0) / np.maximum(k, 1), np.nan)
        dev2 = ((self.mean - mean) ** 2 * known).sum(0)
        prior = (self.prior_spread * mean) ** 2
        k0 = 3.0  # the prior counts as this many people
        return mean, (dev2 + k0 * prior) / (np.maximum(k - 1, 0) + k0)
