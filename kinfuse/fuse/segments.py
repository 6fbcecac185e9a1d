"""Label segments: stretches of a sensor's body track over which its left/right labelling holds.

Two real properties of body trackers make this the unit of left/right evidence from sensor poses:
- a body seen from behind is sometimes reported facing the camera, left and right swapped
  (DESIGN.md): a mirror image is born facing its sensor;
- once mirrored, a track often stays so for its whole life, also
  while the person turns round: the tracker fits each frame from the last, so a mirrored body
  turns with the person and may then face away from its sensor, mirrored.
So "a body that faces away from its sensor as labelled is labelled right" holds where its
labelling began, not in every frame. A segment begins with a new body id, after a gap, when the
body jumps (an id passed to someone else, as trackers do where people cross), or when its own
labels swap from one frame to the next (a flip starting or ending); a segment that began facing
away from its sensor is labelled right for as long as it lasts, whichever way the person turns
afterwards. A segment that began facing its sensor says nothing.
"""

from __future__ import annotations

import numpy as np

from kinfuse.skeleton import Confidence, JointSet

_LOW = int(Confidence.LOW)
_ONES3 = np.ones(3)
_sum = np.add.reduce  # what .sum() and .mean() run, without their Python wrappers


class LabelSegments:
    """Per (sensor, body_id): where its current segment began and whether it then faced away.

    A frame-to-frame label swap is the flip repair's test on the body's own previous frame
    (mirrored clearly closer: below `ratio` of the distance as reported and `min_gain_mm`
    better); where neither labelling fits the frame before clearly (few confident joints, a
    swap half seen) the evidence ends as after a jump; a jump is the torso's mean moving more
    than `jump_mm` in a frame (3 m/s at 30 Hz is 100 mm); a gap is more than `gap_usec`
    unseen."""

    def __init__(self, joint_set: JointSet, ratio: float = 0.6, min_gain_mm: float = 40.0,
                 jump_mm: float = 150.0, gap_usec: int = 200_000):
        mirror = joint_set.mirror
        self.lateral = np.nonzero(mirror != np.arange(joint_set.n_joints))[0]
        self.lateral_m = mirror[self.lateral]
        self.torso = np.asarray(joint_set.torso_indices, np.int64)
        self.ratio = ratio
        self.min_gain_mm = min_gain_mm
        self.jump_mm = jump_mm
        self.gap_usec = gap_usec
        # key -> (t, that frame's (lateral joints (N, L, 3), confident (N, L), torso means (N, 3)),
        # the body's row in them, away)
        self._state: dict = {}
        self.began = 0  # segments begun (new ids, gaps, jumps and swaps)
        self.swaps = 0  # of which label swaps within a body id

    def update(self, t: int, keys: list, pos_mm: np.ndarray, conf: np.ndarray,
               away_now: np.ndarray) -> np.ndarray:
        """(N,) whether each body's (keys (N,) (sensor, body_id), positions (N, J, 3) as
        reported, confidences (N, J)) segment began facing away from its sensor; away_now (N,):
        whether it faces away now."""
        # Every body of the instant in a few array calls (per body they cost more than the
        # arithmetic); the arithmetic of one body at a time, value for value.
        N = len(keys)
        lat = pos_mm.take(self.lateral, 1)
        ok = conf.take(self.lateral, 1) >= _LOW
        ok &= conf.take(self.lateral_m, 1) >= _LOW
        torso = _sum(pos_mm.take(self.torso, 1), 1) / len(self.torso)  # what .mean(1) runs
        out = away_now.astype(bool).tolist() if N else []
        state = self._state
        sts = [state.get(key) for key in keys]
        near = []  # bodies seen a frame ago or so: their own step and labels decide
        for n, st in enumerate(sts):
            if st is None:  # a new body: the tracker's fresh guess (away_now)
                self.began += 1
            elif t - st[0] > self.gap_usec:  # unseen meanwhile: anything may have happened
                out[n] = False
                self.began += 1
            else:
                near.append(n)
        if near:
            self._carry(near, sts, out, pos_mm, lat, ok, torso)
        frame = (lat, ok, torso)
        new_state = {key: (t, frame, n, out[n]) for n, key in enumerate(keys)}
        # bodies unseen this frame keep their state until the gap ends it
        for key, st in state.items():
            if key not in new_state and t - st[0] <= self.gap_usec:
                new_state[key] = st
        self._state = new_state
        return np.array(out, bool) if N else np.zeros(0, bool)

    def _carry(self, near, sts, out, pos_mm, lat, ok, torso):
        """out[n] for bodies `near` (seen within the gap, sts[n] their state): what their segment
        says, or a fresh guess (out[n] as given) after a swap of their own labels; False after
        a jump or where neither labelling fits the frame before clearly."""
        idx = np.array(near)
        was = _before(near, sts)  # their state's frames (L, 3), (L,), (3,) stacked
        step = torso.take(idx, 0)
        step -= was[2]
        # The id went to someone else with the tracker's labelling of the one before: whichever
        # way it faces now, it was not born here.
        far = ((step * step) @ _ONES3 > self.jump_mm * self.jump_mm).tolist()
        if any(far):
            for n, f in zip(near, far, strict=True):
                if f:
                    out[n] = False
                    self.began += 1
            keep = [j for j, f in enumerate(far) if not f]
            if not keep:
                return
            near = [near[j] for j in keep]
            idx = np.array(near)
            was = [a.take(keep, 0) for a in was]
        before = was[0]  # (M, L, 3)
        both = ok.take(idx, 0)
        both &= was[1]
        diff = lat.take(idx, 0)
        diff -= before
        d = np.sqrt(np.square(diff) @ _ONES3)  # (M, L); the sum over x, y, z
        diff = pos_mm.take(idx, 0).take(self.lateral_m, 1)
        diff -= before
        dm = np.sqrt(np.square(diff) @ _ONES3)
        k = _sum(both, 1)  # counts (np.count_nonzero without its Python wrapper)
        full = k == both.shape[1]
        # rows with every joint confident in both: the row's sum is the masked one's
        kf = np.where(full, k, 1)
        dd, ddm = (_sum(d, 1) / kf).tolist(), (_sum(dm, 1) / kf).tolist()
        for j, (n, kj, fj) in enumerate(zip(near, k.tolist(), full.tolist(), strict=True)):
            if not kj:
                same = None
            elif fj:
                same = self._fits(dd[j], ddm[j])
            else:
                sel = both[j]
                same = self._fits(_sum(d[j][sel]) / kj, _sum(dm[j][sel]) / kj)
            if same is None:  # too few joints, or no clear fit: nothing carries over
                out[n] = False
                self.began += 1
            elif not same:
                # The tracker's own labels swapped (a flip starting or ending): a fresh guess
                # (out[n] is away_now[n]).
                self.began += 1
                self.swaps += 1
            else:
                out[n] = sts[n][3]

    def _fits(self, d, dm) -> bool | None:
        """Mean distances to the frame before as reported d and mirrored dm -> True (reported
        fits clearly), False (mirrored does) or None (neither)."""
        if dm < self.ratio * d and d - dm > self.min_gain_mm:
            return False
        if d < self.ratio * dm and dm - d > self.min_gain_mm:
            return True
        return None


def _before(near: list, sts: list) -> list:
    """The lateral joints, their confidences and the torso mean of bodies `near` in the frames
    their states hold, stacked: one take where they all come from one frame (the common case,
    seen a frame ago), else row by row."""
    frame = sts[near[0]][1]
    rows = [sts[n][2] for n in near]
    if all(sts[n][1] is frame for n in near):
        return [a.take(rows, 0) for a in frame]
    return [np.array([sts[n][1][i][sts[n][2]] for n in near]) for i in range(3)]
