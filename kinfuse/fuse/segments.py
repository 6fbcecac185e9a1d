"""Label segments: stretches of a sensor's body track over which its left/right labelling holds.

Two real properties of body trackers make this the unit of left/right evidence from sensor poses:
- a body seen from behind is sometimes reported facing the camera, left and right swapped
  (DESIGN.md): a mirror image is born facing its sensor;
- once mirrored, a track often stays so for its whole life (issue 10's independent scene), also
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
        self._state: dict = {}  # key -> (t, lateral joints (L, 3), confident (L,), torso (3,), away)
        self.began = 0  # segments begun (new ids, gaps, jumps and swaps)
        self.swaps = 0  # of which label swaps within a body id

    def update(self, t: int, keys: list, pos_mm: np.ndarray, conf: np.ndarray,
               away_now: np.ndarray) -> np.ndarray:
        """(N,) whether each body's (keys (N,) (sensor, body_id), positions (N, J, 3) as
        reported, confidences (N, J)) segment began facing away from its sensor; away_now (N,):
        whether it faces away now."""
        lat = pos_mm[:, self.lateral]
        ok = (conf[:, self.lateral] >= _LOW) & (conf[:, self.lateral_m] >= _LOW)
        torso = pos_mm[:, self.torso].mean(1)
        out = np.zeros(len(keys), bool)
        state = self._state
        new_state = {}
        for n, key in enumerate(keys):
            st = state.get(key)
            if st is None:  # a new body: the tracker's fresh guess
                away = bool(away_now[n])
                self.began += 1
            elif t - st[0] > self.gap_usec:  # unseen meanwhile: anything may have happened
                away = False
                self.began += 1
            else:
                away = st[4]
                step = torso[n] - st[3]
                if float(step @ step) > self.jump_mm * self.jump_mm:
                    # The id went to someone else with the tracker's labelling of the one
                    # before: whichever way it faces now, it was not born here.
                    away = False
                    self.began += 1
                else:
                    same = self._continues(lat[n], pos_mm[n, self.lateral_m], ok[n] & st[2],
                                           st[1])
                    if same is None:  # too few joints, or no clear fit: nothing carries over
                        away = False
                        self.began += 1
                    elif not same:
                        # The tracker's own labels swapped (a flip starting or ending): a fresh
                        # guess.
                        away = bool(away_now[n])
                        self.began += 1
                        self.swaps += 1
            new_state[key] = (t, lat[n], ok[n], torso[n], away)
            out[n] = away
        # bodies unseen this frame keep their state until the gap ends it
        for key, st in state.items():
            if key not in new_state and t - st[0] <= self.gap_usec:
                new_state[key] = st
        self._state = new_state
        return out

    def _continues(self, lat, lat_m, both, before) -> bool | None:
        """Whether lateral joints lat (L, 3) (lat_m: mirrored) clearly fit the ones of the frame
        before as reported (True) or mirrored (False), over the joints confident in both (both
        (L,)); None when neither fits clearly (below `ratio` of the other and `min_gain_mm`
        better) or no joint is confident in both."""
        k = int(np.count_nonzero(both))
        if not k:
            return None
        d = np.sqrt(np.square(lat - before).sum(1))[both].sum() / k
        dm = np.sqrt(np.square(lat_m - before).sum(1))[both].sum() / k
        if dm < self.ratio * d and d - dm > self.min_gain_mm:
            return False
        if d < self.ratio * dm and dm - d > self.min_gain_mm:
            return True
        return None
