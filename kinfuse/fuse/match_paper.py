"""The `paper` matcher: Coppens & Maquil's four matching steps (PAPER.md, step 3), for N sensors.

Sensors are taken in order; the first one's bodies start one group each, and every further
sensor's bodies are matched to the groups so far. A body and a group are candidates of each
other when the body's pelvis is closer than `threshold_mm` to the group's mean pelvis. Each step
as the paper states it, and how it is read here:

(1) "settle the easy cases, where a distance threshold leaves one clear candidate": a body with
    exactly one candidate group claims it, and a group with exactly one candidate body claims
    it; a claim nobody contests (no second body claiming the same group, no second group the
    same body) is a pair.
(2) "a first pass through the remaining ambiguities, some of which step 1 lifted by removing all
    but one candidate": the bodies and groups step 1 paired are removed from every candidate
    list, and the claims of (1) are made once more on what is left (one pass, as the paper
    says). A body that had two candidates, one of them taken in (1), is paired here.
(3) "a second pass, where previous matchings help choose a candidate": among what is left, only
    the candidates that were matched in the previous frame count (a group holding a body that
    had this body's output id in the previous frame), and the claims of (1) are made on those.
(4) "the rest by a greedy approach that minimises the maximum inter-pelvis distance of the worst
    matching": the largest matching of the remaining candidate pairs whose worst pelvis distance
    is smallest (ties broken by the total), solved exactly (`bottleneck_assignment`).
Bodies left unmatched start groups of their own (the paper's isolated skeletons).

The paper gives no thresholds. `threshold_mm` = 400: two people's pelvis joints are hardly ever
closer than a shoulder width (about 400 mm), even standing side by side, while one person's pelvis
as two calibrated sensors report it differs by the calibration error plus the tracker's pelvis
error, centimetres with a good calibration (the paper saw a poor, skeleton-based calibration
cause "ambiguities", which is what steps 2-4 are for).

Output ids (the paper defines none): a group takes the id most of its bodies had in the previous
frame (by sensor and body id), if it was near there; otherwise, because a sensor's tracker gives
a re-found person a new body id (and a restarted tracker starts counting again), the id of the
nearest fused person seen within `carry_usec` whom nobody claimed, if they could have walked
there (within threshold_mm plus `carry_speed_mm_s` per second hidden). Only then a new id.

Differences from the paper, all of them:
- N sensors, matched in order against the groups of the sensors before (the paper has two); a
  group's position is its members' mean pelvis.
- Step 4 is solved exactly (an optimal bottleneck assignment) where the paper says greedy; the
  paper's stated aim is the smallest worst distance, which this is.
- Output ids and the carry of ids across body-id changes are kinfuse's (the paper has none).
- By default (not `--paper-exact`) kinfuse adds to the paper: flip repair, a facing check that
  turns a person labelled mirrored while they walk, isolated people confirmed over a few frames,
  and a merge down-weighting joints far from the consensus (kinfuse.fuse.merge). With
  `--paper-exact` none of these run: the paper's method as read here, with the merge a plain
  confidence-weighted mean (the paper's weights) and orientations the normalised weighted mean
  of sign-aligned quaternions instead of the paper's averaged axis vectors, which are no longer
  orthonormal (PAPER.md step 4): always a valid rotation, the nearest rotation to the averaged
  axes when the weights are equal, and within 0.1 degree of it for sources up to 30 degrees
  apart (0.8 at 60; measured on random pairs with the paper's weights).
- A joint that every source reports with confidence NONE (weight 0) is their plain mean, with
  confidence NONE (the paper's weighted mean is undefined there).
- The filters (too near a sensor, outside the area; kinfuse adds a maximum range, 0 turns it
  off) and the time alignment (interpolation) are the pipeline's, as in the paper.
"""

from __future__ import annotations

import logging

import numpy as np

from kinfuse.fuse.assign import linear_sum_assignment
from kinfuse.fuse.flip import FacingCheck
from kinfuse.fuse.world import Group, Observations
from kinfuse.skeleton import JointSet

_log = logging.getLogger(__name__)  # -v: ids born and carried to new bodies

_BIG = 1e9


def match_steps(D: np.ndarray, threshold: float, previous: np.ndarray,
                settled_by: dict | None = None) -> list[tuple[int, int]]:
    """Pairs (body, group) from a distance matrix D (B, G) by the paper's four steps (see the
    module); previous (B, G) marks pairs matched in the previous frame. settled_by, if given,
    receives body -> the step (1-4) that paired it."""
    cand = D < threshold
    cand_b: dict[int, set] = {}
    cand_g: dict[int, set] = {}
    for b, row in enumerate(cand.tolist()):
        gs = {g for g, c in enumerate(row) if c}
        if gs:
            cand_b[b] = gs
            for g in gs:
                cand_g.setdefault(g, set()).add(b)
    pairs: dict[int, int] = {}

    def settle(step, claims):
        for b, g in claims:
            pairs[b] = g
            if settled_by is not None:
                settled_by[b] = step
            for x in cand_b.pop(b):  # b and g leave every candidate list
                cand_g[x].discard(b)
            for y in cand_g.pop(g):
                cand_b[y].discard(g)
        for b in [b for b, gs in cand_b.items() if not gs]:
            del cand_b[b]
        for g in [g for g, bs in cand_g.items() if not bs]:
            del cand_g[g]

    settle(1, _uncontested_claims(cand_b, cand_g))  # (1) the easy cases
    if cand_b:
        settle(2, _uncontested_claims(cand_b, cand_g))  # (2) ambiguities (1) lifted
    if cand_b:
        prev = previous.tolist()
        pb = {b: {g for g in gs if prev[b][g]} for b, gs in cand_b.items()}
        pb = {b: gs for b, gs in pb.items() if gs}
        pg: dict[int, set] = {}
        for b, gs in pb.items():
            for g in gs:
                pg.setdefault(g, set()).add(b)
        settle(3, _uncontested_claims(pb, pg))  # (3) previous matchings choose
    if cand_b:  # (4) the smallest worst distance
        rb = sorted(cand_b)
        rg = sorted(cand_g)
        allowed = np.array([[g in cand_b[b] for g in rg] for b in rb])
        for i, j in bottleneck_assignment(D[np.ix_(rb, rg)], allowed):
            pairs[rb[i]] = rg[j]
            if settled_by is not None:
                settled_by[rb[i]] = 4
    return sorted(pairs.items())


def _uncontested_claims(cand_b: dict, cand_g: dict) -> list[tuple[int, int]]:
    """Pairs (b, g) where b's only candidate is g or g's only candidate is b, and no other body
    claims g nor other group b the same way."""
    on_group: dict[int, list] = {}  # g -> bodies whose only candidate is g
    for b, gs in cand_b.items():
        if len(gs) == 1:
            on_group.setdefault(next(iter(gs)), []).append(b)
    on_body: dict[int, list] = {}  # b -> groups whose only candidate is b
    for g, bs in cand_g.items():
        if len(bs) == 1:
            on_body.setdefault(next(iter(bs)), []).append(g)
    out: dict[int, int] = {}
    for g, bs in on_group.items():
        if len(bs) == 1 and on_body.get(bs[0], [g]) == [g]:
            out[bs[0]] = g
    for b, gs in on_body.items():
        if len(gs) == 1 and b not in out and on_group.get(gs[0], [b]) == [b]:
            out[b] = gs[0]
    return sorted(out.items())


def bottleneck_assignment(D: np.ndarray, allowed: np.ndarray) -> list[tuple[int, int]]:
    """A largest matching over allowed pairs whose worst distance is smallest (ties broken by
    the total distance)."""
    def solve(edges):
        A = np.where(edges, D, _BIG)
        r, c = linear_sum_assignment(A)
        keep = A[r, c] < _BIG
        return list(zip(r[keep].tolist(), c[keep].tolist(), strict=True))

    size = len(solve(allowed))
    for th in np.unique(D[allowed]):
        pairs = solve(allowed & (D <= th))
        if len(pairs) == size:
            return pairs
    return solve(allowed)


def group_distances(pelvis, group_of, n_groups, lo, hi, label):
    """Paper matching of bodies lo..hi against the groups formed by bodies 0..lo (group_of):
    D (hi - lo, G) distances from each body's pelvis to each group's mean pelvis; previous
    (hi - lo, G) marks the groups holding a body that had the body's label (>= 0) in the
    previous frame."""
    g = group_of[:lo]
    counts = np.bincount(g, minlength=n_groups).astype(float)
    centres = np.stack([np.bincount(g, pelvis[:lo, i], n_groups) for i in range(3)], 1)
    centres /= counts[:, None]
    diff = pelvis[lo:hi, None] - centres[None]
    D = np.sqrt(np.einsum("bgi,bgi->bg", diff, diff))
    previous = np.zeros(D.shape, bool)
    mine = label[lo:hi]
    same = (mine[:, None] == label[None, :lo]) & (mine >= 0)[:, None]  # (B, lo)
    b, m = np.nonzero(same)
    previous[b, g[m]] = True
    return D, previous


class PaperMatcher:
    name = "paper"

    def __init__(self, joint_set: JointSet, n_sensors: int, isolated: str = "confirm",
                 threshold_mm: float = 400.0, confirm_evidence: int = 3,
                 facing_check: bool = True, carry_usec: int = 1_000_000,
                 carry_speed_mm_s: float = 1000.0, carry_predict_usec: int = 500_000):
        self.js = joint_set
        self.n_sensors = n_sensors
        self.isolated = isolated
        self.threshold_mm = threshold_mm
        self.confirm_evidence = 1 if isolated == "include" else confirm_evidence
        # An id is carried to a body with a new body id for this long after it was last seen
        # (a tracker re-finds a lost person within a few frames, under a new id), as far as a
        # walker gets meanwhile (about 1 m/s), moved on by their last velocity for at most
        # carry_predict_usec.
        self.carry_usec = carry_usec
        self.carry_speed = carry_speed_mm_s / 1e6
        self.carry_predict_usec = carry_predict_usec
        self.prev_label: dict[tuple[int, int], int] = {}
        self.evidence: dict[int, int] = {}
        self.memory: dict[int, tuple] = {}  # label -> (fused skeleton, time, velocity mm/s)
        self.recent: dict[int, tuple] = {}  # label -> (pelvis, time, velocity mm/s), carry_usec
        self.next_label = 1
        self.frame = 0
        self.carried = 0  # ids carried across a change of body id
        self.facing = FacingCheck(joint_set) if facing_check else None

    def step(self, t: int, obs: Observations) -> list[Group]:
        if not obs.n:
            self.prev_label, self.evidence = {}, {}
            return []
        pelvis = obs.positions_mm[:, self.js.pelvis_index]
        keys = list(zip(obs.sensor.tolist(), obs.body_id.tolist(), strict=True))
        # each body's label in the previous frame (-1: none), for step (3)
        label = np.array([self.prev_label.get(k, -1) for k in keys], np.int64)
        group_of = np.full(obs.n, -1, np.int64)  # which group each body has joined so far
        bounds = np.searchsorted(obs.sensor, np.arange(self.n_sensors + 1)).tolist()
        groups: list[list[int]] = []
        for s in range(self.n_sensors):
            lo, hi = bounds[s], bounds[s + 1]
            if hi == lo:
                continue
            if groups:
                D, previous = group_distances(pelvis, group_of, len(groups), lo, hi, label)
                taken = set()
                for i, j in match_steps(D, self.threshold_mm, previous):
                    groups[j].append(lo + i)
                    group_of[lo + i] = j
                    taken.add(i)
                for i in range(hi - lo):
                    if i not in taken:
                        group_of[lo + i] = len(groups)
                        groups.append([lo + i])
            else:
                groups = [[n] for n in range(lo, hi)]
                group_of[lo:hi] = np.arange(hi - lo)
        counts = np.bincount(group_of, minlength=len(groups))[:, None]
        centres = np.stack([np.bincount(group_of, pelvis[:, i], len(groups)) for i in range(3)],
                           1) / counts  # each group's mean pelvis
        return self._label(t, groups, keys, centres)

    def _near(self, t: int, centres: np.ndarray):
        """Remembered labels (R,), and the distance (G, R) from each group's centre to where
        each would be now, and whether they could have got there."""
        self.recent = {k: v for k, v in self.recent.items() if t - v[1] <= self.carry_usec}
        if not self.recent:
            return [], None, None
        labels = list(self.recent)
        p = np.array([v[0] for v in self.recent.values()])
        hidden = t - np.array([v[1] for v in self.recent.values()], float)
        v = np.array([v[2] for v in self.recent.values()]) / 1e6
        pred = p + v * np.minimum(hidden, self.carry_predict_usec)[:, None]
        d = np.sqrt(((centres[:, None] - pred[None]) ** 2).sum(-1))
        return labels, d, d <= self.threshold_mm + self.carry_speed * hidden

    def _label(self, t: int, groups: list[list[int]], keys, centres) -> list[Group]:
        """Each group keeps the id most of its bodies had in the previous frame (if they were
        near there), else carries the nearest unclaimed id seen lately, else gets a new one."""
        recent, d, reach = self._near(t, centres)
        col = {label: i for i, label in enumerate(recent)}
        labels: dict[int, int] = {}
        claimed: set[int] = set()
        for gi in sorted(range(len(groups)), key=lambda i: -len(groups[i])):
            votes = [self.prev_label[keys[m]] for m in groups[gi] if keys[m] in self.prev_label]
            if len(votes) > 1:  # most votes first, then the smallest label
                votes = sorted(set(votes), key=lambda v, all_=votes: (-all_.count(v), v))
            for label in votes:
                # a body id another person had a frame ago (a restarted tracker) is no vote
                if label not in claimed and (label not in col or reach[gi, col[label]]):
                    labels[gi] = label
                    claimed.add(label)
                    break
        if recent and len(labels) < len(groups):  # nearest first
            free = [gi for gi in range(len(groups)) if gi not in labels]
            options = sorted((d[gi, r], gi, recent[r]) for gi in free for r in range(len(recent))
                             if reach[gi, r] and recent[r] not in claimed)
            for _, gi, label in options:
                if gi not in labels and label not in claimed:
                    labels[gi] = label
                    claimed.add(label)
                    self.carried += 1
                    _log.debug("%.2f s: person %d carried to new bodies (a new body id, or "
                               "re-found)", t / 1e6, label)
        for gi in range(len(groups)):
            if gi not in labels:
                labels[gi] = self.next_label
                self.next_label += 1
                _log.debug("%.2f s: person %d born (%d bodies)", t / 1e6, labels[gi],
                           len(groups[gi]))
        evidence = {}
        out = []
        self.prev_label = {}
        for gi, g in enumerate(groups):
            label = labels[gi]
            evidence[label] = self.evidence.get(label, 0) + len(g)
            for m in g:
                self.prev_label[keys[m]] = label
            output = evidence[label] >= self.confirm_evidence and not (
                self.isolated == "drop" and len(g) == 1)
            out.append(Group(label, g, label, output))
        # a carried id keeps its evidence from before it was hidden
        self.evidence = {**{k: v for k, v in self.evidence.items() if k in self.recent},
                         **evidence}
        return out

    def references(self, t: int, groups: list[Group]):
        J = self.js.n_joints
        ref = np.zeros((len(groups), J, 3))
        has = np.zeros(len(groups), bool)
        for i, g in enumerate(groups):
            m = self.memory.get(g.person)
            if m is not None:
                ref[i] = m[0]
                has[i] = True
        return ref, has

    def flips(self, obs: Observations, members: np.ndarray, ref_mm: np.ndarray,
              has_ref: np.ndarray, detector) -> np.ndarray:
        return detector.detect(obs, members, ref_mm, has_ref)

    def update(self, t: int, groups: list[Group], obs: Observations, pos: np.ndarray,
               conf: np.ndarray) -> None:
        self.frame += 1
        if not groups:
            self.memory = {}
            return
        labels = [g.person for g in groups]
        prev = [self.memory.get(label) for label in labels]
        vel = np.zeros((len(groups), 3))
        seen = [i for i, m in enumerate(prev) if m is not None and t > m[1]]
        pelvis = self.js.pelvis_index
        if seen:  # velocity of the pelvis, smoothed
            before = np.array([prev[i][0][pelvis] for i in seen])
            rate = 1e6 / (t - np.array([prev[i][1] for i in seen]))
            v = (pos[seen, pelvis] - before) * rate[:, None]
            vel[seen] = 0.7 * np.array([prev[i][2] for i in seen]) + 0.3 * v
        memory = {label: (pos[i], t, vel[i]) for i, label in enumerate(labels)}
        self.memory = memory
        for i, label in enumerate(labels):
            self.recent[label] = (pos[i, pelvis], t, vel[i])
        if self.facing is not None:
            for i in self.facing.check(self.frame, labels, pos, vel):
                skel, t_, v = memory[labels[i]]
                memory[labels[i]] = (skel[self.js.mirror], t_, v)
