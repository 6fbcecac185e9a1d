"""The `paper` matcher: Coppens & Maquil's four matching steps, generalised to N sensors.

Sensors are taken in order; the first one's bodies start one group each, and every further
sensor's bodies are matched to the groups so far by their pelvis distance to the group's mean
pelvis: (1) pairs that are each other's only candidate under the threshold; (2) a first pass
over the remaining ambiguities, with matched bodies and groups removed; (3) a second pass where
the previous frame's matchings choose among candidates; (4) the rest by the assignment that
minimises the worst inter-pelvis distance. Unmatched bodies start groups of their own (the
paper's isolated skeletons). Output ids follow (sensor, body_id) from one frame to the next.
"""

from __future__ import annotations

import numpy as np

from kinfuse.fuse.assign import linear_sum_assignment
from kinfuse.fuse.flip import FacingCheck
from kinfuse.fuse.world import Group, Observations
from kinfuse.skeleton import JointSet

_BIG = 1e9


def match_steps(D: np.ndarray, threshold: float, previous: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (body, group) from a distance matrix D (B, G) by the paper's four steps;
    previous (B, G) marks pairs matched in the previous frame."""
    cand = D < threshold
    B, G = D.shape
    # candidates per body and per group as short lists: a few bodies, plain Python is cheapest
    by_body = [[g for g, c in enumerate(row) if c] for row in cand.tolist()]
    by_group = [[b for b, c in enumerate(col) if c] for col in cand.T.tolist()]
    prev = previous.tolist()
    pairs: dict[int, int] = {}
    used: set[int] = set()

    def unique_pass(reduced: bool, among: bool = False):
        for b in range(B):
            if b in pairs:
                continue
            gs = [g for g in by_body[b] if not (reduced and g in used) and (not among or prev[b][g])]
            if len(gs) != 1 or gs[0] in used:
                continue
            g = gs[0]
            bs = [x for x in by_group[g] if not (reduced and x in pairs) and (not among or prev[x][g])]
            if bs == [b]:
                pairs[b] = g
                used.add(g)

    unique_pass(reduced=False)  # (1) the easy cases
    if not any(g not in used for b in range(B) if b not in pairs for g in by_body[b]):
        return sorted(pairs.items())  # nothing left to decide (the common frame)
    unique_pass(reduced=True)  # (2) ambiguities lifted by (1)
    unique_pass(reduced=True, among=True)  # (3) previous matchings choose
    unique_pass(reduced=True)
    rb = [b for b in range(B) if b not in pairs]  # (4) minimise the worst distance
    rg = [g for g in range(G) if g not in used]
    if rb and rg:
        sub = D[np.ix_(rb, rg)]
        mask = cand[np.ix_(rb, rg)]
        if mask.any():
            for b, g in bottleneck_assignment(sub, mask):
                pairs[rb[b]] = rg[g]
    return sorted(pairs.items())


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


class PaperMatcher:
    name = "paper"

    def __init__(self, joint_set: JointSet, n_sensors: int, isolated: str = "confirm",
                 threshold_mm: float = 400.0, confirm_evidence: int = 3,
                 facing_check: bool = True):
        self.js = joint_set
        self.n_sensors = n_sensors
        self.isolated = isolated
        self.threshold_mm = threshold_mm
        self.confirm_evidence = 1 if isolated == "include" else confirm_evidence
        self.prev_label: dict[tuple[int, int], int] = {}
        self.evidence: dict[int, int] = {}
        self.memory: dict[int, tuple] = {}  # label -> (fused skeleton, time, velocity mm/s)
        self.next_label = 1
        self.frame = 0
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
        return self._label(groups, keys)

    def _label(self, groups: list[list[int]], keys) -> list[Group]:
        """Each group keeps the id most of its bodies had in the previous frame."""
        labels: dict[int, int] = {}
        claimed: set[int] = set()
        for gi in sorted(range(len(groups)), key=lambda i: -len(groups[i])):
            votes = [self.prev_label[keys[m]] for m in groups[gi] if keys[m] in self.prev_label]
            if len(votes) > 1:  # most votes first, then the smallest label
                votes = sorted(set(votes), key=lambda v, all_=votes: (-all_.count(v), v))
            for label in votes:
                if label not in claimed:
                    labels[gi] = label
                    claimed.add(label)
                    break
            else:
                labels[gi] = self.next_label
                claimed.add(self.next_label)
                self.next_label += 1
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
        self.evidence = evidence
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
        if seen:  # velocity of the pelvis, smoothed
            pelvis = self.js.pelvis_index
            before = np.array([prev[i][0][pelvis] for i in seen])
            rate = 1e6 / (t - np.array([prev[i][1] for i in seen]))
            v = (pos[seen, pelvis] - before) * rate[:, None]
            vel[seen] = 0.7 * np.array([prev[i][2] for i in seen]) + 0.3 * v
        memory = {label: (pos[i], t, vel[i]) for i, label in enumerate(labels)}
        self.memory = memory
        if self.facing is not None:
            for i in self.facing.check(self.frame, labels, pos, vel):
                skel, t_, v = memory[labels[i]]
                memory[labels[i]] = (skel[self.js.mirror], t_, v)
