"""Left/right evidence that does not assume a world axis or that people walk forwards.

Three kinds, each from a real property of body trackers and rigs:
- Face: a tracker that swaps the labels of someone's lateral joints (what the Azure Kinect SDK
  does to people seen from behind, DESIGN.md) leaves the midline face joints where the face is,
  so the nose (and the eyes' midpoint) points one way and the torso's labelled facing
  (left-to-right axis x up) the other. Face and torso disagreeing is evidence of a swap; when a
  tracker mirrors the face as well, they agree and this evidence is silent, not wrong.
- Sensors: a tracker's mirror image is born facing its sensor (it took the back for the front),
  so a body track whose labelling began facing away from its sensor is labelled right (it may
  turn later: a mirrored track turns with the person, kinfuse.fuse.segments); sensors on
  different sides of a person that agree settle the labelling, sensors that all see the back
  can all be wrong together (handled in flip.mirror_model).
- History: a person's labelling carries over from frame to frame (the flip repair against the
  track's predicted skeleton).
Walking direction alone is not evidence: people step back, lunge and turn in place (a
facing-versus-walking rule turned people stepping back at 0.4-0.6 m/s around); it may
only back up a face that disagrees (flip.FacingCheck, the tracked matcher's walking check).
"""

from __future__ import annotations

import numpy as np

from kinfuse.skeleton import Confidence, JointSet

_JOINTS: dict[str, dict] = {}


def side_joints(joint_set: JointSet) -> dict:
    """Indices of the joints the side tests use (cached): left/right hips and shoulders, pelvis,
    neck, and where the joint set has them the face joints (nose, eyes, ears, head)."""
    known = _JOINTS.get(joint_set.name)
    if known is not None:
        return known
    names = set(joint_set.joint_names)
    i = joint_set.index
    caps = "HIP_LEFT" in names
    def pick(*n):
        return [i(x) for x in n if x in names]
    if caps:
        left, right = pick("HIP_LEFT", "SHOULDER_LEFT"), pick("HIP_RIGHT", "SHOULDER_RIGHT")
        neck = i("NECK")
        face = {"nose": pick("NOSE"), "eyes": pick("EYE_LEFT", "EYE_RIGHT"),
                "ears": pick("EAR_LEFT", "EAR_RIGHT"), "head": pick("HEAD")}
    else:
        left, right = pick("HipLeft", "ShoulderLeft"), pick("HipRight", "ShoulderRight")
        neck = i("Neck")
        face = {"nose": [], "eyes": [], "ears": [], "head": pick("Head")}
    known = _JOINTS[joint_set.name] = {
        "left": np.array(left), "right": np.array(right), "neck": neck,
        "pelvis": joint_set.pelvis_index,
        "has_face": bool(face["nose"]) and (len(face["ears"]) == 2 or bool(face["head"])),
        **{k: np.array(v, np.int64) for k, v in face.items()}}
    return known


def _horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    """v (..., 3) with its component along up removed, normalised (zero where it vanishes)."""
    # Called for every body of every instant, several times: few numpy calls (np.add.reduce
    # is what .sum() runs, without its Python wrapper), the same arithmetic as the plain form.
    # `@ ones(3)` adds x, y, z in order as the sum does, without a reduction's set-up.
    h = v - (v @ up)[..., None] * up
    n = np.sqrt((h * h) @ _ONES3)[..., None]
    big = n > 1e-9
    h /= np.maximum(n, 1e-9)
    return h if np.count_nonzero(big) == big.size else np.where(big, h, 0.0)


_sum = np.add.reduce
_ONES3 = np.ones(3)


def torso_facing(pos_mm: np.ndarray, up: np.ndarray, joint_set: JointSet) -> np.ndarray:
    """(N, 3) horizontal unit directions bodies (N, J, 3) face as labelled: the right-to-left
    axis (hips and shoulders) crossed with up (read-only: the answer may be shared)."""
    # The flip tests of one instant ask this of the same bodies more than once (the face test
    # and the sensors' test; the tracks' face and walking checks): the last answer is kept,
    # keyed by the inputs' bytes (a copy and a compare cost far less than the ~20 array calls).
    key = (joint_set.name, pos_mm.shape, pos_mm.dtype, pos_mm.tobytes(), up.tobytes())
    last_key, last = _FACING[0]  # one tuple read: a consistent pair even across threads
    if last_key == key:
        return last
    j = side_joints(joint_set)
    lr = pos_mm.take(j["left"], 1)
    lr -= pos_mm.take(j["right"], 1)
    lr = lr[:, 0] + lr[:, 1] if lr.shape[1] == 2 else _sum(lr, 1)  # hip + shoulder
    f = _horizontal(_cross(lr, up), up)
    f.flags.writeable = False
    _FACING[0] = (key, f)
    return f


_FACING: list = [(None, None)]  # torso_facing's last (inputs, answer)


def _cross(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    """np.cross(v (N, 3), up (3,)), the same products and differences in 5 calls instead of
    about 30 (called for every body of every instant)."""
    return v.take(_YZX, 1) * up.take(_ZXY) - v.take(_ZXY, 1) * up.take(_YZX)


_YZX, _ZXY = np.array([1, 2, 0]), np.array([2, 0, 1])
_LOW = int(Confidence.LOW)


def face_forward(pos_mm: np.ndarray, conf: np.ndarray, up: np.ndarray,
                 joint_set: JointSet) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) horizontal unit directions the faces point (the nose from the ears' midpoint, or
    from the head), and (N,) where the face joints are confident enough to say (>= LOW)."""
    j = side_joints(joint_set)
    N = len(pos_mm)
    if not j["has_face"]:
        return np.zeros((N, 3)), np.zeros(N, bool)
    nose = pos_mm[:, j["nose"][0]]
    ok = conf[:, j["nose"][0]] >= _LOW
    if len(j["ears"]) == 2:
        e0, e1 = j["ears"].tolist()
        back = (pos_mm[:, e0] + pos_mm[:, e1]) / 2  # their mean, as np.mean computes it
        ears_ok = (conf[:, e0] >= _LOW) & (conf[:, e1] >= _LOW)
        if len(j["head"]):
            head = pos_mm[:, j["head"][0]]
            back = np.where(ears_ok[:, None], back, head)
            ears_ok |= conf[:, j["head"][0]] >= _LOW
        ok &= ears_ok
    else:
        back = pos_mm[:, j["head"][0]]
        ok &= conf[:, j["head"][0]] >= _LOW
    f = _horizontal(nose - back, up)
    ok &= np.abs(f) @ _ONES3 > 0
    return f, ok


def face_torso_cos(pos_mm: np.ndarray, conf: np.ndarray, up: np.ndarray,
                   joint_set: JointSet) -> np.ndarray:
    """(N,) cosine between where the face points and where the torso faces as labelled; NaN
    without face evidence. Near -1: the lateral labels are swapped."""
    f, ok = face_forward(pos_mm, conf, up, joint_set)
    f *= torso_facing(pos_mm, up, joint_set)
    c = f @ _ONES3  # the sum over x, y, z
    return c if np.count_nonzero(ok) == len(ok) else np.where(ok, c, np.nan)


def facing_sensor_cos(pos_mm: np.ndarray, sensor_mm: np.ndarray, up: np.ndarray,
                      joint_set: JointSet) -> np.ndarray:
    """(N,) cosine between where bodies (N, J, 3) face as labelled and the horizontal direction
    to their sensors (N, 3). A tracker's mirror image faces its sensor (cosine near 1); a body
    labelled facing away (negative) was seen from behind and labelled right."""
    j = side_joints(joint_set)
    to_sensor = _horizontal(sensor_mm - pos_mm[:, j["pelvis"]], up)
    to_sensor *= torso_facing(pos_mm, up, joint_set)
    return to_sensor @ _ONES3  # the sum over x, y, z
